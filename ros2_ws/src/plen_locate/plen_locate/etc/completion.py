"""Guided completion of ETC groups: every micro-image a located point must appear in.

An ETC group fixes a virtual point (p, v) of one lens type. The point's image in every lens c
of that type with ``|p - c| <= v R`` is predicted exactly, ``x = c + (p - c) / v``; particle
images found within a tolerance of those predictions join the group (one per lens, each image
to the nearest prediction), so that a particle is triangulated from all of its detected views,
not only from the ones that passed the triangle test. The number of predicted views also gives
a ghost test: a real particle is detected in most of the lenses that should see it, a chance
alignment of unrelated images in few (`Completion.expected`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from plen_locate.etc._shared_kernels import counting_sort, longest_run, union_find_root, union_min
from plen_locate.etc.lenses import LensGraph, LensRuns, lens_runs


@dataclass(frozen=True)
class Completion:
    """Members of the completed groups.

    Attributes
    ----------
    image : (M,) int64
        Index of each member particle image.
    group : (M,) int64
        Its group (the estimate it was predicted from).
    distance_px : (M,) float64
        Distance between the image and its prediction.
    expected : (G,) int64
        Lenses in which each group's point is predicted well inside the micro-image (within
        ``support_radius_px`` of the centre, where a particle image is whole).
    found : (G,) int64
        Of those, the lenses in which a particle image joined the group.
    """

    image: np.ndarray
    group: np.ndarray
    distance_px: np.ndarray
    expected: np.ndarray
    found: np.ndarray


def predicted_views(graph: LensGraph, xy_px: np.ndarray, virtual_depth: np.ndarray, lens_type: np.ndarray,
                    radius_px: float, *, compiled: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All (group, lens) pairs whose micro-image shows the group's point within ``radius_px``.

    ``compiled=False``: every lens of the point's type tried in turn, the reference the tests
    compare the lattice walk of `predicted_views_kernel` with (its pairs come by group, then lens).

    Returns
    -------
    group : (P,) int64, lens : (P,) int64, x_px : (P, 2) float64 predicted image positions.
    """
    if not compiled:
        return _predicted_views_reference(graph, xy_px, virtual_depth, lens_type, radius_px)
    group, lens, x, y, _, _ = _predicted_views(graph, xy_px, virtual_depth, lens_type, radius_px, radius_px)
    return group, lens, np.column_stack([x, y])


def _predicted_views_reference(graph: LensGraph, xy_px, virtual_depth, lens_type, radius_px: float):
    groups, lenses, points = [], [], []
    for g in range(xy_px.shape[0]):
        same = np.flatnonzero(graph.types == lens_type[g])
        ox = (xy_px[g, 0] - graph.centres_x[same]) / virtual_depth[g]
        oy = (xy_px[g, 1] - graph.centres_y[same]) / virtual_depth[g]
        inside = ox * ox + oy * oy <= radius_px * radius_px
        groups.append(np.full(np.count_nonzero(inside), g, np.int64))
        lenses.append(same[inside])
        points.append(np.column_stack([graph.centres_x[same[inside]] + ox[inside],
                                       graph.centres_y[same[inside]] + oy[inside]]))
    if not groups:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2))
    return np.concatenate(groups), np.concatenate(lenses).astype(np.int64), np.concatenate(points)


