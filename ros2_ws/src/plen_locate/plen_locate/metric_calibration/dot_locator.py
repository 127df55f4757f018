"""`DotTargetLocator`: the ETC locator of dot-target images, each dot's views gathered in every lens type."""
from __future__ import annotations

import numpy as np

from plen_locate.calibration import Calibration
from plen_locate.camera import N_LENS_TYPES
from plen_locate.etc import EtcConfig, EtcLocator, TypeEstimates
from plen_locate.etc.completion import distinct_in_unit_ball, distinct_points
from plen_locate.etc.locator import ParticleImages
from plen_locate.metric_calibration.dot_centroid import dot_centroids
from plen_locate.metric_calibration.targets import dot_target_etc_config

#: re-centred images of one lens closer than this are one dot image (the brightest stays), px: a flat-topped or
#: ring-like spot can hold two peaks, whose windows converge on the one centre
SAME_IMAGE_PX = 0.5


class DotTargetLocator(EtcLocator):
    """Per-type image-space estimates (x_px, y_px, v) of the dots of target images; every estimate seeds all types.

    The ETC locator (`plen_locate.etc.EtcLocator`) with `dot_target_etc_config` and one change:
    the guided completion starts from each ETC-group estimate in all three lens types, not only
    in its own. Each type's estimate is still triangulated from that type's views alone (the
    seed only says where to look; the second completion round predicts from the type's own
    solution), so the lens types stay independent measurements of their own virtual depth.

    Why: an ETC group needs three mutually consistent views of one type, and a dot near the
    far end of the volume (v = 3-4) has only 2-4 views per type, most of them near the rim;
    a type far from its focus there (a defocused, vignetted disc) rarely forms a triangle.
    On family camera 4 (type 0 focused at v = 2.09, rim fall-off 49 %, defocus-disc spots;
    8 poses) type 0 had 50 dots at v = 3-4 with two or more rim-free views but only 14 seeds
    and 6 estimates there (ground truth: completion from the true points keeps all 50); its
    B_0 rested on 9-15 dots over 8 poses and scattered by -0.92..+0.36 % between backgrounds.
    With every estimate seeding all types: 54-56 type-0 estimates (#14.3, benchmarks/
    bench_metric_calibration.py, README).

    Each particle image's centroid is then measured again by `dot_centroid.dot_centroids`
    (``recentre``, default on): a window re-centred on its own estimate until it settles, sized to
    the spot, on the white-corrected frame without the band-pass's clip and threshold, less a
    local flat background. The frame pass's 3.5 px window on the thresholded band-pass cuts big
    blurred discs and keeps part of the peak pixel's offset, and both pull outwards in the
    micro-image (v low, B_i high): on ground truth (benchmarks/bench_dot_centroid.py) a 3.4 px
    defocus disc's radial error was +0.07 px with the pass and +0.001 px re-centred.

    Parameters
    ----------
    calibration : plen_locate.calibration.Calibration
        Needs the ``microlens`` section; a metric section is ignored (the dots are located in
        image space, their metric model is what the targets calibrate).
    white : (H, W) array
        Averaged white image of the same set-up, [row=y, col=x].
    config : EtcConfig, optional
        Default `dot_target_etc_config` for the lattice's micro-image radius.
    recentre : bool
        Measure every particle image again with `dot_centroids` (default); False: the frame
        pass's centroids (the ETC locator's).

    Attributes
    ----------
    last_counts : dict
        The ETC locator's, and ``recentre_dropped`` (images whose re-centred window lost its
        spot: no positive mass, or it moved farther than its radius) and ``recentre_merged``
        (images that converged onto another of their lens).
    """

    def __init__(self, calibration, white: np.ndarray, config: EtcConfig | None = None, recentre: bool = True):
        if calibration.microlens is None:
            raise ValueError("the dot-target locator needs a calibration with a microlens section")
        if config is None:
            config = dot_target_etc_config(calibration.microlens.radius_px)
        self.recentre = bool(recentre)
        super().__init__(Calibration(calibration.sensor, calibration.microlens), white, config,
                         keep_corrected=self.recentre)

    def particle_images(self, frame: np.ndarray) -> ParticleImages:
        """`EtcLocator.particle_images`, each centroid re-centred by `dot_centroids` (with ``recentre``)."""
        images = super().particle_images(frame)
        if not self.recentre:
            return images
        corrected = self.gap_consistent_frame(np.asarray(frame).dtype)
        found = dot_centroids(corrected, images.xy_px, self.graph.centres_px[images.lens], self.usable_radius_px)
        valid = np.flatnonzero(found.valid)
        order = np.argsort(np.argsort(-found.mass[valid], kind="stable"))
        scaled = np.column_stack([found.xy_px[valid] / SAME_IMAGE_PX, np.zeros(valid.size)])
        rows = valid[distinct_in_unit_ball(scaled, images.lens[valid], valid.size - order)]
        self.last_counts.update(recentre_dropped=int(images.lens.size - valid.size),
                                recentre_merged=int(valid.size - rows.size), images=int(rows.size))
        return ParticleImages(found.xy_px[rows], images.mass[rows], images.lens[rows], images.cut[rows])

    def gap_consistent_frame(self, dtype: np.dtype) -> np.ndarray:
        """The last frame white-corrected (``frame_pass.corrected``, in place) less its gap level, not the white's dark.

        The frame pass removes ``dark_level + (frame gaps - white gaps)``: the white's dark level
        (`detection.WhiteCorrection`, the mean of its darkest pixels) plus the frame's own
        background (`background.GapBackground`). Where the two estimates of the white's dark
        disagree, the frame keeps their difference, a uniform raw level that the white correction
        turns into a ramp rising towards each rim (the gain), which a dim dot image's centroid
        follows: family camera 1 (dark level 19.129 DN, gap level 19.070 DN), 0 % background,
        type 0 (cos4 vignetting, 48 % at the rim): the re-centred centroids' radial error -0.012 px,
        the frame's corrected level 0.0003 of the white lower on a spot's rim side than on its
        centre side. Here the difference is added back: the frame then loses its own gap level.
        """
        pass_ = self.frame_pass
        corrected = pass_.corrected
        if pass_.background is None or pass_.background.white_level == 0.0:
            return corrected
        gain = pass_.correction(dtype).gain
        difference = np.float32(pass_.white_unit.dark_level - pass_.background.white_level)
        corrected += difference * gain
        return corrected

    def _completion_seeds(self, seeds: TypeEstimates) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each estimate as a seed of every lens type (its own type's kept where several coincide)."""
        kind = np.tile(np.arange(N_LENS_TYPES), len(seeds))
        xy, depth = np.repeat(seeds.xy_px, N_LENS_TYPES, axis=0), np.repeat(seeds.virtual_depth, N_LENS_TYPES)
        views = np.where(kind == np.repeat(seeds.lens_type, N_LENS_TYPES), np.repeat(seeds.n_views, N_LENS_TYPES), 0)
        tolerance = self.config.completion_tolerance_px
        keep = distinct_points(xy, depth, kind, views, tolerance, tolerance / 10.0)
        return xy[keep], depth[keep], kind[keep]

    def _triangulate(self, images, groups, runs=None) -> TypeEstimates:
        """`EtcLocator._triangulate`, then one estimate per point and type (seeds of two types that found the
        same views give the same point)."""
        estimates = super()._triangulate(images, groups, runs)
        tolerance = self.config.completion_tolerance_px
        return estimates.subset(distinct_points(estimates.xy_px, estimates.virtual_depth, estimates.lens_type,
                                                estimates.n_views, tolerance, tolerance / 10.0))
