"""A seeded family of whole synthetic cameras around a preset (issue #14.1).

`draw_camera(seed)` draws one camera that no test was tuned to; `camera_family(n)` draws n of them
for benchmarks (a row per camera, then median and worst). Every drawn quantity and its range:

========================  ==========================================================================
lattice pitch             the preset's x (1 + U(-1 %, +1 %)), micro-image radius scaled with it
lattice rotation          U(-0.5, +0.5) degrees about the preset's orientation
lattice origin            anywhere: uniform over one same-type cell, so the outer micro-images are
                          cut by the sensor edge wherever they fall
lens-type arrangement     which of the three interlaced classes carries which type: the origin's
                          cell position gives the cyclic shift, ``mirrored`` the mirror colouring
                          (basis (a1 - a2, a1) instead of (a1, a2))
vignetting                per type a rim fall-off s in U(10 %, 60 %) (type 0, the shortest focal
                          length, strongest) and a profile shape (`psf.VIGNETTING_PROFILES`);
                          the main lens's cos^4 on or off
best-focus depths         the preset's per type x (1 + U(-10 %, +10 %)), kept in increasing order
point-spread model        one of `psf.PSF_MODELS`
B_i, T_L                  the preset's x (1 + U(-1 %, +1 %)) each
scene background          U(0, 10 %) of the white level, on the frames only (`OpticsParams.ambient_e`)
dark offsets              frames and white each U(0, 1500) e-, drawn apart; one gain for both
sensor                    full well U(10 000, 20 000) e-, read noise U(5, 25) e-, full scale
                          (gain) U(1.0, 1.25) x (full well + the larger dark offset)
format                    mono8 or mono16; 2048x2048, 2048x1536 or 1936x1216 px (5.5 um pixels)
white                     level U(0.3, 0.9) of full well at an unvignetted lens centre; 1-3 whites
========================  ==========================================================================

Truth: `DrawnCamera.calibration` is the exact `Calibration` (sensor, lattice, metric model) the
camera renders with. `calibrate_mla` names the lens types from their vignetting, so it may label
them as any consistent relabelling of the truth; `DrawnCamera.type_relabelling` finds it.
"""
from __future__ import annotations

import dataclasses
import functools
import itertools
from dataclasses import dataclass, field

import numpy as np

from plen_driver.synth.psf import PSF_MODELS, VIGNETTING_PROFILES
from plen_driver.synth.render import OpticsParams, SensorParams, SyntheticCamera
from plen_locate.calibration import Calibration, SensorSpec
from plen_locate.camera import N_LENS_TYPES, MetricModel, MicroLensArray
from plen_locate.presets import get_preset

__all__ = ["DrawnCamera", "FAMILY_RANGES", "SENSOR_SIZES_PX", "camera_family", "draw_camera"]

SENSOR_SIZES_PX = ((2048, 2048), (2048, 1536), (1936, 1216))
#: the range of every drawn scalar (tests check the draws against it)
FAMILY_RANGES = {
    "pitch_scale": (0.99, 1.01),
    "rotation_deg": (-0.5, 0.5),
    "rim_falloff": (0.10, 0.60),
    "focus_scale": (0.90, 1.10),
    "focus_distance_scale": (0.99, 1.01),
    "mla_sensor_distance_scale": (0.99, 1.01),
    "background_fraction": (0.0, 0.10),
    "dark_offset_e": (0.0, 1500.0),
    "full_well_e": (10000.0, 20000.0),
    "read_noise_e": (5.0, 25.0),
    "full_scale_factor": (1.0, 1.25),
    "white_level": (0.3, 0.9),
    "n_whites": (1, 3),
}


def _uniform(rng: np.random.Generator, name: str, size=None):
    low, high = FAMILY_RANGES[name]
    return rng.uniform(low, high, size)


