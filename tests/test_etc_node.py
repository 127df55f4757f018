"""etc_node as its own process over DDS: clouds against ground truth, bad frames counted, shards."""
from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from cloud_checks import PARTICLE_CLOUD_FIELDS, cloud_points_mm, stamps_ns
from conftest import collected, collected_diagnostics, diagnostic_values, spin_until, spinning_node
from etc_synthetic import particles_in_view, small_setup, write_calibration_and_white
from plen_locate.calibration import save_calibration
from plen_locate.evaluation import match_to_truth

REPO = Path(__file__).resolve().parents[1]
STAMP0 = 1_700_000_000_000_000_000
PERIOD_NS = 50_000_000



def test_etc_node_clouds_match_truth_and_bad_frames_are_counted(nodes, rclpy_context, tmp_path):
    from sensor_msgs.msg import Image, PointCloud2

    from plen_locate.common.images import array_to_image
    from plen_locate.common.qos import data_qos

    setup = small_setup("macro_f2.4", size_px=512)
    rng = np.random.default_rng(41)
    calibration, white = write_calibration_and_white(setup, tmp_path, rng)
    frames = [setup.camera.render(particles_in_view(setup, 25, rng), rng, frame_index=k) for k in range(3)]

    proc = nodes.start("plen_locate", "etc_node", ros_args=(
        "--params-file", str(REPO / "ros2_ws/src/plen_locate/config/etc_node.yaml"),
        "-p", f"calibration_file:={calibration}", "-p", f"white_images:={white}"))
    node, executor = spinning_node(rclpy_context, "feeder")
    publisher = node.create_publisher(Image, "/plen/image_raw", data_qos(10))
    clouds = collected(node, PointCloud2, "/plen/particles", data_qos(20))
    diagnostics = collected_diagnostics(node)
    assert spin_until(node, lambda: publisher.get_subscription_count() > 0, 30.0, executor), nodes.log_of(proc)
    time.sleep(0.5)
    executor.spin_once(timeout_sec=0.1)

    def send(pixels, k, encoding=None):
        msg = array_to_image(pixels, STAMP0 + k * PERIOD_NS, "plen_camera_optical")
        if encoding:
            msg.encoding = encoding
        publisher.publish(msg)
        spin_until(node, lambda: False, 0.2, executor)

    send(frames[0].image, 0)
    send(np.zeros((256, 256), np.uint8), 1)                     # wrong size
    send(frames[1].image, 2, encoding="bayer_rggb8")            # wrong encoding
    send(frames[1].image, 3)
    send(np.zeros((300, 200), np.uint8), 4)                     # wrong size again: counted, not logged
    send(frames[2].image, 5)
    assert spin_until(node, lambda: len(clouds) >= 3, 30.0, executor), nodes.log_of(proc)
    spin_until(node, lambda: False, 2.0, executor)              # the diagnostics of the last frames
    assert proc.poll() is None, nodes.log_of(proc)

    assert stamps_ns(clouds) == [STAMP0, STAMP0 + 3 * PERIOD_NS, STAMP0 + 5 * PERIOD_NS]
    assert all(c.header.frame_id == "plen_camera_optical" for c in clouds)
    assert PARTICLE_CLOUD_FIELDS <= {f.name for f in clouds[0].fields}
    for cloud, (_, truth) in zip(clouds, frames):
        points, xyz_mm = cloud_points_mm(cloud)
        match = match_to_truth(xyz_mm, truth.xyz_mm, 0.5, 3.0)
        assert len(match.truth) >= 0.75 * len(truth)
        error = xyz_mm[match.detected] - truth.xyz_mm[match.truth]
        assert np.percentile(np.abs(error[:, 2]), 95) < 2.0
        assert np.percentile(np.abs(error[:, :2]), 95) < 0.15
        assert set(np.unique(points["lens_type"])) <= {0, 1, 2, 255}

    values = diagnostic_values(diagnostics, "etc_node")
    assert values.get("skipped.size") == "2", values
    assert values.get("skipped.encoding") == "1", values
    assert values.get("frames_out") == "3", values
    stages = {key.removeprefix("node_ms."): float(v) for key, v in values.items() if key.startswith("node_ms.")}
    assert set(stages) == {"receive", "convert", "locate", "cloud", "publish", "dds_threads", "total",
                           "beyond_locator"}, values
    assert 0 < stages["locate"] <= stages["total"] and min(stages.values()) >= 0, values  # per frame, so medians too
    log = nodes.log_of(proc)
    assert log.count("300x200") == 0 and "256x256" in log  # each kind logged once
    assert values.get("lost_upstream") == "0", values

    # a noise frame is refused by name (#19.2); frames 7-9 never arrive: lost upstream, counted (#19.7)
    send(np.random.default_rng(5).integers(0, 256, frames[0].image.shape).astype(np.uint8), 6)
    send(frames[0].image, 10)
    assert spin_until(node, lambda: len(clouds) >= 4, 30.0, executor), nodes.log_of(proc)
    spin_until(node, lambda: False, 2.0, executor)
    values = diagnostic_values(diagnostics, "etc_node")
    assert values.get("skipped.not_a_particle_frame") == "1" and values.get("lost_upstream") == "3", values
    assert "not a particle frame" in nodes.log_of(proc)


