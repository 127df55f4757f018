"""`calibrate_metric`: start values, the staged robust fit, noise weights and covariance, the result."""
from __future__ import annotations

import math
from dataclasses import replace
from typing import Sequence

import numpy as np
from scipy.optimize import least_squares

from plen_locate.calibration import SensorSpec
from plen_locate.camera import MetricModel
from plen_locate.metric_calibration.fit import _FD_STEP, _FIRST_STAGE, INTRINSIC_NAMES, FitOptions, _Problem
from plen_locate.metric_calibration.report import (
    MetricCalibrationResult,
    TargetPose,
    TargetResiduals,
    coverage_warnings,
)
from plen_locate.metric_calibration.start import _grid_points_mm, estimate_start_model, estimate_start_poses
from plen_locate.metric_calibration.targets import IndexedTarget


def _noise_weights(residual: np.ndarray, point_weights: np.ndarray, types: np.ndarray, v: np.ndarray,
                   min_group: int = 15) -> np.ndarray:
    """Per-detection weights (N, 3) sigma_all / sigma_group from the residuals of a fit.

    Groups are lens type x unit bins of virtual depth: the locator's precision depends
    strongly on both (a lens type far from its focus, or a depth seen by few lenses, gives
    much noisier dots).  sigma is 1.4826 x the median absolute residual (robust to the
    outliers it is meant to tame), separately for the in-plane (x, y pooled) and the depth
    component, each against that component's overall sigma, so the balance between in-plane
    and depth residuals stays the one set by ``out_of_plane_downweight``.  Groups with fewer
    than ``min_group`` detections take their lens type's value.  Weights are clipped to
    [0.05, 3].
    """
    unweighted = np.abs(residual.reshape(-1, 3)) / point_weights
    weights = np.ones_like(unweighted)
    depth_bin = np.floor(v).astype(np.int64)
    for columns in ((0, 1), (2,)):
        values = unweighted[:, columns]
        overall = 1.4826 * float(np.median(values))
        sigma = np.full(types.shape[0], overall)
        for t in np.unique(types):
            of_type = types == t
            if np.count_nonzero(of_type) >= min_group:
                sigma[of_type] = 1.4826 * float(np.median(values[of_type]))
            for b in np.unique(depth_bin[of_type]):
                group = of_type & (depth_bin == b)
                if np.count_nonzero(group) >= min_group:
                    sigma[group] = 1.4826 * float(np.median(values[group]))
        weights[:, columns] = np.clip(overall / np.maximum(sigma, 1e-12), 0.05, 3.0)[:, None]
    return weights


#: A target whose dots lie this many times farther (median, in-plane) from the rigid start fit of
#: its grid than the median target's is left out (and the fit rerun without it): on noisy exact
#: dots correctly indexed targets differ by 0.1-1.6 x, one indexed at twice its grid positions
#: (every other dot missing: the indexer took two dots for one step) by 100-200 x.
OUTLYING_TARGET_FACTOR = 20.0


def _outlying_targets(model: MetricModel, targets: Sequence[IndexedTarget], poses, spacing_mm: float
                      ) -> dict[int, float]:
    """{target index: ratio} of the targets whose dots, mapped through ``model``, lie
    `OUTLYING_TARGET_FACTOR` times farther from their rigidly posed grid than the median target's
    (median in-plane distance); empty with fewer than 3 targets."""
    if len(targets) < 3:
        return {}
    level = np.zeros(len(targets))
    for k, (target, (rotation, translation)) in enumerate(zip(targets, poses)):
        p = target.points
        detected = np.column_stack(model.image_to_object(p.x_px, p.y_px, p.virtual_depth, p.lens_type))
        offset = detected - (_grid_points_mm(target.grid_ab, spacing_mm) @ rotation.T + translation)
        level[k] = np.median(np.hypot(offset[:, 0], offset[:, 1])) if len(target) else 0.0
    typical = float(np.median(level))
    if not (np.isfinite(typical) and typical > 0):
        return {}
    return {int(k): float(level[k] / typical) for k in np.flatnonzero(level >= OUTLYING_TARGET_FACTOR * typical)}


