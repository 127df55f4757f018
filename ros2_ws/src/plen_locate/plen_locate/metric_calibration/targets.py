"""Dot-target observations: per-type detections, the dot grid's indexing, the dot locator's settings."""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from plen_locate.camera import N_LENS_TYPES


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
#: It does not hold every dot image: family camera 4's type 0 (focused at v = 2.09) sees the dots at
#: v = 3.4-4.2 as discs of 2.8-3.4 px (edge ~0.5 px), which it cuts, and the cut centroid keeps part of
#: the start's (peak pixel's) offset (a 3.3 px disc started 1 px off: 0.26 px median error; 4.5 px:
#: 0.004 px). 4.5 px measured over the family (12 poses, 0/3/10 % background, the default run of
#: bench_metric_calibration): camera 4's B_0 +0.54/+0.07/+0.72 -> +0.38/+0.23/+0.35 %, but camera 6's
#: (ring-like spots) +0.21 ->
#: +0.55 % at 0 %, family median max|B_i| 0.154 -> 0.193 %. With camera 6's frames' noise redrawn twice
#: (--noise-seeds 1 2) its B_0 at 0 % is +0.26/+0.29 % (3.5 px) and +0.16/+0.29 % (4.5 px), and camera 4's
#: over 9 rows (--noise-seeds 1 2 3) mean +0.38 % (worst 0.68) and +0.33 % (worst 0.63): the family
#: evidence does not separate the two beyond the noise, so the default stays (#14.3). Since then the window only
#: starts each dot image's centroid: `DotTargetLocator` measures it again, re-centred until it settles in a window
#: sized to the spot (`metric_calibration.dot_centroid`), which removes the cut and the peak pixel's pull whatever
#: the spot's size
DOT_CENTROID_RADIUS_PX = 3.5
#: views of a dot whose predicted position lies closer than this to the micro-image rim are not used
#: (`dot_target_etc_config`; the window radius until #14.3, the same 3.5 px)
DOT_RIM_MARGIN_PX = 3.5
#: the dot locator's band-pass threshold, in units of each frame's noise at the micro-image rims. Higher
#: is not better: it zeroes more of the dim edge of a blurred dot image, and (the likely cause; the trend is
#: what was measured) where a pixel's signal is near the threshold its expected kept value grows with its
#: noise, which the white correction raises towards the rim: the centroid moves outwards, v comes out low.
#: Family camera 4, 10 % background, 12 poses, 4 noise draws: B_0 +0.16/+0.29/+0.55/+0.55 % at 3 sigma,
#: +0.41/+0.92/+0.72/+0.71 % at 6 (#14.3)
DOT_NOISE_THRESHOLD_SIGMAS = 3.0


def dot_target_etc_config(usable_radius_px: float, rim_margin_px: float | None = None, **changes):
    """`EtcConfig` of the ETC locator for dot-target images: per-type estimates, no view near the rim.

    A dot's virtual depth is triangulated only from the micro-images in which it lies well
    inside the usable micro-image: the ETC's completion stage gathers the
    views at the positions predicted by each point, and ``completion_radius_px`` =
    ``usable_radius_px - rim_margin_px`` keeps only those whose prediction is at least
    ``rim_margin_px`` (default `DOT_RIM_MARGIN_PX`, 3.5 px) from the rim.  Why: a dot image cut
    by the hard micro-image border has its centroid pulled towards the lens centre (0.4-1.1 px
    for the outer 20 % of the radius on the f/2.4 preset, even with the aperture-symmetric
    window), which biases v upwards, and B_i = (z' - B_L) / (v - 2) magnifies that
    1 / (v - 2) fold where the dots are seen at v = 3-4.  Measured on rendered f/2.4 targets
    (8 poses), per lens type and unit v bin, the median v error of lens type 0 fell from
    +1.7..+3 % (ETC defaults) to within 0.1 %, that of types 1 and 2 from +0.1..+0.4 % to
    within 0.1 %; re-triangulating from the same centroids with a rim margin of 2-3.5 px gave
    the same, with 0-1 px not (benchmarks/bench_metric_calibration.py, README).

    The other settings suit dots (few, big, bright, well apart): the larger centroid window
    `DOT_CENTROID_RADIUS_PX` (it should hold a whole defocused dot image, see there) and no small
    "crowded" window (for big dot images its switch adds scatter, there are no neighbours to avoid),
    a 13 x 13 px background box (a 7 x 7 box sits inside a big dot image), images near the rim
    dropped unless their aperture-symmetric window keeps 70 % of its mass, two views suffice for an
    estimate (near v = 2-3 a dot has only 2-4 views per lens type, and few of them away from the
    rim), two completion rounds (the second predicts from the rim-free solution), and no merge of
    the lens types.

    The band-pass zeroes values up to `DOT_NOISE_THRESHOLD_SIGMAS` times each frame's own noise
    (measured in the gaps between the micro-images, `plen_locate.etc.frame_pass.FramePass`),
    not at 0: zeroing at 0 keeps the positive half of the noise around every dot, a pedestal
    of ~0.4 sigma that the white correction scales by 1 / white, i.e. one that rises towards
    each micro-image's rim and pulls the dots' centroids outwards, so that v comes out low and
    the B_i high. Found on the camera family (#14.3; synthetic ground truth, family seed 1,
    3 % background, 8 poses): noise-free frames B_i +0.06/+0.08/+0.01 %, with the noise
    +0.57/+0.59/+0.48 % (median outward centroid bias of types 1, 2 +0.007/+0.005 px, v
    -0.10/-0.07 %); a threshold of 0.015 or 0.03 of the white level (~2.5 and 5 sigma at the
    rim there) -0.01/+0.05/-0.04 and -0.01/-0.03/-0.01 %. The background that light the white
    lacks adds its shot noise, which is why the bias grew with it.

    Parameters
    ----------
    usable_radius_px : float
        The micro-image radius (`MicroLensArray.radius_px`).
    rim_margin_px : float, optional
        Distance from the rim within which views are not used (default `DOT_RIM_MARGIN_PX`).
    **changes
        Further `EtcConfig` settings (override the above).

    Raises
    ------
    ValueError
        A margin that leaves no usable part of the micro-image, or an invalid setting.
    """
    from plen_locate.etc import BestEstimate, EtcConfig

    window = float(changes.get("centroid_radius_px", DOT_CENTROID_RADIUS_PX))
    margin = DOT_RIM_MARGIN_PX if rim_margin_px is None else float(rim_margin_px)
    radius = float(changes.get("usable_radius_px") or usable_radius_px)
    if not (np.isfinite(margin) and 0.0 <= margin < radius):
        raise ValueError(f"rim margin {margin} px must be in [0, {radius}) px (the usable micro-image radius)")
    settings = dict(best_estimate=BestEstimate.NONE, centroid_radius_px=window, crowded_radius_px=0.0,
                    background_half_width_px=6, noise_threshold_sigmas=DOT_NOISE_THRESHOLD_SIGMAS,
                    border_min_kept_fraction=0.7, min_views=2, completion=True,
                    completion_rounds=2, completion_radius_px=radius - margin,
                    large_spot_ratio=0.0)  # (etc3, #15: the dots' 13 x 13 band-pass is not hollowing them)
    settings.update(changes)
    return EtcConfig(**settings)
