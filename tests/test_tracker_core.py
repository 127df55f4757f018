"""Streaming tracker core (plen_track.tracker): links against ground-truth identities.

The motions are small analytic ones written here (translation, rigid rotation, a parabola);
positions get the locator's anisotropic noise (in-plane sigma 0.02 mm, z sigma 0.4 mm).
"""
import numpy as np
import pytest

from plen_track.matching import greedy_one_to_one, quantile
from plen_track.polyfit import evaluate, fit_polynomials
from plen_track.tracker import LinkMethod, Tracker, TrackerConfig, TrackState, track_table

NOISE_MM = np.array([0.02, 0.02, 0.4])
VOLUME_LO, VOLUME_HI = np.array([-15.0, -15.0, -8.0]), np.array([15.0, 15.0, 8.0])


def _frames(positions_of, n_frames, rng, noise=NOISE_MM, drop=None):
    """[(ids, noisy shuffled xyz)] per frame; positions_of(f) -> (N, 3) true positions."""
    out = []
    for f in range(n_frames):
        true = positions_of(f)
        ids = rng.permutation(len(true))
        if drop is not None:
            ids = ids[~np.isin(ids, drop(f))]
        out.append((ids, true[ids] + rng.normal(size=(len(ids), 3)) * noise))
    return out


def _run(frames, config):
    tracker = Tracker(config)
    results = [tracker.next_frame(xyz, 1_000_000 * f, f) for f, (_, xyz) in enumerate(frames)]
    return tracker, results


def _link_truth(frames, results):
    """(correct, total) over all links the tracker made."""
    correct = total = 0
    for f, result in enumerate(results):
        links = result.links
        ids_to = frames[f][0][links.to_particle]
        ids_from = np.array([frames[ff][0][p] for ff, p in zip(links.from_frame, links.from_particle)], dtype=int)
        correct += int((ids_to == ids_from).sum())
        total += len(links)
    return correct, total


TUNED = TrackerConfig(search_radius_mm=1.0, neighbourhood_radius_mm=4.0, trust_radius_mm=0.15,
                      prediction_radius_mm=0.2)


def test_translation_links_correct_and_velocity_from_polynomial():
    rng = np.random.default_rng(1)
    start = rng.uniform(VOLUME_LO, VOLUME_HI, (400, 3))
    velocity = np.array([0.35, -0.12, 0.08])      # mm/frame
    frames = _frames(lambda f: start + velocity * f, 30, rng)
    tracker, results = _run(frames, TUNED)
    correct, total = _link_truth(frames, results)
    assert total >= 0.98 * 400 * 29
    assert correct / total >= 0.995
    last = results[-1]
    predicted = last.state == TrackState.PREDICTED
    assert predicted.mean() > 0.97
    assert (last.n_frames[predicted] >= 4).all()
    # rolling quadratic over the last 10 points: in-plane velocity to a few 0.01 mm/frame
    v = last.velocity_mm_per_frame[predicted]
    assert np.median(np.abs(v[:, :2] - velocity[:2])) < 0.02
    assert np.median(np.abs(v[:, 2] - velocity[2])) < 0.3
    # after the start-up frames nearly every link is a prediction
    methods = np.concatenate([r.links.method for r in results[6:]])
    assert (methods == LinkMethod.PREDICTION).mean() > 0.99


def test_rigid_rotation_with_velocity_gradient():
    rng = np.random.default_rng(2)
    start = rng.uniform(VOLUME_LO, VOLUME_HI, (300, 3))
    omega = 0.03   # rad/frame: 0.45 mm/frame at the edge, opposite directions across the axis

    def rotated(f):
        c, s = np.cos(omega * f), np.sin(omega * f)
        return np.c_[c * start[:, 0] - s * start[:, 1], s * start[:, 0] + c * start[:, 1], start[:, 2]]

    frames = _frames(rotated, 30, rng)
    _, results = _run(frames, TUNED)
    correct, total = _link_truth(frames, results)
    assert total >= 0.95 * 300 * 29
    assert correct / total >= 0.99


