"""Batched triangulation of ETC groups to (x_px, y_px, v) (thesis 3.3.7).

The image of a virtual point p (pixels) at virtual depth v in the lens centred at c is
``x = c + (p - c) / v``. With ``u = 1/v`` and ``q = p u`` this is linear in (q, u):
``x - c = q - u c``, so the least-squares fit of the image-space residuals is a linear problem,
solved here for all groups at once (one compiled pass over the views, `group_kernels`).
Centring each group's lens centres on their weighted mean makes its 3x3 normal matrix
diagonal, so the solution is a handful of bincounts:

    u = -sum w (d . b) / sum w |d|^2,   q' = sum w b / sum w,   p = q'/u + c_mean,

with ``d = c - c_mean`` and ``b = x - c``. (The thesis minimised point-to-ray distances with
Levenberg-Marquardt; this is the exact image-space least-squares solution of the same model.)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plen_locate.etc.group_kernels import triangulate_kernel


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
    group = np.ascontiguousarray(group, dtype=np.int64)
    m = group.size
    # the compiled loop does not check indices: a bad label would write out of bounds
    if m and (group.min() < 0 or group.max() >= n_groups):
        raise ValueError(f"triangulate: group labels must lie in [0, {n_groups}), got "
                         f"[{group.min()}, {group.max()}]")
    if xy_px.shape[0] != m or centres_px.shape[0] != m or (weight is not None and np.size(weight) != m):
        raise ValueError(f"triangulate: {m} group labels, {xy_px.shape[0]} positions, {centres_px.shape[0]} "
                         f"centres, {np.size(weight) if weight is not None else m} weights")
    w = np.ones(m) if weight is None else np.ascontiguousarray(weight, dtype=np.float64)
    xy_px = np.asarray(xy_px, dtype=np.float64)
    centres_px = np.asarray(centres_px, dtype=np.float64)
    p_x, p_y, v, rms = (np.empty(n_groups) for _ in range(4))
    n_views = np.empty(n_groups, dtype=np.int64)
    residual = np.empty(m)
    triangulate_kernel(group, int(n_groups), np.ascontiguousarray(xy_px[:, 0]), np.ascontiguousarray(xy_px[:, 1]),
                       np.ascontiguousarray(centres_px[:, 0]), np.ascontiguousarray(centres_px[:, 1]), w,
                       p_x, p_y, v, residual, rms, n_views)
    return Triangulation(np.column_stack([p_x, p_y]), v, residual, rms, n_views)
