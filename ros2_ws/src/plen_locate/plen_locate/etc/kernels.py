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
    """Flat-index steps, squared radii (float32) and reach (px) of window offsets ``dx, dy`` in a ``width`` px image."""
    p = dx.size
    step = np.empty(p, np.int64)
    r2 = np.empty(p, np.float32)
    reach = 0
    for j in range(p):
        step[j] = int(dy[j]) * width + int(dx[j])
        r2[j] = dx[j] * dx[j] + dy[j] * dy[j]
        reach = max(reach, abs(int(dx[j])), abs(int(dy[j])))
    return step, r2, reach


@njit(cache=True, nogil=True)
def _centroid_setup(dx, dy, windows, width):
    """What `_peak_centroids` needs besides the peak: `window_geometry`, `own_counts`, float32
    copies of the offsets and window weights, and the three per-offset scratch arrays (values,
    weights, coverage)."""
    step, r2, reach = window_geometry(dx, dy, width)
    p = dx.size
    return (step, r2, reach, own_counts(windows), dx.astype(np.float32), dy.astype(np.float32),
            windows.astype(np.float32), np.empty(p, np.float32), np.empty(p, np.float32), np.empty(p, np.float32))


#: rows of the centroid kernels' value output (``out_values``, (5, W, K) float64)
CENTROID_VALUES = ("x_px", "y_px", "mass", "size_px", "kept_fraction")


# The per-peak function is not inlined, takes every array as an argument of its own (no views,
# tuples or helper calls with array arguments inside) and is compiled without numba's
# reference counting (``_nrt=False``, numba's own switch for functions that allocate nothing):
# with it, every array argument cost two atomic operations per peak, about 15 % of the frame
# pass (perf), more than the centroid arithmetic itself.
# The arithmetic is float32 (the band-passed image's type): twice as many values per vector step
# and per square root, the part of a centroid that costs; its rounding (1e-6 px) is far below
# the centroids' noise. Constants are float32 too: a float64 one would promote it all.
# fastmath: lets the per-pixel min/max/sqrt loops vectorise (all values are finite).
@njit(cache=True, nogil=True, fastmath=True, _nrt=False)
def _peak_centroids(flat, base, k, x0, y0, rel_x, rel_y, step, r2, counts, dx, dy, windows, values, weights, coverage,
                    radius_px, refine_iterations, use_aperture, aperture_radius_px, crowded_tolerance_px, out_values,
                    out_cut, out_crowded):
    """Column ``k`` of the `centroid_kernel` outputs: the centroids of the peak at pixel (x0, y0).

    ``base``: the flat index of that pixel in ``flat`` (``step`` holds the window's flat steps
    from it). ``dx, dy``, ``r2``, ``windows`` and the scratch arrays ``values, weights,
    coverage`` are float32 (`_centroid_setup`). Per window w (row of ``windows``: hard weights,
    own-offset mask) only the first ``counts[w]`` offsets are visited: they hold the window's
    own (the offsets are sorted by radius, see `own_counts`). With two windows and
    ``crowded_tolerance_px`` > 0, a peak whose second (smaller) window's centroid lies farther
    than that from the first's is crowded (``out_crowded[k]``, else not written): a
    neighbouring image pulls the large window, so window 0 then holds the small one's results.
    """
    p = dx.size
    zero = np.float32(0.0)
    one = np.float32(1.0)
    aperture = np.float32(aperture_radius_px)
    rim = aperture + np.float32(0.5)
    rx = np.float32(rel_x)
    ry = np.float32(rel_y)
    for j in range(p):
        values[j] = flat[base + step[j]]
    distance = np.sqrt(rx * rx + ry * ry) if use_aperture else zero
    near_any = False
    for w in range(windows.shape[0]):
        if use_aperture and distance + np.float32(radius_px[w] + 1.5) > aperture:
            near_any = True
    if near_any:
        for j in range(p):
            ex = rx + dx[j]
            ey = ry + dy[j]
            coverage[j] = min(max(rim - np.sqrt(ex * ex + ey * ey), zero), one)
    for w in range(windows.shape[0]):
        radius = np.float32(radius_px[w])
        near = use_aperture and distance + radius + np.float32(1.5) > aperture
        n = counts[w]
        s = zero
        sx = zero
        sy = zero
        for j in range(n):
            weight = values[j] * windows[w, 0, j]
            weights[j] = weight
            s += weight
            sx += weight * dx[j]
            sy += weight * dy[j]
        safe = s if s > zero else one
        ox = sx / safe
        oy = sy / safe
        mass = s
        iterations = refine_iterations
        if near and iterations < 2:
            # the symmetric window needs two passes to settle
            iterations = 2
        soft_edge = radius + np.float32(0.5)
        kept = one
        for _ in range(iterations):
            full = zero
            for j in range(n):
                ex = dx[j] - ox
                ey = dy[j] - oy
                weight = min(max(soft_edge - np.sqrt(ex * ex + ey * ey), zero), one) * values[j] * windows[w, 1, j]
                weights[j] = weight
                full += weight
            if near:
                # mirror of each pixel through the current estimate, relative to the lens centre
                mx = rx + np.float32(2.0) * ox
                my = ry + np.float32(2.0) * oy
                for j in range(n):
                    ex = mx - dx[j]
                    ey = my - dy[j]
                    mirror = min(max(rim - np.sqrt(ex * ex + ey * ey), zero), one)
                    weights[j] *= min(mirror, coverage[j])
            s = zero
            sx = zero
            sy = zero
            for j in range(n):
                weight = weights[j]
                s += weight
                sx += weight * dx[j]
                sy += weight * dy[j]
            if near:
                kept = s / (full if full > zero else one)
            safe = s if s > zero else one
            ox = sx / safe
            oy = sy / safe
            mass = s
        safe = mass if mass > zero else one
        second = zero
        for j in range(n):
            second += weights[j] * r2[j]
        spread = second / safe - (ox * ox + oy * oy)
        out_values[0, w, k] = x0 + np.float64(ox)
        out_values[1, w, k] = y0 + np.float64(oy)
        out_values[2, w, k] = mass
        out_values[3, w, k] = np.sqrt(spread) if spread > zero else zero
        out_values[4, w, k] = kept
        out_cut[w, k] = use_aperture and distance + radius > aperture
    if windows.shape[0] > 1 and crowded_tolerance_px > 0:
        ex = out_values[0, 1, k] - out_values[0, 0, k]
        ey = out_values[1, 1, k] - out_values[1, 0, k]
        crowded = ex * ex + ey * ey > crowded_tolerance_px * crowded_tolerance_px
        out_crowded[k] = crowded
        if crowded:
            for field in range(out_values.shape[0]):
                out_values[field, 0, k] = out_values[field, 1, k]
            out_cut[0, k] = out_cut[1, k]


