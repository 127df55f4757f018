"""Guided completion of ETC groups: every micro-image a located point must appear in.

An ETC group fixes a virtual point (p, v) of one lens type. The point's image in every lens c
of that type with ``|p - c| <= v R`` is predicted exactly, ``x = c + (p - c) / v``; particle
images found within a tolerance of those predictions join the group (one per lens, each image
to the nearest prediction), so that a particle is triangulated from all of its detected views,
not only from the ones that passed the triangle test. The number of predicted views also gives
a ghost test: a real particle is detected in most of the lenses that should see it, a chance
alignment of unrelated images in few (`Completion.expected`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plen_locate.etc.group_kernels import distinct_points_kernel, match_predictions_kernel, predicted_views_kernel
from plen_locate.etc.grouping import lens_runs
from plen_locate.etc.lenses import LensGraph, LensRuns


@dataclass(frozen=True)
class Completion:
    """Members of the completed groups.

    Attributes
    ----------
    image : (M,) int64
        Index of each member particle image.
    group : (M,) int64
        Its group (the estimate it was predicted from).
    distance_px : (M,) float64
        Distance between the image and its prediction.
    expected : (G,) int64
        Lenses in which each group's point is predicted well inside the micro-image (within
        ``support_radius_px`` of the centre, where a particle image is whole).
    found : (G,) int64
        Of those, the lenses in which a particle image joined the group.
    """

    image: np.ndarray
    group: np.ndarray
    distance_px: np.ndarray
    expected: np.ndarray
    found: np.ndarray


def predicted_views(graph: LensGraph, xy_px: np.ndarray, virtual_depth: np.ndarray, lens_type: np.ndarray,
                    radius_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All (group, lens) pairs whose micro-image shows the group's point within ``radius_px``.

    Returns
    -------
    group : (P,) int64, lens : (P,) int64, x_px : (P, 2) float64 predicted image positions.
    """
    group, lens, x, y, _, _ = _predicted_views(graph, xy_px, virtual_depth, lens_type, radius_px, radius_px)
    return group, lens, np.column_stack([x, y])


def _predicted_views(graph: LensGraph, xy_px: np.ndarray, virtual_depth: np.ndarray, lens_type: np.ndarray,
                     radius_px: float, support_radius_px: float):
    """`predicted_views` as (group, lens, x, y, interior, expected): ``interior`` where the
    prediction lies within ``support_radius_px`` of its lens centre, ``expected`` (G,) their count."""
    n = xy_px.shape[0]
    if n == 0:
        none_i, none_f = np.zeros(0, np.int64), np.zeros(0)
        return none_i, none_i.copy(), none_f, none_f.copy(), np.zeros(0, bool), none_i.copy()
    microlens = graph.microlens
    basis = np.ascontiguousarray(microlens.basis, dtype=np.float64)
    inverse = np.ascontiguousarray(np.linalg.inv(basis))
    step = float(min(np.linalg.norm(microlens.a1_px), np.linalg.norm(microlens.a2_px)))
    origin = np.asarray(microlens.origin_px, dtype=np.float64)
    lookup, ij_min = graph.lattice_lookup
    expected = np.empty(n, np.int64)
    total, group, lens, x, y, interior = predicted_views_kernel(
        np.ascontiguousarray(xy_px[:, 0], dtype=np.float64), np.ascontiguousarray(xy_px[:, 1], dtype=np.float64),
        np.ascontiguousarray(virtual_depth, dtype=np.float64), np.ascontiguousarray(lens_type, dtype=np.int64),
        float(origin[0]), float(origin[1]), inverse, basis, step, float(radius_px), lookup, int(ij_min[0]),
        int(ij_min[1]), graph.centres_x, graph.centres_y, float(support_radius_px) ** 2, expected)
    return group[:total], lens[:total], x[:total], y[:total], interior[:total], expected


