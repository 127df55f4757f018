"""Compiled (numba) kernels of the tracker's hot loops, each beside the readable numpy reference
of its step (``compiled=False`` there; tests/test_tracker_kernels.py compares the two).

- `confirmations_kernel`: the eq. 28 confirmation count of `plen_track.initialisation.neighbourhood_vote`
  (a neighbour carried by a candidate displacement lands within r_q of some particle), with a
  cell grid (`PointGrid`) in place of one k-d tree query per carried neighbour;
- `candidates_kernel`: the k nearest particles within each prediction's radius of
  `plen_track.initialisation.predicted_links` (the reference: a k-d tree query), over the grid;
- `k_nearest_kernel`: the k nearest sources within a radius of `plen_track.initialisation.field_estimate`
  (the reference: a k-d tree of the sources per call);
- `spacing_median_kernel`: the median nearest-neighbour distance of `plen_track.initialisation.mean_spacing_mm`
  (the reference: a k-d tree query);
- `greedy_kernel`: the sequential greedy one-to-one choice of `plen_track.matching.greedy_one_to_one`
  (the reference: the same choice in vectorised numpy rounds);
- `polynomial_fit_kernel`: the least-squares polynomials of `plen_track.track_store.TrackStore.fit`
  read straight from the ring buffer (the reference: `plen_track.polyfit.fit_polynomials`);
- `compact_kernel`: `plen_track.track_store.TrackStore.compact` (the reference: numpy copies).

Whole steps built from these are in `plen_track.step_kernels`.

Lengths mm, time in frames, like their callers.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

#: grid cells per point at most (bounds the grid's memory whatever the points' extent)
_CELLS_PER_POINT = 16


class PointGrid:
    """Points (N, 3) sorted into cubic cells, for "nearest points within r" queries.

    Parameters
    ----------
    xyz : (N, 3) float
        The points (any length unit; queries use the same).
    radius : float
        Largest query radius the grid serves (same unit).
    cell_radii : float
        Cell side in radii: a query visits the cells its ball meets, 2 x 2 x 2 at most for the
        default (just over 2); smaller cells test fewer points where the radius holds many.
    """

    def __init__(self, xyz: np.ndarray, radius: float, cell_radii: float = 2.05):
        self.xyz = np.ascontiguousarray(xyz, dtype=np.float64)
        self.radius = float(radius)
        # one compiled call: numpy's axis-0 min/max of (N, 3) alone cost ~0.2 ms each
        self.lo, self.cell, self.dims, self.cell_start, self.order, self.sorted_xyz = _grid_kernel(
            self.xyz, self.radius, float(cell_radii), _CELLS_PER_POINT)

    def k_nearest(self, query: np.ndarray, k: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Distances (Q, k) and indices (Q, k) of each query's k nearest points within ``radius``.

        As ``cKDTree.query(query, k, distance_upper_bound=radius)``: misses are inf and N
        (`k_nearest_kernel`). ``radius`` is at most the grid's.
        """
        query = np.ascontiguousarray(query, dtype=np.float64)
        dist, idx = np.empty((len(query), k)), np.empty((len(query), k), np.int64)
        k_nearest_kernel(query, k, float(radius) ** 2, self.sorted_xyz, self.order, self.lo, self.cell, self.dims,
                         self.cell_start, dist, idx)
        return dist, idx


@njit(cache=True, nogil=True)
def bounds_kernel(xyz):
    """Lower and upper corner (3,) of the points' bounding box (zeros for no points)."""
    lo, hi = np.zeros(3), np.zeros(3)
    if xyz.shape[0] == 0:
        return lo, hi
    lo[:] = xyz[0]
    hi[:] = xyz[0]
    for i in range(1, xyz.shape[0]):
        for d in range(3):
            lo[d] = min(lo[d], xyz[i, d])
            hi[d] = max(hi[d], xyz[i, d])
    return lo, hi


@njit(cache=True, nogil=True)
def _cell_index(value, lo, cell, dim):
    """Cell of ``value`` along one axis, clipped into [0, dim)."""
    c = int(math.floor((value - lo) / cell))
    return min(max(c, 0), dim - 1)


