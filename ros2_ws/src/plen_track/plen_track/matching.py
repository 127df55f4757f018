"""One-to-one choice among candidate pairs, and the anisotropic metric of the tracker."""
from __future__ import annotations

import numpy as np

from plen_track.kernels import greedy_kernel
from plen_track.tables import segment_starts


def z_weighted(xyz_mm: np.ndarray, z_weight: float) -> np.ndarray:
    """Return positions with z multiplied by ``z_weight`` (A_z of eq. 31), as a new array.

    Euclidean distances between weighted positions are the thesis's anisotropic distances
    ``sqrt(dx^2 + dy^2 + (A_z dz)^2)``: with ``A_z < 1`` a radius r accepts z deviations up to
    ``r / A_z``, which is how the tracker tolerates the locator's much larger z noise.
    """
    out = np.array(xyz_mm, dtype=np.float64, copy=True).reshape(-1, 3)
    out[:, 2] *= z_weight
    return out


def quantile(values: np.ndarray, q: float) -> float:
    """The ``q`` quantile (0..1) of ``values`` (K,) with numpy's default linear interpolation, by one
    partial sort: np.percentile and np.median cost several times more per call, and the tracker
    takes a few per frame (NaN for no values)."""
    values = np.asarray(values, dtype=np.float64).ravel()
    if values.size == 0:
        return float("nan")
    position = q * (values.size - 1)
    lo = int(position)
    fraction = position - lo
    if fraction == 0.0:
        return float(np.partition(values, lo)[lo])
    part = np.partition(values, [lo, lo + 1])
    low = float(part[lo])
    return low + fraction * (float(part[lo + 1]) - low)


def greedy_one_to_one(rows: np.ndarray, cols: np.ndarray, cost: np.ndarray, *, compiled: bool = True) -> np.ndarray:
    """Choose pairs so that each row and each column is used at most once, cheapest first.

    The classic greedy assignment: sort all candidate pairs by cost, accept a pair when both its
    row and its column are still free (`plen_track.kernels.greedy_kernel`). ``compiled=False``,
    the reference, computes the same choice in vectorised rounds: in
    each round every pair that is the cheapest remaining pair of both its row and its column is
    accepted (such pairs never compete), then pairs touching an accepted row or column are
    dropped. Ties are broken by (row, col) so that the result is deterministic.

    Parameters
    ----------
    rows, cols : (K,) int
        The candidate pairs (e.g. track index, particle index).
    cost : (K,) float
        Lower is better (a distance, or a negated score).

    Returns
    -------
    (M,) int
        Indices into the candidate arrays of the accepted pairs, ascending.
    """
    rows = np.asarray(rows, dtype=np.int64)
    cols = np.asarray(cols, dtype=np.int64)
    cost = np.asarray(cost, dtype=np.float64)
    if rows.size == 0:
        return np.zeros(0, dtype=np.int64)
    if compiled:
        taken = np.zeros(rows.size, dtype=bool)
        greedy_kernel(rows, cols, cost, int(rows.max()) + 1, int(cols.max()) + 1, taken)
        return np.nonzero(taken)[0]
    # a row none of whose columns appears in another row's pairs competes with nobody: its
    # cheapest pair is what the greedy would take (the common case: one track, own candidates)
    n_r, n_c = int(rows.max()) + 1, int(cols.max()) + 1
    shared_col = np.bincount(cols, minlength=n_c)[cols] > 1
    row_shares = np.bincount(rows, weights=shared_col, minlength=n_r) > 0
    free_pair = np.flatnonzero(~row_shares[rows])
    by_row = free_pair[np.lexsort((cols[free_pair], cost[free_pair], rows[free_pair]))]
    accepted = [by_row[segment_starts(rows[by_row])]]
    contested = np.flatnonzero(row_shares[rows])
    order = contested[np.lexsort((cols[contested], rows[contested], cost[contested]))]
    r_all, c_all = rows[order], cols[order]
    remaining = np.arange(order.size)
    while remaining.size:
        r, c = r_all[remaining], c_all[remaining]
        rank = np.arange(remaining.size)
        # rank (in cost order) of the cheapest remaining pair of each row and each column
        best_r = np.full(n_r, remaining.size)
        np.minimum.at(best_r, r, rank)
        best_c = np.full(n_c, remaining.size)
        np.minimum.at(best_c, c, rank)
        take = (best_r[r] == rank) & (best_c[c] == rank)
        accepted.append(order[remaining[take]])
        used_r = np.zeros(n_r, dtype=bool)
        used_r[r[take]] = True
        used_c = np.zeros(n_c, dtype=bool)
        used_c[c[take]] = True
        remaining = remaining[~(used_r[r] | used_c[c])]
    return np.sort(np.concatenate(accepted))


