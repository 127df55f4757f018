"""Epipolar grouping, the ETC triangle criterion and the relative-residual filter (thesis 3.3.4-3.3.6).

For a virtual point p at virtual depth v, its image in the lens centred at c is
``x = c + (p - c) / v``, so for two lenses i, j the disparity of its images is
``x_j - x_i = (1 - 1/v) (E_j - E_i)``: parallel to the baseline (the epipolar constraint, L_e
of eq. 17 measures the deviation) with an along-baseline length fixed by v (used here for the
valid depth range and for the consistency of the three edges of a triangle).

Images are sorted by lens once; a compiled loop (`group_kernels.epipolar_kernel`) visits, for every
image and each forward direction, the images of the same-type neighbour lens and keeps the
best candidate per (image, direction). Links are kept only when mutual
(each image is the other's best in that lens), which makes the ETC triangles of the lattice
enumerable from a single vertex: triangle (L, L+n_k, L+n_{k+1}) for k in {0, 1} visits every
lens triangle exactly once.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plen_locate.etc.group_kernels import counting_sort, epipolar_kernel, etc_triangles_kernel, group_members_kernel
from plen_locate.etc.lenses import N_DIRECTIONS, LensGraph, LensRuns


@dataclass(frozen=True)
class EpipolarLinks:
    """The best mutual epipolar partner of every particle image in each of the six directions.

    Attributes
    ----------
    partner : (K, 6) int64
        Image index of the partner in the neighbour lens of direction k, -1 where none.
    distance_px : (K, 6) float64
        L_e of eq. (17) of that link (NaN where none).
    disparity_px : (K, 6) float64
        Along-baseline disparity of that link, ``(x_q - x_p) . e_k`` with e_k the unit baseline.
    """

    partner: np.ndarray
    distance_px: np.ndarray
    disparity_px: np.ndarray


def epipolar_links(xy_px: np.ndarray, lens: np.ndarray, graph: LensGraph, tolerance_px: float,
                   virtual_depth_min: float, virtual_depth_max: float,
                   runs: LensRuns | None = None) -> EpipolarLinks:
    """Link each particle image to its best mutual partner in each same-type neighbour lens.

    Parameters
    ----------
    xy_px : (K, 2) float64 [x, y]
        Particle-image centroids.
    lens : (K,) int64
        Lens table index of each image (all valid, >= 0).
    graph : LensGraph
    tolerance_px : float
        Largest L_e (eq. 17) of a link.
    virtual_depth_min, virtual_depth_max : float
        The implied virtual depth ``1 / (1 - s)``, ``s = disparity / baseline``, must lie in this
        range (widened by the tolerance).
    runs : LensRuns, optional
        ``LensRuns.of(lens, graph.n_lenses)`` when the caller has it already.

    Notes
    -----
    With offsets ``o = x - c`` from the lens centres and the unit baseline e_k of direction k,
    L_e of a pair is ``|t_q - t_p|`` with ``t = o x e_k`` (the offsets' component across the
    baseline) and the along-baseline disparity is ``|E_k| + (o_q - o_p) . e_k``. Images are
    grouped by lens once (a counting sort); the candidates of each image are all images of
    the neighbour lens (a few at most), visited in a compiled loop. Only the three forward
    directions are searched, each pair serving both of its ends.
    """
    k_images = xy_px.shape[0]
    partner = np.full((k_images, N_DIRECTIONS), -1, dtype=np.int64)
    distance = np.full((k_images, N_DIRECTIONS), np.nan)
    disparity = np.full((k_images, N_DIRECTIONS), np.nan)
    if k_images == 0:
        return EpipolarLinks(partner, distance, disparity)
    lens = np.ascontiguousarray(lens, dtype=np.int64)
    if lens.shape != (k_images,) or lens.min() < 0 or lens.max() >= graph.n_lenses:
        raise ValueError(f"epipolar_links: need one lens index in [0, {graph.n_lenses}) per image")
    runs = runs or lens_runs(lens, graph.n_lenses)
    vectors = np.asarray(graph.direction_vectors_px, dtype=np.float64)
    epipolar_kernel(np.ascontiguousarray(xy_px, dtype=np.float64), lens, graph.centres_x, graph.centres_y,
                    runs.order, runs.start, runs.count,
                    np.ascontiguousarray(graph.neighbours),
                    np.ascontiguousarray(vectors[:3, 0]), np.ascontiguousarray(vectors[:3, 1]), float(tolerance_px),
                    float(virtual_depth_min), float(virtual_depth_max), partner, distance, disparity)
    return EpipolarLinks(partner, distance, disparity)


@dataclass(frozen=True)
class EtcGroups:
    """Particle images grouped by the ETC criterion, one group per (particle, lens type).

    Attributes
    ----------
    image : (M,) int64
        Index of each member image in the input arrays (images in no triangle are absent).
    group : (M,) int64
        Group label 0..n_groups-1 of each member.
    mean_distance_px : (M,) float64
        Mean L_e over the member's links that lie in accepted triangles (eq. 18's L_e,i).
    n_groups : int
    n_triangles : int
    """

    image: np.ndarray
    group: np.ndarray
    mean_distance_px: np.ndarray
    n_groups: int
    n_triangles: int


def etc_groups(links: EpipolarLinks, disparity_tolerance_px: float, error_filter_epsilon: float,
               error_filter_floor_px: float, min_views: int) -> EtcGroups:
    """Find the ETC triangles, join triangles sharing an image, apply eq. (18).

    Parameters
    ----------
    links : EpipolarLinks
    disparity_tolerance_px : float
        Largest spread (max - min) of the along-baseline disparities of a triangle's three
        edges (0: not checked).
    error_filter_epsilon : float
        Drop members whose mean L_e exceeds epsilon times the group mean (0: off).
    error_filter_floor_px : float
        Members with mean L_e below this are kept regardless of eq. (18).
    min_views : int
        Groups with fewer members after the filter are dropped.
    """
    partner = np.ascontiguousarray(links.partner, dtype=np.int64)
    k_images = partner.shape[0]
    if partner.size and (partner.ndim != 2 or partner.shape[1] != N_DIRECTIONS or partner.min() < -1
                         or partner.max() >= k_images):
        raise ValueError(f"etc_groups: partner must be (K, {N_DIRECTIONS}) image indices in [-1, K)")
    root = np.empty(k_images, np.int64)
    le_sum = np.empty(k_images)
    degree = np.empty(k_images, np.int64)
    n_triangles = etc_triangles_kernel(partner, np.ascontiguousarray(links.distance_px, dtype=np.float64),
                                       np.ascontiguousarray(links.disparity_px, dtype=np.float64),
                                       float(disparity_tolerance_px), root, le_sum, degree)
    if n_triangles == 0:
        return EtcGroups(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), 0, n_triangles)
    member, group, mean_le = np.empty(k_images, np.int64), np.empty(k_images, np.int64), np.empty(k_images)
    n, n_groups = group_members_kernel(root, le_sum, degree, float(error_filter_epsilon), float(error_filter_floor_px),
                                       int(min_views), member, group, mean_le)
    return EtcGroups(member[:n], group[:n], mean_le[:n], int(n_groups), n_triangles)


def lens_runs(lens: np.ndarray, n_lenses: int) -> LensRuns:
    """``LensRuns.of(lens, n_lenses)`` (the same arrays) by a compiled counting sort.

    Parameters
    ----------
    lens : (K,) int64
        Lens index of each item, all in [0, n_lenses) (not checked).
    n_lenses : int
    """
    order, first = counting_sort(np.ascontiguousarray(lens, dtype=np.int64), int(n_lenses))
    return LensRuns(order, first[:-1], np.diff(first))
