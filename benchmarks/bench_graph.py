"""The live graph as processes: throughput with 1 and 2 locators, and a soak for memory growth.

    eval "$(./plen env 2>/dev/null)"
    python benchmarks/bench_graph.py scale [--particles 1000] [--frames 30] [--repeat 4]
    python benchmarks/bench_graph.py soak [--total 5000]

scale: replay (rate 0, flow-controlled by /plen/tracks) -> etc_node x N -> tracker_node on a
synthetic recording; frames/s from the first to the last TrackArray, and frames lost, against N
times the locator's compute-only rate (the same frames located in this process, one core, before
the graph runs); then each node's per-frame cost by stage (medians of the ``node_ms.*`` values
the nodes report on /diagnostics, see docs/interfaces.md) for every N.
soak: the same graph with one locator over ``--total`` frames (a short recording replayed in
passes); resident memory (RSS) of every process sampled each second; growth = last minute's
median minus the median of the minute after warm-up.
"""
from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

from plen_driver.demo import Probe, frames_replayed, probe_frames, spin_for, spin_until_first_frame, start_probe
from plen_driver.processes import NodeProcesses

TRACKS = "/plen/tracks"
TOPIC_IMAGES = "/plen/image_raw"


def make_recording(path: Path, particles: int, frames: int) -> Path:
    """Write (once) a synthetic bag recording of ``frames`` frames and return its directory."""
    from plen_driver.synth.recording import RecordingConfig, write_recording

    if not (path / "recording.yaml").exists():
        write_recording(path, RecordingConfig(preset="macro_f2.4", flow="vortex_ring", n_particles=particles,
                                              n_frames=frames, fps=30.0, seed=5, fmt="mcap"), jobs=os.cpu_count())
    return path


