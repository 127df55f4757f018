"""The joint locator's 3D stages (`TypeFit.JOINT`, #15.1): seeds of `cross_type`, completed over all lens types.

A triangle seed (`cross_type.cross_triangles`) predicts its point's micro-image in every lens of
every type (each type with its own v for the seed's z', eq. 22); the particle images found there
are its views, solved together by `cross_type.solve_joint`. Seeds that describe one particle end
as one estimate (`completion.distinct_points`, most views). Estimates that still describe one particle in
object space, within the same-particle ellipsoid, become one (`distinct_particles`, in `EtcLocator.merge`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plen_locate.etc.completion import (
    Completion,
    _predicted_views,
    distinct_in_unit_ball,
    distinct_points,
    match_predictions_kernel,
)
from plen_locate.etc.cross_type import (
    LINK_DEPTH_SLACK,
    JointOptics,
    JointSolveSettings,
    cross_links,
    cross_triangles,
    solve_joint,
)
from plen_locate.etc.lenses import LensRuns, lens_runs
from plen_locate.etc.triangulation import TypeEstimates


# ---- completion over all types --------------------------------------------------------------------
def complete_all_types(optics: JointOptics, xy_px: np.ndarray, xi_mm: np.ndarray, image_xy_px: np.ndarray,
                       image_lens: np.ndarray, radius_px: float, tolerance_px: float, support_radius_px: float,
                       image_runs: LensRuns | None = None) -> Completion:
    """`completion.complete` for points of all lens types: each point predicted in the lenses of every type.

    Parameters
    ----------
    optics : JointOptics
    xy_px : (G, 2), xi_mm : (G,)
        The points (image-space p and z' - B_L).
    image_xy_px : (K, 2), image_lens : (K,)
    radius_px, tolerance_px, support_radius_px : float
        As `completion.complete`.
    image_runs : LensRuns, optional

    Returns
    -------
    Completion
        ``expected`` and ``found`` are those of the point's best-found lens type (the most
        lenses found; ties: the fewer expected): a particle image is sharp in the lenses of the
        type focused at its depth, the other types' may be too blurred to be detected.
    """
    graph = optics.graph
    n_points = xy_px.shape[0]
    n_types = optics.mla_sensor_distance_mm.size
    parts = []
    expected = np.zeros((n_types, n_points), np.int64)
    for t in range(n_types):
        depth = optics.virtual_depth(xi_mm, t)
        depth = np.where(depth > 1.0, depth, 1.0)  # v below 1 images nothing; the prediction walk needs v > 0
        group, lens, x, y, interior, expected[t] = _predicted_views(graph, xy_px, depth,
                                                                    np.full(n_points, t, np.int64), radius_px,
                                                                    support_radius_px)
        parts.append((group + t * n_points, lens, x, y, interior))
    # (type, point) pairs are the groups of the matching, so that each type's found lenses are counted
    group, lens, x, y, interior = (np.concatenate(column) for column in zip(*parts))
    found = np.zeros(n_types * n_points, np.int64)
    image, member, distance = np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    if group.size and image_xy_px.shape[0]:
        runs = image_runs or lens_runs(image_lens, graph.n_lenses)
        pair, image, distance = np.empty(group.size, np.int64), np.empty(group.size, np.int64), np.empty(group.size)
        n = match_predictions_kernel(np.ascontiguousarray(x), np.ascontiguousarray(y), np.ascontiguousarray(lens),
                                     np.ascontiguousarray(group), np.ascontiguousarray(interior),
                                     np.ascontiguousarray(image_xy_px, dtype=np.float64), runs.order, runs.start,
                                     runs.count, float(tolerance_px), pair, image, distance, found)
        image, member, distance = image[:n], group[pair[:n]] % max(n_points, 1), distance[:n]
    found = found.reshape(n_types, n_points)
    best = np.lexsort((expected, -found), axis=0)[0] if n_points else np.zeros(0, np.int64)
    points = np.arange(n_points)
    return Completion(image, member, distance, expected[best, points], found[best, points])


# ---- the joint locator's 3D stages ----------------------------------------------------------------
@dataclass(frozen=True)
class JointResult:
    """The joint stages' output: estimates with their xi, and the stage counts."""

    estimates: TypeEstimates
    xi_mm: np.ndarray
    n_triangles: int
    n_distinct: int


