"""The tracker's compiled kernels (plen_track.kernels) against the readable references of their steps."""
import copy

import numpy as np
import pytest
from scipy.spatial import cKDTree

from plen_track import kernels, step_kernels
from plen_track.frame_result import LinkMethod
from plen_track.initialisation import (
    FramePoints,
    field_estimate,
    mean_spacing_mm,
    neighbourhood_vote,
    predicted_links,
)
from plen_track.kernels import PointGrid, k_nearest_kernel
from plen_track.matching import z_weighted
from plen_track.step_kernels import LinkBuffer
from plen_track.track_store import TrackStore
from plen_track.tracker import Tracker, _Frame

NOISE_MM = np.array([0.02, 0.02, 0.4])


def _frames(rng, n=300, n_frames=8, step=(0.8, 0.3, 0.5)):
    """Noisy, shuffled frames of a sheared cloud in a 30 mm cube (mm)."""
    start = rng.uniform(-15, 15, (n, 3))
    out = []
    for f in range(n_frames):
        ids = rng.permutation(n)
        shift = f * np.asarray(step) * (1.0 + 0.02 * start[:, :1])
        out.append(((start + shift)[ids] + rng.normal(size=(n, 3)) * NOISE_MM)[rng.random(n) > 0.03])
    return out


def _same(fast, slow):
    for a, b in zip(fast, slow):
        np.testing.assert_array_equal(a, b)


def test_point_grid_finds_what_the_kd_tree_finds():
    rng = np.random.default_rng(3)
    points = rng.uniform(-10, 10, (2000, 3)) * [1, 1, 0.05]
    queries = np.r_[rng.uniform(-11, 11, (3000, 3)) * [1, 1, 0.05], points[:50] + 0.01]
    grid = PointGrid(points, 0.3)               # the vote's layout: 2 x 2 x 2 cells per query
    dist, idx = np.empty((len(queries), 1)), np.empty((len(queries), 1), np.int64)
    k_nearest_kernel(queries, 1, 0.09, grid.sorted_xyz, grid.order, grid.lo, grid.cell, grid.dims, grid.cell_start,
                     dist, idx)
    d_tree, i_tree = cKDTree(points).query(queries, k=1, distance_upper_bound=0.3)
    assert np.isfinite(d_tree).sum() > 100
    _same((dist[:, 0], idx[:, 0]), (d_tree, i_tree))


def test_grid_k_nearest_equals_the_kd_tree_query():
    rng = np.random.default_rng(9)
    points = rng.uniform(-30, 30, (3000, 3))
    queries = rng.uniform(-33, 33, (700, 3))
    grid = PointGrid(points, 9.0)
    dist, idx = np.empty((700, 8)), np.empty((700, 8), np.int64)
    k_nearest_kernel(queries, 8, 81.0, grid.sorted_xyz, grid.order, grid.lo, grid.cell, grid.dims, grid.cell_start,
                     dist, idx)
    d_tree, i_tree = cKDTree(points).query(queries, k=8, distance_upper_bound=9.0)
    assert np.isfinite(d_tree).all(axis=1).sum() > 300 and (~np.isfinite(d_tree)).any()
    _same((dist, idx), (d_tree, i_tree))


@pytest.mark.parametrize("search_z_weight", [1.0, 0.05])
def test_vote_compiled_matches_reference(search_z_weight):
    rng = np.random.default_rng(4)
    prev, now = _frames(rng, n=800, n_frames=2)
    points_w, prev_points = FramePoints(z_weighted(now, 0.05)), FramePoints(prev)
    open_index = np.flatnonzero(rng.random(len(prev)) < 0.5)
    free = np.flatnonzero(rng.random(len(now)) < 0.7)
    args = (prev[open_index], prev, prev_points, open_index, now[free], points_w, 2.0, search_z_weight, 5.0, 0.3, 0.05,
            12, 8, 2)
    fast = neighbourhood_vote(*args)
    slow = neighbourhood_vote(*args, compiled=False)
    assert len(slow[0]) > 100
    _same(fast, slow)


def test_predicted_links_compiled_matches_reference():
    rng = np.random.default_rng(8)
    now = rng.uniform(-15, 15, (1500, 3))
    predicted = now[rng.permutation(1500)[:900]] + rng.normal(size=(900, 3)) * [0.2, 0.2, 3.0]
    radius = rng.uniform(0.2, 0.6, 900)
    free = rng.random(1500) < 0.8
    for k in (1, 3, 4):
        points_w = FramePoints(z_weighted(now, 0.05))
        fast = predicted_links(predicted, radius, points_w, free, 0.05, k, grid_radius_mm=1.0)
        slow = predicted_links(predicted, radius, points_w, free, 0.05, k, compiled=False)
        assert len(slow[0]) > 200
        _same(fast, slow)