@njit(cache=True, nogil=True)
def _grid_kernel(xyz, radius, cell_radii, cells_per_point):
    """The grid of `PointGrid`: lower corner (3,), cell side, cells per axis (3,), and a counting
    sort of the points by cell: cell_start (cells + 1,), order (N,), the sorted points (N, 3)."""
    n = xyz.shape[0]
    lo, hi = bounds_kernel(xyz)
    cell = max(cell_radii * radius, 1e-12)
    dims = np.ones(3, np.int64)
    while True:
        total = 1.0
        for d in range(3):
            total *= math.floor((hi[d] - lo[d]) / cell) + 1.0
        if total <= cells_per_point * n + 1000:
            break
        cell *= 1.5
    for d in range(3):
        dims[d] = int(math.floor((hi[d] - lo[d]) / cell)) + 1
    n_cells = dims[0] * dims[1] * dims[2]
    key = np.empty(n, np.int64)
    cell_start = np.zeros(n_cells + 1, np.int64)
    for i in range(n):
        cx = _cell_index(xyz[i, 0], lo[0], cell, dims[0])
        cy = _cell_index(xyz[i, 1], lo[1], cell, dims[1])
        cz = _cell_index(xyz[i, 2], lo[2], cell, dims[2])
        key[i] = (cx * dims[1] + cy) * dims[2] + cz
        cell_start[key[i] + 1] += 1
    for c in range(n_cells):
        cell_start[c + 1] += cell_start[c]
    fill = cell_start[:-1].copy()
    order = np.empty(n, np.int64)
    sorted_xyz = np.empty((n, 3))
    for i in range(n):
        order[fill[key[i]]] = i
        sorted_xyz[fill[key[i]]] = xyz[i]
        fill[key[i]] += 1
    return lo, cell, dims, cell_start, order, sorted_xyz


@njit(cache=True, nogil=True, inline="always")
def _pairwise_sum(values, n):
    """numpy's summation order for ``n`` < 128 values (so that sums match the reference's)."""
    if n < 8:
        total = 0.0
        for i in range(n):
            total += values[i]
        return total
    r = values[:8].copy()
    i = 8
    while i < n - (n % 8):
        for j in range(8):
            r[j] += values[i + j]
        i += 8
    total = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        total += values[i]
        i += 1
    return total


@njit(cache=True, nogil=True, inline="always")
def _ball_cells(qx, qy, qz, ub2, lo, cell, dims):
    """The cell index range (x0, x1, y0, y1, z0, z1), inclusive and clipped to the grid, of every cell
    the ball of radius sqrt(``ub2``) about q meets."""
    reach = math.sqrt(ub2) * (1.0 + 1e-9) + 1e-12  # a relative margin so that rounding never hides a point
    return (_cell_index(qx - reach, lo[0], cell, dims[0]), _cell_index(qx + reach, lo[0], cell, dims[0]),
            _cell_index(qy - reach, lo[1], cell, dims[1]), _cell_index(qy + reach, lo[1], cell, dims[1]),
            _cell_index(qz - reach, lo[2], cell, dims[2]), _cell_index(qz + reach, lo[2], cell, dims[2]))


@njit(cache=True, nogil=True, inline="always")
def _nearest_within(qx, qy, qz, ub2, grid_xyz, lo, cell, dims, cell_start):
    """Squared distance to the nearest grid point strictly within sqrt(``ub2``) of q (inf if none):
    every cell the ball meets, visited directly (the distance `_k_nearest` with k = 1 finds, without
    its rings: for a radius of at most half a cell, `PointGrid`'s default, that is 2 x 2 x 2 cells)."""
    x0, x1, y0, y1, z0, z1 = _ball_cells(qx, qy, qz, ub2, lo, cell, dims)
    best = np.inf
    for cx in range(x0, x1 + 1):
        for cy in range(y0, y1 + 1):
            row = (cx * dims[1] + cy) * dims[2]
            for s in range(cell_start[row + z0], cell_start[row + z1 + 1]):   # the z cells are contiguous
                dx = qx - grid_xyz[s, 0]
                dy = qy - grid_xyz[s, 1]
                dz = qz - grid_xyz[s, 2]
                d2 = dx * dx + dy * dy + dz * dz
                if d2 < ub2 and d2 < best:
                    best = d2
    return best


