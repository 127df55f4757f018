"""demo: the live plen graph end to end on a built-in synthetic recording.

Runs, as separate processes over DDS: replay_node -> etc_node (x shards) -> tracker_node, and
the recorder writing raw frames, particles and tracks to one bag. Replay is flow-controlled by
/plen/tracks, so no frame is lost however slow a stage is. With ``--live`` it behaves like a
camera instead: frames go out at the recording's rate whether or not the graph keeps up, a
locator that falls behind skips the oldest frames of its shard (counted, announced on
/plen/skipped_frames, bridged by the tracker) and the summary's ``frames_lost`` counts the
frames that vanished without any count. At the end it prints a summary
(frames in and out at every stage, particles per frame, tracks, throughput, camera-to-tracks
latency, accuracy against the recording's ground truth) and writes track views and velocity
histograms as PNG.

The built-in recording (vortex ring, f/2.4 preset) is generated once and cached in
$PLEN_CACHE_DIR (./plen sets it to .cache/). With ``--source`` it runs on your own bag or image
directory and calibration instead (accuracy needs ``--truth``).
"""
from __future__ import annotations

import argparse
import math
import os
import shutil
import struct
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from plen_driver.processes import NodeProcesses
from plen_driver.synth.flows import FLOW_NAMES
from plen_locate import topics
from plen_locate.presets import PRESETS
from plen_locate.settings import add_options, check_settings, config_from_options, setting

NS_PER_S = 1_000_000_000
#: frames of its shard a live locator keeps waiting (etc_node max_waiting_frames): one, the newest, so that
#: the camera-to-tracks latency stays within about two locator steps
LIVE_MAX_WAITING_FRAMES = 1
#: seconds of frames (of every shard: each locator receives them all) the DDS queue in front of a live locator
#: holds while it works: a step on a loaded machine, or its slow first frame, must not overflow it unseen
LIVE_QUEUE_S = 1.0
#: subscribers of the particle clouds: the tracker, the recorder and this process's probe. Each locator
#: subscribes its frames only once all three are matched (etc_node wait_for_subscribers): on a loaded
#: machine a locator's publisher matched the tracker only after its first 4 clouds had gone out
CLOUD_SUBSCRIBERS = 3


@dataclass(frozen=True)
class DemoConfig:
    """The demo's own settings (its options; the built-in recording and the graph), each declared once."""

    frames: int = setting(60, "Frames of the built-in recording (2 s at 30 fps: a quick first run).", minimum=1)
    particles: int = setting(400, "Particles of the built-in recording.", minimum=0)
    fps: float = setting(30.0, "Frame rate of the built-in recording (with --source: of the source, for the "
                         "sharding).", minimum=0.0, exclusive_minimum=True, unit="Hz")
    flow: str = setting("vortex_ring", "Flow of the built-in recording.", choices=FLOW_NAMES)
    preset: str = setting("macro_f2.4", "Camera preset of the built-in recording.", choices=tuple(sorted(PRESETS)))
    seed: int = setting(1, "Random seed of the built-in recording.", minimum=0)
    shards: int = setting(1, "etc_node processes sharing the frames.", minimum=1, maximum=1024)
    live: bool = setting(False, "Like a camera: replay at the recording's rate without waiting for the graph; "
                         "locators skip, count and announce the frames they cannot keep up with.")
    rate: float = setting(1.0, "With --live: replay speed relative to the recording (0.5 = a camera at half the "
                          "recording's frame rate watching a flow half as fast: the same motion per frame).",
                          minimum=0.0, exclusive_minimum=True, maximum=1000.0)
    timeout_s: float = setting(600.0, "Give up after this long.", minimum=0.0, exclusive_minimum=True)

    def __post_init__(self) -> None:
        check_settings(self)


def cache_dir() -> Path:
    """Where generated recordings are kept: $PLEN_CACHE_DIR, else ~/.cache/plen."""
    return Path(os.environ.get("PLEN_CACHE_DIR", Path.home() / ".cache" / "plen"))