def test_field_compiled_matches_reference():
    rng = np.random.default_rng(5)
    source = rng.uniform(-15, 15, (500, 3))
    displacement = np.c_[0.1 * source[:, 1], 0.5 + 0.02 * source[:, 0], np.zeros(500)]
    displacement += rng.normal(size=(500, 3)) * 0.05
    query = rng.uniform(-16, 16, (400, 3))
    args = (query, source, displacement, 8, 3, 6.0, 0.05, 0.3, 1.2)
    fast, slow = field_estimate(*args), field_estimate(*args, compiled=False)
    assert slow.supported.sum() > 100 and (~slow.near).sum() > 0
    np.testing.assert_array_equal(fast.near, slow.near)
    np.testing.assert_array_equal(fast.supported, slow.supported)
    np.testing.assert_allclose(fast.displacement_mm, slow.displacement_mm, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fast.radius_mm, slow.radius_mm, rtol=0, atol=1e-12)


def _store_of_random_tracks(rng):
    """40 track rows of 1 .. 9 random points (mm) in frames 0 .. 8, kept in a ring buffer of 6."""
    store = TrackStore(history=6)
    rows = store.add(40, 0)
    for f in range(9):                       # wraps the ring buffer
        live = rows[rows >= 4 * (8 - f)] if f < 8 else rows
        store.append(live, rng.normal(size=(len(live), 3)) * 5, f, np.arange(len(live)))
    return store, rows


@pytest.mark.parametrize("order", [0, 1, 2])
def test_fit_compiled_matches_reference(order):
    store, rows = _store_of_random_tracks(np.random.default_rng(6))
    for max_points in (None, 4):
        fast = store.fit(rows, 9, order, max_points)
        slow = store.fit(rows, 9, order, max_points, compiled=False)
        np.testing.assert_array_equal(np.isnan(fast), np.isnan(slow))
        np.testing.assert_allclose(fast, slow, rtol=1e-9, atol=1e-9)
        assert np.isfinite(slow).any()


def test_compact_compiled_matches_reference():
    rng = np.random.default_rng(14)
    stores = tuple(_store_of_random_tracks(np.random.default_rng(6))[0] for _ in range(2))
    keep = rng.random(40) < 0.6
    fast, slow = stores[0].compact(keep), stores[1].compact(keep, compiled=False)
    np.testing.assert_array_equal(fast, slow)
    assert stores[0].n == stores[1].n == keep.sum()
    for name in TrackStore.FIELDS:
        np.testing.assert_array_equal(getattr(stores[0], name)[: keep.sum()], getattr(stores[1], name)[: keep.sum()])


def test_kinematics_compiled_matches_reference():
    rng = np.random.default_rng(11)
    store, _ = _store_of_random_tracks(rng)
    t_eval = np.where(rng.random(40) < 0.3, -rng.integers(0, 3, 40), 0).astype(float)
    fast = store.kinematics(9, t_eval)
    slow = store.kinematics(9, t_eval, compiled=False)
    for a, b in zip(fast, slow):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)
    assert (store.n_measured[:40] == 2).any() and np.abs(slow[2]).max() > 0