@njit(cache=True, nogil=True)
def confirmations_kernel(open_xyz, free_xyz, prev_xyz, ci, cj, neighbour, usable, z_weight,
                         grid_xyz, lo, cell, dims, cell_start, trust2, min_matches, hits, residual):
    """Per candidate pair (open end ``ci``, free particle ``cj``): carry the end's usable
    neighbours (``neighbour``/``usable`` (A, kn) rows of `prev_xyz`) by the pair's displacement and
    count those landing within sqrt(``trust2``) (z-weighted) of a grid point (`PointGrid`'s
    ``sorted_xyz`` .. ``cell_start``); ``hits`` (C,) and
    ``residual`` (C,) (mean distance of the hits, 0 without) are written. A candidate stops being
    counted once it cannot reach ``min_matches``: its ``hits`` is then below ``min_matches``, not
    exact (the vote only chooses among candidates with at least ``min_matches``)."""
    kn = neighbour.shape[1]
    dist = np.zeros(kn)
    for c in range(ci.size):
        a, f = ci[c], cj[c]
        ddx = free_xyz[f, 0] - open_xyz[a, 0]
        ddy = free_xyz[f, 1] - open_xyz[a, 1]
        ddz = free_xyz[f, 2] - open_xyz[a, 2]
        remaining = 0
        for k in range(kn):
            if usable[a, k]:
                remaining += 1
        count = 0
        dist[:] = 0.0
        for k in range(kn):
            if not usable[a, k]:
                continue
            if count + remaining < min_matches:
                break
            remaining -= 1
            j = neighbour[a, k]
            d2 = _nearest_within(prev_xyz[j, 0] + ddx, prev_xyz[j, 1] + ddy, (prev_xyz[j, 2] + ddz) * z_weight, trust2,
                                 grid_xyz, lo, cell, dims, cell_start)
            if d2 < trust2:
                dist[k] = math.sqrt(d2)
                count += 1
        hits[c] = count
        residual[c] = _pairwise_sum(dist, kn) / max(count, 1)


@njit(cache=True, nogil=True, inline="always")
def _fit_row(hist_xyz, hist_frame, n_measured, row, frame, order, max_points, coef):
    """Least-squares polynomial of degree ``order`` (<= 2) of one track row into ``coef``
    (order + 1, 3); returns False (``coef`` untouched) where it has fewer than order + 1 points.

    The sums run in scalars (t is a whole number of frames, so the moments are exact) and the
    normal equations are solved by Cramer's rule, term by term as written below."""
    history = hist_xyz.shape[1]
    n_coef = order + 1
    n_valid = min(n_measured[row], history, max_points)
    if n_valid < n_coef:
        return False
    m0 = m1 = m2 = m3 = m4 = 0.0                  # sums of t^0 .. t^4
    s0x = s0y = s0z = s1x = s1y = s1z = s2x = s2y = s2z = 0.0    # sums of t^k x, t^k y, t^k z
    newest = (n_measured[row] - 1) % history      # one division per row; the slots step back, wrapping
    for age in range(n_valid):
        slot = newest - age if newest >= age else newest - age + history
        t = float(hist_frame[row, slot] - frame)
        t2 = t * t
        t3 = t2 * t
        x, y, z = hist_xyz[row, slot, 0], hist_xyz[row, slot, 1], hist_xyz[row, slot, 2]
        m0 += 1.0
        m1 += t
        m2 += t2
        m3 += t3
        m4 += t3 * t
        s0x += x
        s0y += y
        s0z += z
        s1x += t * x
        s1y += t * y
        s1z += t * z
        s2x += t2 * x
        s2y += t2 * y
        s2z += t2 * z
    if n_coef == 1:
        coef[0, 0], coef[0, 1], coef[0, 2] = s0x / m0, s0y / m0, s0z / m0
    elif n_coef == 2:
        det = m0 * m2 - m1 * m1
        coef[0, 0], coef[1, 0] = (m2 * s0x - m1 * s1x) / det, (-m1 * s0x + m0 * s1x) / det
        coef[0, 1], coef[1, 1] = (m2 * s0y - m1 * s1y) / det, (-m1 * s0y + m0 * s1y) / det
        coef[0, 2], coef[1, 2] = (m2 * s0z - m1 * s1z) / det, (-m1 * s0z + m0 * s1z) / det
    else:
        # the cofactors of the symmetric normal matrix [[m0, m1, m2], [m1, m2, m3], [m2, m3, m4]]
        c00, c01, c02 = m2 * m4 - m3 * m3, m2 * m3 - m1 * m4, m1 * m3 - m2 * m2
        c10, c11, c12 = m3 * m2 - m1 * m4, m0 * m4 - m2 * m2, m2 * m1 - m0 * m3
        c20, c21, c22 = m1 * m3 - m2 * m2, m1 * m2 - m0 * m3, m0 * m2 - m1 * m1
        det = m0 * c00 + m1 * c10 + m2 * c20
        coef[0, 0] = (c00 * s0x + c01 * s1x + c02 * s2x) / det
        coef[1, 0] = (c10 * s0x + c11 * s1x + c12 * s2x) / det
        coef[2, 0] = (c20 * s0x + c21 * s1x + c22 * s2x) / det
        coef[0, 1] = (c00 * s0y + c01 * s1y + c02 * s2y) / det
        coef[1, 1] = (c10 * s0y + c11 * s1y + c12 * s2y) / det
        coef[2, 1] = (c20 * s0y + c21 * s1y + c22 * s2y) / det
        coef[0, 2] = (c00 * s0z + c01 * s1z + c02 * s2z) / det
        coef[1, 2] = (c10 * s0z + c11 * s1z + c12 * s2z) / det
        coef[2, 2] = (c20 * s0z + c21 * s1z + c22 * s2z) / det
    return True


