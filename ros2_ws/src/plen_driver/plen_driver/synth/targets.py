"""Planar dot calibration targets of the synthetic camera: poses, dot grids, planned poses, simulated detections.

`SyntheticCamera.render_dot_target` renders a target image; `plan_target_poses` and
`simulate_target_points` give the poses and noisy image-space detections a calibration session
would (tests, benchmarks, planning a calibration).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from plen_driver.synth.truth import FrameTruth
from plen_locate.camera import N_LENS_TYPES, MetricModel
from plen_locate.metric_calibration.start import _grid_points_mm
from plen_locate.metric_calibration.targets import TargetPoints

__all__ = ["DotTarget", "Pose", "dot_grid", "plan_target_poses", "simulate_target_points"]


@dataclass(frozen=True)
class Pose:
    """Rigid pose of a target in the camera optical frame: ``x_cam = R @ x_target + t``.

    Attributes
    ----------
    rotation : (3, 3) float64
        Rotation matrix (target axes in camera coordinates).
    translation_mm : (3,) float64
        Target origin in the camera optical frame (mm).
    """

    rotation: np.ndarray
    translation_mm: np.ndarray

    def __post_init__(self) -> None:
        rotation = np.asarray(self.rotation, dtype=np.float64).reshape(3, 3)
        if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-9) or np.linalg.det(rotation) < 0:
            raise ValueError("Pose.rotation must be a proper rotation matrix")
        object.__setattr__(self, "rotation", rotation)
        object.__setattr__(self, "translation_mm", np.asarray(self.translation_mm, dtype=np.float64).reshape(3))

    @classmethod
    def from_euler_deg(cls, rx_deg: float, ry_deg: float, rz_deg: float, translation_mm) -> "Pose":
        """Pose from extrinsic x, y, z rotations (degrees) and a translation (mm)."""
        from scipy.spatial.transform import Rotation

        return cls(Rotation.from_euler("xyz", [rx_deg, ry_deg, rz_deg], degrees=True).as_matrix(), translation_mm)

    @classmethod
    def from_rotvec(cls, rotvec_rad, translation_mm) -> "Pose":
        """Pose from a rotation vector (radians) and a translation (mm)."""
        from scipy.spatial.transform import Rotation

        return cls(Rotation.from_rotvec(rotvec_rad).as_matrix(), translation_mm)

    def apply(self, points_target_mm) -> np.ndarray:
        """Target-frame points (..., 3) mm -> camera optical frame (..., 3) mm."""
        return np.asarray(points_target_mm, dtype=np.float64) @ self.rotation.T + self.translation_mm


def dot_grid(spacing_mm: float, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Dot centres of a planar target, centred on its origin.

    Returns
    -------
    grid_ij : (N, 2) int64
        (column, row) index of each dot.
    target_mm : (N, 3) float64
        Dot centre in the target frame (x along columns, y along rows, z = 0), mm.
    """
    rows, cols = int(shape[0]), int(shape[1])
    if rows <= 0 or cols <= 0 or not spacing_mm > 0:
        raise ValueError(f"dot grid needs positive shape and spacing, got {shape}, {spacing_mm} mm")
    jj, ii = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")
    grid_ij = np.column_stack([ii.ravel(), jj.ravel()]).astype(np.int64)
    target = np.zeros((grid_ij.shape[0], 3))
    target[:, 0] = (grid_ij[:, 0] - (cols - 1) / 2.0) * spacing_mm
    target[:, 1] = (grid_ij[:, 1] - (rows - 1) / 2.0) * spacing_mm
    return grid_ij, target


class DotTarget(NamedTuple):
    """A rendered dot calibration target.

    ``image`` (uint), ``truth`` (per dot: object mm, per-type x, y, v, micro-images; the
    dot's grid index is ``grid_ij[truth.particle_id]``), ``grid_ij`` (N, 2) (column, row),
    ``target_mm`` (N, 3) dot centres in the target frame, ``pose`` the pose used.
    """

    image: np.ndarray
    truth: FrameTruth
    grid_ij: np.ndarray
    target_mm: np.ndarray
    pose: Pose


