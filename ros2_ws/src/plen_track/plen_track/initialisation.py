"""Two-frame initialisation past a fixed search radius: the local displacement from the data itself.

The thesis's neighbourhood method (eq. 24-28) looks for an open end's partner within r_T of
where it was: it cannot link a particle that moved further than r_T, and a larger r_T makes the
candidates (and the neighbours' chance coincidences) grow with its cube. Here the displacement
of an open end (a particle of the previous frame that no track continued) is first *estimated*:

1. **From tracked neighbours** (`field_estimate`): the displacements that tracks made into this
   frame, weighted by closeness, within a few mean particle spacings. The partner is then
   searched around ``previous + estimate`` within a radius from the neighbours' own scatter
   (the local velocity gradient), never more than r_T: eq. 24-29 generalised, with the
   neighbours' common displacement taken from the tracks rather than voted for.
2. **Where no track is near** (the first frames, an empty region): the eq. 24-28 vote over
   bounded candidate lists (`neighbourhood_vote`: the k nearest particles within a radius of
   about one spacing, the k nearest neighbours), accepted only where several neighbours agree;
   its links then serve as tracked neighbours for step 1 in the next round, so that linking
   grows region by region from the confident seeds.

All radii are z-weighted (A_z, `plen_track.matching.z_weighted`) where they compare a
measurement with a prediction, and plain 3-D where they bound a displacement (motion is
isotropic; only the measurement noise is not). Lengths mm, one frame apart.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from plen_track.kernels import (
    PointGrid,
    affine_field_kernel,
    bounds_kernel,
    candidates_kernel,
    confirmations_kernel,
    spacing_median_kernel,
)
from plen_track.matching import greedy_one_to_one, quantile, z_weighted

#: mean nearest-neighbour distance of uniformly random points is 0.554 rho^(-1/3)
_POISSON_NN_FACTOR = 0.554


def mean_spacing_mm(xyz_mm: np.ndarray, tree: cKDTree | None = None, max_samples: int = 256, *,
                    compiled: bool = True) -> float:
    """Mean particle spacing rho^(-1/3) (mm) of a frame, from its nearest-neighbour distances.

    Uses the median nearest-neighbour distance of up to ``max_samples`` evenly chosen points
    (plain 3-D) divided by the Poisson factor 0.554; inf for fewer than two points.

    ``compiled=False``: a k-d tree query, the reference; compiled: a grid search
    (`plen_track.kernels.spacing_median_kernel`) within the mean spacing of a uniform filling of the
    bounding box. A point with no neighbour there is farther than every one found, so the median
    is exact while it falls on found ones; the k-d tree (``tree``, built if None) only otherwise.
    """
    n = len(xyz_mm)
    if n < 2:
        return float("inf")
    sample = xyz_mm[:: -(-n // max_samples)]      # every ceil(n / max_samples)-th
    if compiled:
        points = np.ascontiguousarray(xyz_mm, dtype=np.float64)
        lo, hi = bounds_kernel(points)
        radius = float(np.cbrt(np.prod(hi - lo) / n))
        if radius > 0:
            median = spacing_median_kernel(points, -(-n // max_samples), radius)
            if np.isfinite(median):
                return median / _POISSON_NN_FACTOR
    tree = tree if tree is not None else cKDTree(xyz_mm)
    d, _ = tree.query(sample, k=2)
    return quantile(d[:, 1], 0.5) / _POISSON_NN_FACTOR


class FramePoints:
    """A frame's positions (N, 3), plain or z-weighted, and the search structures over them, each
    built on first use: a k-d tree (the references) and cell grids (the compiled kernels)."""

    def __init__(self, xyz: np.ndarray):
        self.xyz = np.ascontiguousarray(xyz, dtype=np.float64)
        self._tree: cKDTree | None = None
        self._grids: list[tuple[PointGrid, float]] = []

    @property
    def n(self) -> int:
        """Number of points."""
        return len(self.xyz)

    @property
    def tree(self) -> cKDTree:
        """k-d tree of the points."""
        if self._tree is None:
            self._tree = cKDTree(self.xyz)
        return self._tree

    def grid(self, radius: float, cell_radii: float = 2.05) -> PointGrid:
        """A grid that serves queries within ``radius`` (`PointGrid`): one built for up to twice that
        with the same ``cell_radii`` is reused."""
        for grid, cells in self._grids:
            if radius <= grid.radius <= 2.0 * radius and cells == cell_radii:
                return grid
        self._grids.append((PointGrid(self.xyz, radius, cell_radii), cell_radii))
        return self._grids[-1][0]

    def k_nearest(self, query: np.ndarray, k: int, radius: float,
                  compiled: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Distances and indices (Q, k) of each query's k nearest points within ``radius`` (misses:
        inf and N): a grid search of small cells (``compiled``), or the k-d tree, its reference."""
        if compiled:
            dist, idx = self.grid(radius, cell_radii=0.7).k_nearest(query, k, radius)
        else:
            dist, idx = self.tree.query(query, k=k, distance_upper_bound=radius)
        return dist.reshape(len(query), k), idx.reshape(len(query), k)