@njit(cache=True, nogil=True)
def polynomial_fit_kernel(hist_xyz, hist_frame, n_measured, rows, frame, order, max_points, out):
    """Least-squares polynomial of degree ``order`` (<= 2) in t = frame index - ``frame`` through the
    newest ``max_points`` kept points of each track row; ``out`` (K, order + 1, 3), NaN where
    fewer than order + 1 points."""
    for r in range(rows.size):
        if not _fit_row(hist_xyz, hist_frame, n_measured, rows[r], frame, order, max_points, out[r]):
            out[r] = np.nan


@njit(cache=True, nogil=True)
def compact_kernel(keep, ids, hist_xyz, hist_frame, n_measured, last_frame, last_particle, first_stamp, remap):
    """`plen_track.track_store.TrackStore.compact`: the rows where ``keep`` (n,) moved down in order,
    in every per-track array; ``remap`` (n + 1,) (-1 in) gets old row -> new row. Returns the rows kept."""
    n_keep = 0
    for r in range(keep.size):
        if not keep[r]:
            continue
        remap[r] = n_keep
        if n_keep != r:
            ids[n_keep] = ids[r]
            hist_xyz[n_keep] = hist_xyz[r]
            hist_frame[n_keep] = hist_frame[r]
            n_measured[n_keep] = n_measured[r]
            last_frame[n_keep] = last_frame[r]
            last_particle[n_keep] = last_particle[r]
            first_stamp[n_keep] = first_stamp[r]
        n_keep += 1
    return n_keep


@njit(cache=True, nogil=True)
def kinematics_kernel(hist_xyz, hist_frame, n_measured, n_rows, frame, t_eval, position, velocity, acceleration):
    """Position, velocity and acceleration (each (n_rows, 3), written where a track has >= 2 points)
    of track rows ``0 .. n_rows - 1`` at t = ``t_eval`` (frames after ``frame``): the least-squares
    line of a two-point track, the quadratic through every kept point of a longer one
    (`plen_track.track_store.TrackStore.kinematics`)."""
    history = hist_xyz.shape[1]
    coef = np.zeros((3, 3))
    for row in range(n_rows):
        order = 1 if n_measured[row] == 2 else 2
        if n_measured[row] < 2 or not _fit_row(hist_xyz, hist_frame, n_measured, row, frame, order, history, coef):
            continue
        t = t_eval[row]
        for d in range(3):
            c2 = coef[2, d] if order == 2 else 0.0
            position[row, d] = coef[0, d] + t * (coef[1, d] + t * c2)
            velocity[row, d] = coef[1, d] + 2.0 * c2 * t
            acceleration[row, d] = 2.0 * c2


