"""Large flat-topped particle images: their peak moved to the centre of a coarser detector (issue #15).

The eq. (13) band-pass subtracts a 7 x 7 boxcar mean: a spot of radius ~2-4 px with a flat top
(a defocus disc, a ring, a near particle's large image at v 2-3) is hollowed by it, its band-passed
maximum lies on its inner rim, and the centroid window around that rim peak is pulled to one side
(ground truth, family camera 4, defocus discs: isolated spots of rho 1.5-2 px 0.21 px rms, of rho
2-2.5 px 0.67 px, against 0.05 and 0.08 px for the Gaussian camera 0; at v < 3 only 20 % of its
peaks lay within 1 px of the spot centre, 92 % on camera 0). A coarse detector, the difference of a
5 x 5 mean and the (non-negative) 15 x 15 mean around it, peaks at the centre of such spots.

Scale selection per band-pass peak p (value ``v0``): q is the pixel of the largest coarse response
D within `REACH_PX` of p in p's micro-image; where D(q) exceeds `COARSE_THRESHOLD`, q is the
maximum of D over its (2 `NMS_HALF_PX` + 1)^2 neighbourhood, ``v0 < ratio * D(q)`` and no pixel
within `REACH_PX` of q has a band-passed value of ``ratio * D(q)`` or more (no sharp spot there
that explains the coarse response: crowded micro-images), the spot is large for the band-pass (a
sharp spot's band-pass peak is ~8 times its coarse response, a hollowed disc's ~1): its peak moves
to q and its centroids are taken again there, in the same windows on the same band-passed values.
Sharp spots, the most, are left as they are: their resolution in crowded micro-images is the
band-pass's.

What still fails (issue #15, family cameras 4 and 6, v 2-3, joint-ls2 at 1000 particles/frame): spots of
radius 3.4-3.6 px leave 2-3 band-pass peaks each; those moved here land within ~1 px of the true spot
centre, but their centroid on the hollowed band-pass then lies 1.8-1.9 px off. Tried and not kept (over
family cameras 0-7, located median / worst 0.916 / 0.841 before): the moved spot placed by a parabola
through D at q and its four neighbours (more views within 0.5 px at v 2-4, fewer at v >= 4; 0.911 / 0.827,
worst ghosts 0.039 -> 0.058), `REACH_PX` 3.5 (0.915 / 0.840), and dropping the unmoved peaks within 3-4 px
of a moved one in its lens (0.917 / 0.839, v 2-3 unchanged).

`recentre_kernel` works from the white-corrected frame, only around the peaks (box sums of a
~25 x 25 px patch; peaks that cannot pass, by the bound D <= the largest 5 x 5 mean over the
disc, are skipped after ~300 additions); `recentre` is the entry point, ``compiled=False`` its
numpy reference (no such shortcut: the bound is exact).
"""
from __future__ import annotations

import numpy as np
from numba import njit

from plen_locate.etc.detection import _centroid_setup, _peak_centroids, centroids_in_windows

#: half widths (px) of the coarse detector's inner and outer box means
INNER_HALF_PX = 2
OUTER_HALF_PX = 7
#: the coarse maximum is looked for this far (px) from the band-pass peak
REACH_PX = 2.5
#: the coarse maximum must be the largest of its (2 h + 1)^2 neighbourhood
NMS_HALF_PX = 2
#: least coarse response (fraction of the white level; the band-pass peak threshold is 0.05)
COARSE_THRESHOLD = 0.01
#: reach (px) of the coarse maxima around a peak
REACH_CEIL_PX = int(np.ceil(REACH_PX))


def _disc_offsets() -> np.ndarray:
    r = int(np.ceil(REACH_PX))
    dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
    keep = dx ** 2 + dy ** 2 <= REACH_PX ** 2 + 1e-9
    # rows, then columns: the first of equal maxima wins, in both implementations
    return np.ascontiguousarray(np.column_stack([dx[keep], dy[keep]]).astype(np.int64))


DISC_OFFSETS = _disc_offsets()


@njit(cache=True, inline="always")
def _box(s, stride, cx, cy, h):
    """Sum of the (2h+1)^2 box at patch pixel (cx, cy) from the prefix sums ``s`` (row stride ``stride``)."""
    x0, x1, y0, y1 = cx - h, cx + h + 1, cy - h, cy + h + 1
    return s[y1 * stride + x1] - s[y0 * stride + x1] - s[y1 * stride + x0] + s[y0 * stride + x0]


