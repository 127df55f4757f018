"""Seeded white images of cameras unlike the presets: lattices cut by the sensor edge, any vignetting.

`white_case` draws one camera from a seeded family around a preset's lattice (the cases
`calibrate_mla` must handle, issue #14.2): the lattice shifted anywhere (so the outer
micro-images are cut by the sensor edge) and rotated within +-0.5 degrees, per-type vignetting
from none (flat discs) to strong, the main lens's cos^4 fall-off on or off, a dark offset, 8 or
16 bit and one to three whites to average. Its truth is the drawn `MicroLensArray`.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from plen_driver.synth.render import OpticsParams, SensorParams, SyntheticCamera
from plen_locate.camera import MicroLensArray
from plen_locate.presets import get_preset

__all__ = ["WhiteCase", "white_case"]


@dataclass(frozen=True)
class WhiteCase:
    """White images of one drawn camera and the lattice that made them.

    Attributes
    ----------
    whites : list of (H, W) uint8 or uint16 arrays
    microlens : MicroLensArray
        The true lattice.
    vignetting : (3,) float
        Per-type fall-off ``s`` of ``1 - s (r/R)^2`` inside the micro-images.
    cos4 : bool
    bit_depth : int
    dark_offset_e : float
    rotation_deg : float
    """

    whites: list
    microlens: MicroLensArray
    vignetting: tuple
    cos4: bool
    bit_depth: int
    dark_offset_e: float
    rotation_deg: float


def white_case(seed: int, preset: str = "macro_f2.4", size_px: tuple[int, int] | None = None) -> WhiteCase:
    """One seeded camera of the family and its whites.

    Parameters
    ----------
    seed : int
    preset : str
        The lattice (pitch, radius) and metric model to start from.
    size_px : (width, height), optional
        A sensor crop (the principal point is its centre); default the preset's sensor.
    """
    rng = np.random.default_rng(seed)
    calibration = get_preset(preset).calibration
    true = calibration.microlens
    metric = calibration.metric
    width, height = size_px or (calibration.sensor.width_px, calibration.sensor.height_px)
    origin = np.asarray(true.origin_px, dtype=np.float64) - [(calibration.sensor.width_px - width) / 2.0,
                                                             (calibration.sensor.height_px - height) / 2.0]
    metric = dataclasses.replace(metric, sensor_width_px=width, sensor_height_px=height)
    rotation_deg = float(rng.uniform(-0.5, 0.5))
    angle = np.radians(rotation_deg)
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    pitch = float(np.hypot(*true.a1_px))
    origin = origin + rng.uniform(0.0, pitch, 2)
    microlens = MicroLensArray(origin, rotation @ true.a1_px, rotation @ true.a2_px, true.radius_px)
    strength = float(rng.uniform(0.0, 0.6))
    vignetting = tuple(float(v) for v in np.sort(strength * rng.uniform(0.3, 1.0, 3))[::-1])
    cos4 = bool(rng.integers(2))
    bit_depth = int(rng.choice([8, 16]))
    dark_offset_e = float(rng.uniform(0.0, 1500.0))
    camera = SyntheticCamera(microlens, metric, OpticsParams(lens_vignetting=vignetting, main_lens_cos4=cos4),
                             SensorParams(dark_offset_e=dark_offset_e))
    level = float(rng.uniform(0.3, 0.9))
    whites = [camera.render_white(rng, level=level, bit_depth=bit_depth) for _ in range(int(rng.integers(1, 4)))]
    return WhiteCase(whites, microlens, vignetting, cos4, bit_depth, dark_offset_e, rotation_deg)