@njit(cache=True, nogil=True, inline="always")
def _solve_4(a, b, x):
    """x (4, m) = a^-1 b by Gaussian elimination with partial pivoting (a, b are overwritten)."""
    n, m = 4, b.shape[1]
    for col in range(n):
        pivot = col
        for r in range(col + 1, n):
            if abs(a[r, col]) > abs(a[pivot, col]):
                pivot = r
        if pivot != col:
            for c in range(n):
                a[col, c], a[pivot, c] = a[pivot, c], a[col, c]
            for c in range(m):
                b[col, c], b[pivot, c] = b[pivot, c], b[col, c]
        for r in range(col + 1, n):
            factor = a[r, col] / a[col, col]
            for c in range(col, n):
                a[r, c] -= factor * a[col, c]
            for c in range(m):
                b[r, c] -= factor * b[col, c]
    for r in range(n - 1, -1, -1):
        for c in range(m):
            value = b[r, c]
            for k in range(r + 1, n):
                value -= a[r, k] * x[k, c]
            x[r, c] = value / a[r, r]


@njit(cache=True, nogil=True)
def affine_field_kernel(query_xyz, source_xyz, source_displacement, dist, idx, min_neighbours, radius_mm, z_weight,
                        min_search_mm, max_search_mm, displacement, search_radius, supported, near):
    """The local affine displacement field of `plen_track.initialisation.field_estimate` for each query
    from its k nearest sources (``dist``/``idx`` (Q, k), inf where none): writes ``displacement``
    (Q, 3), ``search_radius`` (Q,), ``supported`` and ``near`` (Q,) bool."""
    q, k = dist.shape
    weight = np.zeros(k)
    rel = np.zeros((k, 4))
    normal = np.zeros((4, 4))
    rhs = np.zeros((4, 3))
    coef = np.zeros((4, 3))
    ridge_terms = np.zeros(k)
    spread_terms = np.zeros(k)
    for i in range(q):
        count = 0
        for j in range(k):
            if np.isfinite(dist[i, j]):
                count += 1
        if count < min_neighbours:
            continue
        near[i] = True
        for j in range(k):
            weight[j] = 1.0 / (dist[i, j] + 0.25 * radius_mm) if np.isfinite(dist[i, j]) else 0.0
        total = _pairwise_sum(weight, k)
        for j in range(k):
            weight[j] /= total
            s = idx[i, j] if np.isfinite(dist[i, j]) else 0
            rel[j, 0] = 1.0
            for d in range(3):
                rel[j, d + 1] = source_xyz[s, d] - query_xyz[i, d]
            ridge_terms[j] = weight[j] * (rel[j, 1] ** 2 + rel[j, 2] ** 2 + rel[j, 3] ** 2)
        normal[:] = 0.0
        rhs[:] = 0.0
        for j in range(k):
            s = idx[i, j] if np.isfinite(dist[i, j]) else 0
            for a in range(4):
                wa = rel[j, a] * weight[j]
                for b in range(4):
                    normal[a, b] += wa * rel[j, b]
                for d in range(3):
                    rhs[a, d] += wa * source_displacement[s, d]
        ridge = 0.3 * _pairwise_sum(ridge_terms, k) / 3.0 + 1e-9
        for a in range(1, 4):
            normal[a, a] += ridge
        _solve_4(normal, rhs, coef)
        for j in range(k):
            s = idx[i, j] if np.isfinite(dist[i, j]) else 0
            sq = 0.0
            for d in range(3):
                fitted = coef[0, d] + rel[j, 1] * coef[1, d] + rel[j, 2] * coef[2, d] + rel[j, 3] * coef[3, d]
                res = source_displacement[s, d] - fitted
                if d == 2:
                    res *= z_weight
                sq += res * res
            spread_terms[j] = weight[j] * sq
        spread = math.sqrt(_pairwise_sum(spread_terms, k))
        for d in range(3):
            displacement[i, d] = coef[0, d]
        search_radius[i] = min(max(3.0 * spread, min_search_mm), max_search_mm)
        # where the neighbours disagree by more than r_T, the field is no guide (a vortex core)
        supported[i] = 3.0 * spread <= max_search_mm


