"""Whole steps of `plen_track.tracker.Tracker.next_frame` as compiled (numba) kernels: one call per
step in place of dozens of small numpy calls (at 1000 particles a frame those calls, not the
arithmetic, were half of the tracker's time).

Each kernel sits beside the readable reference of its step, which ``Tracker(compiled=False)`` runs
(tests/test_tracker_kernels.py compares the two, link for link and number for number):

- `join_kernel`: two-frame links, each extending its open end's track or starting one
  (``Tracker._join``, its reference with ``compiled=False``); its bookkeeping per link (``_link_one``:
  the link recorded as `LinkBuffer.add` does, the track continued as
  `plen_track.track_store.TrackStore.append` does, the particle owned) is `predict_kernel`'s too;
- `field_round_kernel`: one round of step 2's field links (``Tracker._initialise``): the local
  field at the open ends, their candidates around it, the one-to-one choice and `join_kernel`;
- `vote_round_kernel`: the first round's neighbourhood vote (``Tracker._initialise``), with
  `join_kernel`;
- `predict_kernel`: step 1, the polynomial prediction of the established and the tentative
  tracks, their candidates, the one-to-one choice and the next frame's prediction radii
  (``Tracker._predict_reference``);
- `result_kernel`: step 4's states and kinematics (``Tracker._states_reference``);
- `step_quantile_kernel`: the 95th percentile of the frame's link lengths
  (``Tracker._displacement_to_spacing``, its reference with ``compiled=False``).

Lengths mm, time in frames, like their callers.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from plen_track.frame_result import FrameLinks, TrackState, empty_links
from plen_track.kernels import (
    _CELLS_PER_POINT,
    _grid_kernel,
    _quantile,
    affine_field_kernel,
    candidates_kernel,
    confirmations_kernel,
    greedy_kernel,
    k_nearest_kernel,
    kinematics_kernel,
    polynomial_fit_kernel,
)

_PREDICTED = int(TrackState.PREDICTED)
_TENTATIVE = int(TrackState.TENTATIVE)
_COASTING = int(TrackState.COASTING)
_ENDED = int(TrackState.ENDED)


class LinkBuffer:
    """Links into one frame as they are made, in preallocated columns: a particle of the frame gets
    at most one link, so ``capacity`` (the frame's particles) bounds them.

    Parameters
    ----------
    capacity : int
        Most links (the number of particles of the frame).
    """

    def __init__(self, capacity: int):
        self.rows = np.empty(capacity, np.int64)            # track row
        self.from_frame = np.empty(capacity, np.int64)
        self.from_particle = np.empty(capacity, np.int64)
        self.to = np.empty(capacity, np.int64)              # particle of this frame
        self.method = np.empty(capacity, np.int8)           # LinkMethod
        self.count = np.zeros(1, np.int64)                  # links so far (an array: kernels update it)

    def add(self, rows, from_frame, from_particle, to, method) -> None:
        """Links of track ``rows`` (K,) from (``from_frame``, ``from_particle``) to particles ``to`` of this
        frame; ``from_frame`` and ``method`` may be one value for all. The reference of ``_link_one``'s
        recording."""
        start = int(self.count[0])
        end = start + len(rows)
        if end > len(self.rows):
            raise ValueError(f"LinkBuffer: {end} links into a frame of {len(self.rows)} particles")
        self.rows[start:end] = rows
        self.from_frame[start:end] = from_frame
        self.from_particle[start:end] = from_particle
        self.to[start:end] = to
        self.method[start:end] = method
        self.count[0] = end

    def columns(self) -> tuple:
        """The kernels' view: (rows, from_frame, from_particle, to, method, count)."""
        return self.rows, self.from_frame, self.from_particle, self.to, self.method, self.count

    def arrays(self) -> tuple[np.ndarray, ...]:
        """(rows, from_frame, from_particle, to, method) of every link so far (views)."""
        n = int(self.count[0])
        return self.rows[:n], self.from_frame[:n], self.from_particle[:n], self.to[:n], self.method[:n]

    def frame_links(self, ids: np.ndarray) -> FrameLinks:
        """The links as a FrameLinks, tracks named by their ``ids`` (per row)."""
        n = int(self.count[0])
        if n == 0:
            return empty_links()
        rows, from_frame, from_particle, to, method = self.arrays()
        return FrameLinks(ids[rows], from_frame.copy(), from_particle.copy(), to.copy(), method.copy())


@njit(cache=True, nogil=True, inline="always")
def _link_one(hist_xyz, hist_frame, n_measured, last_frame, last_particle, row, particle, xyz, frame, method, owner,
              link_rows, link_from_frame, link_from_particle, link_to, link_method, link_count):
    """Record the link of track ``row`` (from its last measured point) to ``particle`` of ``frame``,
    append the particle's position ``xyz[particle]`` to the track and make the track its owner."""
    n = link_count[0]
    if n >= link_rows.size:
        raise ValueError("more links than particles in the frame")
    link_rows[n] = row
    link_from_frame[n] = last_frame[row]
    link_from_particle[n] = last_particle[row]
    link_to[n] = particle
    link_method[n] = method
    link_count[0] = n + 1
    slot = n_measured[row] % hist_xyz.shape[1]
    for d in range(3):
        hist_xyz[row, slot, d] = xyz[particle, d]
    hist_frame[row, slot] = frame
    n_measured[row] += 1
    last_frame[row] = frame
    last_particle[row] = particle
    owner[particle] = row


@njit(cache=True, nogil=True)
def join_kernel(prev_owner, prev_particles, particles, method, prev_xyz, prev_frame, prev_stamp, ids, hist_xyz,
                hist_frame, n_measured, last_frame, last_particle, first_stamp, n_rows, next_id, xyz, frame, owner,
                link_rows, link_from_frame, link_from_particle, link_to, link_method, link_count):
    """``Tracker._join``: two-frame links from ``prev_particles`` (K,) of ``prev_frame`` (positions
    ``prev_xyz``, their track rows ``prev_owner``, -1: none) to ``particles`` (K,) of ``frame``. Where the
    previous particle has a track, it is continued (``_link_one``; with one ``method`` per link
    (K,) int8, the links of each method in turn, smallest first); then each other pair starts a track:
    row ``n_rows`` on (the arrays must have room for K more), id ``next_id`` on, first stamp
    ``prev_stamp``, its first point the previous particle, then the link. Returns the tracks started."""
    k = prev_particles.size
    per_link = method.size > 1
    lo = hi = method[0]
    if per_link:
        for i in range(k):
            lo, hi = min(lo, method[i]), max(hi, method[i])
    for m in range(lo, hi + 1):
        for i in range(k):
            row = prev_owner[prev_particles[i]]
            if row < 0 or (per_link and method[i] != m):
                continue
            _link_one(hist_xyz, hist_frame, n_measured, last_frame, last_particle, row, particles[i], xyz, frame,
                      m, owner, link_rows, link_from_frame, link_from_particle, link_to, link_method, link_count)
    started = 0
    for i in range(k):
        p = prev_particles[i]
        if prev_owner[p] >= 0:
            continue
        row = n_rows + started
        ids[row] = next_id + started
        first_stamp[row] = prev_stamp
        for d in range(3):
            hist_xyz[row, 0, d] = prev_xyz[p, d]
        hist_frame[row, 0] = prev_frame
        n_measured[row] = 1
        last_frame[row] = prev_frame
        last_particle[row] = p
        prev_owner[p] = row
        started += 1
        _link_one(hist_xyz, hist_frame, n_measured, last_frame, last_particle, row, particles[i], xyz, frame,
                  method[i] if per_link else method[0], owner, link_rows, link_from_frame, link_from_particle, link_to,
                  link_method, link_count)
    return started


@njit(cache=True, nogil=True)
def field_round_kernel(prev_xyz, open_prev, ask, xyz, frame, neighbours, min_neighbours, field_radius_mm, z_weight,
                       min_search_mm, max_search_mm, k, grid_xyz, grid_index, lo, cell, dims, cell_start, prev_owner,
                       prev_stamp, ids, hist_xyz, hist_frame, n_measured, last_frame, last_particle, first_stamp,
                       n_rows, next_id, owner, link_rows, link_from_frame, link_from_particle, link_to, link_method,
                       link_count, method, supported, near, linked):
    """One round of field links of ``Tracker._initialise`` (its reference with ``compiled=False``):
    `plen_track.initialisation.field_estimate` at the open ends ``open_prev[ask]`` (rows of
    ``prev_xyz``, frame ``frame - 1``) from the links made into ``frame`` so far from the frame
    before (the link columns), `plen_track.initialisation.predicted_links` of the supported ends
    around their estimate to the free particles (``owner`` < 0) of ``xyz`` (the ``k`` nearest in the
    z-weighted `PointGrid` ``grid_xyz`` .. ``cell_start``), and `join_kernel` of the chosen pairs
    with ``method``. Writes ``supported`` and ``near`` (per ``ask``) and sets ``linked`` (per
    ``open_prev``); returns the tracks started (the store needs room for ``ask.size`` more)."""
    q = ask.size
    n_links = link_count[0]
    n_sources = 0
    for i in range(n_links):
        if link_from_frame[i] == frame - 1:
            n_sources += 1
    if q == 0 or n_sources < min_neighbours:
        return 0
    source = np.empty((n_sources, 3))
    displacement = np.empty((n_sources, 3))
    s = 0
    for i in range(n_links):
        if link_from_frame[i] == frame - 1:
            a, b = link_from_particle[i], link_to[i]
            for d in range(3):
                source[s, d] = prev_xyz[a, d]
                displacement[s, d] = xyz[b, d] - prev_xyz[a, d]
            s += 1
    query = np.empty((q, 3))
    for i in range(q):
        for d in range(3):
            query[i, d] = prev_xyz[open_prev[ask[i]], d]
    kn = min(neighbours, n_sources)
    s_lo, s_cell, s_dims, s_start, s_order, s_sorted = _grid_kernel(source, field_radius_mm, 0.7, _CELLS_PER_POINT)
    dist, idx = np.empty((q, kn)), np.empty((q, kn), np.int64)
    k_nearest_kernel(query, kn, field_radius_mm ** 2, s_sorted, s_order, s_lo, s_cell, s_dims, s_start, dist, idx)
    estimate, radius = np.zeros((q, 3)), np.zeros(q)
    affine_field_kernel(query, source, displacement, dist, idx, min_neighbours, field_radius_mm, z_weight,
                        min_search_mm, max_search_mm, estimate, radius, supported, near)
    m = 0
    for i in range(q):
        if supported[i]:
            m += 1
    n_points = xyz.shape[0]
    if m == 0 or n_points == 0:
        return 0
    sup = np.empty(m, np.int64)
    predicted = np.empty((m, 3))
    sup_radius = np.empty(m)
    j = 0
    for i in range(q):
        if supported[i]:
            sup[j] = i
            for d in range(3):
                predicted[j, d] = query[i, d] + estimate[i, d]
            predicted[j, 2] *= z_weight
            sup_radius[j] = radius[i]
            j += 1
    bound = sup_radius.max()
    kk = min(k, n_points)
    free = np.empty(n_points, np.bool_)
    for p in range(n_points):
        free[p] = owner[p] < 0
    rows, cols, cost = np.empty(m * kk, np.int64), np.empty(m * kk, np.int64), np.empty(m * kk)
    n_cand = candidates_kernel(predicted, sup_radius, kk, bound * bound, grid_xyz, grid_index, lo, cell, dims,
                               cell_start, free, rows, cols, cost)
    if n_cand == 0:
        return 0
    taken = np.zeros(n_cand, np.bool_)
    n_taken = greedy_kernel(rows[:n_cand], cols[:n_cand], cost[:n_cand], rows[:n_cand].max() + 1,
                            cols[:n_cand].max() + 1, taken)
    ends, particles = np.empty(n_taken, np.int64), np.empty(n_taken, np.int64)
    j = 0
    for c in range(n_cand):
        if taken[c]:
            e = ask[sup[rows[c]]]
            ends[j] = open_prev[e]
            particles[j] = cols[c]
            linked[e] = True
            j += 1
    return join_kernel(prev_owner, ends, particles, method, prev_xyz, frame - 1, prev_stamp, ids, hist_xyz,
                       hist_frame, n_measured, last_frame, last_particle, first_stamp, n_rows, next_id, xyz, frame,
                       owner, link_rows, link_from_frame, link_from_particle, link_to, link_method, link_count)


@njit(cache=True, nogil=True)
def vote_round_kernel(prev_xyz, open_prev, cold, xyz, search_mm, search_z_weight, neighbour_mm, trust_mm, z_weight,
                      max_candidates, max_neighbours, min_matches, prev_grid_xyz, prev_grid_index, prev_lo, prev_cell,
                      prev_dims, prev_start, grid_xyz, lo, cell, dims, cell_start, prev_owner, prev_stamp, ids,
                      hist_xyz, hist_frame, n_measured, last_frame, last_particle, first_stamp, n_rows, next_id, frame,
                      owner, link_rows, link_from_frame, link_from_particle, link_to, link_method, link_count, method,
                      linked):
    """The neighbourhood vote of ``Tracker._initialise``'s first round (its reference with
    ``compiled=False``): `plen_track.initialisation.neighbourhood_vote` from the open ends
    ``open_prev[cold]`` (rows of ``prev_xyz``; their neighbours from the plain `PointGrid` of the
    previous frame ``prev_grid_xyz`` .. ``prev_start``) to the free particles (``owner`` < 0) of
    ``xyz`` (confirmations in its z-weighted trust-radius grid ``grid_xyz`` .. ``cell_start``), and
    `join_kernel` of the chosen pairs with ``method``. Sets ``linked`` (per ``open_prev``); returns
    the tracks started (the store needs room for ``cold.size`` more)."""
    a_n = cold.size
    n_free = 0
    for p in range(owner.size):
        if owner[p] < 0:
            n_free += 1
    if a_n == 0 or n_free == 0:
        return 0
    free = np.empty(n_free, np.int64)
    free_xyz, free_w = np.empty((n_free, 3)), np.empty((n_free, 3))
    j = 0
    for p in range(owner.size):
        if owner[p] < 0:
            free[j] = p
            for d in range(3):
                free_xyz[j, d] = xyz[p, d]
                free_w[j, d] = xyz[p, d]
            free_w[j, 2] *= search_z_weight
            j += 1
    open_index = np.empty(a_n, np.int64)
    open_xyz, open_w = np.empty((a_n, 3)), np.empty((a_n, 3))
    for i in range(a_n):
        open_index[i] = open_prev[cold[i]]
        for d in range(3):
            open_xyz[i, d] = prev_xyz[open_index[i], d]
            open_w[i, d] = prev_xyz[open_index[i], d]
        open_w[i, 2] *= search_z_weight
    # the candidates: the nearest free particles within the search radius
    kc = min(max_candidates, n_free)
    f_lo, f_cell, f_dims, f_start, f_order, f_sorted = _grid_kernel(free_w, search_mm, 0.7, _CELLS_PER_POINT)
    cd, cj_all = np.empty((a_n, kc)), np.empty((a_n, kc), np.int64)
    k_nearest_kernel(open_w, kc, search_mm ** 2, f_sorted, f_order, f_lo, f_cell, f_dims, f_start, cd, cj_all)
    n_cand = 0
    for i in range(a_n):
        for c in range(kc):
            if np.isfinite(cd[i, c]):
                n_cand += 1
    if n_cand == 0:
        return 0
    ci, cj = np.empty(n_cand, np.int64), np.empty(n_cand, np.int64)
    c = 0
    for i in range(a_n):
        for m in range(kc):
            if np.isfinite(cd[i, m]):
                ci[c], cj[c] = i, cj_all[i, m]
                c += 1
    # each end's neighbours in the previous frame (itself excluded), carried by each candidate's displacement
    kn = min(max_neighbours + 1, prev_xyz.shape[0])
    nd, nk = np.empty((a_n, kn)), np.empty((a_n, kn), np.int64)
    k_nearest_kernel(open_xyz, kn, neighbour_mm ** 2, prev_grid_xyz, prev_grid_index, prev_lo, prev_cell, prev_dims,
                     prev_start, nd, nk)
    usable = np.empty((a_n, kn), np.bool_)
    for i in range(a_n):
        for m in range(kn):
            usable[i, m] = np.isfinite(nd[i, m]) and nk[i, m] != open_index[i]
            if not usable[i, m]:
                nk[i, m] = 0
    hits, residual = np.zeros(n_cand, np.int64), np.zeros(n_cand)
    confirmations_kernel(open_xyz, free_xyz, prev_xyz, ci, cj, nk, usable, z_weight, grid_xyz, lo, cell, dims,
                         cell_start, trust_mm ** 2, min_matches, hits, residual)
    # most confirmations first; among equals the shorter displacement, then the smaller residual
    n_conf = 0
    for c in range(n_cand):
        if hits[c] >= min_matches:
            n_conf += 1
    if n_conf == 0:
        return 0
    rows, cols, cost = np.empty(n_conf, np.int64), np.empty(n_conf, np.int64), np.empty(n_conf)
    m = 0
    for c in range(n_cand):
        if hits[c] >= min_matches:
            dx = free_xyz[cj[c], 0] - open_xyz[ci[c], 0]
            dy = free_xyz[cj[c], 1] - open_xyz[ci[c], 1]
            dz = (free_xyz[cj[c], 2] - open_xyz[ci[c], 2]) * search_z_weight
            length = math.sqrt(dx * dx + dy * dy + dz * dz)
            rows[m], cols[m] = ci[c], cj[c]
            cost[m] = float(-hits[c]) + length / (4.0 * search_mm) + residual[c] / (4.0 * trust_mm)
            m += 1
    taken = np.zeros(n_conf, np.bool_)
    n_taken = greedy_kernel(rows, cols, cost, rows.max() + 1, cols.max() + 1, taken)
    ends, particles = np.empty(n_taken, np.int64), np.empty(n_taken, np.int64)
    j = 0
    for m in range(n_conf):
        if taken[m]:
            ends[j] = open_index[rows[m]]
            particles[j] = free[cols[m]]
            linked[cold[rows[m]]] = True
            j += 1
    return join_kernel(prev_owner, ends, particles, method, prev_xyz, frame - 1, prev_stamp, ids, hist_xyz,
                       hist_frame, n_measured, last_frame, last_particle, first_stamp, n_rows, next_id, xyz, frame,
                       owner, link_rows, link_from_frame, link_from_particle, link_to, link_method, link_count)


@njit(cache=True, nogil=True)
def step_quantile_kernel(link_from_frame, link_from_particle, link_to, link_count, from_frame, xyz, prev_xyz, q,
                         min_links):
    """The ``q`` quantile (numpy's linear interpolation) of the lengths (mm, plain 3-D) of the links
    so far from frame ``from_frame`` (particles of ``prev_xyz``) to this frame (``xyz``); NaN with
    fewer than ``min_links`` such links (``Tracker._displacement_to_spacing``'s numerator)."""
    n = link_count[0]
    step = np.empty(n)
    m = 0
    for i in range(n):
        if link_from_frame[i] != from_frame:
            continue
        a, b = link_from_particle[i], link_to[i]
        dx = xyz[b, 0] - prev_xyz[a, 0]
        dy = xyz[b, 1] - prev_xyz[a, 1]
        dz = xyz[b, 2] - prev_xyz[a, 2]
        step[m] = math.sqrt(dx * dx + dy * dy + dz * dz)
        m += 1
    if m < min_links:
        return np.nan
    return _quantile(step[:m], q)


@njit(cache=True, nogil=True)
def predict_kernel(hist_xyz, hist_frame, n_measured, last_frame, last_particle, n_rows, frame, max_prediction_frames,
                   min_frames, fit_order, prediction_points, predict_tentative, trust_mm, z_weight, residual_factor,
                   max_radius_mm, min_residuals, radius_groups, xyz, k, grid_xyz, grid_index, lo, cell, dims,
                   cell_start, owner, link_rows, link_from_frame, link_from_particle, link_to, link_method,
                   link_count, method):
    """Step 1 of the tracker (eq. 30-31) over track rows ``0 .. n_rows - 1`` of the `TrackStore`
    arrays into ``frame`` (positions ``xyz`` (N, 3), their z-weighted `PointGrid` ``grid_xyz`` ..
    ``cell_start``): the established tracks (>= ``min_frames`` points) by their polynomial, then
    (``predict_tentative``) the tentative ones (>= 2 points) by their line, or their parabola where
    three points bend by more than half of ``trust_mm``; per group the ``k`` nearest free particles
    within the group's radius (the smallest of ``radius_groups`` up to it), chosen one-to-one
    closest first, linked with ``method`` (``_link_one``'s bookkeeping); a group with at least
    ``min_residuals`` links sets its entry of ``radius_groups`` (2,) for the next frame:
    ``residual_factor`` times the median z-weighted residual, within [``trust_mm``,
    ``max_radius_mm``]. Returns the number of links made."""
    n_points = xyz.shape[0]
    made = 0
    if n_rows == 0 or n_points == 0:
        return made
    kk = min(k, n_points)
    rows = np.empty(n_rows, np.int64)
    free = np.empty(n_points, np.bool_)
    for group in range(2 if predict_tentative else 1):
        m = 0
        for r in range(n_rows):
            if frame - last_frame[r] > max_prediction_frames:
                continue
            established = n_measured[r] >= min_frames
            if (group == 0 and established) or (group == 1 and not established and n_measured[r] >= 2):
                rows[m] = r
                m += 1
        if m == 0:
            continue
        order = fit_order if group == 0 else 1
        fit = np.empty((m, order + 1, 3))
        polynomial_fit_kernel(hist_xyz, hist_frame, n_measured, rows[:m], frame, order, prediction_points, fit)
        predicted = np.empty((m, 3))
        for i in range(m):
            for d in range(3):
                predicted[i, d] = fit[i, 0, d]
        if group == 1:
            n_three = 0
            three = np.empty(m, np.int64)
            for i in range(m):
                if n_measured[rows[i]] >= 3:
                    three[n_three] = i
                    n_three += 1
            if n_three:
                curve = np.empty((n_three, 3, 3))
                polynomial_fit_kernel(hist_xyz, hist_frame, n_measured, rows[three[:n_three]], frame, 2,
                                      prediction_points, curve)
                limit = (0.5 * trust_mm) ** 2
                for j in range(n_three):
                    bx, by, bz = 2.0 * curve[j, 2, 0], 2.0 * curve[j, 2, 1], 2.0 * curve[j, 2, 2] * z_weight
                    if bx * bx + by * by + bz * bz > limit:
                        for d in range(3):
                            predicted[three[j], d] = curve[j, 0, d]
        radius = radius_groups[0]
        for g in range(1, group + 1):
            radius = min(radius, radius_groups[g])
        query = predicted.copy()
        for i in range(m):
            query[i, 2] *= z_weight
        for p in range(n_points):
            free[p] = owner[p] < 0
        cand_rows, cand_cols, cost = np.empty(m * kk, np.int64), np.empty(m * kk, np.int64), np.empty(m * kk)
        n_cand = candidates_kernel(query, np.full(m, radius), kk, radius * radius, grid_xyz, grid_index, lo, cell,
                                   dims, cell_start, free, cand_rows, cand_cols, cost)
        if n_cand == 0:
            continue
        taken = np.zeros(n_cand, np.bool_)
        greedy_kernel(cand_rows[:n_cand], cand_cols[:n_cand], cost[:n_cand], cand_rows[:n_cand].max() + 1,
                      cand_cols[:n_cand].max() + 1, taken)
        residual = np.empty(n_cand)
        n_links = 0
        for c in range(n_cand):
            if not taken[c]:
                continue
            a, b = cand_rows[c], cand_cols[c]
            _link_one(hist_xyz, hist_frame, n_measured, last_frame, last_particle, rows[a], b, xyz, frame, method,
                      owner, link_rows, link_from_frame, link_from_particle, link_to, link_method, link_count)
            dx = xyz[b, 0] - predicted[a, 0]
            dy = xyz[b, 1] - predicted[a, 1]
            dz = (xyz[b, 2] - predicted[a, 2]) * z_weight
            residual[n_links] = math.sqrt(dx * dx + dy * dy + dz * dz)
            n_links += 1
        made += n_links
        if n_links >= min_residuals:
            # the next frame's radius: a multiple of this one's typical residual, within [r_q, r_p]
            typical = _quantile(residual[:n_links], 0.5)
            radius_groups[group] = min(max(residual_factor * typical, trust_mm), max_radius_mm)
    return made


@njit(cache=True, nogil=True)
def result_kernel(hist_xyz, hist_frame, n_measured, last_frame, ids, n_rows, frame, min_frames, max_prediction_frames,
                  owner, state, position, velocity, acceleration, particle_track_id):
    """Step 4 over track rows ``0 .. n_rows - 1``: ``state`` (n,) (TrackState), position, velocity and
    acceleration (each (n, 3), zeros in), the latest measured position where the track was
    measured in ``frame`` or ended, the kinematics at its last measured frame where it ended; and
    ``particle_track_id`` (N,) from ``owner`` (N,) (-1: none)."""
    history = hist_xyz.shape[1]
    t_eval = np.zeros(n_rows)
    for r in range(n_rows):
        long_enough = n_measured[r] >= min_frames
        matched = last_frame[r] == frame
        s = _PREDICTED if long_enough else _TENTATIVE
        if not matched:
            s = _COASTING if long_enough and frame - last_frame[r] < max_prediction_frames else _ENDED
        state[r] = s
        if s == _ENDED:
            t_eval[r] = float(last_frame[r] - frame)
    kinematics_kernel(hist_xyz, hist_frame, n_measured, n_rows, frame, t_eval, position, velocity, acceleration)
    for r in range(n_rows):
        if last_frame[r] == frame or state[r] == _ENDED:
            slot = (n_measured[r] - 1) % history
            for d in range(3):
                position[r, d] = hist_xyz[r, slot, d]
    for p in range(owner.size):
        particle_track_id[p] = ids[owner[p]] if owner[p] >= 0 else -1


def warm_up() -> None:
    """Compile (or load from numba's cache) this module's kernels: the tracker's warm-up run
    (`plen_track.kernels.warm_up`) goes through every one of them."""
    from plen_track.kernels import warm_up as track_a_few_frames

    track_a_few_frames()
