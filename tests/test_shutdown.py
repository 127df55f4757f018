"""Ctrl-C and SIGTERM of every node, as real processes over DDS, also while they are busy.

Each node is started like `ros2 run`, given work, then signalled: it must exit 0 without a
traceback, an RCLError or a "Failed to publish" line (rclpy's context shut down under a thread or
a log call), and with what it writes closed. Every node logs one "ready:" line first.
"""
from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import executable, spin_until, spinning_node
from etc_synthetic import particles_in_view, small_setup
from plen_locate.calibration import save_calibration

REPO = Path(__file__).resolve().parents[1]
#: what a node must never print on its way out
UNCLEAN = ("Traceback", "RCLError", "Failed to publish", "context is invalid")


def wait_for_line(nodes, proc, text: str, timeout_s: float = 120.0) -> str:
    """The node's log once it contains ``text`` (fails with the log if the node ends or times out)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        log = nodes.log_of(proc)
        if text in log:
            return log
        assert proc.poll() is None, log
        time.sleep(0.1)
    raise AssertionError(f"no {text!r} in:\n{nodes.log_of(proc)}")


def assert_clean_stop(nodes, proc, signum: int, timeout_s: float = 10.0) -> str:
    """Send ``signum``; the process must exit 0 within ``timeout_s`` with none of `UNCLEAN` in its log."""
    assert proc.poll() is None, nodes.log_of(proc)
    proc.send_signal(signum)
    try:
        code = proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise AssertionError(f"still running {timeout_s} s after {signal.Signals(signum).name}:\n"
                             f"{nodes.log_of(proc)}") from None
    log = nodes.log_of(proc)
    assert code == 0, log
    assert not [word for word in UNCLEAN if word in log], log
    return log


def write_frames(directory: Path, n: int, shape=(32, 32)) -> Path:
    directory.mkdir()
    rng = np.random.default_rng(3)
    for k in range(n):
        cv2.imwrite(str(directory / f"{k:03d}.png"), rng.integers(0, 255, shape, dtype=np.uint8))
    return directory


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_replay_frame_sink_and_record_stop_cleanly_mid_stream(nodes, tmp_path, signum):
    from plen_locate.bags import read_messages

    frames = write_frames(tmp_path / "frames", 6)
    sink_log = tmp_path / "sink.jsonl"
    record = nodes.start("plen_driver", "record", ros_args=(
        "-p", f"output:={tmp_path / 'rec'}", "-p", "topics:=[/plen/image_raw]"))
    sink = nodes.start("plen_driver", "frame_sink", ros_args=("-p", f"log:={sink_log}"))
    wait_for_line(nodes, record, "ready:")
    wait_for_line(nodes, sink, "ready: subscribed to /plen/image_raw")
    replay = nodes.start("plen_driver", "replay_node", ros_args=(
        "-p", f"source:={frames}", "-p", "fps:=20.0", "-p", "repeat:=0", "-p", "wait_for_subscribers:=2"))
    wait_for_line(nodes, record, "recording /plen/image_raw")
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and len(sink_log.read_text().splitlines() if sink_log.exists() else []) < 10:
        time.sleep(0.1)
    # the replay thread is publishing (endless, 20 fps) when the signal comes
    replay_log = assert_clean_stop(nodes, replay, signum)
    assert "ready: subscribed to nothing yet; publishing /diagnostics, /plen/image_raw" in replay_log
    assert "replay stopped:" in replay_log, replay_log
    sink_out = assert_clean_stop(nodes, sink, signum)
    assert "frame_sink:" in sink_out  # its summary line, printed while closing
    lines = sink_log.read_text().splitlines()
    assert len(lines) >= 10 and all(line.endswith("}") for line in lines)  # the log file was closed whole
    assert_clean_stop(nodes, record, signum)
    recorded = [m for m in read_messages(tmp_path / "rec") if m.topic == "/plen/image_raw"]
    assert len(recorded) >= 10  # the open segment was closed: a readable bag


def test_tracker_node_busy_with_a_large_cloud_stops_at_once(nodes, rclpy_context):
    from sensor_msgs.msg import PointCloud2

    from plen_locate.common.clouds import PARTICLE_DTYPE, array_to_cloud
    from plen_locate.common.qos import data_qos

    proc = nodes.start("plen_track", "tracker_node", ros_args=("-p", "reorder_depth_frames:=0"))
    wait_for_line(nodes, proc, "ready:")
    node, executor = spinning_node(rclpy_context, "cloud_feeder")
    publisher = node.create_publisher(PointCloud2, "/plen/particles", data_qos(10))
    assert spin_until(node, lambda: publisher.get_subscription_count() > 0, 30.0, executor)
    # 20000 particles 50 mm apart at most: linking one frame to the next takes seconds
    rng = np.random.default_rng(5)
    xyz = rng.uniform(0.0, 0.05, (20000, 3))
    points = np.zeros(len(xyz), PARTICLE_DTYPE)
    for k in range(3):
        points["x"], points["y"], points["z"] = (xyz[:, i] + 1e-5 * k for i in range(3))
        publisher.publish(array_to_cloud(points, 1_000_000_000 + k * 33_333_333, "plen_camera_optical"))
    time.sleep(3.0)  # the second cloud is being linked now
    started = time.monotonic()
    log = assert_clean_stop(nodes, proc, signal.SIGINT)
    # rclpy's own handlers left it deaf for > 5 s here; an upper bound with a wide margin
    assert time.monotonic() - started < 5.0, log
    assert "still buffered at shutdown" in log
    node.destroy_node()


def locator_inputs(tmp_path: Path):
    """A 512 px synthetic camera, its RNG, calibration file and white image."""
    setup = small_setup("macro_f2.4", size_px=512)
    rng = np.random.default_rng(11)
    calibration = tmp_path / "camera.yaml"
    save_calibration(setup.calibration, calibration)
    white = tmp_path / "white.png"
    cv2.imwrite(str(white), setup.camera.render_white(rng))
    return setup, rng, calibration, white


def test_etc_node_stopped_mid_frame_exits_cleanly(nodes, rclpy_context, tmp_path):
    from sensor_msgs.msg import Image

    from plen_locate.common.images import array_to_image
    from plen_locate.common.qos import data_qos

    setup, rng, calibration, white = locator_inputs(tmp_path)
    image, _ = setup.camera.render(particles_in_view(setup, 40, rng), rng)
    proc = nodes.start("plen_locate", "etc_node", ros_args=(
        "--params-file", str(REPO / "ros2_ws/src/plen_locate/config/etc_node.yaml"),
        "-p", f"calibration_file:={calibration}", "-p", f"white_images:={white}"))
    wait_for_line(nodes, proc, "ready: subscribed to /plen/image_raw; publishing /diagnostics, /plen/particles")
    node, executor = spinning_node(rclpy_context, "frame_feeder")
    publisher = node.create_publisher(Image, "/plen/image_raw", data_qos(10))
    assert spin_until(node, lambda: publisher.get_subscription_count() > 0, 30.0, executor)
    for k in range(8):  # a queue of frames: the node is locating when the signal comes
        publisher.publish(array_to_image(image, 1_000_000_000 + k * 50_000_000, "plen_camera_optical"))
    time.sleep(0.5)
    assert_clean_stop(nodes, proc, signal.SIGINT)
    node.destroy_node()


def test_etc_node_waiting_for_its_subscribers_stops_cleanly_on_sigterm(nodes, tmp_path):
    """A locator still waiting for its clouds' subscribers (wait_for_subscribers) ends cleanly too."""
    _, _, calibration, white = locator_inputs(tmp_path)
    proc = nodes.start("plen_locate", "etc_node", ros_args=(
        "-p", f"calibration_file:={calibration}", "-p", f"white_images:={white}", "-p", "wait_for_subscribers:=3"))
    wait_for_line(nodes, proc, "waiting for 3 subscriber(s) of /plen/particles")
    assert "ready: subscribed to /plen/image_raw" not in assert_clean_stop(nodes, proc, signal.SIGTERM)


