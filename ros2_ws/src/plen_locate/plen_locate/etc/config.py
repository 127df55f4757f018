"""Settings of the ETC locator, one frozen dataclass with every threshold and its unit."""
from __future__ import annotations

import enum
import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any


class BestEstimate(str, enum.Enum):
    """How the up to three per-lens-type estimates of one particle become one (thesis 3.5).

    RESIDUAL: the estimate with the lowest per-view triangulation residual (thesis rule 1).
    INTENSITY: the estimate whose particle images have the highest mean intensity, i.e. the
        most focused lens type (thesis rule 2).
    MEAN: the inverse-residual-squared weighted mean of the estimates; its lens_type is 255.
    NONE: no merge; every per-type estimate is reported.
    """

    RESIDUAL = "residual"
    INTENSITY = "intensity"
    MEAN = "mean"
    NONE = "none"


class BorderMode(str, enum.Enum):
    """What to do with particle images cut by the micro-image border (the thesis's main error).

    A particle image is "cut" when its distance from the lens centre plus
    ``border_particle_radius_px`` exceeds the usable micro-image radius: part of it is then
    missing and its centroid is pulled towards the lens centre (thesis 3.3.2, ch. 5-7).

    OFF: treated like any other image (the thesis's behaviour).
    REJECT: dropped before epipolar grouping.
    EXCLUDE: used for grouping, left out of triangulation (groups keeping fewer than
        ``min_views`` uncut views are dropped).
    WEIGHT: used for grouping, weighted by ``border_weight`` in triangulation.
    SYMMETRIC: the centroid window of an image near the border keeps only pixels whose mirror
        through the centroid is also inside the aperture (`CentroidWindow`), which removes the
        pull towards the lens centre; images keeping less than ``border_min_kept_fraction``
        of their window's mass are dropped.
    """

    OFF = "off"
    REJECT = "reject"
    EXCLUDE = "exclude"
    WEIGHT = "weight"
    SYMMETRIC = "symmetric"