def joint_estimates(optics: JointOptics, image_xy_px: np.ndarray, image_mass: np.ndarray, image_lens: np.ndarray,
                    image_cut: np.ndarray, config, usable_radius_px: float,
                    runs: LensRuns | None = None) -> JointResult:
    """Cross-type links, triangles (seeds), completion of each seed over all types, robust joint fit.

    Parameters
    ----------
    optics : JointOptics
    image_xy_px, image_mass, image_lens, image_cut : (K, 2), (K,), (K,) int64, (K,) bool
        The frame's particle images (`locator.ParticleImages`).
    config : EtcConfig
        Uses the epipolar, robust, seed (``joint_seed_*``), completion (``joint_completion_rounds``
        rounds), min_views, min_support and border settings.
    usable_radius_px : float
    runs : LensRuns, optional
    """
    from plen_locate.etc.config import BorderMode

    cfg = config
    graph = optics.graph
    runs = runs or lens_runs(image_lens, graph.n_lenses)
    xi_min, xi_max = optics.xi_range_mm(cfg.virtual_depth_min, cfg.virtual_depth_max)
    slack = LINK_DEPTH_SLACK * float(optics.mla_sensor_distance_mm.max())
    links = cross_links(image_xy_px, image_lens, optics, cfg.epipolar_tolerance_px, xi_min - slack, xi_max + slack,
                        runs)
    seeds = cross_triangles(image_xy_px, image_lens, optics, links, cfg.epipolar_tolerance_px, xi_min, xi_max)
    weigh_cut = cfg.border_mode in (BorderMode.EXCLUDE, BorderMode.WEIGHT)
    cut_weight = (0.0 if cfg.border_mode is BorderMode.EXCLUDE else float(cfg.border_weight)) if weigh_cut else None
    solve = JointSolveSettings(cut_weight, cfg.robust_iterations, cfg.robust_scale_px, cfg.outlier_residual_px,
                               cfg.min_views, xi_min, xi_max)
    images = (image_xy_px, image_mass, image_lens, image_cut)
    # triangles of one particle: the best fitting one stays (`EtcConfig.joint_seed_tolerance_px`)
    priority = np.empty(len(seeds), np.int64)
    priority[np.argsort(seeds.rms_px, kind="stable")] = np.arange(len(seeds), 0, -1)
    depth = 2.0 + seeds.xi_mm / float(optics.mla_sensor_distance_mm.mean())
    keep = distinct_points(seeds.xy_px, depth, np.zeros(len(seeds), np.int64), priority,
                           cfg.joint_seed_tolerance_px, cfg.joint_seed_depth_tolerance)
    xy, xi = seeds.xy_px[keep], seeds.xi_mm[keep]
    radius = cfg.completion_radius_px or usable_radius_px
    support_radius = max(radius - cfg.particle_radius_px, 0.0)
    estimates, xi_out = solve_joint(optics, *images, np.zeros(0, np.int64), np.zeros(0, np.int64), 0, solve)
    for round_index in range(cfg.joint_completion_rounds):
        completion = complete_all_types(optics, xy, xi, image_xy_px, image_lens, radius,
                                        cfg.completion_tolerance_px, support_radius, runs)
        last = round_index == cfg.joint_completion_rounds - 1
        estimates, xi_out = solve_joint(optics, *images, completion.image, completion.group, xy.shape[0], solve,
                                        counts=(completion.expected, completion.found),
                                        min_support=cfg.min_support if last else -np.inf)
        xy, xi = estimates.xy_px, xi_out
    # seeds that converged onto one particle: the one with the most views stays
    keep = distinct_points(estimates.xy_px, estimates.virtual_depth, np.zeros(len(estimates), np.int64),
                           estimates.n_views, cfg.completion_tolerance_px, cfg.completion_tolerance_px / 10.0)
    estimates, xi_out = estimates.subset(keep), xi_out[keep]
    return JointResult(estimates, xi_out, len(seeds), int(keep.size))


