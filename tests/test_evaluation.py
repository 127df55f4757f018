"""Ground-truth scoring: one-to-one matching in an ellipsoid, located/ghost fractions, 95 % half-widths."""
import numpy as np

from plen_locate.evaluation import LocationScore, match_to_truth

RNG = np.random.default_rng(11)


def test_matching_is_one_to_one_and_respects_the_anisotropic_tolerance():
    truth = np.array([[0, 0, 500], [10, 0, 500], [20, 0, 500]], float)
    detected = np.array([[0.05, 0, 500.8],    # inside: z error under 1 mm, xy under 0.1
                         [10.2, 0, 500.0],    # outside in xy (0.2 > 0.1)
                         [20, 0.0, 501.5],    # outside in z
                         [0.02, 0, 499.9]])   # a second claim on particle 0: closer, wins
    m = match_to_truth(detected, truth, tolerance_xy_mm=0.1, tolerance_z_mm=1.0)
    assert m.detected.tolist() == [3] and m.truth.tolist() == [0]


def test_assignment_prefers_more_matches_over_one_close_pair():
    truth = np.array([[0, 0, 0], [0.15, 0, 0]], float)
    detected = np.array([[0.08, 0, 0], [-0.05, 0, 0]], float)
    m = match_to_truth(detected, truth, 0.1, 1.0)
    assert sorted(zip(m.detected.tolist(), m.truth.tolist())) == [(0, 1), (1, 0)]


def test_scores_over_frames():
    score = LocationScore(tolerance_xy_mm=0.2, tolerance_z_mm=2.0)
    for _ in range(5):
        truth = RNG.uniform(0, 50, size=(200, 3))
        noise = np.c_[RNG.normal(0, 0.01, (200, 2)), RNG.normal(0, 0.2, 200)]
        detected = (truth + noise)[:180]                      # 20 missed
        detected = np.vstack([detected, RNG.uniform(60, 90, size=(9, 3))])  # 9 ghosts
        score.add(detected, truth)
    assert score.n_truth == 1000 and score.n_detected == 945
    assert abs(score.located_fraction - 0.9) < 1e-12
    assert abs(score.ghost_fraction - 45 / 945) < 1e-12
    hw = score.half_width_95_mm()
    assert 0.015 < hw[0] < 0.025 and 0.3 < hw[2] < 0.5   # 1.96 sigma
    assert np.isnan(LocationScore(1, 1).half_width_95_mm()).all()


def test_non_finite_rows_never_match():
    truth = np.array([[0, 0, 0], [np.nan, 0, 0]], float)
    m = match_to_truth(np.array([[np.nan, 0, 0], [0, 0, 0.1]]), truth, 0.1, 1.0)
    assert m.detected.tolist() == [1] and m.truth.tolist() == [0]


def test_uncounted_true_particles_are_no_ghosts_and_not_in_the_located_fraction():
    from plen_locate.evaluation import locatable

    truth = np.array([[0, 0, 0], [5, 0, 0], [10, 0, 0]], float)
    views = np.array([[5, 2, 0], [1, 2, 2], [0, 0, 3]])
    counted = locatable(views)
    assert counted.tolist() == [True, False, True]
    score = LocationScore(0.1, 1.0)
    score.add(np.array([[0, 0, 0], [5, 0, 0], [30, 0, 0]], float), truth, counted)
    assert score.n_truth == 2 and score.n_matched == 1 and score.located_fraction == 0.5
    assert abs(score.ghost_fraction - 1 / 3) < 1e-12  # only the detection at x=30 is a ghost
