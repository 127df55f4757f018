"""`EtcLocator`: raw plenoptic frame -> particle table, by the thesis's ETC method (3.3, 3.5).

Built once from a calibration, a white image and an `EtcConfig` (lens tables, gain map and
window offsets are precomputed); then `locate` takes one frame at a time. Every stage works on
all pixels or all particle images at once; `last_timing_ms` holds the time of each stage of
the last call and `last_counts` how many items survived each stage.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from plen_locate.etc import completion as completion_step
from plen_locate.etc import cross_type, deblend, grouping, joint, lenses, merge, triangulation
from plen_locate.etc.background import GapBackground
from plen_locate.etc.completion import Completion, complete, distinct_points
from plen_locate.etc.config import BestEstimate, BorderMode, EtcConfig, TypeFit
from plen_locate.etc.consistency import (
    FrameBackground,
    check_calibration_white,
    check_peak_density,
    check_white,
    check_white_lattice,
)
from plen_locate.etc.detection import CentroidWindow, WhiteCorrection, WindowSet
from plen_locate.etc.frame_pass import FramePass
from plen_locate.etc.grouping import EtcGroups, epipolar_links, etc_groups
from plen_locate.etc.lenses import LensGraph, LensRuns, lens_runs, usable_images_kernel
from plen_locate.etc.levels import FrameLevels, LevelCheck
from plen_locate.etc.merge import Clusters, choose, cluster_estimates, dense_labels_kernel, weighted_mean
from plen_locate.etc.triangulation import TypeEstimates, solve_groups
from plen_locate.particles import MERGED_LENS_TYPE, empty_particle_table

#: names of the stages in `EtcLocator.last_timing_ms`, in pipeline order: "frame" is the one
#: compiled pass over the frame (`frame_pass.frame_kernel`: white correction, band-pass, peaks,
#: lens of each peak, its centroids and the choice between the two centroid windows), "images"
#: the micro-image checks of each centroid
STAGES = ("frame", "images", "grouping", "triangulation", "deblend", "merge")


@dataclass(frozen=True)
class ParticleImages:
    """The particle images (2D centroids) of one frame that lie in a usable micro-image.

    Attributes
    ----------
    xy_px : (K, 2) float64 [x, y]
    mass : (K,) float64
    lens : (K,) int64
        Index into the locator's `LensGraph`.
    cut : (K,) bool
        The image reaches the usable micro-image border (see `BorderMode`).
    """

    xy_px: np.ndarray
    mass: np.ndarray
    lens: np.ndarray
    cut: np.ndarray


class EtcLocator:
    """The ETC particle locator of one camera.

    Parameters
    ----------
    calibration : plen_locate.calibration.Calibration
        Needs the ``microlens`` section; with ``metric`` the table carries x_mm, y_mm, z_mm.
    white : (H, W) array
        Averaged white image of the same camera set-up, [row=y, col=x].
    config : EtcConfig, optional
    keep_corrected : bool
        Keep each frame's white-corrected image in ``frame_pass.corrected`` (written by the same
        pass; for subclasses that correlate micro-images).

    Raises
    ------
    ValueError
        No micro-lens calibration, a white image whose size differs from the sensor's, or one
        that is saturated or no white (`plen_locate.etc.consistency.check_white`).
    """

    def __init__(self, calibration, white: np.ndarray, config: EtcConfig | None = None, *,
                 keep_corrected: bool = False):
        white = check_calibration_white(calibration, white)
        self.calibration = calibration
        self.config = config or EtcConfig()
        self.width_px = int(calibration.sensor.width_px)
        self.height_px = int(calibration.sensor.height_px)
        check_white(white)  # saturated, or not a white (a particle frame): refused by name
        self.microlens = calibration.microlens
        self.metric = calibration.metric
        self.graph = LensGraph(self.microlens, self.width_px, self.height_px)
        self.usable_radius_px = float(self.config.usable_radius_px or self.microlens.radius_px)
        # partly covered rim pixels stay: the white division restores them, the centroid weights them
        self.pixel_lens = self.graph.pixel_owner(self.width_px, self.height_px, self.usable_radius_px + 0.5)
        cfg = self.config
        self.window = CentroidWindow(cfg.centroid_radius_px, cfg.centroid_refine_iterations)
        self.inner_window = (CentroidWindow(cfg.crowded_radius_px, cfg.centroid_refine_iterations)
                             if cfg.crowded_radius_px else None)
        self.windows = WindowSet.of((self.window,) if self.inner_window is None else (self.window, self.inner_window))
        self.edge_px = max(self.windows.reach_px, cfg.peak_half_width_px) + 1
        symmetric = cfg.border_mode is BorderMode.SYMMETRIC
        self.frame_pass = FramePass(
            WhiteCorrection(white, cfg.white_floor, 1.0, usable_mask=self.pixel_lens >= 0), self.pixel_lens,
            self.graph.centres_px, self.windows, cfg.background_half_width_px, cfg.noise_threshold,
            cfg.peak_threshold, cfg.peak_half_width_px, self.edge_px,
            aperture_radius_px=self.usable_radius_px if symmetric else 0.0,
            crowded_tolerance_px=cfg.crowded_tolerance_px, bit_depth=cfg.bit_depth, keep_corrected=keep_corrected,
            background=GapBackground.between_lenses(white, self.graph, self.microlens.radius_px),
            noise_threshold_sigmas=cfg.noise_threshold_sigmas, large_spot_ratio=cfg.large_spot_ratio)
        centres = self.graph.pixel_owner(self.width_px, self.height_px, 0.5 * self.usable_radius_px) >= 0
        check_white_lattice(white, centres, self.pixel_lens < 0)
        self.levels = FrameLevels(white, cfg.bit_depth)
        self.background = FrameBackground(white, self.pixel_lens >= 0)
        # compile (or load) the 3D steps' kernels now, not on the first frame
        for step in (lenses, grouping, completion_step, triangulation, merge, cross_type):
            step.warm_up()
        #: the joint fit across lens types (`TypeFit.JOINT`; it needs each type's B of a metric calibration)
        self.joint_optics = (cross_type.JointOptics(self.graph, self.metric.mla_sensor_distance_mm)
                      if cfg.type_fit is TypeFit.JOINT and self.metric is not None else None)
        #: the band-passed frame for the deblended second pass (`EtcConfig.deblend`; None: not kept)
        self._filtered = None
        if cfg.deblend and self.joint_optics is not None:
            deblend.warm_up()
            self._filtered = np.zeros((self.height_px, self.width_px), np.float32)
        self.last_timing_ms: dict[str, float] = {}
        #: the same stages' CPU time of the calling thread (`time.thread_time`), ms: less disturbed by other processes
        self.last_cpu_ms: dict[str, float] = {}
        self.last_counts: dict[str, int] = {}
        self.last_images: ParticleImages | None = None
        self.last_estimates: TypeEstimates | None = None
        #: the last frame's bit depth and level warning (`plen_locate.etc.levels`)
        self.last_level = LevelCheck(cfg.bit_depth)

    @property
    def last_background_fraction(self) -> float:
        """The last frame's own background (`background.GapBackground`), removed before centroiding, as a
        fraction of the white's bright level above its dark level."""
        return self.frame_pass.last_background_fraction

    # ---- stages ---------------------------------------------------------------------------
    def _correction(self, dtype: np.dtype) -> WhiteCorrection:
        return self.frame_pass.correction(dtype)

    def particle_images(self, frame: np.ndarray) -> ParticleImages:
        """2D stages: white correction, band-pass, peaks, lens assignment, centroids."""
        cfg = self.config
        clock = _Clock(self.last_timing_ms, self.last_cpu_ms)
        found = self.frame_pass(frame, filtered_out=self._filtered)
        clock.lap("frame")
        symmetric = cfg.border_mode is BorderMode.SYMMETRIC
        # peaks lie where the gain is positive, i.e. inside a micro-image: its lens owns the pixel;
        # without the symmetric window, "cut" is the particle radius reaching the usable rim
        k = found.lens.size
        xy, mass, lens, cut = np.empty((k, 2)), np.empty(k), np.empty(k, np.int64), np.empty(k, bool)
        n, on_table, crowded = usable_images_kernel(
            found.lens, found.x_px, found.y_px, found.mass, found.kept_fraction, found.cut, found.crowded,
            self.graph.centres_x, self.graph.centres_y, self.usable_radius_px,
            cfg.border_min_kept_fraction if symmetric else 0.0, -1.0 if symmetric else cfg.particle_radius_px,
            cfg.border_mode is BorderMode.REJECT, xy, mass, lens, cut)
        if self.inner_window is not None:
            self.last_counts["crowded"] = int(crowded)
        images = ParticleImages(xy[:n], mass[:n], lens[:n], cut[:n])
        clock.lap("images")
        self.last_counts.update(peaks=int(on_table), images=int(n), cut=int(np.count_nonzero(images.cut)))
        return images

    def type_estimates(self, images: ParticleImages) -> TypeEstimates:
        """3D stages: epipolar links, ETC groups, eq. (18), robust triangulation, metric."""
        cfg = self.config
        clock = _Clock(self.last_timing_ms, self.last_cpu_ms)
        runs = lens_runs(images.lens, self.graph.n_lenses)
        if self.joint_optics is not None:
            return self._joint_estimates(images, runs, clock)
        links = epipolar_links(images.xy_px, images.lens, self.graph, cfg.epipolar_tolerance_px,
                               cfg.virtual_depth_min, cfg.virtual_depth_max, runs=runs)
        groups = etc_groups(links, cfg.disparity_tolerance_px, cfg.error_filter_epsilon,
                            cfg.error_filter_floor_px, cfg.min_views)
        clock.lap("grouping")
        estimates = self._triangulate(images, groups, runs)
        clock.lap("triangulation")
        self.last_counts.update(triangles=groups.n_triangles, groups=groups.n_groups, estimates=len(estimates))
        return estimates

    def _joint_estimates(self, images: ParticleImages, runs: LensRuns, clock: "_Clock") -> TypeEstimates:
        """`cross_type.joint_estimates` with object-space positions (one estimate per particle)."""
        result = joint.joint_estimates(self.joint_optics, images.xy_px, images.mass, images.lens, images.cut,
                                            self.config, self.usable_radius_px, runs)
        estimates = result.estimates
        clock.lap("grouping")  # links, triangles, groups, joint fit and completion: one stage
        self.last_timing_ms["triangulation"] = self.last_cpu_ms["triangulation"] = 0.0
        if len(estimates):
            v0 = self.joint_optics.virtual_depth(result.xi_mm, 0)
            x_mm, y_mm, z_mm = self.metric.image_to_object(estimates.xy_px[:, 0], estimates.xy_px[:, 1], v0, 0)
            estimates = estimates.with_metric(np.column_stack([x_mm, y_mm, z_mm]))
        self.last_counts.update(triangles=result.n_triangles, groups=result.n_distinct, estimates=len(estimates))
        self._joint_xi_mm = result.xi_mm
        return estimates

    def depth_sigma_mm(self, estimates: TypeEstimates, xi_mm: np.ndarray | None = None) -> np.ndarray:
        """`joint.depth_sigma_mm` of joint ``estimates`` (mm); dz/dv from the metric model.

        ``xi_mm``: their z' - B_L; None: those of the last joint estimates (`last_estimates` after
        `locate`). About 0.5 ms CPU per 1000 estimates (two metric maps), so only with ``merge_z_sigmas``.
        """
        xi_mm = self._joint_xi_mm if xi_mm is None else xi_mm
        x, y = estimates.xy_px[:, 0], estimates.xy_px[:, 1]
        v0 = self.joint_optics.virtual_depth(xi_mm, 0)
        dv = 0.01
        z_far, z_near = (self.metric.image_to_object(x, y, v0 + step, 0)[2] for step in (dv, -dv))
        return joint.depth_sigma_mm(estimates.residual_px, estimates.n_views, v0, (z_far - z_near) / (2 * dv))

    def _distinct_joint(self, estimates: TypeEstimates) -> np.ndarray:
        """`joint.distinct_particles` of the joint ``estimates`` with the merge settings (and depth uncertainties)."""
        cfg = self.config
        sigma = self.depth_sigma_mm(estimates) if cfg.merge_z_sigmas > 0 else None
        return joint.distinct_particles(estimates.xyz_mm, estimates.support, estimates.n_views, cfg.merge_xy_mm,
                                        cfg.merge_z_mm, z_sigma_mm=sigma, z_sigmas=cfg.merge_z_sigmas)

    def _deblend(self, images: ParticleImages, estimates: TypeEstimates) -> ParticleImages:
        """`deblend.deblend` of the images with the spots that the distinct joint ``estimates`` predict."""
        cfg = self.config
        clock = _Clock(self.last_timing_ms, self.last_cpu_ms)
        keep = self._distinct_joint(estimates)
        spots, spot_lens = deblend.predicted_spots(self.joint_optics, estimates.xy_px[keep], self._joint_xi_mm[keep],
                                                   self.usable_radius_px)
        xy, moved, hidden = deblend.deblend(self._filtered, self.pixel_lens, images.xy_px, images.lens, spots,
                                            spot_lens, self.graph.n_lenses, own_px=deblend.OWN_PX,
                                            reach_px=deblend.REACH_PX, sigma_px=cfg.deblend_sigma_px,
                                            radius_px=cfg.centroid_radius_px, iterations=deblend.ITERATIONS,
                                            max_shift_px=deblend.MAX_SHIFT_PX)
        self.last_counts.update(deblended=moved, hidden_spots=hidden)
        clock.lap("deblend")
        return ParticleImages(xy, images.mass, images.lens, images.cut)

    def _triangulate(self, images: ParticleImages, groups: EtcGroups, runs: LensRuns | None = None) -> TypeEstimates:
        cfg = self.config
        runs = runs or lens_runs(images.lens, self.graph.n_lenses)
        # seeds only need to be good enough to predict their views: one reweighting pass
        seeds = self._solve(images, groups.image, groups.group, groups.n_groups,
                            robust_iterations=min(cfg.robust_iterations, 1))
        if cfg.completion and len(seeds):
            xy, depth, kind = self._completion_seeds(seeds)
            radius = cfg.completion_radius_px or self.usable_radius_px
            for round_index in range(cfg.completion_rounds):  # at least one (EtcConfig's range)
                completion = complete(self.graph, xy, depth, kind, images.xy_px, images.lens, radius,
                                      cfg.completion_tolerance_px,
                                      support_radius_px=max(radius - cfg.particle_radius_px, 0.0), image_runs=runs)
                # the support test only after the last round
                last = round_index == cfg.completion_rounds - 1
                seeds = self._solve(images, completion.image, completion.group, xy.shape[0],
                                    robust_iterations=cfg.robust_iterations, completion=completion,
                                    min_support=cfg.min_support if last else -np.inf)
                xy, depth, kind = seeds.xy_px, seeds.virtual_depth, seeds.lens_type
            estimates = seeds
        else:
            estimates = seeds
        if self.metric is not None and len(estimates):
            x_mm, y_mm, z_mm = self.metric.image_to_object(estimates.xy_px[:, 0], estimates.xy_px[:, 1],
                                                           estimates.virtual_depth, estimates.lens_type)
            estimates = estimates.with_metric(np.column_stack([x_mm, y_mm, z_mm]))
        return estimates

    def _completion_seeds(self, seeds: TypeEstimates) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The points (xy_px (G, 2), virtual_depth (G,), lens_type (G,)) whose predicted views the completion
        gathers: the distinct ETC-group estimates (a subclass may seed more)."""
        tolerance = self.config.completion_tolerance_px
        keep = distinct_points(seeds.xy_px, seeds.virtual_depth, seeds.lens_type, seeds.n_views, tolerance,
                               tolerance / 10.0)
        return seeds.xy_px[keep], seeds.virtual_depth[keep], seeds.lens_type[keep]

    def _solve(self, images: ParticleImages, member: np.ndarray, group: np.ndarray, n_groups: int,
               robust_iterations: int, completion: Completion | None = None,
               min_support: float = -np.inf) -> TypeEstimates:
        """`triangulation.solve_groups` of groups of particle images with this locator's settings."""
        cfg = self.config
        weigh_cut = cfg.border_mode in (BorderMode.EXCLUDE, BorderMode.WEIGHT)
        cut_weight = 0.0 if cfg.border_mode is BorderMode.EXCLUDE else float(cfg.border_weight)
        return solve_groups(self.graph, images.xy_px, images.mass, images.lens, images.cut, member, group, n_groups,
                            cut_weight=cut_weight if weigh_cut else None, robust_iterations=robust_iterations,
                            robust_scale_px=cfg.robust_scale_px, outlier_residual_px=cfg.outlier_residual_px,
                            min_views=cfg.min_views, virtual_depth_min=cfg.virtual_depth_min,
                            virtual_depth_max=cfg.virtual_depth_max,
                            counts=None if completion is None else (completion.expected, completion.found),
                            min_support=min_support)

    def merge(self, estimates: TypeEstimates) -> np.ndarray:
        """Thesis 3.5: one row per particle (see `plen_locate.particles`).

        Joint estimates (`TypeFit.JOINT`) within the same-particle ellipsoid (``merge_xy_mm``,
        ``merge_z_mm``) are one particle: the best supported stays (`joint.distinct_particles`).

        Estimates of one lens type that no other type confirms (clusters of one) are kept only
        when their support and residual pass the stricter ``unconfirmed_*`` limits: chance
        alignments of unrelated particle images are seldom consistent in two lens types. Bright
        ones (mean particle-image intensity at least ``unconfirmed_bright_intensity``) may have
        ``unconfirmed_bright_residual_factor`` times the residual: a focused particle's images
        are seldom blends of faint defocused ones, which is what most unconfirmed ghosts are.
        The residual limit is at least ``unconfirmed_residual_factor`` times the median residual
        of the frame's confirmed estimates of the same type (`merge.typical_residual_px`): the
        camera's own centroid noise, larger for flat-topped or sharp-edged spots than the fixed
        limit was tuned for.
        """
        cfg = self.config
        n = len(estimates)
        if self.joint_optics is not None:  # one estimate per particle: those within the ellipsoid are one
            keep = self._distinct_joint(estimates)
            self.last_counts["duplicates_dropped"] = int(n - keep.size)
            return _table(estimates, keep)
        if n == 0:
            return _table(estimates, np.arange(n))
        if self.metric is not None:
            clusters = cluster_estimates(estimates.xyz_mm, estimates.lens_type, cfg.merge_xy_mm, cfg.merge_z_mm)
        else:
            position = np.column_stack([estimates.xy_px, estimates.virtual_depth])
            clusters = cluster_estimates(position, estimates.lens_type, cfg.merge_xy_px, cfg.merge_virtual_depth)
        alone = np.bincount(clusters.label, minlength=clusters.n_clusters)[clusters.label] == 1
        bright = estimates.intensity >= cfg.unconfirmed_bright_intensity
        residual_limit = cfg.unconfirmed_max_residual_px * np.where(bright, cfg.unconfirmed_bright_residual_factor, 1.0)
        if cfg.unconfirmed_residual_factor > 0:
            typical = merge.typical_residual_px(estimates.residual_px, estimates.lens_type, ~alone)
            residual_limit = np.maximum(residual_limit, cfg.unconfirmed_residual_factor * typical[estimates.lens_type])
        doubtful = alone & ((estimates.support < cfg.unconfirmed_min_support)
                            | (estimates.residual_px > residual_limit))
        if doubtful.any():
            keep = np.flatnonzero(~doubtful)
            estimates = estimates.subset(keep)
            label = np.empty(keep.size, np.int64)
            n_left = dense_labels_kernel(clusters.label[keep], clusters.n_clusters, label)
            clusters = Clusters(label, int(n_left))
        self.last_counts["unconfirmed_dropped"] = int(doubtful.sum())
        rule = cfg.best_estimate
        if rule is BestEstimate.NONE:
            return _table(estimates, np.arange(len(estimates)))
        if rule is BestEstimate.MEAN:
            return _mean_table(estimates, clusters)
        return _table(estimates, choose(clusters, rule, estimates.residual_px, estimates.intensity))

    def locate(self, frame: np.ndarray) -> np.ndarray:
        """Particle table (`plen_locate.particles.PARTICLE_TABLE_DTYPE`) of one raw frame.

        Parameters
        ----------
        frame : (H, W) uint8 / uint16 array (or float in [0, 1]), [row=y, col=x]
            Integer frames hold ``bit_depth`` significant bits, inferred for uint16 where it is 0
            (`plen_locate.etc.levels`); a level that does not fit the white is in `last_level`.

        Raises
        ------
        ValueError
            A frame whose size differs from the calibration's sensor; `consistency.FrameRefused`
            for one that cannot be a particle frame (noise, a white).
        """
        self.last_timing_ms = {}
        self.last_cpu_ms = {}
        self.last_counts = {}
        frame = np.asarray(frame)
        self.last_level = self.levels.check(frame)
        self.frame_pass.bit_depth = self.last_level.bit_depth
        # noise or a white is refused (consistency.FrameRefused); not a frame in other units than the
        # white's (far brighter), whose background cannot be compared and which was warned about
        if frame.shape == self.frame_pass.shape and self.last_level.warning != "frame_far_brighter_than_white":
            self.background.check(frame)
        images = self.particle_images(frame)
        check_peak_density(self.last_counts["peaks"], self.graph.n_lenses)
        estimates = self.type_estimates(images)
        if self._filtered is not None and len(estimates):
            images = self._deblend(images, estimates)
            estimates = self.type_estimates(images)
        else:
            self.last_timing_ms["deblend"] = self.last_cpu_ms["deblend"] = 0.0
        clock = _Clock(self.last_timing_ms, self.last_cpu_ms)
        table = self.merge(estimates)
        clock.lap("merge")
        self.last_counts["particles"] = int(table.shape[0])
        self.last_images = images
        self.last_estimates = estimates
        return table