@dataclass(frozen=True)
class FieldEstimate:
    """Displacement estimates for query points from tracked neighbours (rows without enough
    neighbours have ``supported`` False and zeros elsewhere)."""

    displacement_mm: np.ndarray   # (Q, 3)
    radius_mm: np.ndarray         # (Q,) z-weighted search radius around the predicted position
    supported: np.ndarray         # (Q,) bool: enough neighbours, and they agree within r_T
    near: np.ndarray              # (Q,) bool: enough neighbours


def field_estimate(query_xyz: np.ndarray, source_xyz: np.ndarray, source_displacement: np.ndarray,
                   neighbours: int, min_neighbours: int, radius_mm: float, z_weight: float,
                   min_search_mm: float, max_search_mm: float, *, compiled: bool = True) -> FieldEstimate:
    """Local displacement at ``query_xyz`` (Q, 3) from tracks at ``source_xyz`` (S, 3) that moved by
    ``source_displacement`` (S, 3) into this frame.

    The ``neighbours`` nearest sources within ``radius_mm`` (plain 3-D), weighted by
    1 / (distance + radius / 4), give a local affine field (weighted least squares with a ridge
    on the gradient, so that few or coplanar sources give their weighted mean); at least
    ``min_neighbours`` are needed. The search radius is three times the weighted RMS z-weighted
    residual of the sources about that field (how well it describes the motion there), clipped
    to [min_search_mm, max_search_mm].

    ``compiled=False``: a k-d tree of the sources and the batched numpy solve below, the reference
    the tests compare `plen_track.kernels.k_nearest_kernel` and `affine_field_kernel` with.
    """
    q = len(query_xyz)
    out = FieldEstimate(np.zeros((q, 3)), np.zeros(q), np.zeros(q, dtype=bool), np.zeros(q, dtype=bool))
    if q == 0 or len(source_xyz) < min_neighbours:
        return out
    k = min(neighbours, len(source_xyz))
    if compiled:
        grid = PointGrid(source_xyz, radius_mm, cell_radii=0.7)
        dist, idx = grid.k_nearest(query_xyz, k, radius_mm)
        affine_field_kernel(np.ascontiguousarray(query_xyz, dtype=np.float64),
                            np.ascontiguousarray(source_xyz, dtype=np.float64),
                            np.ascontiguousarray(source_displacement, dtype=np.float64), dist, idx,
                            int(min_neighbours), float(radius_mm), float(z_weight), float(min_search_mm),
                            float(max_search_mm), out.displacement_mm, out.radius_mm, out.supported, out.near)
        return out
    dist, idx = cKDTree(source_xyz).query(query_xyz, k=k, distance_upper_bound=radius_mm)
    dist, idx = dist.reshape(q, k), idx.reshape(q, k)
    found = np.isfinite(dist)
    count = found.sum(axis=1)
    ok = count >= min_neighbours
    out.near[ok] = True
    if not ok.any():
        return out
    dist, idx, found = dist[ok], np.where(found[ok], idx[ok], 0), found[ok]
    weight = np.where(found, 1.0 / (dist + 0.25 * radius_mm), 0.0)
    weight /= weight.sum(axis=1, keepdims=True)
    disp = source_displacement[idx]                                   # (q_ok, k, 3)
    # a local affine field d(x) = c + G (x - x_q), weighted least squares; the ridge term on G
    # (relative to the sources' spread) falls back to the weighted mean where they are few or flat
    rel = source_xyz[idx] - query_xyz[ok][:, None, :]                 # (q_ok, k, 3)
    design = np.concatenate([np.ones(rel.shape[:2] + (1,)), rel], axis=2)
    weighted = design * weight[:, :, None]
    normal = weighted.transpose(0, 2, 1) @ design                      # (q_ok, 4, 4)
    ridge = 0.3 * (weight[:, :, None] * rel ** 2).sum(axis=(1, 2)) / 3.0 + 1e-9
    normal[:, 1:, 1:] += ridge[:, None, None] * np.eye(3)
    coef = np.linalg.solve(normal, weighted.transpose(0, 2, 1) @ disp)  # (q_ok, 4, 3)
    mean = coef[:, 0, :]
    residual = disp - design @ coef
    residual[:, :, 2] *= z_weight
    spread = np.sqrt((weight * (residual ** 2).sum(axis=2)).sum(axis=1))
    out.displacement_mm[ok] = mean
    out.radius_mm[ok] = np.clip(3.0 * spread, min_search_mm, max_search_mm)
    # where the neighbours disagree by more than r_T, the field is no guide (a vortex core)
    out.supported[ok] = 3.0 * spread <= max_search_mm
    return out


