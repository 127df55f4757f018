"""sim_node: publishes synthetic R5 frames live, with their exact ground truth.

Frames (sensor_msgs/Image, mono8 or mono16) go out on ``/plen/image_raw`` at ``fps``; the
truth of each frame goes out with the same header on ``/plen/ground_truth`` as a
sensor_msgs/PointCloud2: one point per particle, ``x, y, z`` (float32, metres, camera optical
frame), ``particle_id`` (uint32), ``vx, vy, vz`` (float32, m/s), ``virtual_depth`` (float32,
lens type 1) and ``n_views`` (uint16, micro-images that see it). Stamps are acquisition times:
the first frame's wall-clock time plus k / fps. The rendering core is
`plen_driver.synth.recording.Simulator`: the same preset, flow and seed give the same frames
as ``simulate``.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np
from rclpy.qos import QoSProfile
from sensor_msgs.msg import Image, PointCloud2

from plen_driver.synth.flows import FLOW_NAMES
from plen_driver.synth.recording import SimulatedFrame, Simulator
from plen_locate import topics
from plen_locate.common.clouds import array_to_cloud
from plen_locate.common.diagnostics import StageDiagnostics
from plen_locate.common.images import array_to_image
from plen_locate.common.node_main import SUBSCRIBER_POLL_S, PlenNode, Worker, run_node
from plen_locate.common.params import declare_parameters, validator
from plen_locate.common.qos import data_qos
from plen_locate.presets import PRESETS
from plen_locate.settings import check_settings, setting, settings_of

NS_PER_S = 1_000_000_000

#: the fields of /plen/ground_truth (aligned: point_step 36, a multiple of 4, like /plen/particles)
TRUTH_DTYPE = np.dtype([
    ("x", np.float32), ("y", np.float32), ("z", np.float32), ("particle_id", np.uint32),
    ("vx", np.float32), ("vy", np.float32), ("vz", np.float32),
    ("virtual_depth", np.float32), ("n_views", np.uint16),
], align=True)

@dataclass
class SimConfig:
    """Everything sim_node is built from, each setting declared once (its ROS parameters)."""

    preset: str = setting("macro_f2.4", "Camera preset (plen_locate.presets).", choices=tuple(sorted(PRESETS)),
                          read_only=True)
    flow: str = setting("vortex_ring", "Flow seen by the camera, sized for the preset volume.", choices=FLOW_NAMES,
                        read_only=True)
    particles: int = setting(1000, "Particles of the advected flows (the fixed-field target has its own dots).",
                             minimum=0, maximum=100000, read_only=True)
    fps: float = setting(5.0, "Frame rate: stamps advance by 1/fps; frames are published at this rate when "
                         "rendering keeps up (late frames are counted).", minimum=0.01, maximum=1000.0, unit="Hz")
    frames: int = setting(0, "Frames to publish, then stop (0 = endless).", minimum=0, read_only=True)
    seed: int = setting(0, "Random seed: same seed, same frames.", minimum=0, maximum=2**31 - 1, read_only=True)
    frame_id: str = setting("plen_camera_optical", "frame_id of the frames and the truth cloud.", read_only=True)
    bit_depth: int = setting(8, "8 (mono8) or 16 (mono16).", minimum=8, maximum=16, read_only=True)
    image_topic: str = setting(topics.IMAGE_RAW, "Topic of the frames.", read_only=True)
    truth_topic: str = setting(topics.GROUND_TRUTH, "Topic of the ground-truth clouds.", read_only=True)
    qos_depth: int = setting(10, "Publisher queue depth (reliable, keep-last).", minimum=1, maximum=10000,
                             read_only=True)
    wait_for_subscribers: int = setting(0, "Image subscribers to wait for before the first frame.", minimum=0,
                                        maximum=1000, read_only=True)
    shutdown_when_done: bool = setting(True, "End the process after the last frame (frames > 0).")

    def __post_init__(self) -> None:
        check_settings(self)


PARAMS = settings_of(SimConfig)


def truth_points(frame: SimulatedFrame, fps: float) -> np.ndarray:
    """The ground-truth cloud of a frame as a structured array (SI units, optical frame)."""
    truth = frame.truth
    points = np.zeros(len(truth), dtype=TRUTH_DTYPE)
    points["x"], points["y"], points["z"] = (truth.xyz_mm[:, k] / 1000.0 for k in range(3))
    points["particle_id"] = truth.particle_id
    velocity = frame.velocity_mm_per_frame * fps / 1000.0
    points["vx"], points["vy"], points["vz"] = (velocity[:, k] for k in range(3))
    points["virtual_depth"] = np.nan_to_num(truth.virtual_depth[:, 1], nan=0.0)
    points["n_views"] = np.minimum(truth.n_views.sum(axis=1), np.iinfo(np.uint16).max)
    return points


class SimNode(PlenNode):
    """Renders frames of a flow in a worker thread and publishes them with their truth."""

    def __init__(self, qos: QoSProfile | None = None):
        super().__init__("sim_node")
        self.worker = Worker(self._run, "sim")
        self.config = SimConfig(**declare_parameters(self, PARAMS))
        self.add_on_set_parameters_callback(validator(PARAMS, self._apply))
        if self.config.bit_depth not in (8, 16):
            raise ValueError(f"parameter 'bit_depth' must be 8 or 16, got {self.config.bit_depth}")
        qos = qos or data_qos(self.config.qos_depth)
        self.simulator = Simulator(self.config.preset, self.config.flow, self.config.particles, self.config.seed,
                                   n_frames=self.config.frames or 101, fps=self.config.fps,
                                   bit_depth=self.config.bit_depth)
        self.diagnostics = StageDiagnostics(self, expected_rate_hz=self.config.fps)
        self.image_publisher = self.create_publisher(Image, self.config.image_topic, qos)
        self.truth_publisher = self.create_publisher(PointCloud2, self.config.truth_topic, qos)
        self.frames_published = 0
        self.done = threading.Event()
        self.get_logger().info(f"{self.config.flow} seen by {self.config.preset}: {self.config.particles} particles, "
                               f"{self.config.fps:g} fps, {self.config.frames or 'endless'} frames")
        self.worker.start()

    def _apply(self, changed: dict) -> str | None:
        for name, value in changed.items():
            setattr(self.config, name, value)
        if "fps" in changed:
            self.diagnostics.expected_rate_hz = float(changed["fps"])
        return None

    def _run(self) -> None:
        try:
            wanted = self.config.wait_for_subscribers
            while not self.worker.stopping and self.image_publisher.get_subscription_count() < wanted:
                time.sleep(SUBSCRIBER_POLL_S)
            start_ns = self.get_clock().now().nanoseconds
            wall_start = time.monotonic()
            elapsed_ns = 0  # stamp offset of frame k: sum of the periods so far (fps may change)
            k = 0
            while not self.worker.stopping and (self.config.frames == 0 or k < self.config.frames):
                fps = self.config.fps
                due = wall_start + elapsed_ns / NS_PER_S
                self.worker.sleep_until(due)
                if self.worker.stopping:
                    break
                started = time.perf_counter()
                self.diagnostics.frame_in()
                stamp_ns = start_ns + elapsed_ns
                frame = self.simulator.frame(k)
                header_id = self.config.frame_id
                with self.worker.guard:
                    if self.worker.closed:
                        break
                    self.image_publisher.publish(array_to_image(frame.image, stamp_ns, header_id))
                    self.truth_publisher.publish(array_to_cloud(truth_points(frame, fps), stamp_ns, header_id))
                self.frames_published += 1
                if time.monotonic() > due + 1.0 / fps:
                    self.diagnostics.skip("late_frame")  # rendering slower than the frame rate
                self.diagnostics.set("particles", len(frame.truth))
                self.diagnostics.frame_out(time.perf_counter() - started)
                elapsed_ns += round(NS_PER_S / fps)
                k += 1
            self.worker.wait_for_acks((self.image_publisher, self.truth_publisher))
            with self.worker.guard:
                if not self.worker.closed:
                    self.get_logger().info(f"simulation {'stopped' if self.worker.stopping else 'finished'}: "
                                           f"{self.frames_published} frames published")
        except (ValueError, ArithmeticError) as error:
            self.diagnostics.error = str(error)
            self.get_logger().error(f"simulation stopped: {error}")
        finally:
            with self.worker.guard:
                if not self.worker.closed:
                    self.diagnostics.publish()
            self.done.set()
            if self.config.frames and self.config.shutdown_when_done and not self.worker.stopping:
                self.request_shutdown()

    def close(self) -> None:
        self.worker.stop(timeout_s=5.0)


def main(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C or shutdown; returns the exit status."""
    return run_node(SimNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
