"""Compiled (numba) loops of the raw depth estimator and of the correlation links.

* `candidate_pairs_kernel`, `correlate_pairs_kernel`, `mutual_best_kernel`: the candidate
  search, masked cross-correlation with its sub-pixel fit and re-centring, and the mutual-best
  selection of `correlation` (also used by `CorrelationEtcLocator`);
* `image_depths_kernel`, `link_components_kernel`: the per-image depth vote and the link
  groups of `raw_depth.link_groups`;
* `depth_discs_kernel`, `render_kernel`: the depth maps and the total-focus rendering of
  `RawDepthEstimator`.

Each kernel is a plain loop over pairs, images or groups that does what the numpy formulation
does with (pairs, 9, P) / (members, P) temporaries, sorts, gathers, ``reduceat`` and
``maximum.at``, in one pass and without allocations per item. The numpy formulations stay as
the references the tests compare these kernels with (``compiled=False`` of
`correlation.candidate_pairs`, `correlation.correlate_candidates`, `correlation.mutual_best`,
`raw_depth.image_depths`, `raw_depth.link_groups` and `RawDepthEstimator`); results agree to
float rounding (the kernels sum in float64 where the numpy correlation uses float32).
Single-threaded on purpose: the speed target is per core. ``cache=True`` stores the compiled
code next to this file (``__pycache__``); `warm_up` compiles or loads every kernel so that an
estimator pays it when it is built, not on its first frame.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from plen_locate.etc._shared_kernels import union_find_root

#: fast-math without 'nnan'/'ninf': the kernels test for non-finite ratios themselves
_FASTMATH = {"reassoc", "contract", "nsz", "arcp"}


@njit(cache=True, nogil=True)
def candidate_pairs_kernel(x, y, lens, neighbours, order, start, count, ex, ey, along_min, along_max, tolerance_px,
                           first, second, direction):
    """`correlation.candidate_pairs`: images of each image's forward neighbour lens near its epipolar line.

    ``x, y`` (K,) image positions, ``lens`` (K,) their lenses, ``neighbours`` (N, 6) the lens
    graph; ``order, start, count``: the images of each lens (``order[start[link]:start[link] +
    count[link]]``, by index); per direction k (0..2): the baseline's unit vector ``ex[k], ey[k]``
    and the along-baseline range. Pairs come direction by direction, then by first and second
    image, into the outputs, which must hold every image of every forward neighbour lens plus
    one. Returns how many pairs.
    """
    n = 0
    for k in range(3):
        for i in range(x.size):
            neighbour = neighbours[lens[i], k]
            if neighbour < 0:
                continue
            for q in range(start[neighbour], start[neighbour] + count[neighbour]):
                j = order[q]
                dx = x[j] - x[i]
                dy = y[j] - y[i]
                along = dx * ex[k] + dy * ey[k]
                across = dx * ey[k] - dy * ex[k]
                # written unconditionally, kept by advancing n: no branch on the test
                first[n] = i
                second[n] = j
                direction[n] = k
                n += (abs(across) <= tolerance_px) & (along >= along_min[k]) & (along <= along_max[k])
    return n


@njit(cache=True, nogil=True)
def mutual_best_kernel(first, second, direction, correlation, sharpness, overlap, across, virtual_depth, n_images,
                       min_correlation, min_sharpness, min_overlap_px, tolerance_px, virtual_depth_min,
                       virtual_depth_max, keep):
    """`correlation.mutual_best`: the acceptable links that are both images' best in their direction.

    Inputs (M,) the links' fields; ``keep`` (M,) receives the indices of the accepted links in
    order; returns how many. Of exact ties the first link of an image (as first, then as
    second image) wins, as in the numpy reference.
    """
    m = first.size
    ok = np.empty(m, np.bool_)
    best_first = np.full(3 * n_images, -np.inf)
    best_second = np.full(3 * n_images, -np.inf)
    for link in range(m):
        v = virtual_depth[link]
        ok[link] = (correlation[link] >= min_correlation and sharpness[link] >= min_sharpness
                    and overlap[link] >= min_overlap_px and abs(across[link]) <= tolerance_px and math.isfinite(v)
                    and v >= virtual_depth_min and v <= virtual_depth_max)
        if ok[link]:
            key_first = 3 * first[link] + direction[link]
            key_second = 3 * second[link] + direction[link]
            best_first[key_first] = max(best_first[key_first], correlation[link])
            best_second[key_second] = max(best_second[key_second], correlation[link])
    taken_first = np.zeros(3 * n_images, np.bool_)
    n = 0
    for link in range(m):
        key_first = 3 * first[link] + direction[link]
        if (ok[link] and correlation[link] == best_first[key_first]
                and correlation[link] == best_second[3 * second[link] + direction[link]]
                and not taken_first[key_first]):
            taken_first[key_first] = True
            keep[n] = link
            n += 1
    taken_second = np.zeros(3 * n_images, np.bool_)
    kept = 0
    for q in range(n):
        link = keep[q]
        key_second = 3 * second[link] + direction[link]
        if not taken_second[key_second]:
            taken_second[key_second] = True
            keep[kept] = link
            kept += 1
    return kept


#: shifts reachable from the first grid (3 x 3 about 0, re-centred once by at most 1 px): -2..2
_REACH = 2
_SPAN = 2 * _REACH + 1


@njit(cache=True, nogil=True, fastmath=_FASTMATH, inline="always")
def _gather(image, type_map, width, x0, y0, side, lens_type, values, mask, energy):
    """The side x side pixels from (x0, y0) (top left) masked to apertures of ``lens_type``."""
    for j in range(side):
        row = (y0 + j) * width + x0
        for i in range(side):
            p = j * side + i
            inside = 1.0 if type_map[row + i] == lens_type else 0.0
            mask[p] = inside
            values[p] = image[row + i] * inside
            energy[p] = values[p] * values[p]


@njit(cache=True, nogil=True, fastmath=_FASTMATH, inline="always")
def _ncc(numerator, template_part, window_part):
    """Normalised cross-correlation from its three sums; -1 where it is not finite."""
    denominator = template_part * window_part
    if not denominator > 0.0:
        return -1.0
    c = numerator / math.sqrt(denominator)
    return c if math.isfinite(c) else -1.0


@njit(cache=True, nogil=True, fastmath=_FASTMATH, inline="always")
def _score_row(sx, sy, side, big, template, template_mask, template_energy, window, window_mask, window_energy,
               scores, scored):
    """Masked NCC at the shifts (sx, sy), (sx + 1, sy), (sx + 2, sy) (each -2..2) into ``scores``.

    The three shifts read neighbouring window pixels, so they share the loads and their nine
    sums run side by side.
    """
    n0 = n1 = n2 = 0.0
    t0 = t1 = t2 = 0.0
    w0 = w1 = w2 = 0.0
    for j in range(side):
        t_row = j * side
        w_row = (j + sy + _REACH) * big + sx + _REACH
        for i in range(side):
            t = template[t_row + i]
            te = template_energy[t_row + i]
            tm = template_mask[t_row + i]
            q = w_row + i
            n0 += t * window[q]
            n1 += t * window[q + 1]
            n2 += t * window[q + 2]
            t0 += te * window_mask[q]
            t1 += te * window_mask[q + 1]
            t2 += te * window_mask[q + 2]
            w0 += tm * window_energy[q]
            w1 += tm * window_energy[q + 1]
            w2 += tm * window_energy[q + 2]
    row = sy + _REACH
    column = sx + _REACH
    scores[row, column] = _ncc(n0, t0, w0)
    scores[row, column + 1] = _ncc(n1, t1, w1)
    scores[row, column + 2] = _ncc(n2, t2, w2)
    scored[row, column] = scored[row, column + 1] = scored[row, column + 2] = True


@njit(cache=True, nogil=True, fastmath=_FASTMATH, inline="always")
def _score_one(sx, sy, side, big, template, template_mask, template_energy, window, window_mask, window_energy,
               scores, scored):
    """Masked NCC at the one shift (sx, sy) (-2..2) into ``scores``."""
    numerator = 0.0
    template_part = 0.0
    window_part = 0.0
    for j in range(side):
        t_row = j * side
        w_row = (j + sy + _REACH) * big + sx + _REACH
        for i in range(side):
            numerator += template[t_row + i] * window[w_row + i]
            template_part += template_energy[t_row + i] * window_mask[w_row + i]
            window_part += template_mask[t_row + i] * window_energy[w_row + i]
    scores[sy + _REACH, sx + _REACH] = _ncc(numerator, template_part, window_part)
    scored[sy + _REACH, sx + _REACH] = True


@njit(cache=True, nogil=True, fastmath=_FASTMATH, inline="always")
def _grid_peak(values, fit, z):
    """`correlation.peak_of_grid` of one pair: (dx, dy, has_maximum) of the 2D Gaussian fit."""
    positive = True
    for s in range(9):
        if not values[s] > 1e-3:
            positive = False
    for s in range(9):
        z[s] = math.log(max(values[s], 1e-3)) if positive else values[s]
    b = 0.0
    c = 0.0
    d = 0.0
    e = 0.0
    f = 0.0
    for s in range(9):
        b += fit[1, s] * z[s]
        c += fit[2, s] * z[s]
        d += fit[3, s] * z[s]
        e += fit[4, s] * z[s]
        f += fit[5, s] * z[s]
    det = 4.0 * d * f - e * e
    if not (d < 0.0 and det > 0.0):
        return 0.0, 0.0, False
    dx = (e * c - 2.0 * f * b) / det
    dy = (e * b - 2.0 * d * c) / det
    if not (math.isfinite(dx) and math.isfinite(dy)):
        return 0.0, 0.0, False
    return dx, dy, True


@njit(cache=True, nogil=True, fastmath=_FASTMATH)
def correlate_pairs_kernel(image, type_map, width, height, r, peaks_x, peaks_y, image_type, first, second,
                           centre_x, centre_y, order, fit, min_correlation, out_shift, out_correlation,
                           out_sharpness, out_overlap, out_offset):
    """Score, fit and (once) re-centre every candidate pair: `correlation.correlate_candidates`'s loop.

    ``image`` float32 and ``type_map`` int8 are raveled (row-major, ``width`` px wide);
    ``peaks_x/y`` (K,) the template centres, ``image_type`` (K,) their lens types; ``first,
    second`` (M,) the pairs, ``centre_x/y`` (M,) the first window centre of each; ``order``
    (M,) the order to visit them in (by ``first``, in raster order of the images, keeps the
    gathers cache-local and lets consecutive pairs share a template); ``fit`` the
    (6, 9) least-squares quadratic of `correlation.peak_of_grid`. Each pair's template is
    correlated with the window at the nine shifts about the centre (each only over the pixels
    inside both apertures). A pair whose fitted peak lies nearer another shift (or has no
    maximum) is scored once more around the step towards it, unless its best correlation is
    below ``min_correlation``; if the peak is then still more than a pixel off (or absent) its
    correlation is -1. The window is gathered once with room for that step, and the shifts the
    two grids share are scored once. A pair whose window is not on the sensor gets -1.
    Outputs (written in place): the window shift (M, 2) int64, correlation at the final
    centre, sharpness, overlap (M,) and the sub-pixel peak offset (M, 2) from the final centre.
    """
    side = 2 * r + 1
    big = side + 2 * _REACH
    window = np.empty(big * big, np.float64)
    window_mask = np.empty(big * big, np.float64)
    window_energy = np.empty(big * big, np.float64)
    template = np.empty(side * side, np.float64)
    template_mask = np.empty(side * side, np.float64)
    template_energy = np.empty(side * side, np.float64)
    scores = np.empty((_SPAN, _SPAN), np.float64)
    scored = np.zeros((_SPAN, _SPAN), np.bool_)
    values = np.empty(9, np.float64)
    z = np.empty(9, np.float64)
    halo = r + _REACH
    previous = -1
    for n in range(order.size):
        m = order[n]
        a = first[m]
        wx = centre_x[m]
        wy = centre_y[m]
        out_shift[m, 0] = 0
        out_shift[m, 1] = 0
        if wx - halo < 0 or wy - halo < 0 or wx + halo >= width or wy + halo >= height:
            out_correlation[m] = -1.0
            out_sharpness[m] = 0.0
            out_overlap[m] = 0
            out_offset[m, 0] = 0.0
            out_offset[m, 1] = 0.0
            continue
        if a != previous:
            _gather(image, type_map, width, peaks_x[a] - r, peaks_y[a] - r, side, image_type[a] + 0, template,
                    template_mask, template_energy)
            previous = a
        _gather(image, type_map, width, wx - halo, wy - halo, big, image_type[second[m]] + 0, window, window_mask,
                window_energy)
        scored[:, :] = False
        shift_x = 0
        shift_y = 0
        for attempt in range(2):
            for row in range(3):
                sy = shift_y + row - 1
                missing = 0
                for column in range(3):
                    if not scored[sy + _REACH, shift_x + column - 1 + _REACH]:
                        missing += 1
                if missing == 3:
                    _score_row(shift_x - 1, sy, side, big, template, template_mask, template_energy, window,
                               window_mask, window_energy, scores, scored)
                elif missing > 0:
                    for column in range(3):
                        sx = shift_x + column - 1
                        if not scored[sy + _REACH, sx + _REACH]:
                            _score_one(sx, sy, side, big, template, template_mask, template_energy, window,
                                       window_mask, window_energy, scores, scored)
                for column in range(3):
                    values[3 * row + column] = scores[sy + _REACH, shift_x + column - 1 + _REACH]
            dx, dy, has_peak = _grid_peak(values, fit, z)
            out_correlation[m] = values[4]
            out_offset[m, 0] = dx
            out_offset[m, 1] = dy
            out_sharpness[m] = min(values[4] - 0.5 * (values[3] + values[5]), values[4] - 0.5 * (values[1] + values[7]))
            if attempt == 1:
                # still no peak near the grid centre: none within reach
                if not has_peak or max(abs(dx), abs(dy)) > 1.0:
                    out_correlation[m] = -1.0
                break
            far = not has_peak or max(abs(dx), abs(dy)) > 0.6
            best = 0
            for s in range(1, 9):
                if values[s] > values[best]:
                    best = s
            # the peak lies nearer another shift: centre the grid there and fit again
            # (pairs that correlate poorly everywhere are not followed further)
            if not far or values[best] < min_correlation:
                break
            if has_peak:
                shift_x += int(min(max(np.rint(dx), -1.0), 1.0))
                shift_y += int(min(max(np.rint(dy), -1.0), 1.0))
            else:
                shift_x += best % 3 - 1
                shift_y += best // 3 - 1
        overlap = 0.0
        for j in range(side):
            w_row = (j + shift_y + _REACH) * big + shift_x + _REACH
            for i in range(side):
                overlap += template_mask[j * side + i] * window_mask[w_row + i]
        out_overlap[m] = int(overlap + 0.5)
        out_shift[m, 0] = shift_x
        out_shift[m, 1] = shift_y


@njit(cache=True, nogil=True)
def depth_discs_kernel(base_x, base_y, value, confidence, types, dx, dy, width, height, depth, weight, written):
    """Each group's depth into a disc of its type's map, the nearer (larger v) winning where discs overlap.

    ``base_x/y`` (G,) int: rounded virtual points; ``value`` (G,) float32 depth, ``confidence``
    (G,) float32; ``dx, dy`` the disc offsets; ``depth, weight`` flat (3 * H * W) float32
    outputs, zero where not written. The weight of a pixel is the confidence of the group whose
    depth it holds (of the last such group, as the numpy reference's fancy assignment). One
    pass: a deeper value takes the pixel, an equal one only its weight. ``written`` receives
    the flat indices written; returns how many.
    """
    n_pixels = width * height
    count = 0
    for g in range(base_x.size):
        offset = types[g] * n_pixels
        v = value[g]
        for j in range(dx.size):
            x = base_x[g] + dx[j]
            y = base_y[g] + dy[j]
            if x < 0 or x >= width or y < 0 or y >= height:
                continue
            flat = offset + y * width + x
            if v >= depth[flat]:
                depth[flat] = v
                weight[flat] = confidence[g]
            written[count] = flat
            count += 1
    return count


@njit(cache=True, nogil=True, fastmath=_FASTMATH)
def render_kernel(image, width, height, starts, members_x, members_y, base_x, base_y, inverse, dx, dy, limit,
                  min_weight, focus, written):
    """Each group's micro-images projected onto its disc, averaged; groups overlap by maximum.

    ``image`` (H, W) float32 white-corrected frame; group g's members are rows
    ``starts[g]:starts[g + 1]`` of ``members_x/y`` (their lens centres, float32); ``base_x/y``
    (G,) int its rounded virtual point, ``inverse`` (G,) float32 its 1 / v; ``dx, dy`` the disc
    offsets. Output pixel u of a group samples each member at ``c + (u - c) / v`` (bilinear
    as cv2.remap's INTER_LINEAR, 0 off the sensor) where that lies within ``limit`` of c; the
    mean over members is divided by ``max(views, min_weight)``. ``focus`` flat (H * W)
    float32, zero where not written; ``written`` receives the flat indices written; returns
    how many.

    A sample's x depends only on the disc column and its y only on the row, so each member's
    positions, pixel indices and bilinear fractions are computed once per column and row.
    """
    n = dx.size
    reach = 0
    for j in range(n):
        reach = max(reach, abs(dx[j]), abs(dy[j]))
    span = 2 * reach + 1
    total = np.empty(n, np.float32)
    views = np.empty(n, np.float32)
    column_r = np.empty(span, np.float32)
    column_i = np.empty(span, np.int64)
    column_f = np.empty(span, np.float32)
    row_r = np.empty(span, np.float32)
    row_i = np.empty(span, np.int64)
    row_f = np.empty(span, np.float32)
    limit2 = np.float32(limit) * np.float32(limit)
    one = np.float32(1.0)
    zero = np.float32(0.0)
    margin = limit + 2.0
    count = 0
    for g in range(base_x.size):
        inv = inverse[g]
        total[:] = 0.0
        views[:] = 0.0
        for k in range(starts[g], starts[g + 1]):
            cx = members_x[k]
            cy = members_y[k]
            # float32 as the numpy reference: (u - c) / v relative to the lens centre
            relative_x = np.float32(base_x[g]) - cx
            relative_y = np.float32(base_y[g]) - cy
            for q in range(span):
                offset = np.float32(q - reach)
                r = (relative_x + offset) * inv
                column_r[q] = r
                sample = r + cx
                column_i[q] = int(math.floor(sample))
                column_f[q] = sample - np.float32(column_i[q])
                r = (relative_y + offset) * inv
                row_r[q] = r
                sample = r + cy
                row_i[q] = int(math.floor(sample))
                row_f[q] = sample - np.float32(row_i[q])
            on_sensor = cx - margin >= 0.0 and cy - margin >= 0.0 and cx + margin < width and cy + margin < height
            for j in range(n):
                column = dx[j] + reach
                row = dy[j] + reach
                rx = column_r[column]
                ry = row_r[row]
                if rx * rx + ry * ry > limit2:
                    continue
                views[j] += one
                ix = column_i[column]
                iy = row_i[row]
                fx = column_f[column]
                fy = row_f[row]
                if on_sensor:
                    v00 = image[iy, ix]
                    v01 = image[iy, ix + 1]
                    v10 = image[iy + 1, ix]
                    v11 = image[iy + 1, ix + 1]
                else:
                    inside_x0 = 0 <= ix < width
                    inside_x1 = 0 <= ix + 1 < width
                    inside_y0 = 0 <= iy < height
                    inside_y1 = 0 <= iy + 1 < height
                    v00 = image[iy, ix] if inside_x0 and inside_y0 else zero
                    v01 = image[iy, ix + 1] if inside_x1 and inside_y0 else zero
                    v10 = image[iy + 1, ix] if inside_x0 and inside_y1 else zero
                    v11 = image[iy + 1, ix + 1] if inside_x1 and inside_y1 else zero
                total[j] += (one - fy) * ((one - fx) * v00 + fx * v01) + fy * ((one - fx) * v10 + fx * v11)
        for j in range(n):
            ux = base_x[g] + dx[j]
            uy = base_y[g] + dy[j]
            if views[j] <= 0.0 or ux < 0 or ux >= width or uy < 0 or uy >= height:
                continue
            value = total[j] / max(views[j], np.float32(min_weight))
            flat = uy * width + ux
            if value > focus[flat]:
                focus[flat] = value
            written[count] = flat
            count += 1
    return count


@njit(cache=True, nogil=True)
def image_depths_kernel(first, second, virtual_depth, correlation, n_images, agreement, min_links, out_depth,
                        out_n_links, out_confidence):
    """`raw_depth.image_depths`: each image's mean link depth within ``agreement`` of their median.

    ``first, second`` (L,) the links' images, ``virtual_depth, correlation`` (L,) their depth
    and score. Each image's links are taken in the reference's order (the links as first
    images, then as second ones), sorted stably by depth; outputs (n_images,) written in
    place: depth (NaN where fewer than ``min_links`` agree), links used (0 there) and their
    mean correlation (0 there).
    """
    count = np.zeros(n_images + 1, np.int64)
    for link in range(first.size):
        count[first[link] + 1] += 1
        count[second[link] + 1] += 1
    for i in range(n_images):
        count[i + 1] += count[i]
    fill = count[:n_images].copy()
    v = np.empty(2 * first.size, np.float64)
    score = np.empty(2 * first.size, np.float64)
    for side in range(2):
        images = first if side == 0 else second
        for link in range(first.size):
            k = fill[images[link]]
            v[k] = virtual_depth[link]
            score[k] = correlation[link]
            fill[images[link]] = k + 1
    needed = max(1, min_links)
    for i in range(n_images):
        lo = count[i]
        hi = count[i + 1]
        # stable insertion sort of the image's few links by depth
        for k in range(lo + 1, hi):
            key_v = v[k]
            key_s = score[k]
            q = k - 1
            while q >= lo and v[q] > key_v:
                v[q + 1] = v[q]
                score[q + 1] = score[q]
                q -= 1
            v[q + 1] = key_v
            score[q + 1] = key_s
        out_depth[i] = np.nan
        out_n_links[i] = 0
        out_confidence[i] = 0.0
        n = hi - lo
        if n == 0:
            continue
        median = 0.5 * (v[lo + (n - 1) // 2] + v[lo + n // 2])
        used = 0
        total = 0.0
        score_total = 0.0
        for k in range(lo, hi):
            if abs(v[k] - median) <= agreement * median:
                used += 1
                total += v[k]
                score_total += score[k]
        if used >= needed:
            out_depth[i] = total / used
            out_n_links[i] = used
            out_confidence[i] = score_total / used


@njit(cache=True, nogil=True)
def link_components_kernel(first, second, min_views, group_of_image):
    """Connected components of the links with at least ``min_views`` images, numbered as scipy's.

    ``first, second`` (L,) the links' images; ``group_of_image`` (K,) receives each image's
    group, -1 for images in no kept component. Groups are numbered in the order of their
    smallest image (as `scipy.sparse.csgraph.connected_components` labels components).
    Returns the number of groups.
    """
    n_images = group_of_image.size
    parent = np.arange(n_images)
    size = np.ones(n_images, np.int64)
    for link in range(first.size):
        a = union_find_root(parent, first[link])
        b = union_find_root(parent, second[link])
        if a == b:
            continue
        if size[a] < size[b]:
            a, b = b, a
        parent[b] = a
        size[a] += size[b]
    group_of_root = np.full(n_images, -1, np.int64)
    n_groups = 0
    for i in range(n_images):
        root = union_find_root(parent, i)
        if size[root] < max(min_views, 2):
            group_of_image[i] = -1
            continue
        if group_of_root[root] < 0:
            group_of_root[root] = n_groups
            n_groups += 1
        group_of_image[i] = group_of_root[root]
    return n_groups


def warm_up() -> None:
    """Compile (or load from the cache) every kernel for the argument types the estimator uses."""
    width = height = 16
    image = np.zeros(width * height, np.float32)
    type_map = np.zeros(width * height, np.int8)
    one = np.array([8], np.int64)
    zero = np.zeros(1, np.int64)
    correlate_pairs_kernel(image, type_map, width, height, 2, one, one, np.zeros(1, np.int8), zero, zero, one, one,
                           zero, np.zeros((6, 9)), 0.8, np.zeros((1, 2), np.int64), np.zeros(1), np.zeros(1),
                           np.zeros(1, np.int64), np.zeros((1, 2)))
    flat = np.zeros(3 * width * height, np.float32)
    f32 = np.zeros(1, np.float32)
    depth_discs_kernel(one, one, f32, f32, np.zeros(1, np.int8), zero, zero, width, height, flat, flat.copy(),
                       np.zeros(1, np.int64))
    f64 = np.ones(1)
    link_components_kernel(zero, zero, 2, zero.copy())
    mutual_best_kernel(zero, zero, zero, f64, f64, zero, f64, f64, 1, 0.8, 0.0, 0, 1.0, 1.6, 14.0, zero.copy())
    candidate_pairs_kernel(f64, f64, zero, np.zeros((1, 6), np.int64), zero, zero, zero + 1, f64, f64, f64, f64, 1.0,
                           np.zeros(2, np.int64), np.zeros(2, np.int64), np.zeros(2, np.int64))
    image_depths_kernel(zero, zero, f64, f64, 1, 0.1, 1, f64.copy(), zero.copy(), f64.copy())
    render_kernel(image.reshape(height, width), width, height, np.array([0, 1], np.int64), f32 + 8, f32 + 8, one,
                  one, f32 + 1, zero, zero, 5.0, 6.0, image.copy(), np.zeros(1, np.int64))
