"""Settings of the refocus locator (thesis 3.2) and of plen's own raw depth estimator.

Distances are in pixels of the image they apply to: `RefocusConfig` in total-focus-image pixels
(which are sensor pixels at output scale 1), `RawDepthConfig` in sensor pixels. Intensities are
fractions of full scale (total-focus image) or of the white level (raw frames).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

from plen_locate import settings
from plen_locate.camera import N_LENS_TYPES
from plen_locate.settings import check_below, check_settings, setting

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

    Pixel (u, w) of a total-focus image of scale s lies at sensor position
    ``x_px = (u + 0.5) / s - 0.5``.
    """

    # RxLive can export reduced resolutions: the thesis's exports were 1024 x 1024 for the 2048 x 2048 sensor
    output_scale: float = setting(0.0, "Total-focus pixels per sensor pixel (0: inferred from the image size).",
                                  minimum=0.0, maximum=4.0)
    bit_depth: int = setting(0, "Significant bits of the total-focus image (0: 8 for mono8, 16 for mono16).",
                             minimum=0, maximum=16)
    # a box smaller than a particle image hollows the particle
    background_half_width_px: int = setting(11, "w of eq. (13) on the focus image: boxcar of (2w+1)^2 px, wider "
                                            "than a particle.", minimum=1, maximum=50)
    # the thesis's refocus code used one (bpass noise scale): refocused particles are wide and flat-topped, and
    # without it a particle's noisy plateau gives several peaks
    noise_filter_px: float = setting(1.0, "lambda_n of eq. (14): Gaussian noise filter before the band-pass "
                                     "(0: off).", minimum=0.0, maximum=20.0)
    noise_threshold: float = setting(0.0, "Band-passed values at or below it are zeroed (fraction of full scale).",
                                     minimum=0.0, maximum=1.0)
    peak_threshold: float = setting(0.06, "Minimum band-passed peak of a particle (fraction of full scale; thesis "
                                    "pkthresh 30/255).", minimum=0.0, maximum=1.0)
    peak_half_width_px: int = setting(8, "A particle is the brightest pixel of its (2h+1)^2 neighbourhood (thesis "
                                      "pkfnd sz / 2).", minimum=1, maximum=30)
    centroid_radius_px: float = setting(8.0, "r' of the circular centroid window, eq. (15)-(16): slightly larger "
                                        "than a particle.", minimum=1.0, maximum=40.0)
    centroid_refine_iterations: int = setting(1, "Soft-window centroid passes after the first (0: thesis single "
                                              "pass).", minimum=0, maximum=5)
    depth_radius_px: float = setting(8.0, "Radius of the circle of depth samples around each particle (thesis "
                                     "1.25 x psize).", minimum=0.5, maximum=100.0)
    min_depth_samples: int = setting(8, "Fewest surviving samples for a map's depth to count (thesis drt: 7).",
                                     minimum=1, maximum=100000)
    outlier_sigma: float = setting(2.0, "Samples beyond this many standard deviations from the median are "
                                   "rejected, repeatedly until none is (thesis 2).", minimum=0.5, maximum=10.0)
    max_rejection_iterations: int = setting(20, "Bound on the rejection passes.", minimum=1, maximum=1000)
    # the thesis's code dropped v <= 2; the default keeps everything a camera of v > 1 can see
    virtual_depth_min: float = setting(1.0, "Depth samples below this are not depths.", minimum=0.0, maximum=1000.0)
    virtual_depth_max: float = setting(100.0, "Depth samples above this are not depths.", minimum=1.0, maximum=1e6)

    def __post_init__(self) -> None:
        check_settings(self)
        check_below(self, "virtual_depth_min", "virtual_depth_max")

    def with_updates(self, **changes: Any) -> "RefocusConfig":
        """A copy with ``changes`` applied (validated)."""
        return replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        """The settings by name."""
        return asdict(self)


# the correlation settings `RawDepthConfig` and `CorrelationEtcConfig` share (the latter with its own defaults)
def _patch_radius_px(default: int = 2):
    return setting(default, "Half size of the (2r+1)^2 correlation template around each particle image.",
                   minimum=1, maximum=8)


def _epipolar_tolerance_px(default: float):
    return setting(default, "Candidate partners (integer peaks) may lie this far from the epipolar line.",
                   minimum=0.1, maximum=5.0)


def _match_tolerance_px(default: float = 0.6):
    return setting(default, "Largest distance of a sub-pixel match from the epipolar line.", minimum=0.05, maximum=5.0)


def _min_correlation(default: float = 0.8):
    return setting(default, "Matches with a normalised cross-correlation below this are rejected.",
                   minimum=-1.0, maximum=1.0)


def _min_sharpness(default: float = 0.04):
    # a defocused (flat) particle image correlates well at any shift and fixes no depth
    return setting(default, "Matches whose correlation peak drops less than this one pixel away are rejected.",
                   minimum=0.0, maximum=2.0)


def _min_overlap_px(default: int = 12):
    return setting(default, "Fewest pixels the template and the partner window share inside both apertures.",
                   minimum=3, maximum=1000)


