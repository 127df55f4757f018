"""The least-squares fit of the metric model and the target poses (thesis eq. 19-23)."""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from plen_locate.camera import MetricModel
from plen_locate.metric_calibration.start import _grid_points_mm
from plen_locate.metric_calibration.targets import IndexedTarget

#: Fitted intrinsic parameters, in the order of the parameter vector.  ``B0``..``B2`` are
#: ``metric.mla_sensor_distance_mm[0..2]``; the others are the calibration file's keys.
INTRINSIC_NAMES = ("focus_distance_mm", "B0", "B1", "B2", "x0_mm", "y0_mm", "k1", "k2", "d1", "d2", "dD")
# The first stage fits the parameters whose Jacobian columns are non-zero at the start
# (no distortion): x0, y0 and dD only act through k1, k2, d1, d2.
_FIRST_STAGE = ("focus_distance_mm", "B0", "B1", "B2", "k1", "d1")
LOSSES = ("cauchy", "soft_l1", "huber", "arctan", "linear")
METHODS = ("trf", "lm")
RESIDUALS = ("image", "object")
_FD_STEP = 1e-3  # central-difference step in scaled parameter units


# ---------------------------------------------------------------------------------------------
# the fit
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FitOptions:
    """Settings of :func:`calibrate_metric`.

    Attributes
    ----------
    out_of_plane_downweight : float
        The z residual is divided by this (thesis: 2-4).
    loss : {"cauchy", "soft_l1", "huber", "arctan", "linear"}
        ``least_squares`` loss; a robust one (default cauchy) limits the pull of mislocated
        dots; "linear" is the thesis's plain least squares.  On rendered targets the ETC
        locator's depth residuals have a heavy, one-sided tail (dots seen by few lenses, or
        by a lens type far from its focus); there the Cauchy loss at 1 robust sigma gave a
        model 1.3-1.7 x closer to the truth than soft-L1 at 2.5 sigma
        (benchmarks/bench_metric_calibration.py).
    f_scale_mm : float or None
        Residual scale of a robust loss (weighted mm) for every component; None:
        ``robust_scale`` x the robust sigma of the in-plane and of the depth residuals of the
        linear fit, each for its own components (`_component_scales`).
    robust_scale : float
        See ``f_scale_mm``.
    method : {"lm", "trf"}
        MINPACK's Levenberg-Marquardt ``lm`` (default) or trust-region reflective ``trf``
        (slower: an SVD of the Jacobian in every step).  A robust loss runs as iteratively
        reweighted fits with either (`_robust_fit`).
    fixed : tuple of str
        Names from `INTRINSIC_NAMES` held at their start values.
    residual : {"image", "object"}
        "image" (default): image-space errors each scaled to object mm; "object": the full
        local image-to-object mapping of the errors (module doc, "Residual space").
    noise_weighting : bool
        After the unweighted fit, weight each detection by the inverse of the robust residual
        scatter of its lens type and virtual-depth bin, and fit again (`_noise_weights`).
        The thesis weighted all dots alike (False).
    max_nfev : int
        Most function evaluations per stage.
    min_targets : int
        Fewest usable targets.
    """

    out_of_plane_downweight: float = 3.0
    loss: str = "cauchy"
    robust_scale: float = 1.0
    f_scale_mm: float | None = None
    method: str = "lm"
    fixed: tuple[str, ...] = ()
    noise_weighting: bool = True
    residual: str = "image"
    max_nfev: int = 200
    min_targets: int = 2

    def __post_init__(self) -> None:
        if not (np.isfinite(self.out_of_plane_downweight) and self.out_of_plane_downweight > 0):
            raise ValueError(f"out_of_plane_downweight must be positive, got {self.out_of_plane_downweight}")
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {', '.join(LOSSES)}, got {self.loss!r}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if self.residual not in RESIDUALS:
            raise ValueError(f"residual must be one of {', '.join(RESIDUALS)}, got {self.residual!r}")
        if not (np.isfinite(self.robust_scale) and self.robust_scale > 0):
            raise ValueError(f"robust_scale must be positive, got {self.robust_scale}")
        if self.f_scale_mm is not None and not self.f_scale_mm > 0:
            raise ValueError(f"f_scale_mm must be positive, got {self.f_scale_mm}")
        fixed = tuple(self.fixed)
        unknown = [name for name in fixed if name not in INTRINSIC_NAMES]
        if unknown:
            raise ValueError(f"unknown parameter(s) to fix: {', '.join(unknown)} (known: {', '.join(INTRINSIC_NAMES)})")
        object.__setattr__(self, "fixed", fixed)
        if int(self.min_targets) < 1:
            raise ValueError(f"min_targets must be at least 1, got {self.min_targets}")