def ensure_recording(args) -> Path:
    """The cached synthetic recording for these options (generated on first use)."""
    from plen_driver.synth.recording import RecordingConfig, write_recording

    name = f"demo_{args.flow}_{args.preset}_{args.particles}p_{args.frames}f_{args.fps:g}fps_seed{args.seed}"
    path = cache_dir() / name
    if (path / "recording.yaml").is_file():
        return path
    partial = path.with_name(path.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    config = RecordingConfig(preset=args.preset, flow=args.flow, n_particles=args.particles, n_frames=args.frames,
                             fps=args.fps, seed=args.seed, fmt="mcap", bit_depth=8)
    started = time.monotonic()

    def progress(done: int, total: int) -> None:
        if done == total or done % 10 == 0:
            print(f"\rdemo: generating the recording (once): {done}/{total} frames, "
                  f"{time.monotonic() - started:.0f} s", end="", file=sys.stderr, flush=True)

    write_recording(partial, config, progress=progress, jobs=os.cpu_count() or 1)
    print(file=sys.stderr)
    partial.rename(path)
    return path


def header_stamp_ns(data: bytes) -> int:
    """Stamp of a serialized message that starts with std_msgs/Header (CDR, either byte order)."""
    order = "<" if data[1] == 1 else ">"
    sec, nanosec = struct.unpack_from(order + "iI", data, 4)
    return sec * NS_PER_S + nanosec


@dataclass
class Probe:
    """What the demo process sees on the topics: arrival times by stamp, last diagnostics."""

    image_arrival: dict[int, float] = field(default_factory=dict)
    tracks_arrival: dict[int, float] = field(default_factory=dict)
    skipped_stamps: set[int] = field(default_factory=set)
    particles_seen: int = 0
    diagnostics: dict[str, dict[str, str]] = field(default_factory=dict)


def start_probe(probe: Probe):
    """A node in this process that fills ``probe``; returns (node, executor).

    Its /plen/image_raw subscription comes later (`probe_frames`): replay waits for it.
    """
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Header

    from plen_locate.common.qos import SKIPPED_FRAMES_DEPTH, data_qos, diagnostics_qos
    from plen_msgs.msg import TrackArray

    rclpy.init()
    node = Node("demo_probe")

    def on_tracks(data: bytes) -> None:
        probe.tracks_arrival.setdefault(header_stamp_ns(data), time.monotonic())

    def on_particles(_data: bytes) -> None:
        probe.particles_seen += 1

    def on_diagnostics(msg) -> None:
        for status in msg.status:
            probe.diagnostics[status.name] = {kv.key: kv.value for kv in status.values}

    node.create_subscription(TrackArray, topics.TRACKS, on_tracks, data_qos(100), raw=True)
    node.create_subscription(PointCloud2, topics.PARTICLES, on_particles, data_qos(100), raw=True)
    node.create_subscription(Header, topics.SKIPPED_FRAMES, lambda data: probe.skipped_stamps.add(
        header_stamp_ns(data)), data_qos(SKIPPED_FRAMES_DEPTH), raw=True)
    node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, on_diagnostics, diagnostics_qos())
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    return node, executor


def clouds_reach_the_tracker(node, probe: Probe, shards: int) -> bool:
    """Whether the tracker's reader (its /diagnostics) and this probe's have matched the ``shards`` locators.

    A locator's own matched count (etc_node ``wait_for_subscribers``) is the writer's side of discovery;
    a reader matches the writer on its own, and clouds sent before it has are resent only once it has:
    the first frames of a run, seconds late (seen: 250 ms in the tracking stage at the first frame).
    """
    tracker = probe.diagnostics.get("/tracker_node", {})
    probe_reader = next(s for s in node.subscriptions if s.topic_name == topics.PARTICLES)
    return int(tracker.get("matched_cloud_publishers", 0)) >= shards and probe_reader.get_publisher_count() >= shards


def probe_frames(node, probe: Probe):
    """Subscribe ``node`` to /plen/image_raw, recording each frame's arrival in ``probe``; the subscription.

    Replay's first frame waits for it (replay_node ``wait_for_subscribers``), which subscribes only when
    the clouds' readers are matched (`clouds_reach_the_tracker`). Live it is dropped after the first
    frame (`spin_until_first_frame`).
    """
    from sensor_msgs.msg import Image

    from plen_locate.common.qos import data_qos
    from plen_locate.common.rcl_serialized import subscribe_serialized

    def on_image(data: memoryview, _received_ns: int) -> None:
        probe.image_arrival.setdefault(header_stamp_ns(data), time.monotonic())

    # the probe is one more subscriber of every 4 MB frame: taken by rcl into a reused buffer, read only for its stamp
    return subscribe_serialized(node, Image, topics.IMAGE_RAW, data_qos(50), on_image)


