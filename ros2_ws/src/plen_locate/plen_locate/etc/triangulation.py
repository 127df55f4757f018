"""Batched triangulation of ETC groups to (x_px, y_px, v) (thesis 3.3.7).

The image of a virtual point p (pixels) at virtual depth v in the lens centred at c is
``x = c + (p - c) / v``. With ``u = 1/v`` and ``q = p u`` this is linear in (q, u):
``x - c = q - u c``, so the least-squares fit of the image-space residuals is a linear problem,
solved here for all groups at once. Centring each group's lens centres on their weighted mean
makes its 3x3 normal matrix diagonal, so the solution is a handful of bincounts:

    u = -sum w (d . b) / sum w |d|^2,   q' = sum w b / sum w,   p = q'/u + c_mean,

with ``d = c - c_mean`` and ``b = x - c``. (The thesis minimised point-to-ray distances with
Levenberg-Marquardt; this is the exact image-space least-squares solution of the same model.)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Triangulation:
    """Per-group solution and per-view residuals.

    Attributes
    ----------
    xy_px : (G, 2) float64 [x, y]
        Virtual point in pixel coordinates.
    virtual_depth : (G,) float64
        v (NaN where the fit is degenerate or u <= 0).
    residual_px : (M,) float64
        Image-space residual length of every view.
    rms_px : (G,) float64
        Weighted RMS of the residuals of each group's views.
    n_views : (G,) int64
        Views with non-zero weight.
    """

    xy_px: np.ndarray
    virtual_depth: np.ndarray
    residual_px: np.ndarray
    rms_px: np.ndarray
    n_views: np.ndarray


def triangulate(group: np.ndarray, n_groups: int, xy_px: np.ndarray, centres_px: np.ndarray,
                weight: np.ndarray | None = None) -> Triangulation:
    """Least-squares virtual point of each group.

    Parameters
    ----------
    group : (M,) int64
        Group label of each view, 0..n_groups-1.
    n_groups : int
    xy_px : (M, 2) float64
        Particle-image centroids [x, y].
    centres_px : (M, 2) float64
        Centre of each view's micro-lens.
    weight : (M,) float64, optional
        Non-negative weight of each view (1 by default; 0 leaves a view out).
    """
    m = group.size
    w = np.ones(m) if weight is None else np.asarray(weight, dtype=np.float64)
    sw = np.bincount(group, w, minlength=n_groups)
    safe_sw = np.where(sw > 0, sw, 1.0)
    c_mean = np.stack([np.bincount(group, w * centres_px[:, 0], minlength=n_groups),
                       np.bincount(group, w * centres_px[:, 1], minlength=n_groups)], axis=1) / safe_sw[:, None]
    d = centres_px - c_mean[group]
    b = xy_px - centres_px
    dd = np.bincount(group, w * (d[:, 0] ** 2 + d[:, 1] ** 2), minlength=n_groups)
    db = np.bincount(group, w * (d[:, 0] * b[:, 0] + d[:, 1] * b[:, 1]), minlength=n_groups)
    qx = np.bincount(group, w * b[:, 0], minlength=n_groups) / safe_sw
    qy = np.bincount(group, w * b[:, 1], minlength=n_groups) / safe_sw
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(dd > 0, -db / dd, np.nan)
        good = np.isfinite(u) & (u > 0)
        u = np.where(good, u, np.nan)
        p = np.stack([qx / u, qy / u], axis=1) + c_mean
        v = 1.0 / u
    predicted = np.stack([qx, qy], axis=1)[group] - u[group, None] * d
    residual = np.hypot(*(b - predicted).T)
    rms = np.sqrt(np.bincount(group, w * residual ** 2, minlength=n_groups) / safe_sw)
    n_views = np.bincount(group, (w > 0).astype(np.float64), minlength=n_groups).astype(np.int64)
    return Triangulation(p, v, residual, rms, n_views)