@dataclass(frozen=True)
class EtcConfig:
    """Every setting of `EtcLocator`. Intensities are fractions of the white level (see
    `plen_locate.etc.detection`); distances in image pixels unless the name says otherwise.

    Attributes
    ----------
    bit_depth : int
        Bits per pixel of the frames' data (0: the dtype's, 8 for mono8, 16 for mono16).
    white_floor : float
        Pixels darker than this fraction of the white image's bright level are ignored (0-1).
    background_half_width_px : int
        w of eq. (13): the boxcar background is (2w+1)^2 px (thesis psize 5; 3 suits the
        synthetic R5, whose defocused images of other particles underlie the sharp ones).
    noise_threshold : float
        Band-passed values at or below it are zeroed (thesis bpass threshold).
    peak_threshold : float
        Minimum band-passed peak value of a particle image (thesis 0.02 of full scale; 0.05
        halves the ghosts on the synthetic R5 at no cost in located particles).
    peak_half_width_px : int
        A peak is the brightest pixel of its (2h+1)^2 neighbourhood.
    centroid_radius_px : float
        r' of the circular centroid window, eq. (15)-(16).
    centroid_refine_iterations : int
        Extra soft-window passes centred on the previous estimate (0: thesis single pass).
    crowded_radius_px : float
        Radius of a second, smaller centroid window (0: off); where its centroid differs from
        the full window's by more than ``crowded_tolerance_px`` (a neighbouring particle image
        inside the window), the small window's centroid is used.
    crowded_tolerance_px : float
    usable_radius_px : float
        Micro-image radius used (0: the calibration's ``radius_px``); pixels and particle
        images outside it are ignored.
    epipolar_tolerance_px : float
        L_e of eq. (17): largest distance of a particle image from the epipolar line (thesis 0.5).
    disparity_tolerance_px : float
        Largest spread of the along-baseline disparities of the three edges of an ETC triangle
        (all three equal for images of one point; 0 disables the check).
    virtual_depth_min, virtual_depth_max : float
        Valid virtual-depth range (thesis [2, 12]); pairs and estimates outside it are dropped.
    error_filter_epsilon : float
        epsilon of eq. (18): an image whose mean L_e exceeds epsilon times its group's mean is
        dropped (0 disables; thesis 1.2-2).
    error_filter_floor_px : float
        Images whose mean L_e is below this are never dropped by eq. (18).
    min_views : int
        Fewest particle images a triangulated estimate may use (3: one ETC triangle).
    robust_iterations : int
        Iteratively reweighted least-squares passes of the triangulation (Cauchy weights
        ``1 / (1 + (r / robust_scale_px)^2)``): views spoilt by overlapping particle images fade out.
    robust_scale_px : float
        Residual scale of the Cauchy weights (about the centroid noise of clean views).
    outlier_residual_px : float
        After the reweighting, views whose residual exceeds it are dropped and the group re-solved.
    completion : bool
        Complete each ETC group with the images found at its point's predicted positions in
        all lenses of its type (`plen_locate.etc.completion`), then re-triangulate.
    completion_rounds : int
        Completion and re-triangulation passes (each starts from the previous solution).
    completion_tolerance_px : float
        Largest distance between a predicted and a found image.
    completion_radius_px : float
        Predictions farther than this from their lens centre are not used (0: usable radius).
    min_support : float
        After completion, estimates found in less than this fraction of the lenses that should
        see them are dropped as ghosts (0 disables).
    border_mode : BorderMode
    border_particle_radius_px : float
        Radius of a particle image for the cut test (0: ``centroid_radius_px``).
    border_weight : float
        Triangulation weight of cut images under BorderMode.WEIGHT.
    border_min_kept_fraction : float
        Under BorderMode.SYMMETRIC, images whose aperture-symmetric window keeps less than this
        fraction of the full window's mass are dropped.
    best_estimate : BestEstimate
    merge_xy_mm, merge_z_mm : float
        Half-axes of the ellipsoid within which estimates of other lens types are the same
        particle (thesis xyrt, zrt), with a metric calibration. 5 mm in depth (the thesis's
        Matlab used 2): estimates of one particle from two lens types differ by up to a few mm
        in z at f/2.4, and a looser axis turns duplicates into merges (ghosts 0.024 -> 0.015
        at 1000 particles/frame, 0.045 -> 0.039 at 4000, located unchanged).
    merge_xy_px, merge_virtual_depth : float
        The same in image space, without a metric calibration.
    unconfirmed_min_support, unconfirmed_max_residual_px : float
        An estimate that no other lens type confirms (no estimate of another type within the
        merge ellipsoid) is kept only with at least this support and at most this RMS residual
        (bright ones: ``unconfirmed_bright_residual_factor`` times it). 0.4 and 0.1 px: located
        (seen) 0.896 -> 0.905, ghosts 0.015 -> 0.017 at 1000 particles/frame.
    unconfirmed_bright_intensity : float
        Mean particle-image intensity (fraction of the white level x px, `ParticleImages.mass`)
        from which an unconfirmed estimate counts as bright: a focused particle's images are
        seldom blends of faint defocused ones, which is what most unconfirmed ghosts are. On
        the synthetic R5 at 1000 particles/frame the unconfirmed estimates with residuals of
        0.09-0.2 px are real in 190 of 198 cases above 1.0, in 164 of 263 below (6 frames,
        bench_etc_accuracy's camera).
    unconfirmed_bright_residual_factor : float
        Factor on ``unconfirmed_max_residual_px`` for bright unconfirmed estimates (1: none).
    """

    bit_depth: int = 0
    white_floor: float = 0.2
    background_half_width_px: int = 3
    noise_threshold: float = 0.0
    peak_threshold: float = 0.05
    peak_half_width_px: int = 1
    centroid_radius_px: float = 2.5
    centroid_refine_iterations: int = 1
    crowded_radius_px: float = 1.8
    crowded_tolerance_px: float = 0.2
    usable_radius_px: float = 0.0
    epipolar_tolerance_px: float = 0.5
    disparity_tolerance_px: float = 1.0
    virtual_depth_min: float = 2.0
    virtual_depth_max: float = 12.0
    error_filter_epsilon: float = 0.0
    error_filter_floor_px: float = 0.1
    min_views: int = 3
    robust_iterations: int = 3
    robust_scale_px: float = 0.1
    outlier_residual_px: float = 0.3
    completion: bool = True
    completion_rounds: int = 1
    completion_tolerance_px: float = 0.5
    completion_radius_px: float = 0.0
    min_support: float = 0.3
    border_mode: BorderMode = BorderMode.SYMMETRIC
    border_particle_radius_px: float = 0.0
    border_weight: float = 0.1
    border_min_kept_fraction: float = 0.3
    best_estimate: BestEstimate = BestEstimate.INTENSITY
    merge_xy_mm: float = 0.5
    merge_z_mm: float = 5.0
    merge_xy_px: float = 2.0
    merge_virtual_depth: float = 1.0
    unconfirmed_min_support: float = 0.4
    unconfirmed_max_residual_px: float = 0.1
    unconfirmed_bright_intensity: float = 1.0
    unconfirmed_bright_residual_factor: float = 2.2

    def __post_init__(self) -> None:
        object.__setattr__(self, "border_mode", BorderMode(self.border_mode))
        object.__setattr__(self, "best_estimate", BestEstimate(self.best_estimate))
        check_ranges(self, CONFIG_RANGES)
        if self.virtual_depth_min >= self.virtual_depth_max:
            raise ValueError(f"EtcConfig: virtual_depth_min {self.virtual_depth_min} must be below "
                             f"virtual_depth_max {self.virtual_depth_max}")

    @property
    def particle_radius_px(self) -> float:
        """Radius used by the border (cut) test."""
        return self.border_particle_radius_px or self.centroid_radius_px

    def with_updates(self, **changes: Any) -> "EtcConfig":
        """A copy with ``changes`` applied (validated)."""
        return replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        """Plain values (enums as their strings)."""
        return {k: (v.value if isinstance(v, enum.Enum) else v) for k, v in asdict(self).items()}


