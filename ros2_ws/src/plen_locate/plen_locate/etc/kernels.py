"""Compiled (numba) loops of the ETC frame pass: white correction, band-pass, peaks, centroids.

Each kernel is a plain loop over pixels or peaks that does what the numpy formulation did with
full-frame temporaries and (K, P) gathers, in one pass and without allocations per item. They
are private to `plen_locate.etc`; the public functions (`CentroidWindow`, `FramePass`) keep
their signatures and results. ``cache=True`` stores the compiled code next to this file
(``__pycache__``); `warm_up` compiles or loads every kernel so that a locator pays it when it is
built, not on its first frame. The 3D stages' loops are in `plen_locate.etc.group_kernels`.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, fastmath=True, inline="always")
def _window_centroid(values, coverage, near, rel_x, rel_y, dx, dy, r2, hard, extent, radius_px,
                     refine_iterations, rim, weights, p):
    """One peak's centroid in one window (see `centroid_kernel`): (ox, oy, mass, size, kept).

    ``extent``: 1 for the window's own offsets, 0 for offsets of a larger window gathered with
    the same ``values``. Only the first ``p`` offsets are visited: they hold the window's
    own (the offsets are sorted by radius, see `own_counts`).
    """
    s = 0.0
    sx = 0.0
    sy = 0.0
    for j in range(p):
        w = values[j] * hard[j]
        weights[j] = w
        s += w
        sx += w * dx[j]
        sy += w * dy[j]
    safe = s if s > 0 else 1.0
    ox = sx / safe
    oy = sy / safe
    mass = s
    iterations = refine_iterations
    if near and iterations < 2:
        # the symmetric window needs two passes to settle
        iterations = 2
    soft_edge = radius_px + 0.5
    kept = 1.0
    for _ in range(iterations):
        full = 0.0
        for j in range(p):
            ex = dx[j] - ox
            ey = dy[j] - oy
            w = min(max(soft_edge - math.sqrt(ex * ex + ey * ey), 0.0), 1.0) * values[j] * extent[j]
            weights[j] = w
            full += w
        if near:
            # mirror of each pixel through the current estimate, relative to the lens centre
            mx = rel_x + 2.0 * ox
            my = rel_y + 2.0 * oy
            for j in range(p):
                ex = mx - dx[j]
                ey = my - dy[j]
                mirror = min(max(rim - math.sqrt(ex * ex + ey * ey), 0.0), 1.0)
                weights[j] *= min(mirror, coverage[j])
        s = 0.0
        sx = 0.0
        sy = 0.0
        for j in range(p):
            w = weights[j]
            s += w
            sx += w * dx[j]
            sy += w * dy[j]
        if near:
            kept = s / (full if full > 0 else 1.0)
        safe = s if s > 0 else 1.0
        ox = sx / safe
        oy = sy / safe
        mass = s
    safe = mass if mass > 0 else 1.0
    second = 0.0
    for j in range(p):
        second += weights[j] * r2[j]
    spread = second / safe - (ox * ox + oy * oy)
    return ox, oy, mass, (math.sqrt(spread) if spread > 0 else 0.0), kept


@njit(cache=True, nogil=True)
def own_counts(windows):
    """Per window row of ``windows`` (W, 2, P): how many leading offsets hold all its own ones.

    Rounded up to whole 8-wide vector steps (at most P); with offsets sorted by radius (as
    `detection.WindowSet` makes them) a small window visits only its part of a larger one.
    """
    n_windows, _, p = windows.shape
    counts = np.zeros(n_windows, np.int64)
    for w in range(n_windows):
        last = 0
        for j in range(p):
            if windows[w, 1, j] > 0:
                last = j + 1
        counts[w] = min(p, (last + 7) // 8 * 8)
    return counts


@njit(cache=True, nogil=True)
def window_geometry(dx, dy, width):
    """Flat-index steps, squared radii and reach (px) of window offsets ``dx, dy`` in a ``width`` px image."""
    p = dx.size
    step = np.empty(p, np.int64)
    r2 = np.empty(p, np.float64)
    reach = 0
    for j in range(p):
        step[j] = int(dy[j]) * width + int(dx[j])
        r2[j] = dx[j] * dx[j] + dy[j] * dy[j]
        reach = max(reach, abs(int(dx[j])), abs(int(dy[j])))
    return step, r2, reach


@njit(cache=True, nogil=True)
def _centroid_setup(dx, dy, windows, width):
    """What `_peak_centroids` needs besides the peak: `window_geometry`, `own_counts` and the
    three per-offset scratch arrays (values, weights, coverage)."""
    step, r2, reach = window_geometry(dx, dy, width)
    p = dx.size
    return step, r2, reach, own_counts(windows), np.empty(p), np.empty(p), np.empty(p)


# fastmath: lets the per-pixel min/max/sqrt loops vectorise (all values are finite)
@njit(cache=True, nogil=True, fastmath=True, inline="always")
def _peak_centroids(flat, width, k, x0, y0, rel_x, rel_y, dx, dy, step, r2, windows, counts, radius_px,
                    refine_iterations, use_aperture, aperture_radius_px, values, weights, coverage, out_x, out_y,
                    out_mass, out_size, out_cut, out_kept):
    """Column ``k`` of the `centroid_kernel` outputs: the centroids of the peak at pixel (x0, y0)."""
    p = dx.size
    rim = aperture_radius_px + 0.5
    base = y0 * width + x0
    for j in range(p):
        values[j] = np.float64(flat[base + step[j]])
    distance = math.hypot(rel_x, rel_y) if use_aperture else 0.0
    near_any = False
    for w in range(windows.shape[0]):
        if use_aperture and distance + radius_px[w] + 1.5 > aperture_radius_px:
            near_any = True
    if near_any:
        for j in range(p):
            ex = rel_x + dx[j]
            ey = rel_y + dy[j]
            coverage[j] = min(max(rim - math.sqrt(ex * ex + ey * ey), 0.0), 1.0)
    for w in range(windows.shape[0]):
        near = use_aperture and distance + radius_px[w] + 1.5 > aperture_radius_px
        ox, oy, mass, size, kept = _window_centroid(values, coverage, near, rel_x, rel_y, dx, dy, r2,
                                                    windows[w, 0], windows[w, 1], radius_px[w],
                                                    refine_iterations, rim, weights, counts[w])
        out_x[w, k] = x0 + ox
        out_y[w, k] = y0 + oy
        out_mass[w, k] = mass
        out_size[w, k] = size
        out_cut[w, k] = use_aperture and distance + radius_px[w] > aperture_radius_px
        out_kept[w, k] = kept


@njit(cache=True, nogil=True, fastmath=True)
def centroid_kernel(flat, width, peaks_x, peaks_y, rel_x, rel_y, dx, dy, windows, radius_px, refine_iterations,
                    use_aperture, aperture_radius_px, out_x, out_y, out_mass, out_size, out_cut, out_kept):
    """Eq. (15)-(16) centroids with the soft refine window and the aperture-symmetric weights.

    ``flat``: the band-passed image, raveled (row-major), ``width`` px wide; ``dx, dy``: the
    pixel offsets of the largest window. Several windows share one gather: row ``w`` of
    ``windows`` (W, 2, P) holds window w's hard weights and its own-offset mask, ``radius_px``
    (W,) its radius. See `plen_locate.etc.detection.CentroidWindow` for the method.
    ``rel_x/rel_y``: peak pixel minus its lens centre (used only with ``use_aperture``).
    Outputs (W, K) are written in place: centroid [x, y] px, mass, RMS size px, cut flag, kept
    fraction.
    """
    step, r2, _, counts, values, weights, coverage = _centroid_setup(dx, dy, windows, width)
    for k in range(peaks_x.size):
        _peak_centroids(flat, width, k, peaks_x[k], peaks_y[k], rel_x[k], rel_y[k], dx, dy, step, r2, windows,
                        counts, radius_px, refine_iterations, use_aperture, aperture_radius_px, values, weights, coverage,
                        out_x, out_y, out_mass, out_size, out_cut, out_kept)


@njit(cache=True, inline="always")
def _reflect(index, n):
    """OpenCV's BORDER_REFLECT index (``fedcba|abcdef``)."""
    if index < 0:
        return -index - 1
    if index >= n:
        return 2 * n - index - 1
    return index