def plan_target_poses(volume_mm, n_poses: int, max_tilt_deg: float = 30.0,
                      rng: np.random.Generator | None = None,
                      depth_fraction: tuple[float, float] = (0.25, 0.9)) -> list[tuple[np.ndarray, np.ndarray]]:
    """Target poses that cover a measurement volume, as a calibration session should.

    The target centres are spread evenly in depth from ``depth_fraction[0]`` to
    ``depth_fraction[1]`` of the volume's depth, measured from its far face (the far quarter
    is near v = 2, where too few micro-images see a dot for the ETC locator), on the axis
    shifted laterally by up to 10 % of the width; tilts alternate in direction (about x,
    about y, diagonal, ...) with magnitudes up to ``max_tilt_deg`` (the first pose frontal).

    Parameters
    ----------
    volume_mm : ((x_lo, x_hi), (y_lo, y_hi), (z_lo, z_hi))
        Camera optical frame, mm.
    n_poses : int
    max_tilt_deg : float
    rng : numpy Generator, optional
        Jitter of the tilts and lateral offsets (None: none).

    Returns
    -------
    list of (rotation (3, 3), translation_mm (3,)): ``x_camera = R x_target + t``.
    """
    (x_lo, x_hi), (y_lo, y_hi), (z_lo, z_hi) = volume_mm
    near, far = z_hi - np.asarray(depth_fraction, dtype=np.float64)[::-1] * (z_hi - z_lo)
    depths = np.linspace(far, near, n_poses) if n_poses > 1 else np.array([0.5 * (near + far)])
    poses = []
    for k, z in enumerate(depths):
        direction = np.radians(45.0 * k + (rng.uniform(-10, 10) if rng is not None else 0.0))
        fraction = 0.0 if k == 0 else (1.0 if k % 2 else 0.7)
        if rng is not None and k:
            fraction *= rng.uniform(0.85, 1.0)
        tilt = np.radians(max_tilt_deg) * fraction
        axis = np.array([np.cos(direction), np.sin(direction), 0.0])
        rotation = Rotation.from_rotvec(tilt * axis).as_matrix()
        shift = np.zeros(2) if rng is None else rng.uniform(-0.1, 0.1, 2) * [x_hi - x_lo, y_hi - y_lo]
        poses.append((rotation, np.array([0.5 * (x_lo + x_hi) + shift[0], 0.5 * (y_lo + y_hi) + shift[1], z])))
    return poses


def simulate_target_points(model: MetricModel, rotation, translation_mm, spacing_mm: float,
                           grid_shape: tuple[int, int], rng: np.random.Generator, sigma_xy_px: float = 0.3,
                           sigma_v_relative: float = 0.01, virtual_depth_range: tuple[float, float] = (2.0, 9.35),
                           source: str = "") -> tuple[TargetPoints, np.ndarray]:
    """Exact image-space detections of a posed dot grid (`MetricModel.object_to_image`) plus noise.

    Every dot on the sensor whose virtual depth lies in ``virtual_depth_range`` is detected
    once per lens type with Gaussian noise: ``sigma_xy_px`` on x and y, ``sigma_v_relative
    * v`` on v (about what the ETC locator gives on rendered targets).

    Returns
    -------
    points : TargetPoints
    grid_ab : (N, 2) int64
        True grid index of each detection (the target model's origin at the grid centre).
    """
    rows, cols = grid_shape
    bb, aa = np.meshgrid(np.arange(rows) - (rows - 1) // 2, np.arange(cols) - (cols - 1) // 2, indexing="ij")
    ab = np.column_stack([aa.ravel(), bb.ravel()])
    camera = _grid_points_mm(ab, spacing_mm) @ np.asarray(rotation).T + np.asarray(translation_mm)
    out = []
    for t in range(N_LENS_TYPES):
        x, y, v = model.object_to_image(camera[:, 0], camera[:, 1], camera[:, 2], t)
        ok = (x >= 0) & (x <= model.sensor_width_px - 1) & (y >= 0) & (y <= model.sensor_height_px - 1) \
            & (v >= virtual_depth_range[0]) & (v <= virtual_depth_range[1])
        n = int(ok.sum())
        out.append((x[ok] + rng.normal(0, sigma_xy_px, n), y[ok] + rng.normal(0, sigma_xy_px, n),
                    v[ok] * (1.0 + rng.normal(0, sigma_v_relative, n)), np.full(n, t), ab[ok]))
    x, y, v, types, grid = (np.concatenate(parts) for parts in zip(*out))
    return TargetPoints(x, y, v, types, source), grid