@njit(cache=True, nogil=True, fastmath=True)
def centroid_kernel(flat, width, peaks_x, peaks_y, rel_x, rel_y, dx, dy, windows, radius_px, refine_iterations,
                    use_aperture, aperture_radius_px, out_values, out_cut):
    """Eq. (15)-(16) centroids with the soft refine window and the aperture-symmetric weights.

    ``flat``: the band-passed image, raveled (row-major), ``width`` px wide; ``dx, dy``: the
    pixel offsets of the largest window. Several windows share one gather: row ``w`` of
    ``windows`` (W, 2, P) holds window w's hard weights and its own-offset mask, ``radius_px``
    (W,) its radius. See `plen_locate.etc.detection.CentroidWindow` for the method.
    ``rel_x/rel_y``: peak pixel minus its lens centre (used only with ``use_aperture``).
    Outputs are written in place: ``out_values`` (5, W, K) float64, the `CENTROID_VALUES`
    (centroid x, y px, mass, RMS size px, kept fraction), ``out_cut`` (W, K) the cut flag.
    """
    step, r2, _, counts, dx, dy, windows, values, weights, coverage = _centroid_setup(dx, dy, windows, width)
    no_choice = np.zeros(0, np.bool_)
    for k in range(peaks_x.size):
        _peak_centroids(flat, peaks_y[k] * width + peaks_x[k], k, peaks_x[k], peaks_y[k], rel_x[k], rel_y[k], step,
                        r2, counts, dx, dy, windows, values, weights, coverage, radius_px, refine_iterations,
                        use_aperture, aperture_radius_px, 0.0, out_values, out_cut, no_choice)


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


