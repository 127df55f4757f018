"""Metric calibration from images of a planar dot target (thesis section 3.4, eq. 19-23).

numpy/scipy only (no rclpy).  The pipeline, per target image:

1. The dots are located in image space per lens type (x_px, y_px, virtual depth v) by a
   locator (the ETC core in the CLI; any source of :class:`TargetPoints` here).
2. :func:`index_target` merges the up to three per-type detections of a dot, then indexes
   the dots on the grid from the centre outwards by the vectors between neighbours
   (:func:`index_dot_grid`); detections that do not fall on the grid are ignored.
3. The target model is the planar grid ``(a S, b S, 0)`` mm for dot index (a, b) and spacing S.

Then :func:`calibrate_metric` fits the model's T_L, B_0..B_2, x0, y0, k1, k2, d1, d2, dD
(f_L is given) and one 6-DoF pose per image by least squares
(``scipy.optimize.least_squares``, Levenberg-Marquardt or trust-region reflective).

Residual space
--------------
The measurement errors live in image space (x_px, y_px, v), so that is where the residual is
formed: each dot's grid point, moved by its image's pose, is projected into image space
through the model under test (`MetricModel.object_to_image`) and subtracted from the
detection.  Each component is then scaled to object-space millimetres by the local
derivative of the model at the detection (mm per px in x and y, mm of Z per unit of v), and
the depth component is divided by ``w = out_of_plane_downweight`` (default 3; the thesis
used 2-4):

    r = (dX/dx (x - x_model), dY/dy (y - y_model), dZ/dv (v - v_model) / w)   [mm]

so the residuals read like the thesis's object-space distances and ``w`` keeps its meaning.
Two reasons not to do what the thesis did, mapping the detections to object space and
subtracting the posed grid: (1) the noise of v then sits inside the model's nonlinear
argument and biases the fit (errors in variables: 1 % noise in v shrinks the fitted B_i by
about 1 % on the f/2.4 preset); (2) the noise of v, mapped to object space, leaks into X and
Y (the lateral magnification changes with depth) and drowns the precise lateral positions
that fix T_L.  ``FitOptions(residual="object")`` keeps the full local mapping (point (2)
as the thesis; point (1) is avoided either way).  The reported residuals and their 95 %
intervals are the thesis's: detections mapped through the fitted model minus the posed grid.
By default each dot is further weighted by the scatter of its lens type and depth
(``noise_weighting``), and a Cauchy robust loss limits the pull of mislocated dots.

Start values need no hand tuning: the local magnification of the dot grid at each dot,
``M = z'' / Z`` (sensor mm per target mm), gives the image distance ``z'' = f (1 + M)``
(thin lens), and ``z'' = B_L + (v_i - 2) B_i`` is linear in B_L and the B_i, so one linear
least-squares solve over all dots and lens types gives them; the design calculator
(`plen_locate.design.design_for_image_distance`) turns B_L into T_L and the start
`MetricModel`.  Each pose starts from a rigid (Kabsch) fit of the grid to the dots mapped
through that start model.

Coordinates: image space x_px right, y_px down (pixel centres at integers), object space mm
in the camera optical frame (z forward from the main lens, x right, y down), see
`plen_locate.camera`.  Target frame: x along grid index a, y along b, z = 0 on the target.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from .calibration import SensorSpec
from .camera import N_LENS_TYPES, MetricModel
from .design import design_for_image_distance

__all__ = [
    "DOT_CENTROID_RADIUS_PX",
    "INTRINSIC_NAMES",
    "FitOptions",
    "IndexedTarget",
    "MetricCalibrationResult",
    "TargetError",
    "TargetPoints",
    "TargetPose",
    "TargetResiduals",
    "calibrate_metric",
    "coverage_warnings",
    "dot_target_etc_config",
    "estimate_start_model",
    "estimate_start_poses",
    "index_dot_grid",
    "index_target",
    "plan_target_poses",
    "plot_detected_vs_model",
    "plot_residual_histograms",
    "simulate_target_points",
]

#: Fitted intrinsic parameters, in the order of the parameter vector.  ``B0``..``B2`` are
#: ``metric.mla_sensor_distance_mm[0..2]``; the others are the calibration file's keys.
INTRINSIC_NAMES = ("focus_distance_mm", "B0", "B1", "B2", "x0_mm", "y0_mm", "k1", "k2", "d1", "d2", "dD")
INTRINSIC_UNITS = ("mm", "mm", "mm", "mm", "mm", "mm", "1/mm^2", "1/mm^4", "1/mm", "1/mm^3", "1/mm")
# The first stage fits the parameters whose Jacobian columns are non-zero at the start
# (no distortion): x0, y0 and dD only act through k1, k2, d1, d2.
_FIRST_STAGE = ("focus_distance_mm", "B0", "B1", "B2", "k1", "d1")
LOSSES = ("cauchy", "soft_l1", "huber", "arctan", "linear")
METHODS = ("trf", "lm")
RESIDUALS = ("image", "object")
#: Smallest standard deviation of (v - 2) over a lens type's dots for its B_i to get its own start value.
MIN_START_DEPTH_SPREAD = 0.2
#: Fewest images the thesis used; fewer draws a coverage warning.
RECOMMENDED_TARGETS = 8
_FD_STEP = 1e-3  # central-difference step in scaled parameter units


class TargetError(ValueError):
    """A target image that cannot be used; the message starts with its source (file name)."""


# ---------------------------------------------------------------------------------------------
# observations
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TargetPoints:
    """Image-space detections of the dots of one target image, one row per (dot, lens type).

    Attributes
    ----------
    x_px, y_px : (N,) float64
        Virtual point on the sensor grid (px).
    virtual_depth : (N,) float64
        v as measured with lenses of ``lens_type``.
    lens_type : (N,) int64
        0, 1 or 2.
    source : str
        Where the detections come from (file name), used in messages.
    n_invalid : int
        Rows of the input left out for a non-finite value or a lens type outside 0..2
        (e.g. merged estimates, lens type 255); set on construction.
    """

    x_px: np.ndarray
    y_px: np.ndarray
    virtual_depth: np.ndarray
    lens_type: np.ndarray
    source: str = ""
    n_invalid: int = field(default=0, compare=False)

    def __post_init__(self) -> None:
        x = np.asarray(self.x_px, dtype=np.float64).reshape(-1)
        arrays = [x] + [np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
                        for name in ("y_px", "virtual_depth")]
        types = np.asarray(self.lens_type).reshape(-1)
        if any(a.shape != x.shape for a in arrays) or types.shape != x.shape:
            raise ValueError(f"{self.source}: x_px, y_px, virtual_depth and lens_type must have the same length")
        if types.size and (not np.issubdtype(types.dtype, np.integer) and not np.all(types == np.round(types))):
            raise ValueError(f"{self.source}: lens_type must be integers")
        types = types.astype(np.int64)
        keep = np.isfinite(arrays[0]) & np.isfinite(arrays[1]) & np.isfinite(arrays[2]) \
            & (types >= 0) & (types < N_LENS_TYPES)
        object.__setattr__(self, "n_invalid", int(keep.size - np.count_nonzero(keep)))
        object.__setattr__(self, "x_px", arrays[0][keep])
        object.__setattr__(self, "y_px", arrays[1][keep])
        object.__setattr__(self, "virtual_depth", arrays[2][keep])
        object.__setattr__(self, "lens_type", types[keep])
        object.__setattr__(self, "source", str(self.source))

    def __len__(self) -> int:
        return int(self.x_px.shape[0])

    @property
    def xy_px(self) -> np.ndarray:
        """(N, 2) [x_px, y_px]."""
        return np.column_stack([self.x_px, self.y_px])

    def subset(self, rows) -> "TargetPoints":
        return TargetPoints(self.x_px[rows], self.y_px[rows], self.virtual_depth[rows], self.lens_type[rows],
                            self.source)

    @classmethod
    def from_particle_table(cls, table: np.ndarray, source: str = "") -> "TargetPoints":
        """Per-type estimates of a particle table (`plen_locate.particles`); merged rows
        (lens_type 255) and rows without an image-space position are dropped."""
        return cls(table["x_px"], table["y_px"], table["virtual_depth"],
                   table["lens_type"].astype(np.int64), source)


@dataclass(frozen=True)
class IndexedTarget:
    """The on-grid detections of one target image with their dot's grid index.

    Attributes
    ----------
    points : TargetPoints
        Only detections that lie on the grid (at most one per dot and lens type).
    grid_ab : (N, 2) int64
        Grid index (a, b) of each detection's dot; the target model point is (a S, b S, 0).
    n_dots : int
        Dots indexed.
    n_ignored : int
        Detections of the input that were not used (off the grid, a second detection of the
        same dot with the same lens type, or invalid rows: `TargetPoints.n_invalid`).
    spacing_px : float
        Median distance between neighbouring dots in the image (px).
    """

    points: TargetPoints
    grid_ab: np.ndarray
    n_dots: int
    n_ignored: int
    spacing_px: float

    @property
    def source(self) -> str:
        return self.points.source

    def __len__(self) -> int:
        return len(self.points)


def _median_neighbour_distance(xy: np.ndarray) -> float:
    if xy.shape[0] < 2:
        return float("nan")
    distance, _ = cKDTree(xy).query(xy, k=2)
    return float(np.median(distance[:, 1]))


def _start_basis(xy: np.ndarray, tree: cKDTree, point: int, spacing_px: float) -> np.ndarray | None:
    """Two grid vectors at a point from its nearest neighbours, or None if they do not look
    like single grid steps (a missing neighbour would give a double step and halve the index)."""
    distance, neighbours = tree.query(xy[point], k=min(9, xy.shape[0]))
    vectors = xy[neighbours[1:]] - xy[point]
    lengths = distance[1:]
    if lengths.size < 2 or not lengths[0] <= 1.5 * spacing_px:
        return None
    first = vectors[0]
    cosine = np.abs(vectors @ first) / (lengths * lengths[0])
    # the other grid direction: more than 60 degrees from the first, about as long (tilt and
    # perspective change the ratio by far less than 1.6)
    across = np.flatnonzero((cosine < 0.5) & (lengths <= 1.6 * lengths[0]))
    if across.size == 0:
        return None
    second = vectors[across[0]]
    # a right-handed pair in image coordinates keeps (a, b) along (x, y) for a frontal target
    if first[0] * second[1] - first[1] * second[0] < 0:
        second = -second
    return np.array([first, second])


def index_dot_grid(xy_px, tolerance: float = 0.3, start_xy_px=None) -> tuple[np.ndarray, np.ndarray]:
    """Index points on a (perspective-distorted) square grid, from the centre outwards.

    Starting at the point nearest ``start_xy_px`` (default: the median of the points) whose
    nearest neighbours give two plausible grid vectors (single steps, 60-120 degrees apart),
    the grid grows breadth-first: from each indexed point the four neighbours are predicted
    with the local grid vectors (inherited from the point it was reached from and replaced
    by each measured step, so they follow perspective and distortion), and the nearest free
    point within ``tolerance`` x the local spacing is taken.  Points never reached are off
    the grid.

    Parameters
    ----------
    xy_px : (N, 2) array_like
        Dot positions [x_px, y_px], one per dot.
    tolerance : float
        Largest distance of a point from its predicted position, as a fraction of the
        local grid spacing.
    start_xy_px : (2,) array_like, optional

    Returns
    -------
    grid_ab : (N, 2) int64
        Grid index (a, b) of every point (0, 0 at the start point; meaningless off the grid).
    on_grid : (N,) bool
    """
    xy = np.asarray(xy_px, dtype=np.float64).reshape(-1, 2)
    n = xy.shape[0]
    grid_ab = np.zeros((n, 2), dtype=np.int64)
    on_grid = np.zeros(n, dtype=bool)
    if n < 3:
        return grid_ab, on_grid
    tree = cKDTree(xy)
    spacing = _median_neighbour_distance(xy)
    centre = np.median(xy, axis=0) if start_xy_px is None else np.asarray(start_xy_px, dtype=np.float64)
    start, local = None, None
    for candidate in np.argsort(np.hypot(*(xy - centre).T))[:25]:
        local = _start_basis(xy, tree, int(candidate), spacing)
        if local is not None:
            start = int(candidate)
            break
    if start is None:
        return grid_ab, on_grid
    basis = {start: local}
    index_of: dict[tuple[int, int], int] = {(0, 0): start}
    on_grid[start] = True
    queue = deque([start])
    steps = ((1, 0), (-1, 0), (0, 1), (0, -1))
    while queue:
        point = queue.popleft()
        a, b = grid_ab[point]
        local = basis[point]
        tol = tolerance * float(min(np.linalg.norm(local[0]), np.linalg.norm(local[1])))
        for da, db in steps:
            key = (int(a + da), int(b + db))
            if key in index_of:
                continue
            predicted = xy[point] + da * local[0] + db * local[1]
            near_d, near_i = tree.query(predicted, k=min(4, n))
            chosen = next((int(i) for d, i in zip(np.atleast_1d(near_d), np.atleast_1d(near_i))
                           if d <= tol and not on_grid[i]), None)
            if chosen is None:
                continue
            new_basis = local.copy()
            new_basis[0 if da else 1] = (xy[chosen] - xy[point]) * (da + db)  # da + db: the step's sign
            basis[chosen] = new_basis
            index_of[key] = chosen
            grid_ab[chosen] = key
            on_grid[chosen] = True
            queue.append(chosen)
    on_grid &= _homography_inliers(grid_ab, xy, on_grid, tolerance * spacing)
    return grid_ab, on_grid


def _homography_inliers(grid_ab: np.ndarray, xy: np.ndarray, on_grid: np.ndarray, limit_px: float) -> np.ndarray:
    """Indexed points within ``limit_px`` of a homography fitted to all indexed points.

    The image of a planar grid is a homography up to lens distortion (a few px on the
    R5); a point far from it was indexed wrongly (a ghost within the tolerance of a
    missing dot).  Two passes, the second without the first pass's outliers.
    """
    keep = on_grid.copy()
    for _ in range(2):
        rows = np.flatnonzero(keep)
        if rows.size < 5:
            return keep
        src, dst = grid_ab[rows].astype(np.float64), xy[rows]
        mean, scale = dst.mean(axis=0), dst.std() or 1.0
        d = (dst - mean) / scale
        s_mean = src.mean(axis=0)
        s_scale = src.std() or 1.0
        g = (src - s_mean) / s_scale
        ones, zeros = np.ones(rows.size), np.zeros((rows.size, 3))
        sx = np.column_stack([g, ones])
        a = np.concatenate([np.column_stack([sx, zeros, -d[:, :1] * sx]),
                            np.column_stack([zeros, sx, -d[:, 1:] * sx])])
        h = np.linalg.svd(a)[2][-1].reshape(3, 3)
        all_g = (grid_ab.astype(np.float64) - s_mean) / s_scale
        projected = np.column_stack([all_g, np.ones(len(all_g))]) @ h.T
        with np.errstate(all="ignore"):
            predicted = projected[:, :2] / projected[:, 2:] * scale + mean
        keep = on_grid & (np.hypot(*(predicted - xy).T) <= limit_px)
    return keep


def _merge_lens_types(points: TargetPoints, radius_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Group the per-type detections of each dot (within ``radius_px`` of each other).

    Returns the dot label of every detection, the dot positions (mean of members) and a mask
    of the detections kept (one per dot and lens type, the nearest to the dot's centre).
    """
    xy = points.xy_px
    n = xy.shape[0]
    pairs = cKDTree(xy).query_pairs(radius_px, output_type="ndarray")
    graph = coo_matrix((np.ones(pairs.shape[0]), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    n_dots, label = connected_components(graph, directed=False)
    counts = np.bincount(label, minlength=n_dots)
    dot_xy = np.column_stack([np.bincount(label, xy[:, k], minlength=n_dots) for k in range(2)]) / counts[:, None]
    offset = np.hypot(*(xy - dot_xy[label]).T)
    order = np.lexsort((offset, points.lens_type, label))
    first = np.ones(n, dtype=bool)
    same = (label[order][1:] == label[order][:-1]) & (points.lens_type[order][1:] == points.lens_type[order][:-1])
    first[order[1:][same]] = False
    return label, dot_xy, first


def index_target(points: TargetPoints, min_dots: int = 12, tolerance: float = 0.3,
                 merge_fraction: float = 0.25) -> IndexedTarget:
    """Merge the per-type detections of each dot and index the dots on the grid.

    Parameters
    ----------
    points : TargetPoints
    min_dots : int
        Fewest indexed dots (spanning at least 3 grid rows and 3 columns) for the image to
        be used.
    tolerance : float
        See :func:`index_dot_grid`.
    merge_fraction : float
        Detections of different lens types closer than this fraction of the dot spacing
        are the same dot.

    Raises
    ------
    TargetError
        ``"<source>: <why>"`` when the image has too few dots on the grid.
    """
    source = points.source or "target"
    if len(points) == 0:
        raise TargetError(f"{source}: no dots found (blank image?)")
    spacings = [_median_neighbour_distance(points.xy_px[points.lens_type == t]) for t in range(N_LENS_TYPES)]
    spacings = [s for s in spacings if np.isfinite(s)]
    if not spacings:
        raise TargetError(f"{source}: only {len(points)} dot detection(s), need at least {min_dots} dots")
    spacing = float(np.median(spacings))
    label, dot_xy, kept = _merge_lens_types(points, merge_fraction * spacing)
    if dot_xy.shape[0] < min_dots:
        raise TargetError(f"{source}: only {dot_xy.shape[0]} dot(s) found, need at least {min_dots}")
    spacing = _median_neighbour_distance(dot_xy)
    grid_ab, on_grid = index_dot_grid(dot_xy, tolerance)
    n_dots = int(on_grid.sum())
    ab = grid_ab[on_grid]
    if n_dots < min_dots or (n_dots and (np.unique(ab[:, 0]).size < 3 or np.unique(ab[:, 1]).size < 3)):
        raise TargetError(f"{source}: only {n_dots} of {dot_xy.shape[0]} dots lie on a grid of at least "
                          f"3 x 3 dots, need at least {min_dots} (off-grid points or a wrong spacing?)")
    use = kept & on_grid[label]
    rows = np.flatnonzero(use)
    return IndexedTarget(points.subset(rows), grid_ab[label[rows]], n_dots,
                         len(points) - rows.size + points.n_invalid, spacing)


# ---------------------------------------------------------------------------------------------
# the locator of the dots
# ---------------------------------------------------------------------------------------------
#: Centroid window radius of the dot-target locator (px): a defocused dot image is 2-3 px in
#: radius (f/2.4 type 0 near v = 3: 2.4 px), more than the particle locator's 2.5 px window holds.
DOT_CENTROID_RADIUS_PX = 3.5


def dot_target_etc_config(usable_radius_px: float, rim_margin_px: float | None = None, **changes):
    """`EtcConfig` of the ETC locator for dot-target images: per-type estimates, no view near the rim.

    A dot's virtual depth is triangulated only from the micro-images in which its centroid
    window lies wholly inside the usable micro-image: the ETC's completion stage gathers the
    views at the positions predicted by each point, and ``completion_radius_px`` =
    ``usable_radius_px - rim_margin_px`` keeps only those whose prediction is at least
    ``rim_margin_px`` (default: the centroid window radius) from the rim.  Why: a dot image cut
    by the hard micro-image border has its centroid pulled towards the lens centre (0.4-1.1 px
    for the outer 20 % of the radius on the f/2.4 preset, even with the aperture-symmetric
    window), which biases v upwards, and B_i = (z' - B_L) / (v - 2) magnifies that
    1 / (v - 2) fold where the dots are seen at v = 3-4.  Measured on rendered f/2.4 targets
    (8 poses), per lens type and unit v bin, the median v error of lens type 0 fell from
    +1.7..+3 % (ETC defaults) to within 0.1 %, that of types 1 and 2 from +0.1..+0.4 % to
    within 0.1 %; re-triangulating from the same centroids with a rim margin of 2-3.5 px gave
    the same, with 0-1 px not (benchmarks/bench_metric_calibration.py, README).

    The other settings suit dots (few, big, bright, well apart): the larger centroid window
    `DOT_CENTROID_RADIUS_PX` and no small "crowded" window (for big dot images its switch adds
    scatter, there are no neighbours to avoid), a 13 x 13 px background box (a 7 x 7 box sits
    inside a big dot image), images near the rim dropped unless their aperture-symmetric
    window keeps 70 % of its mass, two views suffice for an estimate (near v = 2-3 a dot has
    only 2-4 views per lens type, and few of them away from the rim), two completion rounds
    (the second predicts from the rim-free solution), and no merge of the lens types.

    Parameters
    ----------
    usable_radius_px : float
        The micro-image radius (`MicroLensArray.radius_px`).
    rim_margin_px : float, optional
        Distance from the rim within which views are not used (default: the centroid window radius).
    **changes
        Further `EtcConfig` settings (override the above).

    Raises
    ------
    ValueError
        A margin that leaves no usable part of the micro-image, or an invalid setting.
    """
    from .etc import BestEstimate, EtcConfig

    window = float(changes.get("centroid_radius_px", DOT_CENTROID_RADIUS_PX))
    margin = window if rim_margin_px is None else float(rim_margin_px)
    radius = float(changes.get("usable_radius_px") or usable_radius_px)
    if not (np.isfinite(margin) and 0.0 <= margin < radius):
        raise ValueError(f"rim margin {margin} px must be in [0, {radius}) px (the usable micro-image radius)")
    settings = dict(best_estimate=BestEstimate.NONE, centroid_radius_px=window, crowded_radius_px=0.0,
                    background_half_width_px=6, border_min_kept_fraction=0.7, min_views=2, completion=True,
                    completion_rounds=2, completion_radius_px=radius - margin)
    settings.update(changes)
    return EtcConfig(**settings)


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
    residual for r and A = J^T diag(psi') J.
    """
    r = residual.reshape(-1, 3)
    jac3 = jac.reshape(r.shape[0], 3, -1)
    if loss == "linear":
        psi, psi_slope = r, np.ones_like(r)
    else:
        z = (r / scales) ** 2
        slope = _LOSS_SLOPE[loss](z)
        psi, psi_slope = r * slope, slope + 2.0 * z * _LOSS_CURVATURE[loss](z)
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
    fit is rerun (warm) until the weights settle; the fixed point is the M-estimate the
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


# ---------------------------------------------------------------------------------------------
# synthetic observations (tests, benchmarks, planning a calibration)
# ---------------------------------------------------------------------------------------------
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


# ---------------------------------------------------------------------------------------------
# plots (thesis Figures 30-31)
# ---------------------------------------------------------------------------------------------
def plot_residual_histograms(result: MetricCalibrationResult, path) -> None:
    """Histograms of the x, y, z residuals with fitted normal curves and 95 % intervals (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    residual = result.residual_mm
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for k, (ax, axis) in enumerate(zip(axes, "xyz")):
        values = residual[:, k]
        ax.hist(values, bins=max(10, min(60, values.size // 15)), density=True, color="0.6", edgecolor="0.3")
        mu, sd = float(np.mean(values)), float(np.std(values))
        grid = np.linspace(values.min(), values.max(), 200)
        if sd > 0:
            ax.plot(grid, np.exp(-0.5 * ((grid - mu) / sd) ** 2) / (sd * np.sqrt(2 * np.pi)), "r-", lw=1.5,
                    label=f"normal, sd {sd:.3g} mm")
        lo, hi = _interval95(values)
        for x in (lo, hi):
            ax.axvline(x, color="b", ls="--", lw=1)
        ax.set_title(f"({'abc'[k]}) {axis} residual, 95% in ({lo:+.3f}, {hi:+.3f}) mm", fontsize=9)
        ax.set_xlabel(f"{axis} detected - model [mm]")
        ax.legend(fontsize=8)
    axes[0].set_ylabel("density")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_detected_vs_model(result: MetricCalibrationResult, path, which: Sequence[int] | None = None) -> None:
    """Detected dots (red) over the fitted grid (blue), in-plane and 3D views (PNG).

    ``which``: indices of the targets to show (default: the most frontal and the most tilted).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if which is None:
        tilts = [pose.tilt_deg for pose in result.poses]
        which = sorted({int(np.argmin(tilts)), int(np.argmax(tilts))})
    fig = plt.figure(figsize=(10, 4.5 * len(which)))
    for row, k in enumerate(which):
        target = result.targets[k]
        ax = fig.add_subplot(len(which), 2, 2 * row + 1)
        ax.plot(target.model_mm[:, 0], target.model_mm[:, 1], "bo", ms=6, mfc="none", label="model")
        ax.plot(target.detected_mm[:, 0], target.detected_mm[:, 1], "r.", ms=4, label="detected")
        ax.set_aspect("equal")
        ax.invert_yaxis()
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("y [mm]")
        ax.set_title(f"{target.source} (tilt {result.poses[k].tilt_deg:.1f} deg): in-plane view", fontsize=9)
        ax.legend(fontsize=8, loc="upper right", framealpha=0.9)
        ax3 = fig.add_subplot(len(which), 2, 2 * row + 2, projection="3d")
        ax3.scatter(target.model_mm[:, 0], target.model_mm[:, 2], target.model_mm[:, 1], facecolors="none",
                    edgecolors="b", s=30, depthshade=False, label="model")
        ax3.scatter(target.detected_mm[:, 0], target.detected_mm[:, 2], target.detected_mm[:, 1], c="r", s=5,
                    depthshade=False, label="detected")
        ax3.set_xlabel("x [mm]")
        ax3.set_ylabel("z [mm]")
        ax3.set_zlabel("y [mm]")
        ax3.invert_zaxis()
        ax3.view_init(elev=15, azim=-60)
        ax3.set_title("3D view", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