def _predicted_views(graph: LensGraph, xy_px: np.ndarray, virtual_depth: np.ndarray, lens_type: np.ndarray,
                     radius_px: float, support_radius_px: float):
    """`predicted_views` as (group, lens, x, y, interior, expected): ``interior`` where the
    prediction lies within ``support_radius_px`` of its lens centre, ``expected`` (G,) their count."""
    n = xy_px.shape[0]
    if n == 0:
        none_i, none_f = np.zeros(0, np.int64), np.zeros(0)
        return none_i, none_i.copy(), none_f, none_f.copy(), np.zeros(0, bool), none_i.copy()
    microlens = graph.microlens
    basis = np.ascontiguousarray(microlens.basis, dtype=np.float64)
    inverse = np.ascontiguousarray(np.linalg.inv(basis))
    step = float(min(np.linalg.norm(microlens.a1_px), np.linalg.norm(microlens.a2_px)))
    origin = np.asarray(microlens.origin_px, dtype=np.float64)
    lookup, ij_min = graph.lattice_lookup
    expected = np.empty(n, np.int64)
    total, group, lens, x, y, interior = predicted_views_kernel(
        np.ascontiguousarray(xy_px[:, 0], dtype=np.float64), np.ascontiguousarray(xy_px[:, 1], dtype=np.float64),
        np.ascontiguousarray(virtual_depth, dtype=np.float64), np.ascontiguousarray(lens_type, dtype=np.int64),
        float(origin[0]), float(origin[1]), inverse, basis, step, float(radius_px), lookup, int(ij_min[0]),
        int(ij_min[1]), graph.centres_x, graph.centres_y, float(support_radius_px) ** 2, expected)
    return group[:total], lens[:total], x[:total], y[:total], interior[:total], expected


def complete(graph: LensGraph, xy_px: np.ndarray, virtual_depth: np.ndarray, lens_type: np.ndarray,
             image_xy_px: np.ndarray, image_lens: np.ndarray, radius_px: float, tolerance_px: float,
             support_radius_px: float | None = None, image_runs: LensRuns | None = None) -> Completion:
    """Gather, for each point, the particle images at its predicted positions.

    Parameters
    ----------
    graph : LensGraph
    xy_px, virtual_depth, lens_type : (G, 2), (G,), (G,)
        The triangulated points and their lens types.
    image_xy_px : (K, 2), image_lens : (K,)
        All particle images of the frame and their lenses.
    radius_px : float
        Predictions farther than this from their lens centre are not used.
    tolerance_px : float
        Largest distance between a prediction and the image that joins the group.
    support_radius_px : float, optional
        Radius of the interior where `Completion.expected` and `Completion.found` are counted
        (default ``radius_px``).
    image_runs : LensRuns, optional
        ``LensRuns.of(image_lens, graph.n_lenses)`` when the caller has it already.
    """
    n_groups = xy_px.shape[0]
    support_radius = radius_px if support_radius_px is None else support_radius_px
    group, lens, x, y, interior, expected = _predicted_views(graph, xy_px, virtual_depth, lens_type, radius_px,
                                                             support_radius)
    empty = Completion(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), expected,
                       np.zeros(n_groups, np.int64))
    k_images = image_xy_px.shape[0]
    if group.size == 0 or k_images == 0:
        return empty
    image_lens = np.ascontiguousarray(image_lens, dtype=np.int64)
    if image_lens.shape != (k_images,) or image_lens.min() < 0 or image_lens.max() >= graph.n_lenses:
        raise ValueError(f"complete: need one lens index in [0, {graph.n_lenses}) per particle image")
    runs = image_runs or lens_runs(image_lens, graph.n_lenses)
    # each prediction takes one image at most
    pair, image, distance = np.empty(group.size, np.int64), np.empty(group.size, np.int64), np.empty(group.size)
    found = np.empty(n_groups, np.int64)
    n = match_predictions_kernel(x, y, lens, group, interior, np.ascontiguousarray(image_xy_px, dtype=np.float64),
                                 runs.order, runs.start, runs.count, float(tolerance_px), pair, image, distance, found)
    return Completion(image[:n], group[pair[:n]], distance[:n], expected, found)


def distinct_points(xy_px: np.ndarray, virtual_depth: np.ndarray, lens_type: np.ndarray, n_views: np.ndarray,
                    xy_tolerance_px: float, depth_tolerance: float, *, compiled: bool = True) -> np.ndarray:
    """Indices of the points to keep when several of one lens type describe the same point.

    Points of one type closer than ``xy_tolerance_px`` in-plane and ``depth_tolerance`` (relative)
    in virtual depth are one point (e.g. an ETC group split in two); of each such set the one
    with the most views is kept (ties: the lowest index). Returns the kept indices, ascending.
    ``compiled=False``: the scipy formulation (k-d tree pairs, sparse connected components)
    the tests compare the compiled sweep (`distinct_points_kernel`) with.
    """
    xy_px = np.asarray(xy_px, dtype=np.float64).reshape(-1, 2)
    # scaled so that the tolerance ellipsoid is the unit ball
    scaled = np.column_stack([xy_px / xy_tolerance_px, np.log(virtual_depth) / depth_tolerance])
    return distinct_in_unit_ball(scaled, lens_type, n_views, compiled=compiled)


