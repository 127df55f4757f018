"""Batched least-squares polynomial fits of many short series at once.

Every stage of the tracker fits low-order polynomials in time to a handful of points per track
(eq. 30 prediction, Table 5 linkage, eq. 36-38 smoothing). Fitting them one track at a time
would put a Python loop around tiny problems; here all series share one padded layout
``(n_series, n_samples)`` with a validity mask, the normal equations of every series are built
from masked moment sums and solved in one batched call.
"""
from __future__ import annotations

import numpy as np


def fit_polynomials(t: np.ndarray, y: np.ndarray, valid: np.ndarray, order: int) -> np.ndarray:
    """Least-squares polynomial of degree ``order`` for each series.

    Parameters
    ----------
    t : (n, H) float
        Sample times of each series, in frames, best centred near where the fit is evaluated
        (the normal equations use powers up to ``t**(2*order)``).
    y : (n, H, d) float
        Sample values (e.g. ``d = 3`` for x, y, z in mm). Values where ``valid`` is false get
        weight 0; they must be finite (fill them, e.g. with 0).
    valid : (n, H) bool
        Which samples belong to each series.
    order : int
        Polynomial degree, 0, 1 or 2 (any small degree works).

    Returns
    -------
    (n, order + 1, d) float64
        ``c[:, k]`` is the coefficient of ``t**k``. Series with fewer than ``order + 1`` valid
        samples (underdetermined) get NaN.
    """
    t = np.asarray(t, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    n, n_samples = t.shape
    n_coef = order + 1
    if n == 0:
        return np.zeros((0, n_coef, y.shape[-1]))
    # powers[n, k, h] = w t^k for k = 0 .. 2*order (w = 0 masks invalid samples); the sample
    # axis last keeps the sums and the batched product contiguous
    powers = np.empty((n, 2 * order + 1, n_samples))
    powers[:, 0] = valid
    tw = np.where(valid, t, 0.0)
    for k in range(1, 2 * order + 1):
        np.multiply(powers[:, k - 1], tw, out=powers[:, k])
    moments = powers.sum(axis=2)                                     # sum_h w t^k
    idx = np.arange(n_coef)
    normal = moments[:, idx[:, None] + idx[None, :]]                 # (n, c, c) Hankel
    rhs = np.matmul(powers[:, :n_coef], y)                           # invalid samples weigh 0
    enough = valid.sum(axis=1) >= n_coef
    normal[~enough] = np.eye(n_coef)
    coeffs = _solve_small(normal, rhs)
    coeffs[~enough] = np.nan
    return coeffs


def _solve_small(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched solve of (n, c, c) systems; closed-form adjugate for c <= 3 (much faster than
    LAPACK's per-matrix overhead for thousands of tiny systems)."""
    c = a.shape[-1]
    if c == 1:
        return b / a
    if c == 2:
        det = a[:, 0, 0] * a[:, 1, 1] - a[:, 0, 1] * a[:, 1, 0]
        inv = np.stack([np.stack([a[:, 1, 1], -a[:, 0, 1]], -1),
                        np.stack([-a[:, 1, 0], a[:, 0, 0]], -1)], -2) / det[:, None, None]
        return np.matmul(inv, b)
    if c == 3:
        cof = np.empty_like(a)
        cof[:, 0, 0] = a[:, 1, 1] * a[:, 2, 2] - a[:, 1, 2] * a[:, 2, 1]
        cof[:, 0, 1] = a[:, 0, 2] * a[:, 2, 1] - a[:, 0, 1] * a[:, 2, 2]
        cof[:, 0, 2] = a[:, 0, 1] * a[:, 1, 2] - a[:, 0, 2] * a[:, 1, 1]
        cof[:, 1, 0] = a[:, 1, 2] * a[:, 2, 0] - a[:, 1, 0] * a[:, 2, 2]
        cof[:, 1, 1] = a[:, 0, 0] * a[:, 2, 2] - a[:, 0, 2] * a[:, 2, 0]
        cof[:, 1, 2] = a[:, 0, 2] * a[:, 1, 0] - a[:, 0, 0] * a[:, 1, 2]
        cof[:, 2, 0] = a[:, 1, 0] * a[:, 2, 1] - a[:, 1, 1] * a[:, 2, 0]
        cof[:, 2, 1] = a[:, 0, 1] * a[:, 2, 0] - a[:, 0, 0] * a[:, 2, 1]
        cof[:, 2, 2] = a[:, 0, 0] * a[:, 1, 1] - a[:, 0, 1] * a[:, 1, 0]
        det = a[:, 0, 0] * cof[:, 0, 0] + a[:, 0, 1] * cof[:, 1, 0] + a[:, 0, 2] * cof[:, 2, 0]
        return np.matmul(cof, b) / det[:, None, None]
    return np.linalg.solve(a, b)


def inverse_normal_matrix(moments: np.ndarray, order: int) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of each series' normal matrix from its moment sums.

    Parameters
    ----------
    moments : (n, 2*order + 1) float
        ``sum_h t_h**k`` over each series' samples, k = 0 .. 2*order (moment 0 = sample count).
    order : int
        Polynomial degree.

    Returns
    -------
    inverse : (n, order + 1, order + 1) float64
        ``(X'X)^-1``: the coefficients are ``inverse @ [sum t^k y]`` and, for unit noise, their
        covariance; NaN where not ``ok``.
    ok : (n,) bool
        At least ``order + 1`` samples and a non-singular matrix.
    """
    moments = np.asarray(moments, dtype=np.float64)
    n_coef = order + 1
    idx = np.arange(n_coef)
    normal = moments[:, idx[:, None] + idx[None, :]]
    ok = moments[:, 0] >= n_coef
    normal[~ok] = np.eye(n_coef)
    if n_coef == 3:
        inverse = _symmetric_inverse_3(normal)
    elif n_coef < 3:
        inverse = _solve_small(normal, np.broadcast_to(np.eye(n_coef), normal.shape).copy())
    else:
        inverse = np.linalg.inv(normal)
    ok &= np.isfinite(inverse).all(axis=(1, 2))
    inverse[~ok] = np.nan
    return inverse, ok


def _symmetric_inverse_3(a: np.ndarray) -> np.ndarray:
    """Batched inverse of symmetric (n, 3, 3) matrices by cofactors (inf/NaN where singular)."""
    a00, a01, a02, a11, a12, a22 = a[:, 0, 0], a[:, 0, 1], a[:, 0, 2], a[:, 1, 1], a[:, 1, 2], a[:, 2, 2]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_det = 1.0 / (a00 * c00 + a01 * c01 + a02 * c02)
    out = np.empty_like(a)
    for (i, j), cof in (((0, 0), c00), ((0, 1), c01), ((0, 2), c02), ((1, 1), c11), ((1, 2), c12), ((2, 2), c22)):
        out[:, i, j] = out[:, j, i] = cof * inv_det
    return out


def derivatives_at_zero(coeffs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Value, first and second derivative at ``t = 0`` of polynomials from `fit_polynomials`.

    Returns three ``(n, d)`` arrays (units of y, y per frame, y per frame squared); the
    derivatives a lower-degree fit does not have are zero.
    """
    n, n_coef, d = coeffs.shape
    value = coeffs[:, 0]
    first = coeffs[:, 1] if n_coef > 1 else np.zeros((n, d))
    second = 2.0 * coeffs[:, 2] if n_coef > 2 else np.zeros((n, d))
    return value, first, second


def evaluate(coeffs: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Value and first derivative of each polynomial at its own time ``t`` (n,) -> two (n, d)."""
    t = np.asarray(t, dtype=np.float64)[:, None]
    n_coef = coeffs.shape[1]
    value = np.zeros(coeffs[:, 0].shape)
    slope = np.zeros_like(value)
    for k in range(n_coef - 1, -1, -1):   # Horner for value and derivative together
        slope = slope * t + value
        value = value * t + coeffs[:, k]
    return value, slope