def optimal_one_to_one(rows: np.ndarray, cols: np.ndarray, cost: np.ndarray, unmatched_cost: float) -> np.ndarray:
    """Choose pairs so that each row and each column is used at most once, at the least total cost.

    The optimum of the problem `greedy_one_to_one` approximates: leaving a pair's row or column
    unmatched is allowed and costs ``unmatched_cost`` per pair not made, so the choice minimises
    ``sum(cost[chosen]) + unmatched_cost * (pairs that could have been made but were not)``, i.e.
    maximises ``sum(unmatched_cost - cost[chosen])``; a pair dearer than ``unmatched_cost`` is
    never chosen. Solved exactly by `scipy.sparse.csgraph.min_weight_full_bipartite_matching`
    (LAPJVsp) on the sparse candidate graph with one dummy "no link" node per row and per column
    (the standard reduction of a maximum-weight matching to a full one).

    ``rows``, ``cols``, ``cost`` (finite) and the result (indices of the accepted pairs, ascending)
    are those of `greedy_one_to_one`; ``unmatched_cost`` is what a pair not made costs (the bound
    above which a pair is not worth making).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import min_weight_full_bipartite_matching

    rows, cols, cost = (np.asarray(a, dtype=d) for a, d in ((rows, np.int64), (cols, np.int64), (cost, np.float64)))
    useful = np.flatnonzero(cost < unmatched_cost)
    if useful.size == 0:
        return np.zeros(0, dtype=np.int64)
    # duplicate (row, col) pairs would be summed by the sparse matrix: keep the cheapest of each
    order = useful[np.lexsort((cost[useful], cols[useful], rows[useful]))]
    first = np.r_[True, (np.diff(rows[order]) != 0) | (np.diff(cols[order]) != 0)]
    pair = order[first]
    r_ids, r = np.unique(rows[pair], return_inverse=True)
    c_ids, c = np.unique(cols[pair], return_inverse=True)
    n_r, n_c = r_ids.size, c_ids.size
    # weights shifted to be positive (sparse zeros are non-edges); a full matching has n_r + n_c
    # edges whatever is chosen, so a common shift leaves the optimum unchanged
    shift = 1.0 + float(unmatched_cost - cost[pair].min())
    gain_cost = cost[pair] - unmatched_cost + shift          # a made pair, < shift
    # [real pairs | row i unmatched] over [column j unmatched | dummy-dummy where (i, j) is a pair]
    i = np.r_[r, np.arange(n_r), n_r + np.arange(n_c), n_r + c]
    j = np.r_[c, n_c + np.arange(n_r), np.arange(n_c), n_c + r]
    w = np.r_[gain_cost, np.full(n_r + n_c, shift), np.full(pair.size, shift)]
    graph = coo_matrix((w, (i, j)), shape=(n_r + n_c, n_c + n_r)).tocsr()
    match = min_weight_full_bipartite_matching(graph)[1]        # column of every row
    real = np.flatnonzero(match[:n_r] < n_c)
    chosen = np.zeros(n_r, bool)
    chosen[real] = True
    # the chosen pair of each matched row: the (r, c) entry of pair
    hit = chosen[r] & (match[r] == c)
    return np.sort(pair[hit])
