"""replay_node, record and frame_sink as real processes over DDS."""
from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import executable
from plen_locate.bags import image_bag_message, read_messages, typestore, write_bag

RNG = np.random.default_rng(7)
TOPIC = "/plen/image_raw"


def make_frames(n: int, shape: tuple[int, int], dtype) -> list[np.ndarray]:
    return [RNG.integers(0, np.iinfo(dtype).max, size=shape, dtype=dtype) for _ in range(n)]


def write_image_bag(path: Path, frames: list[np.ndarray], storage: str = "mcap", t0_ns: int = 1_700_000_000_000_000_000,
                    period_ns: int = 10_000_000) -> list[int]:
    store = typestore()
    stamps = [t0_ns + i * period_ns for i in range(len(frames))]
    write_bag(path, {TOPIC: "sensor_msgs/msg/Image"},
              ((TOPIC, s, image_bag_message(store, f, s, "plen_camera_optical")) for s, f in zip(stamps, frames)),
              storage=storage)
    return stamps


def sink_log(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def digest(pixels: np.ndarray) -> str:
    import hashlib
    return hashlib.sha256(np.ascontiguousarray(pixels).tobytes()).hexdigest()


def run_replay(nodes, source: Path, n_expected: int, tmp_path: Path, *params: str, timeout_s: float = 60.0):
    log = tmp_path / "sink.jsonl"
    sink = nodes.start("plen_driver", "frame_sink", ros_args=(
        "-p", f"expect:={n_expected}", "-p", "idle_timeout_s:=8.0", "-p", f"log:={log}"))
    replay = nodes.start("plen_driver", "replay_node", ros_args=("-p", f"source:={source}", *params))
    sink.wait(timeout_s)
    replay.wait(timeout_s)
    return sink_log(log), nodes.log_of(replay), nodes.log_of(sink)


@pytest.mark.parametrize("storage, shape, dtype", [
    ("mcap", (2048, 2048), np.uint8),
    ("sqlite3", (480, 640), np.uint16),
])
def test_replay_bag_delivers_every_frame_byte_identical_in_order(nodes, tmp_path, storage, shape, dtype):
    frames = make_frames(50, shape, dtype)
    stamps = write_image_bag(tmp_path / "bag", frames, storage)
    received, replay_log, sink_out = run_replay(nodes, tmp_path / "bag", 50, tmp_path, "-p", "rate:=0.0")
    assert [r["stamp_ns"] for r in received] == stamps, sink_out + replay_log
    assert [r["sha256"] for r in received] == [digest(f) for f in frames]
    assert all(r["encoding"] == ("mono8" if dtype == np.uint8 else "mono16") for r in received)
    assert "50 frames published, 0 skipped" in replay_log


def test_replay_image_files_skips_unreadable_ones_with_their_names(nodes, tmp_path):
    frames = make_frames(4, (120, 160), np.uint8) + make_frames(4, (120, 160), np.uint16)
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(folder / f"frame_{i:03d}.{'png' if i % 2 else 'tiff'}"), f)
    good_png = (folder / "frame_001.png").read_bytes()
    (folder / "frame_001.png").write_bytes(good_png[: len(good_png) // 2])  # truncated
    (folder / "frame_004.tiff").write_bytes(b"")  # empty
    received, replay_log, _ = run_replay(nodes, folder, 6, tmp_path, "-p", "fps:=50.0", "-p", "rate:=4.0")
    kept = [f for i, f in enumerate(frames) if i not in (1, 4)]
    assert [r["sha256"] for r in received] == [digest(f) for f in kept]
    # stamps keep the input numbering: index / fps
    steps = np.diff([r["stamp_ns"] for r in received])
    assert steps.tolist() == [40_000_000, 20_000_000, 40_000_000, 20_000_000, 20_000_000]  # kept 0 2 3 5 6 7
    assert "frame_001.png" in replay_log and "truncated or corrupt" in replay_log
    assert "frame_004.tiff: empty file" in replay_log
    assert "6 frames published, 2 skipped" in replay_log


def test_replay_of_a_corrupt_bag_reports_it_and_stays_up(nodes, tmp_path):
    frames = make_frames(20, (256, 256), np.uint8)
    write_image_bag(tmp_path / "bag", frames, "mcap")
    mcap = next((tmp_path / "bag").glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 3])
    sink = nodes.start("plen_driver", "frame_sink", ros_args=("-p", "idle_timeout_s:=3.0"))
    replay = nodes.start("plen_driver", "replay_node", ros_args=(
        "-p", f"source:={tmp_path / 'bag'}", "-p", "shutdown_when_done:=false", "-p", "wait_for_subscribers:=1"))
    deadline = time.monotonic() + 30
    while "replay stopped" not in nodes.log_of(replay) and time.monotonic() < deadline:
        time.sleep(0.2)
    log = nodes.log_of(replay)
    assert "replay stopped" in log and "bag" in log and "cannot read bag" in log, log
    time.sleep(0.5)
    assert replay.poll() is None, "the node must keep running after a bad source"
    assert nodes.stop(replay) == 0
    nodes.stop(sink)


def test_unknown_parameter_is_named(nodes, tmp_path):
    frames = make_frames(3, (32, 32), np.uint8)
    write_image_bag(tmp_path / "bag", frames)
    received, replay_log, _ = run_replay(nodes, tmp_path / "bag", 3, tmp_path, "-p", "rate:=0.0", "-p", "fsp:=30.0")
    assert len(received) == 3
    assert "unknown parameter 'fsp'" in replay_log


def record_a_replay(nodes, bag: Path, out: Path):
    """Start `record` into ``out`` (2 MB segments), replay ``bag`` at full speed to its end; the running recorder."""
    record = nodes.start("plen_driver", "record", ros_args=(
        "-p", f"output:={out}", "-p", f"topics:=[{TOPIC}]", "-p", "max_segment_mb:=2.0"))
    replay = nodes.start("plen_driver", "replay_node", ros_args=("-p", f"source:={bag}", "-p", "rate:=0.0"))
    assert replay.wait(60) == 0
    time.sleep(1.0)
    return record


def test_recorder_writes_segments_that_read_back_and_survive_a_kill(nodes, tmp_path):
    frames = make_frames(30, (512, 512), np.uint8)  # 262 kB each
    write_image_bag(tmp_path / "bag", frames)
    out = tmp_path / "recording"
    assert nodes.stop(record_a_replay(nodes, tmp_path / "bag", out)) == 0
    recorded = list(read_messages(out, [TOPIC]))
    store = typestore()
    pixels = [np.frombuffer(store.deserialize_cdr(m.rawdata, m.msgtype).data, np.uint8).reshape(512, 512)
              for m in recorded]
    assert [digest(p) for p in pixels] == [digest(f) for f in frames]
    assert len(list(out.iterdir())) >= 4  # 30 x 262 kB in 2 MB segments

    # kill -9 mid-recording: every closed segment survives, only the open one is lost
    out2 = tmp_path / "killed"
    record = record_a_replay(nodes, tmp_path / "bag", out2)
    record.send_signal(signal.SIGKILL)
    record.wait(10)
    survived = list(read_messages(out2, [TOPIC]))
    closed_segments = [p for p in out2.iterdir() if (p / "metadata.yaml").exists()]
    assert len(closed_segments) >= 3
    assert 30 - len(survived) <= 8, f"{len(survived)} of 30 survived"  # at most one open 2 MB segment lost
    assert [m.rawdata for m in survived] == [m.rawdata for m in recorded[: len(survived)]]


def test_ros2_run_resolves_our_executables_through_the_ament_index():
    from ament_index_python.packages import get_package_prefix

    for package, name in [("plen_driver", "replay_node"), ("plen_driver", "record"), ("plen_driver", "frame_sink")]:
        path = Path(executable(package, name))
        assert path == Path(get_package_prefix(package)) / "lib" / package / name
        assert "ros2_ws/install" in str(path)
    result = subprocess.run([executable("plen_driver", "replay_node")],
                            capture_output=True, text=True, timeout=30)
    assert result.returncode == 2 and "parameter 'source' is empty" in result.stderr


@pytest.mark.parametrize("flow_control", [True, False])
def test_flow_control_keeps_a_slow_consumer_lossless(nodes, tmp_path, rclpy_context, flow_control):
    """A consumer with a 2-deep queue that needs 30 ms per frame loses frames unless replay waits for it."""
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import Image
    from std_msgs.msg import Header

    from conftest import spin_until
    from plen_locate.common.qos import data_qos

    frames = make_frames(40, (256, 256), np.uint8)
    stamps = write_image_bag(tmp_path / "bag", frames)
    consumer = Node("slow_consumer", context=rclpy_context)
    done_publisher = consumer.create_publisher(Header, "/plen/done", data_qos(10))
    seen = []

    def on_frame(msg):
        time.sleep(0.03)
        seen.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
        done_publisher.publish(msg.header)

    consumer.create_subscription(Image, TOPIC, on_frame, data_qos(2))
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(consumer)
    flow = ("-p", "flow_control_topic:=/plen/done", "-p", "max_in_flight:=2") if flow_control else ()
    replay = nodes.start("plen_driver", "replay_node", ros_args=(
        "-p", f"source:={tmp_path / 'bag'}", "-p", "rate:=0.0", *flow))
    assert spin_until(consumer, lambda: replay.poll() is not None, 60, executor), nodes.log_of(replay)
    spin_until(consumer, lambda: False, 1.0, executor)  # what is still queued
    if flow_control:
        assert seen == stamps, f"{len(seen)} of {len(stamps)} frames, log: {nodes.log_of(replay)}"
    else:
        assert len(seen) < len(stamps), "without flow control this consumer is expected to lose frames"
    consumer.destroy_node()


def test_repeat_passes_continue_the_stamps(nodes, tmp_path):
    frames = make_frames(5, (32, 32), np.uint8)
    stamps = write_image_bag(tmp_path / "bag", frames, period_ns=10_000_000)
    received, replay_log, _ = run_replay(nodes, tmp_path / "bag", 15, tmp_path, "-p", "rate:=0.0", "-p", "repeat:=3")
    got = [r["stamp_ns"] for r in received]
    assert got == [stamps[0] + 10_000_000 * k for k in range(15)], replay_log
    assert [r["sha256"] for r in received] == [digest(f) for f in frames] * 3


def test_bag_with_a_missing_or_foreign_topic_is_named_and_counted(nodes, tmp_path):
    from plen_locate.bags import write_bag

    store = typestore()
    string = store.types["std_msgs/msg/String"]
    write_bag(tmp_path / "foreign", {TOPIC: "std_msgs/msg/String", "/other": "std_msgs/msg/String"},
              ((TOPIC if i % 2 else "/other", i, string(data=f"not a frame {i}")) for i in range(6)))
    replay = nodes.start("plen_driver", "replay_node", ros_args=(
        "-p", f"source:={tmp_path / 'foreign'}", "-p", "wait_for_subscribers:=0"))
    assert replay.wait(30) == 0
    log = nodes.log_of(replay)
    assert log.count("is not sensor_msgs/msg/Image") == 3 and "0 frames published, 3 skipped" in log, log
    replay = nodes.start("plen_driver", "replay_node", ros_args=(
        "-p", f"source:={tmp_path / 'foreign'}", "-p", "bag_topic:=/plen/missing", "-p", "wait_for_subscribers:=0"))
    assert replay.wait(30) == 0
    assert "no messages on topic /plen/missing" in nodes.log_of(replay)
