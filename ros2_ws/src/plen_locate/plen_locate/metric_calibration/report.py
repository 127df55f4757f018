"""The result of a metric calibration: fitted poses, residuals, their summary and coverage warnings."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from plen_locate.camera import N_LENS_TYPES, MetricModel
from plen_locate.metric_calibration.fit import INTRINSIC_NAMES, FitOptions, _intrinsics_of
from plen_locate.metric_calibration.targets import IndexedTarget

INTRINSIC_UNITS = ("mm", "mm", "mm", "mm", "mm", "mm", "1/mm^2", "1/mm^4", "1/mm", "1/mm^3", "1/mm")
#: Fewest images the thesis used; fewer draws a coverage warning.
RECOMMENDED_TARGETS = 8


@dataclass(frozen=True)
class TargetPose:
    """Fitted pose of one target: ``x_camera = rotation @ x_target + translation_mm``.

    ``rotation_se_deg`` are the standard errors of a small rotation about the camera's
    x, y, z axes (degrees); ``translation_se_mm`` those of the translation.
    """

    rotation: np.ndarray
    translation_mm: np.ndarray
    rotation_se_deg: np.ndarray
    translation_se_mm: np.ndarray

    @property
    def tilt_deg(self) -> float:
        """Angle between the target's normal and the optical axis (0 = facing the camera)."""
        return float(np.degrees(np.arccos(min(1.0, abs(float(self.rotation[2, 2]))))))

    @property
    def normal(self) -> np.ndarray:
        """Unit normal of the target plane, pointing towards the camera (z <= 0)."""
        n = self.rotation[:, 2]
        return -n if n[2] > 0 else n.copy()


@dataclass(frozen=True)
class TargetResiduals:
    """Detected dots against the fitted target model for one image (object space, mm).

    ``detected_mm`` (N, 3): detections mapped through the fitted model; ``model_mm`` (N, 3):
    their grid points moved by the fitted pose; ``residual_mm`` = detected - model
    (unweighted).  ``image_residual`` (N, 3): measured minus modelled (x_px, y_px, v).
    ``lens_type`` (N,), ``grid_ab`` (N, 2).
    """

    source: str
    detected_mm: np.ndarray
    model_mm: np.ndarray
    image_residual: np.ndarray
    lens_type: np.ndarray
    grid_ab: np.ndarray
    n_dots: int
    n_ignored: int

    @property
    def residual_mm(self) -> np.ndarray:
        return self.detected_mm - self.model_mm


def _interval95(values: np.ndarray) -> list[float]:
    if values.size == 0:
        return [float("nan"), float("nan")]
    lo, hi = np.percentile(values, [2.5, 97.5])
    return [float(lo), float(hi)]