# ---- one estimate per particle --------------------------------------------------------------------
def distinct_particles(xyz_mm: np.ndarray, support: np.ndarray, n_views: np.ndarray, xy_mm: float, z_mm: float,
                       *, compiled: bool = True, z_sigma_mm: np.ndarray | None = None,
                       z_sigmas: float = 0.0) -> np.ndarray:
    """Indices of the joint estimates to keep: one per set within the same-particle ellipsoid.

    Completion gathers a particle's views near the predictions of its seed's depth; where that
    depth is off (defocused, sharp-edged spots: noisier centroids), the outer views miss their
    predictions and seed a second estimate of the same particle from the rest, some mm away in
    depth and within a few tenths of a mm in-plane (issue #15: on family camera 4, 99 % of the
    joint fit's ghosts lay within 0.5 mm in-plane of a true particle, 83 % of those of one
    another estimate had already matched). Estimates closer than ``xy_mm`` in-plane and
    ``z_mm`` in depth (ellipsoid half-axes, `EtcConfig.merge_xy_mm` / ``merge_z_mm``, the
    per-type merge's) are one particle; of each set the one with the highest support (found
    over expected lenses of its best type; ties: the most views, then the lowest index) stays.
    Returns the kept indices, ascending; a half-axis of 0 keeps all.

    With ``z_sigma_mm`` ((N,), `depth_sigma_mm`) and ``z_sigmas`` > 0 the depth half-axis of
    each pair is its own: ``min(z_mm, z_sigmas * hypot(sigma_i, sigma_j))`` (`EtcConfig.merge_z_sigmas`).
    """
    xyz_mm = np.asarray(xyz_mm, dtype=np.float64).reshape(-1, 3)
    n = xyz_mm.shape[0]
    if n < 2 or xy_mm <= 0 or z_mm <= 0:
        return np.arange(n)
    priority = np.empty(n, np.int64)
    priority[np.lexsort((np.asarray(n_views), np.asarray(support)))] = np.arange(n)
    scaled = xyz_mm / np.array([xy_mm, xy_mm, z_mm])
    if z_sigma_mm is None or z_sigmas <= 0:
        return distinct_in_unit_ball(scaled, np.zeros(n, np.int64), priority, compiled=compiled)
    return _distinct_per_pair_depth(xyz_mm, priority, xy_mm, z_mm, np.asarray(z_sigma_mm, dtype=np.float64),
                                    float(z_sigmas))


def _distinct_per_pair_depth(xyz_mm: np.ndarray, priority: np.ndarray, xy_mm: float, z_mm: float,
                             z_sigma_mm: np.ndarray, z_sigmas: float) -> np.ndarray:
    """`distinct_particles` with each pair's depth half-axis ``min(z_mm, z_sigmas * hypot(sigma_i, sigma_j))``.

    Candidate pairs are those inside the widest ellipsoid (``xy_mm``, ``z_mm``, a k-d tree);
    each is kept where it lies inside its own; connected sets keep their highest ``priority``.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    n = xyz_mm.shape[0]
    scaled = xyz_mm / np.array([xy_mm, xy_mm, z_mm])
    finite = np.flatnonzero(np.all(np.isfinite(scaled), axis=1))
    pairs = finite[cKDTree(scaled[finite]).query_pairs(1.0, output_type="ndarray")].reshape(-1, 2)
    i, j = pairs[:, 0], pairs[:, 1]
    sigma = np.where(np.isfinite(z_sigma_mm), z_sigma_mm, np.inf)
    z_pair_mm = np.minimum(z_mm, z_sigmas * np.hypot(sigma[i], sigma[j]))
    in_plane = ((xyz_mm[i, :2] - xyz_mm[j, :2]) ** 2).sum(1) / xy_mm ** 2
    inside = in_plane + ((xyz_mm[i, 2] - xyz_mm[j, 2]) / np.maximum(z_pair_mm, 1e-12)) ** 2 <= 1.0
    graph = coo_matrix((np.ones(int(inside.sum())), (i[inside], j[inside])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    order = np.lexsort((np.arange(n), -priority, label))
    head = np.ones(n, dtype=bool)
    head[1:] = label[order][1:] != label[order][:-1]
    return np.sort(order[head])


def depth_sigma_mm(residual_px: np.ndarray, n_views: np.ndarray, virtual_depth: np.ndarray,
                   dz_dv_mm: np.ndarray) -> np.ndarray:
    """Each joint estimate's own depth uncertainty (mm, a scale: `EtcConfig.merge_z_sigmas` calibrates it).

    A view at lens distance d shows the point d / v from its lens centre, d up to v R, so an
    error e of a view's centroid moves v by about e v / R; n views average it down by sqrt(n);
    object depth moves by dz/dv times that: ``sigma = max(residual, floor) v / sqrt(n) |dz/dv|``
    (the micro-image radius R is the same for all estimates of a camera and left in the
    calibration factor). Ground truth (``bench_etc_accuracy --cameras 8 --densities 1000 --frames 1
    --methods joint-ls2 --depth-uncertainty``): Spearman 0.54-0.64 against each estimate's true
    |dz|, better on every camera than the residual (0.31-0.52), 1 / sqrt(views) (0.31-0.49) or
    the support (0.40-0.52) alone; but |dz| over the pair's combined uncertainty tells pairs of
    two particles from pairs of one no better than |dz| itself (AUC 0.78-0.90 against
    0.79-0.93), which is why `EtcConfig.merge_z_sigmas` is off.
    """
    from plen_locate.etc.merge import RESIDUAL_FLOOR_PX

    residual = np.maximum(np.nan_to_num(np.asarray(residual_px, dtype=np.float64), nan=np.inf), RESIDUAL_FLOOR_PX)
    return residual * np.asarray(virtual_depth) * np.abs(dz_dv_mm) / np.sqrt(np.maximum(n_views, 1))