@njit(cache=True)
def band_ring_rows(reach_px, peak_half_width_px):
    """Rows of `frame_kernel`'s ring of filtered rows: (ring, extension).

    The ring (a power of two) holds more rows than a centroid window (2 reach + 1) or a peak
    neighbourhood (2h + 1) spans, with room for the rows read while the next are written; the
    ``extension`` rows after it repeat its first ones, so that a window's rows are consecutive.
    """
    span = 2 * max(reach_px, peak_half_width_px) + 2
    ring = 16
    while ring < span:
        ring *= 2
    return ring, 2 * reach_px + 1


@njit(cache=True, inline="always", fastmath=True)
def _copy_row(source, target, n):
    for x in range(n):
        target[x] = source[x]


@njit(cache=True, inline="always", fastmath=True)
def _pairs(source, target, half, n):
    """``target[x] = source[x] + source[x + half]`` for x < n (separate arrays: it vectorises)."""
    shifted = source[half:half + n]  # see `_bandpass_row`: no ``x + half`` index in the loop
    for x in range(n):
        target[x] = source[x] + shifted[x]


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
def _bandpass_row(corrected, vertical, p2, p4, p8, p16, size, w, scale, noise, target):
    """``target[x] = corrected[x] - box mean`` (0 where not above ``noise``) for w <= x < width - w.

    The box sum of ``size`` columns is that of at most five runs of 1, 2, 4, 8, 16 columns (the
    bits of ``size``); each run's term enters with weight 1 or 0, so that one loop of fixed
    shape does it whatever the size (a loop per run re-read and re-wrote the row five times).
    """
    inner = vertical.size - 2 * w
    o1 = 0
    o2 = o1 + (size & 1)
    o4 = o2 + (size & 2)
    o8 = o4 + (size & 4)
    o16 = o8 + (size & 8)
    m1 = np.float32(size & 1)
    m2 = np.float32((size >> 1) & 1)
    m4 = np.float32((size >> 2) & 1)
    m8 = np.float32((size >> 3) & 1)
    m16 = np.float32((size >> 4) & 1)
    # an unused run may start past its array's end: read it at 0 (weight 0 anyway)
    o2 = o2 if m2 > 0 else 0
    o4 = o4 if m4 > 0 else 0
    o8 = o8 if m8 > 0 else 0
    o16 = o16 if m16 > 0 else 0
    zero = np.float32(0.0)
    # views indexed by the loop variable alone: an index ``x + offset`` may be negative for all
    # numba knows, and its wrap-around test keeps LLVM from vectorising the loop
    run1 = vertical[o1:o1 + inner]
    run2 = p2[o2:o2 + inner]
    run4 = p4[o4:o4 + inner]
    run8 = p8[o8:o8 + inner]
    run16 = p16[o16:o16 + inner]
    centre = corrected[w:w + inner]
    result = target[w:w + inner]
    for x in range(inner):
        value = centre[x] - (m1 * run1[x] + m2 * run2[x] + m4 * run4[x] + m8 * run8[x] + m16 * run16[x]) * scale
        result[x] = value if value > noise else zero


