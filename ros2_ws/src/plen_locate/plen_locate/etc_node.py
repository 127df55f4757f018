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
from dataclasses import dataclass, fields
from functools import cached_property

import numpy as np
from rclpy.qos import QoSProfile
from sensor_msgs.msg import Image

from plen_locate import topics
from plen_locate.common.images import ImageFormatError, image_to_array
from plen_locate.common.locator_node import OUTPUT_TOPIC_PARAM, LocatorNode, LocatorNodeConfig, shard_of, stream_params
from plen_locate.common.node_main import run_node
from plen_locate.common.params import ParamSpec
from plen_locate.common.stamps import stamp_to_ns
from plen_locate.etc.config import (
    CONFIG_RANGES,
    NODE_ONLY_PARAMETERS,
    BestEstimate,
    BorderMode,
    EtcConfig,
    config_from_mapping,
)
from plen_locate.etc.locator import EtcLocator

#: the public names, with `shard_of` (from the common shell, named here too)
__all__ = ["ETC_PARAMS", "NODE_PARAMS", "PARAMS", "shard_of", "EtcNodeConfig",
           "EtcNode", "main"]

_DEFAULTS = EtcConfig()
_DESCRIPTIONS = {
    "bit_depth": "Bits per pixel of the frames' data (0: 8 for mono8, 16 for mono16).",
    "white_floor": "Pixels darker than this fraction of the white image's bright level are ignored.",
    "background_half_width_px": "w of eq. (13): boxcar background of (2w+1)^2 px.",
    "noise_threshold": "Band-passed values at or below it are zeroed (fraction of the white level).",
    "peak_threshold": "Minimum band-passed peak of a particle image (fraction of the white level).",
    "peak_half_width_px": "A peak is the brightest pixel of its (2h+1)^2 neighbourhood.",
    "centroid_radius_px": "r' of the circular centroid window, eq. (15)-(16), px.",
    "centroid_refine_iterations": "Soft-window centroid passes after the first (0: thesis single pass).",
    "crowded_radius_px": "Radius of a second, smaller centroid window for crowded particle images, px (0: off).",
    "crowded_tolerance_px": "Small-window centroid used where it differs from the full window's by more, px.",
    "usable_radius_px": "Usable micro-image radius, px (0: the calibration's radius_px).",
    "epipolar_tolerance_px": "L_e of eq. (17): largest distance from the epipolar line, px.",
    "disparity_tolerance_px": "Largest spread of the three along-baseline disparities of an ETC triangle, px (0: off).",
    "virtual_depth_min": "Smallest valid virtual depth.",
    "virtual_depth_max": "Largest valid virtual depth.",
    "error_filter_epsilon": "epsilon of eq. (18): relative L_e above which an image leaves its group (0: off).",
    "error_filter_floor_px": "Images with mean L_e below this are never dropped by eq. (18), px.",
    "min_views": "Fewest particle images per triangulated estimate.",
    "robust_iterations": "Reweighted least-squares passes of the triangulation (Cauchy weights).",
    "robust_scale_px": "Residual scale of the Cauchy weights, px.",
    "outlier_residual_px": "Views with a larger triangulation residual are dropped, px.",
    "completion": "Complete ETC groups with the images at their predicted positions in all lenses of the type.",
    "completion_rounds": "Completion and re-triangulation passes.",
    "completion_tolerance_px": "Largest distance between a predicted and a found particle image, px.",
    "completion_radius_px": "Predictions farther from their lens centre are not used, px (0: usable radius).",
    "min_support": "Estimates found in less than this fraction of the lenses that should see them are dropped.",
    "border_mode": "Handling of particle images cut by the micro-image border.",
    "border_particle_radius_px": "Particle-image radius of the cut test, px (0: centroid_radius_px).",
    "border_weight": "Triangulation weight of cut images with border_mode weight.",
    "border_min_kept_fraction": "With border_mode symmetric: least fraction of window mass an image must keep.",
    "best_estimate": "How the per-lens-type estimates of a particle become one (thesis 3.5).",
    "merge_xy_mm": "In-plane half-axis of the same-particle ellipsoid, mm (with a metric calibration).",
    "merge_z_mm": "Depth half-axis of the same-particle ellipsoid, mm (with a metric calibration).",
    "merge_xy_px": "In-plane half-axis of the same-particle ellipsoid, px (without a metric calibration).",
    "merge_virtual_depth": "Depth half-axis of the same-particle ellipsoid in virtual depth (without metric).",
    "unconfirmed_min_support": "Least support of an estimate that no other lens type confirms.",
    "unconfirmed_max_residual_px": "Largest RMS residual of an estimate that no other lens type confirms, px.",
    "unconfirmed_bright_intensity": "Mean particle-image intensity from which an unconfirmed estimate is bright.",
    "unconfirmed_bright_residual_factor": "Factor on unconfirmed_max_residual_px for bright unconfirmed estimates.",
}
_CHOICES = {"border_mode": tuple(m.value for m in BorderMode), "best_estimate": tuple(m.value for m in BestEstimate)}


