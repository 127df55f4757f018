"""Settings of the refocus locator (thesis 3.2) and of plen's own raw depth estimator.

Distances are in pixels of the image they apply to: `RefocusConfig` in total-focus-image pixels
(which are sensor pixels at output scale 1), `RawDepthConfig` in sensor pixels. Intensities are
fractions of full scale (total-focus image) or of the white level (raw frames).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from plen_locate.camera import N_LENS_TYPES
from plen_locate.etc.config import check_ranges

#: lens type of the RxLive maps <name>_Depth_Far, _Depth_Mid, _Depth_Near (in that order).
#: Appendix D of the thesis labels B1, B2, B3 far-, mid- and near-field lenses, and its
#: Appendix B pairs Far/Mid/Near with B1/B2/B3; `MetricModel` calls them types 0, 1, 2.
DEFAULT_LENS_TYPE_OF_FAR_MID_NEAR = (0, 1, 2)


def check_lens_type_mapping(mapping) -> tuple[int, int, int]:
    """``mapping`` as a tuple if it is a permutation of the lens types 0..2, else ValueError."""
    values = tuple(int(t) for t in mapping)
    if sorted(values) != list(range(N_LENS_TYPES)):
        raise ValueError("lens types of the far/mid/near depth maps must be a permutation of 0, 1, 2, "
                         f"got {list(mapping)}")
    return values


@dataclass(frozen=True)
class RefocusConfig:
    """Every setting of `RefocusLocator` (total-focus image + one depth map per lens type).

    Attributes
    ----------
    output_scale : float
        Total-focus pixels per sensor pixel (RxLive can export reduced resolutions; the
        thesis's exports were 1024 x 1024 for the 2048 x 2048 sensor, scale 0.5). 0: inferred
        from the image size against the calibration's sensor. Pixel (u, w) of an image of
        scale s lies at sensor position ``x_px = (u + 0.5) / s - 0.5``.
    bit_depth : int
        Significant bits of the total-focus image (0: its dtype's, 8 or 16).
    background_half_width_px : int
        w of eq. (13) on the total-focus image: the boxcar background is (2w+1)^2 px; must be
        larger than a particle image's radius (a smaller box hollows the particle).
    noise_filter_px : float
        lambda_n of eq. (14): Gaussian noise filter before the band-pass (0: off). The
        thesis's refocus code used one (bpass noise scale); refocused particles are wide and
        flat-topped, and without it a particle's noisy plateau gives several peaks.
    noise_threshold : float
        Band-passed values at or below it (fraction of full scale) become 0.
    peak_threshold : float
        Minimum band-passed peak (fraction of full scale) of a particle (thesis pkthresh 30/255).
    peak_half_width_px : int
        A peak is the brightest pixel of its (2h+1)^2 neighbourhood (thesis pkfnd sz / 2).
    centroid_radius_px : float
        r' of the circular centroid window, eq. (15)-(16): slightly larger than a particle.
    centroid_refine_iterations : int
        Extra soft-window centroid passes on the previous estimate (0: thesis single pass).
    depth_radius_px : float
        Radius of the circle of depth samples around each particle (thesis 1.25 x psize).
    min_depth_samples : int
        A map's median counts only with at least this many surviving samples (thesis drt: 7).
    outlier_sigma : float
        Samples farther than this many standard deviations from the median are rejected,
        repeatedly until none is (thesis 2).
    max_rejection_iterations : int
        Bound on the rejection passes.
    virtual_depth_min, virtual_depth_max : float
        Depth samples outside this range are not depths (the thesis's code dropped v <= 2;
        the default keeps everything a camera of v > 1 can see).
    """

    output_scale: float = 0.0
    bit_depth: int = 0
    background_half_width_px: int = 11
    noise_filter_px: float = 1.0
    noise_threshold: float = 0.0
    peak_threshold: float = 0.06
    peak_half_width_px: int = 8
    centroid_radius_px: float = 8.0
    centroid_refine_iterations: int = 1
    depth_radius_px: float = 8.0
    min_depth_samples: int = 8
    outlier_sigma: float = 2.0
    max_rejection_iterations: int = 20
    virtual_depth_min: float = 1.0
    virtual_depth_max: float = 100.0

    def __post_init__(self) -> None:
        check_ranges(self, REFOCUS_CONFIG_RANGES)
        if self.virtual_depth_min >= self.virtual_depth_max:
            raise ValueError(f"RefocusConfig: virtual_depth_min {self.virtual_depth_min} must be below "
                             f"virtual_depth_max {self.virtual_depth_max}")

    def with_updates(self, **changes: Any) -> "RefocusConfig":
        """A copy with ``changes`` applied (validated)."""
        return replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


#: inclusive ranges of the numeric settings (also the node's parameter descriptors)
REFOCUS_CONFIG_RANGES: dict[str, tuple[float, float]] = {
    "output_scale": (0.0, 4.0),
    "bit_depth": (0, 16),
    "background_half_width_px": (1, 50),
    "noise_filter_px": (0.0, 20.0),
    "noise_threshold": (0.0, 1.0),
    "peak_threshold": (0.0, 1.0),
    "peak_half_width_px": (1, 30),
    "centroid_radius_px": (1.0, 40.0),
    "centroid_refine_iterations": (0, 5),
    "depth_radius_px": (0.5, 100.0),
    "min_depth_samples": (1, 100000),
    "outlier_sigma": (0.5, 10.0),
    "max_rejection_iterations": (1, 1000),
    "virtual_depth_min": (0.0, 1000.0),
    "virtual_depth_max": (1.0, 1e6),
}


@dataclass(frozen=True)
class RawDepthConfig:
    """Every setting of `RawDepthEstimator` (raw frame -> depth maps and total focus).

    Attributes
    ----------
    bit_depth : int
        Significant bits of the raw frames (0: the dtype's).
    white_floor : float
        Pixels whose white level is below this fraction of the bright level are not used.
    usable_radius_px : float
        Micro-image radius used (0: the calibration's ``radius_px``).
    background_half_width_px : int
        Boxcar half width of the band-pass before peak detection (eq. 13, thesis psize 5).
    peak_threshold : float
        Minimum band-passed peak, in raw pixel values as a fraction of full scale.
    peak_half_width_px : int
        A particle image is the brightest pixel of its (2h+1)^2 neighbourhood.
    patch_radius_px : int
        Half size of the (2r+1)^2 correlation template around each particle image.
    epipolar_tolerance_px : float
        Candidate partners (integer peaks) may lie this far from the epipolar line; the
        refined match must lie within ``match_tolerance_px`` of it.
    match_tolerance_px : float
        Largest distance of a sub-pixel match from the epipolar line.
    min_correlation : float
        Matches with a normalised cross-correlation below this are rejected (confidence).
    min_sharpness : float
        Matches whose correlation peak drops less than this one pixel away are rejected: a
        defocused (flat) particle image correlates well at any shift and fixes no depth.
    min_overlap_px : int
        Fewest pixels the template and the partner window must share inside both apertures.
    virtual_depth_min, virtual_depth_max : float
        Depth search range.
    link_agreement : float
        A link whose depth differs by more than this fraction from the depth voted by the
        links of either of its images joins no group (it paired two different particles).
    position_tolerance_px : float
        ... nor one whose images' virtual points (each at its own voted depth) lie farther
        apart than this many micro-image pixels (times the depth, in the virtual image).
    min_views : int
        Fewest particle images of a group (one particle in one lens type).
    depth_radius_px : float
        Each group writes its depth into a disc of this radius around its virtual point.
    render_radius_px : float
        Each grouped micro-image is rendered into a disc of this radius around the group's
        virtual point (the core of the refocused particle).
    min_render_weight : float
        Rendered pixels are divided by max(views, this): a group of few views renders dim.
    """

    bit_depth: int = 0
    white_floor: float = 0.2
    usable_radius_px: float = 0.0
    background_half_width_px: int = 5
    peak_threshold: float = 0.02
    peak_half_width_px: int = 2
    patch_radius_px: int = 2
    epipolar_tolerance_px: float = 1.0
    match_tolerance_px: float = 0.6
    min_correlation: float = 0.8
    min_sharpness: float = 0.04
    min_overlap_px: int = 12
    virtual_depth_min: float = 1.6
    virtual_depth_max: float = 14.0
    link_agreement: float = 0.1
    position_tolerance_px: float = 2.0
    min_views: int = 2
    depth_radius_px: float = 8.0
    render_radius_px: float = 5.0
    min_render_weight: float = 6.0

    def __post_init__(self) -> None:
        check_ranges(self, RAW_DEPTH_CONFIG_RANGES)
        if self.virtual_depth_min >= self.virtual_depth_max:
            raise ValueError(f"RawDepthConfig: virtual_depth_min {self.virtual_depth_min} must be below "
                             f"virtual_depth_max {self.virtual_depth_max}")

    def with_updates(self, **changes: Any) -> "RawDepthConfig":
        return replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


RAW_DEPTH_CONFIG_RANGES: dict[str, tuple[float, float]] = {
    "bit_depth": (0, 16),
    "white_floor": (0.0, 0.99),
    "usable_radius_px": (0.0, 100.0),
    "background_half_width_px": (1, 15),
    "peak_threshold": (0.0, 1.0),
    "peak_half_width_px": (1, 10),
    "patch_radius_px": (1, 8),
    "epipolar_tolerance_px": (0.1, 5.0),
    "match_tolerance_px": (0.05, 5.0),
    "min_correlation": (-1.0, 1.0),
    "min_sharpness": (0.0, 2.0),
    "min_overlap_px": (3, 1000),
    "virtual_depth_min": (1.01, 100.0),
    "virtual_depth_max": (1.02, 1000.0),
    "link_agreement": (0.0, 10.0),
    "position_tolerance_px": (0.01, 20.0),
    "min_views": (2, 1000),
    "depth_radius_px": (0.5, 50.0),
    "render_radius_px": (1.0, 50.0),
    "min_render_weight": (0.0, 1000.0),
}


@dataclass(frozen=True)
class CorrelationEtcConfig:
    """Settings of `CorrelationEtcLocator` beyond the `EtcConfig` it shares with `EtcLocator`.

    Attributes
    ----------
    patch_radius_px, epipolar_tolerance_px, match_tolerance_px, min_correlation, min_sharpness,
    min_overlap_px
        As in `RawDepthConfig`: the correlation of particle images between same-type neighbours.
    link_sigma_px : float
        Standard deviation of a sharp correlation displacement (px); a link's weight in the
        position refinement is ``(sharpness / reference) ^ 2 / link_sigma^2``.
    centroid_sigma_px : float
        Standard deviation of the centroid of an image clear of the aperture border.
    cut_centroid_sigma_px : float
        ... of an image cut by the border (its centroid is pulled towards the lens centre).
    """

    patch_radius_px: int = 2
    epipolar_tolerance_px: float = 1.5
    match_tolerance_px: float = 0.6
    min_correlation: float = 0.8
    min_sharpness: float = 0.04
    min_overlap_px: int = 12
    link_sigma_px: float = 0.3
    centroid_sigma_px: float = 0.15
    cut_centroid_sigma_px: float = 1.0

    def __post_init__(self) -> None:
        check_ranges(self, {**{k: RAW_DEPTH_CONFIG_RANGES[k] for k in (
            "patch_radius_px", "epipolar_tolerance_px", "match_tolerance_px", "min_correlation", "min_sharpness",
            "min_overlap_px")}, "link_sigma_px": (1e-3, 10.0), "centroid_sigma_px": (1e-3, 10.0),
            "cut_centroid_sigma_px": (1e-3, 100.0)})

    def with_updates(self, **changes: Any) -> "CorrelationEtcConfig":
        return replace(self, **changes)


def config_from_mapping(cls, values: dict, source: str = "settings", base=None):
    """A `RefocusConfig`, `RawDepthConfig` or `CorrelationEtcConfig` from a name -> value mapping.

    The values replace those of ``base`` (default: the class's defaults). Unknown names and
    values of the wrong type raise ValueError naming ``source``; integers are accepted for
    float settings.
    """
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ValueError(f"{source}: unknown {cls.__name__} setting(s) {unknown}; known: {sorted(known)}")
    defaults = cls()
    converted = {}
    for name, value in values.items():
        default = getattr(defaults, name)
        if isinstance(default, bool) or isinstance(value, bool):
            raise ValueError(f"{source}: {name} = {value!r}: expected a number")
        if isinstance(default, int) and not isinstance(value, int):
            raise ValueError(f"{source}: {name} must be an integer, got {value!r}")
        if isinstance(default, float) and not isinstance(value, (int, float)):
            raise ValueError(f"{source}: {name} must be a number, got {value!r}")
        converted[name] = float(value) if isinstance(default, float) else value
    try:
        return replace(base, **converted) if base is not None else cls(**converted)
    except ValueError as error:
        raise ValueError(f"{source}: {error}") from None


#: `RefocusConfig` of the refocus locator on plen's own depth maps (`RawRefocusLocator`): each
#: group of micro-images writes its depth into a whole disc of `RawDepthConfig.depth_radius_px`
#: (8 px: 201 pixels), so a particle's depth must hold at least 60 % of its circle of samples;
#: a circle that catches only the rim of a disc is a wrong depth or a ghost.
RAW_REFOCUS_CONFIG = RefocusConfig(min_depth_samples=120)