#: extra float32 columns (one cache line) of full-width row buffers: rows a power-of-two number
#: of bytes apart (2048 px x 4 B) share cache sets, so the rows of a centroid window, or of the
#: frame kernel's ring, evicted each other
ROW_PADDING = 16


@njit(cache=True, inline="always", fastmath=True)
def _pairs(source, target, half, n):
    """``target[x] = source[x] + source[x + half]`` for x < n (separate arrays: it vectorises)."""
    for x in range(n):
        target[x] = source[x] + source[x + half]


@njit(cache=True, fastmath=True)
def _doubling_sums(p1, p2, p4, p8, p16, size):
    """Sums of 2, 4, 8, 16 consecutive values of ``p1`` (those a run of ``size`` <= 31 needs)."""
    width = p1.size
    _pairs(p1, p2, 1, width - 1)
    if size >= 4:
        _pairs(p2, p4, 2, width - 3)
    if size >= 8:
        _pairs(p4, p8, 4, width - 7)
    if size >= 16:
        _pairs(p8, p16, 8, width - 15)


@njit(cache=True, inline="always", fastmath=True)
def _add_run(target, run, position, n):
    """``target[x] += run[position + x]`` for x < n."""
    for x in range(n):
        target[x] += run[position + x]


@njit(cache=True, nogil=True, fastmath=True)
def frame_kernel(raw, gain, dark_level, half_width_px, noise_threshold, peak_threshold, peak_half_width_px, edge_px,
                 out, corrected_out, peaks, pixel_lens, centres_x, centres_y, dx, dy, windows, radius_px,
                 refine_iterations,
                 use_aperture, aperture_radius_px, crowded_tolerance_px, out_lens, out_crowded, out_x, out_y,
                 out_mass, out_size, out_cut, out_kept):
    """White correction, eq. (13) band-pass and peak detection in one pass over the frame.

    ``corrected = (raw - dark_level) * gain`` (`detection.WhiteCorrection`), ``out = corrected -
    boxcar mean`` over (2w+1)^2 px (reflected at the border like OpenCV's BORDER_REFLECT),
    zeroed where not above ``noise_threshold`` (`detection.bandpass`); peaks: pixels of ``out``
    above ``peak_threshold`` equal to the maximum of their (2h+1)^2 neighbourhood, at least
    ``max(edge_px, h)`` from the border (`detection.find_peaks`).

    The frame is read once and ``out`` written once: corrected rows live in a ring of 2w+2
    rows; the boxcar's column sums slide down the frame (one row added, one dropped; summed
    afresh every 64 rows and near the top and bottom, so float32 rounding cannot accumulate)
    and its row sums are built from runs of 1, 2, 4, 8, 16 px (log2 passes, not 2w+1). Peak
    candidates are first flagged per row with the row neighbours (vectorised), and only the
    few flagged ones compared with the rows above and below.
    Writes [x, y] of the peaks (rows, then columns) into ``peaks`` while it has room and
    returns their number (call again with larger outputs when it exceeds the length of ``peaks``).
    ``out`` (H, S) may have rows longer than the frame's (S >= W, C-contiguous): columns W.. are
    not written; a stride that is not a power-of-two number of bytes keeps the rows of a
    centroid window out of each other's cache sets. ``corrected_out`` (H, W) float32 receives
    the white-corrected frame (locators that correlate micro-images need it); (0, 0): not kept.

    Centroids (`centroid_kernel`, same window arguments) of each peak are taken as soon as the
    rows its window covers are done, while they are still in the CPU cache (gathering them
    from the finished frame later missed the cache for most peaks): ``out_lens[k]`` is the lens
    owning the peak pixel in ``pixel_lens`` (-1: none, no centroid), the other outputs are
    (W, capacity) like `centroid_kernel`'s, with ``rel`` = peak pixel minus that lens's centre
    (``centres_x/centres_y``). ``windows`` with no rows: peaks only. With two windows and
    ``crowded_tolerance_px`` > 0, a peak whose second (smaller) window's centroid lies farther
    than that from the first's is crowded (``out_crowded``): a neighbouring image pulls the large
    window, so row 0 of the outputs then holds the small window's results too.
    """
    height, width = raw.shape
    w = half_width_px
    size = 2 * w + 1
    ring = size + 1
    inner = width - 2 * w
    scale = np.float32(1.0 / (size * size))
    noise = np.float32(noise_threshold)
    zero = np.float32(0.0)
    dark = np.float32(dark_level)
    keep_corrected = corrected_out.shape[0] > 0
    corrected = np.zeros((ring, width + ROW_PADDING), np.float32)
    vertical = np.zeros(width, np.float32)
    box = np.empty(width, np.float32)
    p2 = np.zeros(width, np.float32)
    p4 = np.zeros(width, np.float32)
    p8 = np.zeros(width, np.float32)
    p16 = np.zeros(width, np.float32)
    runs = (vertical, p2, p4, p8, p16)  # sums of runs of 1, 2, 4, 8, 16 px
    h = peak_half_width_px
    e = max(edge_px, h)
    span = width - 2 * e
    words = (span + 7) // 8
    flags = np.zeros(words * 8, np.uint8)
    flag_words = flags.view(np.uint64)
    threshold = np.float32(peak_threshold)
    capacity = peaks.shape[0]
    n_peaks = 0
    row_stride = out.shape[1]
    step, r2, reach, counts, values, weights, coverage = _centroid_setup(dx, dy, windows, row_stride)
    flat = out.reshape(-1)
    centroided = 0 if windows.shape[0] > 0 else capacity
    for y in range(-w, height):
        ahead = y + w
        if ahead < height:
            c = corrected[ahead % ring]
            source = raw[ahead]
            g = gain[ahead]
            for x in range(width):
                c[x] = (np.float32(source[x]) - dark) * g[x]
            if keep_corrected:
                kept_row = corrected_out[ahead]
                for x in range(width):
                    kept_row[x] = c[x]
        if y < 0:
            continue
        if y - w - 1 < 0 or y + w >= height or y % 64 == 0:
            first = corrected[_reflect(y - w, height) % ring]
            for x in range(width):
                vertical[x] = first[x]
            for i in range(-w + 1, w + 1):
                other = corrected[_reflect(y + i, height) % ring]
                for x in range(width):
                    vertical[x] += other[x]
        else:
            new = corrected[(y + w) % ring]
            old = corrected[(y - w - 1) % ring]
            for x in range(width):
                vertical[x] += new[x] - old[x]
        _doubling_sums(vertical, p2, p4, p8, p16, size)
        middle = box[w:w + inner]
        for x in range(inner):
            middle[x] = zero
        position = 0
        for level in range(5):
            if size & (1 << level):
                _add_run(middle, runs[level], position, inner)
                position += 1 << level
        for k in range(2 * w):
            x = k if k < w else width - 2 * w + k
            total = zero
            for i in range(-w, w + 1):
                total += vertical[_reflect(x + i, width)]
            box[x] = total
        c = corrected[y % ring]
        target = out[y]
        for x in range(width):
            value = c[x] - box[x] * scale
            target[x] = value if value > noise else zero
        yp = y - h
        if e <= yp < height - e:
            n_peaks = _row_peaks(out, width, yp, h, e, threshold, flags, flag_words, peaks, n_peaks)
        # rows up to y are final (all of them after the last): the peaks whose window they cover
        done_row = y if y < height - 1 else height + reach
        while centroided < min(n_peaks, capacity) and peaks[centroided, 1] + reach <= done_row:
            _centroid_of_peak(flat, row_stride, centroided, peaks, pixel_lens, centres_x, centres_y, dx, dy, step, r2,
                              windows, counts, radius_px, refine_iterations, use_aperture, aperture_radius_px,
                              crowded_tolerance_px, values, weights, coverage, out_lens, out_crowded, out_x, out_y,
                              out_mass, out_size, out_cut, out_kept)
            centroided += 1
    return n_peaks


