"""Centroids of dot images that stay unbiased for big, dim, blurred spots (#14.3).

The ETC frame pass centroids every spot on the band-passed frame, clipped at a noise threshold,
in a window of fixed radius around its peak pixel (`plen_locate.etc.detection.CentroidWindow`).
For a dot seen far from a lens type's focus (a blurred, vignetted disc of 2.8-3.4 px with a
~0.5 px edge on family camera 4) that has three biases, all pulling outwards in a micro-image:

* the window cuts the spot, so the centroid keeps part of the peak pixel's offset, and on a
  flat-topped spot the peak pixel is the noisiest pixel, i.e. one towards the micro-image rim,
  where the white correction amplifies the noise;
* the threshold keeps the positive excursions of the noise on the spot's dim edge, and their
  expected value grows with the noise, i.e. towards the rim;
* one refine pass moves only part of the way from the peak to the centre.

`dot_centroids` removes them: a window re-centred on its own sub-pixel estimate until it stops
moving (`DOT_CENTROID_TOLERANCE_PX`), with fractional edge weights (a pixel counts by the share of
its area inside the window's disc, approximated by a 1 px linear ramp), on the white-corrected
frame itself, signed (no clip, no threshold: zero-mean noise adds scatter, not bias), less a local
flat background (the mean of a ring just outside the window, inside the micro-image: light
vignetted like the white, e.g. a uniformly lit scene, is flat once white-corrected). For a spot that
is symmetric about its image point the weighted region is then symmetric about the estimate at
its fixed point, so the fixed point is the image point whatever the spot's size or profile; near
the micro-image rim each pixel is also weighted by its mirror's share of the aperture
(`plen_locate.etc.detection.CentroidWindow`'s aperture-symmetric rule). The window's radius follows
each spot's own size: ``DOT_WINDOW_RMS_FACTOR`` x its RMS radius + ``DOT_WINDOW_MARGIN_PX``, within
``[DOT_WINDOW_MIN_RADIUS_PX, DOT_WINDOW_MAX_RADIUS_PX]`` (large enough to hold the spot, no larger:
every pixel of the window adds its noise).

Coordinates: x_px the column, y_px the row, pixel centres at integers; images indexed [row, col].
numpy only.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: smallest and largest window radius (px)
DOT_WINDOW_MIN_RADIUS_PX = 2.5
DOT_WINDOW_MAX_RADIUS_PX = 6.0
#: window radius = factor x the spot's RMS radius + margin (px)
DOT_WINDOW_RMS_FACTOR = 1.5
DOT_WINDOW_MARGIN_PX = 1.5
#: the local background's ring: from the window's edge + inner to + outer (px)
BACKGROUND_RING_PX = (1.0, 3.0)
#: fewest pixels fully inside the aperture in the ring for a local background (else 0)
MIN_BACKGROUND_PIXELS = 8
#: the aperture-symmetric rule weights pixels by their share of a disc this much inside the usable radius (px):
#: the white correction zeroes the rim pixels whose white falls below its floor (`EtcConfig.white_floor`; a rim
#: pixel at 60 % fall-off keeps its gain from a coverage of ~0.5), and a zeroed pixel with a weight is light
#: missing on the rim side of the spot (an inward pull; ground truth: bench_dot_centroid.py)
RIM_INSET_PX = 0.5
#: spots per vectorised pass (bounds the temporaries: ~2 MB per array)
CHUNK = 512
#: iterations stop when no estimate moves by more (px); at most `DOT_CENTROID_ITERATIONS`
DOT_CENTROID_TOLERANCE_PX = 1e-3
DOT_CENTROID_ITERATIONS = 12


@dataclass(frozen=True)
class DotCentroids:
    """Re-centred centroids of K spots.

    Attributes
    ----------
    xy_px : (K, 2) float64 [x, y]
    mass : (K,) float64
        Signed sum of the background-removed intensity in the final window (image units x px).
    rms_px : (K,) float64
        RMS radius of that intensity about the centroid (px), from the spot's positive part.
    window_px : (K,) float64
        Window radius used (px).
    background : (K,) float64
        Flat term of the local background removed (image units).
    kept_fraction : (K,) float64
        Window weight kept by the aperture-symmetric rule (1 away from the rim).
    valid : (K,) bool
        Converged to a finite estimate with positive mass, within the window's radius of the start.
    """

    xy_px: np.ndarray
    mass: np.ndarray
    rms_px: np.ndarray
    window_px: np.ndarray
    background: np.ndarray
    kept_fraction: np.ndarray
    valid: np.ndarray


def _coverage(distance: np.ndarray, radius) -> np.ndarray:
    """Share of a pixel at ``distance`` from a disc's centre inside the disc (1 px linear ramp)."""
    return np.clip(radius + 0.5 - distance, 0.0, 1.0)


