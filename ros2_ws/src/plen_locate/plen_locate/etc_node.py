"""etc_node: live ETC particle location of raw plenoptic frames.

Subscribes ``/plen/image_raw`` (sensor_msgs/Image, mono8 or mono16), runs
`plen_locate.etc.EtcLocator` on every frame of its shard and publishes
``/plen/particles`` (sensor_msgs/PointCloud2) with the frame's header: fields x, y, z
(float32, metres, camera optical frame ``plen_camera_optical``: z forward, x right, y down;
NaN without a metric calibration, then ``is_dense`` is false), intensity, residual_px,
virtual_depth (float32), lens_type (uint8; 255 = merged from several lens types), n_views
(uint8, clipped at 255) — `plen_locate.common.clouds.PARTICLE_DTYPE`.

Sharding (scale-out over several etc_node processes on one topic): a node processes a frame
only when the frame's shard, computed from its header stamp alone, equals ``shard_index``
(`shard_of`; the rule is in `plen_locate.common.locator_node`).

A frame of the wrong size or encoding, or with a short buffer, is logged once per kind,
counted on /diagnostics (``skipped.<kind>``) and skipped; the node keeps running. Every ETC
threshold is a parameter (see `PARAMS`, `config/etc_node.yaml`); changing one rebuilds the
locator (about a second).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from rclpy.qos import QoSProfile
from sensor_msgs.msg import Image
from std_msgs.msg import Header

from plen_locate import topics
from plen_locate.common.image_cdr import SerializedImage
from plen_locate.common.images import ImageFormatError, image_to_array
from plen_locate.common.locator_node import LocatorNode, LocatorNodeConfig, shard_of
from plen_locate.common.node_main import run_node
from plen_locate.common.params import ParamSpec
from plen_locate.common.stamps import ns_to_stamp
from plen_locate.etc.config import NODE_ONLY_PARAMETERS, EtcConfig, config_from_mapping
from plen_locate.etc.locator import EtcLocator
from plen_locate.settings import setting, settings_of

#: the public names, with `shard_of` (from the common shell, named here too)
__all__ = ["ETC_PARAMS", "NODE_PARAMS", "PARAMS", "shard_of", "EtcNodeConfig",
           "EtcNode", "main"]

ETC_PARAMS = settings_of(EtcConfig)
WHITE_IMAGES_PARAM = ParamSpec("white_images", "", "White image file(s) of the set-up, comma-separated "
                               "(averaged).", read_only=True)


@dataclass(frozen=True, kw_only=True)
class EtcNodeConfig(LocatorNodeConfig):
    """Everything the node is built from (the ROS parameters of `PARAMS`)."""

    calibration_file: str = setting("", "Calibration YAML (needs the microlens section; metric for x, y, z).",
                                    read_only=True)
    input_topic: str = setting(topics.IMAGE_RAW, "Raw frames (sensor_msgs/Image mono8/mono16).", read_only=True)
    white_images: tuple[str, ...] = ()
    etc: EtcConfig = EtcConfig()

    @staticmethod
    def from_parameters(values: dict) -> "EtcNodeConfig":
        """Config from parameter values; ValueError for a bad combination."""
        EtcNodeConfig.require_calibration_file(values)
        whites = tuple(p.strip() for p in str(values["white_images"]).split(",") if p.strip())
        if not whites:
            raise ValueError("parameter white_images is required (comma-separated image files)")
        EtcNodeConfig.check_shard(values)
        etc = config_from_mapping({spec.name: values[spec.name] for spec in ETC_PARAMS}, source="etc_node parameters")
        return EtcNodeConfig.with_values(values, white_images=whites, etc=etc)

    @property
    def input_topics(self) -> tuple[str]:
        return (self.input_topic,)

    @property
    def locator_settings(self) -> EtcConfig:
        return self.etc


NODE_PARAMS = (*settings_of(EtcNodeConfig), WHITE_IMAGES_PARAM)
PARAMS = NODE_PARAMS + ETC_PARAMS
if {spec.name for spec in NODE_PARAMS} != set(NODE_ONLY_PARAMETERS):  # settings files rely on the list
    raise ImportError("etc_node: NODE_PARAMS and etc.config.NODE_ONLY_PARAMETERS differ")


class EtcNode(LocatorNode):
    """Thin ROS shell around `EtcLocator`; see the module docstring."""

    def __init__(self, qos: QoSProfile | None = None):
        super().__init__("etc_node", PARAMS, EtcNodeConfig, qos)

    @cached_property
    def white(self) -> np.ndarray:
        """The set-up's white image (read once: white_images is read-only)."""
        from plen_locate.etc.method import load_white

        return load_white(self.config.white_images)

    def load_inputs(self) -> None:
        self.log_startup(f"loading white image(s) {', '.join(self.config.white_images)}")
        _ = self.white

    def make_locator(self, config: EtcNodeConfig) -> EtcLocator:
        return EtcLocator(self.calibration, self.white, config.etc)

    def start_inputs(self, qos: QoSProfile) -> None:
        self.expected_shape = (self.calibration.sensor.height_px, self.calibration.sensor.width_px)
        self.frames_located = 0
        # serialized frames (raw): the pixels stay a view on the received bytes (`common.image_cdr`)
        self.subscription = self.subscribe_frames(Image, self.config.input_topic, qos, self._on_image, _read_image,
                                                  self.config.max_waiting_frames, raw=True)

    # ------------------------------------------------------------------ frames
    def _on_image(self, msg: SerializedImage, header: Header, stamp_ns: int) -> None:
        start = time.perf_counter()
        self.frame_clock.begin()
        try:
            pixels = image_to_array(msg, self.expected_shape)
        except ImageFormatError as error:
            self.skip(error.kind, f"frame of stamp {stamp_ns} ns skipped: {error}", header)
            return
        self.frame_clock.lap("convert")
        try:
            table = self.locator.locate(pixels)
        except ValueError as error:  # a FrameRefused (noise, a white) is counted under its kind
            self.skip(getattr(error, "kind", "locate"), f"frame of stamp {stamp_ns} ns skipped: {error}", header)
            return
        self.frame_clock.lap("locate")
        level = self.locator.last_level
        if level.warning:
            self.diagnostics.warn(level.warning, message=f"frame of stamp {stamp_ns} ns: {level.message}")
        self.publish_particles(table, header, start, bit_depth=level.bit_depth)
        self.frames_located += 1


def _read_image(raw: bytes) -> tuple[SerializedImage, Header]:
    """A serialized sensor_msgs/Image and its header (`CdrFormatError`, with its kind, when refused)."""
    msg = SerializedImage.parse(raw)
    return msg, Header(stamp=ns_to_stamp(msg.stamp_ns), frame_id=msg.frame_id)


def main(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C or shutdown; returns the exit status."""
    return run_node(EtcNode, args)


if __name__ == "__main__":
    import sys

    sys.exit(main())