@njit(cache=True, nogil=True)
def _gap(value, lo, cell, c):
    """Squared distance along one axis from ``value`` to cell ``c``'s slab (0 inside it), less a
    slack of 1e-9 cells (a point the cell index put in c may lie outside it by rounding)."""
    below = lo + c * cell - value
    above = value - (lo + (c + 1) * cell)
    gap = max(max(below, above) - 1e-9 * cell, 0.0)
    return gap * gap


@njit(cache=True, nogil=True, inline="always")
def _offer(d2, s, k, ub2, best_d2, best_s, n_best):
    """Insert grid point ``s`` at squared distance ``d2`` into the sorted k best (``best_d2``/``best_s``,
    ``n_best`` of them) if it is strictly within ``ub2`` and nearer than the k-th; returns the new count."""
    if d2 >= ub2 or (n_best == k and d2 >= best_d2[k - 1]):
        return n_best
    slot = min(n_best, k - 1)
    while slot > 0 and best_d2[slot - 1] > d2:
        best_d2[slot] = best_d2[slot - 1]
        best_s[slot] = best_s[slot - 1]
        slot -= 1
    best_d2[slot] = d2
    best_s[slot] = s
    return min(n_best + 1, k)


@njit(cache=True, nogil=True, inline="always")
def _scan_points(qx, qy, qz, k, ub2, grid_xyz, start, end, worst, best_d2, best_s, n_best):
    """Offer the sorted grid points ``start:end`` nearer to q than ``worst`` (squared) to the k best;
    returns the new (n_best, worst): worst becomes the k-th best's squared distance once k are found."""
    for s in range(start, end):
        dx = qx - grid_xyz[s, 0]
        dy = qy - grid_xyz[s, 1]
        dz = qz - grid_xyz[s, 2]
        d2 = dx * dx + dy * dy + dz * dz
        if d2 < worst:
            n_best = _offer(d2, s, k, ub2, best_d2, best_s, n_best)
            if n_best == k:
                worst = best_d2[k - 1]
    return n_best, worst


@njit(cache=True, nogil=True, inline="always")
def _k_nearest(qx, qy, qz, k, ub2, grid_xyz, lo, cell, dims, cell_start, best_d2, best_s):
    """The ``k`` nearest grid points (positions in the sorted grid) strictly within sqrt(``ub2``) of
    q, nearest first, into ``best_d2``/``best_s``; returns how many.

    The cells the ball meets are visited in rings of growing Chebyshev distance R from q's cell,
    and the search stops once no point of the next ring can beat the k-th best: those points
    lie at least (R - 1) cells plus q's margin to its own cell's faces away; within a ring, a cell
    whose box is no nearer than the k-th best (or the bound) is passed over."""
    n_best = 0
    x0, x1, y0, y1, z0, z1 = _ball_cells(qx, qy, qz, ub2, lo, cell, dims)
    qcx, qcy, qcz = _cell_index(qx, lo[0], cell, dims[0]), _cell_index(qy, lo[1], cell, dims[1]), \
        _cell_index(qz, lo[2], cell, dims[2])
    # q's distance to the faces of its (clipped) cell; negative outside the grid, where 0 still bounds
    margin = min(qx - (lo[0] + qcx * cell), lo[0] + (qcx + 1) * cell - qx,
                 qy - (lo[1] + qcy * cell), lo[1] + (qcy + 1) * cell - qy,
                 qz - (lo[2] + qcz * cell), lo[2] + (qcz + 1) * cell - qz)
    margin = max(margin, 0.0) * (1.0 - 1e-9)
    rings = max(qcx - x0, x1 - qcx, qcy - y0, y1 - qcy, qcz - z0, z1 - qcz)
    worst = ub2                  # what a point must beat: the bound, then (k found) the k-th best
    for ring in range(rings + 1):
        if ring > 0:
            gap = (ring - 1) * cell + margin
            if gap * gap >= worst:
                break
        za, zb = max(z0, qcz - ring), min(z1, qcz + ring)
        for cx in range(max(x0, qcx - ring), min(x1, qcx + ring) + 1):
            gap_x = _gap(qx, lo[0], cell, cx)
            for cy in range(max(y0, qcy - ring), min(y1, qcy + ring) + 1):
                # a cell whose box is no nearer than that holds no point that could count
                gap_xy = gap_x + _gap(qy, lo[1], cell, cy)
                if gap_xy >= worst:
                    continue
                row = (cx * dims[1] + cy) * dims[2]
                # a column on the ring's sides is on the ring throughout; one inside only at its two ends
                step = 1 if ring == 0 or abs(cx - qcx) == ring or abs(cy - qcy) == ring else 2 * ring
                for cz in range(qcz - ring, qcz + ring + 1, step):
                    if cz < za or cz > zb or gap_xy + _gap(qz, lo[2], cell, cz) >= worst:
                        continue
                    n_best, worst = _scan_points(qx, qy, qz, k, ub2, grid_xyz, cell_start[row + cz],
                                                 cell_start[row + cz + 1], worst, best_d2, best_s, n_best)
    return n_best


