"""One fit across the three lens types (#15.1): group and triangulate a particle's micro-images of all types.

A particle has one image-space point p (px) and one distance z' (mm) from the main lens; a lens
of type t with micro-lens-to-sensor distance B_t sees it at the virtual depth
``v_t = 2 + xi / B_t``, ``xi = z' - B_L`` (thesis eq. 22), in its micro-image at
``x = c + (p - c) / v_t``. Multiplied by v_t that is linear in (p, xi):

    p - c - xi (x - c) / B_t = 2 (x - c),

so one weighted linear least squares (3 x 3 normal equations, `_joint_fit`) fits the views of
every type at once; weighting each view by ``1 / v_t^2`` of the previous pass makes its residual
the image-space distance ``|x_predicted - x|`` (px). Two views in neighbouring lenses of any types
give one such fit with one degree of freedom left: its residual is the cross-type epipolar
distance (for one type it is eq. 17's L_e). Neighbours of different types are a pitch apart, not
the sqrt(3) pitches of same-type neighbours, so every point at v >= 2 lies in a triangle of three
adjacent lenses whose micro-images show it: points at v 2-3, which no same-type triangle sees, are
found, and every particle is solved from all of its views.

Steps (each compiled loop with a readable reference, compared by the tests):
`cross_links` (mutual-best pairs between neighbour lenses), `cross_triangles` (lens triangles
whose three views one point explains: the seeds), `solve_joint` (robust fit of groups of views);
`plen_locate.etc.joint` completes the seeds over all types and runs the stages in order.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from plen_locate.etc._shared_kernels import counting_sort, longest_run
from plen_locate.etc.grouping import EpipolarLinks
from plen_locate.etc.lenses import N_DIRECTIONS, LensGraph, LensRuns, lens_runs
from plen_locate.etc.triangulation import (
    TypeEstimates,
    cauchy_weights,
    drop_outliers,
    gather_group_views,
    group_support,
    mean_used_mass,
    one_view_per_lens,
)
from plen_locate.particles import MERGED_LENS_TYPE

#: neighbour directions of a lens: six adjacent lenses and six of its own type
N_LINKS = 2 * N_DIRECTIONS
#: the first half of the directions is searched; each link is stored at both ends
N_FORWARD = N_DIRECTIONS
#: links accept xi this many virtual-depth units (times B) beyond the valid range: a pair's depth is noisy
LINK_DEPTH_SLACK = 0.5


class JointOptics:
    """What the joint fit needs of one camera: its lenses, their adjacency and each lens's 1 / B_t.

    Parameters
    ----------
    graph : LensGraph
    mla_sensor_distance_mm : (3,) array_like
        B_t of the metric calibration (mm), by lens type.
    """

    def __init__(self, graph: LensGraph, mla_sensor_distance_mm):
        self.graph = graph
        self.mla_sensor_distance_mm = np.asarray(mla_sensor_distance_mm, dtype=np.float64)
        self.lens_scale = np.ascontiguousarray(1.0 / self.mla_sensor_distance_mm[graph.types])
        microlens = graph.microlens
        steps = np.array([(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1) if (i, j) != (0, 0)], np.int64)
        vectors = steps[:, :1] * np.asarray(microlens.a1_px) + steps[:, 1:] * np.asarray(microlens.a2_px)
        nearest = np.argsort(np.hypot(vectors[:, 0], vectors[:, 1]), kind="stable")[:N_DIRECTIONS]
        adjacent = steps[nearest[np.argsort(np.arctan2(vectors[nearest, 1], vectors[nearest, 0]))]]
        same_type = graph.direction_steps
        #: (12, 2) lattice steps: the forward halves of the adjacent (a pitch) and the same-type (sqrt 3
        #: pitches) neighbours, then their opposites (direction k + 6 is -k)
        self.steps = np.concatenate([adjacent[:3], same_type[:3], adjacent[3:], same_type[3:]])
        #: (L, 12) the neighbour lens in each direction (-1 off the sensor)
        self.neighbours = np.ascontiguousarray(np.stack([graph.index_of(graph.ij + step) for step in self.steps],
                                                        axis=1))
        #: (T, 3) direction triples (k1, k2, k3) with step k1 + step k3 = step k2: the lens triangles whose edges
        #: are all neighbour links (one type: the thesis's ETC triangle; two or three types: a pitch or two apart)
        self.triangles = np.array([(k1, k2, k3) for k1 in range(N_LINKS) for k2 in range(N_LINKS)
                                   for k3 in range(N_LINKS) if k1 != k2
                                   and np.array_equal(self.steps[k1] + self.steps[k3], self.steps[k2])], np.int64)

    def xi_range_mm(self, virtual_depth_min: float, virtual_depth_max: float) -> tuple[float, float]:
        """xi = z' - B_L (mm) where some lens type's v lies in [virtual_depth_min, virtual_depth_max]."""
        return ((virtual_depth_min - 2.0) * float(self.mla_sensor_distance_mm.min()),
                (virtual_depth_max - 2.0) * float(self.mla_sensor_distance_mm.max()))

    def virtual_depth(self, xi_mm: np.ndarray, lens_type) -> np.ndarray:
        """v_t = 2 + xi / B_t (eq. 22)."""
        return 2.0 + np.asarray(xi_mm) / self.mla_sensor_distance_mm[lens_type]


# ---- pairs ----------------------------------------------------------------------------------------
@njit(cache=True, nogil=True, inline="always")
def _pair_fit(ax, ay, sa, bx, by, sb, cdx, cdy):
    """(xi, residual px) of the one point seen at offsets a (1/B = sa) and b (sb) of lenses c_b + (cdx, cdy), c_b.

    ``p = c_a + v_a o_a = c_b + v_b o_b`` with v = 2 + xi s: ``A + xi D = 0``,
    ``A = (c_a - c_b) + 2 (o_a - o_b)``, ``D = s_a o_a - s_b o_b``; xi by least squares, the
    residual the part of A across D, divided by the pair's mean v (image px).
    """
    a_x = cdx + 2.0 * (ax - bx)
    a_y = cdy + 2.0 * (ay - by)
    d_x = sa * ax - sb * bx
    d_y = sa * ay - sb * by
    dd = d_x * d_x + d_y * d_y
    if not dd > 0:
        return np.nan, np.inf
    xi = -(a_x * d_x + a_y * d_y) / dd
    v = 2.0 + xi * 0.5 * (sa + sb)
    if not v > 1.0:
        return xi, np.inf
    return xi, abs(a_x * d_y - a_y * d_x) / math.sqrt(dd) / v


def cross_links(xy_px: np.ndarray, lens: np.ndarray, optics: JointOptics, tolerance_px: float, xi_min_mm: float,
                xi_max_mm: float, runs: LensRuns | None = None, *, compiled: bool = True) -> EpipolarLinks:
    """The best mutual partner of every particle image in each neighbour lens (`JointOptics.steps`).

    Parameters
    ----------
    xy_px : (K, 2) float64 [x, y]
    lens : (K,) int64, all in [0, L)
    optics : JointOptics
    tolerance_px : float
        Largest pair residual (`_pair_fit`, px).
    xi_min_mm, xi_max_mm : float
        The pair's xi must lie in this range.
    runs : LensRuns, optional
    compiled : bool
        False: every pair listed in Python and the mutual minima taken from the lists.

    Returns
    -------
    EpipolarLinks
        Over the (K, 12) directions of `JointOptics.steps`: ``distance_px`` the pair residual,
        ``disparity_px`` the pair's xi (mm).
    """
    k_images = xy_px.shape[0]
    partner = np.full((k_images, N_LINKS), -1, np.int64)
    residual = np.full((k_images, N_LINKS), np.nan)
    xi = np.full((k_images, N_LINKS), np.nan)
    if k_images == 0:
        return EpipolarLinks(partner, residual, xi)
    lens = np.ascontiguousarray(lens, dtype=np.int64)
    xy = np.ascontiguousarray(xy_px, dtype=np.float64)
    graph = optics.graph
    if not compiled:
        _links_reference(xy, lens, optics, float(tolerance_px), float(xi_min_mm), float(xi_max_mm), partner,
                         residual, xi)
        return EpipolarLinks(partner, residual, xi)
    runs = runs or lens_runs(lens, graph.n_lenses)
    cross_links_kernel(xy, lens, graph.centres_x, graph.centres_y, optics.lens_scale, runs.order, runs.start,
                       runs.count, optics.neighbours, float(tolerance_px), float(xi_min_mm), float(xi_max_mm),
                       partner, residual, xi)
    return EpipolarLinks(partner, residual, xi)


def _links_reference(xy, lens, optics, tolerance, xi_min, xi_max, partner, residual, xi):
    graph = optics.graph
    offset = xy - graph.centres_px[lens]
    by_lens = {int(lens_l): np.flatnonzero(lens == lens_l) for lens_l in np.unique(lens)}
    for k in range(N_FORWARD):
        pairs = []
        for i in range(lens.size):
            nb = int(optics.neighbours[lens[i], k])
            for q in by_lens.get(nb, ()) if nb >= 0 else ():
                cd = graph.centres_px[lens[i]] - graph.centres_px[nb]
                fit = _pair_fit(offset[i, 0], offset[i, 1], optics.lens_scale[lens[i]], offset[q, 0], offset[q, 1],
                                optics.lens_scale[nb], cd[0], cd[1])
                good = fit[1] <= tolerance and xi_min <= fit[0] <= xi_max
                pairs.append((i, int(q), fit[0], fit[1] if good else np.inf))
        best_i, best_q = np.full(lens.size, np.inf), np.full(lens.size, np.inf)
        for i, q, _, value in pairs:
            best_i[i] = min(best_i[i], value)
            best_q[q] = min(best_q[q], value)
        for i, q, x, value in pairs:
            if value < np.inf and value == best_i[i] and value == best_q[q]:
                partner[i, k], partner[q, k + N_FORWARD] = q, i
                residual[i, k] = residual[q, k + N_FORWARD] = value
                xi[i, k] = xi[q, k + N_FORWARD] = x


@njit(cache=True, nogil=True)
def cross_links_kernel(xy, lens, centres_x, centres_y, lens_scale, order, start, count, neighbours, tolerance_px,
                       xi_min, xi_max, partner, residual, xi):
    """Mutual-best pairs in the six forward directions of `JointOptics.steps` (see `cross_links`).

    Each (lens, neighbour) block is finished on its own: a pass keeps each image's smallest
    residual, a second links the mutual best (ties: the last in lens order, as
    `grouping.epipolar_kernel`), from the block's pair fits kept by the first.
    """
    n_lenses = start.size
    largest = 0
    for lens_p in range(n_lenses):
        largest = max(largest, count[lens_p])
    best_p = np.empty(largest)
    best_q = np.empty(largest)
    block_value = np.empty((largest, largest))
    block_xi = np.empty((largest, largest))
    for k in range(N_FORWARD):
        for lens_p in range(n_lenses):
            nb = neighbours[lens_p, k]
            if count[lens_p] == 0 or nb < 0 or count[nb] == 0:
                continue
            sa = lens_scale[lens_p]
            sb = lens_scale[nb]
            cdx = centres_x[lens_p] - centres_x[nb]
            cdy = centres_y[lens_p] - centres_y[nb]
            for cq in range(count[nb]):
                best_q[cq] = np.inf
            for ci in range(count[lens_p]):
                i = order[start[lens_p] + ci]
                best = np.inf
                for cq in range(count[nb]):
                    q = order[start[nb] + cq]
                    x, r = _pair_fit(xy[i, 0] - centres_x[lens_p], xy[i, 1] - centres_y[lens_p], sa,
                                     xy[q, 0] - centres_x[nb], xy[q, 1] - centres_y[nb], sb, cdx, cdy)
                    value = r if (r <= tolerance_px and x >= xi_min and x <= xi_max) else np.inf
                    block_value[ci, cq] = value
                    block_xi[ci, cq] = x
                    best = min(best, value)
                    best_q[cq] = min(best_q[cq], value)
                best_p[ci] = best
            for ci in range(count[lens_p]):
                if best_p[ci] == np.inf:
                    continue
                i = order[start[lens_p] + ci]
                for cq in range(count[nb]):
                    q = order[start[nb] + cq]
                    value = block_value[ci, cq]
                    x = block_xi[ci, cq]
                    if value == best_p[ci] and value == best_q[cq]:
                        partner[i, k] = q
                        partner[q, k + N_FORWARD] = i
                        residual[i, k] = value
                        residual[q, k + N_FORWARD] = value
                        xi[i, k] = x
                        xi[q, k + N_FORWARD] = x


# ---- the joint fit --------------------------------------------------------------------------------
@njit(cache=True, nogil=True, inline="always")
def _joint_fit(x, y, cx, cy, s, w, n, xi_prev, residual, solution):
    """Weighted least squares of one point's views ``[:n]`` in (p, xi) (module docstring).

    Views weigh ``w / v^2`` with v of ``xi_prev`` (NaN: ``w``). Writes ``residual[:n]`` (image
    px, inf where v <= 0) and ``solution`` = (p_x, p_y, xi, rms, n_views).
    """
    sw = 0.0
    mx = 0.0
    my = 0.0
    for i in range(n):
        sw += w[i]
        mx += w[i] * cx[i]
        my += w[i] * cy[i]
    safe = sw if sw > 0 else 1.0
    mx /= safe
    my /= safe
    big_s = 0.0
    gx = 0.0
    gy = 0.0
    hx = 0.0
    hy = 0.0
    q = 0.0
    kk = 0.0
    count = 0
    for i in range(n):
        wi = w[i]
        if math.isfinite(xi_prev):
            v = 2.0 + xi_prev * s[i]
            wi = wi / (v * v) if v > 0.5 else wi * 4.0
        ox = x[i] - cx[i]
        oy = y[i] - cy[i]
        yx = 2.0 * ox + (cx[i] - mx)
        yy = 2.0 * oy + (cy[i] - my)
        h_x = s[i] * ox
        h_y = s[i] * oy
        big_s += wi
        gx += wi * yx
        gy += wi * yy
        hx += wi * h_x
        hy += wi * h_y
        q += wi * (h_x * h_x + h_y * h_y)
        kk += wi * (h_x * yx + h_y * yy)
        if w[i] > 0:
            count += 1
    xi = np.nan
    px = np.nan
    py = np.nan
    if big_s > 0:
        denominator = q - (hx * hx + hy * hy) / big_s
        if denominator > 1e-12 * max(q, 1e-300):
            xi = ((hx * gx + hy * gy) / big_s - kk) / denominator
            px = (gx + xi * hx) / big_s
            py = (gy + xi * hy) / big_s
    square = 0.0
    for i in range(n):
        v = 2.0 + xi * s[i]
        ox = x[i] - cx[i]
        oy = y[i] - cy[i]
        ex = px - (cx[i] - mx) - v * ox
        ey = py - (cy[i] - my) - v * oy
        r = math.sqrt(ex * ex + ey * ey) / v if v > 0 else np.inf
        if not math.isfinite(r):
            r = np.inf
        residual[i] = r
        if w[i] > 0:
            square += w[i] * r * r
    solution[0] = px + mx
    solution[1] = py + my
    solution[2] = xi
    solution[3] = math.sqrt(square / safe)
    solution[4] = count


def joint_fit(xy_px: np.ndarray, centres_px: np.ndarray, lens_scale: np.ndarray, weight: np.ndarray,
              xi_prev: float = np.nan, *, compiled: bool = True) -> tuple[np.ndarray, float, np.ndarray, float]:
    """One point from its views of any lens types: (p (2,) px, xi mm, residuals (n,) px, rms px).

    Parameters
    ----------
    xy_px, centres_px : (n, 2) float64 [x, y]
        The views and their lens centres.
    lens_scale : (n,) float64
        1 / B_t of each view's lens (1/mm).
    weight : (n,) float64
    xi_prev : float
        Views weigh ``weight / v_t(xi_prev)^2`` (NaN: ``weight``).
    compiled : bool
        False: `numpy.linalg.lstsq` of the linear system of the module docstring.
    """
    n = xy_px.shape[0]
    if compiled:
        residual, solution = np.empty(n), np.empty(5)
        _joint_fit(np.ascontiguousarray(xy_px[:, 0]), np.ascontiguousarray(xy_px[:, 1]),
                   np.ascontiguousarray(centres_px[:, 0]), np.ascontiguousarray(centres_px[:, 1]),
                   np.ascontiguousarray(lens_scale, dtype=np.float64), np.ascontiguousarray(weight, dtype=np.float64),
                   n, float(xi_prev), residual, solution)
        return solution[:2].copy(), float(solution[2]), residual, float(solution[3])
    offset = xy_px - centres_px
    w = weight / (2.0 + xi_prev * lens_scale) ** 2 if np.isfinite(xi_prev) else weight
    rows = np.zeros((2 * n, 3))
    rows[0::2, 0] = rows[1::2, 1] = 1.0
    rows[0::2, 2], rows[1::2, 2] = -lens_scale * offset[:, 0], -lens_scale * offset[:, 1]
    rhs = (2.0 * offset + centres_px).reshape(-1)
    root = np.sqrt(np.repeat(w, 2))
    solution = np.linalg.lstsq(rows * root[:, None], rhs * root, rcond=None)[0]
    v = 2.0 + solution[2] * lens_scale
    residual = np.hypot(*(solution[:2] - centres_px - v[:, None] * offset).T) / v
    rms = float(np.sqrt(np.sum(weight * residual ** 2) / np.sum(weight)))
    return solution[:2], float(solution[2]), residual, rms


# ---- triangles and groups -------------------------------------------------------------------------
@dataclass(frozen=True)
class TriangleSeeds:
    """The point of every accepted triangle (`cross_triangles`).

    Attributes
    ----------
    xy_px : (N, 2) float64 [x, y], xi_mm : (N,) float64, rms_px : (N,) float64
        Its joint fit: image-space point, z' - B_L, RMS residual of the three views.
    image : (N, 3) int64
        Its three particle images.
    """

    xy_px: np.ndarray
    xi_mm: np.ndarray
    rms_px: np.ndarray
    image: np.ndarray

    def __len__(self) -> int:
        return int(self.xi_mm.shape[0])


def cross_triangles(xy_px: np.ndarray, lens: np.ndarray, optics: JointOptics, links: EpipolarLinks,
                    tolerance_px: float, xi_min_mm: float, xi_max_mm: float, *, compiled: bool = True) -> TriangleSeeds:
    """Triangles of mutually linked images in neighbour lenses that one point explains.

    The triangles are the lens triangles of `JointOptics.triangles` whose three links exist
    (``links`` of `cross_links`), each found once (from its lowest image index); accepted when the
    joint fit of its three views has an RMS residual of at most ``tolerance_px`` and its xi lies
    in [xi_min_mm, xi_max_mm]. Each is a seed: the images a seed predicts are gathered by
    `joint.complete_all_types`, so that chance links between particles never join two of them.
    ``compiled=False``: every triple of mutually linked images listed as sets (the lens triangle
    is not consulted) and fitted by `joint_fit`'s lstsq reference.
    """
    partner = np.ascontiguousarray(links.partner, dtype=np.int64)
    graph = optics.graph
    if not compiled:
        return _triangles_reference(xy_px, lens, optics, partner, tolerance_px, xi_min_mm, xi_max_mm)
    capacity = 8 * partner.shape[0] + 16
    while True:
        seed_xy, seed_xi, seed_rms = np.empty((capacity, 2)), np.empty(capacity), np.empty(capacity)
        seed_image = np.empty((capacity, 3), np.int64)
        n = cross_triangles_kernel(partner, optics.triangles, np.ascontiguousarray(xy_px, dtype=np.float64),
                                   np.ascontiguousarray(lens, dtype=np.int64), graph.centres_x, graph.centres_y,
                                   optics.lens_scale, float(tolerance_px), float(xi_min_mm), float(xi_max_mm),
                                   seed_xy, seed_xi, seed_rms, seed_image)
        if n <= capacity:
            return TriangleSeeds(seed_xy[:n], seed_xi[:n], seed_rms[:n], seed_image[:n])
        capacity = n


def _triangles_reference(xy_px, lens, optics, partner, tolerance_px, xi_min, xi_max) -> TriangleSeeds:
    graph = optics.graph
    linked = [set(int(q) for q in row if q >= 0) for row in partner]
    found = sorted((p, q, r) for p in range(len(linked)) for q in linked[p] for r in linked[p]
                   if p < q < r and r in linked[q])
    rows = []
    for triple in found:
        index = np.array(triple)
        centres = graph.centres_px[lens[index]]
        scale = optics.lens_scale[lens[index]]
        point, xi, _, _ = joint_fit(xy_px[index], centres, scale, np.ones(3), compiled=False)
        point, xi, _, rms = joint_fit(xy_px[index], centres, scale, np.ones(3), xi, compiled=False)
        if rms <= tolerance_px and xi_min <= xi <= xi_max:
            rows.append((point[0], point[1], xi, rms, *triple))
    table = np.array(rows, dtype=np.float64).reshape(-1, 7)
    return TriangleSeeds(table[:, :2], table[:, 2], table[:, 3], table[:, 4:].astype(np.int64))


@njit(cache=True, nogil=True)
def cross_triangles_kernel(partner, triangles, xy, lens, centres_x, centres_y, lens_scale, tolerance_px, xi_min,
                           xi_max, out_xy, out_xi, out_rms, out_image):
    """The accepted triangles of `cross_triangles`, in the order of their lowest image.

    ``triangles`` (T, 3): direction triples (k1, k2, k3); image p's triangle is (p, q =
    partner[p, k1], r = partner[p, k2]) with partner[q, k3] == r, taken where p < q < r. Writes
    the first ``out_xi.size`` of them; returns how many there are.
    """
    k_images = partner.shape[0]
    capacity = out_xi.size
    x, y, cx, cy, s, w, r = np.empty((7, 3))
    w[:] = 1.0
    solution = np.empty(5)
    n = 0
    for p in range(k_images):
        for shape in range(triangles.shape[0]):
            q = partner[p, triangles[shape, 0]]
            t = partner[p, triangles[shape, 1]]
            if q <= p or t <= q or partner[q, triangles[shape, 2]] != t:
                continue
            for e in range(3):
                image = p if e == 0 else (q if e == 1 else t)
                x[e] = xy[image, 0]
                y[e] = xy[image, 1]
                cx[e] = centres_x[lens[image]]
                cy[e] = centres_y[lens[image]]
                s[e] = lens_scale[lens[image]]
            _joint_fit(x, y, cx, cy, s, w, 3, np.nan, r, solution)
            _joint_fit(x, y, cx, cy, s, w, 3, solution[2], r, solution)
            if not (solution[3] <= tolerance_px and solution[2] >= xi_min and solution[2] <= xi_max):
                continue
            if n < capacity:
                out_xy[n, 0] = solution[0]
                out_xy[n, 1] = solution[1]
                out_xi[n] = solution[2]
                out_rms[n] = solution[3]
                out_image[n, 0] = p
                out_image[n, 1] = q
                out_image[n, 2] = t
            n += 1
    return n


# ---- the robust solve of every group --------------------------------------------------------------
@dataclass(frozen=True)
class JointSolveSettings:
    """The robust solve's settings (`EtcConfig`'s: see there)."""

    cut_weight: float | None
    robust_iterations: int
    robust_scale_px: float
    outlier_residual_px: float
    min_views: int
    xi_min_mm: float
    xi_max_mm: float


def solve_joint(optics: JointOptics, image_xy_px: np.ndarray, image_mass: np.ndarray, image_lens: np.ndarray,
                image_cut: np.ndarray, member: np.ndarray, group: np.ndarray, n_groups: int,
                settings: JointSolveSettings, counts: tuple[np.ndarray, np.ndarray] | None = None,
                min_support: float = -np.inf) -> tuple[TypeEstimates, np.ndarray]:
    """Robust joint triangulation of groups of particle images of any types, one estimate per good group.

    As `triangulation.solve_groups` (one view per lens, Cauchy-reweighted passes, the outlier cut,
    ``min_views``, the support test with ``counts``), the fit `_joint_fit`; groups whose xi
    leaves [xi_min_mm, xi_max_mm] are dropped.

    Returns
    -------
    estimates : TypeEstimates
        ``lens_type`` `MERGED_LENS_TYPE`, ``virtual_depth`` the mean of the three types' v.
    xi_mm : (G',) float64
        z' - B_L of each estimate.
    """
    n_groups = int(n_groups)
    out_xy, out_xi = np.empty((n_groups, 2)), np.empty(n_groups)
    out_rms, out_intensity = np.empty(n_groups), np.empty(n_groups)
    out_views, out_source, out_expected, out_found = (np.empty(n_groups, np.int64) for _ in range(4))
    none = np.zeros(0, np.int64)
    expected = none if counts is None else np.ascontiguousarray(counts[0], dtype=np.int64)
    found = none if counts is None else np.ascontiguousarray(counts[1], dtype=np.int64)
    graph = optics.graph
    n = solve_joint_kernel(np.ascontiguousarray(member, dtype=np.int64), np.ascontiguousarray(group, dtype=np.int64),
                           n_groups, np.ascontiguousarray(image_xy_px, dtype=np.float64),
                           np.ascontiguousarray(image_mass, dtype=np.float64),
                           np.ascontiguousarray(image_lens, dtype=np.int64), np.ascontiguousarray(image_cut),
                           graph.centres_x, graph.centres_y, optics.lens_scale, graph.n_lenses,
                           settings.cut_weight is not None, float(settings.cut_weight or 0.0),
                           int(settings.robust_iterations), float(settings.robust_scale_px),
                           float(settings.outlier_residual_px), int(settings.min_views), float(settings.xi_min_mm),
                           float(settings.xi_max_mm), expected, found, float(min_support), out_xy, out_xi, out_views,
                           out_rms, out_intensity, out_source, out_expected, out_found)
    xi = out_xi[:n]
    depth = 2.0 + xi[:, None] / optics.mla_sensor_distance_mm[None, :]
    estimates = TypeEstimates(out_xy[:n], depth.mean(axis=1), np.full(n, MERGED_LENS_TYPE, np.int64), out_views[:n],
                              out_rms[:n], out_intensity[:n], np.full((n, 3), np.nan), out_source[:n],
                              out_expected[:n], out_found[:n])
    return estimates, xi


@njit(cache=True, nogil=True)
def solve_joint_kernel(member, group, n_groups, image_xy, image_mass, image_lens, image_cut, centres_x, centres_y,
                       lens_scale, n_lenses, weigh_cut, cut_weight, robust_iterations, robust_scale_px,
                       outlier_residual_px, min_views, xi_min, xi_max, group_expected, group_found, min_support,
                       out_xy, out_xi, out_views, out_rms, out_intensity, out_source, out_expected, out_found):
    """`solve_joint`'s loop over the groups; the structure of `triangulation.solve_groups_kernel`."""
    by_group, start = counting_sort(group, n_groups)
    members = member[by_group]
    largest = longest_run(start)
    x, y, cx, cy, s, base, weight, residual = np.empty((8, largest))
    lens = np.empty(largest, np.int64)
    solution = np.empty(5)
    best = np.full(n_lenses, -1, np.int64)
    stamp = np.full(n_lenses, -1, np.int64)
    n_out = 0
    for g in range(n_groups):
        n = start[g + 1] - start[g]
        gather_group_views(members, start[g], n, image_xy, image_lens, image_cut, centres_x, centres_y, weigh_cut,
                           cut_weight, lens, x, y, cx, cy, weight, base)
        for m in range(n):
            s[m] = lens_scale[lens[m]]
        _joint_fit(x, y, cx, cy, s, weight, n, np.nan, residual, solution)
        _joint_fit(x, y, cx, cy, s, weight, n, solution[2], residual, solution)
        one_view_per_lens(lens, residual, base, n, g, stamp, best)  # the lowest residual of the first solve
        for _ in range(max(robust_iterations, 1)):
            cauchy_weights(residual, base, weight, n, robust_iterations, robust_scale_px)
            _joint_fit(x, y, cx, cy, s, weight, n, solution[2], residual, solution)
        if drop_outliers(residual, weight, n, outlier_residual_px):
            _joint_fit(x, y, cx, cy, s, weight, n, solution[2], residual, solution)
        xi = solution[2]
        n_views = int(solution[4])
        if not (n_views >= min_views and math.isfinite(xi) and xi >= xi_min and xi <= xi_max):
            continue
        passes, n_expected, n_found = group_support(group_expected, group_found, g, n_views, min_support)
        if not passes:
            continue
        out_xy[n_out, 0] = solution[0]
        out_xy[n_out, 1] = solution[1]
        out_xi[n_out] = xi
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
    index = np.zeros(1, np.int64)
    group = np.zeros(3, np.int64)
    xy = np.arange(3.0)
    links = np.full((1, N_LINKS), -1, np.int64)
    cross_links_kernel(np.zeros((1, 2)), index, one_f, one_f, one_f, index, index, np.ones(1, np.int64), links, 0.5,
                       0.0, 3.0, links.copy(), np.zeros((1, N_LINKS)), np.zeros((1, N_LINKS)))
    cross_triangles_kernel(links, np.zeros((1, 3), np.int64), np.zeros((1, 2)), index, one_f, one_f, one_f, 0.5, 0.0,
                           3.0, np.zeros((1, 2)), one_f.copy(), one_f.copy(), np.zeros((1, 3), np.int64))
    solve_joint_kernel(group, group, 1, np.zeros((3, 2)), xy, group, np.zeros(3, np.bool_), xy, xy, xy, 3, True, 0.1,
                       3, 0.1, 0.3, 3, 0.0, 3.0, index, index, 0.3, np.zeros((1, 2)), one_f.copy(), index.copy(),
                       one_f.copy(), one_f.copy(), index.copy(), index.copy(), index.copy())
