"""The whole live graph as separate processes: no lost frames, and restarts survived.

replay_node -> etc_node -> tracker_node on a short synthetic recording replayed in several
passes; replay is flow-controlled by /plen/tracks. Frames are counted at every stage by stamp.
"""
from __future__ import annotations

import re
import signal
import time
from collections import Counter

import pytest

from conftest import spin_until, vortex_ring_recording

PARTICLES, TRACKS = "/plen/particles", "/plen/tracks"


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return vortex_ring_recording(tmp_path_factory.mktemp("graph") / "rec", n_particles=40, n_frames=20, seed=3)


def replayed_stamps(recording, passes: int) -> list[int]:
    """The stamps replay_node gives the recording's frames over ``passes`` passes."""
    from plen_locate.bags import read_messages, typestore

    store = typestore()
    first = []
    for message in read_messages(recording / "bag", ["/plen/image_raw"]):
        stamp = store.deserialize_cdr(message.rawdata, message.msgtype).header.stamp
        first.append(stamp.sec * 1_000_000_000 + stamp.nanosec)
    shift = first[-1] - first[0] + (first[-1] - first[-2])
    return [s + k * shift for k in range(passes) for s in first]


def header_stamp(data: bytes) -> int:
    from plen_driver.demo import header_stamp_ns
    return header_stamp_ns(data)


class StageCounter:
    """Counts stamps seen on the particle and track topics (raw, only the header is read)."""

    def __init__(self, context):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from sensor_msgs.msg import PointCloud2

        from plen_locate.common.qos import data_qos, diagnostics_qos
        from plen_msgs.msg import TrackArray

        self.node = Node("stage_counter", context=context)
        self.particles, self.tracks = Counter(), Counter()
        self.diagnostics: dict[str, dict[str, str]] = {}
        self.node.create_subscription(PointCloud2, PARTICLES, lambda d: self.particles.update([header_stamp(d)]),
                                      data_qos(200), raw=True)
        self.node.create_subscription(TrackArray, TRACKS, lambda d: self.tracks.update([header_stamp(d)]),
                                      data_qos(200), raw=True)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, diagnostics_qos())
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)

    def _on_diagnostics(self, msg):
        for status in msg.status:
            self.diagnostics[status.name] = {kv.key: kv.value for kv in status.values}

    def spin_until(self, predicate, timeout_s: float) -> bool:
        return spin_until(self.node, predicate, timeout_s, self.executor)


#: a locator takes frames only once the tracker and the counter are matched to its clouds: else, on a loaded
#: machine, its first clouds can go out before its publisher has matched the tracker
CLOUD_SUBSCRIBERS = ("-p", "wait_for_subscribers:=2")


def start_graph(nodes, recording, repeat: int, counter: "StageCounter", timeout_s: float = 30.0, shards: int = 1):
    nodes.start("plen_track", "tracker_node", ros_args=("-p", f"frame_period_s:={1 / 30}"))
    locators = [nodes.start("plen_locate", "etc_node", ros_args=(
        "-r", f"__node:=etc_node_{i}", "-p", f"calibration_file:={recording / 'calibration.yaml'}",
        "-p", f"white_images:={recording / 'white.png'}", "-p", f"shard_index:={i}", "-p", f"shard_count:={shards}",
        "-p", f"shard_period_s:={1 / 30}", *CLOUD_SUBSCRIBERS)) for i in range(shards)]
    # the counter must hear the first frame too
    assert counter.spin_until(lambda: counter.node.count_publishers(TRACKS) >= 1
                              and counter.node.count_publishers(PARTICLES) >= shards, 60)
    replay = nodes.start("plen_driver", "replay_node", ros_args=(
        "-p", f"source:={recording / 'bag'}", "-p", "rate:=0.0", "-p", f"repeat:={repeat}",
        "-p", f"wait_for_subscribers:={shards}", "-p", f"flow_control_topic:={TRACKS}",
        "-p", f"max_in_flight:={2 * shards + 2}", "-p", f"flow_control_timeout_s:={timeout_s}"))
    return locators, replay


def test_a_thousand_frames_reach_the_tracker_exactly_once(nodes, recording, rclpy_context):
    counter = StageCounter(rclpy_context)
    _, replay = start_graph(nodes, recording, repeat=50, counter=counter)
    assert counter.spin_until(lambda: replay.poll() is not None, 240), nodes.log_of(replay)[-2000:]
    counter.spin_until(lambda: len(counter.tracks) >= 1000 and "/tracker_node" in counter.diagnostics, 10)
    logs = "\n".join(nodes.log_of(p)[-1500:] for _, p, _ in nodes.procs)
    assert len(counter.particles) == 1000 and set(counter.particles.values()) == {1}, logs
    assert len(counter.tracks) == 1000 and set(counter.tracks.values()) == {1}
    assert counter.tracks.keys() == counter.particles.keys()
    stages = ("/replay_node", "/etc_node_0", "/tracker_node")
    counter.spin_until(lambda: all(counter.diagnostics.get(s, {}).get("frames_out") == "1000" for s in stages), 10)
    for stage in stages:
        values = counter.diagnostics[stage]
        assert values["frames_out"] == "1000" and values["skipped_total"] == "0", (stage, values)
    assert "1000 frames published, 0 skipped" in nodes.log_of(replay)


def test_locator_and_tracker_restarts_are_survived_and_reported(nodes, recording, rclpy_context):
    counter = StageCounter(rclpy_context)
    (locator,), replay = start_graph(nodes, recording, repeat=10, counter=counter, timeout_s=3.0)
    assert counter.spin_until(lambda: len(counter.tracks) >= 30, 120)
    locator.send_signal(signal.SIGKILL)
    locator.wait(10)
    before_restart = len(counter.tracks)
    time.sleep(1.0)
    recording_args = ("-p", f"calibration_file:={recording / 'calibration.yaml'}",
                      "-p", f"white_images:={recording / 'white.png'}")
    nodes.start("plen_locate", "etc_node", ros_args=("-r", "__node:=etc_node_0", *recording_args, *CLOUD_SUBSCRIBERS))
    assert counter.spin_until(lambda: len(counter.tracks) >= before_restart + 30, 120), "no frames after the restart"
    # the tracker saw the stamps jump over the frames lost with the locator, and counts them
    assert counter.spin_until(
        lambda: int(counter.diagnostics.get("/tracker_node", {}).get("skipped.gap_frames", 0)) > 0, 10), \
        counter.diagnostics.get("/tracker_node")
    tracker = nodes.named("tracker_node")
    tracker.send_signal(signal.SIGKILL)
    tracker.wait(10)
    after_locator = len(counter.tracks)
    nodes.start("plen_track", "tracker_node", ros_args=("-p", f"frame_period_s:={1 / 30}"))
    assert counter.spin_until(lambda: len(counter.tracks) >= after_locator + 30, 120), "no tracks after the restart"
    assert counter.spin_until(lambda: replay.poll() is not None, 300)
    log = nodes.log_of(replay)
    assert replay.returncode == 0 and "replay finished: 200 frames published" in log
    sent = replayed_stamps(recording, passes=10)
    missing = set(sent) - set(counter.tracks)
    assert missing, "killing two stages must cost some frames"
    # every frame that never came through is reported by replay, by stamp: none lost silently
    reported = {int(s) for s in re.findall(r"frame (\d+) not seen on /plen/tracks", log)}
    assert missing <= reported, (sorted(missing - reported), log[-3000:])
    assert len(reported - missing) <= 3, "frames reported lost that arrived after the timeout"
    assert set(counter.tracks.values()) == {1} and set(counter.tracks) <= set(sent)