def _covariance(jac: np.ndarray, residual: np.ndarray, dof: int, loss: str,
                scales: np.ndarray) -> tuple[np.ndarray, float]:
    """Parameter covariance at the solution and the pooled residual variance s^2 (weighted mm^2).

    Linear loss: ``(J^T J)^-1 s^2`` with s^2 = sum r^2 / (m - n) -- taken separately for the
    in-plane and the depth residuals, whose scatter differs many times over, i.e.
    ``A^-1 (sum_c s_c^2 J_c^T J_c) A^-1`` with A = J^T J (one class: the textbook formula).
    Robust loss: Huber's M-estimator form of the same, with the influence psi = r rho' of each
    residual for r and A = J^T diag(max(psi', 0)) J.
    """
    r = residual.reshape(-1, 3)
    jac3 = jac.reshape(r.shape[0], 3, -1)
    if loss == "linear":
        psi, psi_slope = r, np.ones_like(r)
    else:
        z = (r / scales) ** 2
        slope = _LOSS_SLOPE[loss](z)
        # a redescending loss (cauchy) has psi' < 0 beyond its turning point: such a residual gets no
        # curvature, as scipy's least_squares scales its Jacobian, else A can lose its positive
        # diagonal and the errors come out NaN
        psi, psi_slope = r * slope, np.maximum(slope + 2.0 * z * _LOSS_CURVATURE[loss](z), 0.0)
    inflate = r.size / max(dof, 1)
    a = np.einsum("nci,nc,ncj->ij", jac3, psi_slope, jac3)
    b = np.zeros_like(a)
    for columns in ((0, 1), (2,)):
        part = jac3[:, columns, :].reshape(-1, jac.shape[1])
        s2 = float(np.mean(psi[:, columns] ** 2)) * inflate
        b += s2 * part.T @ part
    norms = np.sqrt(np.diag(a))
    norms[norms == 0] = 1.0
    a_inverse = np.linalg.pinv(a / np.outer(norms, norms), rcond=1e-12, hermitian=True) / np.outer(norms, norms)
    return a_inverse @ b @ a_inverse, float(np.sum(psi**2)) / max(dof, 1)


def _solve(problem: _Problem, options: FitOptions):
    return least_squares(problem.residual, np.zeros(problem.n_parameters), jac=problem.jacobian, x_scale="jac",
                         method=options.method, max_nfev=options.max_nfev, xtol=1e-12, ftol=1e-12, gtol=1e-10)


# rho'(z) of the robust losses, z = (r / scale)^2, as `scipy.optimize.least_squares` defines them
_LOSS_SLOPE = {
    "soft_l1": lambda z: 1.0 / np.sqrt(1.0 + z),
    "huber": lambda z: np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1.0))),
    "cauchy": lambda z: 1.0 / (1.0 + z),
    "arctan": lambda z: 1.0 / (1.0 + z * z),
}
# rho''(z) of the same losses
_LOSS_CURVATURE = {
    "soft_l1": lambda z: -0.5 * (1.0 + z) ** -1.5,
    "huber": lambda z: np.where(z <= 1.0, 0.0, -0.5 * np.maximum(z, 1.0) ** -1.5),
    "cauchy": lambda z: -1.0 / (1.0 + z) ** 2,
    "arctan": lambda z: -2.0 * z / (1.0 + z * z) ** 2,
}
_IRLS_ITERATIONS = 15
#: ... or until a reweighted solve moves no intrinsic parameter by more than this many of its fit scales
#: (`fit._fit_scales`: 1e-3 of T_L and the B_i, so 1e-5 of their values). The weights converge linearly (by
#: ~0.65 a pass on family seed 1, 3 % background, 8 poses): the weight test alone ran all 15 passes there, the
#: last seven moving B_i by under 0.001 %; this stops after 8 (B_0 +0.1909 % instead of +0.1912 %), fit CPU
#: time 7.9 -> 5.4 s
_IRLS_STEP_TOLERANCE = 0.01


