"""Settings of the ETC locator, one frozen dataclass with every threshold and its unit."""
from __future__ import annotations

import enum
from dataclasses import asdict, dataclass, replace
from typing import Any

from plen_locate import settings
from plen_locate.settings import check_below, check_settings, setting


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


class TypeFit(str, enum.Enum):
    """How a particle's micro-images of the three lens types become its position.

    PER_TYPE: the thesis's method (3.3, 3.5): ETC triangles of same-type lenses, one estimate per
        lens type, merged by `BestEstimate` (only points seen by three lenses of one type).
    JOINT: one fit across the types (`plen_locate.etc.cross_type`): triangles of adjacent lenses
        of any type, every view of every type in one (x, y, z') fit with each type's B
        (needs a metric calibration; without one PER_TYPE is used).
    """

    PER_TYPE = "per_type"
    JOINT = "joint"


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
    """Every setting of `EtcLocator`, each declared once (`plen_locate.settings.setting`).

    Intensities are fractions of the white level (see `plen_locate.etc.detection`); distances in
    image pixels unless the name says otherwise. The comments give the measurements behind the
    defaults.
    """

    bit_depth: int = setting(0, "Bits per pixel of the frames' data (0: 8 for mono8, 16 for mono16).",
                             minimum=0, maximum=16)
    white_floor: float = setting(0.2, "Pixels darker than this fraction of the white image's bright level are "
                                 "ignored.", minimum=0.0, maximum=0.99)
    # thesis psize 5; 3 suits the synthetic R5, whose defocused images of other particles underlie the sharp ones
    background_half_width_px: int = setting(3, "w of eq. (13): boxcar background of (2w+1)^2 px.",
                                            minimum=1, maximum=15)
    noise_threshold: float = setting(0.0, "Band-passed values at or below it are zeroed (fraction of the white "
                                     "level; thesis bpass threshold).", minimum=0.0, maximum=1.0)
    noise_threshold_sigmas: float = setting(0.0, "Also zero band-passed values up to this many times each frame's "
                                            "noise (its gap pixels' spread) at the micro-image rims' white gain "
                                            "(0: noise_threshold alone; frame_pass.FramePass).",
                                            minimum=0.0, maximum=20.0)
    # thesis 0.02 of full scale; 0.05 halves the ghosts on the synthetic R5 at no cost in located particles
    peak_threshold: float = setting(0.05, "Minimum band-passed peak of a particle image (fraction of the white "
                                    "level).", minimum=0.0, maximum=10.0)
    # flat-topped spots (defocus discs, rings, near particles at v 2-3) are hollowed by the band-pass: their peak lies
    # on the rim and their centroid is pulled (etc.large_spots). 2, 1000 particles/frame, bench_etc_accuracy
    # --cameras 8 --frames 1: see the commit that set it (1.5 and 3 tried on cameras 0 and 4)
    # off by default: over 8 family cameras it lifts the joint fit's worst located fraction 0.752 -> 0.817 and
    # cuts its worst ghosts 0.095 -> 0.050, but per_type only 0.712 -> 0.724 (median 0.820 -> 0.815) at
    # ~1.6x the locator's CPU per frame (etc3, bench_etc_accuracy / bench_etc_speed)
    large_spot_ratio: float = setting(0.0, "A peak whose band-passed value is below this times a coarse detector's "
                                      "response (5x5 minus 15x15 mean) within 2.5 px moves to that detector's maximum "
                                      "(0: off; etc.large_spots; 2 with type_fit joint: the worst camera's located "
                                      "fraction up, ghosts halved, at ~1.6x the CPU).", minimum=0.0, maximum=20.0)
    peak_half_width_px: int = setting(1, "A peak is the brightest pixel of its (2h+1)^2 neighbourhood.",
                                      minimum=1, maximum=10)
    centroid_radius_px: float = setting(2.5, "r' of the circular centroid window, eq. (15)-(16).",
                                        minimum=1.0, maximum=10.0)
    centroid_refine_iterations: int = setting(1, "Soft-window centroid passes after the first, each centred on "
                                              "the previous estimate (0: thesis single pass).", minimum=0, maximum=5)
    # where the small window's centroid differs from the full window's, a neighbouring image is inside the window
    crowded_radius_px: float = setting(1.8, "Radius of a second, smaller centroid window for crowded particle "
                                       "images (0: off).", minimum=0.0, maximum=10.0)
    crowded_tolerance_px: float = setting(0.2, "Small-window centroid used where it differs from the full "
                                          "window's by more.", minimum=0.0, maximum=5.0)
    usable_radius_px: float = setting(0.0, "Usable micro-image radius; pixels and particle images outside it are "
                                      "ignored (0: the calibration's radius_px).", minimum=0.0, maximum=100.0)
    epipolar_tolerance_px: float = setting(0.5, "L_e of eq. (17): largest distance from the epipolar line (thesis "
                                           "0.5).", minimum=0.01, maximum=5.0)
    # the three edges of a triangle of images of one point have equal disparities
    disparity_tolerance_px: float = setting(1.0, "Largest spread of the three along-baseline disparities of an ETC "
                                            "triangle (0: off).", minimum=0.0, maximum=20.0)
    virtual_depth_min: float = setting(2.0, "Smallest valid virtual depth (thesis 2); pairs and estimates outside "
                                       "the range are dropped.", minimum=1.01, maximum=100.0)
    virtual_depth_max: float = setting(12.0, "Largest valid virtual depth (thesis 12).", minimum=1.02, maximum=1000.0)
    error_filter_epsilon: float = setting(0.0, "epsilon of eq. (18): relative mean L_e above which an image leaves "
                                          "its group (0: off; thesis 1.2-2).", minimum=0.0, maximum=10.0)
    error_filter_floor_px: float = setting(0.1, "Images with mean L_e below this are never dropped by eq. (18).",
                                           minimum=0.0, maximum=5.0)
    min_views: int = setting(3, "Fewest particle images per triangulated estimate (3: one ETC triangle).",
                             minimum=2, maximum=100)
    # Cauchy weights 1 / (1 + (r / robust_scale_px)^2): views spoilt by overlapping particle images fade out
    robust_iterations: int = setting(3, "Reweighted least-squares passes of the triangulation (Cauchy weights).",
                                     minimum=0, maximum=20)
    robust_scale_px: float = setting(0.1, "Residual scale of the Cauchy weights (about the centroid noise of clean "
                                     "views).", minimum=0.005, maximum=5.0)
    outlier_residual_px: float = setting(0.3, "After the reweighting, views with a larger residual are dropped and "
                                         "the group re-solved.", minimum=0.01, maximum=10.0)
    completion: bool = setting(True, "Complete ETC groups with the images at their predicted positions in all "
                               "lenses of the type (plen_locate.etc.completion), then re-triangulate.")
    completion_rounds: int = setting(1, "Completion and re-triangulation passes.", minimum=1, maximum=5)
    # the joint fit's seeds are triangles of adjacent lenses, a pitch apart: their depth is too coarse to predict the
    # far lenses, whose views then seed second estimates; a second round predicts from the solved estimates. 2, 1000
    # particles/frame, bench_etc_accuracy --cameras 8 --frames 1: joint located median / worst 0.883 / 0.697 ->
    # 0.912 / 0.752, ghosts 0.023 / 0.111 -> 0.018 / 0.095 (3 rounds: cameras 0 and 4 as 2); per_type's
    # completion_rounds 2 left it flat (cameras 0 and 4: located 0.810 -> 0.807, 0.712 -> 0.713)
    joint_completion_rounds: int = setting(2, "Completion and re-triangulation passes of the joint fit "
                                           "(type_fit joint).", minimum=1, maximum=5)
    # a seed is solved from three views a pitch apart: its point scatters by about v times its views' centroid noise
    # and its depth by several per cent, so one particle's triangles left several seeds 0.5-3 px apart, each completed
    # and solved, and the most views kept only afterwards; the best fitting seed per particle goes on instead. Was
    # the completion tolerance (0.5 px, 0.05). bench_etc_accuracy --cameras 8 --frames 1, joint-ls2, median / worst,
    # cameras 0-7 (the 8-15 held out, the same way): at 1000 located 0.910 / 0.817 -> 0.916 / 0.841 (0.873 / 0.844 ->
    # 0.885 / 0.856), ghosts 0.022 / 0.050 -> 0.019 / 0.039 (0.020 / 0.027 -> 0.021 / 0.030), Z95 0.783 / 1.585 ->
    # 0.659 / 1.638 mm (1.093 / 1.289 -> 0.993 / 1.195); at 4000 located 0.685 / 0.483 -> 0.713 / 0.516 (0.640 /
    # 0.534 -> 0.671 / 0.570), ghosts 0.049 / 0.133 -> 0.056 / 0.130 (0.079 / 0.089 -> 0.080 / 0.092). 1.0 / 0.10,
    # 1.0 / 0.15, 1.0 / 0.30 and 2.0 / 0.15 gave 0.916-0.919 / 0.831-0.841 at 1000 on cameras 0-7
    joint_seed_tolerance_px: float = setting(1.5, "Triangle seeds of the joint fit closer than this in image space "
                                             "(and joint_seed_depth_tolerance in depth) are one: the best fitting "
                                             "one is completed (type_fit joint).", minimum=0.01, maximum=20.0)
    joint_seed_depth_tolerance: float = setting(0.15, "Relative virtual-depth difference (of ln v) within which "
                                                "triangle seeds are one (type_fit joint).", minimum=0.001,
                                                maximum=2.0)
    # issue #15: overlapping particle images pull each other's centroids (etc.deblend: ground truth, not noise).
    # Off: 1000 particles/frame, bench_etc_accuracy --cameras 8 --frames 1, joint-ls2 median / worst: ghosts
    # 0.022 / 0.050 -> 0.014 / 0.038, Z95 0.783 / 1.585 -> 0.572 / 1.582 mm, located 0.910 / 0.817 -> 0.913 / 0.828,
    # at ~2x the locator's CPU per frame (a second pass of the 3D stages; etc.deblend has the figures)
    deblend: bool = setting(False, "With type_fit joint: take each particle image's centroid again with the light of "
                            "its micro-image shared among the spots the first pass's estimates predict there, then "
                            "run the 3D stages again (plen_locate.etc.deblend; about doubles their CPU).")
    deblend_sigma_px: float = setting(0.8, "Width of the Gaussian that shares a pixel's light among the spots of its "
                                      "micro-image (deblend).", minimum=0.1, maximum=10.0)
    completion_tolerance_px: float = setting(0.5, "Largest distance between a predicted and a found particle "
                                             "image.", minimum=0.01, maximum=5.0)
    completion_radius_px: float = setting(0.0, "Predictions farther from their lens centre are not used (0: usable "
                                          "radius).", minimum=0.0, maximum=100.0)
    # a stronger ghost test, "a predicted view missing where the frame is dark", does not tell ghosts (issue #15):
    # family cameras 0-3, joint-ls2, 1000 particles/frame, 55 ghosts among 3746 estimates: none has a missing view
    # of its best lens type darker than 0.03 of the white level (nor has any true one); over all types such a view
    # flags 7 ghosts and 1074 true particles. Ghosts are second estimates of real particles, their views on its light
    min_support: float = setting(0.3, "After completion, estimates found in less than this fraction of the lenses "
                                 "that should see them are dropped as ghosts (0: off).", minimum=0.0, maximum=1.0)
    border_mode: BorderMode = setting(BorderMode.SYMMETRIC, "Handling of particle images cut by the micro-image "
                                      "border (BorderMode).")
    border_particle_radius_px: float = setting(0.0, "Particle-image radius of the cut test (0: centroid_radius_px).",
                                               minimum=0.0, maximum=10.0)
    border_weight: float = setting(0.1, "Triangulation weight of cut images with border_mode weight.",
                                   minimum=0.0, maximum=1.0)
    border_min_kept_fraction: float = setting(0.3, "With border_mode symmetric: least fraction of window mass an "
                                              "image must keep.", minimum=0.0, maximum=1.0)
    type_fit: TypeFit = setting(TypeFit.PER_TYPE, "How the lens types are combined: per-type estimates and "
                                "their merge (thesis), or one fit across the types (TypeFit).")
    best_estimate: BestEstimate = setting(BestEstimate.INTENSITY, "How the per-lens-type estimates of a particle "
                                          "become one (thesis 3.5, BestEstimate).")
    # thesis xyrt, zrt. 5 mm in depth (the thesis's Matlab used 2): estimates of one particle from two lens types
    # differ by up to a few mm in z at f/2.4, and a looser axis turns duplicates into merges (ghosts 0.024 -> 0.015
    # at 1000 particles/frame, 0.045 -> 0.039 at 4000, located unchanged)
    merge_xy_mm: float = setting(0.5, "In-plane half-axis of the same-particle ellipsoid (with a metric "
                                 "calibration).", minimum=0.0, maximum=100.0)
    merge_z_mm: float = setting(5.0, "Depth half-axis of the same-particle ellipsoid (with a metric calibration).",
                                minimum=0.0, maximum=1000.0)
    # issue #15 lever (b): with type_fit joint, each pair of estimates gets its own depth half-axis from the two
    # estimates' depth uncertainties (joint.depth_sigma_mm), at most merge_z_mm. Off: the uncertainty predicts an
    # estimate's true |dz| (Spearman 0.55 on family camera 4) but not which pairs are one particle (AUC of |dz| 0.88,
    # of |dz| / uncertainty 0.86), so a smaller axis splits one particle's estimates into ghosts: joint-ls2, 1000
    # particles/frame, 8 cameras, 1 frame, median / worst: located 0.910 / 0.817 -> 0.917 / 0.820 (2) or
    # 0.931 / 0.833 (1), ghosts 0.022 / 0.050 -> 0.029 / 0.065 or 0.066 / 0.125 (bench_etc_accuracy --depth-uncertainty)
    merge_z_sigmas: float = setting(0.0, "With type_fit joint: the depth half-axis of a pair of estimates is this "
                                    "times their combined depth uncertainty (joint.depth_sigma_mm), at most merge_z_mm "
                                    "(0: merge_z_mm for all).", minimum=0.0, maximum=100.0)
    merge_xy_px: float = setting(2.0, "In-plane half-axis of the same-particle ellipsoid (without a metric "
                                 "calibration).", minimum=0.0, maximum=100.0)
    merge_virtual_depth: float = setting(1.0, "Depth half-axis of the same-particle ellipsoid in virtual depth "
                                         "(without a metric calibration).", minimum=0.0, maximum=100.0)
    # an estimate no other lens type confirms (none of another type within the merge ellipsoid) is kept only with
    # this support and residual; 0.4 and 0.1 px: located (seen) 0.896 -> 0.905, ghosts 0.015 -> 0.017 at 1000
    # particles/frame
    unconfirmed_min_support: float = setting(0.4, "Least support of an estimate that no other lens type confirms.",
                                             minimum=0.0, maximum=1.0)
    unconfirmed_max_residual_px: float = setting(0.1, "Largest RMS residual of an estimate that no other lens type "
                                                 "confirms.", minimum=0.0, maximum=10.0)
    # a focused particle's images are seldom blends of faint defocused ones, which is what most unconfirmed ghosts
    # are: on the synthetic R5 at 1000 particles/frame the unconfirmed estimates with residuals of 0.09-0.2 px are
    # real in 190 of 198 cases above 1.0, in 164 of 263 below (6 frames, bench_etc_accuracy's camera)
    unconfirmed_bright_intensity: float = setting(1.0, "Mean particle-image intensity (fraction of the white level "
                                                  "x px, ParticleImages.mass) from which an unconfirmed estimate is "
                                                  "bright.", minimum=0.0, maximum=1000.0)
    # the frame's own centroid noise: confirmed estimates (two lens types agree: real) measure what residual a real
    # one of each type has; flat-topped or sharp-edged spots (defocus discs, rings) have larger ones than the preset's
    # soft discs, and the fixed 0.1 px dropped their real unconfirmed estimates (issue #15). 1.5, 1000 particles/frame,
    # bench_etc_accuracy --cameras 8 --frames 1: per_type worst located 0.678 -> 0.712 (median 0.819 -> 0.820), worst
    # ghosts 0.034 -> 0.038; preset camera (3 frames) located 0.808 -> 0.808, ghosts 0.017 -> 0.019. 2.0: worst
    # located 0.730 but preset ghosts 0.022
    unconfirmed_residual_factor: float = setting(1.5, "The unconfirmed residual limit is at least this factor times "
                                                 "the median residual of the frame's confirmed estimates of the "
                                                 "same lens type (0: the fixed limit alone).", minimum=0.0,
                                                 maximum=100.0)
    unconfirmed_bright_residual_factor: float = setting(2.2, "Factor on unconfirmed_max_residual_px for bright "
                                                        "unconfirmed estimates (1: none).", minimum=1.0, maximum=100.0)

    def __post_init__(self) -> None:
        check_settings(self)
        check_below(self, "virtual_depth_min", "virtual_depth_max")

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


#: parameters of etc_node that are not EtcConfig settings (the node's own; etc_node checks the list at import),
#: left out when an etc_node parameter file is read as ETC settings
NODE_ONLY_PARAMETERS = ("calibration_file", "white_images", "input_topic", "output_topic", "shard_index",
                        "shard_count", "shard_period_s", "qos_depth", "expected_rate_hz", "max_waiting_frames",
                        "wait_for_subscribers")


def config_from_mapping(values: dict, source: str = "settings") -> EtcConfig:
    """EtcConfig from a mapping of setting names to values (`plen_locate.settings` rules)."""
    return settings.config_from_mapping(EtcConfig, values, source, label="ETC")
