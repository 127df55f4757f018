"""Virtual depth of each particle from per-lens-type depth maps (thesis 3.2).

For every particle (a 2D location on the total-focus image) the depth samples within a
radius are gathered from each map. Samples farther than ``k`` standard deviations from the
median are rejected, repeatedly until none is; the median of the survivors is the map's
depth when at least ``min_samples`` survive. Where circles of several particles overlap,
each particle is first measured on the pixels only it covers; the shared pixels then go to
the covering particle with the highest virtual depth (it lies in front and hides the
others), and every particle is measured again on its own plus its won pixels.

Vectorised over all particles: each circle is a row of a (N, P) array of sample values with
NaN for "no sample", so medians and deviations are row-wise nan-reductions.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["DepthAssociation", "associate_depths", "disc_offsets", "robust_median"]


def disc_offsets(radius_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Integer (dx, dy) offsets of the pixels within ``radius_px`` of a pixel centre."""
    reach = int(np.floor(radius_px))
    dy, dx = np.mgrid[-reach:reach + 1, -reach:reach + 1]
    inside = dx * dx + dy * dy <= radius_px * radius_px + 1e-9
    return dx[inside].astype(np.int64), dy[inside].astype(np.int64)


def robust_median(values: np.ndarray, k_sigma: float, max_iterations: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row-wise median after iterative rejection beyond ``k_sigma`` standard deviations.

    Parameters
    ----------
    values : (N, P) float
        Samples, NaN where a row has none.
    k_sigma : float
    max_iterations : int

    Returns
    -------
    median : (N,) float64
        NaN for rows without samples.
    count : (N,) int64
        Surviving samples.
    std : (N,) float64
        Sample standard deviation (ddof 1) of the survivors, 0 for one sample.

    Notes
    -----
    A sample is kept when ``|x - median| <= k * std`` (the thesis's code uses ``<``, which
    rejects everything when all samples are equal); the pass repeats on the survivors with
    their new median and deviation until a pass rejects nothing or ``max_iterations`` passes
    have run. Rejection only ever removes the smallest or largest survivors, so each row is
    sorted once and its survivors stay a contiguous run [lo, hi) whose mean and variance come
    from prefix sums: a pass costs two comparisons per sample.
    """
    x = np.asarray(values, dtype=np.float64).reshape(np.shape(values)[0], -1)
    n_rows, width = x.shape
    finite = np.isfinite(x)
    hi = finite.sum(axis=1).astype(np.int64)
    lo = np.zeros(n_rows, dtype=np.int64)
    ordered = np.sort(np.where(finite, x, np.inf), axis=1)
    if width == 0:
        return np.full(n_rows, np.nan), hi, np.zeros(n_rows)
    # centred on each row's first value so that the prefix sums of squares keep their precision
    shift = np.where(hi > 0, ordered[:, 0], 0.0)
    centred = np.where(np.isfinite(ordered), ordered - shift[:, None], 0.0)
    s1 = np.concatenate([np.zeros((n_rows, 1)), np.cumsum(centred, axis=1)], axis=1)
    s2 = np.concatenate([np.zeros((n_rows, 1)), np.cumsum(centred**2, axis=1)], axis=1)
    rows = np.arange(n_rows)

    def statistics(r):
        n = hi[r] - lo[r]
        safe = np.maximum(n, 1)
        a = np.minimum(lo[r] + (safe - 1) // 2, width - 1)
        b = np.minimum(lo[r] + safe // 2, width - 1)
        median = np.where(n > 0, 0.5 * (ordered[r, a] + ordered[r, b]), np.nan)
        mean = (s1[r, hi[r]] - s1[r, lo[r]]) / safe
        squares = s2[r, hi[r]] - s2[r, lo[r]] - n * mean**2
        std = np.where(n > 1, np.sqrt(np.maximum(squares, 0.0) / np.maximum(n - 1, 1)), 0.0)
        return median, std

    median, std = statistics(rows)
    active = np.flatnonzero(hi - lo > 1)
    for _ in range(int(max_iterations)):
        if active.size == 0:
            break
        band = k_sigma * std[active]
        row_values = ordered[active]
        new_lo = np.maximum(lo[active], np.sum(row_values < (median[active] - band)[:, None], axis=1))
        new_hi = np.minimum(hi[active], np.sum(row_values <= (median[active] + band)[:, None], axis=1))
        changed = (new_lo != lo[active]) | (new_hi != hi[active])
        if not changed.any():
            break
        lo[active], hi[active] = new_lo, np.maximum(new_hi, new_lo)
        active = active[changed]
        median[active], std[active] = statistics(active)
        active = active[hi[active] - lo[active] > 1]
    return median, (hi - lo).astype(np.int64), std


@dataclass(frozen=True)
class DepthAssociation:
    """Per-particle, per-lens-type depths.

    Attributes
    ----------
    virtual_depth : (N, T) float64
        Median of the surviving samples of each map; NaN with fewer than ``min_samples``.
    count : (N, T) int64
        Surviving samples of each map (0 where the depth is NaN).
    std : (N, T) float64
        Standard deviation of the survivors.
    weight : (N, T) float64
        Mean of the survivors' weights (from weight maps; 1 without), 0 where the depth is NaN.
    shared_pixels : int
        Pixels covered by more than one particle's circle.
    invalid_samples : int
        Samples that were not depths (non-finite, negative, or outside the valid range
        while non-zero) within the circles.
    """

    virtual_depth: np.ndarray
    count: np.ndarray
    std: np.ndarray
    weight: np.ndarray
    shared_pixels: int
    invalid_samples: int


def _measure(values: np.ndarray, use: np.ndarray, k_sigma: float, max_iterations: int, min_samples: int):
    samples = np.where(use, values, np.nan)
    median, count, std = robust_median(samples, k_sigma, max_iterations)
    good = count >= min_samples
    return np.where(good, median, np.nan), np.where(good, count, 0), np.where(good, std, np.nan)


def associate_depths(centres_px: np.ndarray, depth_maps: np.ndarray, radius_px: float, min_samples: int,
                     k_sigma: float = 2.0, max_iterations: int = 20, virtual_depth_range=(1.0, 100.0),
                     weight_maps: np.ndarray | None = None) -> DepthAssociation:
    """Depth of each particle in each map (thesis 3.2, with overlap resolution).

    Parameters
    ----------
    centres_px : (N, 2) float
        Particle centres [x, y] in depth-map pixels (the total-focus image's grid).
    depth_maps : (T, H, W) float
        One map per lens type; 0 means no depth.
    radius_px : float
        Radius of each particle's circle of samples.
    min_samples : int
        Fewest surviving samples for a map's depth to count.
    k_sigma, max_iterations : see `robust_median`.
    virtual_depth_range : (lo, hi)
        Non-zero samples outside it are invalid (counted, not used).
    weight_maps : (T, H, W) float, optional
        A weight per depth sample; `DepthAssociation.weight` reports the survivors' mean.

    Returns
    -------
    DepthAssociation
    """
    maps = np.asarray(depth_maps)
    n_types, height, width = maps.shape
    centres = np.asarray(centres_px, dtype=np.float64).reshape(-1, 2)
    n = centres.shape[0]
    if n == 0:
        empty = np.zeros((0, n_types))
        return DepthAssociation(empty, empty.astype(np.int64), empty, empty, 0, 0)
    # circle of pixel centres within the radius of the sub-pixel centre (no bias to the peak pixel)
    base_x = np.rint(centres[:, 0]).astype(np.int64)
    base_y = np.rint(centres[:, 1]).astype(np.int64)
    reach = int(np.floor(radius_px)) + 1
    gx, gy = np.mgrid[-reach:reach + 1, -reach:reach + 1]
    ox, oy = gx.ravel(), gy.ravel()
    px = base_x[:, None] + ox[None, :]
    py = base_y[:, None] + oy[None, :]
    within = (px - centres[:, :1]) ** 2 + (py - centres[:, 1:]) ** 2 <= radius_px ** 2
    within &= (px >= 0) & (px < width) & (py >= 0) & (py < height)
    flat = np.where(within, py * width + px, 0)

    cover = np.bincount(flat[within], minlength=height * width)
    exclusive = within & (cover[flat] == 1)
    shared = within & ~exclusive

    lo, hi = virtual_depth_range
    values = np.empty((n_types, n, flat.shape[1]))
    valid = np.empty_like(values, dtype=bool)
    invalid_samples = 0
    for t in range(n_types):
        v = maps[t].reshape(-1)[flat].astype(np.float64)
        present = within & (v != 0)
        with np.errstate(invalid="ignore"):
            ok = present & np.isfinite(v) & (v >= lo) & (v <= hi)
        invalid_samples += int(np.count_nonzero(present & ~ok))
        values[t], valid[t] = v, ok

    # first pass: what each particle shows on its own pixels (all its pixels if it has none)
    first = np.full((n, n_types), np.nan)
    first_count = np.zeros((n, n_types), dtype=np.int64)
    for t in range(n_types):
        first[:, t], first_count[:, t], _ = _measure(values[t], valid[t] & exclusive, k_sigma, max_iterations,
                                                     min_samples)
    lacking = first_count.sum(axis=1) == 0
    if lacking.any():
        for t in range(n_types):
            m, c, _ = _measure(values[t][lacking], valid[t][lacking] & within[lacking], k_sigma, max_iterations,
                               min_samples)
            first[lacking, t], first_count[lacking, t] = m, c
    weight = first_count.astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        priority = np.nansum(np.nan_to_num(first) * weight, axis=1) / weight.sum(axis=1)
    priority = np.where(np.isfinite(priority), priority, -np.inf)

    # shared pixels go to the covering particle of the highest virtual depth (ties: lowest index)
    owned = exclusive.copy()
    if shared.any():
        rows, cols = np.nonzero(shared)
        _, pixel = np.unique(flat[rows, cols], return_inverse=True)
        best = np.full(pixel.max() + 1, -np.inf)
        np.maximum.at(best, pixel, priority[rows])
        top = priority[rows] == best[pixel]
        winner = np.full(best.size, n, dtype=np.int64)
        np.minimum.at(winner, pixel[top], rows[top])
        wins = winner[pixel] == rows
        owned[rows[wins], cols[wins]] = True

    depth = np.full((n, n_types), np.nan)
    count = np.zeros((n, n_types), dtype=np.int64)
    std = np.full((n, n_types), np.nan)
    weight = np.zeros((n, n_types))
    for t in range(n_types):
        depth[:, t], count[:, t], std[:, t] = _measure(values[t], valid[t] & owned, k_sigma, max_iterations,
                                                       min_samples)
        if weight_maps is None:
            weight[:, t] = np.where(count[:, t] > 0, 1.0, 0.0)
        else:
            # the survivors: owned valid samples within the final band around the median
            w = np.asarray(weight_maps[t]).reshape(-1)[flat].astype(np.float64)
            with np.errstate(invalid="ignore"):
                survivor = valid[t] & owned & (np.abs(values[t] - depth[:, t, None]) <= k_sigma * std[:, t, None])
            total = np.where(survivor, w, 0.0).sum(axis=1)
            weight[:, t] = np.where(count[:, t] > 0, total / np.maximum(survivor.sum(axis=1), 1), 0.0)
    return DepthAssociation(depth, count, std, weight, int(np.count_nonzero(cover > 1)), invalid_samples)