@njit(cache=True, nogil=True, fastmath=True, inline="always")
def _row_peaks(out, width, yp, h, e, threshold, flags, flag_words, peaks, n_peaks):
    """`frame_kernel`'s peaks of row ``yp`` (rows ``yp - h .. yp + h`` of ``out`` done): new count."""
    span = width - 2 * e
    capacity = peaks.shape[0]
    row = out[yp]
    centre = row[e:e + span]
    for x in range(span):
        flags[x] = centre[x] > threshold
    for i in range(1, h + 1):
        left = row[e - i:e - i + span]
        right = row[e + i:e + i + span]
        for x in range(span):
            flags[x] &= (centre[x] >= left[x]) & (centre[x] >= right[x])
    for word in range(flag_words.size):
        if flag_words[word] == 0:
            continue
        for x in range(word * 8, min(word * 8 + 8, span)):
            if not flags[x]:
                continue
            xx0 = x + e
            value = row[xx0]
            peak = True
            for yy in range(yp - h, yp + h + 1):
                if yy == yp:
                    continue
                neighbour = out[yy]
                for xx in range(xx0 - h, xx0 + h + 1):
                    if neighbour[xx] > value:
                        peak = False
                if not peak:
                    break
            if peak:
                if n_peaks < capacity:
                    peaks[n_peaks, 0] = xx0
                    peaks[n_peaks, 1] = yp
                n_peaks += 1
    return n_peaks


