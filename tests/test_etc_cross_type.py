"""The fit across lens types (#15.1): its compiled loops against their references, and exact points recovered.

Points of known (p, xi) are imaged exactly into every lens of every type that sees them
(``x = c + (p - c) / v_t``, ``v_t = 2 + xi / B_t``), with seeded centroid noise where stated.
"""
from __future__ import annotations

import numpy as np
import pytest

from etc_synthetic import small_setup
from plen_locate.etc import EtcConfig, EtcLocator, TypeFit
from plen_locate.etc.cross_type import JointOptics, cross_links, cross_triangles, joint_fit
from plen_locate.etc.joint import complete_all_types, depth_sigma_mm, distinct_particles, joint_estimates
from plen_locate.etc.lenses import LensGraph


@pytest.fixture(scope="module")
def optics():
    setup = small_setup("macro_f2.4")
    graph = LensGraph(setup.calibration.microlens, setup.size_px, setup.size_px)
    return JointOptics(graph, setup.calibration.metric.mla_sensor_distance_mm)


def exact_images(optics, points_px, xi_mm, types=(0, 1, 2), noise_px=0.0, seed=0):
    """Every micro-image of the points in lenses of ``types``: (xy (K, 2), lens (K,), point (K,))."""
    graph = optics.graph
    radius = graph.microlens.radius_px
    xy, lens, owner = [], [], []
    for k, (p, xi) in enumerate(zip(points_px, xi_mm)):
        v = optics.virtual_depth(xi, graph.types)
        offset = (p - graph.centres_px) / v[:, None]
        seen = np.flatnonzero((np.hypot(*offset.T) <= radius - 1.0) & np.isin(graph.types, types))
        xy.append(graph.centres_px[seen] + offset[seen])
        lens.append(seen)
        owner.append(np.full(seen.size, k))
    xy = np.concatenate(xy)
    xy = xy + np.random.default_rng(seed).normal(0.0, noise_px, xy.shape)
    return xy, np.concatenate(lens), np.concatenate(owner)


def random_points(optics, n, rng, v_range=(2.1, 8.0)):
    """``n`` image-space points well inside the small sensor and their xi (mm)."""
    size = optics.graph.centres_px.max(axis=0)
    points = rng.uniform(0.2 * size, 0.8 * size, (n, 2))
    b0 = optics.mla_sensor_distance_mm[0]
    return points, (rng.uniform(*v_range, n) - 2.0) * b0


def test_joint_fit_equals_lstsq_and_recovers_exact_points(optics):
    rng = np.random.default_rng(3)
    points, xi = random_points(optics, 20, rng)
    xy, lens, owner = exact_images(optics, points, xi, noise_px=0.05, seed=4)
    graph = optics.graph
    for k in range(20):
        mine = owner == k
        weight = rng.uniform(0.2, 1.0, mine.sum())
        for xi_prev in (np.nan, xi[k]):
            compiled = joint_fit(xy[mine], graph.centres_px[lens[mine]], optics.lens_scale[lens[mine]], weight,
                                 xi_prev)
            reference = joint_fit(xy[mine], graph.centres_px[lens[mine]], optics.lens_scale[lens[mine]], weight,
                                  xi_prev, compiled=False)
            for a, b in zip(compiled, reference):
                np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)
    clean_xy, clean_lens, clean_owner = exact_images(optics, points, xi)
    for k in range(20):
        mine = clean_owner == k
        point, xi_fit, residual, rms = joint_fit(clean_xy[mine], graph.centres_px[clean_lens[mine]],
                                                 optics.lens_scale[clean_lens[mine]], np.ones(mine.sum()), xi[k])
        np.testing.assert_allclose(point, points[k], atol=1e-8)
        assert xi_fit == pytest.approx(xi[k], abs=1e-10)
        assert rms < 1e-8


