"""camera_node: a live GenICam camera (through harvesters) as sensor_msgs/Image + plen_msgs/FrameInfo.

Mono8 frames are published as mono8, Mono10/Mono12/Mono16 (and the packed Mono10p/Mono12p) as
mono16, MSB-aligned (the camera's bits shifted to the top: full-scale 16 bit for every consumer).
Stamps are the camera's hardware timestamps mapped onto
the host clock when the camera gives them, else the receive time. Frames lost between camera
frame ids are counted (FrameInfo.frames_lost and /diagnostics); after a cable pull the node keeps
trying to reconnect every ``reconnect_interval_s``. Without a producer or camera it stops with one
message saying which.
"""
from __future__ import annotations

import time

from rclpy.qos import QoSProfile
from sensor_msgs.msg import Image

from plen_driver.camera import PIXEL_FORMATS, Acquirer, CameraError, CameraStream, HarvesterAcquirer
from plen_locate import topics
from plen_locate.common.diagnostics import StageDiagnostics
from plen_locate.common.images import array_to_image
from plen_locate.common.node_main import PlenNode, Worker, run_node
from plen_locate.common.params import ParamSpec, declare_parameters, validator
from plen_locate.common.qos import data_qos
from plen_locate.common.stamps import ns_to_stamp
from plen_msgs.msg import FrameInfo

PARAMS = (
    ParamSpec("cti_path", "", "GenTL producer (.cti) of the camera vendor.", read_only=True),
    ParamSpec("serial_number", "", "Camera serial number; empty = the only camera found.", read_only=True),
    ParamSpec("exposure_us", 0.0, "Exposure time in microseconds (0 = leave the camera's).", minimum=0.0,
              maximum=1e7, read_only=True),
    ParamSpec("frame_rate_hz", 0.0, "Acquisition frame rate in Hz (0 = leave the camera's).", minimum=0.0,
              maximum=10000.0, read_only=True),
    ParamSpec("pixel_format", "Mono8", "GenICam pixel format.", choices=tuple(PIXEL_FORMATS), read_only=True),
    ParamSpec("frame_id", "plen_camera_optical", "frame_id of the published frames.", read_only=True),
    ParamSpec("topic", topics.IMAGE_RAW, "Image topic.", read_only=True),
    ParamSpec("fetch_timeout_s", 1.0, "Wait at most this long for one buffer.", minimum=0.001, maximum=60.0),
    ParamSpec("reconnect_interval_s", 1.0, "Retry period after a lost connection.", minimum=0.01, maximum=600.0),
    ParamSpec("qos_depth", 20, "Publisher queue depth (reliable).", minimum=1, maximum=10000, read_only=True),
)


class CameraNode(PlenNode):
    """Publishes the frames of `CameraStream`; an acquirer may be injected (tests, other SDKs)."""

    def __init__(self, acquirer: Acquirer | None = None, qos: QoSProfile | None = None, **node_kwargs):
        super().__init__("camera_node", **node_kwargs)
        self.worker = Worker(self._acquire, "acquire")
        self.settings = declare_parameters(self, PARAMS)
        self.add_on_set_parameters_callback(validator(PARAMS, self._apply))
        s = self.settings
        acquirer = acquirer or HarvesterAcquirer(s["cti_path"], s["serial_number"], s["exposure_us"],
                                                 s["frame_rate_hz"], s["pixel_format"])
        self.stream = CameraStream(acquirer, s["reconnect_interval_s"], s["fetch_timeout_s"])
        try:
            self.stream.connect()
        except CameraError as error:
            raise ValueError(f"camera_node: {error}") from error
        self.diagnostics = StageDiagnostics(self, expected_rate_hz=s["frame_rate_hz"])
        qos = qos or data_qos(s["qos_depth"])
        self.image_publisher = self.create_publisher(Image, s["topic"], qos)
        self.info_publisher = self.create_publisher(FrameInfo, topics.FRAME_INFO, qos)
        self.worker.start()

    def _apply(self, changed: dict) -> None:
        self.stream.fetch_timeout_s = changed.get("fetch_timeout_s", self.stream.fetch_timeout_s)
        self.stream.reconnect_interval_s = changed.get("reconnect_interval_s", self.stream.reconnect_interval_s)
        return None

    def _acquire(self) -> None:
        reported_error = ""
        reported_bad = 0
        while not self.worker.stopping:
            frame = self.stream.next_frame()
            if self.stream.bad_buffers > reported_bad:
                self.diagnostics.skip("bad_buffer", self.stream.bad_buffers - reported_bad)
                reported_bad = self.stream.bad_buffers
                self.get_logger().error(self.stream.last_error)
            if frame is None:
                if self.stream.state == "reconnecting" and self.stream.last_error != reported_error:
                    reported_error = self.stream.last_error
                    self.get_logger().error(
                        f"{reported_error}; reconnecting every {self.stream.reconnect_interval_s} s")
                self.diagnostics.error = reported_error if self.stream.state == "reconnecting" else None
                if self.stream.state == "reconnecting":
                    time.sleep(min(0.05, self.stream.reconnect_interval_s))
                continue
            if reported_error:
                self.get_logger().info(f"camera reconnected (reconnects: {self.stream.reconnects})")
                reported_error = ""
            started = time.perf_counter()
            self.diagnostics.frame_in()
            if frame.lost_before:
                self.diagnostics.skip("lost_by_camera", frame.lost_before)
            info = FrameInfo(frame_id_camera=frame.frame_id, frames_lost=self.stream.lost.lost, source="camera:"
                             + (self.settings["serial_number"] or "default"))
            info.header.stamp = ns_to_stamp(frame.stamp_ns)
            info.header.frame_id = self.settings["frame_id"]
            with self.worker.guard:
                if self.worker.closed:
                    break
                self.image_publisher.publish(array_to_image(frame.pixels, frame.stamp_ns, self.settings["frame_id"]))
                self.info_publisher.publish(info)
            self.diagnostics.set("hardware_timestamps", frame.hardware_stamp)
            self.diagnostics.set("reconnects", self.stream.reconnects)
            self.diagnostics.frame_out(time.perf_counter() - started)

    def close(self) -> None:
        self.worker.stop()
        if hasattr(self, "stream"):
            self.stream.close()


def main(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C or shutdown; returns the exit status."""
    return run_node(CameraNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