@njit(cache=True, nogil=True, inline="always")
def _k_nearest_direct(qx, qy, qz, k, ub2, grid_xyz, lo, cell, dims, cell_start, best_d2, best_s):
    """`_k_nearest` for a ball that meets few cells: every cell it meets, visited in grid order (the
    z cells of a column are contiguous), the points strictly within sqrt(``ub2``) kept, k best."""
    n_best = 0
    x0, x1, y0, y1, z0, z1 = _ball_cells(qx, qy, qz, ub2, lo, cell, dims)
    worst = ub2                  # what a point must beat: the bound, then (k found) the k-th best
    for cx in range(x0, x1 + 1):
        for cy in range(y0, y1 + 1):
            row = (cx * dims[1] + cy) * dims[2]
            n_best, worst = _scan_points(qx, qy, qz, k, ub2, grid_xyz, cell_start[row + z0],
                                         cell_start[row + z1 + 1], worst, best_d2, best_s, n_best)
    return n_best


@njit(cache=True, nogil=True)
def k_nearest_kernel(query, k, ub2, grid_xyz, grid_index, lo, cell, dims, cell_start, dist, idx):
    """``cKDTree.query(query, k, distance_upper_bound=sqrt(ub2))`` over the grid: ``dist``/``idx``
    (Q, k), nearest first, inf / the number of points where fewer are within the bound."""
    best_d2 = np.empty(k)
    best_s = np.empty(k, np.int64)
    for i in range(query.shape[0]):
        n_best = _k_nearest(query[i, 0], query[i, 1], query[i, 2], k, ub2, grid_xyz, lo, cell, dims, cell_start,
                            best_d2, best_s)
        for b in range(k):
            if b < n_best:
                dist[i, b] = math.sqrt(best_d2[b])
                idx[i, b] = grid_index[best_s[b]]
            else:
                dist[i, b] = np.inf
                idx[i, b] = grid_xyz.shape[0]


@njit(cache=True, nogil=True)
def _quantile(values, q):
    """``plen_track.matching.quantile(values, q)``: numpy's linear interpolation (NaN for none)."""
    n = values.size
    if n == 0:
        return np.nan
    ordered = np.sort(values)
    position = q * (n - 1)
    lo = int(position)
    fraction = position - lo
    if fraction == 0.0:
        return ordered[lo]
    return ordered[lo] + fraction * (ordered[lo + 1] - ordered[lo])


@njit(cache=True, nogil=True)
def spacing_median_kernel(xyz, step, radius):
    """Median distance from every ``step``-th point of ``xyz`` (N, 3) to its nearest other point within
    ``radius`` (inf where none; the distance `k_nearest_kernel` with k = 2 finds over a `PointGrid` of
    cells of one ``radius``), for `plen_track.initialisation.mean_spacing_mm`."""
    lo, cell, dims, cell_start, order, sorted_xyz = _grid_kernel(xyz, radius, 1.0, _CELLS_PER_POINT)
    m = (xyz.shape[0] + step - 1) // step
    nearest = np.empty(m)
    best_d2, best_s = np.empty(2), np.empty(2, np.int64)
    for i in range(m):
        p = i * step
        found = _k_nearest(xyz[p, 0], xyz[p, 1], xyz[p, 2], 2, radius ** 2, sorted_xyz, lo, cell, dims, cell_start,
                           best_d2, best_s)
        nearest[i] = math.sqrt(best_d2[1]) if found == 2 else np.inf
    return _quantile(nearest, 0.5)


