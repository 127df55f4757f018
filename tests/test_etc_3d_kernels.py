"""The compiled loops of the ETC 3D steps (grouping, completion, triangulation, merge) against their references.

Each reference (in the module of its step, or here) is the numpy / scipy formulation the kernel
replaced (k-d trees, sparse connected components, np.unique relabelling, stable argsort) or a
brute-force loop, on seeded random data that exercises ties, boundaries and outliers.
"""
from __future__ import annotations

import numpy as np
import pytest

from etc_synthetic import small_setup
from plen_locate.etc.completion import complete, distinct_points, predicted_views
from plen_locate.etc.config import BestEstimate
from plen_locate.etc.grouping import (
    EpipolarLinks,
    epipolar_links,
    etc_groups,
    group_members_kernel,
    group_members_reference,
)
from plen_locate.etc.lenses import LensGraph, LensRuns, lens_runs
from plen_locate.etc.merge import Clusters, choose, cluster_estimates
from plen_locate.etc.triangulation import solve_groups_kernel, triangulate


@pytest.fixture(scope="module")
def graph():
    setup = small_setup("macro_f2.4")
    return LensGraph(setup.calibration.microlens, setup.size_px, setup.size_px)


def test_lens_runs_equal_the_stable_argsort():
    rng = np.random.default_rng(1)
    lens = rng.integers(0, 300, 5000)
    lens[:50] = 7  # a crowded lens: its items must keep their order
    compiled, reference = lens_runs(lens, 320), LensRuns.of(lens, 320)
    for field in ("order", "start", "count"):
        np.testing.assert_array_equal(getattr(compiled, field), getattr(reference, field))
    # negative keys are left out; the rest keep their stable order
    from plen_locate.etc._shared_kernels import counting_sort

    keys = np.where(rng.random(lens.size) < 0.2, -1, lens)
    order, first = counting_sort(keys, 320)
    kept = np.flatnonzero(keys >= 0)
    np.testing.assert_array_equal(order, kept[np.argsort(keys[kept], kind="stable")])
    np.testing.assert_array_equal(np.diff(first), np.bincount(keys[kept], minlength=320))


