"""Batched triangulation of ETC groups to (x_px, y_px, v) (thesis 3.3.7).

The image of a virtual point p (pixels) at virtual depth v in the lens centred at c is
``x = c + (p - c) / v``. With ``u = 1/v`` and ``q = p u`` this is linear in (q, u):
``x - c = q - u c``, so the least-squares fit of the image-space residuals is a linear problem,
solved here for all groups at once (one compiled pass over the views, `triangulate_kernel`).
Centring each group's lens centres on their weighted mean makes its 3x3 normal matrix
diagonal, so the solution is a handful of bincounts:

    u = -sum w (d . b) / sum w |d|^2,   q' = sum w b / sum w,   p = q'/u + c_mean,

with ``d = c - c_mean`` and ``b = x - c``. (The thesis minimised point-to-ray distances with
Levenberg-Marquardt; this is the exact image-space least-squares solution of the same model.)
``triangulate(..., compiled=False)`` computes exactly these bincounts.

The locator runs `solve_groups`: one view per lens, Cauchy-reweighted passes and an outlier cut,
each pass this same solve on one group's views (`solve_groups_kernel`); it returns the
`TypeEstimates` the merge works on.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from plen_locate.etc._shared_kernels import counting_sort, longest_run
from plen_locate.etc.lenses import LensGraph


@dataclass(frozen=True)
class TypeEstimates:
    """One triangulated estimate per ETC group (per particle and lens type), before the merge.

    Attributes
    ----------
    xy_px : (G, 2), virtual_depth : (G,), lens_type : (G,) int64, n_views : (G,) int64,
    residual_px : (G,), intensity : (G,), xyz_mm : (G, 3) (NaN without a metric model),
    source : (G,) int64 index of the group each estimate was solved from,
    n_expected : (G,) int64 lenses that should see the whole particle image (after completion;
    else n_views), n_found : (G,) int64 of those, the ones where it was found
    """

    xy_px: np.ndarray
    virtual_depth: np.ndarray
    lens_type: np.ndarray
    n_views: np.ndarray
    residual_px: np.ndarray
    intensity: np.ndarray
    xyz_mm: np.ndarray
    source: np.ndarray
    n_expected: np.ndarray
    n_found: np.ndarray

    @property
    def support(self) -> np.ndarray:
        """Fraction of the lenses that should show the whole particle image in which it was found."""
        return np.where(self.n_expected > 0, self.n_found / np.maximum(self.n_expected, 1), 1.0)

    def __len__(self) -> int:
        return int(self.lens_type.shape[0])

    def subset(self, rows: np.ndarray) -> "TypeEstimates":
        """The estimates at ``rows`` (their ``source`` indices are kept)."""
        return TypeEstimates(*(getattr(self, f)[rows] for f in self.__dataclass_fields__))

    def with_metric(self, xyz_mm: np.ndarray) -> "TypeEstimates":
        """The same estimates with object-space positions."""
        return TypeEstimates(self.xy_px, self.virtual_depth, self.lens_type, self.n_views, self.residual_px,
                             self.intensity, xyz_mm, self.source, self.n_expected, self.n_found)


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
                weight: np.ndarray | None = None, *, compiled: bool = True) -> Triangulation:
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
    compiled : bool
        False: the bincount formulation of the module docstring, which the tests compare the
        compiled pass (`triangulate_kernel`) with.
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
    if not compiled:
        return _triangulate_reference(group, int(n_groups), xy_px, centres_px, w)
    p_x, p_y, v, rms = (np.empty(n_groups) for _ in range(4))
    n_views = np.empty(n_groups, dtype=np.int64)
    residual = np.empty(m)
    triangulate_kernel(group, int(n_groups), np.ascontiguousarray(xy_px[:, 0]), np.ascontiguousarray(xy_px[:, 1]),
                       np.ascontiguousarray(centres_px[:, 0]), np.ascontiguousarray(centres_px[:, 1]), w,
                       p_x, p_y, v, residual, rms, n_views)
    return Triangulation(np.column_stack([p_x, p_y]), v, residual, rms, n_views)

def _triangulate_reference(group: np.ndarray, n_groups: int, xy_px: np.ndarray, centres_px: np.ndarray,
                           w: np.ndarray) -> Triangulation:
    """`triangulate` as bincounts over the views (the closed form of the module docstring)."""
    def total(values):
        return np.bincount(group, values, minlength=n_groups)

    sw = total(w)
    safe = np.where(sw > 0, sw, 1.0)
    mean = np.column_stack([total(w * centres_px[:, 0]), total(w * centres_px[:, 1])]) / safe[:, None]
    d = centres_px - mean[group]
    b = xy_px - centres_px
    dd = total(w * (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]))
    db = total(w * (d[:, 0] * b[:, 0] + d[:, 1] * b[:, 1]))
    q = np.column_stack([total(w * b[:, 0]), total(w * b[:, 1])]) / safe[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(dd > 0, -db / np.where(dd > 0, dd, 1.0), np.nan)
        u = np.where(u > 0, u, np.nan)
        point = q / u[:, None] + mean
        error = b - (q[group] - u[group, None] * d)
        residual = np.sqrt(error[:, 0] ** 2 + error[:, 1] ** 2)
        rms = np.sqrt(total(w * residual * residual) / safe)
        v = 1.0 / u
    n_views = total((w > 0).astype(np.float64)).astype(np.int64)
    return Triangulation(point, v, residual, rms, n_views)



def solve_groups(graph: LensGraph, image_xy_px: np.ndarray, image_mass: np.ndarray, image_lens: np.ndarray,
                 image_cut: np.ndarray, member: np.ndarray, group: np.ndarray, n_groups: int, *,
                 cut_weight: float | None, robust_iterations: int, robust_scale_px: float, outlier_residual_px: float,
                 min_views: int, virtual_depth_min: float, virtual_depth_max: float,
                 counts: tuple[np.ndarray, np.ndarray] | None = None, min_support: float = -np.inf) -> TypeEstimates:
    """Robust triangulation of groups of particle images (one lens type per group), one estimate per good group.

    One view per lens (the best fitting one), then iteratively reweighted least squares with
    Cauchy weights: views spoilt by overlapping particle images fade out. Groups with fewer
    than ``min_views`` views left or a virtual depth outside the range are dropped.

    Parameters
    ----------
    graph : LensGraph
    image_xy_px, image_mass, image_lens, image_cut : (K, 2), (K,), (K,) int64, (K,) bool
        All particle images of the frame: centroid [x, y], mass, lens, cut at the usable rim.
    member, group : (M,) int64
        The images of the groups and each one's group label in [0, n_groups).
    n_groups : int
    cut_weight : float or None
        Weight of a cut image's view (None: cut images weigh 1 like the others).
    robust_iterations : int
        Cauchy-reweighted passes (0: plain weights).
    robust_scale_px, outlier_residual_px : float
        Cauchy scale; views with a larger residual get weight 0 before the last solve.
    min_views : int
    virtual_depth_min, virtual_depth_max : float
    counts : (expected (G,), found (G,)), optional
        The completion's lenses per group; each estimate carries them and groups with a
        support (found / expected) below ``min_support`` are dropped too.
    """
    n_groups = int(n_groups)
    out_xy = np.empty((n_groups, 2))
    out_v, out_rms, out_intensity = np.empty(n_groups), np.empty(n_groups), np.empty(n_groups)
    out_type, out_views, out_source, out_expected, out_found = (np.empty(n_groups, np.int64) for _ in range(5))
    no_counts = np.zeros(0, np.int64)
    expected = no_counts if counts is None else np.ascontiguousarray(counts[0], dtype=np.int64)
    found = no_counts if counts is None else np.ascontiguousarray(counts[1], dtype=np.int64)
    n = solve_groups_kernel(np.ascontiguousarray(member, dtype=np.int64), np.ascontiguousarray(group, dtype=np.int64),
                            n_groups, np.ascontiguousarray(image_xy_px, dtype=np.float64),
                            np.ascontiguousarray(image_mass, dtype=np.float64),
                            np.ascontiguousarray(image_lens, dtype=np.int64), np.ascontiguousarray(image_cut),
                            graph.centres_x, graph.centres_y, graph.types, graph.n_lenses, cut_weight is not None,
                            0.0 if cut_weight is None else float(cut_weight), int(robust_iterations),
                            float(robust_scale_px), float(outlier_residual_px), int(min_views),
                            float(virtual_depth_min), float(virtual_depth_max), expected, found, float(min_support),
                            out_xy, out_v, out_type, out_views, out_rms, out_intensity, out_source, out_expected,
                            out_found)
    return TypeEstimates(out_xy[:n], out_v[:n], out_type[:n], out_views[:n], out_rms[:n], out_intensity[:n],
                         np.full((n, 3), np.nan), out_source[:n], out_expected[:n], out_found[:n])



# ---- compiled kernels of this step ---------------------------------------------------------------
@njit(cache=True, nogil=True)
def triangulate_kernel(group, n_groups, x, y, cx, cy, w, p_x, p_y, v, residual, rms, n_views):
    """Weighted image-space least squares of every group (see `plen_locate.etc.triangulation`)."""
    m = group.size
    sw = np.zeros(n_groups)
    mean_x = np.zeros(n_groups)
    mean_y = np.zeros(n_groups)
    for i in range(m):
        g = group[i]
        sw[g] += w[i]
        mean_x[g] += w[i] * cx[i]
        mean_y[g] += w[i] * cy[i]
    for g in range(n_groups):
        safe = sw[g] if sw[g] > 0 else 1.0
        mean_x[g] /= safe
        mean_y[g] /= safe
    dd = np.zeros(n_groups)
    db = np.zeros(n_groups)
    qx = np.zeros(n_groups)
    qy = np.zeros(n_groups)
    count = np.zeros(n_groups, np.int64)
    for i in range(m):
        g = group[i]
        ddx = cx[i] - mean_x[g]
        ddy = cy[i] - mean_y[g]
        bx = x[i] - cx[i]
        by = y[i] - cy[i]
        dd[g] += w[i] * (ddx * ddx + ddy * ddy)
        db[g] += w[i] * (ddx * bx + ddy * by)
        qx[g] += w[i] * bx
        qy[g] += w[i] * by
        if w[i] > 0:
            count[g] += 1
    u = np.empty(n_groups)
    for g in range(n_groups):
        safe = sw[g] if sw[g] > 0 else 1.0
        qx[g] /= safe
        qy[g] /= safe
        ug = -db[g] / dd[g] if dd[g] > 0 else np.nan
        if not ug > 0:
            ug = np.nan
        u[g] = ug
        p_x[g] = qx[g] / ug + mean_x[g]
        p_y[g] = qy[g] / ug + mean_y[g]
        v[g] = 1.0 / ug
        n_views[g] = count[g]
    square = np.zeros(n_groups)
    for i in range(m):
        g = group[i]
        ex = (x[i] - cx[i]) - (qx[g] - u[g] * (cx[i] - mean_x[g]))
        ey = (y[i] - cy[i]) - (qy[g] - u[g] * (cy[i] - mean_y[g]))
        # sqrt, not hypot: pixel offsets cannot overflow, libm's overflow-safe hypot is a call per view
        r = math.sqrt(ex * ex + ey * ey)
        residual[i] = r
        square[g] += w[i] * r * r
    for g in range(n_groups):
        safe = sw[g] if sw[g] > 0 else 1.0
        rms[g] = math.sqrt(square[g] / safe)


@njit(cache=True, nogil=True, inline="always")
def _finite_or_inf(residual, n):
    """Non-finite residuals ``[:n]`` become inf (a view that cannot be fitted weighs 0)."""
    for i in range(n):
        if not math.isfinite(residual[i]):
            residual[i] = np.inf


@njit(cache=True, nogil=True, inline="always")
def _triangulate_views(x, y, cx, cy, w, n, residual, solution):
    """`triangulate_kernel` for one group's views ``[:n]`` (the same sums in the same order).

    Writes ``residual[:n]`` and ``solution`` = (p_x, p_y, v, rms, n_views).
    """
    sw = 0.0
    mean_x = 0.0
    mean_y = 0.0
    for i in range(n):
        sw += w[i]
        mean_x += w[i] * cx[i]
        mean_y += w[i] * cy[i]
    safe = sw if sw > 0 else 1.0
    mean_x /= safe
    mean_y /= safe
    dd = 0.0
    db = 0.0
    qx = 0.0
    qy = 0.0
    count = 0
    for i in range(n):
        ddx = cx[i] - mean_x
        ddy = cy[i] - mean_y
        bx = x[i] - cx[i]
        by = y[i] - cy[i]
        dd += w[i] * (ddx * ddx + ddy * ddy)
        db += w[i] * (ddx * bx + ddy * by)
        qx += w[i] * bx
        qy += w[i] * by
        if w[i] > 0:
            count += 1
    qx /= safe
    qy /= safe
    u = -db / dd if dd > 0 else np.nan
    if not u > 0:
        u = np.nan
    square = 0.0
    for i in range(n):
        ex = (x[i] - cx[i]) - (qx - u * (cx[i] - mean_x))
        ey = (y[i] - cy[i]) - (qy - u * (cy[i] - mean_y))
        r = math.sqrt(ex * ex + ey * ey)
        residual[i] = r
        square += w[i] * r * r
    solution[0] = qx / u + mean_x
    solution[1] = qy / u + mean_y
    solution[2] = 1.0 / u
    solution[3] = math.sqrt(square / safe)
    solution[4] = count


@njit(cache=True, nogil=True, inline="always")
def gather_group_views(members, first, n, image_xy, image_lens, image_cut, centres_x, centres_y, weigh_cut,
                       cut_weight, lens, x, y, cx, cy, weight, base):
    """A group's ``n`` views ``members[first:first + n]`` into the scratch rows ``[:n]``, in member order.

    Per view: its lens, image point ``x, y`` and lens centre ``cx, cy`` (px), and its weight (1, or
    ``cut_weight`` where ``weigh_cut`` and the image is cut), also kept as ``base``.
    """
    for s in range(n):
        image = members[first + s]
        lens_s = image_lens[image]
        lens[s] = lens_s
        x[s] = image_xy[image, 0]
        y[s] = image_xy[image, 1]
        cx[s] = centres_x[lens_s]
        cy[s] = centres_y[lens_s]
        weight[s] = cut_weight if weigh_cut and image_cut[image] else 1.0
        base[s] = weight[s]


@njit(cache=True, nogil=True, inline="always")
def one_view_per_lens(lens, residual, base, n, g, stamp, best):
    """Of each lens's views ``[:n]`` of group ``g``, all but the lowest residual get ``base`` 0 (ties: the first).

    ``stamp`` / ``best`` ((L,) scratch, shared across groups): the group that last used each lens, its best view.
    """
    for s in range(n):
        lens_s = lens[s]
        if stamp[lens_s] != g:
            stamp[lens_s] = g
            best[lens_s] = s
            continue
        j = best[lens_s]
        if residual[s] < residual[j]:
            base[j] = 0.0
            best[lens_s] = s
        else:
            base[s] = 0.0


@njit(cache=True, nogil=True, inline="always")
def cauchy_weights(residual, base, weight, n, robust_iterations, robust_scale_px):
    """``weight[:n]``: ``base / (1 + (r / scale)^2)`` (``base`` where ``robust_iterations`` is 0)."""
    for s in range(n):
        if robust_iterations:
            r = residual[s] / robust_scale_px
            weight[s] = base[s] / (1.0 + r * r)
        else:
            weight[s] = base[s]


@njit(cache=True, nogil=True, inline="always")
def group_support(group_expected, group_found, g, n_views, min_support):
    """Whether group ``g`` found enough of its expected views: (passes, n expected, n found).

    Without completion counts (``group_expected`` empty) the views used are all there are.
    """
    if group_expected.size == 0:
        return True, n_views, n_views
    n_expected = group_expected[g]
    n_found = group_found[g]
    support = n_found / max(n_expected, 1) if n_expected > 0 else 1.0
    return support >= min_support, n_expected, n_found


@njit(cache=True, nogil=True, inline="always")
def mean_used_mass(weight, n, image_mass, members, first):
    """Mean mass of a group's used views (``weight > 0``); its ``n`` views are ``members[first:first + n]``."""
    used = 0.0
    mass = 0.0
    for m in range(n):
        # the same sum as a bincount of the masses with 0 for the unused views
        if weight[m] > 0:
            used += 1.0
            mass += image_mass[members[first + m]]
        else:
            mass += 0.0
    return mass / max(used, 1.0)