@njit(cache=True, nogil=True, fastmath=True, inline="always")
def _centroid_of_peak(flat, width, k, peaks, pixel_lens, centres_x, centres_y, dx, dy, step, r2, windows, counts,
                      radius_px, refine_iterations, use_aperture, aperture_radius_px, crowded_tolerance_px, values, weights,
                      coverage, out_lens, out_crowded, out_x, out_y, out_mass, out_size, out_cut, out_kept):
    """`frame_kernel`'s centroids of peak ``k`` (in the lens that owns its pixel, if any)."""
    x0 = peaks[k, 0]
    y0 = peaks[k, 1]
    lens = pixel_lens[y0, x0]
    out_lens[k] = lens
    out_crowded[k] = False
    if lens < 0:
        return
    _peak_centroids(flat, width, k, x0, y0, x0 - centres_x[lens], y0 - centres_y[lens], dx, dy, step, r2,
                    windows, counts, radius_px, refine_iterations, use_aperture, aperture_radius_px, values, weights,
                    coverage, out_x, out_y, out_mass, out_size, out_cut, out_kept)
    if windows.shape[0] > 1 and crowded_tolerance_px > 0 \
            and math.hypot(out_x[1, k] - out_x[0, k], out_y[1, k] - out_y[0, k]) > crowded_tolerance_px:
        out_crowded[k] = True
        out_x[0, k] = out_x[1, k]
        out_y[0, k] = out_y[1, k]
        out_mass[0, k] = out_mass[1, k]
        out_size[0, k] = out_size[1, k]
        out_cut[0, k] = out_cut[1, k]
        out_kept[0, k] = out_kept[1, k]


