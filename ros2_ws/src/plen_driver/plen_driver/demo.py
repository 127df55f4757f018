"""demo: the newcomer's first run.

Until the live graph (locator, tracker) is in place this replays a small generated recording
into a subscriber process over DDS and prints what arrived, so that a fresh install shows the
transport works end to end. The recording is generated once and cached.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from plen_locate.bags import image_bag_message, read_messages, typestore, write_bag

TOPIC = "/plen/image_raw"


def cache_dir() -> Path:
    """Where generated recordings are kept: $PLEN_CACHE_DIR, else ~/.cache/plen."""
    return Path(os.environ.get("PLEN_CACHE_DIR", Path.home() / ".cache" / "plen"))


def executable(package: str, name: str) -> str:
    """The file `ros2 run package name` would start."""
    from ament_index_python.packages import get_package_prefix

    return str(Path(get_package_prefix(package)) / "lib" / package / name)


def blob_frames(n_frames: int, size_px: int, n_blobs: int, seed: int):
    """Frames of Gaussian blobs drifting across a dark mono8 image (a stand-in recording)."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(0, size_px, size=(n_blobs, 2))
    velocity = rng.normal(0, 2.0, size=(n_blobs, 2))
    yy, xx = np.mgrid[0:size_px, 0:size_px]
    for k in range(n_frames):
        frame = rng.normal(8.0, 2.0, size=(size_px, size_px))
        centres = (start + k * velocity) % size_px
        for cx, cy in centres:
            x0, x1 = int(max(cx - 6, 0)), int(min(cx + 7, size_px))
            y0, y1 = int(max(cy - 6, 0)), int(min(cy + 7, size_px))
            frame[y0:y1, x0:x1] += 200 * np.exp(-((xx[y0:y1, x0:x1] - cx) ** 2 + (yy[y0:y1, x0:x1] - cy) ** 2) / 4.0)
        yield np.clip(frame, 0, 255).astype(np.uint8)


def ensure_recording(n_frames: int, size_px: int, seed: int) -> Path:
    path = cache_dir() / f"demo_blobs_{n_frames}x{size_px}_{seed}"
    if (path / "metadata.yaml").is_file():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    store = typestore()
    partial = Path(tempfile.mkdtemp(dir=path.parent)) / "bag"
    period_ns = 10_000_000
    write_bag(partial, {TOPIC: "sensor_msgs/msg/Image"}, (
        (TOPIC, i * period_ns, image_bag_message(store, f, 1_000_000_000 + i * period_ns, "plen_camera_optical"))
        for i, f in enumerate(blob_frames(n_frames, size_px, 200, seed))))
    partial.rename(path)
    partial.parent.rmdir()
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="demo", description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=60, help="frames in the generated recording")
    parser.add_argument("--size-px", type=int, default=1024, help="frame width and height in pixels")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--source", help="replay this bag or image directory instead of the generated one")
    args = parser.parse_args(argv)

    source = Path(args.source) if args.source else ensure_recording(args.frames, args.size_px, args.seed)
    expected = None
    if not args.source:
        expected = [hashlib.sha256(np.frombuffer(typestore().deserialize_cdr(m.rawdata, m.msgtype).data,
                                                 np.uint8).tobytes()).hexdigest() for m in read_messages(source, [TOPIC])]
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "sink.jsonl"
        started = time.monotonic()
        sink = subprocess.Popen([executable("plen_driver", "frame_sink"), "--ros-args", "-p", f"log:={log}",
                                 "-p", "idle_timeout_s:=5.0"] + (["-p", f"expect:={len(expected)}"] if expected else []),
                                env=env, stdout=subprocess.PIPE, text=True)
        replay = subprocess.run([executable("plen_driver", "replay_node"), "--ros-args", "-p", f"source:={source}",
                                 "-p", "rate:=0.0"], env=env, capture_output=True, text=True)
        out, _ = sink.communicate(timeout=60)
        elapsed = time.monotonic() - started
        frames = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    print(f"demo: replayed {source}")
    print(out.strip())
    if replay.returncode != 0:
        print(replay.stderr, file=sys.stderr)
    if expected is not None:
        identical = [f["sha256"] for f in frames] == expected
        print(f"demo: {len(frames)}/{len(expected)} frames arrived, byte-identical and in order: {identical}; "
              f"{elapsed:.1f} s in all")
        return 0 if identical else 1
    return 0 if frames else 1


if __name__ == "__main__":
    raise SystemExit(main())