@njit(cache=True, nogil=True, fastmath=True)
def frame_kernel(raw, gain, gain_step, dark_level, half_width_px, noise_threshold, peak_threshold,
                 peak_half_width_px, edge_px, filtered_out, corrected_out, peaks, run_start_px, run_lens,
                 row_first_run, centres_x, centres_y, dx, dy, windows, radius_px, refine_iterations, use_aperture,
                 aperture_radius_px, crowded_tolerance_px, out_lens, out_crowded, out_values, out_cut):
    """White correction, eq. (13) band-pass and peak detection in one pass over the frame.

    ``corrected = (raw - dark_level) * (gain * gain_step)`` (`detection.WhiteCorrection`: its
    16-bit ``gain_code``; a float32 gain with step 1 works too), ``filtered =
    corrected - boxcar mean`` over (2w+1)^2 px (reflected at the border like OpenCV's
    BORDER_REFLECT), zeroed where not above ``noise_threshold`` (`detection.bandpass`); peaks:
    pixels of ``filtered`` above ``peak_threshold`` equal to the maximum of their (2h+1)^2
    neighbourhood, at least ``max(edge_px, h)`` from the border (`detection.find_peaks`).

    The frame is read once; corrected rows live in a ring of 2w+2 rows, filtered rows in a ring
    of `band_ring_rows` rows (the peaks' and centroids' reads stay in the CPU cache and TLB;
    from a full 16 MB frame they missed both). The boxcar's column sums slide down the frame
    (one row added, one dropped; summed afresh every 64 rows and near the top and bottom, so
    float32 rounding cannot accumulate) and its row sums are built from runs of 1, 2, 4, 8,
    16 px (log2 passes, not 2w+1), added in the loop that writes the filtered row. Peaks are
    flagged per row by comparison with the per-column maxima of the rows around it
    (`_row_peaks`, vectorised).
    Writes [x, y] of the peaks (rows, then columns) into ``peaks`` while it has room and
    returns their number (call again with larger outputs when it exceeds the length of ``peaks``).
    ``filtered_out`` (H, W) float32 receives the band-passed frame, ``corrected_out`` (H, W)
    float32 the white-corrected one (locators that correlate micro-images need it); (0, 0):
    not kept.

    Centroids (`centroid_kernel`, same window arguments) of each peak are taken as soon as the
    rows its window covers are done, while they are still in the CPU cache (gathering them
    from the finished frame later missed the cache for most peaks): ``out_lens[k]`` is the lens
    owning the peak pixel (-1: none, no centroid) in the lens map given as runs of equal values
    along each row (`frame_pass.LensRowRuns`: ``run_start_px``, ``run_lens``, ``row_first_run``);
    ``out_values`` (5, W, capacity), ``out_cut`` (W, capacity) and ``out_crowded`` are as in
    `_peak_centroids`, with ``rel`` = peak pixel minus that lens's centre (``centres_x``,
    ``centres_y``). ``windows`` with no rows: peaks only.
    """
    height, width = raw.shape
    w = half_width_px
    size = 2 * w + 1
    ring = size + 1
    scale = np.float32(1.0 / (size * size))
    noise = np.float32(noise_threshold)
    zero = np.float32(0.0)
    dark = np.float32(dark_level)
    step_of_gain = np.float32(gain_step)
    keep_corrected = corrected_out.shape[0] > 0
    corrected = np.zeros((ring, width + ROW_PADDING), np.float32)
    vertical = np.zeros(width, np.float32)
    p2 = np.zeros(width, np.float32)
    p4 = np.zeros(width, np.float32)
    p8 = np.zeros(width, np.float32)
    p16 = np.zeros(width, np.float32)
    h = peak_half_width_px
    e = max(edge_px, h)
    span = width - 2 * e
    words = (span + 7) // 8
    flags = np.zeros(words * 8, np.uint8)
    flag_words = flags.view(np.uint64)
    column_max = np.empty(width, np.float32)
    around_max = np.empty(width, np.float32)
    threshold = np.float32(peak_threshold)
    capacity = peaks.shape[0]
    n_peaks = 0
    row_stride = width + ROW_PADDING
    step, r2, reach, counts, dx, dy, windows, values, weights, coverage = _centroid_setup(dx, dy, windows, row_stride)
    ring_rows, extension = band_ring_rows(reach, h)
    # row y at slot y % ring_rows; slots below `extension` also after the ring, so that the rows
    # of any centroid window are consecutive slots
    band = np.zeros((ring_rows + extension, row_stride), np.float32)
    flat = band.reshape(-1)
    keep_filtered = filtered_out.shape[0] > 0
    centroided = 0 if windows.shape[0] > 0 else capacity
    for y in range(-w, height):
        ahead = y + w
        # column sums of row y: those of row y - 1 plus the row corrected now (row y + w) minus
        # row y - w - 1, in the loop that corrects it; summed afresh where that is not possible
        sliding = not (y - w - 1 < 0 or y + w >= height or y % 64 == 0)
        if ahead < height:
            c = corrected[ahead % ring]
            source = raw[ahead]
            g = gain[ahead]
            if sliding:
                old = corrected[(y - w - 1) % ring]
                for x in range(width):
                    value = (np.float32(source[x]) - dark) * (np.float32(g[x]) * step_of_gain)
                    c[x] = value
                    vertical[x] += value - old[x]
            else:
                for x in range(width):
                    c[x] = (np.float32(source[x]) - dark) * (np.float32(g[x]) * step_of_gain)
            if keep_corrected:
                kept_row = corrected_out[ahead]
                for x in range(width):
                    kept_row[x] = c[x]
        if y < 0:
            continue
        if not sliding:
            first = corrected[_reflect(y - w, height) % ring]
            for x in range(width):
                vertical[x] = first[x]
            for i in range(-w + 1, w + 1):
                other = corrected[_reflect(y + i, height) % ring]
                for x in range(width):
                    vertical[x] += other[x]
        _doubling_sums(vertical, p2, p4, p8, p16, size)
        c = corrected[y % ring]
        slot = y % ring_rows
        target = band[slot]
        _bandpass_row(c, vertical, p2, p4, p8, p16, size, w, scale, noise, target)
        for k in range(2 * w):
            x = k if k < w else width - 2 * w + k
            total = zero
            for i in range(-w, w + 1):
                total += vertical[_reflect(x + i, width)]
            value = c[x] - total * scale
            target[x] = value if value > noise else zero
        if slot < extension:
            _copy_row(target, band[ring_rows + slot], width)
        if keep_filtered:
            _copy_row(target, filtered_out[y], width)
        yp = y - h
        if e <= yp < height - e:
            n_peaks = _row_peaks(band, ring_rows, width, yp, h, e, threshold, column_max, around_max, flags,
                                 flag_words, peaks, run_start_px, run_lens, row_first_run, out_lens, n_peaks)
        # rows up to y are final (all of them after the last): the peaks whose window they cover
        done_row = y if y < height - 1 else height + reach
        while centroided < min(n_peaks, capacity) and peaks[centroided, 1] + reach <= done_row:
            k = centroided
            centroided += 1
            lens = out_lens[k]  # (`_row_peaks` looked it up)
            out_crowded[k] = False
            if lens < 0:
                continue
            x0 = peaks[k, 0]
            y0 = peaks[k, 1]
            # the window's top row is at slot (y0 - reach) % ring_rows, its other rows follow it
            base = ((y0 - reach) % ring_rows + reach) * row_stride + x0
            _peak_centroids(flat, base, k, x0, y0, x0 - centres_x[lens], y0 - centres_y[lens], step, r2, counts, dx,
                            dy, windows, values, weights, coverage, radius_px, refine_iterations, use_aperture,
                            aperture_radius_px, crowded_tolerance_px, out_values, out_cut, out_crowded)
    return n_peaks