@dataclass
class MetricCalibrationResult:
    """Outcome of :func:`calibrate_metric`.

    Attributes
    ----------
    model : MetricModel
        The fitted model (what goes into the calibration file).
    start_model : MetricModel
    standard_errors : dict
        Name (`INTRINSIC_NAMES`) -> standard error in the parameter's unit, from the
        Jacobian at the solution: (J^T J)^-1 scaled by the residual variance
        sum r^2 / (m - n), taken separately for the in-plane and the depth residuals (and in
        Huber's M-estimator form for a robust loss; `_covariance`); None for fixed parameters.
    correlation : (11, 11) ndarray
        Correlation matrix of the intrinsics (NaN rows for fixed ones).
    poses : list of TargetPose
    targets : list of TargetResiduals
    spacing_mm : float
    options : FitOptions
    success : bool
    message : str
    nfev : int
    residual_sigma_mm : float
        s, the weighted residual standard deviation (mm).
    warnings : list of str
        Coverage warnings (:func:`coverage_warnings`).
    """

    model: MetricModel
    start_model: MetricModel
    standard_errors: dict
    correlation: np.ndarray
    poses: list
    targets: list
    spacing_mm: float
    options: FitOptions
    success: bool
    message: str
    nfev: int
    residual_sigma_mm: float
    warnings: list = field(default_factory=list)

    @property
    def parameters(self) -> dict[str, float]:
        """Name -> fitted value."""
        return dict(zip(INTRINSIC_NAMES, _intrinsics_of(self.model).tolist()))

    @property
    def residual_mm(self) -> np.ndarray:
        """(N, 3) all residuals (detected - model), mm."""
        return np.concatenate([t.residual_mm for t in self.targets])

    @property
    def n_points(self) -> int:
        return int(sum(len(t.lens_type) for t in self.targets))

    def residual_interval95_mm(self) -> dict[str, list[float]]:
        """2.5 and 97.5 percentiles of the x, y, z residuals over all images (mm)."""
        r = self.residual_mm
        return {axis: _interval95(r[:, k]) for k, axis in enumerate("xyz")}

    def report(self) -> dict:
        """Plain-type summary for the calibration file's ``metric_report`` key."""
        r = self.residual_mm
        types = np.concatenate([t.lens_type for t in self.targets])
        parameters = {}
        for (name, value), unit in zip(self.parameters.items(), INTRINSIC_UNITS):
            se = self.standard_errors.get(name)
            parameters[name] = {"value": float(value), "standard_error": None if se is None else float(se),
                                "unit": unit}
        per_target = []
        for residuals, pose in zip(self.targets, self.poses):
            rr = residuals.residual_mm
            per_target.append({
                "source": residuals.source, "dots": int(residuals.n_dots), "points": int(rr.shape[0]),
                "ignored_detections": int(residuals.n_ignored), "tilt_deg": round(pose.tilt_deg, 3),
                "distance_mm": round(float(pose.translation_mm[2]), 3),
                "residual_95_mm": {axis: _rounded(_interval95(rr[:, k])) for k, axis in enumerate("xyz")},
            })
        z_by_type = {f"type{t}": float(np.median(r[types == t, 2])) for t in range(N_LENS_TYPES) if np.any(types == t)}
        return {
            "method": "thesis 3.4: dot-target images, model eq. 19-23, least squares over intrinsics and poses",
            "residual": self.options.residual,
            "noise_weighting": bool(self.options.noise_weighting),
            "focal_length_mm": float(self.model.focal_length_mm),
            "spacing_mm": float(self.spacing_mm),
            "out_of_plane_downweight": float(self.options.out_of_plane_downweight),
            "loss": self.options.loss,
            "robust_scale": float(self.options.robust_scale),
            "fixed": list(self.options.fixed),
            "targets_used": len(self.targets),
            "points": self.n_points,
            "success": bool(self.success),
            "residual_sigma_weighted_mm": float(self.residual_sigma_mm),
            "parameters": parameters,
            "residual_95_mm": {axis: _rounded(v) for axis, v in self.residual_interval95_mm().items()},
            "residual_rms_mm": {axis: float(np.sqrt(np.mean(r[:, k] ** 2))) for k, axis in enumerate("xyz")},
            "residual_median_z_by_lens_type_mm": z_by_type,
            "residual_95_mm_by_lens_type": {
                f"type{t}": {axis: _rounded(_interval95(r[types == t, k])) for k, axis in enumerate("xyz")}
                for t in range(N_LENS_TYPES) if np.any(types == t)},
            "petzval_combinations": self.petzval_combinations(),
            "targets": per_target,
            "warnings": list(self.warnings),
        }

    def petzval_combinations(self) -> dict[str, float]:
        """The well-determined form of eq. 22c's Petzval term (see `_to_fit_space`).

        ``(1 + dD z') (d1 r^2 + d2 r^4) = (1 + e (z' - B_L)) (c1 r^2 + c2 r^4)`` with
        ``c_i = d_i (1 + dD B_L)`` and ``e = dD / (1 + dD B_L)``: where dD B_L >> 1 (the
        thesis's macro set-up) d1 and dD are nearly degenerate and only c1, c2, e are fixed by
        the data, so compare calibrations by these rather than by d1, d2, dD.
        """
        m = self.model
        gain = 1.0 + m.dD * m.main_lens_image_distance_mm
        return {"c1": float(m.d1 * gain), "c2": float(m.d2 * gain), "e_per_mm": float(m.dD / gain),
                "z_ref_mm": float(m.main_lens_image_distance_mm)}

    def format_report(self) -> str:
        """Human-readable parameter and residual tables."""
        lines = [f"{'parameter':<20s}{'value':>16s}{'std. error':>14s}  unit"]
        for (name, value), unit in zip(self.parameters.items(), INTRINSIC_UNITS):
            se = self.standard_errors.get(name)
            lines.append(f"{name:<20s}{value:>16.6g}{('fixed' if se is None else f'{se:.3g}'):>14s}  {unit}")
        lines.append("")
        lines.append(f"{'target':<40s}{'dots':>6s}{'points':>7s}{'tilt':>7s}  95% residual x / y / z [mm]")
        for residuals, pose in zip(self.targets, self.poses):
            rr = residuals.residual_mm
            cells = " / ".join("({:+.3f}, {:+.3f})".format(*_interval95(rr[:, k])) for k in range(3))
            name = residuals.source if len(residuals.source) <= 39 else "..." + residuals.source[-36:]
            lines.append(f"{name:<40s}{residuals.n_dots:>6d}{rr.shape[0]:>7d}{pose.tilt_deg:>6.1f}d  {cells}")
        overall = self.residual_interval95_mm()
        cells = " / ".join("({:+.3f}, {:+.3f})".format(*overall[a]) for a in "xyz")
        lines.append(f"{'all':<40s}{'':>6s}{self.n_points:>7d}{'':>7s}  {cells}")
        return "\n".join(lines)