@njit(cache=True, nogil=True, inline="always")
def drop_outliers(residual, weight, n, outlier_residual_px):
    """Views ``[:n]`` with a residual above the limit get weight 0; True when any did."""
    dropped = False
    for s in range(n):
        if residual[s] > outlier_residual_px and weight[s] != 0.0:
            weight[s] = 0.0
            dropped = True
    return dropped


@njit(cache=True, nogil=True)
def solve_groups_kernel(member, group, n_groups, image_xy, image_mass, image_lens, image_cut, centres_x,
                        centres_y, lens_types, n_lenses, weigh_cut, cut_weight, robust_iterations, robust_scale_px,
                        outlier_residual_px, min_views, depth_min, depth_max, group_expected, group_found, min_support,
                        out_xy, out_v, out_type, out_views, out_rms, out_intensity, out_source, out_expected,
                        out_found):
    """Robust triangulation of every group and the estimate of each good one (see `solve_groups`).

    Views are the images ``member`` (rows of ``image_xy``, (K, 2) [x, y]), group ``group``
    (labels in [0, n_groups)); a view weighs 1,
    or ``cut_weight`` where ``weigh_cut`` and the image is cut. One view per (group, lens): the
    best fitting of the first solve (ties: the first); then Cauchy-reweighted passes
    (``robust_iterations``; 0: plain weights), then views with a residual above
    ``outlier_residual_px`` get weight 0 and the group is solved once more. Each group is
    solved on its own views gathered into contiguous scratch (members in their input order,
    so every sum runs in the order of `triangulate_kernel`'s and gives the same bits). Groups
    with at least ``min_views`` views and a finite v in [depth_min, depth_max] are written, in
    group order, to the ``out_*`` arrays ((n_groups, ...) capacity): point, v, lens type (of
    the last member), views used, weighted RMS residual, mean mass of the views used, group
    index, and the group's ``group_expected`` / ``group_found`` lenses (the completion's
    counts; with empty arrays both are the views used). With the counts, groups whose
    support (found / expected, 1 where none are expected) is below ``min_support`` are not
    written either. Returns how many were written.
    """
    by_group, start = counting_sort(group, n_groups)
    members = member[by_group]
    largest = longest_run(start)
    x, y, cx, cy, base, weight, residual = np.empty((7, largest))  # one scratch row each, reused per group
    lens = np.empty(largest, np.int64)
    solution = np.empty(5)
    best = np.full(n_lenses, -1, np.int64)
    stamp = np.full(n_lenses, -1, np.int64)
    n_out = 0
    for g in range(n_groups):
        n = start[g + 1] - start[g]
        gather_group_views(members, start[g], n, image_xy, image_lens, image_cut, centres_x, centres_y, weigh_cut,
                           cut_weight, lens, x, y, cx, cy, weight, base)
        _triangulate_views(x, y, cx, cy, weight, n, residual, solution)
        _finite_or_inf(residual, n)
        one_view_per_lens(lens, residual, base, n, g, stamp, best)  # the lowest residual of the first solve
        for _ in range(max(robust_iterations, 1)):
            cauchy_weights(residual, base, weight, n, robust_iterations, robust_scale_px)
            _triangulate_views(x, y, cx, cy, weight, n, residual, solution)
            _finite_or_inf(residual, n)
        # else the same weights: the last solve stands, bit for bit
        if drop_outliers(residual, weight, n, outlier_residual_px):
            _triangulate_views(x, y, cx, cy, weight, n, residual, solution)
        v = solution[2]
        n_views = int(solution[4])
        if not (n_views >= min_views and math.isfinite(v) and v >= depth_min and v <= depth_max):
            continue
        passes, n_expected, n_found = group_support(group_expected, group_found, g, n_views, min_support)
        if not passes:
            continue
        out_xy[n_out, 0] = solution[0]
        out_xy[n_out, 1] = solution[1]
        out_v[n_out] = v
        out_type[n_out] = lens_types[lens[n - 1]] if n else 0
        out_views[n_out] = n_views
        out_rms[n_out] = solution[3]
        out_intensity[n_out] = mean_used_mass(weight, n, image_mass, members, start[g])
        out_source[n_out] = g
        out_expected[n_out] = n_expected
        out_found[n_out] = n_found
        n_out += 1
    return n_out


def warm_up() -> None:
    """Compile (or load from the cache) this step's kernels for the argument types the locator uses."""
    one_f = np.zeros(1)
    group = np.zeros(3, np.int64)
    xy = np.arange(3.0)
    out = [np.zeros(1) for _ in range(5)]
    index = np.zeros(1, np.int64)
    triangulate_kernel(group, 1, xy, xy, xy, xy, np.ones(3), *out, index.copy())
    solve_groups_kernel(group, group, 1, np.zeros((3, 2)), xy, group, np.zeros(3, np.bool_), xy, xy, group, 3, True,
                        0.1, 3, 0.1, 0.3, 3, 2.0, 12.0, index, index, 0.3, np.zeros((1, 2)), one_f.copy(), index.copy(),
                        index.copy(), one_f.copy(), one_f.copy(), index.copy(), index.copy(), index.copy())