def distinct_in_unit_ball(scaled: np.ndarray, kind: np.ndarray, priority: np.ndarray, *,
                          compiled: bool = True) -> np.ndarray:
    """Indices to keep of points (N, 3) scaled so that "one point" is the unit ball, per ``kind``.

    Points of one ``kind`` at distance <= 1 are linked; of each connected set the one with the
    largest integer ``priority`` stays (ties: the lowest index). Returns the kept indices,
    ascending. ``compiled=False``: the scipy reference of `distinct_points_kernel`.
    """
    scaled = np.asarray(scaled, dtype=np.float64).reshape(-1, 3)
    n = scaled.shape[0]
    if n < 2:
        return np.arange(n)
    if compiled:
        keep = np.empty(n, np.int64)
        n_keep = distinct_points_kernel(np.ascontiguousarray(scaled[:, 0]), np.ascontiguousarray(scaled[:, 1]),
                                        np.ascontiguousarray(scaled[:, 2]), np.ascontiguousarray(kind, dtype=np.int64),
                                        np.ascontiguousarray(priority, dtype=np.int64), keep)
        return keep[:n_keep]
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    # types kept apart by a large offset
    scaled = np.column_stack([scaled, np.asarray(kind) * 1e6])
    pairs = cKDTree(scaled).query_pairs(1.0, output_type="ndarray")
    if pairs.size == 0:
        return np.arange(n)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    order = np.lexsort((-np.asarray(priority), label))
    head = np.ones(n, dtype=bool)
    head[1:] = label[order][1:] != label[order][:-1]
    return np.sort(order[head])