def _etc_spec(name: str) -> ParamSpec:
    default = getattr(_DEFAULTS, name)
    if name in _CHOICES:
        return ParamSpec(name, default.value, _DESCRIPTIONS[name], choices=_CHOICES[name])
    low, high = CONFIG_RANGES.get(name, (None, None))
    return ParamSpec(name, default, _DESCRIPTIONS[name], minimum=low, maximum=high)


ETC_PARAMS = tuple(_etc_spec(f.name) for f in fields(EtcConfig))
NODE_PARAMS = (
    ParamSpec("calibration_file", "", "Calibration YAML (needs the microlens section; metric for x, y, z).",
              read_only=True),
    ParamSpec("white_images", "", "White image file(s) of the set-up, comma-separated (averaged).", read_only=True),
    ParamSpec("input_topic", topics.IMAGE_RAW, "Raw frames (sensor_msgs/Image mono8/mono16).", read_only=True),
    OUTPUT_TOPIC_PARAM,
    *stream_params("etc_node", "frame", n_inputs=1),
)
PARAMS = NODE_PARAMS + ETC_PARAMS
if {spec.name for spec in NODE_PARAMS} != set(NODE_ONLY_PARAMETERS):  # settings files rely on the list
    raise ImportError("etc_node: NODE_PARAMS and etc.config.NODE_ONLY_PARAMETERS differ")


@dataclass(frozen=True, kw_only=True)
class EtcNodeConfig(LocatorNodeConfig):
    """Everything the node is built from (the ROS parameters of `PARAMS`)."""

    white_images: tuple[str, ...]
    etc: EtcConfig = EtcConfig()
    input_topic: str = topics.IMAGE_RAW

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


class EtcNode(LocatorNode):
    """Thin ROS shell around `EtcLocator`; see the module docstring."""

    def __init__(self, qos: QoSProfile | None = None):
        super().__init__("etc_node", PARAMS, EtcNodeConfig, qos)

    @cached_property
    def white(self) -> np.ndarray:
        """The set-up's white image (read once: white_images is read-only)."""
        from plen_locate.etc.method import load_white

        return load_white(self.config.white_images)

    def make_locator(self, config: EtcNodeConfig) -> EtcLocator:
        return EtcLocator(self.calibration, self.white, config.etc)

    def start_inputs(self, qos: QoSProfile) -> None:
        self.expected_shape = (self.calibration.sensor.height_px, self.calibration.sensor.width_px)
        self.frames_located = 0
        self.frames_other_shard = 0
        self.subscription = self.create_subscription(Image, self.config.input_topic, self._on_image, qos)

    # ------------------------------------------------------------------ frames
    def _on_image(self, msg: Image) -> None:
        stamp_ns = stamp_to_ns(msg.header.stamp)
        if not self.config.takes(stamp_ns):
            self.frames_other_shard += 1
            return
        self.diagnostics.frame_in()
        start = time.perf_counter()
        try:
            pixels = image_to_array(msg, self.expected_shape)
        except ImageFormatError as error:
            self.skip(error.kind, f"frame of stamp {stamp_ns} ns skipped: {error}")
            return
        try:
            table = self.locator.locate(pixels)
        except ValueError as error:
            self.skip("locate", f"frame of stamp {stamp_ns} ns skipped: {error}")
            return
        self.publish_particles(table, msg.header, start)
        self.frames_located += 1


def main(args: list[str] | None = None) -> int:
    """Run the node until Ctrl-C or shutdown; returns the exit status."""
    return run_node(EtcNode, args)


if __name__ == "__main__":
    import sys

    sys.exit(main())
