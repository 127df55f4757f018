"""Live mode over DDS: replay at a rate the locator cannot follow, like a camera (#17.3).

replay_node (rate 1, no flow control) -> etc_node (max_waiting_frames 1) -> tracker_node, and
the recorder. Every replayed frame is either tracked or skipped by name (announced on
/plen/skipped_frames, counted on /diagnostics), none vanishes; the recorder writes every raw
frame; the tracker bridges the skipped frames (tracks keep their ids across them); latency
stays bounded.
"""
from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from conftest import collected_diagnostics, diagnostic_values, spin_until, spinning_node
from etc_synthetic import particles_in_view, small_setup, write_calibration_and_white

REPO = Path(__file__).resolve().parents[1]
FPS = 400.0  # frames/s: far more than etc_node locates on 512 px frames on any machine here
FRAMES, PASSES = 30, 3


def write_moving_frames(directory: Path, tmp_path: Path) -> tuple[Path, Path]:
    """``FRAMES`` PNG frames of 25 particles drifting 0.01 mm/frame; returns (calibration, white)."""
    from plen_driver.synth.truth import Particles

    setup = small_setup("macro_f2.4", size_px=512)
    rng = np.random.default_rng(17)
    calibration, white = write_calibration_and_white(setup, tmp_path, rng)
    start = particles_in_view(setup, 25, rng)
    directory.mkdir()
    for k in range(FRAMES):
        moved = Particles(start.ids, start.xyz_mm + k * np.array([0.01, 0.005, 0.0]), start.diameter_mm)
        cv2.imwrite(str(directory / f"{k:03d}.png"), setup.camera.render(moved, rng, frame_index=k).image)
    return calibration, white


def test_a_locator_behind_a_live_source_skips_counts_and_the_tracker_bridges(nodes, rclpy_context, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import Image, PointCloud2
    from std_msgs.msg import Header

    from plen_driver.demo import header_stamp_ns
    from plen_locate import topics
    from plen_locate.bags import read_messages
    from plen_locate.common.qos import SKIPPED_FRAMES_DEPTH, data_qos, diagnostics_qos
    from plen_locate.common.stamps import stamp_to_ns
    from plen_msgs.msg import TrackArray

    frames = tmp_path / "frames"
    calibration, white = write_moving_frames(frames, tmp_path)
    record_dir = tmp_path / "recording"
    record = nodes.start("plen_driver", "record", params=dict(output=str(record_dir), topics=f"[{topics.IMAGE_RAW}]"))
    tracker = nodes.start("plen_track", "tracker_node", params=dict(frame_period_s=1.0 / FPS))
    locator = nodes.start("plen_locate", "etc_node", ros_args=(
        "--params-file", str(REPO / "ros2_ws/src/plen_locate/config/etc_node.yaml"),
        "-p", f"calibration_file:={calibration}", "-p", f"white_images:={white}", "-p", "max_waiting_frames:=1",
        "-p", "qos_depth:=200"))  # the DDS queue must hold what arrives during one (slow) locator step: 0.5 s here
    node, executor = spinning_node(rclpy_context, "live_probe")
    images, tracks, skipped, diagnostics = {}, {}, set(), {}
    node.create_subscription(Image, topics.IMAGE_RAW, lambda d: images.setdefault(header_stamp_ns(d), time.monotonic()),
                             data_qos(500), raw=True)
    node.create_subscription(Header, topics.SKIPPED_FRAMES, lambda m: skipped.add(stamp_to_ns(m.stamp)),
                             data_qos(SKIPPED_FRAMES_DEPTH))

    def on_tracks(msg):
        tracks[stamp_to_ns(msg.header.stamp)] = (time.monotonic(), {t.id for t in msg.tracks})

    def on_diagnostics(msg):
        for status in msg.status:
            diagnostics[status.name] = {kv.key: kv.value for kv in status.values}

    node.create_subscription(TrackArray, topics.TRACKS, on_tracks, data_qos(500))
    clouds = set()  # what the locator published: tells a frame lost before it from one lost after it
    node.create_subscription(PointCloud2, topics.PARTICLES, lambda d: clouds.add(header_stamp_ns(d)),
                             data_qos(500), raw=True)
    node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, on_diagnostics, diagnostics_qos())
    assert spin_until(node, lambda: node.count_publishers(topics.PARTICLES) >= 1
                      and node.count_subscribers(topics.IMAGE_RAW) >= 2, 60.0, executor), nodes.log_of(locator)
    replay = nodes.start("plen_driver", "replay_node", params=dict(
        source=str(frames), fps=FPS, rate=1.0, repeat=PASSES, wait_for_subscribers=3,
        qos_depth=100))  # 0.25 s of frames kept for a subscriber (this probe) starved by a loaded machine
    assert spin_until(node, lambda: replay.poll() is not None, 60.0, executor), nodes.log_of(replay)
    n = FRAMES * PASSES
    spin_until(node, lambda: len(tracks.keys() | skipped) >= n, 20.0, executor)
    spin_until(node, lambda: False, 2.5, executor)  # the last diagnostics
    logs = "\n".join(nodes.log_of(p)[-2000:] for p in (replay, locator, tracker))

    assert len(images) == n, logs
    assert skipped, "the locator kept up with 400 frames/s: nothing was skipped, nothing tested"
    assert not (skipped & tracks.keys())
    unaccounted = images.keys() - tracks.keys() - skipped
    frame_index = {stamp: k for k, stamp in enumerate(sorted(images))}
    assert not unaccounted and tracks.keys() | skipped == images.keys(), (  # frames_lost 0
        "frames neither tracked nor skipped (index, published by the locator):",
        [(frame_index[s], s in clouds) for s in sorted(unaccounted)], diagnostics, logs)
    locator_values, tracker_values = diagnostics["/etc_node"], diagnostics["/tracker_node"]
    assert locator_values["skipped.behind"] == str(len(skipped)) == locator_values["skipped_total"], locator_values
    assert int(locator_values["frames_in"]) == int(locator_values["frames_out"]) + len(skipped) == n
    assert locator_values["lost_upstream"] == "0", locator_values
    assert tracker_values["bridged_frames"] == str(len(skipped)), tracker_values
    assert "skipped.gap_frames" not in tracker_values, tracker_values

    # bounded latency: with one frame waiting, a frame waits for at most the one being located, plus the time
    # the process is not scheduled. Timed by the locator itself: this probe's own arrival times lag by up to
    # ~0.5 s on a loaded machine (tracks came before their frames). The failure this guards against, a queue
    # of the n frames, makes the last of them wait about n steps (3.5 s at 42 ms); the bound allows a quarter
    # of that for descheduling, since on a 2-core CI host running other tests beside this graph a frame waited
    # 184 ms behind 42 ms steps (stop 23), over the 2 steps + 100 ms once asserted here
    waited_ms, step_ms = float(locator_values["waited_ms_max"]), float(locator_values["step_ms_max"])
    assert 0 <= waited_ms <= 2 * step_ms + max(100.0, n * step_ms / 4), locator_values

    # replay's schedule (the demo's start of each frame's latency) is on the probe's clock: no frame arrives
    # before it is due, and the least delayed arrives within a second (a clock or rate mixed up would be off
    # by hours, or by a growing share of the 0.2 s run)
    replay_values = diagnostics["/replay_node"]
    origin_s = int(replay_values["schedule_origin_monotonic_ns"]) / 1e9
    origin_stamp_ns = int(replay_values["schedule_origin_stamp_ns"])
    delays_s = [arrived - (origin_s + (stamp - origin_stamp_ns) / 1e9) for stamp, arrived in images.items()]
    assert 0 < min(delays_s) < 1.0, (min(delays_s), replay_values)

    nodes.stop(record)
    recorded = sum(1 for m in read_messages(record_dir) if m.topic == topics.IMAGE_RAW)
    assert recorded == n, nodes.log_of(record)  # the recording loses nothing
    node.destroy_node()


