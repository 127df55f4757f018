"""refocus_node as its own process over DDS: a published set located against ground truth, bad sets refused."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from cloud_checks import PARTICLE_CLOUD_FIELDS, cloud_points_mm, stamps_ns
from conftest import collected, collected_diagnostics, diagnostic_values, spin_until, spinning_node
from etc_synthetic import particles_in_view, small_setup
from plen_driver.synth.rxlive import refocus_outputs
from plen_locate.calibration import save_calibration
from plen_locate.evaluation import match_to_truth

REPO = Path(__file__).resolve().parents[1]
STAMP0 = 1_700_000_000_000_000_000
PERIOD_NS = 50_000_000
TOPICS = ("/plen/refocus/focus", "/plen/refocus/depth_far", "/plen/refocus/depth_mid", "/plen/refocus/depth_near")


def refocus_sets(tmp_path, seed: int, n_sets: int, n_particles: int):
    """The small f/2.4 setup's calibration file in ``tmp_path`` and ``n_sets`` (refocus outputs, truth) pairs."""
    setup = small_setup("macro_f2.4", size_px=512)
    rng = np.random.default_rng(seed)
    calibration = tmp_path / "camera.yaml"
    save_calibration(setup.calibration, calibration)
    sets = []
    for k in range(n_sets):
        _, truth = setup.camera.render(particles_in_view(setup, n_particles, rng), rng, frame_index=k)
        sets.append((refocus_outputs(setup.camera, truth, rng), truth))
    return calibration, sets


def test_refocus_node_locates_a_published_set_and_refuses_bad_ones(nodes, rclpy_context, tmp_path):
    from sensor_msgs.msg import Image, PointCloud2

    from plen_locate.common.images import array_to_image
    from plen_locate.common.qos import data_qos

    calibration, sets = refocus_sets(tmp_path, seed=77, n_sets=2, n_particles=20)

    proc = nodes.start("plen_locate", "refocus_node", ros_args=(
        "--params-file", str(REPO / "ros2_ws/src/plen_locate/config/refocus_node.yaml"),
        "-p", f"calibration_file:={calibration}", "-p", "pairing_timeout_s:=1.0"))
    node, executor = spinning_node(rclpy_context, "refocus_feeder")
    publishers = [node.create_publisher(Image, topic, data_qos(10)) for topic in TOPICS]
    clouds = collected(node, PointCloud2, "/plen/particles", data_qos(20))
    diagnostics = collected_diagnostics(node)
    assert spin_until(node, lambda: all(p.get_subscription_count() > 0 for p in publishers), 30.0, executor), \
        nodes.log_of(proc)
    time.sleep(0.5)

    def send(k, images):
        for publisher, image in zip(publishers, images):
            if image is not None:
                publisher.publish(array_to_image(image, STAMP0 + k * PERIOD_NS, "plen_camera_optical"))
        spin_until(node, lambda: False, 0.3, executor)

    def images_of(refocus):
        return [refocus.total_focus] + [refocus.depth_maps[t] for t in range(3)]

    good, other = images_of(sets[0][0]), images_of(sets[1][0])
    send(0, good)
    send(1, [other[0], other[1], np.zeros((256, 256), np.float32), other[3]])   # depth map of the wrong size
    send(2, [other[0], other[1], None, other[3]])                                # a map never arrives
    send(3, other)
    assert spin_until(node, lambda: len(clouds) >= 2, 30.0, executor), nodes.log_of(proc)
    spin_until(node, lambda: False, 2.5, executor)  # the pairing timeout and a diagnostics period
    assert proc.poll() is None, nodes.log_of(proc)

    assert stamps_ns(clouds) == [STAMP0, STAMP0 + 3 * PERIOD_NS]
    assert PARTICLE_CLOUD_FIELDS <= {f.name for f in clouds[0].fields}
    for cloud, (refocus, truth) in zip(clouds, sets):
        _, xyz_mm = cloud_points_mm(cloud)
        match = match_to_truth(xyz_mm, truth.xyz_mm, 0.5, 3.0)
        with_depth = refocus.truth.has_depth.any(axis=1)
        assert len(match.truth) >= 0.8 * with_depth.sum(), (len(match.truth), with_depth.sum())
        error = xyz_mm[match.detected] - truth.xyz_mm[match.truth]
        assert np.percentile(np.abs(error[:, 2]), 95) < 1.5
        assert np.percentile(np.abs(error[:, :2]), 95) < 0.1

    values = diagnostic_values(diagnostics, "refocus_node")
    assert values.get("skipped.size_mismatch") == "1", values
    assert values.get("skipped.incomplete_set") == "1", values
    assert values.get("frames_out") == "2", values
    log = nodes.log_of(proc)
    assert "256x256" in log and "missing depth_mid" in log, log