@njit(cache=True, nogil=True, fastmath=True, inline="always")
def _row_peaks(band, ring_rows, width, yp, h, e, threshold, column_max, around_max, flags, flag_words, peaks,
               run_start_px, run_lens, row_first_run, out_lens, n_peaks):
    """`frame_kernel`'s peaks of row ``yp`` (rows ``yp - h .. yp + h`` of the ring ``band`` done): new count.

    A peak is above ``threshold`` and at least every pixel of its (2h+1)^2 neighbourhood: the
    maximum over the rows first (per column), then over the columns, all without branches;
    only the few flagged pixels are visited one by one. Each peak's lens goes to ``out_lens``,
    from the row's runs of the lens map walked left to right with the peaks (sequential reads;
    looking it up in a 16 MB (H, W) map missed the cache for most peaks, ~12 % of the pass).
    """
    span = width - 2 * e
    capacity = peaks.shape[0]
    low = e - h
    n = span + 2 * h
    # views indexed by the loop variable alone (see `_bandpass_row`); float32 maxima first, one
    # pass writes the flags (byte-wise read-modify-write passes measured slower)
    first = band[(yp - h) % ring_rows][low:low + n]
    second = band[(yp - h + 1) % ring_rows][low:low + n]
    for x in range(n):
        column_max[x] = max(first[x], second[x])
    for yy in range(yp - h + 2, yp + h + 1):
        row = band[yy % ring_rows][low:low + n]
        for x in range(n):
            column_max[x] = max(column_max[x], row[x])
    left = column_max[0:span]
    right = column_max[1:1 + span]
    for x in range(span):
        around_max[x] = max(left[x], right[x])
    for i in range(2, 2 * h + 1):
        around = column_max[i:i + span]
        for x in range(span):
            around_max[x] = max(around_max[x], around[x])
    centre = band[yp % ring_rows][e:e + span]
    for x in range(span):
        flags[x] = (centre[x] > threshold) & (centre[x] >= around_max[x])
    run = row_first_run[yp]
    last_run = row_first_run[yp + 1] - 1
    for word in range(flag_words.size):
        if flag_words[word] == 0:
            continue
        for x in range(word * 8, min(word * 8 + 8, span)):
            if flags[x]:
                if n_peaks < capacity:
                    peaks[n_peaks, 0] = x + e
                    peaks[n_peaks, 1] = yp
                    while run < last_run and run_start_px[run + 1] <= x + e:
                        run += 1
                    out_lens[n_peaks] = run_lens[run]
                n_peaks += 1
    return n_peaks