def test_neighbourhood_beats_nearest_neighbour_for_large_displacements():
    # displacement (1.1 mm) larger than the spacing of the particles in the weighted metric:
    # nearest neighbour links mostly wrong, the neighbourhood vote (eq. 24-28) right
    rng = np.random.default_rng(3)
    start = rng.uniform(VOLUME_LO, VOLUME_HI, (900, 3))
    shift = np.array([0.9, 0.6, 0.0])
    frames = _frames(lambda f: start + shift * f, 2, rng)
    config = TrackerConfig(search_radius_mm=1.3, neighbourhood_radius_mm=4.0, trust_radius_mm=0.15,
                           prediction_radius_mm=0.2)
    _, results = _run(frames, config)
    correct, total = _link_truth(frames, results)
    assert (results[1].links.method == LinkMethod.NEIGHBOURHOOD).mean() > 0.9
    assert correct / total > 0.97
    nearest_only = TrackerConfig(**{**config.__dict__, "min_neighbour_matches": 10_000})
    _, results_nn = _run(frames, nearest_only)
    correct_nn, total_nn = _link_truth(frames, results_nn)
    assert (results_nn[1].links.method == LinkMethod.NEAREST_NEIGHBOUR).all()
    assert correct_nn / total_nn < 0.8


def test_gap_bridged_by_prediction_keeps_the_track():
    # curved paths (constant acceleration); particle 0 is not detected in frames 10 and 11
    rng = np.random.default_rng(4)
    start = rng.uniform(VOLUME_LO, VOLUME_HI, (60, 3))
    v0, acc = np.array([0.4, 0.0, 0.1]), np.array([-0.01, 0.02, 0.0])
    frames = _frames(lambda f: start + v0 * f + 0.5 * acc * f * f, 20, rng,
                     drop=lambda f: np.array([0]) if f in (10, 11) else np.array([], int))
    _, results = _run(frames, TUNED)

    def track_of_particle0(f):
        ids, _ = frames[f]
        return results[f].particle_track_id[int(np.flatnonzero(ids == 0)[0])]

    before, after = track_of_particle0(9), track_of_particle0(12)
    assert before >= 0 and before == after
    for f in (10, 11):
        row = np.flatnonzero(results[f].track_id == before)[0]
        assert results[f].state[row] == TrackState.COASTING
    link = np.flatnonzero(results[12].links.track_id == before)[0]
    assert results[12].links.method[link] == LinkMethod.PREDICTION
    assert results[12].links.from_frame[link] == 9
    # a gap longer than max_prediction_frames ends the track
    frames_long = _frames(lambda f: start + v0 * f, 20, np.random.default_rng(5),
                          drop=lambda f: np.array([0]) if 10 <= f <= 12 else np.array([], int))
    _, results_long = _run(frames_long, TUNED)
    ids9 = frames_long[9][0]
    tid = results_long[9].particle_track_id[int(np.flatnonzero(ids9 == 0)[0])]
    row = np.flatnonzero(results_long[12].track_id == tid)
    assert row.size == 1 and results_long[12].state[row[0]] == TrackState.ENDED
    assert tid not in results_long[13].track_id


def test_z_weight_tolerates_z_noise_that_breaks_isotropic_tracking():
    # sparse field, so only the acceptance regions decide: with z noise 0.4 mm, an isotropic
    # prediction radius of 0.2 mm rejects most true particles; A_z = 0.05 keeps the tracks
    rng = np.random.default_rng(6)
    start = rng.uniform(VOLUME_LO, VOLUME_HI, (40, 3))
    velocity = np.array([0.5, 0.2, 0.0])
    frames = _frames(lambda f: start + velocity * f, 40, rng)

    def mean_track_length(z_weight):
        config = TrackerConfig(search_radius_mm=1.0, neighbourhood_radius_mm=4.0, trust_radius_mm=0.15,
                               prediction_radius_mm=0.2, z_weight=z_weight)
        raw = track_table(np.repeat(np.arange(40), 40), np.concatenate([xyz for _, xyz in frames]), config)
        _, counts = np.unique(raw.track_id, return_counts=True)
        return counts.mean() if counts.size else 0.0

    assert mean_track_length(0.05) >= 0.95 * 40
    assert mean_track_length(1.0) < 0.5 * 40


