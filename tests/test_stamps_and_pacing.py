"""Stamps and pacing as a ROS 2 user meets them: wall-clock stamps for file replays, steady pacing
across the passes of ``repeat``, and a tracker that survives a restarted source."""
from __future__ import annotations

import time

import cv2
import numpy as np

from conftest import collected, collected_diagnostics, diagnostic_values, spin_until, spinning_node

NS_PER_S = 1_000_000_000


def test_file_replay_has_wall_clock_stamps_and_keeps_its_pace_across_passes(nodes, rclpy_context, tmp_path):
    from sensor_msgs.msg import Image

    from plen_locate.common.qos import data_qos
    from plen_locate.common.stamps import stamp_to_ns

    frames = tmp_path / "frames"
    frames.mkdir()
    for k in range(3):
        cv2.imwrite(str(frames / f"{k}.png"), np.full((16, 16), k, np.uint8))
    fps = 4.0
    node, executor = spinning_node(rclpy_context, "pace_probe")
    arrivals = []  # (monotonic s, stamp ns, pixel value = index in the sequence)
    node.create_subscription(Image, "/plen/image_raw", lambda m: arrivals.append(
        (time.monotonic(), stamp_to_ns(m.header.stamp), m.data[0])), data_qos(50))
    before_ns = time.time_ns()
    replay = nodes.start("plen_driver", "replay_node", ros_args=(
        "-p", f"source:={frames}", "-p", f"fps:={fps}", "-p", "repeat:=0"))
    assert spin_until(node, lambda: len(arrivals) >= 14, 60.0, executor), nodes.log_of(replay)
    t, stamps, index = (np.array(column) for column in zip(*arrivals[:14]))
    assert list(index) == [0, 1, 2] * 4 + [0, 1]
    period_ns = round(NS_PER_S / fps)
    assert set(np.diff(stamps)) == {period_ns}  # the wraps too: stamps go on by one period
    assert before_ns <= stamps[0] <= time.time_ns()  # the wall clock at start, not 1970
    # 12 periods from the 2nd to the 14th frame (the 1st may wait for discovery), 4 of them at a
    # wrap; when each pass restarted the pacing clock, a wrap took a few ms instead of a period:
    # 8 periods in all. A late frame on a loaded machine lengthens the span rather than shortens it.
    span_s = t[-1] - t[1]
    assert span_s > (12 - 4 / 2) / fps, np.diff(t)
    node.destroy_node()


def test_tracker_keeps_tracking_when_its_source_restarts(nodes, rclpy_context):
    from sensor_msgs.msg import PointCloud2

    from plen_locate.common.clouds import PARTICLE_DTYPE, array_to_cloud
    from plen_locate.common.qos import data_qos
    from plen_locate.common.stamps import stamp_to_ns
    from plen_msgs.msg import TrackArray

    proc = nodes.start("plen_track", "tracker_node", ros_args=("-p", "frame_period_s:=0.05"))
    node, executor = spinning_node(rclpy_context, "cloud_source")
    publisher = node.create_publisher(PointCloud2, "/plen/particles", data_qos(50))
    arrays = collected(node, TrackArray, "/plen/tracks", data_qos(100))
    diagnostics = collected_diagnostics(node)
    assert spin_until(node, lambda: publisher.get_subscription_count() > 0, 30.0, executor), nodes.log_of(proc)
    spin_until(node, lambda: False, 0.5, executor)
    rng = np.random.default_rng(8)
    start_m = rng.uniform([-0.01, -0.01, 0.29], [0.01, 0.01, 0.31], (30, 3))
    step_m = np.array([2e-4, -1e-4, 0.0])

    def run_source(first_stamp_ns: int, n: int) -> list[int]:
        """One run of a cloud source: ``n`` frames of 30 moving particles every 50 ms."""
        stamps = [first_stamp_ns + k * 50_000_000 for k in range(n)]
        for k, stamp in enumerate(stamps):
            points = np.zeros(len(start_m), PARTICLE_DTYPE)
            xyz = start_m + k * step_m
            points["x"], points["y"], points["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
            publisher.publish(array_to_cloud(points, stamp, "plen_camera_optical"))
            spin_until(node, lambda: False, 0.05, executor)
        return stamps

    first = run_source(1_700_000_000_000_000_000, 12)
    # the source restarts from its beginning (a bag replayed again): its stamps jump 10 s back...
    second = run_source(1_700_000_000_000_000_000 - 10 * NS_PER_S, 12)
    # ...and once more, with wall-clock stamps, far ahead
    third = run_source(time.time_ns(), 12)
    sent = first + second + third
    assert spin_until(node, lambda: len(arrays) >= len(sent), 30.0, executor), nodes.log_of(proc)
    spin_until(node, lambda: False, 1.5, executor)
    assert [stamp_to_ns(a.header.stamp) for a in arrays] == sent  # nothing dropped as late
    ids_of_run = []
    for run in range(3):
        last = arrays[12 * run + 11]
        assert sum(t.n_frames >= 10 for t in last.tracks) >= 25  # tracks built again after each restart
        ids_of_run.append({t.id for a in arrays[12 * run: 12 * run + 12] for t in a.tracks})
    assert not (ids_of_run[0] & ids_of_run[1]) and not (ids_of_run[1] & ids_of_run[2])  # ids never reused
    values = diagnostic_values(diagnostics, "tracker_node")
    assert values.get("segments_started") == "2" and "skipped.late_frames" not in values, values
    log = nodes.log_of(proc)
    assert log.count("(a restarted source?): new track segment") == 2 and "raise reorder_depth_frames" not in log
    node.destroy_node()