def test_refocus_node_stops_cleanly_on_sigterm(nodes, rclpy_context, tmp_path):
    from sensor_msgs.msg import Image

    from plen_driver.synth.rxlive import refocus_outputs
    from plen_locate.common.images import array_to_image
    from plen_locate.common.qos import data_qos

    setup, rng, calibration, _ = locator_inputs(tmp_path)
    _, truth = setup.camera.render(particles_in_view(setup, 20, rng), rng)
    refocus = refocus_outputs(setup.camera, truth, rng)
    images = [refocus.total_focus] + [refocus.depth_maps[t] for t in range(3)]
    proc = nodes.start("plen_locate", "refocus_node", ros_args=(
        "--params-file", str(REPO / "ros2_ws/src/plen_locate/config/refocus_node.yaml"),
        "-p", f"calibration_file:={calibration}"))
    wait_for_line(nodes, proc, "ready: subscribed to /plen/refocus/depth_far")
    node, executor = spinning_node(rclpy_context, "set_feeder")
    topics = ("/plen/refocus/focus", "/plen/refocus/depth_far", "/plen/refocus/depth_mid", "/plen/refocus/depth_near")
    publishers = [node.create_publisher(Image, topic, data_qos(10)) for topic in topics]
    assert spin_until(node, lambda: all(p.get_subscription_count() > 0 for p in publishers), 30.0, executor)
    for k in range(3):
        for publisher, pixels in zip(publishers, images):
            publisher.publish(array_to_image(pixels, 1_000_000_000 + k * 50_000_000, "plen_camera_optical"))
    time.sleep(0.3)
    assert_clean_stop(nodes, proc, signal.SIGTERM)
    node.destroy_node()