@njit(cache=True, nogil=True)
def usable_images_kernel(lens, x, y, mass, kept, cut, crowded, centres_x, centres_y, usable_radius_px,
                         min_kept_fraction, particle_radius_px, reject_cut, out_xy, out_mass, out_lens, out_cut):
    """The frame pass's centroids that are usable particle images, compacted into the outputs.

    A peak with a lens (``lens`` >= 0) is kept when its centroid lies within
    ``usable_radius_px`` of the lens centre, its mass is positive and (``min_kept_fraction`` >
    0) its aperture-symmetric window kept at least that fraction of the mass. Its cut flag is
    ``cut`` (``particle_radius_px`` < 0), else ``distance + particle_radius_px > usable``;
    ``reject_cut`` drops the cut ones. Returns (kept, peaks with a lens, crowded ones of
    those). Outputs need room for every peak.
    """
    n = 0
    on_table = 0
    n_crowded = 0
    for k in range(lens.size):
        lens_k = lens[k]
        if lens_k < 0:
            continue
        on_table += 1
        n_crowded += crowded[k]
        ex = x[k] - centres_x[lens_k]
        ey = y[k] - centres_y[lens_k]
        distance = math.sqrt(ex * ex + ey * ey)  # (libm's hypot: a call per peak)
        if not (distance <= usable_radius_px and mass[k] > 0):
            continue
        if min_kept_fraction > 0 and not kept[k] >= min_kept_fraction:
            continue
        cut_k = cut[k] if particle_radius_px < 0 else distance + particle_radius_px > usable_radius_px
        if reject_cut and cut_k:
            continue
        out_xy[n, 0] = x[k]
        out_xy[n, 1] = y[k]
        out_mass[n] = mass[k]
        out_lens[n] = lens_k
        out_cut[n] = cut_k
        n += 1
    return n, on_table, n_crowded


def warm_up() -> None:
    """Compile (or load from the cache) every kernel of the frame pass for the argument types it uses."""
    one_i = np.array([8], np.int64)
    one_f = np.zeros(1)
    dx = np.array([0.0, 1.0])
    for image_dtype in (np.float32, np.float64):
        centroid_kernel(np.zeros(256, image_dtype), 16, one_i, one_i, one_f, one_f, dx, dx, np.ones((1, 2, 2)),
                        np.ones(1), 1, True, 5.0, np.zeros((5, 1, 1)), np.zeros((1, 1), np.bool_))
    for dtype in (np.uint8, np.uint16, np.float32):
        raw = np.zeros((16, 16), dtype)
        plane = np.zeros((16, 16), np.float32)
        frame_kernel(raw, np.zeros((16, 16), np.uint16), 1.0, 0.0, 3, 0.0, 0.05, 1, 4, np.empty_like(plane), plane,
                     np.empty((4, 2), np.int64), np.zeros(16, np.int64), np.full(16, -1, np.int64),
                     np.arange(17, dtype=np.int64), one_f, one_f, dx, dx, np.ones((1, 2, 2)), np.ones(1), 1, True,
                     5.0, 0.2, np.empty(4, np.int64), np.empty(4, np.bool_), np.empty((5, 1, 4)),
                     np.empty((1, 4), np.bool_))
    flags = np.zeros(1, np.bool_)
    usable_images_kernel(np.zeros(1, np.int64), one_f, one_f, one_f, one_f, flags, flags, one_f, one_f, 1.0, 0.3,
                         -1.0, False, np.empty((1, 2)), np.empty(1), np.empty(1, np.int64), np.empty(1, np.bool_))