def _draw(rng: np.random.Generator) -> dict:
    """Every drawn parameter, always all of them in this order (an override never shifts another draw)."""
    falloff = np.sort(_uniform(rng, "rim_falloff", N_LENS_TYPES))[::-1]
    drawn = {
        "size_px": SENSOR_SIZES_PX[int(rng.integers(len(SENSOR_SIZES_PX)))],
        "pitch_scale": float(_uniform(rng, "pitch_scale")),
        "rotation_deg": float(_uniform(rng, "rotation_deg")),
        "origin_cell": tuple(float(u) for u in rng.uniform(0.0, 1.0, 2)),
        "mirrored": bool(rng.integers(2)),
        "lens_vignetting": tuple(float(s) for s in falloff),
        "lens_vignetting_profile": tuple(str(p) for p in rng.choice(VIGNETTING_PROFILES, N_LENS_TYPES)),
        "main_lens_cos4": bool(rng.integers(2)),
        "focus_scale": tuple(float(f) for f in _uniform(rng, "focus_scale", N_LENS_TYPES)),
        "psf": str(rng.choice(PSF_MODELS)),
        "focus_distance_scale": float(_uniform(rng, "focus_distance_scale")),
        "mla_sensor_distance_scale": tuple(float(f) for f in _uniform(rng, "mla_sensor_distance_scale",
                                                                          N_LENS_TYPES)),
        "background_fraction": float(_uniform(rng, "background_fraction")),
        "dark_offset_e": float(_uniform(rng, "dark_offset_e")),
        "white_dark_offset_e": float(_uniform(rng, "dark_offset_e")),
        "full_well_e": float(_uniform(rng, "full_well_e")),
        "read_noise_e": float(_uniform(rng, "read_noise_e")),
        "full_scale_factor": float(_uniform(rng, "full_scale_factor")),
        "bit_depth": int(rng.choice([8, 16])),
        "white_level": float(_uniform(rng, "white_level")),
        "n_whites": int(rng.integers(FAMILY_RANGES["n_whites"][0], FAMILY_RANGES["n_whites"][1] + 1)),
    }
    return drawn