def test_cross_links_equal_brute_force_pairs(optics):
    rng = np.random.default_rng(5)
    graph = optics.graph
    lens = rng.integers(0, graph.n_lenses, 4 * graph.n_lenses)
    angle, radius = rng.uniform(0, 2 * np.pi, lens.size), 9.0 * np.sqrt(rng.uniform(0, 1, lens.size))
    xy = graph.centres_px[lens] + radius[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
    points, xi = random_points(optics, 30, rng)
    real_xy, real_lens, _ = exact_images(optics, points, xi, noise_px=0.05, seed=6)
    xy, lens = np.concatenate([xy, real_xy]), np.concatenate([lens, real_lens])
    low, high = optics.xi_range_mm(2.0, 12.0)
    compiled = cross_links(xy, lens, optics, 0.5, low, high)
    reference = cross_links(xy, lens, optics, 0.5, low, high, compiled=False)
    assert (reference.partner >= 0).sum() > 1000
    np.testing.assert_array_equal(compiled.partner, reference.partner)
    np.testing.assert_allclose(compiled.distance_px, reference.distance_px, rtol=1e-12, equal_nan=True)
    np.testing.assert_allclose(compiled.disparity_px, reference.disparity_px, rtol=1e-12, equal_nan=True)
    seeds = cross_triangles(xy, lens, optics, compiled, 0.5, low, high)
    seeds_reference = cross_triangles(xy, lens, optics, compiled, 0.5, low, high, compiled=False)
    assert len(seeds) > 100
    order = np.lexsort(seeds.image.T[::-1])
    order_reference = np.lexsort(seeds_reference.image.T[::-1])
    np.testing.assert_array_equal(seeds.image[order], seeds_reference.image[order_reference])
    np.testing.assert_allclose(seeds.xy_px[order], seeds_reference.xy_px[order_reference], atol=1e-7)
    np.testing.assert_allclose(seeds.xi_mm[order], seeds_reference.xi_mm[order_reference], atol=1e-9)


def test_points_seen_by_two_lens_types_at_low_depth_are_located(optics):
    """Views of two types only (the third too blurred to detect), v 2.1-3: no same-type ETC triangle needed."""
    rng = np.random.default_rng(7)
    points, xi = random_points(optics, 25, rng, v_range=(2.1, 3.0))
    xy, lens, owner = exact_images(optics, points, xi, types=(0, 1), noise_px=0.03, seed=8)
    k = xy.shape[0]
    config = EtcConfig(type_fit=TypeFit.JOINT)
    result = joint_estimates(optics, xy, np.ones(k), lens, np.zeros(k, bool), config, optics.graph.microlens.radius_px)
    estimates = result.estimates
    distance = np.hypot(*(estimates.xy_px[:, None, :] - points[None, :, :]).transpose(2, 0, 1))
    nearest = distance.argmin(axis=1)
    assert np.all(distance[np.arange(len(estimates)), nearest] < 0.5)
    # points in three micro-images or more (min_views; of two types, a pitch or two apart)
    views = np.bincount(owner, minlength=points.shape[0])
    assert np.count_nonzero(views >= 3) >= 10
    assert np.isin(np.flatnonzero(views >= 3), nearest).mean() >= 0.9
    np.testing.assert_allclose(result.xi_mm, xi[nearest], atol=0.02)
    assert np.unique(nearest).size == len(estimates)  # one estimate per particle
    completion = complete_all_types(optics, points, xi, xy, lens, optics.graph.microlens.radius_px - 1.0, 0.3,
                                    optics.graph.microlens.radius_px - 1.0)
    per_point = np.bincount(completion.group, minlength=points.shape[0])
    np.testing.assert_array_equal(per_point, np.bincount(owner, minlength=points.shape[0]))


def test_joint_locator_is_selectable_and_needs_a_metric_calibration():
    setup = small_setup("macro_f2.4")
    white = setup.camera.render_white(np.random.default_rng(9), level=0.7)
    joint = EtcLocator(setup.calibration, white, EtcConfig(type_fit=TypeFit.JOINT))
    assert joint.joint_optics is not None
    per_type = EtcLocator(setup.calibration, white, EtcConfig())
    assert per_type.joint_optics is None


def test_joint_locator_finds_rendered_particles():
    from etc_synthetic import particles_in_view
    from plen_locate.evaluation import LocationScore

    setup = small_setup("macro_f2.4")
    rng = np.random.default_rng(10)
    white = setup.camera.render_white(rng, level=0.7)
    frame, truth = setup.camera.render(particles_in_view(setup, 30, rng), rng)
    table = EtcLocator(setup.calibration, white, EtcConfig(type_fit=TypeFit.JOINT)).locate(frame)
    score = LocationScore(0.5, 3.0)
    score.add(np.column_stack([table["x_mm"], table["y_mm"], table["z_mm"]]), truth.xyz_mm)
    row = score.row()
    assert row["located"] >= 0.8 and row["ghosts"] <= 0.2
    assert row["x95_mm"] < 0.1 and row["y95_mm"] < 0.1 and row["z95_mm"] < 1.5
    assert set(np.unique(table["lens_type"])) == {255}
    # merge_z_sigmas: each estimate's depth uncertainty; a pair's axis is at most merge_z_mm, so no fewer particles
    sized = EtcLocator(setup.calibration, white, EtcConfig(type_fit=TypeFit.JOINT, merge_z_sigmas=2.0))
    assert sized.locate(frame).shape[0] >= table.shape[0]
    sigma = sized.depth_sigma_mm(sized.last_estimates)
    assert sigma.shape == (len(sized.last_estimates),) and np.all(np.isfinite(sigma) & (sigma > 0))


def test_joint_estimates_of_one_particle_become_one():
    # pairs 0.3 mm in-plane / 2.5 mm in depth apart (one particle, two depths: within 0.5 / 5 mm) and a
    # third point 0.6 mm beside the first (another particle): the better supported of each pair stays
    xyz = np.array([[0.0, 0.0, 300.0], [0.3, 0.0, 302.5], [0.6, 0.0, 300.0], [10.0, 10.0, 310.0],
                    [10.0, 10.2, 306.0]])
    support = np.array([0.5, 0.8, 0.9, 0.4, 0.4])
    n_views = np.array([9, 4, 6, 5, 7])  # the tie in support goes to the most views
    for compiled in (True, False):
        keep = distinct_particles(xyz, support, n_views, 0.5, 5.0, compiled=compiled)
        # 0-1 linked (0.3 mm, 2.5 mm: scaled 0.6^2 + 0.5^2 < 1), 1-2 linked (0.3 mm), so 0-1-2 is one set
        np.testing.assert_array_equal(keep, [2, 4])
    np.testing.assert_array_equal(distinct_particles(xyz, support, n_views, 0.0, 5.0), np.arange(5))


def test_joint_ellipsoid_merge_equals_its_reference():
    rng = np.random.default_rng(12)
    xyz = rng.uniform([-30, -30, 280], [30, 30, 340], (3000, 3))
    near = rng.choice(3000, 600, replace=False)
    xyz = np.concatenate([xyz, xyz[near] + rng.normal(0, [0.2, 0.2, 2.0], (600, 3))])
    support = rng.choice([0.4, 0.6, 0.8, 1.0], xyz.shape[0])
    n_views = rng.integers(3, 9, xyz.shape[0])
    compiled = distinct_particles(xyz, support, n_views, 0.5, 5.0)
    np.testing.assert_array_equal(compiled, distinct_particles(xyz, support, n_views, 0.5, 5.0, compiled=False))
    assert 2500 < compiled.size < 3300  # most near copies merged, the volume not one set


def test_joint_merge_sizes_each_pair_depth_axis_from_the_estimates_uncertainties():
    # EtcConfig.merge_z_sigmas: two estimates 0.1 mm apart in-plane, 2 mm in depth
    xyz = np.array([[0.0, 0.0, 300.0], [0.1, 0.0, 302.0], [10.0, 0.0, 300.0]])
    support, n_views = np.array([0.9, 0.5, 0.7]), np.array([6, 6, 6])
    sure = np.array([0.1, 0.1, 0.1])  # axis 2 x hypot(0.1, 0.1) = 0.28 mm: two particles
    np.testing.assert_array_equal(distinct_particles(xyz, support, n_views, 0.5, 5.0, z_sigma_mm=sure, z_sigmas=2.0),
                                  [0, 1, 2])
    unsure = np.array([2.0, 2.0, 2.0])  # 5.7 mm, capped at merge_z_mm 5: one, the better supported stays
    np.testing.assert_array_equal(distinct_particles(xyz, support, n_views, 0.5, 5.0, z_sigma_mm=unsure,
                                                     z_sigmas=2.0), [0, 2])
    # uncertainties that always reach the cap: the fixed ellipsoid's result
    rng = np.random.default_rng(13)
    xyz = rng.uniform([-10, -10, 280], [10, 10, 340], (500, 3))
    xyz = np.concatenate([xyz, xyz[:200] + rng.normal(0, [0.2, 0.2, 2.0], (200, 3))])
    support, n_views = rng.choice([0.4, 0.6, 0.8, 1.0], 700), rng.integers(3, 9, 700)
    np.testing.assert_array_equal(distinct_particles(xyz, support, n_views, 0.5, 5.0, z_sigma_mm=np.full(700, 1e3),
                                                     z_sigmas=1.0),
                                  distinct_particles(xyz, support, n_views, 0.5, 5.0))
    depth = depth_sigma_mm(np.array([0.0, 0.1, 0.1]), np.array([4, 4, 16]), np.array([4.0, 4.0, 4.0]),
                           np.array([-8.0, 8.0, 8.0]))
    np.testing.assert_allclose(depth, [0.01 * 4 * 8 / 2, 0.1 * 4 * 8 / 2, 0.1 * 4 * 8 / 4])  # residual floor 0.01 px


def test_one_particles_triangle_seeds_are_completed_once(optics, monkeypatch):
    """A particle seen by many lenses makes many triangle seeds, each three views a pitch apart and so noisy in point
    and depth: those within joint_seed_tolerance_px / joint_seed_depth_tolerance are one, the best fitting is
    completed. With 0.1 px centroid noise at v 3-8 the old tolerance (0.5 px, 0.05: that of the completion) left
    several seeds per particle, all completed, and some ended as second estimates of one particle; the defaults
    complete far fewer, and find every particle, about once."""
    import plen_locate.etc.joint as joint

    rng = np.random.default_rng(12)
    points, xi = random_points(optics, 25, rng, v_range=(3.0, 8.0))
    xy, lens, owner = exact_images(optics, points, xi, noise_px=0.1, seed=13)
    k = xy.shape[0]
    completed = []
    real = joint.complete_all_types

    def counting(optics_, seed_xy_px, *args, **kwargs):
        completed.append(seed_xy_px.shape[0])
        return real(optics_, seed_xy_px, *args, **kwargs)

    monkeypatch.setattr(joint, "complete_all_types", counting)
    first_round, found, duplicates, median_px = {}, {}, {}, {}
    for label, updates in (("old", dict(joint_seed_tolerance_px=0.5, joint_seed_depth_tolerance=0.05)),
                           ("default", {})):
        completed.clear()
        config = EtcConfig(type_fit=TypeFit.JOINT).with_updates(**updates)
        estimates = joint_estimates(optics, xy, np.ones(k), lens, np.zeros(k, bool), config,
                                    optics.graph.microlens.radius_px).estimates
        first_round[label] = completed[0]
        distance = np.hypot(*(estimates.xy_px[:, None, :] - points[None, :, :]).transpose(2, 0, 1))
        nearest = distance.argmin(axis=1)
        found[label] = np.unique(nearest).size
        duplicates[label] = len(estimates) - found[label]  # estimates nearest a particle that has one already
        median_px[label] = np.median(distance[np.arange(len(estimates)), nearest])
    # here 235 seeds -> 43 estimates of the 25 particles, against 36 -> 26
    assert first_round["default"] <= first_round["old"] / 3
    assert found["default"] >= found["old"] >= 24
    assert duplicates["default"] <= 2 < duplicates["old"]
    assert median_px["default"] < 0.3
