"""sim_node as a real process over DDS: frames and ground-truth clouds with equal stamps, truth = the flow."""
from __future__ import annotations

import numpy as np

from conftest import spin_until
from plen_driver.synth.flows import make_flow
from plen_driver.synth.recording import Simulator
from plen_locate.common.clouds import cloud_to_array
from plen_locate.common.images import image_to_array
from plen_locate.common.qos import data_qos
from plen_locate.common.stamps import stamp_to_ns
from plen_locate.presets import get_preset


def test_sim_node_publishes_frames_and_matching_truth(nodes, rclpy_context):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image, PointCloud2

    listener = rclpy.create_node("sim_listener", context=rclpy_context)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(listener)
    images, clouds = [], []
    listener.create_subscription(Image, "/plen/image_raw", images.append, data_qos(10))
    listener.create_subscription(PointCloud2, "/plen/ground_truth", clouds.append, data_qos(10))
    sim = nodes.start("plen_driver", "sim_node", ros_args=(
        "-p", "preset:=micro_f26", "-p", "flow:=droplet", "-p", "particles:=80", "-p", "frames:=3",
        "-p", "fps:=4.0", "-p", "seed:=12", "-p", "wait_for_subscribers:=1", "-p", "bit_depth:=16"))
    try:
        assert spin_until(listener, lambda: len(images) >= 3 and len(clouds) >= 3, 60.0, executor), nodes.log_of(sim)
        assert sim.wait(20) == 0, nodes.log_of(sim)
    finally:
        executor.remove_node(listener)
        listener.destroy_node()
    stamps = [stamp_to_ns(m.header.stamp) for m in images]
    assert stamps == [stamp_to_ns(m.header.stamp) for m in clouds]
    assert np.allclose(np.diff(stamps), 250_000_000, atol=1)
    assert {m.header.frame_id for m in images + clouds} == {"plen_camera_optical"}
    preset = get_preset("micro_f26")
    flow = make_flow("droplet", preset.volume_mm, n_particles=80, seed=12, n_frames=3,
                     particle_diameters_mm=preset.particle_diameters_mm)
    reference = Simulator("micro_f26", "droplet", 80, 12, n_frames=3, fps=4.0, bit_depth=16)
    for k, (image, cloud) in enumerate(zip(images, clouds)):
        pixels = image_to_array(image, (2048, 2048))
        assert image.encoding == "mono16"
        np.testing.assert_array_equal(pixels, reference.frame(k).image)  # same seed, same frame as simulate
        points = cloud_to_array(cloud, ("x", "y", "z", "particle_id", "vx"))
        ids, xyz = flow.positions(k)
        np.testing.assert_array_equal(points["particle_id"], ids)
        np.testing.assert_allclose(np.column_stack([points["x"], points["y"], points["z"]]), xyz / 1000.0,
                                   rtol=1e-6, atol=1e-9)
        _, velocity = flow.velocity(k)
        np.testing.assert_allclose(points["vx"], velocity[:, 0] * 4.0 / 1000.0, rtol=1e-5, atol=1e-12)
    assert "3 frames published" in nodes.log_of(sim)


def test_sim_node_refuses_unknown_choices(nodes):
    bad = nodes.start("plen_driver", "sim_node", ros_args=("-p", "flow:=tornado"))
    assert bad.wait(30) != 0
    assert "tornado" in nodes.log_of(bad)