def _intrinsics_of(model: MetricModel) -> np.ndarray:
    return np.array([model.focus_distance_mm, *model.mla_sensor_distance_mm, model.x0_mm, model.y0_mm,
                     model.k1, model.k2, model.d1, model.d2, model.dD], dtype=np.float64)


def _model_from(template: MetricModel, p: np.ndarray) -> MetricModel:
    return replace(template, focus_distance_mm=float(p[0]), mla_sensor_distance_mm=p[1:4].copy(),
                   x0_mm=float(p[4]), y0_mm=float(p[5]), k1=float(p[6]), k2=float(p[7]), d1=float(p[8]),
                   d2=float(p[9]), dD=float(p[10]))


# The Petzval term of eq. 22c, (1 + dD z') (d1 r^2 + d2 r^4), is fitted as
# (1 + e (z' - z_ref)) (c1 r^2 + c2 r^4) with z_ref = B_L of the start model:
# c_i = d_i (1 + dD z_ref), e = dD / (1 + dD z_ref).  Both forms are the same function, but
# where dD z' >> 1 (the thesis's macro set-up: dD B_L ~ 400) d1 and dD only act through their
# product and the thesis's parameters are nearly degenerate; (c1, c2, e) are not.
def _to_fit_space(p: np.ndarray, z_ref_mm: float) -> np.ndarray:
    u = p.copy()
    gain = 1.0 + p[10] * z_ref_mm
    u[8], u[9], u[10] = p[8] * gain, p[9] * gain, p[10] / gain
    return u


def _to_physical(u: np.ndarray, z_ref_mm: float) -> np.ndarray:
    p = u.copy()
    inverse_gain = 1.0 - u[10] * z_ref_mm
    with np.errstate(divide="ignore"):
        p[8], p[9], p[10] = u[8] * inverse_gain, u[9] * inverse_gain, u[10] / inverse_gain
    return p


def _fit_scales(model: MetricModel) -> np.ndarray:
    """Typical small changes of each fit-space parameter: the fit works in these units."""
    half_diagonal = 0.5 * model.pixel_size_mm * math.hypot(model.sensor_width_px, model.sensor_height_px)
    b = float(np.mean(model.mla_sensor_distance_mm))
    r2, r4 = half_diagonal**2, half_diagonal**4
    return np.array([1e-3 * model.focus_distance_mm, 1e-3 * model.mla_sensor_distance_mm[0],
                     1e-3 * model.mla_sensor_distance_mm[1], 1e-3 * model.mla_sensor_distance_mm[2],
                     0.05, 0.05, 1e-4 / r2, 1e-4 / r4, 1e-3 * b / r2, 1e-3 * b / r4, 1e-3 / (8.0 * b)])


def _object_jacobian(model: MetricModel, x_px, y_px, v, lens_type) -> np.ndarray:
    """(N, 3, 3) d(x_mm, y_mm, z_mm) / d(x_px, y_px, v) of `MetricModel.image_to_object`."""
    steps = (1e-3, 1e-3, 1e-5)
    jac = np.empty((np.size(x_px), 3, 3))
    base = [np.asarray(x_px, np.float64), np.asarray(y_px, np.float64), np.asarray(v, np.float64)]
    for k, step in enumerate(steps):
        plus = [b + step if i == k else b for i, b in enumerate(base)]
        minus = [b - step if i == k else b for i, b in enumerate(base)]
        up = np.column_stack(model.image_to_object(*plus, lens_type))
        down = np.column_stack(model.image_to_object(*minus, lens_type))
        jac[:, :, k] = (up - down) / (2.0 * step)
    return jac


