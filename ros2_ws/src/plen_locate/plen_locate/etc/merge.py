"""One particle from the up to three per-lens-type estimates (thesis 3.5).

Estimates of different lens types are the same particle when each is the other's nearest
estimate of its type inside an ellipsoid (half-axes ``xy`` in-plane, ``z`` in depth: depth is
less certain). Linked estimates form clusters (connected components); each cluster becomes one
particle by the selected `BestEstimate` rule.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from plen_locate.camera import N_LENS_TYPES
from plen_locate.etc._shared_kernels import counting_sort, union_find_root, union_min
from plen_locate.etc.config import BestEstimate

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
        tests compare the compiled sweep (`mutual_nearest_components_kernel`) with.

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


def choose(clusters: Clusters, rule: BestEstimate, residual_px: np.ndarray, intensity: np.ndarray, *,
           compiled: bool = True) -> np.ndarray:
    """Index of the winning estimate of each cluster under RESIDUAL or INTENSITY (ties: first).

    ``compiled=False``: a lexsort by cluster, score and index (the first of each cluster wins),
    the reference the tests compare `best_of_clusters_kernel` with. A cluster without
    estimates gets -1.
    """
    score = residual_px if rule is BestEstimate.RESIDUAL else -intensity
    score = np.where(np.isfinite(score), score, np.inf)
    if not compiled:
        label = np.asarray(clusters.label, dtype=np.int64)
        order = np.lexsort((np.arange(label.size), score, label))
        first = np.ones(order.size, bool)
        first[1:] = label[order][1:] != label[order][:-1]
        best = np.full(clusters.n_clusters, -1, np.int64)
        best[label[order[first]]] = order[first]
        return best
    best = np.empty(clusters.n_clusters, np.int64)
    best_of_clusters_kernel(np.ascontiguousarray(clusters.label, dtype=np.int64), clusters.n_clusters, score, best)
    return best


#: fewest confirmed estimates of a lens type in a frame whose median residual `typical_residual_px` trusts
MIN_CONFIRMED_FOR_TYPICAL = 20


def typical_residual_px(residual_px: np.ndarray, lens_type: np.ndarray, confirmed: np.ndarray) -> np.ndarray:
    """Per lens type, the median RMS residual (px) of one frame's confirmed estimates.

    Parameters
    ----------
    residual_px : (G,) float
        Per-view RMS triangulation residual of each estimate, px.
    lens_type : (G,) int
        Lens type (0, 1, 2) of each estimate.
    confirmed : (G,) bool
        Estimates that another lens type confirms (their merge cluster holds more than one).

    Returns
    -------
    (N_LENS_TYPES,) float64
        The median per type; 0 where a type has fewer than `MIN_CONFIRMED_FOR_TYPICAL` confirmed
        estimates (no frame-relative limit then).
    """
    typical = np.zeros(N_LENS_TYPES)
    for t in range(N_LENS_TYPES):
        values = residual_px[confirmed & (lens_type == t)]
        if values.size >= MIN_CONFIRMED_FOR_TYPICAL:
            typical[t] = float(np.median(values))
    return typical


def weighted_mean(clusters: Clusters, values: np.ndarray, residual_px: np.ndarray) -> np.ndarray:
    """Per-cluster mean of ``values`` ((N, k)) weighted by 1 / max(residual, floor)^2."""
    w = 1.0 / np.maximum(np.nan_to_num(residual_px, nan=1e3), RESIDUAL_FLOOR_PX) ** 2
    total = np.bincount(clusters.label, w, minlength=clusters.n_clusters)
    out = np.empty((clusters.n_clusters, values.shape[1]))
    for k in range(values.shape[1]):
        out[:, k] = np.bincount(clusters.label, w * values[:, k], minlength=clusters.n_clusters) / total
    return out


# ---- compiled kernels of this step ---------------------------------------------------------------
@njit(cache=True, nogil=True)
def mutual_nearest_components_kernel(position, xy_tolerance, z_tolerance, lens_type, label):
    """Clusters of mutual-nearest estimates of different types in the ellipsoid (see `cluster_estimates`).

    ``position`` (N, 3) is scaled by the half-axes (``xy_tolerance``, ``xy_tolerance``,
    ``z_tolerance``) to the unit ball; rows with a non-finite scaled coordinate take no part.
    For each finite point and each other type: the nearest finite point of that type at
    squared distance ``(dx^2 + dy^2) + dz^2 < 1`` (ties: the lowest index), searched in the
    3 x 3 cells around the point's cell of an (x, y) grid of cells at least 1 wide. Mutual
    nearest pairs are linked; ``label`` ((N,) out) numbers the components 0.. in the order of
    their smallest index (as `scipy.sparse.csgraph.connected_components` does). Returns the count.
    """
    n = position.shape[0]
    x = np.empty(n)
    y = np.empty(n)
    z = np.empty(n)
    finite = np.empty(n, np.bool_)
    for i in range(n):
        x[i] = position[i, 0] / xy_tolerance
        y[i] = position[i, 1] / xy_tolerance
        z[i] = position[i, 2] / z_tolerance
        finite[i] = math.isfinite(x[i]) and math.isfinite(y[i]) and math.isfinite(z[i])
    # each type's rank among the types present
    types = np.unique(lens_type)
    n_codes = types.size
    code = np.searchsorted(types, lens_type)
    nearest = np.full((n, n_codes), -1, np.int64)
    x_min, x_max, y_min, y_max = np.inf, -np.inf, np.inf, -np.inf
    n_finite = 0
    for i in range(n):
        if finite[i]:
            x_min, x_max = min(x_min, x[i]), max(x_max, x[i])
            y_min, y_max = min(y_min, y[i]), max(y_max, y[i])
            n_finite += 1
    if n_finite:
        # about one point per cell (at most 3 N + 1 cells), never narrower than the unit radius
        # (a hair wider, so that points closer than 1 are never two cells apart after rounding)
        cell = max(1.000001, math.sqrt((x_max - x_min) * (y_max - y_min) / n_finite),
                   max(x_max - x_min, y_max - y_min) / n_finite)
        nx = int((x_max - x_min) / cell) + 1
        ny = int((y_max - y_min) / cell) + 1
        cell_of = np.full(n, -1, np.int64)  # -1: not finite, in no cell
        for i in range(n):
            if finite[i]:
                cell_of[i] = int((y[i] - y_min) / cell) * nx + int((x[i] - x_min) / cell)
        members, first = counting_sort(cell_of, nx * ny)
        best = np.empty(n_codes)
        for i in range(n):
            if not finite[i]:
                continue
            best[:] = np.inf
            cx = cell_of[i] % nx
            cy = cell_of[i] // nx
            for gy in range(max(cy - 1, 0), min(cy + 2, ny)):
                for gx in range(max(cx - 1, 0), min(cx + 2, nx)):
                    c = gy * nx + gx
                    for s in range(first[c], first[c + 1]):
                        j = members[s]
                        k = code[j]
                        if k == code[i]:
                            continue
                        dx = x[j] - x[i]
                        dy = y[j] - y[i]
                        dz = z[j] - z[i]
                        d2 = dx * dx + dy * dy + dz * dz
                        if d2 < 1.0 and (d2 < best[k] or (d2 == best[k] and j < nearest[i, k])):
                            best[k] = d2
                            nearest[i, k] = j
    root = np.arange(n)
    for i in range(n):
        for c in range(n_codes):
            j = nearest[i, c]
            if j > i and nearest[j, code[i]] == i:
                union_min(root, i, j)
    n_labels = 0
    for i in range(n):
        r = union_find_root(root, i)
        if r == i:
            label[i] = n_labels
            n_labels += 1
        else:
            label[i] = label[r]
    return n_labels


@njit(cache=True, nogil=True)
def best_of_clusters_kernel(label, n_clusters, score, best):
    """``best`` ((n_clusters,) out): the index of each cluster's lowest ``score`` (ties: the first)."""
    best[:] = -1
    for i in range(label.size):
        c = label[i]
        if best[c] < 0 or score[i] < score[best[c]]:
            best[c] = i


@njit(cache=True, nogil=True)
def dense_labels_kernel(label, n_labels, out):
    """``out``: ``label`` renumbered 0.. in the order of the labels present (``np.unique``'s
    inverse for labels in [0, n_labels)); returns how many are present."""
    rank = np.zeros(n_labels, np.int64)
    for i in range(label.size):
        rank[label[i]] = 1
    n_present = 0
    for c in range(n_labels):
        present = rank[c]
        rank[c] = n_present
        n_present += present
    for i in range(label.size):
        out[i] = rank[label[i]]
    return n_present


def warm_up() -> None:
    """Compile (or load from the cache) this step's kernels for the argument types the locator uses."""
    group = np.zeros(3, np.int64)
    mutual_nearest_components_kernel(np.zeros((3, 3)), 0.5, 5.0, group, group.copy())
    best_of_clusters_kernel(group, 1, np.arange(3.0), np.zeros(1, np.int64))
    dense_labels_kernel(group, 1, group.copy())
