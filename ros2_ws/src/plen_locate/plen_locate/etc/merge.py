"""One particle from the up to three per-lens-type estimates (thesis 3.5).

Estimates of different lens types are the same particle when each is the other's nearest
estimate of its type inside an ellipsoid (half-axes ``xy`` in-plane, ``z`` in depth: depth is
less certain). Linked estimates form clusters (connected components); each cluster becomes one
particle by the selected `BestEstimate` rule.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plen_locate.etc.config import BestEstimate
from plen_locate.etc.group_kernels import best_of_clusters_kernel, mutual_nearest_components_kernel

#: residuals below this (px) count as this when weighting (a perfect fit is not infinitely good)
RESIDUAL_FLOOR_PX = 0.01


@dataclass(frozen=True)
class Clusters:
    """Cluster label of each estimate and the number of clusters."""

    label: np.ndarray
    n_clusters: int


def cluster_estimates(position: np.ndarray, lens_type: np.ndarray, xy_tolerance: float,
                      z_tolerance: float, *, compiled: bool = True) -> Clusters:
    """Link mutual-nearest estimates of different types within the ellipsoid.

    Parameters
    ----------
    position : (N, 3) float64
        (x, y, z) of each estimate in one unit system (mm, or px and virtual depth).
    lens_type : (N,) int
    xy_tolerance, z_tolerance : float
        Ellipsoid half-axes in the units of ``position``; 0 disables merging.
    compiled : bool
        False: the scipy formulation (a k-d tree per type, sparse connected components) the
        tests compare the compiled sweep (`group_kernels.mutual_nearest_components_kernel`) with.

    Notes
    -----
    The nearest estimate of another type lies strictly inside the ellipsoid; of several
    equally near ones the compiled sweep takes the lowest index. Clusters are numbered in the
    order of their first estimate; estimates with a non-finite position stay alone.
    """
    n = position.shape[0]
    if n == 0 or xy_tolerance <= 0 or z_tolerance <= 0:
        return Clusters(np.arange(n), n)
    if compiled:
        label = np.empty(n, np.int64)
        n_clusters = mutual_nearest_components_kernel(np.ascontiguousarray(position, dtype=np.float64),
                                                      float(xy_tolerance), float(z_tolerance),
                                                      np.ascontiguousarray(lens_type, dtype=np.int64), label)
        return Clusters(label, int(n_clusters))
    scaled = position / np.array([xy_tolerance, xy_tolerance, z_tolerance])
    finite = np.all(np.isfinite(scaled), axis=1)
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    by_type = {t: np.flatnonzero((lens_type == t) & finite) for t in np.unique(lens_type)}
    trees = {t: cKDTree(scaled[idx]) for t, idx in by_type.items() if idx.size}
    rows, cols = [], []
    types = sorted(trees)
    for a_pos, a in enumerate(types):
        for b in types[a_pos + 1:]:
            ia, ib = by_type[a], by_type[b]
            d_ab, j_ab = trees[b].query(scaled[ia], distance_upper_bound=1.0)
            d_ba, j_ba = trees[a].query(scaled[ib], distance_upper_bound=1.0)
            hit = np.isfinite(d_ab)
            a_idx = np.flatnonzero(hit)
            b_idx = j_ab[hit]
            back_ok = np.isfinite(d_ba[b_idx]) & (j_ba[b_idx] == a_idx)
            rows.append(ia[a_idx[back_ok]])
            cols.append(ib[b_idx[back_ok]])
    if not rows:
        return Clusters(np.arange(n), n)
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    graph = coo_matrix((np.ones(r.size), (r, c)), shape=(n, n))
    n_clusters, label = connected_components(graph, directed=False)
    return Clusters(label, int(n_clusters))


def choose(clusters: Clusters, rule: BestEstimate, residual_px: np.ndarray, intensity: np.ndarray) -> np.ndarray:
    """Index of the winning estimate of each cluster under RESIDUAL or INTENSITY (ties: first)."""
    score = residual_px if rule is BestEstimate.RESIDUAL else -intensity
    score = np.where(np.isfinite(score), score, np.inf)
    best = np.empty(clusters.n_clusters, np.int64)
    best_of_clusters_kernel(np.ascontiguousarray(clusters.label, dtype=np.int64), clusters.n_clusters, score, best)
    return best


def weighted_mean(clusters: Clusters, values: np.ndarray, residual_px: np.ndarray) -> np.ndarray:
    """Per-cluster mean of ``values`` ((N, k)) weighted by 1 / max(residual, floor)^2."""
    w = 1.0 / np.maximum(np.nan_to_num(residual_px, nan=1e3), RESIDUAL_FLOOR_PX) ** 2
    total = np.bincount(clusters.label, w, minlength=clusters.n_clusters)
    out = np.empty((clusters.n_clusters, values.shape[1]))
    for k in range(values.shape[1]):
        out[:, k] = np.bincount(clusters.label, w * values[:, k], minlength=clusters.n_clusters) / total
    return out