class _Problem:
    """Stacked observations, the parameter vector and the residuals of one fit (internal).

    Residual of detection n: ``W_n J_n (m_n - m_model_n)``: m = (x_px, y_px, v) measured,
    m_model the image of its grid point under the current pose and model
    (`MetricModel.object_to_image`), J_n = d(object) / d(image) at m_n, its diagonal only
    when ``decoupled`` (fixed during a stage), W_n = diag(1, 1, 1 / out_of_plane_downweight)
    times the noise weights.  See the module doc, "Residual space".

    Parameter vector q (scaled, 0 at the start): the free fit-space intrinsics, then per
    image a small rotation (applied on the left of the start rotation) and the target
    origin given in image space, (x_px, y_px, v) with lens type 1 (its translation is that
    point mapped through the current model).  Anchoring the translation in image space keeps
    the targets where the images put them when T_L or the B_i change; a camera-frame
    translation would have to follow every such change and turns the T_L-distance
    correlation into a long curved valley that Gauss-Newton crawls along.
    """

    ANCHOR_TYPE = 1

    def __init__(self, targets: Sequence[IndexedTarget], spacing_mm: float, start: MetricModel,
                 poses: list[tuple[np.ndarray, np.ndarray]], free: Sequence[str], downweight: float,
                 decoupled: bool = True):
        self.template = start
        self.observed = np.column_stack([np.concatenate([t.points.x_px for t in targets]),
                                         np.concatenate([t.points.y_px for t in targets]),
                                         np.concatenate([t.points.virtual_depth for t in targets])])
        self.types = np.concatenate([t.points.lens_type for t in targets])
        self.image = np.concatenate([np.full(len(t), k) for k, t in enumerate(targets)])
        self.grid_mm = np.concatenate([_grid_points_mm(t.grid_ab, spacing_mm) for t in targets])
        self.n_points = self.observed.shape[0]
        self.n_images = len(targets)
        self.weights = np.array([1.0, 1.0, 1.0 / downweight])
        self.z_ref_mm = start.main_lens_image_distance_mm
        self.u0 = _to_fit_space(_intrinsics_of(start), self.z_ref_mm)
        self.scale = _fit_scales(start)
        self.rotation0 = np.array([r for r, _ in poses])
        translation = np.array([t for _, t in poses])
        self.anchor0 = np.column_stack(start.object_to_image(*translation.T, self.ANCHOR_TYPE))
        self.rotation_scale = 1e-3  # rad
        self.anchor_scale = np.array([0.1, 0.1, 1e-3])  # px, px, virtual depth
        self.point_weights = np.ones((self.n_points, 3))
        self.decoupled = decoupled
        self._set_free(free)
        self._linearise(start)

    def _set_free(self, free: Sequence[str]) -> None:
        self.free = np.array([INTRINSIC_NAMES.index(name) for name in free], dtype=np.int64)
        self.n_free = self.free.size
        self.n_parameters = self.n_free + 6 * self.n_images

    def _linearise(self, model: MetricModel) -> None:
        jac = _object_jacobian(model, *self.observed.T, self.types)
        if self.decoupled:
            jac = jac * np.eye(3)[None]
        self.to_object = jac * (self.weights[None, :] * self.point_weights)[:, :, None]

    def reweighted(self, q: np.ndarray, point_weights: np.ndarray) -> "_Problem":
        """The problem at ``q`` with per-detection, per-component weights (N, 3) on its residuals."""
        other = self.with_start(q, [INTRINSIC_NAMES[i] for i in self.free])
        other.to_object = other.to_object * (point_weights / self.point_weights)[:, :, None]
        other.point_weights = point_weights.copy()
        return other

    # ---- parameter vector -------------------------------------------------------------------
    def fit_intrinsics(self, q: np.ndarray) -> np.ndarray:
        """Fit-space intrinsics u (see `_to_fit_space`)."""
        u = self.u0.copy()
        u[self.free] += self.scale[self.free] * q[: self.n_free]
        return u

    def intrinsics(self, q: np.ndarray) -> np.ndarray:
        """Physical intrinsics in the order of `INTRINSIC_NAMES`."""
        return _to_physical(self.fit_intrinsics(q), self.z_ref_mm)

    def model_of(self, u: np.ndarray) -> MetricModel | None:
        p = _to_physical(u, self.z_ref_mm)
        if not np.all(np.isfinite(p)):
            return None
        try:
            return _model_from(self.template, p)
        except ValueError:
            return None

    def state(self, q: np.ndarray):
        """(model, rotations (K, 3, 3), translations (K, 3) mm) at q; model None if invalid."""
        model = self.model_of(self.fit_intrinsics(q))
        pose = q[self.n_free:].reshape(self.n_images, 6)
        rotation = Rotation.from_rotvec(self.rotation_scale * pose[:, :3]).as_matrix() @ self.rotation0
        if model is None:
            return None, rotation, None
        anchor = self.anchor0 + self.anchor_scale * pose[:, 3:]
        with np.errstate(all="ignore"):
            translation = np.column_stack(model.image_to_object(*anchor.T, self.ANCHOR_TYPE))
        return model, rotation, translation

    def with_start(self, q: np.ndarray, free: Sequence[str]) -> "_Problem":
        """A problem starting at ``q`` of this one, fitting ``free``, re-linearised there."""
        other = object.__new__(_Problem)
        other.__dict__.update(self.__dict__)
        other.u0 = self.fit_intrinsics(q)
        pose = q[self.n_free:].reshape(self.n_images, 6)
        other.rotation0 = self.state(q)[1]
        other.anchor0 = self.anchor0 + self.anchor_scale * pose[:, 3:]
        other._set_free(free)
        model = self.model_of(other.u0)
        if model is not None:
            other._linearise(model)
        return other

    def reported(self, q: np.ndarray, rotation_ref: np.ndarray) -> np.ndarray:
        """Physical intrinsics, then per image the rotation vector of R R_ref^T (rad) and t (mm)."""
        _, rotation, translation = self.state(q)
        small = Rotation.from_matrix(rotation @ np.transpose(rotation_ref, (0, 2, 1))).as_rotvec()
        return np.concatenate([self.intrinsics(q), np.column_stack([small, translation]).ravel()])

    # ---- residuals ----------------------------------------------------------------------------
    def model_mm(self, rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
        """(N, 3) grid points of the detections moved by the poses (camera frame, mm)."""
        return np.einsum("nij,nj->ni", rotation[self.image], self.grid_mm) + translation[self.image]

    def detected_mm(self, model: MetricModel) -> np.ndarray:
        """(N, 3) detections mapped to object space through the model (for the report)."""
        return np.column_stack(model.image_to_object(*self.observed.T, self.types))

    def model_image(self, q: np.ndarray) -> np.ndarray | None:
        """(N, 3) image-space points (x_px, y_px, v) of the posed grid; None where the model fails."""
        model, rotation, translation = self.state(q)
        if model is None or not np.all(np.isfinite(translation)):
            return None
        try:
            with np.errstate(all="ignore"):
                out = np.column_stack(model.object_to_image(*self.model_mm(rotation, translation).T, self.types))
        except ArithmeticError:
            return None
        return out if np.all(np.isfinite(out)) else None

    def _weighted(self, image_points: np.ndarray) -> np.ndarray:
        return np.einsum("nij,nj->ni", self.to_object, self.observed - image_points).ravel()

    def residual(self, q: np.ndarray) -> np.ndarray:
        image_points = self.model_image(q)
        if image_points is None:
            return np.full(3 * self.n_points, 1e6)
        return self._weighted(image_points)

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Dense (3N, n) Jacobian: central differences, the pose columns of all images at once."""
        jac = np.zeros((3 * self.n_points, self.n_parameters))
        base = self.model_image(q)

        def difference(plus, minus):
            up, down = self.model_image(plus), self.model_image(minus)
            if up is not None and down is not None:
                return (self._weighted(up) - self._weighted(down)) / (2.0 * _FD_STEP)
            if base is not None and up is not None:
                return (self._weighted(up) - self._weighted(base)) / _FD_STEP
            if base is not None and down is not None:
                return (self._weighted(base) - self._weighted(down)) / _FD_STEP
            return None

        for column in range(self.n_free):
            plus, minus = q.copy(), q.copy()
            plus[column] += _FD_STEP
            minus[column] -= _FD_STEP
            derivative = difference(plus, minus)
            if derivative is not None:
                jac[:, column] = derivative
        rows = np.arange(3 * self.n_points)
        image_of_row = np.repeat(self.image, 3)
        for k in range(6):
            plus, minus = q.copy(), q.copy()
            plus[self.n_free + k::6] += _FD_STEP
            minus[self.n_free + k::6] -= _FD_STEP
            derivative = difference(plus, minus)
            if derivative is not None:
                jac[rows, self.n_free + 6 * image_of_row + k] = derivative
        return jac