@njit(cache=True, inline="always")
def _coarse(s, stride, cx, cy):
    inner = _box(s, stride, cx, cy, INNER_HALF_PX) / ((2 * INNER_HALF_PX + 1) ** 2)
    outer = _box(s, stride, cx, cy, OUTER_HALF_PX) / ((2 * OUTER_HALF_PX + 1) ** 2)
    return inner - max(outer, 0.0)


@njit(cache=True, nogil=True)
def recentre_kernel(corrected, gain, pixel_lens, peaks, lens, n, half_width_px, noise_threshold, ratio, disc, centres_x,
                    centres_y, dx, dy, windows, radius_px, refine_iterations, use_aperture, aperture_radius_px,
                    out_values, out_cut, out_crowded):
    """Move the large spots' peaks among ``peaks[:n]`` ([x, y]) to their coarse maxima; returns how many moved.

    ``corrected`` (H, W) float32 is the white-corrected frame, ``gain`` (H, W) its gain (0: not
    in a micro-image), ``pixel_lens`` (H, W) the lens of each pixel; ``lens`` the peaks' lenses
    (-1: none, left alone). A moved peak's ``peaks`` row, its centroid columns of ``out_values``
    (5, W, K) and ``out_cut`` (W, K) (as `detection.centroid_kernel`, on band-passed values
    rebuilt from ``corrected``: minus the (2 ``half_width_px`` + 1)^2 mean, zeroed at or below
    ``noise_threshold``)
    are rewritten and ``out_crowded`` cleared. ``disc`` (D, 2): the offsets within `REACH_PX`.
    """
    height, width = corrected.shape
    cr = 0
    for j in range(dx.size):
        cr = max(cr, abs(int(dx[j])), abs(int(dy[j])))
    bw = half_width_px
    # the patch holds the coarse maxima's neighbourhoods with their outer boxes, and the centroid windows
    p = REACH_CEIL_PX + max(NMS_HALF_PX + OUTER_HALF_PX, cr + bw)
    side = 2 * p + 1
    stride = side + 1
    s = np.zeros(stride * stride)
    local_side = 2 * cr + 1
    local = np.zeros(local_side * local_side, np.float32)
    step, r2, reach, counts, dx32, dy32, windows32, values, weights, coverage = _centroid_setup(dx, dy, windows,
                                                                                               local_side)
    margin = p + 1
    reach_disc = REACH_CEIL_PX
    n_rows = 2 * reach_disc + 1
    n_columns = n_rows + 2 * INNER_HALF_PX
    columns = np.empty((n_rows, n_columns))
    bp_area = (2 * bw + 1) ** 2
    moved = 0
    for k in range(n):
        lk = lens[k]
        if lk < 0:
            continue
        x0 = peaks[k, 0]
        y0 = peaks[k, 1]
        if x0 < margin or y0 < margin or x0 >= width - margin or y0 >= height - margin:
            continue
        # the band-pass peak value and the bound of the coarse response, directly
        total = 0.0
        for yy in range(y0 - bw, y0 + bw + 1):
            for xx in range(x0 - bw, x0 + bw + 1):
                total += corrected[yy, xx]
        v0 = corrected[y0, x0] - total / bp_area
        # D <= the inner mean (the outer one is taken >= 0): the largest inner mean over the disc bounds it;
        # inner sums from column sums of (2 h + 1) rows, slid down the disc's rows
        h = INNER_HALF_PX
        for c in range(n_columns):
            xx = x0 - reach_disc - h + c
            total = 0.0
            for yy in range(y0 - reach_disc - h, y0 - reach_disc + h + 1):
                total += corrected[yy, xx]
            columns[0, c] = total
            for r in range(1, n_rows):
                total += corrected[y0 - reach_disc + h + r, xx] - corrected[y0 - reach_disc - h - 1 + r, xx]
                columns[r, c] = total
        bound = -np.inf
        for d in range(disc.shape[0]):
            r = disc[d, 1] + reach_disc
            c0 = disc[d, 0] + reach_disc
            inner = 0.0
            for c in range(c0, c0 + 2 * h + 1):
                inner += columns[r, c]
            bound = max(bound, inner)
        bound /= (2 * h + 1) ** 2
        if not (v0 < ratio * bound and bound > COARSE_THRESHOLD):
            continue
        # prefix sums of the patch (float64)
        for i in range(side):
            row = 0.0
            for jx in range(side):
                row += corrected[y0 - p + i, x0 - p + jx]
                s[(i + 1) * stride + jx + 1] = s[i * stride + jx + 1] + row
        best = -1
        best_value = 0.0
        for d in range(disc.shape[0]):
            qx = x0 + disc[d, 0]
            qy = y0 + disc[d, 1]
            if gain[qy, qx] <= 0 or pixel_lens[qy, qx] != lk:
                continue
            value = _coarse(s, stride, qx - x0 + p, qy - y0 + p)
            if best < 0 or value > best_value:
                best = d
                best_value = value
        if best < 0 or not (best_value > COARSE_THRESHOLD and v0 < ratio * best_value):
            continue
        qx = x0 + disc[best, 0]
        qy = y0 + disc[best, 1]
        if qx == x0 and qy == y0:
            continue
        is_max = True
        for ny in range(qy - NMS_HALF_PX, qy + NMS_HALF_PX + 1):
            for nx in range(qx - NMS_HALF_PX, qx + NMS_HALF_PX + 1):
                if gain[ny, nx] > 0 and _coarse(s, stride, nx - x0 + p, ny - y0 + p) > best_value:
                    is_max = False
        # a sharp spot within the reach of q explains the coarse response there (a crowded micro-image)
        for d in range(disc.shape[0]):
            rx = qx + disc[d, 0]
            ry = qy + disc[d, 1]
            sharp = corrected[ry, rx] - _box(s, stride, rx - x0 + p, ry - y0 + p, bw) / bp_area
            if sharp >= ratio * best_value:
                is_max = False
        if not is_max:
            continue
        # band-passed values of the centroid windows around q
        for i in range(local_side):
            for jx in range(local_side):
                cx = qx - cr + jx - x0 + p
                cy = qy - cr + i - y0 + p
                value = corrected[qy - cr + i, qx - cr + jx] - _box(s, stride, cx, cy, bw) / bp_area
                local[i * local_side + jx] = np.float32(value) if value > noise_threshold else np.float32(0.0)
        base = cr * local_side + cr
        _peak_centroids(local, base, k, qx, qy, qx - centres_x[lk], qy - centres_y[lk], step, r2, counts, dx32, dy32,
                        windows32, values, weights, coverage, radius_px, refine_iterations, use_aperture,
                        aperture_radius_px, 0.0, out_values, out_cut, out_crowded)
        out_crowded[k] = False
        peaks[k, 0] = qx
        peaks[k, 1] = qy
        moved += 1
    return moved