def _table(estimates: TypeEstimates, rows: np.ndarray) -> np.ndarray:
    table = empty_particle_table(rows.size)
    table["x_mm"], table["y_mm"], table["z_mm"] = estimates.xyz_mm[rows].T
    table["x_px"], table["y_px"] = estimates.xy_px[rows].T
    table["virtual_depth"] = estimates.virtual_depth[rows]
    table["lens_type"] = estimates.lens_type[rows]
    table["n_views"] = np.minimum(estimates.n_views[rows], np.iinfo(np.uint16).max)
    table["residual_px"] = estimates.residual_px[rows]
    table["intensity"] = estimates.intensity[rows]
    return table


def _mean_table(estimates: TypeEstimates, clusters: Clusters) -> np.ndarray:
    values = np.column_stack([estimates.xyz_mm, estimates.xy_px, estimates.virtual_depth, estimates.residual_px,
                              estimates.intensity])
    mean = weighted_mean(clusters, values, estimates.residual_px)
    size = np.bincount(clusters.label, minlength=clusters.n_clusters)
    table = empty_particle_table(clusters.n_clusters)
    for k, name in enumerate(("x_mm", "y_mm", "z_mm", "x_px", "y_px", "virtual_depth", "residual_px", "intensity")):
        table[name] = mean[:, k]
    lens_type = np.full(clusters.n_clusters, MERGED_LENS_TYPE, dtype=np.int64)
    alone = np.flatnonzero(size[clusters.label] == 1)
    lens_type[clusters.label[alone]] = estimates.lens_type[alone]
    table["lens_type"] = lens_type
    views = np.bincount(clusters.label, estimates.n_views.astype(np.float64), minlength=clusters.n_clusters)
    table["n_views"] = np.minimum(views, np.iinfo(np.uint16).max).astype(np.uint16)
    return table


class _Clock:
    """Adds the wall (``timing``) and thread CPU (``cpu``) time since the last lap to a stage's entries (ms)."""

    def __init__(self, timing: dict[str, float], cpu: dict[str, float]):
        self.timing = timing
        self.cpu = cpu
        self.last = time.perf_counter()
        self.last_cpu = time.thread_time()

    def lap(self, stage: str) -> None:
        now, now_cpu = time.perf_counter(), time.thread_time()
        self.timing[stage] = self.timing.get(stage, 0.0) + 1e3 * (now - self.last)
        self.cpu[stage] = self.cpu.get(stage, 0.0) + 1e3 * (now_cpu - self.last_cpu)
        self.last, self.last_cpu = now, now_cpu