def _component_scales(residual: np.ndarray, given_mm: float | None, multiple: float) -> np.ndarray:
    """(3,) robust-loss scale per residual component: in-plane (x, y pooled) and depth.

    The two are far apart (the depth residual, even divided by the down-weight, is many
    times the in-plane one), so one scale would treat every depth residual as an outlier.
    ``multiple`` x the robust sigma (1.4826 MAD) of each; ``given_mm`` applies to both.
    """
    if given_mm is not None:
        return np.full(3, float(given_mm))
    r = residual.reshape(-1, 3)
    lateral = 1.4826 * float(np.median(np.abs(r[:, :2] - np.median(r[:, :2]))))
    depth = 1.4826 * float(np.median(np.abs(r[:, 2] - np.median(r[:, 2]))))
    return np.maximum(multiple * np.array([lateral, lateral, depth]), 1e-12)


def _robust_fit(problem: _Problem, result, options: FitOptions, scales: np.ndarray):
    """A robust loss by iteratively reweighted least squares (either method).

    Each residual is weighted by sqrt(rho'((r / scale)^2)) from the last solution and the
    fit is rerun (warm) until the weights or the intrinsics settle; the fixed point is the M-estimate the
    loss defines (what ``least_squares(loss=...)`` finds, but with a scale per residual
    component and without TRF's SVD of the Jacobian in every step).
    """
    base = problem.point_weights.copy()
    robust = np.ones_like(base)
    nfev = 0
    for _ in range(_IRLS_ITERATIONS):
        plain = result.fun.reshape(-1, 3) / robust
        updated = np.sqrt(_LOSS_SLOPE[options.loss]((plain / scales) ** 2))
        if np.max(np.abs(updated - robust)) < 1e-3:
            break
        robust = updated
        problem = problem.reweighted(result.x, base * robust)
        result = _solve(problem, options)
        nfev += result.nfev
        if np.max(np.abs(result.x[:problem.n_free]), initial=0.0) < _IRLS_STEP_TOLERANCE:
            break
    return problem, result, nfev


