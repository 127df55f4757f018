"""One-to-one choice among candidate pairs, and the anisotropic metric of the tracker."""
from __future__ import annotations

import numpy as np


def z_weighted(xyz_mm: np.ndarray, z_weight: float) -> np.ndarray:
    """Return positions with z multiplied by ``z_weight`` (A_z of eq. 31), as a new array.

    Euclidean distances between weighted positions are the thesis's anisotropic distances
    ``sqrt(dx^2 + dy^2 + (A_z dz)^2)``: with ``A_z < 1`` a radius r accepts z deviations up to
    ``r / A_z``, which is how the tracker tolerates the locator's much larger z noise.
    """
    out = np.array(xyz_mm, dtype=np.float64, copy=True).reshape(-1, 3)
    out[:, 2] *= z_weight
    return out


def greedy_one_to_one(rows: np.ndarray, cols: np.ndarray, cost: np.ndarray) -> np.ndarray:
    """Choose pairs so that each row and each column is used at most once, cheapest first.

    The result equals the classic greedy assignment (sort all candidate pairs by cost, accept a
    pair when both its row and its column are still free), computed in vectorised rounds: in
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
        Indices into the candidate arrays of the accepted pairs.
    """
    rows = np.asarray(rows, dtype=np.int64)
    cols = np.asarray(cols, dtype=np.int64)
    cost = np.asarray(cost, dtype=np.float64)
    order = np.lexsort((cols, rows, cost))
    remaining = order
    accepted = []
    while remaining.size:
        r, c = rows[remaining], cols[remaining]
        # first occurrence in cost order = cheapest pair of that row / column
        _, first_r = np.unique(r, return_index=True)
        _, first_c = np.unique(c, return_index=True)
        best_of_row = np.zeros(remaining.size, dtype=bool)
        best_of_row[first_r] = True
        best_of_col = np.zeros(remaining.size, dtype=bool)
        best_of_col[first_c] = True
        take = best_of_row & best_of_col
        chosen = remaining[take]
        accepted.append(chosen)
        used_r = np.isin(r, rows[chosen])
        used_c = np.isin(c, cols[chosen])
        remaining = remaining[~(used_r | used_c)]
    if not accepted:
        return np.zeros(0, dtype=np.int64)
    return np.concatenate(accepted)
