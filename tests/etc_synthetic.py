"""Small synthetic R5 set-ups for the ETC tests: a crop of the sensor with the thesis's optics.

A 512 x 512 px sensor (1/16 of the R5's) with the preset's lattice pitch and orientation and its
metric model (principal point at the crop's centre) renders in a fraction of a second and
holds ~500 micro-lenses, enough for every stage of the locator.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from plen_driver.synth.render import OpticsParams, SyntheticCamera
from plen_driver.synth.truth import Particles
from plen_locate.calibration import Calibration, SensorSpec
from plen_locate.camera import MicroLensArray
from plen_locate.presets import get_preset


@dataclasses.dataclass(frozen=True)
class SmallSetup:
    """A synthetic camera, its exact calibration and the preset it is cut from."""

    camera: SyntheticCamera
    calibration: Calibration
    particle_diameter_mm: float
    size_px: int


def small_setup(preset: str = "macro_f2.4", size_px: int = 512) -> SmallSetup:
    p = get_preset(preset)
    full = p.calibration
    shift = (full.sensor.width_px - size_px) / 2.0
    microlens = MicroLensArray(np.asarray(full.microlens.origin_px) - shift, full.microlens.a1_px,
                               full.microlens.a2_px, full.microlens.radius_px)
    metric = dataclasses.replace(full.metric, sensor_width_px=size_px, sensor_height_px=size_px)
    camera = SyntheticCamera(microlens, metric, OpticsParams(best_virtual_depth=p.best_focus_virtual_depth))
    calibration = Calibration(SensorSpec(size_px, size_px, full.sensor.pixel_size_mm), microlens, metric)
    return SmallSetup(camera, calibration, p.particle_diameters_mm[0], size_px)


def particles_in_view(setup: SmallSetup, n: int, rng: np.random.Generator, v_range=(3.5, 9.0),
                      margin_px: float = 40.0) -> Particles:
    """``n`` particles whose type-0 virtual point lies on the sensor (``margin_px`` inside) in ``v_range``."""
    metric = setup.calibration.metric
    x = rng.uniform(margin_px, setup.size_px - 1 - margin_px, n)
    y = rng.uniform(margin_px, setup.size_px - 1 - margin_px, n)
    v = rng.uniform(*v_range, n)
    xyz = np.column_stack(metric.image_to_object(x, y, v, 0))
    return Particles(np.arange(n), xyz, np.full(n, setup.particle_diameter_mm))


def write_calibration_and_white(setup: SmallSetup, directory: Path, rng: np.random.Generator) -> tuple[Path, Path]:
    """The set-up's calibration (``camera.yaml``) and one rendered white (``white.png``) in ``directory``."""
    import cv2

    from plen_locate.calibration import save_calibration

    white = directory / "white.png"
    cv2.imwrite(str(white), setup.camera.render_white(rng))
    calibration = directory / "camera.yaml"
    save_calibration(setup.calibration, calibration)
    return calibration, white
