"""Compiled (numba) loops of the ETC 3D stages: epipolar links, ETC triangles and groups, triangulation,
completion, and the neighbour searches of `completion.distinct_points` and `merge.cluster_estimates`.

Each kernel is a plain loop over images, views or groups that does what the numpy formulation
did with (K, P) temporaries, gathers, sorts and bincounts, in one pass and without allocations
per item. They are private to `plen_locate.etc`; the public functions (`triangulate`,
`epipolar_links`, `etc_groups`, `complete`, `distinct_points`, `cluster_estimates`) keep their
signatures and results. On the locator's point sets (about a thousand estimates per frame)
a sorted sweep with union-find is some ten times faster than building scipy k-d trees and a
sparse graph (see `benchmarks/bench_etc_speed.py`, merge stage). `warm_up`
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
        # sqrt, not hypot: libm hypot (overflow-safe) costs 25 times more, and these are pixels
        r = math.sqrt(ex * ex + ey * ey)
        residual[i] = r
        square[g] += w[i] * r * r
    for g in range(n_groups):
        safe = sw[g] if sw[g] > 0 else 1.0
        rms[g] = math.sqrt(square[g] / safe)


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
    own, in a few registers' worth of scratch: a branch-free pass over its candidate pairs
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
    t_p = np.empty(largest)
    a_p = np.empty(largest)
    t_q = np.empty(largest)
    a_q = np.empty(largest)
    best_p = np.empty(largest)
    best_q = np.empty(largest)
    for k in range(3):
        length = math.hypot(direction_x[k], direction_y[k])
        ex = direction_x[k] / length
        ey = direction_y[k] / length
        low = (1.0 - 1.0 / depth_min) * length - tolerance_px
        high = (1.0 - 1.0 / depth_max) * length + tolerance_px
        for lens_p in range(n_lenses):
            nb = neighbours[lens_p, k]
            if count[lens_p] == 0 or nb < 0 or count[nb] == 0:
                continue
            n_p, p_first = count[lens_p], start[lens_p]
            n_q, q_first = count[nb], start[nb]
            # t: the offset across the baseline, a: along it
            for c in range(n_p):
                t_p[c] = sorted_x[p_first + c] * ey - sorted_y[p_first + c] * ex
                a_p[c] = sorted_x[p_first + c] * ex + sorted_y[p_first + c] * ey
            for c in range(n_q):
                t_q[c] = sorted_x[q_first + c] * ey - sorted_y[q_first + c] * ex
                a_q[c] = sorted_x[q_first + c] * ex + sorted_y[q_first + c] * ey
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


@njit(cache=True, nogil=True, inline="always")
def _finite_or_inf(residual, n):
    """Non-finite residuals ``[:n]`` become inf (a view that cannot be fitted weighs 0)."""
    for i in range(n):
        if not math.isfinite(residual[i]):
            residual[i] = np.inf


@njit(cache=True, nogil=True, inline="always")
def _triangulate_views(x, y, cx, cy, w, n, residual, solution):
    """`triangulate_kernel` for one group's views ``[:n]`` (the same sums in the same order).

    Writes ``residual[:n]`` and ``solution`` = (p_x, p_y, v, rms, n_views).
    """
    sw = 0.0
    mean_x = 0.0
    mean_y = 0.0
    for i in range(n):
        sw += w[i]
        mean_x += w[i] * cx[i]
        mean_y += w[i] * cy[i]
    safe = sw if sw > 0 else 1.0
    mean_x /= safe
    mean_y /= safe
    dd = 0.0
    db = 0.0
    qx = 0.0
    qy = 0.0
    count = 0
    for i in range(n):
        ddx = cx[i] - mean_x
        ddy = cy[i] - mean_y
        bx = x[i] - cx[i]
        by = y[i] - cy[i]
        dd += w[i] * (ddx * ddx + ddy * ddy)
        db += w[i] * (ddx * bx + ddy * by)
        qx += w[i] * bx
        qy += w[i] * by
        if w[i] > 0:
            count += 1
    qx /= safe
    qy /= safe
    u = -db / dd if dd > 0 else np.nan
    if not u > 0:
        u = np.nan
    square = 0.0
    for i in range(n):
        ex = (x[i] - cx[i]) - (qx - u * (cx[i] - mean_x))
        ey = (y[i] - cy[i]) - (qy - u * (cy[i] - mean_y))
        r = math.sqrt(ex * ex + ey * ey)
        residual[i] = r
        square += w[i] * r * r
    solution[0] = qx / u + mean_x
    solution[1] = qy / u + mean_y
    solution[2] = 1.0 / u
    solution[3] = math.sqrt(square / safe)
    solution[4] = count


@njit(cache=True, nogil=True)
def solve_groups_kernel(member, group, n_groups, image_xy, image_mass, image_lens, image_cut, centres_x,
                        centres_y, lens_types, n_lenses, weigh_cut, cut_weight, robust_iterations, robust_scale_px,
                        outlier_residual_px, min_views, depth_min, depth_max, group_expected, group_found, min_support,
                        out_xy, out_v, out_type, out_views, out_rms, out_intensity, out_source, out_expected,
                        out_found):
    """Robust triangulation of every group and the estimate of each good one (see `EtcLocator._solve`).

    Views are the images ``member`` (rows of ``image_xy``, (K, 2) [x, y]), group ``group``
    (labels in [0, n_groups)); a view weighs 1,
    or ``cut_weight`` where ``weigh_cut`` and the image is cut. One view per (group, lens): the
    best fitting of the first solve (ties: the first); then Cauchy-reweighted passes
    (``robust_iterations``; 0: plain weights), then views with a residual above
    ``outlier_residual_px`` get weight 0 and the group is solved once more. Each group is
    solved on its own views gathered into contiguous scratch (members in their input order,
    so every sum runs in the order of `triangulate_kernel`'s and gives the same bits). Groups
    with at least ``min_views`` views and a finite v in [depth_min, depth_max] are written, in
    group order, to the ``out_*`` arrays ((n_groups, ...) capacity): point, v, lens type (of
    the last member), views used, weighted RMS residual, mean mass of the views used, group
    index, and the group's ``group_expected`` / ``group_found`` lenses (the completion's
    counts; with empty arrays both are the views used). With the counts, groups whose
    support (found / expected, 1 where none are expected) is below ``min_support`` are not
    written either. Returns how many were written.
    """
    by_group, start = counting_sort(group, n_groups)
    members = member[by_group]
    largest = longest_run(start)
    x = np.empty(largest)
    y = np.empty(largest)
    cx = np.empty(largest)
    cy = np.empty(largest)
    base = np.empty(largest)
    weight = np.empty(largest)
    residual = np.empty(largest)
    lens = np.empty(largest, np.int64)
    solution = np.empty(5)
    best = np.full(n_lenses, -1, np.int64)
    stamp = np.full(n_lenses, -1, np.int64)
    n_out = 0
    for g in range(n_groups):
        n = start[g + 1] - start[g]
        for s in range(n):
            image = members[start[g] + s]
            lens_s = image_lens[image]
            lens[s] = lens_s
            x[s] = image_xy[image, 0]
            y[s] = image_xy[image, 1]
            cx[s] = centres_x[lens_s]
            cy[s] = centres_y[lens_s]
            weight[s] = cut_weight if weigh_cut and image_cut[image] else 1.0
            base[s] = weight[s]
        _triangulate_views(x, y, cx, cy, weight, n, residual, solution)
        _finite_or_inf(residual, n)
        # one view per lens: the lowest residual of the first solve
        for s in range(n):
            lens_s = lens[s]
            if stamp[lens_s] != g:
                stamp[lens_s] = g
                best[lens_s] = s
                continue
            j = best[lens_s]
            if residual[s] < residual[j]:
                base[j] = 0.0
                best[lens_s] = s
            else:
                base[s] = 0.0
        for _ in range(max(robust_iterations, 1)):
            for s in range(n):
                if robust_iterations:
                    r = residual[s] / robust_scale_px
                    weight[s] = base[s] / (1.0 + r * r)
                else:
                    weight[s] = base[s]
            _triangulate_views(x, y, cx, cy, weight, n, residual, solution)
            _finite_or_inf(residual, n)
        dropped = False
        for s in range(n):
            if residual[s] > outlier_residual_px and weight[s] != 0.0:
                weight[s] = 0.0
                dropped = True
        if dropped:  # else the same weights: the last solve stands, bit for bit
            _triangulate_views(x, y, cx, cy, weight, n, residual, solution)
        v = solution[2]
        n_views = int(solution[4])
        if not (n_views >= min_views and math.isfinite(v) and v >= depth_min and v <= depth_max):
            continue
        n_expected = n_views
        n_found = n_views
        if group_expected.size:
            n_expected = group_expected[g]
            n_found = group_found[g]
            support = n_found / max(n_expected, 1) if n_expected > 0 else 1.0
            if not support >= min_support:
                continue
        used = 0.0
        mass = 0.0
        for s in range(n):
            # the same sum as a bincount of the masses with 0 for the unused views
            if weight[s] > 0:
                used += 1.0
                mass += image_mass[members[start[g] + s]]
            else:
                mass += 0.0
        out_xy[n_out, 0] = solution[0]
        out_xy[n_out, 1] = solution[1]
        out_v[n_out] = v
        out_type[n_out] = lens_types[lens[n - 1]] if n else 0
        out_views[n_out] = n_views
        out_rms[n_out] = solution[3]
        out_intensity[n_out] = mass / max(used, 1.0)
        out_source[n_out] = g
        out_expected[n_out] = n_expected
        out_found[n_out] = n_found
        n_out += 1
    return n_out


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


@njit(cache=True, nogil=True)
def counting_sort(keys, n_keys):
    """Stable counting sort of ``keys`` (K,) int64 in [0, n_keys); negative keys are left out.

    Returns ``order``, the indices of the kept items by key (in input order within a key), and
    ``first`` (n_keys + 1,): key k's items are ``order[first[k]:first[k + 1]]``.
    """
    first = np.zeros(n_keys + 1, np.int64)
    for i in range(keys.size):
        if keys[i] >= 0:
            first[keys[i] + 1] += 1
    for k in range(n_keys):
        first[k + 1] += first[k]
    order = np.empty(first[n_keys], np.int64)
    fill = first[:-1].copy()
    for i in range(keys.size):
        k = keys[i]
        if k >= 0:
            order[fill[k]] = i
            fill[k] += 1
    return order, first


@njit(cache=True, nogil=True)
def longest_run(first):
    """The most items of one key in a `counting_sort` (0 for none)."""
    longest = 0
    for k in range(first.size - 1):
        longest = max(longest, first[k + 1] - first[k])
    return longest


@njit(cache=True, nogil=True)
def _union_min(root, a, b):
    """Join the components of ``a`` and ``b``; the smaller root stays the root."""
    ra = union_find_root(root, a)
    rb = union_find_root(root, b)
    if ra < rb:
        root[rb] = ra
    elif rb < ra:
        root[ra] = rb


@njit(cache=True, nogil=True)
def distinct_points_kernel(x, y, z, kind, n_views, keep):
    """Points of one ``kind`` at distance <= 1 are one point: the one with most views stays.

    Components of the graph of such pairs (see `completion.distinct_points`); of each, the
    member with the most ``n_views`` (ties: the lowest index) is written to ``keep`` ((N,)
    capacity), ascending; returns how many. A sweep over the points sorted by x visits only
    the pairs with ``|dx| <= 1``; the distance is ``(dx^2 + dy^2) + dz^2`` compared with 1, as
    `scipy.spatial.cKDTree.query_pairs` computes it.
    """
    n = x.size
    root = np.arange(n)
    order = np.argsort(x)
    for a in range(n):
        i = order[a]
        for b in range(a + 1, n):
            j = order[b]
            dx = x[j] - x[i]
            if dx > 1.0:
                break
            if kind[j] != kind[i]:
                continue
            dy = y[j] - y[i]
            dz = z[j] - z[i]
            if dx * dx + dy * dy + dz * dz <= 1.0:
                _union_min(root, i, j)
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
                _union_min(root, i, j)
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
    """Compile (or load from the cache) every kernel of the 3D stages for the argument types the locator uses."""
    one_f = np.zeros(1)
    group = np.zeros(3, np.int64)
    xy = np.arange(3.0)
    out = [np.zeros(1) for _ in range(5)]
    index = np.zeros(1, np.int64)
    triangulate_kernel(group, 1, xy, xy, xy, xy, np.ones(3), *out, index.copy())
    solve_groups_kernel(group, group, 1, np.zeros((3, 2)), xy, group, np.zeros(3, np.bool_), xy, xy, group, 3, True,
                        0.1, 3, 0.1, 0.3, 3, 2.0, 12.0, index, index, 0.3, np.zeros((1, 2)), one_f.copy(), index.copy(),
                        index.copy(), one_f.copy(), one_f.copy(), index.copy(), index.copy(), index.copy())
    eye = np.eye(2)
    lookup = np.zeros((3, 3), np.int64)
    predicted_views_kernel(one_f, one_f, np.full(1, 3.0), index, 0.0, 0.0, eye, eye, 1.0, 1.0, lookup, 0, 0,
                           one_f, one_f, 1.0, index.copy())
    match_predictions_kernel(one_f, one_f, index, index, np.ones(1, np.bool_), np.zeros((1, 2)), index, index,
                             np.ones(1, np.int64), 0.5, index.copy(), index.copy(), one_f.copy(), index.copy())
    etc_triangles_kernel(np.full((1, 6), -1, np.int64), np.zeros((1, 6)), np.zeros((1, 6)), 1.0,
                         np.zeros(1, np.int64), np.zeros(1), np.zeros(1, np.int64))
    group_members_kernel(index, one_f, np.ones(1, np.int64), 0.0, 0.1, 3, index.copy(), index.copy(), one_f.copy())
    counting_sort(index, 1)
    epipolar_kernel(np.zeros((1, 2)), index, one_f, one_f, index, index, np.ones(1, np.int64),
                    np.full((1, 6), -1, np.int64), np.ones(3), np.ones(3), 0.5, 2.0, 12.0,
                    np.full((1, 6), -1, np.int64), np.zeros((1, 6)), np.zeros((1, 6)))
    distinct_points_kernel(xy, xy, xy, group, group, group.copy())
    mutual_nearest_components_kernel(np.zeros((3, 3)), 0.5, 5.0, group, group.copy())
    best_of_clusters_kernel(group, 1, xy, index.copy())
    dense_labels_kernel(group, 1, group.copy())
