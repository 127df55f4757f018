"""Deblended particle-image centroids from a first pass's 3D estimates (issue #15).

Why: at 1000 particles per frame most micro-images hold several particle images, and many
overlap. Ground truth on family camera 4 (defocus discs), 1000 particles, one frame
(``bench_etc_accuracy --stages --noise-free``): the detected centroid is 0.097 px (median) /
0.80 px (95 %) from the noise-free spot centroid, and 0.095 / 0.81 px on the same particles
rendered without any noise: the scatter is not noise. Views whose nearest other spot of the
micro-image stays 1 px beyond both spots' edges are within 0.13 px (95 %), the others 0.85 px;
half of the neighbours of the views more than 0.3 px off have no peak of their own (blended into
one peak). An intensity centroid adds the neighbour's light to its own and is pulled towards it.
With every detected image on its noise-free centroid (``--ceiling``) camera 4 gives located
0.817 -> 0.893, ghosts 0.050 -> 0.006, Z95 1.59 -> 0.71 mm.

Method: the first pass's estimates predict where each particle images in every lens (of all
types, `completion.predicted_views`). A prediction within ``own_px`` of a detected image of its
lens is that image's own; the others mark particles that the frame pass did not resolve, hidden
in a neighbour's light. Each image's centroid is then taken again in the band-passed frame with
its pixels' light shared among the spots of its micro-image (its own, the other detected
images, the hidden predictions) in proportion to a Gaussian of ``sigma_px`` around each,
scaled by the band-passed value at its centre (one expectation-maximisation step per
iteration: the images move, the hidden predictions stay). Isolated images keep their centroid;
an image whose centroid would move farther than ``max_shift_px`` keeps it too. The second pass
of the 3D stages then runs on the deblended centroids.

Measured (``bench_etc_accuracy --cameras 8 --densities 1000 --frames 1 --methods joint-ls2
joint-ls2-db``), median / worst over the family, joint-ls2 -> with deblend: located 0.910 / 0.817
-> 0.913 / 0.828, ghosts 0.022 / 0.050 -> 0.014 / 0.038, X95 0.034 / 0.062 -> 0.021 / 0.050 mm,
Y95 0.026 / 0.057 -> 0.018 / 0.055 mm, Z95 0.783 / 1.585 -> 0.572 / 1.582 mm; the worst camera
(4, defocus discs) gains least (its hidden predictions are the least accurate). ``sigma_px``
0.6 / 0.8 / 1.2 on cameras 0 and 4: Z95 0.481 / 0.461 / 0.655 and 1.568 / 1.582 / 1.634 mm.
At 4000 particles per frame (same command, ``--densities 4000``, cameras 0-3 and 4-7 in two runs):
located 0.685 / 0.483 -> 0.709 / 0.489, ghosts 0.049 / 0.133 -> 0.047 / 0.131, Z95 1.974 / 2.467 ->
1.872 / 2.377 mm. CPU (thread time, family camera 7, 2048x2048, 1000 particles, 3 frames x 2 rounds
alternating, load ~5): joint-ls2 146.5 ms per frame (frame pass 43.5, 3D stages 100.4), with
deblend 295.4 ms (3D stages twice 205.4, deblend 40.5). A second deblend round (predictions from
the deblended pass) on cameras 4 and 0: Z95 1.582 -> 1.424 and 0.461 -> 0.511 mm, ghosts 0.038 ->
0.036 and 0.014 -> 0.018: not kept.
With the true spot positions in place of the first pass's predictions (a ground-truth probe),
camera 4 gave ghosts 0.029 and Z95 0.99 mm: better predictions are what would help there.

`deblend` is the entry point, ``compiled=False`` its plain python reference.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from plen_locate.etc.lenses import lens_runs

#: a prediction this close (px) to a detected image of its lens is that image's own particle
OWN_PX = 0.6
#: spots closer than this (px) share light
REACH_PX = 6.0
#: expectation-maximisation steps
ITERATIONS = 3
#: an image whose deblended centroid moves farther (px) keeps the frame pass's
MAX_SHIFT_PX = 0.7


def deblend(filtered: np.ndarray, pixel_lens: np.ndarray, xy_px: np.ndarray, lens: np.ndarray,
            predicted_xy_px: np.ndarray, predicted_lens: np.ndarray, n_lenses: int, *, own_px: float,
            reach_px: float, sigma_px: float, radius_px: float, iterations: int, max_shift_px: float,
            compiled: bool = True) -> tuple[np.ndarray, int, int]:
    """Centroids of particle images with their neighbours' light shared out (see the module doc).

    Parameters
    ----------
    filtered : (H, W) float32
        Band-passed frame, [row=y, col=x] (`FramePass`'s ``filtered_out``).
    pixel_lens : (H, W) int
        Lens owning each pixel, -1 for none.
    xy_px : (K, 2) float64 [x, y], lens : (K,) int
        The frame pass's particle images and their lenses.
    predicted_xy_px : (P, 2) float64 [x, y], predicted_lens : (P,) int
        Where the first pass's estimates image, and in which lens.
    n_lenses : int
    own_px : float
        A prediction this close to an image of its lens is that image's own (px).
    reach_px : float
        Spots this far apart (px) share light.
    sigma_px : float
        Width of the Gaussian that shares each pixel's light (px).
    radius_px : float
        Centroid window radius (px; soft edge of 0.5 px beyond).
    iterations : int
    max_shift_px : float
    compiled : bool
        False: the plain python reference.

    Returns
    -------
    xy_px : (K, 2) float64
        Deblended centroids (a copy).
    n_moved : int
        Images whose centroid was taken again.
    n_hidden : int
        Predictions used as hidden spots.
    """
    xy_px = np.ascontiguousarray(xy_px, dtype=np.float64).reshape(-1, 2)
    lens = np.ascontiguousarray(lens, dtype=np.int64)
    predicted_xy_px = np.ascontiguousarray(predicted_xy_px, dtype=np.float64).reshape(-1, 2)
    predicted_lens = np.ascontiguousarray(predicted_lens, dtype=np.int64)
    k = xy_px.shape[0]
    # components: the images (they move), then the predictions (fixed); grouped by lens
    spots = np.concatenate([xy_px, predicted_xy_px])
    spot_lens = np.concatenate([lens, predicted_lens])
    runs = lens_runs(spot_lens, int(n_lenses))
    out = xy_px.copy()
    if k == 0:
        return out, 0, 0
    args = (filtered, pixel_lens, spots, spot_lens, k, runs.order, runs.start, runs.count, float(own_px),
            float(reach_px), float(sigma_px), float(radius_px), int(iterations), float(max_shift_px), out)
    n_moved, n_hidden = (deblend_kernel if compiled else deblend_reference)(*args)
    return out, int(n_moved), int(n_hidden)


def predicted_spots(optics, xy_px: np.ndarray, xi_mm: np.ndarray, radius_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Where joint estimates (image-space ``xy_px`` (G, 2), ``xi_mm`` (G,) = z' - B_L) image in the lenses of
    every type within ``radius_px`` of the lens centre: ((P, 2) [x, y] px, (P,) lens)."""
    from plen_locate.etc.completion import _predicted_views

    points, lenses = [np.zeros((0, 2))], [np.zeros(0, np.int64)]
    for t in range(optics.mla_sensor_distance_mm.size):
        depth = np.maximum(optics.virtual_depth(xi_mm, t), 1.0)  # as `joint.complete_all_types`
        _, lens, x, y, _, _ = _predicted_views(optics.graph, xy_px, depth, np.full(xy_px.shape[0], t, np.int64),
                                               radius_px, radius_px)
        points.append(np.column_stack([x, y]))
        lenses.append(lens)
    return np.concatenate(points), np.concatenate(lenses)


def _components(spots, k, order, start, count, lens_index, own_px, reach_px):
    """Per image of one lens: its neighbour components (images and hidden predictions); python lists."""
    members = [int(order[start[lens_index] + i]) for i in range(count[lens_index])]
    images = [m for m in members if m < k]
    hidden = []
    for p in members:
        if p < k:
            continue
        near = min((np.hypot(*(spots[p] - spots[i])) for i in images), default=np.inf)
        if near > own_px:
            hidden.append(p)
    out = {}
    for i in images:
        out[i] = [j for j in images + hidden if j != i and np.hypot(*(spots[j] - spots[i])) < reach_px]
    return out, len(hidden)


def deblend_reference(filtered, pixel_lens, spots, spot_lens, k, order, start, count, own_px, reach_px, sigma_px,
                      radius_px, iterations, max_shift_px, out):
    """`deblend_kernel` in plain python (same arguments and outputs)."""
    centre = spots.copy()
    height, width = filtered.shape
    amplitude = np.array([max(float(filtered[min(max(int(np.rint(y)), 0), height - 1),
                                             min(max(int(np.rint(x)), 0), width - 1)]), 1e-9) for x, y in spots])
    neighbours = {}
    n_hidden = 0
    for lens_index in np.unique(spot_lens[:k]):
        found, hidden = _components(spots, k, order, start, count, int(lens_index), own_px, reach_px)
        neighbours.update(found)
        n_hidden += hidden
    moving = [i for i in range(k) if neighbours.get(i)]
    reach = int(np.ceil(radius_px + 0.5))
    inverse = 0.5 / sigma_px ** 2
    for _ in range(iterations):
        new = centre.copy()
        for i in moving:
            x0, y0 = int(np.rint(centre[i, 0])), int(np.rint(centre[i, 1]))
            if min(x0, y0) - reach < 0 or x0 + reach >= filtered.shape[1] or y0 + reach >= filtered.shape[0]:
                continue
            py, px = np.mgrid[y0 - reach:y0 + reach + 1, x0 - reach:x0 + reach + 1]
            values = filtered[py, px].astype(np.float64)
            r2 = (px - centre[i, 0]) ** 2 + (py - centre[i, 1]) ** 2
            window = np.clip(radius_px + 0.5 - np.sqrt(r2), 0.0, 1.0)
            use = (pixel_lens[py, px] == spot_lens[i]) & (values > 0) & (window > 0)
            own = amplitude[i] * np.exp(-r2 * inverse)
            total = own.copy()
            for j in neighbours[i]:
                total += amplitude[j] * np.exp(-((px - centre[j, 0]) ** 2 + (py - centre[j, 1]) ** 2) * inverse)
            weight = np.where(use, window * values * own / total, 0.0)
            if weight.sum() > 0:
                new[i] = (weight * px).sum() / weight.sum(), (weight * py).sum() / weight.sum()
        centre = new
    n_moved = 0
    for i in moving:
        if np.hypot(*(centre[i] - spots[i])) <= max_shift_px:
            out[i] = centre[i]
            n_moved += 1
    return n_moved, n_hidden


@njit(cache=True, nogil=True, fastmath=True)
def deblend_kernel(filtered, pixel_lens, spots, spot_lens, k, order, start, count, own_px, reach_px, sigma_px,
                   radius_px, iterations, max_shift_px, out):
    """Compiled `deblend_reference`: returns (images moved, hidden predictions used); writes ``out`` (K, 2).

    An image shares light with at most 32 neighbour spots (the nearest in lens order; the reference has no
    limit: micro-images hold far fewer within ``reach_px`` at the densities of issue #15)."""
    n = spots.shape[0]
    height, width = filtered.shape
    amplitude = np.empty(n)
    for s in range(n):
        row = min(max(int(np.rint(spots[s, 1])), 0), height - 1)
        col = min(max(int(np.rint(spots[s, 0])), 0), width - 1)
        amplitude[s] = max(np.float64(filtered[row, col]), 1e-9)
    # neighbour lists (CSR) of the images, over the components of their lens
    hidden = np.zeros(n, np.bool_)
    n_hidden = 0
    first = np.zeros(k + 1, np.int64)
    capacity = 16 * k + 16
    neighbour = np.empty(capacity, np.int64)
    size = np.zeros(k, np.int64)
    lists = np.full((k, 32), -1, np.int64)
    own2 = own_px * own_px
    reach2 = reach_px * reach_px
    for lens_index in range(start.size):
        c = count[lens_index]
        if c < 2:
            continue
        s0 = start[lens_index]
        for a in range(c):
            p = order[s0 + a]
            if p < k:
                continue
            near = np.inf
            for b in range(c):
                i = order[s0 + b]
                if i < k:
                    d2 = (spots[p, 0] - spots[i, 0]) ** 2 + (spots[p, 1] - spots[i, 1]) ** 2
                    near = min(near, d2)
            if near > own2:
                hidden[p] = True
                n_hidden += 1
        for a in range(c):
            i = order[s0 + a]
            if i >= k:
                continue
            for b in range(c):
                j = order[s0 + b]
                if j == i or (j >= k and not hidden[j]):
                    continue
                d2 = (spots[j, 0] - spots[i, 0]) ** 2 + (spots[j, 1] - spots[i, 1]) ** 2
                if d2 < reach2 and size[i] < 32:
                    lists[i, size[i]] = j
                    size[i] += 1
    total_links = 0
    for i in range(k):
        first[i] = total_links
        total_links += size[i]
    first[k] = total_links
    if total_links > capacity:
        neighbour = np.empty(total_links, np.int64)
    for i in range(k):
        for t in range(size[i]):
            neighbour[first[i] + t] = lists[i, t]
    centre = spots.copy()
    new = spots[:k].copy()
    reach = int(np.ceil(radius_px + 0.5))
    soft = radius_px + 0.5
    inverse = 0.5 / (sigma_px * sigma_px)
    for _ in range(iterations):
        for i in range(k):
            if size[i] == 0:
                continue
            x0 = int(np.rint(centre[i, 0]))
            y0 = int(np.rint(centre[i, 1]))
            if x0 - reach < 0 or y0 - reach < 0 or x0 + reach >= width or y0 + reach >= height:
                continue
            s = 0.0
            sx = 0.0
            sy = 0.0
            own_lens = spot_lens[i]
            for py in range(y0 - reach, y0 + reach + 1):
                for px in range(x0 - reach, x0 + reach + 1):
                    if pixel_lens[py, px] != own_lens:
                        continue
                    value = np.float64(filtered[py, px])
                    if value <= 0.0:
                        continue
                    ex = px - centre[i, 0]
                    ey = py - centre[i, 1]
                    r2 = ex * ex + ey * ey
                    window = min(max(soft - np.sqrt(r2), 0.0), 1.0)
                    if window <= 0.0:
                        continue
                    own = amplitude[i] * np.exp(-r2 * inverse)
                    total = own
                    for t in range(first[i], first[i + 1]):
                        j = neighbour[t]
                        fx = px - centre[j, 0]
                        fy = py - centre[j, 1]
                        total += amplitude[j] * np.exp(-(fx * fx + fy * fy) * inverse)
                    weight = window * value * own / total
                    s += weight
                    sx += weight * px
                    sy += weight * py
            if s > 0.0:
                new[i, 0] = sx / s
                new[i, 1] = sy / s
            else:
                new[i, 0] = centre[i, 0]
                new[i, 1] = centre[i, 1]
        for i in range(k):
            if size[i] > 0:
                centre[i, 0] = new[i, 0]
                centre[i, 1] = new[i, 1]
    n_moved = 0
    limit = max_shift_px * max_shift_px
    for i in range(k):
        if size[i] == 0:
            continue
        d2 = (centre[i, 0] - spots[i, 0]) ** 2 + (centre[i, 1] - spots[i, 1]) ** 2
        if d2 <= limit:
            out[i, 0] = centre[i, 0]
            out[i, 1] = centre[i, 1]
            n_moved += 1
    return n_moved, n_hidden


def warm_up() -> None:
    """Compile (or load from the cache) `deblend_kernel` for the argument types it uses."""
    filtered = np.zeros((16, 16), np.float32)
    deblend(filtered, np.zeros((16, 16), np.int32), np.array([[8.0, 8.0]]), np.zeros(1, np.int64),
            np.array([[9.5, 8.0]]), np.zeros(1, np.int64), 1, own_px=1.0, reach_px=6.0, sigma_px=0.8,
            radius_px=2.5, iterations=1, max_shift_px=1.0)