def recentre(corrected: np.ndarray, gain: np.ndarray, pixel_lens: np.ndarray, peaks: np.ndarray, lens: np.ndarray,
             half_width_px: int, noise_threshold: float, ratio: float, centres_px: np.ndarray, windows,
             aperture_radius_px: float, out_values: np.ndarray, out_cut: np.ndarray, out_crowded: np.ndarray, *,
             compiled: bool = True) -> int:
    """`recentre_kernel` on ``peaks`` (K, 2) [x, y] in place (and the centroid outputs); returns how many moved.

    ``windows`` is the frame pass's `detection.WindowSet`; ``compiled=False``: the numpy
    reference (box sums of one integral image of the frame, `detection.centroids_in_windows`).
    """
    n = peaks.shape[0]
    if n == 0 or ratio <= 0:
        return 0
    centres_x = np.ascontiguousarray(centres_px[:, 0], dtype=np.float64)
    centres_y = np.ascontiguousarray(centres_px[:, 1], dtype=np.float64)
    if compiled:
        return recentre_kernel(corrected, gain, pixel_lens, peaks, lens, n, int(half_width_px), float(noise_threshold),
                               float(ratio),
                               DISC_OFFSETS, centres_x, centres_y, windows.dx, windows.dy, windows.table,
                               windows.radius_px, windows.refine_iterations, aperture_radius_px > 0,
                               float(aperture_radius_px), out_values, out_cut, out_crowded)
    height, width = corrected.shape
    integral = np.zeros((height + 1, width + 1))
    integral[1:, 1:] = np.cumsum(np.cumsum(corrected.astype(np.float64), axis=0), axis=1)

    def box(x, y, h):
        return (integral[y + h + 1, x + h + 1] - integral[y - h, x + h + 1] - integral[y + h + 1, x - h]
                + integral[y - h, x - h])

    def coarse(x, y):
        return box(x, y, INNER_HALF_PX) / (2 * INNER_HALF_PX + 1) ** 2 - max(
            box(x, y, OUTER_HALF_PX) / (2 * OUTER_HALF_PX + 1) ** 2, 0.0)

    bw = int(half_width_px)
    reach = int(np.max(np.abs(np.concatenate([windows.dx, windows.dy]))))
    margin = REACH_CEIL_PX + max(NMS_HALF_PX + OUTER_HALF_PX, reach + bw) + 1
    moves = []
    for k in range(n):
        x0, y0 = int(peaks[k, 0]), int(peaks[k, 1])
        if lens[k] < 0 or not (margin <= x0 < width - margin and margin <= y0 < height - margin):
            continue
        v0 = corrected[y0, x0] - box(x0, y0, bw) / (2 * bw + 1) ** 2
        best, best_value = None, 0.0
        for ox, oy in DISC_OFFSETS:
            qx, qy = x0 + ox, y0 + oy
            if gain[qy, qx] <= 0 or pixel_lens[qy, qx] != lens[k]:
                continue
            value = coarse(qx, qy)
            if best is None or value > best_value:
                best, best_value = (qx, qy), value
        if best is None or not (best_value > COARSE_THRESHOLD and v0 < ratio * best_value) or best == (x0, y0):
            continue
        qx, qy = best
        hn = NMS_HALF_PX
        if any(gain[ny, nx] > 0 and coarse(nx, ny) > best_value
               for ny in range(qy - hn, qy + hn + 1) for nx in range(qx - hn, qx + hn + 1)):
            continue
        if any(corrected[qy + oy, qx + ox] - box(qx + ox, qy + oy, bw) / (2 * bw + 1) ** 2 >= ratio * best_value
               for ox, oy in DISC_OFFSETS):
            continue
        moves.append((k, qx, qy))
    if not moves:
        return 0
    rows = np.array([m[0] for m in moves])
    q = np.array([(m[1], m[2]) for m in moves], dtype=np.int64)
    # the band-passed values (`detection.bandpass` without cv2: the same box sums, float32 values)
    box7 = np.zeros_like(corrected, dtype=np.float64)
    ys, xs = np.mgrid[bw:height - bw, bw:width - bw]
    box7[bw:height - bw, bw:width - bw] = box(xs, ys, bw)
    band = (corrected - box7 / (2 * bw + 1) ** 2).astype(np.float32)
    band[band <= np.float32(noise_threshold)] = 0.0
    lens_q = np.asarray(lens)[rows]
    found = centroids_in_windows(windows, band, q, centres_px[lens_q], aperture_radius_px
                                 if aperture_radius_px > 0 else None)
    for w, c in enumerate(found):
        out_values[0, w, rows], out_values[1, w, rows] = c.xy_px[:, 0], c.xy_px[:, 1]
        out_values[2, w, rows], out_values[3, w, rows], out_values[4, w, rows] = c.mass, c.size_px, c.kept_fraction
        out_cut[w, rows] = c.cut
    out_crowded[rows] = False
    peaks[rows] = q
    return len(moves)


def warm_up() -> None:
    """Compile (or load from the cache) the kernel for the argument types the frame pass uses."""
    plane = np.zeros((32, 32), np.float32)
    dx = np.array([0.0, 1.0])
    recentre_kernel(plane, np.zeros((32, 32), np.uint16), np.zeros((32, 32), np.int32), np.full((1, 2), 16, np.int64),
                    np.zeros(1, np.int64), 1, 3, 0.0, 2.0, DISC_OFFSETS, np.zeros(1), np.zeros(1), dx, dx,
                    np.ones((1, 2, 2)), np.ones(1), 1, True, 5.0, np.zeros((5, 1, 1)), np.zeros((1, 1), np.bool_),
                    np.zeros(1, np.bool_))
