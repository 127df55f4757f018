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

from plen_locate.etc.lenses import LensGraph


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
    n = xy_px.shape[0]
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)))
    if n == 0:
        return empty
    microlens = graph.microlens
    basis = np.asarray(microlens.basis, dtype=np.float64)
    lattice = (xy_px - microlens.origin_px) @ np.linalg.inv(basis).T
    centre_ij = np.rint(lattice).astype(np.int64)
    step = min(np.linalg.norm(microlens.a1_px), np.linalg.norm(microlens.a2_px))
    # lens centres within v R of p: lattice offsets from the rounded centre within v R + one step
    reach = virtual_depth * radius_px + step
    half = np.ceil(reach / (step * np.sqrt(3.0) / 2.0)).astype(np.int64)
    residue = np.mod(lens_type - (centre_ij[:, 0] + 2 * centre_ij[:, 1]), 3)
    groups, lenses, positions = [], [], []
    for m in np.unique(half):
        steps = np.arange(-m, m + 1)
        di, dj = (g.ravel() for g in np.meshgrid(steps, steps))
        vectors = np.column_stack([di, dj]) @ basis.T
        length = np.hypot(vectors[:, 0], vectors[:, 1])
        for r in range(3):
            members = np.flatnonzero((half == m) & (residue == r))
            if members.size == 0:
                continue
            # offsets that reach the lens type of these members and lie within the largest reach
            usable = (np.mod(di + 2 * dj, 3) == r) & (length <= reach[members].max())
            cand_i = centre_ij[members, 0, None] + di[usable][None, :]
            cand_j = centre_ij[members, 1, None] + dj[usable][None, :]
            lens = graph.index_of(np.column_stack([cand_i.ravel(), cand_j.ravel()]))
            group = np.repeat(members, int(usable.sum()))
            on = lens >= 0
            group, lens = group[on], lens[on]
            cx, cy = graph.centres_x[lens], graph.centres_y[lens]
            v = virtual_depth[group]
            ox = (xy_px[group, 0] - cx) / v
            oy = (xy_px[group, 1] - cy) / v
            inside = ox * ox + oy * oy <= radius_px * radius_px
            groups.append(group[inside])
            lenses.append(lens[inside])
            positions.append(np.column_stack([cx[inside] + ox[inside], cy[inside] + oy[inside]]))
    if not groups:
        return empty
    return np.concatenate(groups), np.concatenate(lenses), np.concatenate(positions)


def complete(graph: LensGraph, xy_px: np.ndarray, virtual_depth: np.ndarray, lens_type: np.ndarray,
             image_xy_px: np.ndarray, image_lens: np.ndarray, radius_px: float, tolerance_px: float,
             support_radius_px: float | None = None) -> Completion:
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
    """
    n_groups = xy_px.shape[0]
    group, lens, predicted = predicted_views(graph, xy_px, virtual_depth, lens_type, radius_px)
    support_radius = radius_px if support_radius_px is None else support_radius_px
    offset = predicted - graph.centres_px[lens]
    interior = offset[:, 0] ** 2 + offset[:, 1] ** 2 <= support_radius ** 2
    expected = np.bincount(group[interior], minlength=n_groups).astype(np.int64)
    empty = Completion(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), expected,
                       np.zeros(n_groups, np.int64))
    k_images = image_xy_px.shape[0]
    if group.size == 0 or k_images == 0:
        return empty
    order = np.argsort(image_lens, kind="stable")
    count = np.bincount(image_lens, minlength=graph.n_lenses)
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    n = count[lens]
    total = int(n.sum())
    if total == 0:
        return empty
    pair = np.repeat(np.arange(group.size), n)
    first = np.cumsum(n) - n
    image = order[np.repeat(start[lens] - first, n) + np.arange(total)]
    dx = image_xy_px[image, 0] - predicted[pair, 0]
    dy = image_xy_px[image, 1] - predicted[pair, 1]
    distance = np.hypot(dx, dy)
    close = distance <= tolerance_px
    pair, image, distance = pair[close], image[close], distance[close]
    # each image to its nearest prediction, each prediction to its nearest image
    best_of_image = np.full(k_images, np.inf)
    np.minimum.at(best_of_image, image, distance)
    best_of_pair = np.full(group.size, np.inf)
    np.minimum.at(best_of_pair, pair, distance)
    keep = (distance == best_of_image[image]) & (distance == best_of_pair[pair])
    pair, image, distance = pair[keep], image[keep], distance[keep]
    # exact ties would let an image or a prediction count twice; keep the first of each
    _, unique_image = np.unique(image, return_index=True)
    pair, image, distance = pair[unique_image], image[unique_image], distance[unique_image]
    _, unique_pair = np.unique(pair, return_index=True)
    pair, image, distance = pair[unique_pair], image[unique_pair], distance[unique_pair]
    found = np.bincount(group[pair[interior[pair]]], minlength=n_groups).astype(np.int64)
    return Completion(image, group[pair], distance, expected, found)


def distinct_points(xy_px: np.ndarray, virtual_depth: np.ndarray, lens_type: np.ndarray, n_views: np.ndarray,
                    xy_tolerance_px: float, depth_tolerance: float) -> np.ndarray:
    """Indices of the points to keep when several of one lens type describe the same point.

    Points of one type closer than ``xy_tolerance_px`` in-plane and ``depth_tolerance`` (relative)
    in virtual depth are one point (e.g. an ETC group split in two); of each such set the one
    with the most views is kept.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    n = xy_px.shape[0]
    if n < 2:
        return np.arange(n)
    # scaled so that the tolerance ellipsoid is the unit ball; types kept apart by a large offset
    scaled = np.column_stack([xy_px / xy_tolerance_px, np.log(virtual_depth) / depth_tolerance,
                              lens_type * 1e6])
    pairs = cKDTree(scaled).query_pairs(1.0, output_type="ndarray")
    if pairs.size == 0:
        return np.arange(n)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    order = np.lexsort((-n_views, label))
    head = np.ones(n, dtype=bool)
    head[1:] = label[order][1:] != label[order][:-1]
    return np.sort(order[head])