# ---- epipolar links ----------------------------------------------------------------------------
def test_epipolar_links_equal_brute_force_pairs(graph):
    rng = np.random.default_rng(2)
    # crowded lenses (up to ~8 images each) with random offsets: many candidates per lens pair
    lens = rng.integers(0, graph.n_lenses, 6 * graph.n_lenses)
    angle, radius = rng.uniform(0, 2 * np.pi, lens.size), 9.0 * np.sqrt(rng.uniform(0, 1, lens.size))
    xy = graph.centres_px[lens] + radius[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
    links = epipolar_links(xy, lens, graph, 0.5, 2.0, 12.0)
    reference = epipolar_links(xy, lens, graph, 0.5, 2.0, 12.0, compiled=False)
    partner, distance, disparity = reference.partner, reference.distance_px, reference.disparity_px
    assert (partner >= 0).sum() > 1000
    np.testing.assert_array_equal(links.partner, partner)
    np.testing.assert_allclose(links.distance_px, distance, rtol=0, atol=1e-12)
    np.testing.assert_allclose(links.disparity_px, disparity, rtol=0, atol=1e-12)


# ---- ETC groups ----------------------------------------------------------------------------------
@pytest.mark.parametrize("epsilon", [0.0, 1.3])
def test_group_members_equal_unique_relabelling(epsilon):
    rng = np.random.default_rng(3)
    k_images = 4000
    component = rng.integers(0, 600, k_images)
    first = np.full(600, k_images)
    np.minimum.at(first, component, np.arange(k_images))
    root = first[component]  # smallest index of each component, as the union-find leaves it
    degree = np.where(rng.uniform(size=k_images) < 0.8, rng.integers(1, 5, k_images), 0)
    le_sum = rng.exponential(0.15, k_images) * degree
    out = [np.empty(k_images, np.int64), np.empty(k_images, np.int64), np.empty(k_images)]
    n, n_groups = group_members_kernel(root, le_sum, degree, epsilon, 0.1, 5, *out)
    member, group, mean_le, n_reference = group_members_reference(root, le_sum, degree, epsilon, 0.1, 5)
    assert 0 < n_reference < 600 and n_groups == n_reference
    np.testing.assert_array_equal(out[0][:n], member)
    np.testing.assert_array_equal(out[1][:n], group)
    np.testing.assert_array_equal(out[2][:n], mean_le)


def test_etc_groups_of_crossing_triangles_are_joined():
    # two ETC triangles sharing image 2 -> one group of five images
    partner = np.full((6, 6), -1)
    distance = np.full((6, 6), np.nan)
    for p, q, r in ((0, 1, 2), (2, 3, 4)):
        partner[p, 0], partner[p, 1], partner[q, 2] = q, r, r
        partner[q, 3], partner[r, 4], partner[r, 5] = p, p, q
        distance[p, :2] = distance[q, 2:4] = distance[r, 4:] = 0.1
    links = EpipolarLinks(partner, distance, np.zeros((6, 6)))
    groups = etc_groups(links, 0.0, 0.0, 0.1, 3)
    assert groups.n_triangles == 2 and groups.n_groups == 1
    np.testing.assert_array_equal(groups.image, [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(groups.group, 0)
    np.testing.assert_allclose(groups.mean_distance_px, 0.1)


# ---- robust triangulation ------------------------------------------------------------------------
def test_triangulate_equals_the_bincount_reference(graph):
    rng = np.random.default_rng(6)
    n_groups = 400
    point = rng.uniform(60, 450, (n_groups, 2))
    depth = rng.uniform(2.0, 12.0, n_groups)
    group = rng.integers(0, n_groups, 4000)
    lens = rng.integers(0, graph.n_lenses, group.size)
    lens[group < 5] = 0  # groups whose views all lie in one lens: dd = 0, no solution
    centres = graph.centres_px[lens]
    xy = centres + (point[group] - centres) / depth[group][:, None] + rng.normal(0, 0.05, centres.shape)
    weight = np.where(rng.uniform(size=group.size) < 0.2, 0.0, rng.uniform(0.1, 1.0, group.size))
    weight[group == 7] = 0.0  # a group without weight
    compiled = triangulate(group, n_groups, xy, centres, weight)
    reference = triangulate(group, n_groups, xy, centres, weight, compiled=False)
    assert np.isnan(compiled.virtual_depth[:5]).all() and np.isfinite(compiled.virtual_depth[10:]).mean() > 0.9
    np.testing.assert_array_equal(compiled.n_views, reference.n_views)
    for name in ("xy_px", "virtual_depth", "residual_px", "rms_px"):
        np.testing.assert_allclose(getattr(compiled, name), getattr(reference, name), rtol=1e-9, atol=1e-9)
    good = np.isfinite(compiled.virtual_depth) & (compiled.n_views >= 3)
    assert np.median(np.abs(compiled.virtual_depth[good] - depth[good]) / depth[good]) < 0.05


def _solve_reference(member, group, n_groups, x, y, mass, lens, cut, centres, types, weigh_cut, cut_weight,
                     iterations, scale, outlier, min_views, depth_min, depth_max):
    """`triangulate` with numpy glue: best view per (group, lens), Cauchy passes, outliers, estimates."""
    xy = np.column_stack([x[member], y[member]])
    view_lens = lens[member]
    at = centres[view_lens]
    weight = np.ones(member.size)
    if weigh_cut:
        weight[cut[member]] = cut_weight

    def solve(w):
        solution = triangulate(group, n_groups, xy, at, w)
        return solution, np.where(np.isfinite(solution.residual_px), solution.residual_px, np.inf)

    _, residual = solve(weight)
    order = np.lexsort((residual, view_lens, group))  # stable: ties keep the first view
    head = np.ones(order.size, bool)
    head[1:] = (group[order][1:] != group[order][:-1]) | (view_lens[order][1:] != view_lens[order][:-1])
    base = np.zeros(member.size)
    base[order[head]] = weight[order[head]]
    for _ in range(max(iterations, 1)):
        r = residual / scale
        weight = base / (1.0 + r * r) if iterations else base
        _, residual = solve(weight)
    weight = np.where(residual > outlier, 0.0, weight)
    solution, _ = solve(weight)
    v = solution.virtual_depth
    good = (solution.n_views >= min_views) & np.isfinite(v) & (v >= depth_min) & (v <= depth_max)
    used = weight > 0
    n_used = np.bincount(group, used.astype(float), minlength=n_groups)
    intensity = np.bincount(group, np.where(used, mass[member], 0.0), minlength=n_groups) / np.maximum(n_used, 1)
    lens_type = np.zeros(n_groups, np.int64)
    lens_type[group] = types[view_lens]
    keep = np.flatnonzero(good)
    return (solution.xy_px[keep], v[keep], lens_type[keep], solution.n_views[keep], solution.rms_px[keep],
            intensity[keep], keep)


@pytest.mark.parametrize("weigh_cut, cut_weight, iterations", [(False, 1.0, 3), (True, 0.0, 1), (True, 0.1, 0)])
def test_solve_groups_equals_triangulate_with_numpy_glue(graph, weigh_cut, cut_weight, iterations):
    rng = np.random.default_rng(4)
    n_groups = 300
    point = rng.uniform(60, 450, (n_groups, 2))
    depth = rng.uniform(1.5, 12.5, n_groups)  # some outside [2, 12]
    views = []
    for g in range(n_groups):
        near = np.flatnonzero(np.hypot(*(graph.centres_px - point[g]).T) < depth[g] * 11.0)
        chosen = rng.choice(near, min(near.size, rng.integers(1, 14)), replace=False)
        if chosen.size > 2 and rng.uniform() < 0.3:
            chosen = np.append(chosen, chosen[0])  # a second image in one lens
        views += [(g, lens) for lens in chosen]
    group, lens = np.array(views).T
    c = graph.centres_px[lens]
    xy = c + (point[group] - c) / depth[group][:, None] + rng.normal(0, 0.03, c.shape)
    wild = rng.uniform(size=group.size) < 0.1
    xy[wild] += rng.normal(0, 1.0, (wild.sum(), 2))
    shuffle = rng.permutation(group.size)  # groups interleaved, as the ETC groups come
    group, lens, xy = group[shuffle], lens[shuffle], xy[shuffle]
    k_images = group.size + 50  # images in no group too
    member = rng.permutation(k_images)[:group.size]
    x, y, image_lens = np.zeros(k_images), np.zeros(k_images), np.zeros(k_images, np.int64)
    x[member], y[member], image_lens[member] = xy[:, 0], xy[:, 1], lens
    mass = rng.uniform(0.1, 2.0, k_images)
    cut = rng.uniform(size=k_images) < 0.3
    args = (iterations, 0.1, 0.3, 3, 2.0, 12.0)
    # the completion's counts of each group, and the support limit they imply
    group_expected = rng.integers(0, 12, n_groups)
    group_found = np.minimum(group_expected, rng.integers(0, 12, n_groups))
    for counts, min_support in (((), -np.inf), ((group_expected, group_found), 0.3)):
        out = [np.empty((n_groups, 2)), np.empty(n_groups), np.empty(n_groups, np.int64), np.empty(n_groups, np.int64),
               np.empty(n_groups), np.empty(n_groups), np.empty(n_groups, np.int64), np.empty(n_groups, np.int64),
               np.empty(n_groups, np.int64)]
        expected_in, found_in = counts or (np.zeros(0, np.int64), np.zeros(0, np.int64))
        n = solve_groups_kernel(member, group, n_groups, np.column_stack([x, y]), mass, image_lens, cut,
                                graph.centres_x, graph.centres_y, graph.types, graph.n_lenses, weigh_cut, cut_weight,
                                *args, expected_in, found_in, min_support, *out)
        reference = list(_solve_reference(member, group, n_groups, x, y, mass, image_lens, cut, graph.centres_px,
                                          graph.types, weigh_cut, cut_weight, *args))
        source = reference[-1]
        if counts:
            n_expected, n_found = group_expected[source], group_found[source]
            support = np.where(n_expected > 0, n_found / np.maximum(n_expected, 1), 1.0)
            supported = support >= min_support
            assert 0 < supported.sum() < supported.size
            reference = [column[supported] for column in reference] + [n_expected[supported], n_found[supported]]
        else:
            reference += [reference[3], reference[3]]  # without counts: the views used
        assert 50 < n < n_groups and n == reference[0].shape[0]
        for compiled, expected in zip(out, reference):
            np.testing.assert_array_equal(compiled[:n], expected)


# ---- neighbour searches of the completion and the merge --------------------------------------------
def _points_with_near_copies(rng, n, spread, other_kind=False, size=200.0):
    """``n`` random points and near copies of a third of them (of the same or another kind)."""
    xy = rng.uniform(0, size, (n, 2))
    v = rng.uniform(2.0, 10.0, n)
    kind = rng.integers(0, 3, n)
    copy = rng.choice(n, n // 3, replace=False)
    xy = np.concatenate([xy, xy[copy] + rng.normal(0, spread, (copy.size, 2))])
    v = np.concatenate([v, v[copy] * np.exp(rng.normal(0, 0.02, copy.size))])
    copy_kind = (kind[copy] + rng.integers(1, 3, copy.size)) % 3 if other_kind else kind[copy]
    return xy, v, np.concatenate([kind, copy_kind])


def test_distinct_points_equal_the_kd_tree_pairs():
    rng = np.random.default_rng(5)
    xy, v, kind = _points_with_near_copies(rng, 1500, 0.4)
    n_views = rng.integers(3, 7, kind.size)  # many ties in the views of a set
    compiled = distinct_points(xy, v, kind, n_views, 0.5, 0.05)
    reference = distinct_points(xy, v, kind, n_views, 0.5, 0.05, compiled=False)
    assert 1500 * 1.05 < compiled.size < kind.size
    np.testing.assert_array_equal(compiled, reference)


def test_distinct_points_pair_exactly_at_the_tolerance():
    # scaled distances exactly 1 (on the k-d tree's inclusive boundary) and just above it
    xy = np.array([[0.0, 0.0], [0.5, 0.0], [3.0, 0.0], [3.0, 0.5000001], [9.0, 9.0], [9.0, 9.0]])
    v, kind, n_views = np.full(6, 4.0), np.array([0, 0, 1, 1, 2, 2]), np.array([3, 4, 5, 5, 6, 6])
    for compiled in (True, False):
        np.testing.assert_array_equal(distinct_points(xy, v, kind, n_views, 0.5, 0.05, compiled=compiled),
                                      [1, 2, 3, 4])


@pytest.mark.parametrize("layout", ["square", "line"])
def test_cluster_estimates_equal_the_kd_tree_mutual_nearest(layout):
    rng = np.random.default_rng(6)
    # crowded: many estimates have two or more candidates of another type, not all mutual
    xy, v, kind = _points_with_near_copies(rng, 1500, 0.3, other_kind=True, size=40.0)
    if layout == "line":  # all on one long line: the grid must not grow with the line's length
        xy = np.column_stack([np.zeros(kind.size), xy[:, 1] * 1e3 + xy[:, 0] * 1e-3])
    position = np.column_stack([xy, v])
    position[rng.choice(kind.size, 20, replace=False), 2] = np.nan  # estimates without a metric position
    compiled = cluster_estimates(position, kind, 0.5, 4.0)
    reference = cluster_estimates(position, kind, 0.5, 4.0, compiled=False)
    if layout == "square":
        assert 1200 < compiled.n_clusters < 0.8 * kind.size
        assert np.bincount(compiled.label).max() >= 3  # chains of links across three types
    assert compiled.n_clusters == reference.n_clusters
    np.testing.assert_array_equal(compiled.label, reference.label)


def test_cluster_estimates_boundary_is_exclusive_like_the_kd_tree():
    # types 0 and 1 exactly one half-axis apart (not linked), 1 and 2 just inside (linked)
    position = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.5, 0.0, 0.1999]])
    for compiled in (True, False):
        clusters = cluster_estimates(position, np.array([0, 1, 2]), 0.5, 0.2, compiled=compiled)
        np.testing.assert_array_equal(clusters.label, [0, 1, 1])


# ---- guided completion ---------------------------------------------------------------------------
def _random_points(graph, rng, n):
    return rng.uniform(20, 490, (n, 2)), rng.uniform(2.0, 12.0, n), rng.integers(0, 3, n)


def test_predicted_views_equal_all_lenses_of_the_type(graph):
    rng = np.random.default_rng(7)
    xy, v, kind = _random_points(graph, rng, 200)
    group, lens, predicted = predicted_views(graph, xy, v, kind, 11.0)
    assert (np.diff(group) >= 0).all()
    ref_group, ref_lens, ref_predicted = predicted_views(graph, xy, v, kind, 11.0, compiled=False)
    assert ref_group.size > 10 * xy.shape[0]
    by_lens = np.lexsort((lens, group))
    np.testing.assert_array_equal(group[by_lens], ref_group)
    np.testing.assert_array_equal(lens[by_lens], ref_lens)
    np.testing.assert_array_equal(predicted[by_lens], ref_predicted)


def test_completion_counts_equal_its_predictions(graph):
    rng = np.random.default_rng(8)
    xy, v, kind = _random_points(graph, rng, 150)
    group, lens, predicted = predicted_views(graph, xy, v, kind, 11.0)
    # images at most predictions (some moved by more than the tolerance), and some clutter
    take = rng.uniform(size=group.size) < 0.7
    image_xy = predicted[take] + rng.normal(0, 0.25, (take.sum(), 2))
    image_lens = lens[take]
    clutter = rng.integers(0, graph.n_lenses, 400)
    image_xy = np.concatenate([image_xy, graph.centres_px[clutter] + rng.uniform(-8, 8, (400, 2))])
    image_lens = np.concatenate([image_lens, clutter])
    result = complete(graph, xy, v, kind, image_xy, image_lens, 11.0, 0.5, support_radius_px=9.0)
    offset = predicted - graph.centres_px[lens]
    interior = offset[:, 0] ** 2 + offset[:, 1] ** 2 <= 9.0 ** 2
    np.testing.assert_array_equal(result.expected, np.bincount(group[interior], minlength=xy.shape[0]))
    # each member is the prediction of its group in its lens, within the tolerance, one per image
    assert result.image.size > 0.5 * take.sum() and np.unique(result.image).size == result.image.size
    prediction = {(g, lens_id): row for row, (g, lens_id) in enumerate(zip(group, lens))}
    row = np.array([prediction[(g, lens_id)] for g, lens_id in zip(result.group, image_lens[result.image])])
    np.testing.assert_allclose(result.distance_px, np.hypot(*(image_xy[result.image] - predicted[row]).T))
    assert result.distance_px.max() <= 0.5
    np.testing.assert_array_equal(result.found, np.bincount(result.group[interior[row]], minlength=xy.shape[0]))


@pytest.mark.parametrize("rule", [BestEstimate.RESIDUAL, BestEstimate.INTENSITY])
def test_choose_equals_the_lexsort_of_each_cluster(rule):
    rng = np.random.default_rng(9)
    label = rng.integers(0, 310, 2000)  # some of the 310 clusters stay empty
    residual = np.round(rng.uniform(0, 0.5, label.size), 2)  # many ties
    intensity = np.round(rng.uniform(0, 1, label.size), 2)
    residual[rng.uniform(size=label.size) < 0.05] = np.nan
    intensity[rng.uniform(size=label.size) < 0.05] = np.inf
    clusters = Clusters(label, 310)
    compiled = choose(clusters, rule, residual, intensity)
    reference = choose(clusters, rule, residual, intensity, compiled=False)
    assert (reference == -1).any() and (reference >= 0).sum() > 290
    np.testing.assert_array_equal(compiled, reference)