def spin_until_first_frame(executor, node, probe: Probe, subscription, seconds: float):
    """`spin_for` ``seconds``, dropping the probe's frame subscription as soon as its first frame came.

    ``subscription``: `probe_frames`' (None: nothing to drop, a plain spin). Returns it, or None once
    dropped. The frames' publication is then replay's own (its schedule, its count): the probe would be
    one more subscriber of every 4 MB frame, loading the graph it measures.
    """
    def first_frame() -> bool:
        return subscription is not None and bool(probe.image_arrival)

    spin_for(executor, seconds, until=first_frame)
    if not first_frame():
        return subscription
    node.remove_waitable(subscription)
    node.destroy_subscription(subscription.subscription)
    return None


def spin_for(executor, seconds: float, until=lambda: False) -> bool:
    """Spin ``executor`` for up to ``seconds``, until ``until()``; returns ``until()``."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if until():
            return True
        executor.spin_once(timeout_sec=0.05)
    return until()


def percentile_ms(values: list[float], q: float) -> float:
    """The ``q`` percentile of durations in seconds, in ms (NaN for none)."""
    return float(np.percentile(values, q) * 1e3) if values else float("nan")


def camera_to_tracks_s(probe: Probe, live_rate: float | None = None) -> list[float]:
    """Seconds from each tracked frame's publication to its tracks' arrival at the probe.

    Flow-controlled, a frame's publication is taken as its arrival at the probe. Live, the
    frame is due when a camera would have taken it: replay's schedule (`replay_schedule`),
    whether or not replay, on a loaded machine, sent it late; the probe then takes only the first
    frame (`spin_until_first_frame`). Without replay's schedule, nothing (a line on stderr).
    """
    published = replay_schedule(probe, live_rate) if live_rate else probe.image_arrival.get
    if published is None:
        print("demo: replay_node reported no schedule on /diagnostics: no camera-to-tracks latency", file=sys.stderr)
        return []
    return [t - published(s) for s, t in probe.tracks_arrival.items() if published(s) is not None]


def replay_schedule(probe: Probe, live_rate: float):
    """stamp ns -> when replay_node had that frame due (s, time.monotonic), from its /diagnostics; None without.

    Replay reports its pacing origin (``schedule_origin_monotonic_ns``, ``schedule_origin_stamp_ns``);
    at ``live_rate`` x the recording's speed the frame of stamp s is due (s - origin stamp) / rate later.
    CLOCK_MONOTONIC is one clock for the processes of a host: the demo runs replay on its own.
    """
    replay = probe.diagnostics.get("/replay_node", {})
    try:
        origin_s = int(replay["schedule_origin_monotonic_ns"]) / NS_PER_S
        origin_stamp_ns = int(replay["schedule_origin_stamp_ns"])
    except (KeyError, ValueError):
        return None
    return lambda stamp_ns: origin_s + (stamp_ns - origin_stamp_ns) / (live_rate * NS_PER_S)


def publication_time(arrivals: dict[int, float], live_rate: float | None = None):
    """stamp ns -> when replay published that frame (s, on the clock of ``arrivals``), None where unknown.

    ``arrivals``: stamp -> when a subscriber got the frame. Flow-controlled (``live_rate`` None),
    that arrival; live, the recording's stamps over ``live_rate`` anchored at the least delayed
    arrival (`demo_report.latency_by_stage`: on the recorder's clock, the system clock, where
    replay's schedule, `replay_schedule`, is on the monotonic one).
    """
    if not live_rate or not arrivals:
        return arrivals.get
    first = min(arrivals)
    t0 = min(t - (s - first) / (live_rate * NS_PER_S) for s, t in arrivals.items())
    return lambda stamp_ns: t0 + (stamp_ns - first) / (live_rate * NS_PER_S)


def frames_replayed(probe: Probe) -> int:
    """Frames replay_node published: its own count (/diagnostics), or the probe's if that saw more.

    Flow-controlled, the probe is one more subscriber of the frames, as starved as any on a loaded
    machine: the frames it missed were still published, and must be tracked or skipped like the
    others. Live, the probe takes only the first frame: replay's count.
    """
    published = int(probe.diagnostics.get("/replay_node", {}).get("frames_out", 0))
    return max(published, len(probe.image_arrival))


def frames_lost(probe: Probe) -> int:
    """Frames replayed that were neither tracked nor counted as skipped by any stage.

    Locators announce each frame they skip by stamp (/plen/skipped_frames); the tracker counts the
    clouds it refuses (late, duplicate, malformed) on /diagnostics: those count as skipped too.
    A frame no locator ever received (a DDS queue overflowing) is lost, whoever else saw it.
    """
    accounted = set(probe.tracks_arrival) | probe.skipped_stamps
    tracker = probe.diagnostics.get("/tracker_node", {})
    refused_clouds = (int(tracker.get("skipped_total", 0)) - int(tracker.get("skipped.nan_rows", 0))
                      - int(tracker.get("skipped.gap_frames", 0)))
    return max(0, frames_replayed(probe) - len(accounted) - refused_clouds)


def live_queue_depth(args) -> int:
    """Depth of the frame queues of a live run (``LIVE_QUEUE_S`` of frames; at least 10, 4 per locator)."""
    return max(10, 4 * args.shards, math.ceil(args.fps * args.rate * LIVE_QUEUE_S) if args.live else 0)


def reorder_depth_frames(shards: int) -> int:
    """The tracker's reorder depth for ``shards`` locators: each publishes its shard's clouds in stamp order
    (and skips by announcement), so a cloud arrives at most ``shards - 1`` frames ahead of an earlier one.

    A deeper buffer only holds frames back: the first frame of a run waits until the buffer is
    full (nothing can tell it no earlier frame is coming), ``depth`` frame periods on top of its
    latency (133 ms at the tracker's default 4 and 30 frames/s; 33 ms with 2 shards here).
    """
    return max(0, shards - 1)


def replay_params(args, source: Path) -> dict:
    """replay_node's parameters: flow-controlled by /plen/tracks, or (``--live``) at the recording's rate."""
    params = dict(source=str(source), stamps="source",  # the stamps ground_truth.csv has, also for image files
                  wait_for_subscribers=args.shards + 2)
    if args.live:  # a camera: no waiting for the graph; its reliable writer keeps what a starved reader
        # (the recorder) has not yet acknowledged for as long as the readers' queues hold frames
        return dict(params, rate=args.rate, fps=args.fps, qos_depth=live_queue_depth(args))
    return dict(params, rate=0.0, flow_control_topic=topics.TRACKS, max_in_flight=2 * args.shards + 2,
                flow_control_timeout_s=30.0)


def children_cpu_s() -> float:
    """CPU seconds (user + system) of this process's finished child processes."""
    import resource

    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def main(argv: list[str] | None = None) -> int:
    """Run ``demo`` with the command line ``argv`` (default: sys.argv); returns the exit status."""
    parser = argparse.ArgumentParser(prog="demo", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_options(parser, DemoConfig)
    parser.add_argument("--source", type=Path, help="your own bag or image directory instead")
    parser.add_argument("--calibration", type=Path, help="calibration file for --source")
    parser.add_argument("--white", type=Path, help="white image for --source")
    parser.add_argument("--truth", type=Path, help="ground_truth.csv for --source (accuracy)")
    parser.add_argument("-o", "--output", type=Path, default=Path("results") / "demo", help="results directory")
    parser.add_argument("--prepare", action="store_true", help="only generate the built-in recording (if not "
                        "cached) and exit: ./plen demo runs this beside its build")
    args = parser.parse_args(argv)
    try:
        config_from_options(args, DemoConfig)
    except ValueError as error:
        parser.error(str(error))
    if args.prepare:
        if not args.source:
            ensure_recording(args)
        return 0

    if args.source:
        if not (args.calibration and args.white):
            parser.error("--source needs --calibration and --white")
        source, calibration, white, truth = args.source, args.calibration, args.white, args.truth
        fps = args.fps
    else:
        recording = ensure_recording(args)
        source, calibration = recording / "bag", recording / "calibration.yaml"
        white, truth, fps = recording / "white.png", recording / "ground_truth.csv", args.fps
    results = args.output
    if results.exists():
        shutil.rmtree(results)
    (results / "logs").mkdir(parents=True)
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.update(env)

    probe = Probe()
    node, executor = start_probe(probe)
    graph = NodeProcesses(env, results / "logs")
    bag_dir = results / "recording"
    n_frames = None
    started = None
    graph_started, cpu_before_graph = time.monotonic(), children_cpu_s()  # ./plen's set-up ran in this process
    try:
        graph.start("plen_driver", "record", name="record", params=dict(
            output=str(bag_dir), topics=f"[{','.join(topics.RECORDED_BY_DEFAULT)}]", max_segment_mb=256.0))
        graph.start("plen_track", "tracker_node", name="tracker_node", params=dict(
            frame_period_s=1.0 / fps, reorder_depth_frames=reorder_depth_frames(args.shards)))
        depth = live_queue_depth(args)
        for index in range(args.shards):
            graph.start("plen_locate", "etc_node", name=f"etc_node_{index}", params=dict(
                calibration_file=str(calibration), white_images=str(white), shard_index=index,
                shard_count=args.shards, shard_period_s=1.0 / fps, qos_depth=depth,
                max_waiting_frames=LIVE_MAX_WAITING_FRAMES if args.live else 0, wait_for_subscribers=CLOUD_SUBSCRIBERS))
        # every process starts at once; replay's first frame waits for its shards + 2 subscribers: the
        # locators (subscribed once their kernels are loaded and their clouds' subscribers are matched), the
        # recorder and this probe, which subscribes only when the tracker and the recorder listen for the first cloud
        replay = graph.start("plen_driver", "replay_node", name="replay_node", params=replay_params(args, source))
        spin_for(executor, 60.0, until=lambda: node.count_subscribers(topics.PARTICLES) >= CLOUD_SUBSCRIBERS)
        if not spin_for(executor, 60.0, until=lambda: clouds_reach_the_tracker(node, probe, args.shards)):
            print("demo: the tracker and this probe have not matched every locator's clouds after 60 s; "
                  "going on (the first frames may arrive late)", file=sys.stderr)
        frames = probe_frames(node, probe)
        # flow-controlled, every frame's arrival at the probe is its publication: the subscription stays
        to_drop = frames if args.live else None
        started = time.monotonic()
        print(f"demo: running the graph on {source} ({args.shards} locator process(es)"
              f"{', live at ' + format(fps * args.rate, 'g') + ' frames/s' if args.live else ''}); logs in "
              f"{results / 'logs'}")
        last_report = 0.0
        while replay.poll() is None and time.monotonic() - started < args.timeout_s:
            # live, the probe takes frames only until replay has begun (`camera_to_tracks_s`)
            to_drop = spin_until_first_frame(executor, node, probe, to_drop, 0.5)
            for name, proc, log in graph.procs:
                if proc is not replay and proc.poll() is not None:
                    raise RuntimeError(f"{name} stopped; see {log}")
            if time.monotonic() - last_report > 5:
                last_report = time.monotonic()
                print(f"demo: {frames_replayed(probe)} frames replayed, {len(probe.tracks_arrival)} tracked, "
                      f"{len(probe.skipped_stamps)} skipped", flush=True)
        spin_for(executor, 0.5)  # replay's last diagnostics (frames_out)
        n_frames = frames_replayed(probe)
        spin_for(executor, 10.0, until=lambda: len(probe.tracks_arrival.keys() | probe.skipped_stamps) >= n_frames)
        elapsed = max(probe.tracks_arrival.values(), default=time.monotonic()) - started
        spin_for(executor, 2.0)  # the last diagnostics and the recorder's queue
    finally:
        graph.stop_all(last="record")  # the recorder last, so that it writes everything
        node.destroy_node()
        import rclpy
        rclpy.try_shutdown()
    # the node processes' CPU time: on a shared machine their wall time says as much about the neighbours
    print(f"demo: the graph ran {time.monotonic() - graph_started:.0f} s (start-up to stop), "
          f"{children_cpu_s() - cpu_before_graph:.0f} s CPU in its {len(graph.procs)} node processes ("
          + ", ".join(f"{name} {cpu:.1f} s" for name, cpu in graph.cpu_s.items()) + ")", file=sys.stderr)
    if n_frames is None:
        return 1
    from plen_driver.demo_report import write_report

    latencies = camera_to_tracks_s(probe, args.rate if args.live else None)
    live = {
        "frames_replayed": frames_replayed(probe),
        "frames_tracked": len(probe.tracks_arrival),
        "frames_skipped": len(probe.skipped_stamps),  # announced by the locators, bridged by the tracker
        "frames_lost": frames_lost(probe),
        "particle_clouds": probe.particles_seen,
        "elapsed_s": elapsed,
        # from starting the first node process to the first /plen/tracks message (start-up included)
        "first_track_s": (min(probe.tracks_arrival.values()) - graph_started if probe.tracks_arrival
                          else float("nan")),
        "throughput_fps": len(probe.tracks_arrival) / elapsed if elapsed > 0 else float("nan"),
        "latency_p50_ms": percentile_ms(latencies, 50),
        "latency_p99_ms": percentile_ms(latencies, 99),
        "diagnostics": probe.diagnostics,
    }
    report_started = time.monotonic()
    status = write_report(results, bag_dir, live, truth, fps, args.live, args.rate)
    print(f"demo: summary and figures {time.monotonic() - report_started:.0f} s", file=sys.stderr)
    return status


if __name__ == "__main__":
    raise SystemExit(main())