def test_replay_node_publishes_refocus_sets_that_refocus_node_locates(nodes, rclpy_context, tmp_path):
    from sensor_msgs.msg import PointCloud2

    from plen_locate.common.qos import data_qos
    from plen_locate.refocus.rxlive_io import write_rxlive_set

    calibration, sets = refocus_sets(tmp_path, seed=78, n_sets=3, n_particles=15)
    for k, (refocus, _) in enumerate(sets):
        write_rxlive_set(tmp_path / "exports", f"Image_{k:04d}", refocus.total_focus, refocus.depth_maps)
    (tmp_path / "exports" / "Image_0003_Focus_Depth.png").write_bytes(b"")  # an unreadable set is skipped

    node, executor = spinning_node(rclpy_context, "refocus_sink")
    clouds = []
    node.create_subscription(PointCloud2, "/plen/particles", clouds.append, data_qos(20))
    locator = nodes.start("plen_locate", "refocus_node", ros_args=("-p", f"calibration_file:={calibration}"))
    # the clouds go out as soon as a set is complete: the locator must know this subscriber first
    assert spin_until(node, lambda: node.count_publishers("/plen/particles") > 0, 30.0, executor), \
        nodes.log_of(locator)
    spin_until(node, lambda: False, 1.0, executor)
    replay = nodes.start("plen_driver", "replay_node", ros_args=(
        "-p", f"source:={tmp_path / 'exports'}", "-p", "mode:=refocus_set", "-p", "rate:=0.0", "-p", "fps:=20.0"))
    assert spin_until(node, lambda: len(clouds) >= 3, 60.0, executor), nodes.log_of(replay) + nodes.log_of(locator)
    assert replay.wait(30) == 0, nodes.log_of(replay)
    assert "Image_0003_Focus_Depth.png" in nodes.log_of(replay)
    stamps = stamps_ns(clouds)
    # file replays are stamped from the wall clock at start, one period apart
    assert np.diff(stamps).tolist() == [50_000_000] * 2 and abs(stamps[0] - time.time_ns()) < 120 * 1_000_000_000
    for cloud, (refocus, truth) in zip(clouds, sets):
        _, xyz_mm = cloud_points_mm(cloud)
        with_depth = refocus.truth.has_depth.any(axis=1)
        assert len(match_to_truth(xyz_mm, truth.xyz_mm, 0.5, 3.0).truth) >= 0.8 * with_depth.sum()


def test_refocus_node_in_live_mode_skips_the_sets_it_cannot_keep_up_with_and_announces_them(
        nodes, rclpy_context, tmp_path):
    from sensor_msgs.msg import Image, PointCloud2
    from std_msgs.msg import Header

    from plen_locate import topics
    from plen_locate.common.images import array_to_image
    from plen_locate.common.qos import SKIPPED_FRAMES_DEPTH, data_qos
    from plen_locate.common.stamps import stamp_to_ns

    n = 20  # sets after the first, one every 5 ms: far faster than the node's ~40 ms (CPU) per set
    calibration, sets = refocus_sets(tmp_path, seed=79, n_sets=2, n_particles=20)
    proc = nodes.start("plen_locate", "refocus_node", ros_args=(
        "-p", f"calibration_file:={calibration}", "-p", "max_waiting_frames:=1",
        "-p", f"qos_depth:={n}", "-p", f"max_pending_sets:={n + 1}"))  # what arrives during one locator step
    node, executor = spinning_node(rclpy_context, "live_refocus_feeder")
    publishers = [node.create_publisher(Image, topic, data_qos(n)) for topic in TOPICS]
    clouds = collected(node, PointCloud2, topics.PARTICLES, data_qos(n))
    skipped = set()
    node.create_subscription(Header, topics.SKIPPED_FRAMES, lambda m: skipped.add(stamp_to_ns(m.stamp)),
                             data_qos(SKIPPED_FRAMES_DEPTH))
    diagnostics = collected_diagnostics(node)
    assert spin_until(node, lambda: all(p.get_subscription_count() > 0 for p in publishers)
                      and node.count_publishers(topics.SKIPPED_FRAMES) > 0, 30.0, executor), nodes.log_of(proc)
    spin_until(node, lambda: False, 0.5, executor)

    stamps = [STAMP0 + k * PERIOD_NS for k in range(n + 1)]

    def send(k):  # depth maps first, then the focus image, as replay_node sends a set
        refocus = sets[k % 2][0]
        for publisher, image in zip(publishers[1:] + publishers[:1], [*refocus.depth_maps[:3], refocus.total_focus]):
            publisher.publish(array_to_image(image, stamps[k], "plen_camera_optical"))

    send(0)  # the first set loads the locator's kernels (~1 s): then a camera-like stream
    assert spin_until(node, lambda: len(clouds) + len(skipped) >= 1, 30.0, executor), nodes.log_of(proc)
    for k in range(1, n + 1):
        send(k)
        time.sleep(0.005)
    assert spin_until(node, lambda: len(clouds) + len(skipped) >= n + 1, 30.0, executor), nodes.log_of(proc)
    spin_until(node, lambda: False, 1.5, executor)  # the last diagnostics
    assert proc.poll() is None, nodes.log_of(proc)

    located = stamps_ns(clouds)
    assert skipped, "the node kept up with the stream: nothing was skipped, nothing tested"
    assert not skipped & set(located) and skipped | set(located) == set(stamps), (located, sorted(skipped))
    for cloud in clouds:  # each set located from its own four images, not a mix of two stamps
        refocus, truth = sets[stamps.index(stamp_to_ns(cloud.header.stamp)) % 2]
        _, xyz_mm = cloud_points_mm(cloud)
        assert len(match_to_truth(xyz_mm, truth.xyz_mm, 0.5, 3.0).truth) >= 0.8 * refocus.truth.has_depth.any(
            axis=1).sum()
    values = diagnostic_values(diagnostics, "refocus_node")
    assert values.get("skipped.behind") == str(len(skipped)) == values.get("skipped_total"), values
    assert int(values["frames_in"]) == int(values["frames_out"]) + len(skipped) == n + 1, values
    assert int(values.get("images_of_skipped_sets", 0)) == 3 * len(skipped), values  # their depth maps went too