def predicted_links(predicted_xyz: np.ndarray, radius_mm: np.ndarray, points_w: FramePoints, free: np.ndarray,
                    z_weight: float, k: int = 4, *, grid_radius_mm: float = 0.0,
                    compiled: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one links of predicted positions (P, 3) to free particles of this frame.

    Candidates are the ``k`` nearest particles of ``points_w`` (this frame, z-weighted) within
    each prediction's own radius (P,) that are still ``free`` (bool per particle); the pairs are
    chosen globally, closest first. Returns (prediction index, particle index) pairs.

    ``compiled=False``: a k-d tree query, the reference the tests compare the compiled candidate
    search (`plen_track.kernels.candidates_kernel` over a cell grid) with. ``grid_radius_mm``: the
    grid is built for at least this radius (so that calls with radii below it share one).
    """
    empty = np.zeros(0, dtype=np.int64)
    if len(predicted_xyz) == 0 or points_w.n == 0:
        return empty, empty
    k = min(k, points_w.n)
    if compiled:
        query = z_weighted(predicted_xyz, z_weight)
        bound = float(radius_mm.max())
        grid = points_w.grid(max(bound, grid_radius_mm))
        rows, cols = np.empty(len(query) * k, np.int64), np.empty(len(query) * k, np.int64)
        cost = np.empty(len(query) * k)
        n = candidates_kernel(query, np.asarray(radius_mm, np.float64), k, bound * bound, grid.sorted_xyz, grid.order,
                              grid.lo, grid.cell, grid.dims, grid.cell_start, np.asarray(free, bool), rows, cols, cost)
        rows, cols, cost = rows[:n], cols[:n], cost[:n]
        chosen = greedy_one_to_one(rows, cols, cost)
        return rows[chosen], cols[chosen]
    dist, idx = points_w.tree.query(z_weighted(predicted_xyz, z_weight), k=k,
                                    distance_upper_bound=float(radius_mm.max()))
    dist, idx = dist.reshape(len(predicted_xyz), k), idx.reshape(len(predicted_xyz), k)
    ok = np.isfinite(dist) & (dist <= radius_mm[:, None])
    ok[ok] = free[idx[ok]]
    rows = np.broadcast_to(np.arange(len(predicted_xyz))[:, None], dist.shape)[ok]
    cols, cost = idx[ok], dist[ok]
    chosen = greedy_one_to_one(rows, cols, cost, compiled=compiled)
    return rows[chosen], cols[chosen]


def neighbourhood_vote(open_xyz: np.ndarray, prev_xyz: np.ndarray, prev_points: FramePoints, open_index: np.ndarray,
                       free_xyz: np.ndarray, points_w: FramePoints, search_mm: float, search_z_weight: float,
                       neighbour_mm: float,
                       trust_mm: float, z_weight: float, max_candidates: int, max_neighbours: int,
                       min_matches: int, *, compiled: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. 24-28 over bounded candidate lists.

    For each open end (``open_xyz`` (A, 3), its row ``open_index`` in ``prev_xyz``), the
    ``max_candidates`` nearest particles of ``free_xyz`` (F, 3) within ``search_mm`` (z scaled by
    ``search_z_weight``: 1 bounds a displacement, A_z the thesis's r_T ellipsoid) are candidate
    partners; each candidate displacement is carried onto the end's
    ``max_neighbours`` nearest previous-frame neighbours (``prev_points``: ``prev_xyz``, plain)
    within ``neighbour_mm``, and a carried
    neighbour that lands within ``trust_mm`` (z-weighted) of some particle of ``points_w`` (this
    frame, z-weighted) confirms it. Candidates with at least ``min_matches`` confirmations are
    chosen one-to-one, most confirmations first (ties: the shorter displacement and the smaller
    mean residual).

    ``compiled=False``: k-d tree queries (one per carried neighbour), the reference the tests
    compare the compiled grid searches (`plen_track.kernels.k_nearest_kernel` for the candidates
    and the neighbours, `confirmations_kernel` for the count) with.

    Returns (open end index, free index, confirmations) of the chosen pairs.
    """
    empty = np.zeros(0, dtype=np.int64)
    if len(open_xyz) == 0 or len(free_xyz) == 0:
        return empty, empty, empty
    kc = min(max_candidates, len(free_xyz))
    free_points = FramePoints(z_weighted(free_xyz, search_z_weight))
    open_w = z_weighted(open_xyz, search_z_weight)
    cd, cj = free_points.k_nearest(open_w, kc, search_mm, compiled)
    has = np.isfinite(cd)
    ci = np.nonzero(has)[0]                                              # row-major: the end of each
    cj = cj[has]
    if ci.size == 0:
        return empty, empty, empty
    kn = min(max_neighbours + 1, len(prev_xyz))
    nd, nk = prev_points.k_nearest(open_xyz, kn, neighbour_mm, compiled)
    usable = np.isfinite(nd) & (nk != open_index[:, None])
    displacement = free_xyz[cj] - open_xyz[ci]                           # (C, 3)
    if compiled:
        grid = points_w.grid(trust_mm)
        hits, residual = np.zeros(ci.size, np.int64), np.zeros(ci.size)
        confirmations_kernel(np.ascontiguousarray(open_xyz, dtype=np.float64),
                             np.ascontiguousarray(free_xyz, dtype=np.float64),
                             np.ascontiguousarray(prev_xyz, dtype=np.float64), ci.astype(np.int64),
                             cj.astype(np.int64), np.where(usable, nk, 0).astype(np.int64), usable, float(z_weight),
                             grid.sorted_xyz, grid.lo, grid.cell, grid.dims, grid.cell_start,
                             float(trust_mm) ** 2, int(min_matches), hits, residual)
    else:
        neighbour_ok = usable[ci]                                        # (C, kn)
        neighbour = np.where(neighbour_ok, nk[ci], 0)
        carried = prev_xyz[neighbour] + displacement[:, None, :]
        d, _ = points_w.tree.query(z_weighted(carried.reshape(-1, 3), z_weight), k=1, distance_upper_bound=trust_mm)
        d = d.reshape(neighbour.shape)
        hit = np.isfinite(d) & neighbour_ok
        hits = hit.sum(axis=1)
        residual = np.where(hit, d, 0.0).sum(axis=1) / np.maximum(hits, 1)
    confirmed = np.nonzero(hits >= min_matches)[0]
    # among equally confirmed candidates the shorter displacement, then the smaller residual
    # (each term < 0.25, so together they never outweigh one confirmation): on a regular
    # lattice (a dot target) every lattice step is confirmed by all neighbours alike
    step = z_weighted(displacement[confirmed], search_z_weight)
    length = np.sqrt(np.einsum("ij,ij->i", step, step))
    cost = -hits[confirmed] + length / (4.0 * search_mm) + residual[confirmed] / (4.0 * trust_mm)
    chosen = confirmed[greedy_one_to_one(ci[confirmed], cj[confirmed], cost, compiled=compiled)]
    return ci[chosen], cj[chosen], hits[chosen]