@dataclass(frozen=True, eq=False)
class DrawnCamera:
    """One camera of the family: its synthetic camera, its true calibration and how it was drawn.

    Attributes
    ----------
    seed : int
    preset : str
        The preset the family is drawn around.
    calibration : Calibration
        The truth: sensor, lattice (`MicroLensArray`) and metric model the camera renders with.
    optics : OpticsParams
        Drawn vignetting, best-focus depths, point-spread model; ``ambient_e`` is the background.
    sensor : SensorParams
        Drawn full well, read noise, the frames' dark offset and the gain (``full_scale_e``).
    bit_depth : int
        8 (mono8) or 16 (mono16), frames and whites.
    background_fraction : float
        Light on the frames that the white lacks, as a fraction of the white level
        (``optics.ambient_e = background_fraction * white_level * full_well_e``).
    white_dark_offset_e : float
        The white's dark offset (e-); the frames have ``sensor.dark_offset_e``.
    white_level : float
        The white's signal at an unvignetted lens centre, a fraction of full well.
    n_whites : int
        Whites to average (`render_white`'s default).
    psf : str
        The point-spread model (`psf.PSF_MODELS`).
    volume_mm : ((x_lo, x_hi), (y_lo, y_hi), (z_lo, z_hi))
        The preset's measurement volume, its far face at v = 2 of the drawn model.
    parameters : dict
        Every drawn value (after overrides), as `draw_camera` lists them.
    """

    seed: int
    preset: str
    calibration: Calibration
    optics: OpticsParams
    sensor: SensorParams
    bit_depth: int
    background_fraction: float
    white_dark_offset_e: float
    white_level: float
    n_whites: int
    psf: str
    volume_mm: tuple
    parameters: dict = field(repr=False)

    @functools.cached_property
    def camera(self) -> SyntheticCamera:
        """The `SyntheticCamera` of the drawn lattice, model, optics and sensor (built on first use)."""
        return SyntheticCamera(self.calibration.microlens, self.calibration.metric, self.optics, self.sensor)

    @property
    def microlens(self) -> MicroLensArray:
        """The true lattice."""
        return self.calibration.microlens

    @property
    def metric(self) -> MetricModel:
        """The true metric model."""
        return self.calibration.metric

    @property
    def size_px(self) -> tuple[int, int]:
        """(width, height) of the sensor."""
        return self.calibration.sensor.width_px, self.calibration.sensor.height_px

    def render_white(self, rng: np.random.Generator, n: int | None = None) -> list[np.ndarray]:
        """``n`` (default `n_whites`) white images at the white's own dark offset, no background."""
        count = self.n_whites if n is None else int(n)
        return [self.camera.render_white(rng, self.white_level, self.bit_depth, self.white_dark_offset_e)
                for _ in range(count)]

    def render(self, particles, rng: np.random.Generator, frame_index: int = 0, stamp_ns: int = 0):
        """A particle frame (`SyntheticCamera.render`) at the camera's bit depth, with its background."""
        return self.camera.render(particles, rng, self.bit_depth, frame_index, stamp_ns)

    def render_dot_target(self, pose, spacing_mm: float, dot_diameter_mm: float, rng: np.random.Generator,
                          **kwargs):
        """A dot-target frame (`SyntheticCamera.render_dot_target`) at the camera's bit depth."""
        kwargs.setdefault("bit_depth", self.bit_depth)
        return self.camera.render_dot_target(pose, spacing_mm, dot_diameter_mm, rng, **kwargs)

    def with_background(self, fraction: float) -> "DrawnCamera":
        """The same camera with a frame background of ``fraction`` of the white level."""
        fraction = float(fraction)
        if not (np.isfinite(fraction) and fraction >= 0.0):
            raise ValueError(f"background fraction must be >= 0, got {fraction}")
        optics = dataclasses.replace(self.optics, ambient_e=_ambient_e(fraction, self.white_level, self.sensor))
        parameters = dict(self.parameters, background_fraction=fraction)
        return dataclasses.replace(self, optics=optics, background_fraction=fraction, parameters=parameters)

    def arrangement(self) -> str:
        """Lens-type arrangement: the type of the lens nearest the sensor centre, 'm' when mirrored."""
        width, height = self.size_px
        ij, _ = self.microlens.nearest_lens([[(width - 1) / 2.0, (height - 1) / 2.0]])
        return f"{int(self.microlens.lens_type(ij[0, 0], ij[0, 1]))}{'m' if self.parameters['mirrored'] else ''}"

    def type_relabelling(self, fitted: MicroLensArray, margin_px: float | None = None) -> tuple[tuple, float]:
        """The relabelling of ``fitted``'s lens types that best matches the truth, and its share.

        Parameters
        ----------
        fitted : MicroLensArray
            A lattice fitted to this camera's whites.
        margin_px : float, optional
            Lenses compared: true centres this far inside the sensor (default the radius + 1 px).

        Returns
        -------
        order : (3,) tuple of int
            ``order[fitted type] = true type``.
        share : float
            Fraction of the compared lenses whose relabelled type is the true one.
        """
        width, height = self.size_px
        margin = self.microlens.radius_px + 1.0 if margin_px is None else float(margin_px)
        table = self.microlens.lenses(width, height, margin_px=margin)
        ij, _ = fitted.nearest_lens(table.centres_px)
        types = np.asarray(fitted.lens_type(ij[:, 0], ij[:, 1]))
        shares = {order: float(np.mean(np.asarray(order)[types] == table.types))
                  for order in itertools.permutations(range(N_LENS_TYPES))}
        order = max(shares, key=shares.get)
        return order, shares[order]

    def describe(self) -> str:
        """One line for tables: every drawn parameter, short."""
        p = self.parameters
        width, height = self.size_px
        vignetting = "/".join(f"{s:.2f}{name[:2]}" for s, name in zip(p["lens_vignetting"],
                                                                       p["lens_vignetting_profile"]))
        b_scale = "/".join(f"{100 * (f - 1):+.2f}" for f in p["mla_sensor_distance_scale"])
        focus = "/".join(f"{v:.2f}" for v in self.optics.best_virtual_depth)
        return (f"seed {self.seed:>3} {width}x{height} {self.bit_depth:>2}b pitch {100 * (p['pitch_scale'] - 1):+.2f}% "
                f"rot {p['rotation_deg']:+.3f} arr {self.arrangement():<2} vig {vignetting} "
                f"cos4 {'y' if p['main_lens_cos4'] else 'n'} v* {focus} psf {self.psf} B% {b_scale} "
                f"T_L {100 * (p['focus_distance_scale'] - 1):+.2f}% bg {100 * self.background_fraction:.1f}% "
                f"dark {self.sensor.dark_offset_e:.0f}/{self.white_dark_offset_e:.0f}e "
                f"rn {self.sensor.read_noise_e:.0f}e "
                f"fw {self.sensor.full_well_e:.0f}e white {self.white_level:.2f}x{self.n_whites}")


def _ambient_e(fraction: float, white_level: float, sensor: SensorParams) -> float:
    return float(fraction * white_level * sensor.full_well_e)