def test_tracker_does_not_depend_on_the_kernels():
    """The whole tracker with every step and kernel replaced by its reference (compiled=False) gives the
    same links, states, track ids and kinematics, frame by frame (gaps and new tracks included)."""
    rng = np.random.default_rng(7)
    frames = _frames(rng, n=600, n_frames=10)
    frames[6] = frames[6][:200]                       # most tracks coast, some end
    fast_tracker, slow_tracker = Tracker(), Tracker(compiled=False)
    n_links = 0
    for f, xyz in enumerate(frames):
        fast, slow = fast_tracker.next_frame(xyz, f, f), slow_tracker.next_frame(xyz, f, f)
        n_links += len(slow.links)
        for field in ("track_id", "from_frame", "from_particle", "to_particle", "method"):
            np.testing.assert_array_equal(getattr(fast.links, field), getattr(slow.links, field))
        for field in ("particle_track_id", "track_id", "state", "n_frames", "first_stamp_ns"):
            np.testing.assert_array_equal(getattr(fast, field), getattr(slow, field))
        for field in ("position_mm", "velocity_mm_per_frame", "acceleration_mm_per_frame2"):
            np.testing.assert_allclose(getattr(fast, field), getattr(slow, field), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(fast.displacement_to_spacing, slow.displacement_to_spacing, rtol=1e-12)
    assert n_links > 3000
    np.testing.assert_allclose(fast_tracker._prediction_radius, slow_tracker._prediction_radius, rtol=1e-9)


@pytest.mark.parametrize("per_link", [False, True])
def test_join_kernel_matches_reference(per_link):
    """Tracker._join compiled (join_kernel) and its numpy reference: the same links in the same order,
    the same tracks continued and started (ids, first points, stamps) and particles owned, whether
    one method serves all links or each has its own."""
    rng = np.random.default_rng(13)
    frames = _frames(rng, n=120, n_frames=4)
    slow = Tracker(compiled=False)
    for f, xyz in enumerate(frames[:3]):
        slow.next_frame(xyz, 10 * f, f)
    fast = copy.deepcopy(slow)
    fast.compiled = True
    xyz = frames[3]
    prev = rng.permutation(len(slow._prev_xyz))[:60]
    owned = slow._prev_owner[prev] >= 0
    assert owned.any() and (~owned).any()                   # both: tracks continued and tracks started
    particles = rng.permutation(len(xyz))[:60]
    method = rng.integers(0, 4, 60).astype(np.int8) if per_link else LinkMethod.FIELD
    nows = []
    for tracker in (fast, slow):
        now = _Frame(3, xyz, FramePoints(z_weighted(xyz, 0.05)), FramePoints(xyz), np.full(len(xyz), -1, np.int64),
                     LinkBuffer(len(xyz)), 5.0)
        tracker._join(now, prev, particles, method)
        nows.append(now)
    _same(nows[0].links.arrays(), nows[1].links.arrays())
    assert nows[1].links.count[0] == 60
    np.testing.assert_array_equal(nows[0].owner, nows[1].owner)
    np.testing.assert_array_equal(fast._prev_owner, slow._prev_owner)
    assert fast._store.n == slow._store.n and fast._store.next_id == slow._store.next_id
    for name in TrackStore.FIELDS:
        n = slow._store.n
        np.testing.assert_array_equal(getattr(fast._store, name)[:n], getattr(slow._store, name)[:n])
    with pytest.raises(ValueError, match="links into a frame"):
        LinkBuffer(20).add(np.arange(21), 0, np.arange(21), np.arange(21), 0)


def test_mean_spacing_compiled_matches_reference():
    rng = np.random.default_rng(10)
    uniform = rng.uniform(-30, 30, (3000, 3))
    clustered = np.r_[rng.normal(size=(500, 3)) * 0.5, rng.uniform(-30, 30, (50, 3))]   # most far from uniform
    planar = np.c_[rng.uniform(-30, 30, (400, 2)), np.full(400, 850.0)]                  # zero extent in z
    for xyz in (uniform, clustered, planar, uniform[:2]):
        assert mean_spacing_mm(xyz) == mean_spacing_mm(xyz, compiled=False)


def test_warm_up_compiles_every_kernel():
    kernels.warm_up()
    names = [(kernels, name) for name in ("confirmations_kernel", "k_nearest_kernel", "candidates_kernel",
                                          "affine_field_kernel", "polynomial_fit_kernel", "greedy_kernel",
                                          "kinematics_kernel", "spacing_median_kernel")]
    names += [(kernels, "compact_kernel")]
    names += [(step_kernels, name)
              for name in ("join_kernel", "field_round_kernel", "predict_kernel", "result_kernel",
                           "step_quantile_kernel", "vote_round_kernel")]
    missing = [name for module, name in names if not getattr(module, name).signatures]
    assert not missing, missing
    # what the warm-up compiled serves a real run: tracking (gaps, new and ended tracks) compiles nothing more
    from numba.core.dispatcher import Dispatcher

    dispatchers = [value for module in (kernels, step_kernels) for value in vars(module).values()
                   if isinstance(value, Dispatcher)]
    before = {id(d): set(d.signatures) for d in dispatchers}
    tracker = Tracker()
    for f, xyz in enumerate(_frames(np.random.default_rng(15), n=400, n_frames=8)):
        tracker.next_frame(xyz[: 150 if f == 5 else None], f, f + (f > 6))
    assert {id(d): set(d.signatures) for d in dispatchers} == before