def test_the_tracker_bridges_announced_frames_whether_the_notice_comes_before_or_after_the_next_cloud(
        nodes, rclpy_context):
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Header

    from plen_locate import topics
    from plen_locate.common.clouds import PARTICLE_DTYPE, array_to_cloud
    from plen_locate.common.qos import data_qos
    from plen_locate.common.stamps import ns_to_stamp, stamp_to_ns
    from plen_msgs.msg import TrackArray

    period_ns = 50_000_000
    proc = nodes.start("plen_track", "tracker_node", params=dict(frame_period_s=period_ns / 1e9))
    node, executor = spinning_node(rclpy_context, "skipping_locator")
    clouds = node.create_publisher(PointCloud2, topics.PARTICLES, data_qos(50))
    notices = node.create_publisher(Header, topics.SKIPPED_FRAMES, data_qos(50))
    tracks = {}
    node.create_subscription(TrackArray, topics.TRACKS, lambda m: tracks.setdefault(
        stamp_to_ns(m.header.stamp), {t.id for t in m.tracks if t.n_frames >= 4}), data_qos(100))
    diagnostics = collected_diagnostics(node)
    assert spin_until(node, lambda: clouds.get_subscription_count() > 0 and notices.get_subscription_count() > 0,
                      30.0, executor), nodes.log_of(proc)
    spin_until(node, lambda: False, 0.5, executor)
    rng = np.random.default_rng(23)
    start_m = rng.uniform([-0.01, -0.01, 0.29], [0.01, 0.01, 0.31], (30, 3))
    stamp0 = 1_700_000_000_000_000_000
    skipped = {k for k in range(6, 40, 3)}  # one frame in three after the tracks are built

    def cloud(k: int):
        points = np.zeros(len(start_m), PARTICLE_DTYPE)
        xyz = start_m + k * np.array([2e-4, -1e-4, 0.0])
        points["x"], points["y"], points["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        return array_to_cloud(points, stamp0 + k * period_ns, "plen_camera_optical")

    k = 0
    while k < 42:
        if k in skipped and k % 2:  # the notice after the next frame's cloud (another shard was quicker)
            clouds.publish(cloud(k + 1))
            notices.publish(Header(stamp=ns_to_stamp(stamp0 + k * period_ns), frame_id="plen_camera_optical"))
            k += 2
        else:
            if k in skipped:
                notices.publish(Header(stamp=ns_to_stamp(stamp0 + k * period_ns), frame_id="plen_camera_optical"))
            else:
                clouds.publish(cloud(k))
            k += 1
        spin_until(node, lambda: False, 0.03, executor)
    sent = [stamp0 + k * period_ns for k in range(42) if k not in skipped]
    assert spin_until(node, lambda: len(tracks) >= len(sent), 30.0, executor), nodes.log_of(proc)
    spin_until(node, lambda: False, 1.5, executor)
    assert sorted(tracks) == sent
    values = diagnostic_values(diagnostics, "tracker_node")
    assert values.get("bridged_frames") == str(len(skipped)), values
    assert "skipped.gap_frames" not in values and "skipped.late_frames" not in values, values
    for k in sorted(skipped)[1:]:  # bridged, not restarted: the tracks before a skipped frame go on after it
        before, after = tracks[stamp0 + (k - 1) * period_ns], tracks[stamp0 + (k + 1) * period_ns]
        assert len(before) >= 25 and len(before & after) >= 0.9 * len(before), (k, len(before), len(after))
    node.destroy_node()


def test_waiting_frames_keep_the_newest_and_hand_out_the_rest_oldest_first():
    from plen_locate.common.live_input import WaitingFrames

    newest_only = WaitingFrames(1)
    assert newest_only.add(1, "a") == []
    assert newest_only.add(2, "b") == [(1, "a")]
    assert newest_only.add(3, "c") == [(2, "b")] and len(newest_only) == 1
    assert newest_only.pop() == (3, "c") and newest_only.pop() is None
    two = WaitingFrames(2)
    pushed = [two.add(k, k) for k in range(5)]
    assert pushed == [[], [], [(0, 0)], [(1, 1)], [(2, 2)]] and [two.pop(), two.pop()] == [(3, 3), (4, 4)]
    every = WaitingFrames(0)
    assert all(every.add(k, k) == [] for k in range(50)) and len(every) == 50


def test_latency_by_stage_splits_camera_to_tracks_from_the_recorders_receptions():
    from plen_driver.demo_report import latency_by_stage
    from plen_locate import topics

    period_ns, t0 = 33_333_333, 50.0
    published = {k * period_ns: t0 + k * period_ns / 1e9 for k in range(40)}
    late = {5 * period_ns, 6 * period_ns}  # the recorder took two frames late (starved), not the locator
    times = {topics.IMAGE_RAW: {s: t + (0.3 if s in late else 0.002) for s, t in published.items()},
             topics.PARTICLES: {s: t + 0.040 for s, t in published.items()},
             topics.TRACKS: {s: t + 0.046 for s, t in published.items() if s != 7 * period_ns}}  # 7: never tracked
    stages = latency_by_stage(times, live_rate=1.0)
    assert stages["camera_to_tracks"]["frames"] == 39
    # the schedule is anchored at the least delayed reception: every latency is low by its 2 ms delivery
    for name, ms in (("frame_delivery", 0.0), ("locating", 38.0), ("tracking", 6.0), ("camera_to_tracks", 44.0)):
        assert abs(stages[name]["p50"] - ms) < 0.1, (name, stages[name])
    assert abs(stages["frame_delivery"]["max"] - 298.0) < 0.1  # the two late receptions show where they happened
    assert stages["locating"]["max"] - stages["locating"]["p50"] < 0.1  # ... and not as the locator's
    assert abs(stages["camera_to_tracks"]["max"] - 44.0) < 0.1  # the schedule, not the late reception, is the start


def test_the_demos_reorder_depth_keeps_sharded_clouds_in_order_and_holds_the_first_frame_least():
    from plen_driver.demo import reorder_depth_frames
    from plen_track.reorder import ReorderBuffer

    period_ns = 33_333_333
    for shards, arrival in ((2, [1, 0, 3, 2, 4, 5, 7, 6]), (3, [2, 1, 0, 3, 5, 4, 8, 6, 7])):
        # each shard's clouds in stamp order (shard = frame mod shards); across shards any order
        assert all([k for k in arrival if k % shards == s] == sorted(k for k in arrival if k % shards == s)
                   for s in range(shards))
        buffer = ReorderBuffer(reorder_depth_frames(shards), max_wait_s=10.0, frame_period_s=period_ns / 1e9)
        released, pushes_until_first = [], None
        for push, k in enumerate(arrival, start=1):
            status, out = buffer.push(k * period_ns, k, now_s=0.0)
            assert status == "ok"
            released += [frame.item for frame in out]
            if released and pushes_until_first is None:
                pushes_until_first = push
        assert released == sorted(arrival) and buffer.late_frames == 0
        assert pushes_until_first == shards  # the first frame leaves once each shard has delivered one