@njit(cache=True, nogil=True)
def candidates_kernel(query, radius, k, ub2, grid_xyz, grid_index, lo, cell, dims, cell_start, free,
                      rows, cols, cost):
    """For each query point (Q, 3): its ``k`` nearest grid points strictly within sqrt(``ub2``),
    kept where within the query's own ``radius`` (Q,) and ``free`` (per original point index);
    writes (query, point, distance) pairs into ``rows``/``cols``/``cost`` (Q * k,) in query order,
    nearest first, and returns how many."""
    best_d2 = np.empty(k)
    best_s = np.empty(k, np.int64)
    n_out = 0
    # a ball no wider than a cell meets at most 2 x 2 x 2 cells: visit them directly, without rings
    direct = 2.0 * math.sqrt(ub2) * (1.0 + 1e-9) + 2e-12 <= cell
    for i in range(query.shape[0]):
        if direct:
            n_best = _k_nearest_direct(query[i, 0], query[i, 1], query[i, 2], k, ub2, grid_xyz, lo, cell, dims,
                                       cell_start, best_d2, best_s)
        else:
            n_best = _k_nearest(query[i, 0], query[i, 1], query[i, 2], k, ub2, grid_xyz, lo, cell, dims, cell_start,
                                best_d2, best_s)
        for b in range(n_best):
            d = math.sqrt(best_d2[b])
            if d <= radius[i] and free[grid_index[best_s[b]]]:
                rows[n_out] = i
                cols[n_out] = grid_index[best_s[b]]
                cost[n_out] = d
                n_out += 1
    return n_out


@njit(cache=True, nogil=True)
def _cost_order(rows, cols, cost):
    """Indices of the pairs by cost, ties by row then column: ``np.lexsort((cols, rows, cost))``
    (a stable sort by cost, then each run of equal costs put in (row, col) order)."""
    order = np.argsort(cost, kind="mergesort")
    start = 0
    n = order.size
    while start < n:
        end = start + 1
        while end < n and cost[order[end]] == cost[order[start]]:
            end += 1
        for i in range(start + 1, end):          # insertion sort of the (short) run, stable
            item = order[i]
            j = i
            while j > start and (rows[order[j - 1]] > rows[item]
                                 or (rows[order[j - 1]] == rows[item] and cols[order[j - 1]] > cols[item])):
                order[j] = order[j - 1]
                j -= 1
            order[j] = item
        start = end
    return order


@njit(cache=True, nogil=True)
def greedy_kernel(rows, cols, cost, n_rows, n_cols, taken):
    """Walk the candidate pairs cheapest first (ties by row, then column) and accept each whose row
    and column are both still unused: ``taken`` (K,) bool is set per accepted pair; returns how many."""
    used_r = np.zeros(n_rows, np.bool_)
    used_c = np.zeros(n_cols, np.bool_)
    count = 0
    for i in _cost_order(rows, cols, cost):
        r, c = rows[i], cols[i]
        if used_r[r] or used_c[c]:
            continue
        used_r[r] = True
        used_c[c] = True
        taken[i] = True
        count += 1
    return count


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel of this module for the argument types the
    tracker passes, by tracking a few small seeded frames (a node can call this before its first
    frame so that the first frame is not the slow one)."""
    from plen_track.tracker import Tracker  # the tracker imports this module

    rng = np.random.default_rng(0)
    start = rng.uniform(-10.0, 10.0, (60, 3))
    tracker = Tracker()
    for frame in range(8):       # tracked particles and, each frame, new ones (open ends: the field, the vote)
        moved = start + frame * np.array([0.5, 0.2, 0.0]) + rng.normal(size=(60, 3)) * 0.01
        tracker.next_frame(np.r_[moved, rng.uniform(-10.0, 10.0, (20, 3))], frame, frame)
    # the live tracker reaches these two only inside plen_track.step_kernels, whose cached code holds them:
    # TrackStore's own compiled fit and kinematics (post-processing, tests) are warmed here
    store = tracker._store
    rows = np.arange(store.n, dtype=np.int64)
    for order in (1, 2):
        store.fit(rows, 7, order)
    store.kinematics(7, np.zeros(store.n))