def test_sim_node_stops_cleanly_while_rendering(nodes, signum=signal.SIGTERM):
    proc = nodes.start("plen_driver", "sim_node", ros_args=("-p", "particles:=50", "-p", "fps:=20.0"))
    wait_for_line(nodes, proc, "ready: subscribed to nothing yet; publishing /diagnostics, /plen/ground_truth")
    time.sleep(1.5)  # rendering and publishing (endless)
    assert_clean_stop(nodes, proc, signum)


FAKE_CAMERA = textwrap.dedent("""
    import itertools, sys, time
    import numpy as np
    from plen_driver.camera import RawBuffer
    from plen_driver.camera_node import CameraNode
    from plen_locate.common.node_main import run_node

    class Simulated:
        '''An acquirer that delivers a 64x64 Mono8 frame every 10 ms.'''
        def __init__(self):
            self.ids = itertools.count()
        def open(self):
            pass
        def fetch(self, timeout_s):
            time.sleep(0.01)
            frame_id = next(self.ids)
            data = np.full(64 * 64, frame_id % 256, np.uint8)
            return RawBuffer(frame_id, 64, 64, "Mono8", data)
        def close(self):
            print("acquirer closed", flush=True)

    sys.exit(run_node(lambda: CameraNode(acquirer=Simulated())))
""")


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_camera_node_with_a_simulated_acquirer_stops_cleanly(ros_env, tmp_path, signum):
    log = tmp_path / "camera.log"
    with log.open("wb") as out:
        proc = subprocess.Popen([sys.executable, "-c", FAKE_CAMERA], env=ros_env, stdout=out,
                                stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while "ready:" not in log.read_text() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)  # acquiring and publishing at 100 fps
        assert proc.poll() is None, log.read_text()
        proc.send_signal(signum)
        assert proc.wait(10) == 0, log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
    text = log.read_text()
    assert "ready: subscribed to nothing yet; publishing /diagnostics, /plen/frame_info, /plen/image_raw" in text
    assert "acquirer closed" in text and not [word for word in UNCLEAN if word in text], text


def test_monitor_stops_cleanly(ros_env, tmp_path):
    log = tmp_path / "monitor.log"
    with log.open("wb") as out:
        proc = subprocess.Popen([executable("plen_driver", "monitor"), "--period-s", "0.2"], env=ros_env,
                                stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 30
    while "no /diagnostics yet" not in log.read_text() and time.monotonic() < deadline:
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(10) == 0, log.read_text()
    assert not [word for word in UNCLEAN if word in log.read_text()], log.read_text()