def test_conflict_goes_to_the_closer_prediction():
    # two predicted tracks converge on one particle: the closer prediction gets it, the other coasts
    config = TrackerConfig(prediction_radius_mm=1.0, search_radius_mm=0.5)
    tracker = Tracker(config)
    for f in range(5):
        tracker.next_frame(np.array([[0.1 * f, 0.0, 0.0], [5.0 - 0.1 * f, 0.0, 0.0]]), f, f)
    # predictions at x = 0.5 and x = 4.5; one particle at x = 0.9 (0.4 from the first, 3.6 from the second)
    result = tracker.next_frame(np.array([[0.9, 0.0, 0.0]]), 5, 5)
    assert len(result.links) == 1
    first_track = result.track_id[np.argmin(np.abs(result.position_mm[:, 0] - 0.9))]
    assert result.particle_track_id[0] == first_track
    assert sorted(result.state.tolist()) == [TrackState.PREDICTED, TrackState.COASTING]


def test_bad_input_and_empty_frames():
    tracker = Tracker(TUNED)
    with pytest.raises(ValueError, match="NaN"):
        tracker.next_frame(np.array([[0.0, np.nan, 1.0]]), 0)
    with pytest.raises(ValueError, match="shape"):
        tracker.next_frame(np.zeros((3, 2)), 0)
    def line(f):
        return np.array([[0.3 * f, 0.0, 0.0], [0.3 * f, 5.0, 0.0]])

    for f in range(6):
        tracker.next_frame(line(f), f)
    empty = tracker.next_frame(np.zeros((0, 3)), 6)        # an empty cloud is a valid frame
    assert (empty.state == TrackState.COASTING).all() and len(empty.links) == 0
    np.testing.assert_allclose(empty.position_mm[:, 0], [1.8, 1.8], atol=1e-9)   # predictions
    resumed = tracker.next_frame(line(7), 7)
    assert (resumed.state == TrackState.PREDICTED).all() and len(resumed.links) == 2
    with pytest.raises(ValueError, match="not after"):
        tracker.next_frame(line(7), 7, frame_index=7)
    with pytest.raises(ValueError, match="prediction_radius_mm"):
        TrackerConfig(prediction_radius_mm=-1.0)


def test_greedy_one_to_one_equals_sorted_greedy():
    rng = np.random.default_rng(7)
    for trial in range(100):
        k = int(rng.integers(1, 60))
        rows, cols, cost = rng.integers(0, 12, k), rng.integers(0, 12, k), rng.random(k)
        if trial % 2:                  # many equal costs: ties go by row, then column
            cost = np.floor(4 * cost) - rng.integers(0, 3, k)
        chosen = greedy_one_to_one(rows, cols, cost)
        np.testing.assert_array_equal(chosen, greedy_one_to_one(rows, cols, cost, compiled=False))
        used_r, used_c, expected = set(), set(), []
        for i in np.lexsort((cols, rows, cost)):
            if rows[i] not in used_r and cols[i] not in used_c:
                used_r.add(rows[i])
                used_c.add(cols[i])
                expected.append(i)
        assert chosen.tolist() == sorted(expected)


def test_quantile_equals_numpy_percentile():
    rng = np.random.default_rng(12)
    for n in (1, 2, 7, 500, 501):
        values = rng.normal(size=n)
        for q in (0.0, 0.5, 0.95, 1.0):
            assert quantile(values, q) == pytest.approx(np.percentile(values, 100 * q), abs=1e-12)
    assert quantile(np.array([1.0, np.inf, 2.0]), 0.5) == 2.0 and np.isnan(quantile(np.zeros(0), 0.5))


def test_batched_polynomial_fits_match_numpy():
    rng = np.random.default_rng(8)
    t = -np.arange(10.0)[None, :].repeat(40, 0)
    y = rng.normal(size=(40, 10, 3))
    valid = rng.random((40, 10)) > 0.3
    valid[0, 2:] = False                        # two points: underdetermined for a quadratic
    coeffs = fit_polynomials(t, y, valid, 2)
    assert np.isnan(coeffs[0]).all()
    for i in range(1, 40):
        if valid[i].sum() >= 3:
            ref = np.polynomial.polynomial.polyfit(t[i, valid[i]], y[i, valid[i]], 2)
            np.testing.assert_allclose(coeffs[i], ref, atol=1e-9)
    value, slope = evaluate(coeffs[1:], np.full(39, 0.5))
    c = coeffs[1:]
    np.testing.assert_allclose(value, c[:, 0] + 0.5 * c[:, 1] + 0.25 * c[:, 2], atol=1e-12)
    np.testing.assert_allclose(slope, c[:, 1] + 2 * 0.5 * c[:, 2], atol=1e-12)
