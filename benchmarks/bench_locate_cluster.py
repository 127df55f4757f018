"""Offline location throughput: ``locate --jobs 1/2`` against ``locate --scheduler`` with 1/2 local dask workers.

    eval "$(./plen env 2>/dev/null)"
    python benchmarks/bench_locate_cluster.py [--frames 8] [--passes 10] [--particles 200] [--segment-frames 10]
                                              [--repeat 3]

A synthetic recording (``--frames`` of 2048x2048, macro_f2.4, vortex ring; rendered once into
``--cache``) is re-written ``--passes`` times over (new stamps) as a split recording of
``--segment-frames`` frames per segment, as `record` leaves it. Each run is one ``locate`` call
in this process over the whole recording, timed from call to return (each call also builds one
locator here to check its inputs): ``--jobs`` runs include starting their spawn pool (what a user
pays each time), the scheduler runs use a LocalCluster of one-thread worker processes started,
and warmed by one run, before timing (a cluster outlives its runs). Runs alternate between the
four set-ups round by round; medians over ``--repeat`` rounds. Every run's CSV is checked to be
the bytes of the first run.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import os
import statistics
import tempfile
import time
from pathlib import Path

TOPIC = "/plen/image_raw"


def make_recording(cache: Path, particles: int, frames: int, passes: int, segment_frames: int) -> tuple[Path, Path]:
    """The synthetic recording and its split copy in ``cache`` (each written once)."""
    from plen_driver.synth.recording import RecordingConfig, write_recording
    from plen_locate.bags import SegmentedBagWriter, read_messages

    simulated = cache / f"sim_{particles}p_{frames}f"
    if not (simulated / "recording.yaml").exists():
        write_recording(simulated, RecordingConfig(preset="macro_f2.4", flow="vortex_ring", n_particles=particles,
                                                   n_frames=frames, fps=30.0, seed=5, fmt="mcap"),
                        jobs=os.cpu_count() or 1)
    split = cache / f"split_{particles}p_{frames}f_{passes}x_{segment_frames}s"
    if not split.exists():
        messages = list(read_messages(simulated / "bag", [TOPIC]))
        with SegmentedBagWriter(split, max_segment_s=(segment_frames - 0.5) / 30.0) as writer:
            writer.add_topic(TOPIC, "sensor_msgs/msg/Image")
            for k in range(passes * len(messages)):  # the log times go on; the image stamps repeat
                writer.write(TOPIC, k * 1_000_000_000 // 30, messages[k % len(messages)].rawdata)
    return simulated, split


def run_locate(args: list[str]) -> tuple[float, int, str]:
    """Seconds of one ``locate`` call in this process, its exit status and stderr."""
    from plen_locate.locate_cli import main

    stderr = io.StringIO()
    started = time.perf_counter()
    with contextlib.redirect_stderr(stderr):
        status = main(args + ["--quiet"])
    return time.perf_counter() - started, status, stderr.getvalue()


def main() -> None:
    """Run the benchmark and print its table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=8, help="frames rendered")
    parser.add_argument("--passes", type=int, default=10, help="times the rendered frames are recorded over")
    parser.add_argument("--particles", type=int, default=200)
    parser.add_argument("--segment-frames", type=int, default=10)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "plen_bench_locate_cluster")
    options = parser.parse_args()

    from distributed import LocalCluster

    simulated, split = make_recording(options.cache, options.particles, options.frames, options.passes,
                                      options.segment_frames)
    n_frames = options.frames * options.passes
    n_segments = sum(1 for p in split.iterdir() if p.is_dir())
    out = Path(tempfile.mkdtemp(prefix="bench_locate_cluster_"))
    common = ["--calibration", str(simulated / "calibration.yaml"), "--white", str(simulated / "white.png"),
              "--bag", str(split)]
    reference = None
    times: dict[str, list[float]] = {}
    clusters = {n: LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0")
                for n in (1, 2)}
    try:
        setups = {"--jobs 1": ["--jobs", "1"], "--jobs 2": ["--jobs", "2"]}
        for n, cluster in clusters.items():
            setups[f"--scheduler, {n} worker(s)"] = ["--scheduler", cluster.scheduler_address]
            run_locate(common + ["-o", str(out / "warm.csv"), *setups[f"--scheduler, {n} worker(s)"]])
        for round_index in range(options.repeat):
            order = list(setups) if round_index % 2 == 0 else list(reversed(setups))
            for name in order:
                csv_path = out / f"{len(times.get(name, []))}_{name.replace(' ', '_').replace(',', '')}.csv"
                seconds, status, stderr = run_locate(common + ["-o", str(csv_path), *setups[name]])
                if status != 0:
                    raise SystemExit(f"{name}: exit {status}: {stderr}")
                reference = reference or csv_path.read_bytes()
                if csv_path.read_bytes() != reference:
                    raise SystemExit(f"{name}: the CSV differs from the first run's")
                times.setdefault(name, []).append(seconds)
                print(f"round {round_index + 1} {name}: {seconds:.2f} s", flush=True)
    finally:
        for cluster in clusters.values():
            cluster.close()
    base = statistics.median(times["--jobs 1"])
    print(f"\n{n_frames} frames of 2048x2048 px, {options.particles} particles, {n_segments} segments; "
          f"medians of {options.repeat} alternating rounds; CSV bytes identical in every run")
    print("| set-up | median s | frames/s | vs --jobs 1 |")
    print("| --- | --- | --- | --- |")
    for name, seconds in times.items():
        median = statistics.median(seconds)
        print(f"| {name} | {median:.2f} | {n_frames / median:.2f} | {base / median:.2f}x |")


if __name__ == "__main__":
    main()
