"""Epipolar grouping, the ETC triangle criterion and the relative-residual filter (thesis 3.3.4-3.3.6).

For a virtual point p at virtual depth v, its image in the lens centred at c is
``x = c + (p - c) / v``, so for two lenses i, j the disparity of its images is
``x_j - x_i = (1 - 1/v) (E_j - E_i)``: parallel to the baseline (the epipolar constraint, L_e
of eq. 17 measures the deviation) with an along-baseline length fixed by v (used here for the
valid depth range and for the consistency of the three edges of a triangle).

Images are sorted by lens once; a compiled loop (`epipolar_kernel`, below) visits, for every
image and each forward direction, the images of the same-type neighbour lens and keeps the
best candidate per (image, direction). Links are kept only when mutual
(each image is the other's best in that lens), which makes the ETC triangles of the lattice
enumerable from a single vertex: triangle (L, L+n_k, L+n_{k+1}) for k in {0, 1} visits every
lens triangle exactly once.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from plen_locate.etc._shared_kernels import union_find_root, union_min
from plen_locate.etc.lenses import N_DIRECTIONS, LensGraph, LensRuns, lens_runs


@dataclass(frozen=True)
class EpipolarLinks:
    """The best mutual epipolar partner of every particle image in each of the six directions.

    Attributes
    ----------
    partner : (K, 6) int64
        Image index of the partner in the neighbour lens of direction k, -1 where none.
    distance_px : (K, 6) float64
        L_e of eq. (17) of that link (NaN where none).
    disparity_px : (K, 6) float64
        Along-baseline disparity of that link, ``(x_q - x_p) . e_k`` with e_k the unit baseline.
    """

    partner: np.ndarray
    distance_px: np.ndarray
    disparity_px: np.ndarray


def epipolar_links(xy_px: np.ndarray, lens: np.ndarray, graph: LensGraph, tolerance_px: float,
                   virtual_depth_min: float, virtual_depth_max: float,
                   runs: LensRuns | None = None, *, compiled: bool = True) -> EpipolarLinks:
    """Link each particle image to its best mutual partner in each same-type neighbour lens.

    Parameters
    ----------
    xy_px : (K, 2) float64 [x, y]
        Particle-image centroids.
    lens : (K,) int64
        Lens table index of each image (all valid, >= 0).
    graph : LensGraph
    tolerance_px : float
        Largest L_e (eq. 17) of a link.
    virtual_depth_min, virtual_depth_max : float
        The implied virtual depth ``1 / (1 - s)``, ``s = disparity / baseline``, must lie in this
        range (widened by the tolerance).
    runs : LensRuns, optional
        ``LensRuns.of(lens, graph.n_lenses)`` when the caller has it already.
    compiled : bool
        False: every candidate pair listed in Python and the mutual minima taken from those
        lists, the reference the tests compare `epipolar_kernel` with.

    Notes
    -----
    With offsets ``o = x - c`` from the lens centres and the unit baseline e_k of direction k,
    L_e of a pair is ``|t_q - t_p|`` with ``t = o x e_k`` (the offsets' component across the
    baseline) and the along-baseline disparity is ``|E_k| + (o_q - o_p) . e_k``. Images are
    grouped by lens once (a counting sort); the candidates of each image are all images of
    the neighbour lens (a few at most), visited in a compiled loop. Only the three forward
    directions are searched, each pair serving both of its ends.
    """
    k_images = xy_px.shape[0]
    partner = np.full((k_images, N_DIRECTIONS), -1, dtype=np.int64)
    distance = np.full((k_images, N_DIRECTIONS), np.nan)
    disparity = np.full((k_images, N_DIRECTIONS), np.nan)
    if k_images == 0:
        return EpipolarLinks(partner, distance, disparity)
    lens = np.ascontiguousarray(lens, dtype=np.int64)
    if lens.shape != (k_images,) or lens.min() < 0 or lens.max() >= graph.n_lenses:
        raise ValueError(f"epipolar_links: need one lens index in [0, {graph.n_lenses}) per image")
    if not compiled:
        _links_reference(np.asarray(xy_px, dtype=np.float64), lens, graph, float(tolerance_px),
                         float(virtual_depth_min), float(virtual_depth_max), partner, distance, disparity)
        return EpipolarLinks(partner, distance, disparity)
    runs = runs or lens_runs(lens, graph.n_lenses)
    vectors = np.asarray(graph.direction_vectors_px, dtype=np.float64)
    epipolar_kernel(np.ascontiguousarray(xy_px, dtype=np.float64), lens, graph.centres_x, graph.centres_y,
                    runs.order, runs.start, runs.count,
                    np.ascontiguousarray(graph.neighbours),
                    np.ascontiguousarray(vectors[:3, 0]), np.ascontiguousarray(vectors[:3, 1]), float(tolerance_px),
                    float(virtual_depth_min), float(virtual_depth_max), partner, distance, disparity)
    return EpipolarLinks(partner, distance, disparity)

def _links_reference(xy, lens, graph, tolerance, depth_min, depth_max, partner, distance, disparity):
    """`epipolar_links` pair by pair: all candidates of each forward direction, mutual minima of L_e."""
    k_images = lens.size
    offset = xy - graph.centres_px[lens]
    by_lens = {int(lens_l): np.flatnonzero(lens == lens_l) for lens_l in np.unique(lens)}
    for k in range(3):
        vector = graph.direction_vectors_px[k]
        length = float(np.hypot(*vector))
        e = vector / length
        t = offset[:, 0] * e[1] - offset[:, 1] * e[0]
        a = offset[:, 0] * e[0] + offset[:, 1] * e[1]
        low = (1 - 1 / depth_min) * length - tolerance
        high = (1 - 1 / depth_max) * length + tolerance
        pairs = [(i, q) for i in range(k_images) for q in by_lens.get(int(graph.neighbours[lens[i], k]), ())
                 if graph.neighbours[lens[i], k] >= 0]
        le = np.array([abs(t[q] - t[i]) for i, q in pairs])
        along = np.array([length + a[q] - a[i] for i, q in pairs])
        ok = (le <= tolerance) & (along >= low) & (along <= high)
        best_i, best_q = np.full(k_images, np.inf), np.full(k_images, np.inf)
        for (i, q), value in zip(pairs, np.where(ok, le, np.inf)):
            best_i[i] = min(best_i[i], value)
            best_q[q] = min(best_q[q], value)
        for (i, q), d, s, good in zip(pairs, le, along, ok):
            if good and d == best_i[i] and d == best_q[q]:
                partner[i, k], partner[q, k + 3] = q, i
                distance[i, k] = distance[q, k + 3] = d
                disparity[i, k] = disparity[q, k + 3] = s



@dataclass(frozen=True)
class EtcGroups:
    """Particle images grouped by the ETC criterion, one group per (particle, lens type).

    Attributes
    ----------
    image : (M,) int64
        Index of each member image in the input arrays (images in no triangle are absent).
    group : (M,) int64
        Group label 0..n_groups-1 of each member.
    mean_distance_px : (M,) float64
        Mean L_e over the member's links that lie in accepted triangles (eq. 18's L_e,i).
    n_groups : int
    n_triangles : int
    """

    image: np.ndarray
    group: np.ndarray
    mean_distance_px: np.ndarray
    n_groups: int
    n_triangles: int


def etc_groups(links: EpipolarLinks, disparity_tolerance_px: float, error_filter_epsilon: float,
               error_filter_floor_px: float, min_views: int) -> EtcGroups:
    """Find the ETC triangles, join triangles sharing an image, apply eq. (18).

    Parameters
    ----------
    links : EpipolarLinks
    disparity_tolerance_px : float
        Largest spread (max - min) of the along-baseline disparities of a triangle's three
        edges (0: not checked).
    error_filter_epsilon : float
        Drop members whose mean L_e exceeds epsilon times the group mean (0: off).
    error_filter_floor_px : float
        Members with mean L_e below this are kept regardless of eq. (18).
    min_views : int
        Groups with fewer members after the filter are dropped.
    """
    partner = np.ascontiguousarray(links.partner, dtype=np.int64)
    k_images = partner.shape[0]
    if partner.size and (partner.ndim != 2 or partner.shape[1] != N_DIRECTIONS or partner.min() < -1
                         or partner.max() >= k_images):
        raise ValueError(f"etc_groups: partner must be (K, {N_DIRECTIONS}) image indices in [-1, K)")
    root = np.empty(k_images, np.int64)
    le_sum = np.empty(k_images)
    degree = np.empty(k_images, np.int64)
    n_triangles = etc_triangles_kernel(partner, np.ascontiguousarray(links.distance_px, dtype=np.float64),
                                       np.ascontiguousarray(links.disparity_px, dtype=np.float64),
                                       float(disparity_tolerance_px), root, le_sum, degree)
    if n_triangles == 0:
        return EtcGroups(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), 0, n_triangles)
    member, group, mean_le = np.empty(k_images, np.int64), np.empty(k_images, np.int64), np.empty(k_images)
    n, n_groups = group_members_kernel(root, le_sum, degree, float(error_filter_epsilon), float(error_filter_floor_px),
                                       int(min_views), member, group, mean_le)
    return EtcGroups(member[:n], group[:n], mean_le[:n], int(n_groups), n_triangles)


# ---- compiled kernels of this step ---------------------------------------------------------------
@njit(cache=True, nogil=True)
def epipolar_kernel(xy, lens, centres_x, centres_y, order, start, count, neighbours, direction_x, direction_y,
                    tolerance_px, depth_min, depth_max, partner, distance, disparity):
    """Best mutual epipolar partners in the three forward directions (see `epipolar_links`).

    ``xy``: the images' centroids ((K, 2) [x, y]), ``lens`` their lens, ``centres_*`` the lens centres;
    ``order``: image indices sorted by lens (stable); ``start``/``count``: each lens's run in
    it. Writes ``partner``, ``distance`` and ``disparity`` ((K, 6), pre-filled with -1 / NaN).
    The images' offsets from their lens centre are gathered into lens order once. In
    direction k a lens's images meet only those of its neighbour lens n_k, and those meet no
    others in the opposite direction, so each (lens, neighbour) block is finished on its
    own, in a few registers' worth of scratch: the offsets across and along the baseline are
    computed once per image and direction (not once per block it is in), a branch-free pass over its candidate pairs
    keeps each image's smallest L_e (most candidates fail the tolerance at random, which a
    branch mispredicts), a second links the mutual best. Where one image has several equally
    good mutual partners the last one in lens order wins (a lens's images in input order).
    """
    k_images = lens.size
    n_lenses = start.size
    sorted_x = np.empty(k_images)
    sorted_y = np.empty(k_images)
    for s in range(k_images):
        i = order[s]
        sorted_x[s] = xy[i, 0] - centres_x[lens[i]]
        sorted_y[s] = xy[i, 1] - centres_y[lens[i]]
    largest = 0
    for lens_p in range(n_lenses):
        largest = max(largest, count[lens_p])
    best_p, best_q = np.empty((2, largest))  # one scratch row each, reused per lens pair
    across = np.empty(k_images)  # per direction, in lens order: the offset across the baseline (t), along it (a)
    along_baseline = np.empty(k_images)
    for k in range(3):
        length = math.hypot(direction_x[k], direction_y[k])
        ex = direction_x[k] / length
        ey = direction_y[k] / length
        low = (1.0 - 1.0 / depth_min) * length - tolerance_px
        high = (1.0 - 1.0 / depth_max) * length + tolerance_px
        for s in range(k_images):
            across[s] = sorted_x[s] * ey - sorted_y[s] * ex
            along_baseline[s] = sorted_x[s] * ex + sorted_y[s] * ey
        for lens_p in range(n_lenses):
            nb = neighbours[lens_p, k]
            if count[lens_p] == 0 or nb < 0 or count[nb] == 0:
                continue
            n_p, p_first = count[lens_p], start[lens_p]
            n_q, q_first = count[nb], start[nb]
            # t: the offset across the baseline, a: along it
            t_p = across[p_first:p_first + n_p]
            a_p = along_baseline[p_first:p_first + n_p]
            t_q = across[q_first:q_first + n_q]
            a_q = along_baseline[q_first:q_first + n_q]
            for c in range(n_q):
                best_q[c] = np.inf
            any_link = False
            for ci in range(n_p):
                ti = t_p[ci]
                ai = a_p[ci]
                best = np.inf
                for cq in range(n_q):
                    le = abs(t_q[cq] - ti)
                    along = length + a_q[cq] - ai
                    ok = (le <= tolerance_px) & (along >= low) & (along <= high)
                    value = le if ok else np.inf
                    best = min(best, value)
                    best_q[cq] = min(best_q[cq], value)
                best_p[ci] = best
                any_link |= best < np.inf
            if not any_link:
                continue
            for ci in range(n_p):
                best = best_p[ci]
                if best == np.inf:
                    continue
                ti = t_p[ci]
                ai = a_p[ci]
                for cq in range(n_q):
                    le = abs(t_q[cq] - ti)
                    if le != best or le != best_q[cq]:
                        continue
                    along = length + a_q[cq] - ai
                    if (le <= tolerance_px) & (along >= low) & (along <= high):
                        i = order[p_first + ci]
                        q = order[q_first + cq]
                        partner[i, k] = q
                        partner[q, k + 3] = i
                        distance[i, k] = le
                        distance[q, k + 3] = le
                        disparity[i, k] = along
                        disparity[q, k + 3] = along


@njit(cache=True, nogil=True)
def etc_triangles_kernel(partner, distance, disparity, disparity_tolerance_px, root, le_sum, degree):
    """ETC triangles of mutual links, joined into components (see `grouping.etc_groups`).

    Triangle (p, partner[p, k], partner[p, k + 1]) for k in {0, 1}, closed when
    ``partner[q, k + 2] == r``, with the spread of its three along-baseline disparities at most
    ``disparity_tolerance_px`` (0: not checked). Each link of an accepted triangle counts once
    in ``degree`` and ``le_sum`` (its L_e); ``root`` gets the smallest image index of each
    image's component (images in no triangle are their own root). Returns the triangle count.
    """
    k_images = partner.shape[0]
    used = np.zeros((k_images, 3), np.bool_)
    for i in range(k_images):
        root[i] = i
        le_sum[i] = 0.0
        degree[i] = 0
    n_triangles = 0
    for k in range(2):
        for p in range(k_images):
            q = partner[p, k]
            r = partner[p, k + 1]
            if q < 0 or r < 0 or partner[q, k + 2] != r:
                continue
            if disparity_tolerance_px > 0:
                d0 = disparity[p, k]
                d1 = disparity[p, k + 1]
                d2 = disparity[q, k + 2]
                if max(d0, max(d1, d2)) - min(d0, min(d1, d2)) > disparity_tolerance_px:
                    continue
            n_triangles += 1
            for e in range(3):
                if e == 0:
                    a, b, direction = p, q, k
                elif e == 1:
                    a, b, direction = p, r, k + 1
                else:
                    a, b, direction = q, r, k + 2
                le = distance[a, direction]
                # one entry per undirected link: from its end whose direction is forward
                if direction >= 3:
                    a, b, direction = b, a, direction - 3
                if used[a, direction]:
                    continue
                used[a, direction] = True
                degree[a] += 1
                degree[b] += 1
                le_sum[a] += le
                le_sum[b] += le
                union_min(root, a, b)
    for i in range(k_images):
        root[i] = union_find_root(root, i)
    return n_triangles


@njit(cache=True, nogil=True)
def group_members_kernel(root, le_sum, degree, error_filter_epsilon, error_filter_floor_px, min_views,
                         out_member, out_group, out_mean_le):
    """The members of the ETC groups after eq. (18) and ``min_views`` (see `grouping.etc_groups`).

    Images with ``degree > 0`` are members of the group of their ``root``; with
    ``error_filter_epsilon > 0`` members whose mean L_e (``le_sum / degree``) exceeds epsilon
    times their group's mean, and are above ``error_filter_floor_px``, leave it; groups left
    with fewer than ``min_views`` members go. Survivors are written in image order to the
    ``out_*`` arrays ((K,) capacity), groups labelled 0.. in the order of their roots (what
    relabelling with ``np.unique`` after each step gives). Returns (members, groups).
    """
    k_images = root.size
    size = np.zeros(k_images, np.int64)
    keep = degree > 0
    mean_le = np.zeros(k_images)
    for i in range(k_images):
        if keep[i]:
            mean_le[i] = le_sum[i] / degree[i]
            size[root[i]] += 1
    if error_filter_epsilon > 0:
        total = np.zeros(k_images)
        for i in range(k_images):
            if keep[i]:
                total[root[i]] += mean_le[i]
        for i in range(k_images):
            if keep[i]:
                group_mean = total[root[i]] / size[root[i]]
                relative = mean_le[i] / (group_mean if group_mean > 0 else 1.0)
                keep[i] = (relative <= error_filter_epsilon) | (mean_le[i] <= error_filter_floor_px)
        size[:] = 0
        for i in range(k_images):
            if keep[i]:
                size[root[i]] += 1
    label = np.full(k_images, -1, np.int64)
    n_groups = 0
    for r in range(k_images):
        if size[r] > 0 and size[r] >= min_views:
            label[r] = n_groups
            n_groups += 1
    n = 0
    for i in range(k_images):
        if keep[i] and label[root[i]] >= 0:
            out_member[n] = i
            out_group[n] = label[root[i]]
            out_mean_le[n] = mean_le[i]
            n += 1
    return n, n_groups


def group_members_reference(root, le_sum, degree, epsilon, floor, min_views):
    """`group_members_kernel` as np.unique relabelling after each filter step: (member, group, mean L_e, groups)."""
    member = np.flatnonzero(degree > 0)
    mean_le = le_sum[member] / degree[member]
    group = root[member]
    if epsilon > 0:
        _, group = np.unique(group, return_inverse=True)
        group_mean = np.bincount(group, mean_le) / np.bincount(group)
        relative = mean_le / np.where(group_mean[group] > 0, group_mean[group], 1.0)
        keep = (relative <= epsilon) | (mean_le <= floor)
        member, mean_le, group = member[keep], mean_le[keep], group[keep]
    _, group = np.unique(group, return_inverse=True)
    big = np.bincount(group)[group] >= min_views
    member, mean_le, group = member[big], mean_le[big], group[big]
    uniq, group = np.unique(group, return_inverse=True)
    return member, group, mean_le, uniq.size


def warm_up() -> None:
    """Compile (or load from the cache) this step's kernels for the argument types the locator uses."""
    one_f = np.zeros(1)
    index = np.zeros(1, np.int64)
    epipolar_kernel(np.zeros((1, 2)), index, one_f, one_f, index, index, np.ones(1, np.int64),
                    np.full((1, 6), -1, np.int64), np.ones(3), np.ones(3), 0.5, 2.0, 12.0,
                    np.full((1, 6), -1, np.int64), np.zeros((1, 6)), np.zeros((1, 6)))
    etc_triangles_kernel(np.full((1, 6), -1, np.int64), np.zeros((1, 6)), np.zeros((1, 6)), 1.0,
                         np.zeros(1, np.int64), np.zeros(1), np.zeros(1, np.int64))
    group_members_kernel(index, one_f, np.ones(1, np.int64), 0.0, 0.1, 3, index.copy(), index.copy(), one_f.copy())