def dot_centroids(image: np.ndarray, start_xy_px: np.ndarray, lens_centres_px: np.ndarray | None = None,
                  aperture_radius_px: float | None = None, window_radius_px: float | np.ndarray | None = None,
                  local_background: bool = True, iterations: int = DOT_CENTROID_ITERATIONS,
                  tolerance_px: float = DOT_CENTROID_TOLERANCE_PX) -> DotCentroids:
    """Iteratively re-centred, signed, background-removed centroids of the spots near ``start_xy_px``.

    Parameters
    ----------
    image : (H, W) float array
        White-corrected frame (fractions of the white level), its own uniform background removed;
        0 outside the micro-images. Not band-passed, not thresholded.
    start_xy_px : (K, 2) float [x, y]
        Start of each spot's estimate (e.g. the frame pass's centroid), px.
    lens_centres_px : (K, 2) float [x, y], optional
        Centre of each spot's micro-lens; with ``aperture_radius_px`` each pixel is weighted by
        its own and its mirror's (through the estimate) share of the aperture disc.
    aperture_radius_px : float, optional
        Usable micro-image radius (px).
    window_radius_px : float or (K,) array, optional
        Fixed window radius (px); default: from each spot's RMS radius (module doc), updated on
        every iteration.
    local_background : bool
        Remove a local background fitted on the ring `BACKGROUND_RING_PX` outside the window
        (pixels wholly inside the aperture, at least `MIN_BACKGROUND_PIXELS`), else nothing.
    iterations : int
        Most re-centring passes.
    tolerance_px : float
        Stop when no estimate moved by more in a pass.

    Returns
    -------
    DotCentroids
    """
    image = np.asarray(image)
    start = np.asarray(start_xy_px, dtype=np.float64).reshape(-1, 2)
    k = start.shape[0]
    use_aperture = lens_centres_px is not None and aperture_radius_px is not None
    centres = np.asarray(lens_centres_px, dtype=np.float64).reshape(-1, 2) if use_aperture else None
    aperture = float(aperture_radius_px) - RIM_INSET_PX if use_aperture else 0.0
    adaptive = window_radius_px is None
    radius = np.broadcast_to(np.asarray(DOT_WINDOW_MAX_RADIUS_PX if adaptive else window_radius_px,
                                        dtype=np.float64), (k,)).copy()
    reach = int(np.ceil(DOT_WINDOW_MAX_RADIUS_PX + BACKGROUND_RING_PX[1] + 0.5))
    offsets = np.arange(-reach, reach + 1, dtype=np.float64)
    oy, ox = (g.ravel() for g in np.meshgrid(offsets, offsets, indexing="ij"))
    xy = start.copy()
    mass = np.zeros(k)
    rms = np.zeros(k)
    background = np.zeros(k)
    kept = np.ones(k)
    active = np.ones(k, dtype=bool)
    for _ in range(max(int(iterations), 1)):
        pending = np.flatnonzero(active)
        if pending.size == 0:
            break
        for rows in np.array_split(pending, -(-pending.size // CHUNK)):
            _iterate(image, rows, xy, radius, ox, oy, centres, aperture, adaptive, local_background, mass, rms,
                     background, kept, active, tolerance_px)
    valid = (mass > 0) & np.all(np.isfinite(xy), axis=1) & (np.hypot(*(xy - start).T) <= radius)
    return DotCentroids(xy, mass, rms, radius, background, kept, valid)


def _frame_share(position: np.ndarray, size: int) -> np.ndarray:
    """Share of a pixel centred at ``position`` (px, one axis) inside a frame of ``size`` px (1 px ramp)."""
    return np.clip(np.minimum(position + 1.0, size - position), 0.0, 1.0)


def _iterate(image, rows, xy, radius, ox, oy, centres, aperture, adaptive, local_background, mass, rms,
             background, kept, active, tolerance_px) -> None:
    """One re-centring pass of the spots ``rows`` (their entries of the other arrays updated in place)."""
    height, width = image.shape
    base = np.rint(xy[rows])
    px = base[:, :1] + ox[None, :]
    py = base[:, 1:] + oy[None, :]
    inside = (px >= 0) & (px < width) & (py >= 0) & (py < height)
    values = np.where(inside, image[np.clip(py, 0, height - 1).astype(np.int64),
                                    np.clip(px, 0, width - 1).astype(np.int64)], 0.0)
    dx = px - xy[rows, :1]
    dy = py - xy[rows, 1:]
    distance = np.hypot(dx, dy)
    r = radius[rows, None]
    window = _coverage(distance, r)
    # each pixel counts by the smaller of its own and its mirror's (through the estimate) share of the
    # usable region: the sensor, and the aperture disc where lens centres are given
    mx, my = xy[rows, :1] - dx, xy[rows, 1:] - dy
    own = inside.astype(np.float64)
    mirror = _frame_share(mx, width) * _frame_share(my, height)
    if centres is not None:
        lx, ly = centres[rows, :1], centres[rows, 1:]
        own = own * _coverage(np.hypot(px - lx, py - ly), aperture)
        mirror = mirror * _coverage(np.hypot(mx - lx, my - ly), aperture)
    weight = window * np.minimum(own, mirror)
    if local_background:
        ring = (distance >= r + BACKGROUND_RING_PX[0]) & (distance <= r + BACKGROUND_RING_PX[1]) & (own >= 1.0)
        counted = ring.sum(axis=1)
        level = np.where(counted >= MIN_BACKGROUND_PIXELS,
                         np.where(ring, values, 0.0).sum(axis=1) / np.maximum(counted, 1), 0.0)
        background[rows] = level
        values = values - level[:, None]
    signal = weight * values
    total = signal.sum(axis=1)
    good = total > 0
    safe = np.where(good, total, 1.0)
    step_x = np.where(good, (signal * dx).sum(axis=1) / safe, 0.0)
    step_y = np.where(good, (signal * dy).sum(axis=1) / safe, 0.0)
    positive = weight * np.maximum(values, 0.0)
    second = (positive * (distance * distance)).sum(axis=1) / np.maximum(positive.sum(axis=1), 1e-300)
    spread = np.sqrt(np.maximum(second - (step_x ** 2 + step_y ** 2), 0.0))
    kept[rows] = weight.sum(axis=1) / np.maximum((window * own).sum(axis=1), 1e-300)
    mass[rows] = total
    rms[rows] = spread
    xy[rows, 0] += step_x
    xy[rows, 1] += step_y
    if adaptive:
        radius[rows] = np.clip(DOT_WINDOW_RMS_FACTOR * spread + DOT_WINDOW_MARGIN_PX,
                               DOT_WINDOW_MIN_RADIUS_PX, DOT_WINDOW_MAX_RADIUS_PX)
    active[rows] = (np.hypot(step_x, step_y) > tolerance_px) & good