def rss_mb(pid: int) -> float:
    """Resident memory of process ``pid`` in MiB (NaN when /proc does not say)."""
    with open(f"/proc/{pid}/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def compute_only_ms(recording: Path) -> tuple[list[float], list[float]]:
    """Wall and CPU ms per frame of `EtcLocator.locate` on every frame of the recording, in this process."""
    from plen_locate.calibration import load_calibration
    from plen_locate.etc import EtcLocator
    from plen_locate.etc.method import load_white
    from plen_locate.sources import bag_frames

    locator = EtcLocator(load_calibration(recording / "calibration.yaml"), load_white([recording / "white.png"]))
    wall, cpu = [], []
    for frame in bag_frames(recording / "bag", TOPIC_IMAGES):
        started, started_cpu = time.perf_counter(), time.thread_time()
        locator.locate(frame.pixels)
        wall.append(1e3 * (time.perf_counter() - started))
        cpu.append(1e3 * (time.thread_time() - started_cpu))
    return wall[1:] or wall, cpu[1:] or cpu  # the first call pays one-off allocations


def stage_table(runs: dict[int, dict[str, dict[str, str]]]) -> list[str]:
    """Markdown rows of the nodes' ``node_ms.*`` medians (and processing_ms_median), per (N, node), from their last
    /diagnostics."""
    stages = ("read", "receive", "convert", "locate", "cloud", "publish", "beyond_locator", "dds_threads", "total")
    lines = ["| locator processes | node | " + " | ".join(stages) + " | processing_ms_median |",
             "| ---: | --- |" + " ---: |" * (len(stages) + 1)]
    for shards, diagnostics in runs.items():
        for name, values in sorted(diagnostics.items()):
            if "processing_ms_median" not in values:
                continue
            cells = [values.get(f"node_ms.{stage}", "") for stage in stages] + [values["processing_ms_median"]]
            lines.append(f"| {shards} | {name.lstrip('/')} | " + " | ".join(cells) + " |")
    return lines


def projection(located_ms: float, diagnostics: dict[str, dict[str, str]], shards: int, reference_ms: float,
               rate_hz: float = 180.0, frame_bytes: int = 2048 * 2048) -> list[str]:
    """What ``rate_hz`` frames/s need, from one run's measured per-frame costs (ms of CPU; markdown rows).

    ``located_ms`` is the compute-only locate CPU time of the run; ``diagnostics`` the last
    /diagnostics values of the run with ``shards`` locator processes (its etc_node, replay_node and
    tracker_node). A second column scales every cost by ``reference_ms / located_ms``: the costs on
    a core where the locator takes ``reference_ms`` (a quiet one; the shared machine's load slows
    every stage, assumed here by the same factor).
    """
    def value(node: str, key: str) -> float:
        found = [float(v[key]) for name, v in diagnostics.items() if node in name and key in v]
        return statistics.median(found) if found else float("nan")

    beyond = value("etc_node", "node_ms.beyond_locator") + value("etc_node", "node_ms.dds_threads")
    # receive and dds_threads are per located frame, and a node takes every shard's frames
    take = (value("etc_node", "node_ms.receive") + value("etc_node", "node_ms.dds_threads")) / shards
    replay = value("replay_node", "node_ms.total")
    tracker = value("tracker_node", "processing_ms_median")

    def needs(scale: float) -> list[str]:
        locator_cores = rate_hz * scale * (located_ms + beyond) / 1e3
        n = max(1, int(-(-locator_cores // 1)))
        fits = "fits" if scale * tracker * rate_hz < 1e3 else "does not fit"
        return [f"{locator_cores:.1f} cores: {n} locator processes",
                f"{n * rate_hz * scale * take * (n - 1) / n / 1e3:.2f} cores over the {n}",
                f"{rate_hz * scale * replay / 1e3:.2f} cores",
                f"{rate_hz * scale * tracker / 1e3:.2f} cores: {fits} one"]

    factor = reference_ms / located_ms
    rows = zip((f"locating ({located_ms:.1f} ms compute-only + {beyond:.1f} ms node cost per frame)",
                f"every locator taking every frame of the shared topic ({take:.2f} ms per frame it drops)",
                f"replay / camera publishing ({replay:.1f} ms per frame)",
                f"tracker, one process ({tracker:.1f} ms per frame, wall; the budget is {1e3 / rate_hz:.2f} ms)"),
               needs(1.0), needs(factor))
    lines = [f"| {rate_hz:.0f} frames/s, from the {shards}-locator run | at the measured costs | scaled by "
             f"{factor:.2f} (locate {reference_ms:.1f} ms) |", "| --- | --- | --- |"]
    lines += [f"| {label} | {measured} | {scaled} |" for label, measured, scaled in rows]
    disk = f"{rate_hz * frame_bytes / 1e6:.0f} MB/s ({rate_hz * frame_bytes * 3600 / 1e12:.2f} TB per hour)"
    lines.append(f"| recorder: raw frames to disk | {disk} | {disk} |")
    link = f"{rate_hz * frame_bytes * 8 / 1e9:.2f} Gbit/s in; the publisher sends one copy per subscribing host"
    lines.append(f"| each host receiving the frame topic over UDPv4 | {link} | {link} |")
    return lines


def run_graph(recording: Path, shards: int, repeat: int, results: Path, sample_rss: bool = False):
    """Replay ``recording`` through ``shards`` locators and the tracker; what the probe measured."""
    probe = Probe()
    node, executor = start_probe(probe)
    # replay waits for this subscriber too (wait_for_subscribers); dropped after the first frame, so that the
    # probe does not take every 4 MB frame from the graph it measures (frames in: replay's own count)
    frames_probe = probe_frames(node, probe)
    graph = NodeProcesses(dict(os.environ), results / "logs")
    rss: dict[str, list[tuple[float, float]]] = {}
    try:
        graph.start("plen_track", "tracker_node", params=dict(frame_period_s=1 / 30))
        for i in range(shards):
            graph.start("plen_locate", "etc_node", name=f"etc_node_{i}", params=dict(
                calibration_file=str(recording / "calibration.yaml"), white_images=str(recording / "white.png"),
                shard_index=i, shard_count=shards, shard_period_s=1 / 30, qos_depth=max(10, 4 * shards)))
        spin_for(executor, 3.0)
        replay = graph.start("plen_driver", "replay_node", params=dict(
            source=str(recording / "bag"), rate=0.0, repeat=repeat, wait_for_subscribers=shards + 1,
            flow_control_topic=TRACKS, max_in_flight=2 * shards + 2, flow_control_timeout_s=30.0))
        started = time.monotonic()
        next_sample = started
        while replay.poll() is None:
            frames_probe = spin_until_first_frame(executor, node, probe, frames_probe, 0.2)
            if sample_rss and time.monotonic() >= next_sample:
                next_sample += 1.0
                for name, proc, _ in graph.procs:
                    if proc.poll() is None:
                        rss.setdefault(name, []).append((time.monotonic() - started, rss_mb(proc.pid)))
        spin_for(executor, 1.0)  # replay's last /diagnostics (frames_out)
        spin_for(executor, 5.0, until=lambda: len(probe.tracks_arrival) >= frames_replayed(probe))
    finally:
        graph.stop_all()
        node.destroy_node()
        import rclpy
        rclpy.try_shutdown()
    arrivals = sorted(probe.tracks_arrival.values())
    fps = (len(arrivals) - 1) / (arrivals[-1] - arrivals[0]) if len(arrivals) > 1 else float("nan")
    return frames_replayed(probe), len(probe.tracks_arrival), fps, rss, probe.diagnostics


def main() -> None:
    """Run the scale or soak benchmark and print its table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("mode", choices=("scale", "soak"))
    parser.add_argument("--particles", type=int, default=1000)
    parser.add_argument("--frames", type=int, default=30, help="frames of the recording")
    parser.add_argument("--repeat", type=int, default=4, help="passes over it (scale)")
    parser.add_argument("--total", type=int, default=5000, help="frames through the graph (soak)")
    parser.add_argument("--reference-locate-ms", type=float, default=18.2,
                        help="locate time of a quiet core for the projection's scaled column (bench_etc_speed)")
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "plen_bench_graph")
    args = parser.parse_args()
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    with tempfile.TemporaryDirectory() as tmp:
        if args.mode == "scale":
            recording = make_recording(args.cache / f"rec_{args.particles}p_{args.frames}f", args.particles,
                                       args.frames)
            wall_ms, cpu_ms = (statistics.median(times) for times in compute_only_ms(recording))
            compute_fps = 1e3 / wall_ms
            print(f"graph throughput, {args.particles} particles/frame, {args.frames * args.repeat} frames, "
                  f"2048x2048 mono8, {os.cpu_count()} cores (load average {os.getloadavg()[0]:.1f}); compute-only: "
                  f"EtcLocator.locate {wall_ms:.1f} ms wall, {cpu_ms:.1f} ms CPU per frame (medians, in this "
                  f"process) = {compute_fps:.1f} frames/s")
            print("| locator processes | frames in | frames tracked | frames/s | N x compute-only frames/s | ratio |")
            print("| ---: | ---: | ---: | ---: | ---: | ---: |")
            stages = {}
            for shards in (1, 2):
                results = Path(tmp) / f"s{shards}"
                (results / "logs").mkdir(parents=True)
                sent, tracked, fps, _, stages[shards] = run_graph(recording, shards, args.repeat, results)
                print(f"| {shards} | {sent} | {tracked} | {fps:.2f} | {shards * compute_fps:.1f} | "
                      f"{fps / (shards * compute_fps):.2f} |", flush=True)
            print("\nper-frame cost by stage, ms of CPU time (medians over each node's last 200 frames, from "
                  "/diagnostics; processing_ms_median is wall time)")
            print("\n".join(stage_table(stages)))
            print()
            print("\n".join(projection(cpu_ms, stages[2], 2, args.reference_locate_ms)))
        else:
            recording = make_recording(args.cache / "rec_soak_100p_20f", 100, 20)
            results = Path(tmp) / "soak"
            (results / "logs").mkdir(parents=True)
            sent, tracked, fps, rss, _ = run_graph(recording, 1, args.total // 20, results, sample_rss=True)
            print(f"soak: {sent} frames replayed, {tracked} tracked, {fps:.1f} frames/s")
            print("| process | RSS after warm-up (MB) | RSS at the end (MB) | growth (MB) |")
            print("| --- | ---: | ---: | ---: |")
            for name, samples in sorted(rss.items()):
                values = [v for t, v in samples]
                early = statistics.median(values[10:70] or values)
                late = statistics.median(values[-60:])
                print(f"| {name} | {early:.1f} | {late:.1f} | {late - early:+.1f} |")


if __name__ == "__main__":
    main()