@dataclass(frozen=True)
class RawDepthConfig:
    """Every setting of `RawDepthEstimator` (raw frame -> depth maps and total focus), in sensor pixels."""

    bit_depth: int = setting(0, "Significant bits of the raw frames (0: the dtype's).", minimum=0, maximum=16)
    white_floor: float = setting(0.2, "Pixels whose white level is below this fraction of the bright level are not "
                                 "used.", minimum=0.0, maximum=0.99)
    usable_radius_px: float = setting(0.0, "Micro-image radius used (0: the calibration's radius_px).",
                                      minimum=0.0, maximum=100.0)
    background_half_width_px: int = setting(5, "Boxcar half width of the band-pass before peak detection (eq. 13, "
                                            "thesis psize 5).", minimum=1, maximum=15)
    peak_threshold: float = setting(0.02, "Minimum band-passed peak, in raw pixel values as a fraction of full "
                                    "scale.", minimum=0.0, maximum=1.0)
    peak_half_width_px: int = setting(2, "A particle image is the brightest pixel of its (2h+1)^2 neighbourhood.",
                                      minimum=1, maximum=10)
    patch_radius_px: int = _patch_radius_px()
    epipolar_tolerance_px: float = _epipolar_tolerance_px(1.0)
    match_tolerance_px: float = _match_tolerance_px()
    min_correlation: float = _min_correlation()
    min_sharpness: float = _min_sharpness()
    min_overlap_px: int = _min_overlap_px()
    virtual_depth_min: float = setting(1.6, "Smallest virtual depth searched.", minimum=1.01, maximum=100.0)
    virtual_depth_max: float = setting(14.0, "Largest virtual depth searched.", minimum=1.02, maximum=1000.0)
    # such a link paired two different particles
    link_agreement: float = setting(0.1, "A link whose depth differs by more than this fraction from the depth voted "
                                    "by the links of either of its images joins no group.", minimum=0.0, maximum=10.0)
    position_tolerance_px: float = setting(2.0, "... nor one whose images' virtual points (each at its own voted "
                                           "depth) lie farther apart (micro-image px times the depth).",
                                           minimum=0.01, maximum=20.0)
    min_views: int = setting(2, "Fewest particle images of a group (one particle in one lens type).",
                             minimum=2, maximum=1000)
    depth_radius_px: float = setting(8.0, "Each group writes its depth into a disc of this radius around its "
                                     "virtual point.", minimum=0.5, maximum=50.0)
    render_radius_px: float = setting(5.0, "Each grouped micro-image is rendered into a disc of this radius around "
                                      "the group's virtual point (the refocused particle's core).",
                                      minimum=1.0, maximum=50.0)
    min_render_weight: float = setting(6.0, "Rendered pixels are divided by max(views, this): a group of few views "
                                       "renders dim.", minimum=0.0, maximum=1000.0)

    def __post_init__(self) -> None:
        check_settings(self)
        check_below(self, "virtual_depth_min", "virtual_depth_max")

    def with_updates(self, **changes: Any) -> "RawDepthConfig":
        """A copy with ``changes`` applied (validated)."""
        return replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        """The settings by name."""
        return asdict(self)


@dataclass(frozen=True)
class CorrelationEtcConfig:
    """Settings of `CorrelationEtcLocator` beyond the `EtcConfig` it shares with `EtcLocator`.

    The correlation settings are those of `RawDepthConfig`; a link's weight in the position
    refinement is ``(sharpness / reference) ^ 2 / link_sigma_px^2``.
    """

    patch_radius_px: int = _patch_radius_px()
    epipolar_tolerance_px: float = _epipolar_tolerance_px(1.5)
    match_tolerance_px: float = _match_tolerance_px()
    min_correlation: float = _min_correlation()
    min_sharpness: float = _min_sharpness()
    min_overlap_px: int = _min_overlap_px()
    link_sigma_px: float = setting(0.3, "Standard deviation of a sharp correlation displacement.",
                                   minimum=1e-3, maximum=10.0)
    centroid_sigma_px: float = setting(0.15, "Standard deviation of the centroid of an image clear of the aperture "
                                       "border.", minimum=1e-3, maximum=10.0)
    # its centroid is pulled towards the lens centre
    cut_centroid_sigma_px: float = setting(1.0, "Standard deviation of the centroid of an image cut by the border.",
                                           minimum=1e-3, maximum=100.0)

    def __post_init__(self) -> None:
        check_settings(self)

    def with_updates(self, **changes: Any) -> "CorrelationEtcConfig":
        """A copy with ``changes`` applied (validated)."""
        return replace(self, **changes)


def config_from_mapping(cls, values: dict, source: str = "settings", base=None):
    """A `RefocusConfig`, `RawDepthConfig` or `CorrelationEtcConfig` from a name -> value mapping over ``base``.

    The rules of `plen_locate.settings`; ValueError names ``source``.
    """
    return settings.config_from_mapping(cls, values, source, base)


#: `RefocusConfig` of the refocus locator on plen's own depth maps (`RawRefocusLocator`): each
#: group of micro-images writes its depth into a whole disc of `RawDepthConfig.depth_radius_px`
#: (8 px: 201 pixels), so a particle's depth must hold at least 60 % of its circle of samples;
#: a circle that catches only the rim of a disc is a wrong depth or a ghost.
RAW_REFOCUS_CONFIG = RefocusConfig(min_depth_samples=120)