def warm_up() -> None:
    """Compile (or load from the cache) every kernel of the frame pass for the argument types it uses."""
    image = np.zeros(256, np.float32)
    one_i = np.array([8], np.int64)
    one_f = np.zeros(1)
    dx = np.array([0.0, 1.0])
    out = [np.zeros((1, 1)) for _ in range(4)]
    centroid_kernel(image, 16, one_i, one_i, one_f, one_f, dx, dx, np.ones((1, 2, 2)), np.ones(1), 1, True, 5.0,
                    *out, np.zeros((1, 1), np.bool_), np.zeros((1, 1)))
    for dtype in (np.uint8, np.uint16, np.float32):
        raw = np.zeros((16, 16), dtype)
        plane = np.zeros((16, 16), np.float32)
        frame_kernel(raw, plane, 0.0, 3, 0.0, 0.05, 1, 4, np.empty_like(plane), plane, np.empty((4, 2), np.int64),
                     np.zeros((16, 16), np.int32), one_f, one_f, dx, dx, np.ones((1, 2, 2)), np.ones(1), 1, True,
                     5.0, 0.2, np.empty(4, np.int64), np.empty(4, np.bool_), *(np.empty((1, 4)) for _ in range(4)),
                     np.empty((1, 4), np.bool_), np.empty((1, 4)))