# ---- compiled kernels of this step ---------------------------------------------------------------
@njit(cache=True, nogil=True)
def predicted_views_kernel(px, py, v, lens_type, origin_x, origin_y, inverse_basis, basis, step_px, radius_px,
                           lookup, i_min, j_min, centres_x, centres_y, support_squared_px2, expected):
    """(point, lens) pairs whose micro-image shows the point within ``radius_px`` of its centre.

    For each point: lattice offsets around its nearest lens, of its lens type and within
    ``v R + step`` of that lens, row by row (``dj``) and along each row (``di``) ascending;
    ``x = c + (p - c) / v`` kept where ``|x - c| <= R``. Each row visits only the ``di`` of
    the point's lens type inside a slightly widened reach (the exact test decides).
    ``expected`` ((G,) out) counts each point's predictions with ``|x - c|^2`` at most
    ``support_squared_px2``. Returns (n, group, lens, x, y, interior): the pairs in ``[:n]``.
    """
    r2 = radius_px * radius_px
    row_px = step_px * math.sqrt(3.0) / 2.0
    # capacity: every lens of the point's type in its (2 half + 1)^2 square of offsets
    capacity = 0
    for g in range(px.size):
        side = 2 * int(math.ceil((v[g] * radius_px + step_px) / row_px)) + 1
        capacity += side * (side // 3 + 1)
    out_group = np.empty(capacity, np.int64)
    out_lens = np.empty(capacity, np.int64)
    out_x = np.empty(capacity)
    out_y = np.empty(capacity)
    out_interior = np.empty(capacity, np.bool_)
    n = 0
    # |B (di, dj)|^2 = a di^2 + 2 b dj di + c dj^2: the di range of each row
    a = basis[0, 0] * basis[0, 0] + basis[1, 0] * basis[1, 0]
    b = basis[0, 0] * basis[0, 1] + basis[1, 0] * basis[1, 1]
    c = basis[0, 1] * basis[0, 1] + basis[1, 1] * basis[1, 1]
    inverse_a = 1.0 / a
    b_over_a = b / a
    for g in range(px.size):
        expected[g] = 0
        lx = px[g] - origin_x
        ly = py[g] - origin_y
        ci = int(np.rint(inverse_basis[0, 0] * lx + inverse_basis[0, 1] * ly))
        cj = int(np.rint(inverse_basis[1, 0] * lx + inverse_basis[1, 1] * ly))
        reach = v[g] * radius_px + step_px
        half = int(math.ceil(reach / row_px))
        residue = (lens_type[g] - (ci + 2 * cj)) % 3
        wide = (reach + 1.0) * (reach + 1.0)
        for dj in range(-half, half + 1):
            centre = -b_over_a * dj
            room = centre * centre - (c * dj * dj - wide) * inverse_a
            if room < 0:
                continue
            room = math.sqrt(room)
            # the margins cover the rounding: the exact tests below decide
            low = max(-half, int(centre - room) - 2)
            high = min(half, int(centre + room) + 2)
            low += (residue - 2 * dj - low) % 3
            for di in range(low, high + 1, 3):
                vx = basis[0, 0] * di + basis[0, 1] * dj
                vy = basis[1, 0] * di + basis[1, 1] * dj
                if vx * vx + vy * vy > reach * reach:
                    continue
                ri = ci + di - i_min
                rj = cj + dj - j_min
                if ri < 0 or rj < 0 or ri >= lookup.shape[0] or rj >= lookup.shape[1]:
                    continue
                lens = lookup[ri, rj]
                if lens < 0:
                    continue
                ox = (px[g] - centres_x[lens]) / v[g]
                oy = (py[g] - centres_y[lens]) / v[g]
                if ox * ox + oy * oy > r2:
                    continue
                x = centres_x[lens] + ox
                y = centres_y[lens] + oy
                out_group[n] = g
                out_lens[n] = lens
                out_x[n] = x
                out_y[n] = y
                # from the rounded prediction, as |predicted - centre| was measured before
                ex = x - centres_x[lens]
                ey = y - centres_y[lens]
                inside = ex * ex + ey * ey <= support_squared_px2
                out_interior[n] = inside
                expected[g] += inside
                n += 1
    return n, out_group, out_lens, out_x, out_y, out_interior


@njit(cache=True, nogil=True)
def match_predictions_kernel(pred_x, pred_y, pred_lens, pred_group, pred_interior, image_xy, order, start, count,
                             tolerance_px, out_pair, out_image, out_distance, found):
    """Each prediction to its nearest image in its lens and vice versa, within ``tolerance_px``.

    A pair is kept when each is the other's nearest; exact ties keep the first per image and
    then the first per prediction (``image_xy``: (K, 2) [x, y]; ``order``/``start``/``count``:
    the images' lens runs). Outputs (capacity: the number of predictions) are in prediction
    order; returns how many were written. ``found`` ((G,) out) counts the matched
    predictions of each group ``pred_group`` that are ``pred_interior``. Predictions and
    images meet only within a lens, so the predictions are sorted by lens (stable) and each
    lens is matched on its own, its images gathered once into scratch.
    """
    found[:] = 0
    n_pred = pred_x.size
    n_lenses = start.size
    by_lens, p_start = counting_sort(pred_lens, n_lenses)
    largest_p = longest_run(p_start)
    largest_i = 0
    for lens in range(n_lenses):
        largest_i = max(largest_i, count[lens])
    matched = np.full(n_pred, -1, np.int64)
    matched_distance = np.empty(n_pred)
    image_x = np.empty(largest_i)
    image_y = np.empty(largest_i)
    best_image = np.empty(largest_i)
    taken = np.empty(largest_i, np.bool_)
    best_pred = np.empty(largest_p)
    for lens in range(n_lenses):
        n_images = count[lens]
        if n_images == 0 or p_start[lens + 1] == p_start[lens]:
            continue
        first = start[lens]
        for c in range(n_images):
            i = order[first + c]
            image_x[c] = image_xy[i, 0]
            image_y[c] = image_xy[i, 1]
            best_image[c] = np.inf
            taken[c] = False
        # branch-free minima: most candidates miss the tolerance at random
        for j in range(p_start[lens + 1] - p_start[lens]):
            a = by_lens[p_start[lens] + j]
            px = pred_x[a]
            py = pred_y[a]
            best = np.inf
            for c in range(n_images):
                ex = image_x[c] - px
                ey = image_y[c] - py
                d = math.sqrt(ex * ex + ey * ey)
                value = d if d <= tolerance_px else np.inf
                best_image[c] = min(best_image[c], value)
                best = min(best, value)
            best_pred[j] = best
        for j in range(p_start[lens + 1] - p_start[lens]):
            if not best_pred[j] < np.inf:
                continue
            a = by_lens[p_start[lens] + j]
            for c in range(n_images):
                ex = image_x[c] - pred_x[a]
                ey = image_y[c] - pred_y[a]
                d = math.sqrt(ex * ex + ey * ey)
                if d <= tolerance_px and d == best_image[c] and d == best_pred[j] and not taken[c]:
                    taken[c] = True
                    matched[a] = order[first + c]
                    matched_distance[a] = d
                    break
    n = 0
    for a in range(n_pred):
        if matched[a] >= 0:
            out_pair[n] = a
            out_image[n] = matched[a]
            out_distance[n] = matched_distance[a]
            found[pred_group[a]] += pred_interior[a]
            n += 1
    return n


@njit(cache=True, nogil=True)
def distinct_points_kernel(x, y, z, kind, n_views, keep):
    """Points of one ``kind`` at distance <= 1 are one point: the one with most views stays.

    Components of the graph of such pairs (see `completion.distinct_points`); of each, the
    member with the most ``n_views`` (ties: the lowest index) is written to ``keep`` ((N,)
    capacity), ascending; returns how many. A sweep over the points sorted by x visits only
    the pairs with ``|dx| <= 1``; the distance is ``(dx^2 + dy^2) + dz^2`` compared with 1, as
    `scipy.spatial.cKDTree.query_pairs` computes it. The sweep reads copies of the coordinates in
    that order (consecutive reads, not a gather per pair); the components, and so the result, do
    not depend on the order the pairs are joined in.
    """
    n = x.size
    root = np.arange(n)
    order = np.argsort(x)
    xs = x[order]
    ys = y[order]
    zs = z[order]
    ks = kind[order]
    for a in range(n):
        xa = xs[a]
        ya = ys[a]
        za = zs[a]
        ka = ks[a]
        for b in range(a + 1, n):
            dx = xs[b] - xa
            if dx > 1.0:
                break
            if ks[b] != ka:
                continue
            dy = ys[b] - ya
            dz = zs[b] - za
            if dx * dx + dy * dy + dz * dz <= 1.0:
                union_min(root, order[a], order[b])
    best = np.arange(n)
    for i in range(n):
        r = union_find_root(root, i)
        if n_views[i] > n_views[best[r]]:
            best[r] = i
    n_keep = 0
    for i in range(n):
        if root[i] == i:
            keep[n_keep] = best[i]
            n_keep += 1
    keep[:n_keep].sort()
    return n_keep


def warm_up() -> None:
    """Compile (or load from the cache) this step's kernels for the argument types the locator uses."""
    one_f = np.zeros(1)
    index = np.zeros(1, np.int64)
    group = np.zeros(3, np.int64)
    xy = np.arange(3.0)
    eye = np.eye(2)
    lookup = np.zeros((3, 3), np.int64)
    predicted_views_kernel(one_f, one_f, np.full(1, 3.0), index, 0.0, 0.0, eye, eye, 1.0, 1.0, lookup, 0, 0,
                           one_f, one_f, 1.0, index.copy())
    match_predictions_kernel(one_f, one_f, index, index, np.ones(1, np.bool_), np.zeros((1, 2)), index, index,
                             np.ones(1, np.int64), 0.5, index.copy(), index.copy(), one_f.copy(), index.copy())
    distinct_points_kernel(xy, xy, xy, group, group, group.copy())
