"""bench_etc_accuracy's stage accounting (issue #15): where the ETC locator loses particles, against ground truth."""
import sys
from pathlib import Path

import numpy as np

from plen_driver.synth.family import draw_camera
from plen_locate.etc import EtcConfig, EtcLocator
from plen_locate.mla_calibration import average_white

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_etc_accuracy import (  # noqa: E402
    STAGE_COLUMNS,
    _has_close_neighbour,
    _matched,
    family_frames,
    plane_losses,
    score,
    stage_losses,
)


def test_close_neighbours_are_those_inside_the_merge_ellipsoid():
    """Two particles 0.3 mm apart in-plane are one for the merge at 4 mm in depth, two at 6 mm (merge_z_mm 5)."""
    config = EtcConfig()
    truth = np.array([[0.0, 0.0, 600.0], [0.3, 0.0, 604.0], [10.0, 0.0, 600.0], [10.3, 0.0, 606.0]])
    assert _has_close_neighbour(truth, config).tolist() == [True, True, False, False]


def test_the_loose_match_finds_a_wrong_depth_that_the_scoring_match_rejects():
    """An estimate 0.1 mm off in-plane and 8 mm deep: matched within 20 mm, not within the 3 mm of the score."""
    truth = np.array([[0.0, 0.0, 600.0], [5.0, 5.0, 600.0]])
    estimates = np.array([[0.1, 0.0, 608.0], [5.0, 5.1, 600.5], [np.nan, 0.0, 600.0]])
    assert _matched(estimates, truth, 20.0).tolist() == [True, True]
    assert _matched(estimates, truth, 3.0).tolist() == [False, True]


def test_stage_losses_account_for_the_located_particles_of_a_family_camera():
    """On a small family camera frame: fractions in [0, 1], the final figures equal the score's, stages nest."""
    drawn = draw_camera(2)
    white = average_white(drawn.render_white(np.random.default_rng([drawn.seed, 1]), n=1))
    locator = EtcLocator(drawn.calibration, white)
    frames = family_frames(drawn, 150, 1, seed=11)
    scored, _, matchings, _ = score(locator, frames)
    losses = stage_losses(locator, frames, matchings)
    by_depth = losses.pop("by_depth")
    assert set(losses) == set(STAGE_COLUMNS)
    assert by_depth[:, 0].sum() == 150
    located = by_depth[:, -1]
    assert np.isclose(np.nansum(located * by_depth[:, 0]) / 150, losses["located"])
    ghost_xy_defined = losses["ghosts"] > 0  # the share of ghosts near a true particle is NaN without ghosts
    assert np.isnan(losses["ghost_xy"]) != ghost_xy_defined
    fractions = STAGE_COLUMNS[:STAGE_COLUMNS.index("bias50")]
    assert not ghost_xy_defined or losses["ghost_dup"] <= losses["ghost_xy"]
    assert all(0.0 <= losses[c] <= 1.0 for c in fractions if c not in ("ghost_xy", "ghost_dup") or ghost_xy_defined)
    assert 0.0 < losses["meas95"] <= 1.0  # detected within 1 px of the noise-free centroid, by definition
    assert 0.0 <= losses["bias50"] <= losses["bias95"] and losses["meas50"] <= losses["meas95"]
    assert losses["located"] == scored.located_fraction
    assert np.isclose(losses["ghosts"], scored.ghost_fraction)
    assert losses["det_type"] <= losses["det_any"]
    assert losses["est_ok"] <= losses["est_xy"]
    assert losses["m_close"] <= losses["m_drop"]
    assert losses["located"] > 0.5
    planes = plane_losses(matchings)
    assert planes["located"] == scored.located_fraction
    assert losses["located"] <= planes["found_xy"] <= 1.0
    assert planes["by_depth"][:, 0].sum() == 150