def check_ranges(config, ranges: dict[str, tuple[float, float]]) -> None:
    """ValueError naming the setting of a settings dataclass that is not finite or out of range.

    Every float field must be finite; each field named in ``ranges`` must lie in its inclusive
    (low, high). Shared by `EtcConfig` and the refocus package's settings.
    """
    name = type(config).__name__
    for f in fields(config):
        value = getattr(config, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"{name}.{f.name} must be finite, got {value}")
    for key, (low, high) in ranges.items():
        value = getattr(config, key)
        if not low <= value <= high:
            raise ValueError(f"{name}.{key} = {value} is outside [{low}, {high}]")


#: inclusive ranges of the numeric settings (also used for the node's parameter descriptors)
CONFIG_RANGES: dict[str, tuple[float, float]] = {
    "bit_depth": (0, 16),
    "white_floor": (0.0, 0.99),
    "background_half_width_px": (1, 15),
    "noise_threshold": (0.0, 1.0),
    "peak_threshold": (0.0, 10.0),
    "peak_half_width_px": (1, 10),
    "centroid_radius_px": (1.0, 10.0),
    "centroid_refine_iterations": (0, 5),
    "crowded_radius_px": (0.0, 10.0),
    "crowded_tolerance_px": (0.0, 5.0),
    "usable_radius_px": (0.0, 100.0),
    "epipolar_tolerance_px": (0.01, 5.0),
    "disparity_tolerance_px": (0.0, 20.0),
    "virtual_depth_min": (1.01, 100.0),
    "virtual_depth_max": (1.02, 1000.0),
    "error_filter_epsilon": (0.0, 10.0),
    "error_filter_floor_px": (0.0, 5.0),
    "min_views": (2, 100),
    "robust_iterations": (0, 20),
    "robust_scale_px": (0.005, 5.0),
    "outlier_residual_px": (0.01, 10.0),
    "completion_rounds": (1, 5),
    "completion_tolerance_px": (0.01, 5.0),
    "completion_radius_px": (0.0, 100.0),
    "min_support": (0.0, 1.0),
    "border_particle_radius_px": (0.0, 10.0),
    "border_weight": (0.0, 1.0),
    "border_min_kept_fraction": (0.0, 1.0),
    "merge_xy_mm": (0.0, 100.0),
    "merge_z_mm": (0.0, 1000.0),
    "merge_xy_px": (0.0, 100.0),
    "merge_virtual_depth": (0.0, 100.0),
    "unconfirmed_min_support": (0.0, 1.0),
    "unconfirmed_max_residual_px": (0.0, 10.0),
    "unconfirmed_bright_intensity": (0.0, 1000.0),
    "unconfirmed_bright_residual_factor": (1.0, 100.0),
}


#: parameters of etc_node that are not EtcConfig settings (the node's own)
NODE_ONLY_PARAMETERS = ("calibration_file", "white_images", "input_topic", "output_topic", "shard_index",
                        "shard_count", "shard_period_s", "qos_depth", "expected_rate_hz")


def config_from_mapping(values: dict, source: str = "settings") -> EtcConfig:
    """EtcConfig from a mapping of setting names to values; unknown names raise ValueError.

    Integers are accepted for float settings; enums by their string value.
    """
    known = {f.name: f for f in fields(EtcConfig)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ValueError(f"{source}: unknown ETC setting(s) {unknown}; known: {sorted(known)}")
    defaults = EtcConfig()
    converted = {}
    for name, value in values.items():
        default = getattr(defaults, name)
        if isinstance(default, enum.Enum):
            try:
                converted[name] = type(default)(value)
            except ValueError as error:
                raise ValueError(f"{source}: {name} = {value!r} is not one of "
                                 f"{[m.value for m in type(default)]}") from error
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise ValueError(f"{source}: {name} must be true or false, got {value!r}")
            converted[name] = value
        elif isinstance(default, int):
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"{source}: {name} must be an integer, got {value!r}")
            converted[name] = value
        elif isinstance(default, float):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{source}: {name} must be a number, got {value!r}")
            converted[name] = float(value)
        else:
            converted[name] = value
    try:
        return EtcConfig(**converted)
    except ValueError as error:
        raise ValueError(f"{source}: {error}") from error
