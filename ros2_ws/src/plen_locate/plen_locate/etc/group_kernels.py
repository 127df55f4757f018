"""Compiled (numba) loops of the ETC 3D stages: epipolar links, ETC triangles, triangulation, completion.

Each kernel is a plain loop over images, views or groups that does what the numpy formulation
did with (K, P) temporaries, gathers and bincounts, in one pass and without allocations per
item. They are private to `plen_locate.etc`; the public functions (`triangulate`,
`epipolar_links`, `etc_groups`, `complete`) keep their signatures and results. `warm_up`
compiles or loads every kernel (``cache=True``) so that a locator pays it when it is built.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def triangulate_kernel(group, n_groups, x, y, cx, cy, w, p_x, p_y, v, residual, rms, n_views):
    """Weighted image-space least squares of every group (see `plen_locate.etc.triangulation`)."""
    m = group.size
    sw = np.zeros(n_groups)
    mean_x = np.zeros(n_groups)
    mean_y = np.zeros(n_groups)
    for i in range(m):
        g = group[i]
        sw[g] += w[i]
        mean_x[g] += w[i] * cx[i]
        mean_y[g] += w[i] * cy[i]
    for g in range(n_groups):
        safe = sw[g] if sw[g] > 0 else 1.0
        mean_x[g] /= safe
        mean_y[g] /= safe
    dd = np.zeros(n_groups)
    db = np.zeros(n_groups)
    qx = np.zeros(n_groups)
    qy = np.zeros(n_groups)
    count = np.zeros(n_groups, np.int64)
    for i in range(m):
        g = group[i]
        ddx = cx[i] - mean_x[g]
        ddy = cy[i] - mean_y[g]
        bx = x[i] - cx[i]
        by = y[i] - cy[i]
        dd[g] += w[i] * (ddx * ddx + ddy * ddy)
        db[g] += w[i] * (ddx * bx + ddy * by)
        qx[g] += w[i] * bx
        qy[g] += w[i] * by
        if w[i] > 0:
            count[g] += 1
    u = np.empty(n_groups)
    for g in range(n_groups):
        safe = sw[g] if sw[g] > 0 else 1.0
        qx[g] /= safe
        qy[g] /= safe
        ug = -db[g] / dd[g] if dd[g] > 0 else np.nan
        if not ug > 0:
            ug = np.nan
        u[g] = ug
        p_x[g] = qx[g] / ug + mean_x[g]
        p_y[g] = qy[g] / ug + mean_y[g]
        v[g] = 1.0 / ug
        n_views[g] = count[g]
    square = np.zeros(n_groups)
    for i in range(m):
        g = group[i]
        ex = (x[i] - cx[i]) - (qx[g] - u[g] * (cx[i] - mean_x[g]))
        ey = (y[i] - cy[i]) - (qy[g] - u[g] * (cy[i] - mean_y[g]))
        r = math.hypot(ex, ey)
        residual[i] = r
        square[g] += w[i] * r * r
    for g in range(n_groups):
        safe = sw[g] if sw[g] > 0 else 1.0
        rms[g] = math.sqrt(square[g] / safe)


@njit(cache=True, nogil=True)
def epipolar_kernel(offset_x, offset_y, lens, order, start, count, neighbours, direction_x, direction_y,
                    tolerance_px, depth_min, depth_max, partner, distance, disparity):
    """Best mutual epipolar partners in the three forward directions (see `epipolar_links`).

    ``order``: image indices sorted by lens; ``start``/``count``: each lens's run in it.
    Writes ``partner``, ``distance`` and ``disparity`` ((K, 6), pre-filled with -1 / NaN).
    Per direction one pass over all candidate pairs keeps each image's smallest L_e without
    branches (most candidates fail the tolerance at random, which a branch mispredicts) and
    lists the pairs that pass; the mutual-best test then runs over that list only.
    """
    k_images = lens.size
    best_p = np.empty(k_images)
    best_q = np.empty(k_images)
    t = np.empty(k_images)
    a = np.empty(k_images)
    pair_i = np.empty(0, np.int64)
    pair_q = np.empty(0, np.int64)
    pair_le = np.empty(0)
    pair_along = np.empty(0)
    for k in range(3):
        length = math.hypot(direction_x[k], direction_y[k])
        ex = direction_x[k] / length
        ey = direction_y[k] / length
        low = (1.0 - 1.0 / depth_min) * length - tolerance_px
        high = (1.0 - 1.0 / depth_max) * length + tolerance_px
        candidates = 0
        for i in range(k_images):
            t[i] = offset_x[i] * ey - offset_y[i] * ex
            a[i] = offset_x[i] * ex + offset_y[i] * ey
            best_p[i] = np.inf
            best_q[i] = np.inf
            nb = neighbours[lens[i], k]
            if nb >= 0:
                candidates += count[nb]
        if candidates > pair_i.size:
            pair_i = np.empty(candidates, np.int64)
            pair_q = np.empty(candidates, np.int64)
            pair_le = np.empty(candidates)
            pair_along = np.empty(candidates)
        n = 0
        for i in range(k_images):
            nb = neighbours[lens[i], k]
            if nb < 0:
                continue
            ti = t[i]
            ai = a[i]
            for s in range(start[nb], start[nb] + count[nb]):
                q = order[s]
                le = abs(t[q] - ti)
                along = length + a[q] - ai
                ok = (le <= tolerance_px) & (along >= low) & (along <= high)
                # written always, kept (n advanced) only when it passes
                pair_i[n] = i
                pair_q[n] = q
                pair_le[n] = le
                pair_along[n] = along
                n += ok
                value = le if ok else np.inf
                best_p[i] = min(best_p[i], value)
                best_q[q] = min(best_q[q], value)
        for c in range(n):
            i = pair_i[c]
            q = pair_q[c]
            le = pair_le[c]
            if le == best_p[i] and le == best_q[q]:
                partner[i, k] = q
                partner[q, k + 3] = i
                distance[i, k] = le
                distance[q, k + 3] = le
                disparity[i, k] = pair_along[c]
                disparity[q, k + 3] = pair_along[c]


@njit(cache=True, nogil=True)
def predicted_views_kernel(px, py, v, lens_type, origin_x, origin_y, inverse_basis, basis, step_px, radius_px,
                           lookup, i_min, j_min, centres_x, centres_y, fill, out_group, out_lens, out_x, out_y):
    """(point, lens) pairs whose micro-image shows the point within ``radius_px`` of its centre.

    For each point: lattice offsets around its nearest lens, of its lens type and within
    ``v R + step`` of that lens; ``x = c + (p - c) / v`` kept where ``|x - c| <= R``. With
    ``fill`` False only counts; else also writes the outputs. Returns the number of pairs.
    """
    n = 0
    r2 = radius_px * radius_px
    row_px = step_px * math.sqrt(3.0) / 2.0
    for g in range(px.size):
        lx = px[g] - origin_x
        ly = py[g] - origin_y
        ci = int(np.rint(inverse_basis[0, 0] * lx + inverse_basis[0, 1] * ly))
        cj = int(np.rint(inverse_basis[1, 0] * lx + inverse_basis[1, 1] * ly))
        reach = v[g] * radius_px + step_px
        half = int(math.ceil(reach / row_px))
        residue = (lens_type[g] - (ci + 2 * cj)) % 3
        for dj in range(-half, half + 1):
            for di in range(-half, half + 1):
                if (di + 2 * dj) % 3 != residue:
                    continue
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
                if fill:
                    out_group[n] = g
                    out_lens[n] = lens
                    out_x[n] = centres_x[lens] + ox
                    out_y[n] = centres_y[lens] + oy
                n += 1
    return n


@njit(cache=True, nogil=True)
def match_predictions_kernel(pred_x, pred_y, pred_lens, image_x, image_y, order, start, count, tolerance_px,
                             out_pair, out_image, out_distance):
    """Each prediction to its nearest image in its lens and vice versa, within ``tolerance_px``.

    A pair is kept when each is the other's nearest; exact ties keep the first per image and
    then the first per prediction. Outputs (capacity: the number of candidate pairs) are in
    prediction order; returns how many were written.
    """
    n_pred = pred_x.size
    k_images = image_x.size
    best_image = np.full(k_images, np.inf)
    best_pred = np.full(n_pred, np.inf)
    # branch-free minima: most candidates miss the tolerance at random
    for a in range(n_pred):
        lens = pred_lens[a]
        px = pred_x[a]
        py = pred_y[a]
        best = np.inf
        for s in range(start[lens], start[lens] + count[lens]):
            i = order[s]
            ex = image_x[i] - px
            ey = image_y[i] - py
            d = math.sqrt(ex * ex + ey * ey)
            value = d if d <= tolerance_px else np.inf
            best_image[i] = min(best_image[i], value)
            best = min(best, value)
        best_pred[a] = best
    image_taken = np.zeros(k_images, np.bool_)
    n = 0
    for a in range(n_pred):
        if not best_pred[a] < np.inf:
            continue
        lens = pred_lens[a]
        for s in range(start[lens], start[lens] + count[lens]):
            i = order[s]
            ex = image_x[i] - pred_x[a]
            ey = image_y[i] - pred_y[a]
            d = math.sqrt(ex * ex + ey * ey)
            if d <= tolerance_px and d == best_image[i] and d == best_pred[a] and not image_taken[i]:
                image_taken[i] = True
                out_pair[n] = a
                out_image[n] = i
                out_distance[n] = d
                n += 1
                break
    return n


@njit(cache=True, nogil=True)
def _finite_or_inf(residual):
    for i in range(residual.size):
        if not math.isfinite(residual[i]):
            residual[i] = np.inf


@njit(cache=True, nogil=True)
def robust_solve_kernel(group, n_groups, x, y, cx, cy, lens, n_lenses, weight, robust_iterations, robust_scale_px,
                        outlier_residual_px, p_x, p_y, v, residual, rms, n_views):
    """Robust triangulation of groups (see `EtcLocator._solve`); ``weight`` is updated in place.

    One view per (group, lens): the best fitting of the first solve; then Cauchy-reweighted
    passes (``robust_iterations``; 0: plain weights), then views with a residual above
    ``outlier_residual_px`` get weight 0 and the groups are solved once more.
    """
    m = group.size
    triangulate_kernel(group, n_groups, x, y, cx, cy, weight, p_x, p_y, v, residual, rms, n_views)
    _finite_or_inf(residual)
    # members of each group (counting sort), then the lowest-residual view of each lens in it
    count = np.zeros(n_groups + 1, np.int64)
    for i in range(m):
        count[group[i] + 1] += 1
    for g in range(n_groups):
        count[g + 1] += count[g]
    members = np.empty(m, np.int64)
    fill = count[:-1].copy()
    for i in range(m):
        members[fill[group[i]]] = i
        fill[group[i]] += 1
    best = np.full(n_lenses, -1, np.int64)
    stamp = np.full(n_lenses, -1, np.int64)
    base = weight.copy()
    for g in range(n_groups):
        for s in range(count[g], count[g + 1]):
            i = members[s]
            lens_i = lens[i]
            if stamp[lens_i] != g:
                stamp[lens_i] = g
                best[lens_i] = i
                continue
            j = best[lens_i]
            if residual[i] < residual[j]:
                base[j] = 0.0
                best[lens_i] = i
            else:
                base[i] = 0.0
    for _ in range(max(robust_iterations, 1)):
        for i in range(m):
            if robust_iterations:
                r = residual[i] / robust_scale_px
                weight[i] = base[i] / (1.0 + r * r)
            else:
                weight[i] = base[i]
        triangulate_kernel(group, n_groups, x, y, cx, cy, weight, p_x, p_y, v, residual, rms, n_views)
        _finite_or_inf(residual)
    for i in range(m):
        if residual[i] > outlier_residual_px:
            weight[i] = 0.0
    triangulate_kernel(group, n_groups, x, y, cx, cy, weight, p_x, p_y, v, residual, rms, n_views)


@njit(cache=True, nogil=True)
def union_find_root(parent, i):
    """Root of ``i`` in the union-find forest ``parent`` (halving the path on the way)."""
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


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
                ra = union_find_root(root, a)
                rb = union_find_root(root, b)
                if ra < rb:
                    root[rb] = ra
                elif rb < ra:
                    root[ra] = rb
    for i in range(k_images):
        root[i] = union_find_root(root, i)
    return n_triangles


def warm_up() -> None:
    """Compile (or load from the cache) every kernel of the 3D stages for the argument types the locator uses."""
    one_f = np.zeros(1)
    group = np.zeros(3, np.int64)
    xy = np.arange(3.0)
    out = [np.zeros(1) for _ in range(5)]
    triangulate_kernel(group, 1, xy, xy, xy, xy, np.ones(3), *out, np.zeros(1, np.int64))
    robust_solve_kernel(group, 1, xy, xy, xy, xy, group, 1, np.ones(3), 3, 0.1, 0.3, *out[:3],
                        np.zeros(3), out[4], np.zeros(1, np.int64))
    eye = np.eye(2)
    lookup = np.zeros((3, 3), np.int64)
    index = np.zeros(1, np.int64)
    for fill in (False, True):
        predicted_views_kernel(one_f, one_f, np.full(1, 3.0), index, 0.0, 0.0, eye, eye, 1.0, 1.0, lookup, 0, 0,
                               one_f, one_f, fill, index.copy(), index.copy(), one_f.copy(), one_f.copy())
    match_predictions_kernel(one_f, one_f, index, one_f, one_f, index, index, np.ones(1, np.int64), 0.5,
                             index.copy(), index.copy(), one_f.copy())
    etc_triangles_kernel(np.full((1, 6), -1, np.int64), np.zeros((1, 6)), np.zeros((1, 6)), 1.0,
                         np.zeros(1, np.int64), np.zeros(1), np.zeros(1, np.int64))
    lens = np.zeros(1, np.int64)
    epipolar_kernel(one_f, one_f, lens, lens, lens, np.ones(1, np.int64), np.full((1, 6), -1, np.int64),
                    np.ones(3), np.ones(3), 0.5, 2.0, 12.0, np.full((1, 6), -1, np.int64),
                    np.zeros((1, 6)), np.zeros((1, 6)))