def calibrate_metric(targets: Sequence[IndexedTarget], spacing_mm: float, focal_length_mm: float,
                     sensor: SensorSpec, *, start: MetricModel | None = None,
                     options: FitOptions | None = None) -> MetricCalibrationResult:
    """Fit the metric model (thesis eq. 19-23) and one pose per target image.

    Parameters
    ----------
    targets : sequence of IndexedTarget
        Indexed dot detections, one per image (:func:`index_target`).
    spacing_mm : float
        Dot spacing S of the target.
    focal_length_mm : float
        Main-lens focal length f_L (not fitted).
    sensor : SensorSpec
    start : MetricModel, optional
        Start values; default :func:`estimate_start_model` (its focal length and sensor
        must match the arguments).
    options : FitOptions, optional

    Returns
    -------
    MetricCalibrationResult

    Raises
    ------
    ValueError
        Fewer than ``options.min_targets`` targets, or no start values could be found.

    Notes
    -----
    Two stages: first T_L, B_i, k1, d1 and the poses (the other parameters' Jacobian
    columns vanish while there is no distortion), then every parameter not in
    ``options.fixed``; then, with ``noise_weighting``, once more with the noise weights;
    with a robust loss, finally with that loss (its scales from the previous stage's
    residuals unless ``f_scale_mm`` is given).  Targets whose dots lie
    `OUTLYING_TARGET_FACTOR` times farther from the rigid start fit of their grid than the
    median target's (a wrongly indexed grid) are left out first, with a warning naming each
    (as long as ``options.min_targets`` remain).
    """
    options = options or FitOptions()
    targets = list(targets)
    if len(targets) < options.min_targets:
        raise ValueError(f"{len(targets)} usable target image(s), need at least {options.min_targets}")
    if not spacing_mm > 0:
        raise ValueError(f"spacing_mm must be positive, got {spacing_mm}")
    start_given = start
    if start is None:
        start = estimate_start_model(targets, spacing_mm, focal_length_mm, sensor)
    elif start.focal_length_mm != focal_length_mm:
        start = replace(start, focal_length_mm=float(focal_length_mm))
    poses = estimate_start_poses(start, targets, spacing_mm)
    outlying = _outlying_targets(start, targets, poses, spacing_mm)
    if outlying and len(targets) - len(outlying) >= options.min_targets:
        kept = [target for k, target in enumerate(targets) if k not in outlying]
        refit = calibrate_metric(kept, spacing_mm, focal_length_mm, sensor, start=start_given, options=options)
        refit.warnings[:0] = [
            f"{targets[k].source or f'target {k}'}: left out, its dots lie {ratio:.0f} x farther from a rigid "
            f"fit of the grid than the other targets' (a grid indexed wrongly, e.g. every other dot missing?)"
            for k, ratio in outlying.items()]
        return refit
    downweight = options.out_of_plane_downweight
    free_all = [name for name in INTRINSIC_NAMES if name not in options.fixed]
    first = [name for name in _FIRST_STAGE if name in free_all]
    problem = _Problem(targets, spacing_mm, start, poses, first, downweight, options.residual == "image")
    n_residuals = 3 * problem.n_points
    if n_residuals <= problem.n_free + 6 * problem.n_images:
        raise ValueError(f"{problem.n_points} dot detections are too few for {len(free_all)} parameters and "
                         f"{len(targets)} poses")
    result = _solve(problem, options)
    nfev = result.nfev
    problem = problem.with_start(result.x, free_all)
    result = _solve(problem, options)
    nfev += result.nfev
    if options.noise_weighting:
        weights = _noise_weights(result.fun, problem.point_weights, problem.types, problem.observed[:, 2])
        problem = problem.reweighted(result.x, weights)
        result = _solve(problem, options)
        nfev += result.nfev
    noise_weights = problem.point_weights.copy()
    scales = np.ones(3)
    if options.loss != "linear":
        scales = _component_scales(result.fun, options.f_scale_mm, options.robust_scale)
        problem, result, more = _robust_fit(problem, result, options, scales)
        nfev += more

    # the solution as the start of a problem without robust weights: residuals and Jacobian there
    success, message = bool(result.success), str(result.message)
    problem = problem.reweighted(result.x, noise_weights)
    q = np.zeros(problem.n_parameters)
    model, rotation, translation = problem.state(q)
    dof = max(n_residuals - problem.n_parameters, 1)
    covariance_q, sigma2 = _covariance(problem.jacobian(q), problem.residual(q), dof, options.loss, scales)
    # reported parameters (physical intrinsics, pose rotation vectors and translations) from q
    reported_jacobian = np.zeros((len(INTRINSIC_NAMES) + 6 * problem.n_images, problem.n_parameters))
    for column in range(problem.n_parameters):
        plus, minus = q.copy(), q.copy()
        plus[column] += _FD_STEP
        minus[column] -= _FD_STEP
        reported_jacobian[:, column] = (problem.reported(plus, rotation) - problem.reported(minus, rotation)) \
            / (2.0 * _FD_STEP)
    covariance = reported_jacobian @ covariance_q @ reported_jacobian.T
    errors = np.sqrt(np.maximum(np.diag(covariance), 0.0))
    n_intrinsic = len(INTRINSIC_NAMES)
    varies = np.zeros(n_intrinsic, dtype=bool)
    varies[problem.free] = True
    standard_errors = {name: (float(errors[k]) if varies[k] else None) for k, name in enumerate(INTRINSIC_NAMES)}
    block = covariance[:n_intrinsic, :n_intrinsic]
    d = np.sqrt(np.maximum(np.diag(block), 1e-300))
    correlation = np.where(np.outer(varies, varies), block / np.outer(d, d), np.nan)
    pose_index = n_intrinsic + np.arange(6 * problem.n_images).reshape(problem.n_images, 6)

    detected = problem.detected_mm(model)
    modelled = problem.model_mm(rotation, translation)
    modelled_image = problem.model_image(q)
    image_residual = problem.observed - (modelled_image if modelled_image is not None else np.nan)
    fitted_poses, residuals = [], []
    for k, target in enumerate(targets):
        rows = problem.image == k
        se = errors[pose_index[k]]
        fitted_poses.append(TargetPose(rotation[k], translation[k], np.degrees(se[:3]), se[3:]))
        residuals.append(TargetResiduals(target.source, detected[rows], modelled[rows], image_residual[rows],
                                         target.points.lens_type, target.grid_ab, target.n_dots, target.n_ignored))
    return MetricCalibrationResult(
        model=model, start_model=start, standard_errors=standard_errors, correlation=correlation,
        poses=fitted_poses, targets=residuals, spacing_mm=float(spacing_mm), options=options,
        success=success, message=message, nfev=int(nfev),
        residual_sigma_mm=math.sqrt(sigma2), warnings=coverage_warnings(fitted_poses, targets))