def test_shards_split_frames_by_stamp():
    from plen_locate.etc_node import shard_of

    jitter_ns = np.random.default_rng(1).integers(-1000, 1000, 400)
    stamps = [STAMP0 + k * PERIOD_NS + int(j) for k, j in zip(range(400), jitter_ns)]
    round_robin = [shard_of(s, 4, PERIOD_NS / 1e9) for s in stamps]
    assert round_robin[:8] == [round_robin[0], (round_robin[0] + 1) % 4, (round_robin[0] + 2) % 4,
                               (round_robin[0] + 3) % 4] * 2
    hashed = np.array([shard_of(s, 3) for s in stamps])
    assert set(hashed) == {0, 1, 2}
    assert np.bincount(hashed).min() > 400 / 3 * 0.7      # balanced
    assert [shard_of(s, 3) for s in stamps] == list(hashed)  # the same for every node
    assert all(shard_of(s, 1) == 0 for s in stamps)


@pytest.mark.parametrize("bad", [("shard_index", "3", "shard_count", "2"), ("virtual_depth_min", "20.0", None, None),
                                 ("wait_for_subscribers", "-1", None, None)])
def test_bad_parameters_stop_the_node_with_a_message(nodes, tmp_path, bad):
    setup = small_setup("macro_f2.4", size_px=512)
    white = tmp_path / "white.png"
    cv2.imwrite(str(white), setup.camera.render_white(np.random.default_rng(3)))
    calibration = tmp_path / "camera.yaml"
    save_calibration(setup.calibration, calibration)
    args = ["-p", f"calibration_file:={calibration}", "-p", f"white_images:={white}", "-p", f"{bad[0]}:={bad[1]}"]
    if bad[2]:
        args += ["-p", f"{bad[2]}:={bad[3]}"]
    proc = nodes.start("plen_locate", "etc_node", ros_args=tuple(args))
    assert proc.wait(60) != 0
    assert bad[0] in nodes.log_of(proc)


def test_etc_node_subscribes_its_frames_only_once_its_clouds_have_their_subscribers(nodes, rclpy_context, tmp_path):
    """With wait_for_subscribers 2, no frame subscription exists until two cloud subscribers are matched."""
    from sensor_msgs.msg import Image, PointCloud2

    from plen_locate.common.qos import data_qos

    setup = small_setup("macro_f2.4", size_px=512)
    calibration, white = write_calibration_and_white(setup, tmp_path, np.random.default_rng(43))
    proc = nodes.start("plen_locate", "etc_node", params=dict(
        calibration_file=str(calibration), white_images=str(white), wait_for_subscribers=2))
    node, executor = spinning_node(rclpy_context, "gate_probe")
    frames = node.create_publisher(Image, "/plen/image_raw", data_qos(10))
    first = collected(node, PointCloud2, "/plen/particles", data_qos(10))
    # the node is up (its cloud publisher is seen), but with one cloud subscriber it takes no frames
    assert spin_until(node, lambda: node.count_publishers("/plen/particles") >= 1, 30.0, executor), nodes.log_of(proc)
    spin_until(node, lambda: False, 2.0, executor)
    assert frames.get_subscription_count() == 0, nodes.log_of(proc)
    assert "waiting for 2 subscriber(s) of /plen/particles" in nodes.log_of(proc)
    second = collected(node, PointCloud2, "/plen/particles", data_qos(10))  # a second reader: 2 matched
    assert spin_until(node, lambda: frames.get_subscription_count() >= 1, 30.0, executor), nodes.log_of(proc)
    assert "ready: subscribed to /plen/image_raw" in nodes.log_of(proc)
    assert proc.poll() is None and first == [] and second == [], nodes.log_of(proc)
    node.destroy_node()