def complete(graph: LensGraph, xy_px: np.ndarray, virtual_depth: np.ndarray, lens_type: np.ndarray,
             image_xy_px: np.ndarray, image_lens: np.ndarray, radius_px: float, tolerance_px: float,
             support_radius_px: float | None = None, image_runs: LensRuns | None = None) -> Completion:
    """Gather, for each point, the particle images at its predicted positions.

    Parameters
    ----------
    graph : LensGraph
    xy_px, virtual_depth, lens_type : (G, 2), (G,), (G,)
        The triangulated points and their lens types.
    image_xy_px : (K, 2), image_lens : (K,)
        All particle images of the frame and their lenses.
    radius_px : float
        Predictions farther than this from their lens centre are not used.
    tolerance_px : float
        Largest distance between a prediction and the image that joins the group.
    support_radius_px : float, optional
        Radius of the interior where `Completion.expected` and `Completion.found` are counted
        (default ``radius_px``).
    image_runs : LensRuns, optional
        ``LensRuns.of(image_lens, graph.n_lenses)`` when the caller has it already.
    """
    n_groups = xy_px.shape[0]
    support_radius = radius_px if support_radius_px is None else support_radius_px
    group, lens, x, y, interior, expected = _predicted_views(graph, xy_px, virtual_depth, lens_type, radius_px,
                                                             support_radius)
    empty = Completion(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), expected,
                       np.zeros(n_groups, np.int64))
    k_images = image_xy_px.shape[0]
    if group.size == 0 or k_images == 0:
        return empty
    image_lens = np.ascontiguousarray(image_lens, dtype=np.int64)
    if image_lens.shape != (k_images,) or image_lens.min() < 0 or image_lens.max() >= graph.n_lenses:
        raise ValueError(f"complete: need one lens index in [0, {graph.n_lenses}) per particle image")
    runs = image_runs or lens_runs(image_lens, graph.n_lenses)
    # each prediction takes one image at most
    pair, image, distance = np.empty(group.size, np.int64), np.empty(group.size, np.int64), np.empty(group.size)
    found = np.empty(n_groups, np.int64)
    n = match_predictions_kernel(x, y, lens, group, interior, np.ascontiguousarray(image_xy_px, dtype=np.float64),
                                 runs.order, runs.start, runs.count, float(tolerance_px), pair, image, distance, found)
    return Completion(image[:n], group[pair[:n]], distance[:n], expected, found)


def distinct_points(xy_px: np.ndarray, virtual_depth: np.ndarray, lens_type: np.ndarray, n_views: np.ndarray,
                    xy_tolerance_px: float, depth_tolerance: float, *, compiled: bool = True) -> np.ndarray:
    """Indices of the points to keep when several of one lens type describe the same point.

    Points of one type closer than ``xy_tolerance_px`` in-plane and ``depth_tolerance`` (relative)
    in virtual depth are one point (e.g. an ETC group split in two); of each such set the one
    with the most views is kept (ties: the lowest index). Returns the kept indices, ascending.
    ``compiled=False``: the scipy formulation (k-d tree pairs, sparse connected components)
    the tests compare the compiled sweep (`group_kernels.distinct_points_kernel`) with.
    """
    n = xy_px.shape[0]
    if n < 2:
        return np.arange(n)
    # scaled so that the tolerance ellipsoid is the unit ball
    scaled_x = xy_px[:, 0] / xy_tolerance_px
    scaled_y = xy_px[:, 1] / xy_tolerance_px
    scaled_z = np.log(virtual_depth) / depth_tolerance
    if compiled:
        keep = np.empty(n, np.int64)
        n_keep = distinct_points_kernel(np.ascontiguousarray(scaled_x), np.ascontiguousarray(scaled_y),
                                        np.ascontiguousarray(scaled_z), np.ascontiguousarray(lens_type, dtype=np.int64),
                                        np.ascontiguousarray(n_views, dtype=np.int64), keep)
        return keep[:n_keep]
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    # types kept apart by a large offset
    scaled = np.column_stack([scaled_x, scaled_y, scaled_z, lens_type * 1e6])
    pairs = cKDTree(scaled).query_pairs(1.0, output_type="ndarray")
    if pairs.size == 0:
        return np.arange(n)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    order = np.lexsort((-n_views, label))
    head = np.ones(n, dtype=bool)
    head[1:] = label[order][1:] != label[order][:-1]
    return np.sort(order[head])
