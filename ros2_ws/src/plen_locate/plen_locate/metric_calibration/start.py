"""Start values of the metric fit from the dot grid's local magnification (no hand tuning)."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from plen_locate.calibration import SensorSpec
from plen_locate.camera import N_LENS_TYPES, MetricModel
from plen_locate.design import design_for_image_distance
from plen_locate.metric_calibration.targets import IndexedTarget

#: Smallest standard deviation of (v - 2) over a lens type's dots for its B_i to get its own start value.
MIN_START_DEPTH_SPREAD = 0.2


# ---------------------------------------------------------------------------------------------
# start values
# ---------------------------------------------------------------------------------------------
def _local_magnification(target: IndexedTarget, spacing_mm: float, pixel_size_mm: float) -> np.ndarray:
    """Lateral magnification M (sensor mm / target mm) at each detection's dot (NaN if unknown).

    The largest singular value of the local 2 x 2 grid Jacobian: the direction along the
    tilt axis is neither foreshortened nor changes depth, so it scales by M alone.
    """
    dots, inverse = np.unique(target.grid_ab, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    counts = np.bincount(inverse, minlength=dots.shape[0])
    xy = np.column_stack([np.bincount(inverse, c, minlength=dots.shape[0]) for c in
                          (target.points.x_px, target.points.y_px)]) / counts[:, None]
    where = {tuple(ab): k for k, ab in enumerate(dots.tolist())}
    magnification = np.full(dots.shape[0], np.nan)
    for k, (a, b) in enumerate(dots.tolist()):
        columns = []
        for step in ((1, 0), (0, 1)):
            plus = where.get((a + step[0], b + step[1]))
            minus = where.get((a - step[0], b - step[1]))
            if plus is not None and minus is not None:
                columns.append(0.5 * (xy[plus] - xy[minus]))
            elif plus is not None:
                columns.append(xy[plus] - xy[k])
            elif minus is not None:
                columns.append(xy[k] - xy[minus])
        if len(columns) == 2:
            magnification[k] = np.linalg.svd(np.column_stack(columns), compute_uv=False)[0]
    return (magnification * pixel_size_mm / spacing_mm)[inverse]


def estimate_start_model(targets: Sequence[IndexedTarget], spacing_mm: float, focal_length_mm: float,
                         sensor: SensorSpec) -> MetricModel:
    """Start values of the metric model from the targets alone (no distortion).

    Thin lens: the image distance of a dot is ``z'' = f (1 + M)`` with M its local lateral
    magnification; ``z'' = B_L + (v_i - 2) B_i`` (eq. 20c) is linear in B_L, B_0..B_2, solved
    by least squares over every detection (twice, the second time without points beyond
    4 robust sigmas).  A lens type whose dots' v - 2 spread less than
    `MIN_START_DEPTH_SPREAD` starts at the other types' mean B.  The design calculator then
    gives T_L and the model (`DesignResult.metric_model`).

    Raises
    ------
    ValueError
        If the virtual depths do not vary enough across the targets to separate B_L from
        the B_i (tilt the target or move it in depth).
    """
    depth_offset, types, image_distance = [], [], []
    for target in targets:
        magnification = _local_magnification(target, spacing_mm, sensor.pixel_size_mm)
        ok = np.isfinite(magnification)
        depth_offset.append(target.points.virtual_depth[ok] - 2.0)
        types.append(target.points.lens_type[ok])
        image_distance.append(focal_length_mm * (1.0 + magnification[ok]))
    depth_offset, types, image_distance = (np.concatenate(a) if a else np.zeros(0)
                                           for a in (depth_offset, types, image_distance))
    # a lens type whose dots hardly vary in depth cannot tell its B_i from B_L: it starts at the others' mean
    present = [t for t in range(N_LENS_TYPES)
               if np.count_nonzero(types == t) >= 3 and np.std(depth_offset[types == t]) >= MIN_START_DEPTH_SPREAD]
    use = np.isin(types, present)
    design = np.zeros((int(use.sum()), 1 + len(present)))
    design[:, 0] = 1.0
    for column, t in enumerate(present, start=1):
        design[:, column] = np.where(types[use] == t, depth_offset[use], 0.0)
    image_distance = image_distance[use]
    keep = np.ones(design.shape[0], dtype=bool)
    separable = bool(present)
    for _ in range(2 if separable else 0):
        a = design[keep]
        norms = np.linalg.norm(a, axis=0)
        solution, _, rank, _ = np.linalg.lstsq(a / norms, image_distance[keep], rcond=None)
        solution = solution / norms
        residual = image_distance - design @ solution
        dof = int(keep.sum()) - design.shape[1]
        if rank < design.shape[1] or dof < 1:
            separable = False
            break
        # relative standard errors of B_L and the B_i
        variance = float(np.sum(residual[keep] ** 2)) / dof
        covariance = np.linalg.pinv(a.T @ a) / np.outer(norms, norms) * variance
        relative = np.sqrt(np.maximum(np.diag(covariance), 0.0)) / np.abs(solution)
        separable = bool(relative[0] < 0.02 and np.all(relative[1:] < 0.2))
        sigma = 1.4826 * np.median(np.abs(residual[keep] - np.median(residual[keep])))
        keep = np.abs(residual) <= 4.0 * max(sigma, 1e-12)
    if not separable:
        raise ValueError(
            "cannot estimate start values: the dots' virtual depths do not vary enough to separate the "
            "main-lens image distance from the micro-lens distances (use tilted targets at several depths)")
    image_distance_tcp = float(solution[0])
    distances = np.full(N_LENS_TYPES, np.nan)
    distances[present] = solution[1:]
    distances[~np.isfinite(distances)] = np.nanmean(distances)
    if not (image_distance_tcp > focal_length_mm and np.all(distances > 0)):
        raise ValueError(f"cannot estimate start values: got B_L = {image_distance_tcp:.4g} mm (focal length "
                         f"{focal_length_mm} mm) and B = {np.round(distances, 4).tolist()} mm; wrong "
                         f"--spacing-mm or --focal-length-mm?")
    v_max = max(2.5, float(np.max(np.concatenate([t.points.virtual_depth for t in targets]))))
    design_result = design_for_image_distance(focal_length_mm, image_distance_tcp, float(distances.max()), v_max,
                                              sensor.width_px * sensor.pixel_size_mm, model="exact")
    return design_result.metric_model(sensor, distances)


def _grid_points_mm(grid_ab: np.ndarray, spacing_mm: float) -> np.ndarray:
    points = np.zeros((grid_ab.shape[0], 3))
    points[:, :2] = grid_ab * spacing_mm
    return points


def _rigid_fit(source: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Proper rotation R and translation t minimising |R source + t - target| (Kabsch)."""
    source_centre = source.mean(axis=0)
    target_centre = target.mean(axis=0)
    covariance = (source - source_centre).T @ (target - target_centre)
    u, _, vt = np.linalg.svd(covariance)
    sign = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rotation = vt.T @ np.diag([1.0, 1.0, sign]) @ u.T
    return rotation, target_centre - rotation @ source_centre


def estimate_start_poses(model: MetricModel, targets: Sequence[IndexedTarget],
                         spacing_mm: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per target, the rigid pose (R (3, 3), t (3,) mm) best fitting the grid to the dots
    mapped to object space through ``model``: ``x_camera = R x_target + t``."""
    poses = []
    for target in targets:
        p = target.points
        detected = np.column_stack(model.image_to_object(p.x_px, p.y_px, p.virtual_depth, p.lens_type))
        poses.append(_rigid_fit(_grid_points_mm(target.grid_ab, spacing_mm), detected))
    return poses
