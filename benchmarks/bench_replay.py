"""Replay throughput: 2048x2048 mono8 frames from a bag into a subscriber process over DDS.

Prints, for each transport set-up, the median frames/s seen by the subscriber over several runs
and the frames lost (published - received). Run it inside the workspace environment:

    ./plen run plen_driver replay_node --help >/dev/null; eval "$(./plen env 2>/dev/null)"
    python benchmarks/bench_replay.py [--frames 200] [--runs 3]
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from plen_locate.bags import image_bag_message, typestore, write_bag

TOPIC = "/plen/image_raw"


def exe(package: str, name: str) -> str:
    """The installed executable ``name`` of ``package`` (as `ros2 run` finds it)."""
    from ament_index_python.packages import get_package_prefix
    return str(Path(get_package_prefix(package)) / "lib" / package / name)


def make_bag(path: Path, n_frames: int) -> None:
    """A bag of ``n_frames`` 2048x2048 mono8 frames at 200 Hz stamps."""
    rng = np.random.default_rng(0)
    store = typestore()
    frames = [rng.integers(0, 255, (2048, 2048), dtype=np.uint8) for _ in range(8)]
    write_bag(path, {TOPIC: "sensor_msgs/msg/Image"}, (
        (TOPIC, i * 5_000_000, image_bag_message(store, frames[i % 8], 10**9 + i * 5_000_000, "plen_camera_optical"))
        for i in range(n_frames)))


def one_run(bag: Path, n_frames: int, env: dict, tmp: Path, depth: int) -> tuple[float, int]:
    """Replay the bag into frame_sink once; (seconds, frames received)."""
    log = tmp / "sink.jsonl"
    sink = subprocess.Popen([exe("plen_driver", "frame_sink"), "--ros-args", "-p", f"expect:={n_frames}",
                             "-p", "idle_timeout_s:=5.0", "-p", f"log:={log}"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    subprocess.run([exe("plen_driver", "replay_node"), "--ros-args", "-p", f"source:={bag}", "-p", "rate:=0.0",
                    "-p", f"qos_depth:={depth}"], env=env, check=True, capture_output=True)
    out, _ = sink.communicate(timeout=120)
    received = len(log.read_text().splitlines())
    rate = float(out.strip().split(",")[-1].split()[0])
    return rate, n_frames - received


def main() -> None:
    """Run the replay benchmark and print its table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    profile = Path(exe("plen_driver", "replay_node")).parents[2] / "share/plen_driver/config/fastdds_large_frames.xml"
    setups = {
        "plen XML profile (64 MB SHM), depth 20": ({"FASTDDS_DEFAULT_PROFILES_FILE": str(profile)}, 20),
        "Fast DDS builtin transports, depth 20": ({"FASTDDS_DEFAULT_PROFILES_FILE": ""}, 20),
        "plen XML profile, depth 10": ({"FASTDDS_DEFAULT_PROFILES_FILE": str(profile)}, 10),
    }
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        make_bag(tmp / "bag", args.frames)
        print(f"replay of {args.frames} frames 2048x2048 mono8 ({args.frames * 4.19:.0f} MB) from MCAP into a "
              f"subscriber process, rate:=0.0, {args.runs} runs each")
        print("| set-up | median frames/s | min | max | frames lost (all runs) |")
        print("| --- | ---: | ---: | ---: | ---: |")
        for domain, (name, (extra, depth)) in enumerate(setups.items(), start=150):
            env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", **extra)
            if not extra.get("FASTDDS_DEFAULT_PROFILES_FILE", "x"):
                env.pop("FASTDDS_DEFAULT_PROFILES_FILE")
            results = [one_run(tmp / "bag", args.frames, env, tmp, depth) for _ in range(args.runs)]
            rates = [r for r, _ in results]
            print(f"| {name} | {statistics.median(rates):.1f} | {min(rates):.1f} | {max(rates):.1f} | "
                  f"{sum(lost for _, lost in results)} |")


if __name__ == "__main__":
    main()