def draw_camera(seed: int, preset: str = "macro_f2.4", **overrides) -> DrawnCamera:
    """One seeded camera of the family around a preset.

    Parameters
    ----------
    seed : int
        Same seed, same camera (whatever the overrides: every parameter is always drawn).
    preset : str
        The camera set-up (`plen_locate.presets`) whose lattice, metric model, best-focus depths
        and volume the family varies.
    **overrides
        Any drawn parameter by name, replacing the draw (see the module table): ``size_px``
        (width, height), ``pitch_scale``, ``rotation_deg``, ``origin_cell`` (two fractions of the
        same-type cell), ``mirrored``, ``lens_vignetting`` (3 rim fall-offs),
        ``lens_vignetting_profile``, ``main_lens_cos4``, ``focus_scale`` (3), ``psf``,
        ``focus_distance_scale``, ``mla_sensor_distance_scale`` (3), ``background_fraction``,
        ``dark_offset_e``, ``white_dark_offset_e``, ``full_well_e``, ``read_noise_e``,
        ``full_scale_factor``, ``bit_depth``, ``white_level``, ``n_whites``.

    Raises
    ------
    ValueError
        An unknown override (the message lists the known ones).
    """
    parameters = _draw(np.random.default_rng([int(seed), 14]))
    unknown = sorted(set(overrides) - set(parameters))
    if unknown:
        raise ValueError(f"unknown camera parameter(s) {', '.join(unknown)}; known: {', '.join(parameters)}")
    parameters.update(overrides)
    p = parameters
    base = get_preset(preset)
    width, height = (int(n) for n in p["size_px"])
    true = base.calibration.microlens
    angle = np.radians(p["rotation_deg"])
    turn = p["pitch_scale"] * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    a1, a2 = turn @ true.a1_px, turn @ true.a2_px
    if p["mirrored"]:  # the other 3-colouring of the same lattice: types t -> -t (mod 3)
        a1, a2 = a1 - a2, a1
    unit = MicroLensArray(np.zeros(2), a1, a2, true.radius_px * p["pitch_scale"])
    s1, s2 = unit.same_type_vectors()
    u1, u2 = p["origin_cell"]
    origin = np.array([(width - 1) / 2.0, (height - 1) / 2.0]) + u1 * s1 + u2 * s2
    microlens = MicroLensArray(origin, a1, a2, unit.radius_px)
    metric = dataclasses.replace(
        base.metric, focus_distance_mm=base.metric.focus_distance_mm * p["focus_distance_scale"],
        mla_sensor_distance_mm=base.metric.mla_sensor_distance_mm * np.asarray(p["mla_sensor_distance_scale"]),
        sensor_width_px=width, sensor_height_px=height)
    sensor_spec = SensorSpec(width, height, base.calibration.sensor.pixel_size_mm)
    calibration = Calibration(sensor=sensor_spec, microlens=microlens, metric=metric,
                              extra={"preset": preset, "family_seed": int(seed)})
    dark = max(p["dark_offset_e"], p["white_dark_offset_e"])
    sensor = SensorParams(full_well_e=p["full_well_e"], read_noise_e=p["read_noise_e"],
                          dark_offset_e=p["dark_offset_e"],
                          full_scale_e=p["full_scale_factor"] * (p["full_well_e"] + dark))
    focus = tuple(sorted(float(v) * f for v, f in zip(base.best_focus_virtual_depth, p["focus_scale"])))
    optics = OpticsParams(best_virtual_depth=focus, lens_vignetting=tuple(p["lens_vignetting"]),
                          lens_vignetting_profile=tuple(p["lens_vignetting_profile"]),
                          main_lens_cos4=bool(p["main_lens_cos4"]), psf=str(p["psf"]), f_number=base.f_number,
                          ambient_e=_ambient_e(p["background_fraction"], p["white_level"], sensor))
    return DrawnCamera(int(seed), preset, calibration, optics, sensor, int(p["bit_depth"]),
                       float(p["background_fraction"]), float(p["white_dark_offset_e"]), float(p["white_level"]),
                       int(p["n_whites"]), str(p["psf"]), _volume(base, metric), parameters)


def _volume(base, metric: MetricModel) -> tuple:
    """The preset's volume, its far face moved to v = 2 on the axis of the drawn model."""
    (x_lo, x_hi), (y_lo, y_hi), (z_lo, z_hi) = base.volume_mm
    cx, cy = metric.principal_point_px
    far_mm = float(metric.image_to_object(cx, cy, 2.0, 0)[2])
    return (x_lo, x_hi), (y_lo, y_hi), (far_mm - (z_hi - z_lo), far_mm)


def camera_family(n: int = 8, preset: str = "macro_f2.4", first_seed: int = 0) -> list[DrawnCamera]:
    """Cameras of seeds ``first_seed .. first_seed + n - 1`` (their synthetic cameras built on first use)."""
    return [draw_camera(seed, preset) for seed in range(int(first_seed), int(first_seed) + int(n))]