def _rounded(values: list[float], digits: int = 5) -> list[float]:
    return [round(float(v), digits) for v in values]


def coverage_warnings(poses: Sequence[TargetPose], targets: Sequence[IndexedTarget], min_tilt_deg: float = 10.0,
                      min_virtual_depth_span: float = 1.5) -> list[str]:
    """Warnings when the targets cover the measurement volume poorly.

    * fewer than `RECOMMENDED_TARGETS` (8) images (the thesis's minimum);
    * no target tilted by ``min_tilt_deg`` or more, or all tilts about one axis (the
      tilts separate T_L from the B_i and expose the depth distortion);
    * the virtual depths of the dots (5-95 percentile) span less than
      ``min_virtual_depth_span``: the depth mapping is then extrapolated.
    """
    warnings = []
    if len(poses) < RECOMMENDED_TARGETS:
        warnings.append(f"only {len(poses)} target image(s) used; the thesis used at least {RECOMMENDED_TARGETS} "
                        f"poses covering the volume: add images at other depths and tilts")
    tilts = np.array([pose.tilt_deg for pose in poses])
    if tilts.size and tilts.max() < min_tilt_deg:
        warnings.append(f"no target is tilted by {min_tilt_deg:g} degrees or more (largest {tilts.max():.1f}): "
                        f"tilted targets (up to ~30 degrees) are needed to separate T_L from the B_i")
    tilted = [pose.normal[:2] for pose, tilt in zip(poses, tilts) if tilt >= 0.5 * min_tilt_deg]
    if len(tilted) >= 2:
        directions = np.array(tilted) / np.linalg.norm(tilted, axis=1, keepdims=True)
        spread = np.linalg.svd(directions, compute_uv=False)
        if spread[-1] < 0.2 * spread[0]:
            warnings.append("all tilted targets are tilted about the same axis: tilt about the other axis too")
    v = np.concatenate([t.points.virtual_depth for t in targets]) if targets else np.zeros(0)
    if v.size:
        lo, hi = np.percentile(v, [5, 95])
        if hi - lo < min_virtual_depth_span:
            warnings.append(f"the dots cover virtual depths {lo:.2f}-{hi:.2f} only: place targets across the "
                            f"whole depth of the volume; depths outside it are extrapolated")
    return warnings
