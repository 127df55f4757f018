"""Camera set-ups of the thesis as ready-made calibrations.

Each :class:`CameraPreset` holds a full :class:`~plen_locate.calibration.Calibration`
(sensor, micro-lens lattice, metric model) plus what the thesis used around it:
f-number, particle diameters and measurement volume.

Sources (thesis chapters 5-7):

``macro_f2.4``
    Fixed-field test, R5 f/2.4, 85 mm lens, Table 6; same-type lens vectors
    (40.28, -0.003) and (20.14, 34.88) px; 60 x 60 x 60 mm target volume
    (section 3.4); target dots 5.927 mm apart with diameter/spacing 1/20.
``micro_f26``
    Rising oil drop, R5 f/26, 105 mm lens, Table 9; same-type vectors
    (0.011, 40.73) and (35.26, 20.35) px (lattice columns horizontal);
    6 x 6 x 2 mm volume; 40 um particles.
``vortex``
    Vortex tank, R5 f/2.4, 85 mm lens, Table 10 (calibrated through the tank
    wall, in water); same lattice vectors as ``macro_f2.4``; 60 x 60 x 60 mm
    volume; 0.5-0.6 mm particles.

What the thesis does not give, and how it is filled in (also in README.md):

* Lattice origin: the thesis gives only vectors.  A type-0 lens is put within
  half a pixel of the sensor centre; ``calibrate_mla`` measures the real one.
* Micro-image radius: 0.95 x half the nearest-neighbour pitch (micro-images
  "just touching" at the right aperture, thesis Fig. 2b, minus a vignetted rim).
* Volume position along z: the thesis gives sizes only.  The volume's far face
  is put where the model gives v = 2 on the optical axis (the TCP conjugate, the
  farthest depth that three same-type lenses still see together), and the
  stated depth extends from there towards the camera.
* Best-focus virtual depth per lens type: not given.  Appendix D labels B1, B2,
  B3 as far-, mid- and near-field lenses (our types 0, 1, 2).  A micro-lens
  focused at v_i blurs a point at v in proportion to |1/v - 1/v_i| (thin lens,
  1/f_i = (1 + 1/v_i) / B), so the usable range [2, v_max] is split into three
  bands of equal width in 1/v and each type is focused at its band's centre.
  v_max = 9.35 for the f/2.4 camera (thesis ch. 5: variance grows beyond it),
  7.5 for the f/26 camera (the thesis's generic range 2-7.5, Appendix A).
* micro_f26 uses the magnifying root of eq. 19 (see ``MetricModel``): with
  Table 9's T_L = 485.69 mm and f = 105 mm the reducing root would give a
  24 mm wide, 40 mm deep view, while the thesis reports a 6 x 6 x 2 mm
  volume with the channel walls just outside the view; the magnifying root gives
  a 5.2 mm wide view and 2.3 mm of depth for v in [2, 7.5].
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from .calibration import Calibration, SensorSpec
from .camera import MetricModel, MicroLensArray

__all__ = ["CameraPreset", "PRESETS", "equal_blur_focus_depths", "get_preset"]

R5_SENSOR = SensorSpec(width_px=2048, height_px=2048, pixel_size_mm=0.0055)
RADIUS_FRACTION_OF_HALF_PITCH = 0.95


@dataclass(frozen=True)
class CameraPreset:
    """A thesis camera set-up.

    Attributes
    ----------
    name : str
    description : str
    calibration : Calibration
        Sensor, micro-lens lattice and metric model.
    f_number : float
        Working f-number of the camera (its micro-lens array): 2.4 or 26.
    particle_diameters_mm : tuple of float
        Particle (or target dot) diameters used in the experiment, mm.
    volume_mm : ((x_lo, x_hi), (y_lo, y_hi), (z_lo, z_hi))
        Measurement volume in the camera optical frame, mm.
    best_focus_virtual_depth : (3,) tuple of float
        Virtual depth at which lens types 0, 1, 2 are sharpest (derived, see module doc).
    max_virtual_depth : float
        Upper end of the usable virtual-depth range.
    source : str
        Where in the thesis the numbers come from.
    """

    name: str
    description: str
    calibration: Calibration
    f_number: float
    particle_diameters_mm: tuple[float, ...]
    volume_mm: tuple[tuple[float, float], tuple[float, float], tuple[float, float]]
    best_focus_virtual_depth: tuple[float, float, float]
    max_virtual_depth: float
    source: str

    @property
    def metric(self) -> MetricModel:
        return self.calibration.metric

    @property
    def microlens(self) -> MicroLensArray:
        return self.calibration.microlens


def equal_blur_focus_depths(max_virtual_depth: float, min_virtual_depth: float = 2.0) -> tuple[float, float, float]:
    """Focus depths of three lens types that split [v_min, v_max] into equal-blur bands.

    Blur of a point at v in a lens focused at v_i grows with |1/v - 1/v_i|, so the
    bands are equal in 1/v; each type's focus is its band's centre in 1/v.
    Returned in increasing order (far-field type first).
    """
    inv_far, inv_near = 1.0 / min_virtual_depth, 1.0 / max_virtual_depth
    width = (inv_far - inv_near) / 3.0
    return tuple(float(1.0 / (inv_far - (k + 0.5) * width)) for k in range(3))


def _preset(
    name: str,
    description: str,
    *,
    focal_length_mm: float,
    focus_distance_mm: float,
    mla_sensor_distance_mm: tuple[float, float, float],
    x0_mm: float,
    y0_mm: float,
    k1: float,
    k2: float,
    d1: float,
    d2: float,
    dD: float,
    same_type_vectors_px: tuple[tuple[float, float], tuple[float, float]],
    origin_px: tuple[float, float],
    f_number: float,
    particle_diameters_mm: tuple[float, ...],
    volume_size_mm: tuple[float, float, float],
    max_virtual_depth: float,
    source: str,
    magnifying_conjugate: bool = False,
) -> CameraPreset:
    sensor = copy.deepcopy(R5_SENSOR)
    s1, s2 = same_type_vectors_px
    pitch = float(np.linalg.norm(s1)) / np.sqrt(3.0)
    microlens = MicroLensArray.from_same_type_vectors(
        origin_px, s1, s2, radius_px=round(RADIUS_FRACTION_OF_HALF_PITCH * pitch / 2.0, 2)
    )
    metric = MetricModel(
        focal_length_mm=focal_length_mm, focus_distance_mm=focus_distance_mm,
        mla_sensor_distance_mm=np.array(mla_sensor_distance_mm), x0_mm=x0_mm, y0_mm=y0_mm,
        k1=k1, k2=k2, d1=d1, d2=d2, dD=dD, pixel_size_mm=sensor.pixel_size_mm,
        sensor_width_px=sensor.width_px, sensor_height_px=sensor.height_px,
        magnifying_conjugate=magnifying_conjugate,
    )
    # v = 2 is the same image plane (z' = B_L) for every lens type; field curvature moves it in z.
    cx, cy = metric.principal_point_px
    far_mm = float(metric.image_to_object(cx, cy, 2.0, 0)[2])
    sx, sy, sz = volume_size_mm
    volume = ((-sx / 2.0, sx / 2.0), (-sy / 2.0, sy / 2.0), (far_mm - sz, far_mm))
    return CameraPreset(
        name=name, description=description,
        calibration=Calibration(sensor=sensor, microlens=microlens, metric=metric, extra={"preset": name}),
        f_number=f_number, particle_diameters_mm=particle_diameters_mm, volume_mm=volume,
        best_focus_virtual_depth=equal_blur_focus_depths(max_virtual_depth),
        max_virtual_depth=max_virtual_depth, source=source,
    )


F24_SAME_TYPE_VECTORS_PX = ((40.28, -0.003), (20.14, 34.88))
F26_SAME_TYPE_VECTORS_PX = ((0.011, 40.73), (35.26, 20.35))
F24_MAX_VIRTUAL_DEPTH = 9.35

PRESETS: dict[str, CameraPreset] = {
    preset.name: preset
    for preset in (
        _preset(
            "macro_f2.4", "R5 f/2.4 with an 85 mm lens, fixed-field (traversed dot target) test",
            focal_length_mm=85.0, focus_distance_mm=624.82, mla_sensor_distance_mm=(0.334, 0.336, 0.347),
            x0_mm=2.91, y0_mm=1.54, k1=5.54e-5, k2=5.83e-7, d1=4.81e-6, d2=1.52e-9, dD=3.88,
            same_type_vectors_px=F24_SAME_TYPE_VECTORS_PX, origin_px=(1023.87, 1023.21), f_number=2.4,
            particle_diameters_mm=(5.927 / 20.0,), volume_size_mm=(60.0, 60.0, 60.0),
            max_virtual_depth=F24_MAX_VIRTUAL_DEPTH,
            source="thesis ch. 5: Table 6, section 5.2 lattice vectors, section 3.4 volume, section 5.1 target",
        ),
        _preset(
            "micro_f26", "R5 f/26 with a 105 mm lens, rising oil drop in a 6 x 6 mm glycerol channel",
            focal_length_mm=105.0, focus_distance_mm=485.69, mla_sensor_distance_mm=(2.02, 2.00, 1.98),
            x0_mm=-1.15e-3, y0_mm=5.09e-4, k1=5.94e-5, k2=-1.72e-6, d1=1.60e-4, d2=5.64e-5, dD=1.82e-3,
            same_type_vectors_px=F26_SAME_TYPE_VECTORS_PX, origin_px=(1023.62, 1023.34), f_number=26.0,
            particle_diameters_mm=(0.040,), volume_size_mm=(6.0, 6.0, 2.0), max_virtual_depth=7.5,
            magnifying_conjugate=True,
            source="thesis ch. 6: Table 9, section 6.2 lattice vectors and volume, section 6.1 particles",
        ),
        _preset(
            "vortex", "R5 f/2.4 with an 85 mm lens, toroidal vortex in a water tank",
            focal_length_mm=85.0, focus_distance_mm=983.30, mla_sensor_distance_mm=(0.388, 0.397, 0.407),
            x0_mm=-9.22, y0_mm=-1.07, k1=1.16e-5, k2=-8.20e-8, d1=1.19e-5, d2=7.78e-8, dD=0.423,
            same_type_vectors_px=F24_SAME_TYPE_VECTORS_PX, origin_px=(1023.87, 1023.21), f_number=2.4,
            particle_diameters_mm=(0.5, 0.6), volume_size_mm=(60.0, 60.0, 60.0),
            max_virtual_depth=F24_MAX_VIRTUAL_DEPTH,
            source="thesis ch. 7: Table 10, section 7.2 lattice vectors, section 7.1 volume and particles",
        ),
    )
}


def get_preset(name: str) -> CameraPreset:
    """A copy of the named preset (its calibration may be edited freely).

    Raises
    ------
    KeyError
        For an unknown name; the message lists the known ones.
    """
    try:
        return copy.deepcopy(PRESETS[name])
    except KeyError:
        raise KeyError(f"unknown camera preset {name!r}; known presets: {', '.join(sorted(PRESETS))}") from None
