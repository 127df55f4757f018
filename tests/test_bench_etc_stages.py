"""bench_etc_accuracy's stage accounting (issue #15): where the ETC locator loses particles, against ground truth."""
import sys
from pathlib import Path

import numpy as np
import pytest

from plen_driver.synth.family import draw_camera
from plen_locate.etc import EtcConfig, EtcLocator, TypeFit
from plen_locate.mla_calibration import average_white

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_etc_accuracy import (  # noqa: E402
    ISOLATED_GAP_PX,
    STAGE_COLUMNS,
    CentroidCeiling,
    DetectionOracle,
    _has_close_neighbour,
    _matched,
    family_frames,
    isolated_views,
    noise_free_frames,
    noise_free_scatter,
    plane_losses,
    score,
    stage_losses,
)
from plen_driver.synth.truth import MicroImages  # noqa: E402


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


def _spots(centres_px, lens_ij, radius_px, sigma_px=0.5):
    """MicroImages of lit spots at ``centres_px`` in lenses ``lens_ij`` (the fields isolated_views reads)."""
    n = len(centres_px)
    centres = np.asarray(centres_px, float)
    z = np.zeros(n)
    return MicroImages(np.arange(n), np.arange(n), np.asarray(lens_ij, np.int64), np.zeros(n, np.int8),
                       np.zeros((n, 2)), centres[:, 0], centres[:, 1], np.ones(n, bool), np.zeros(n, bool),
                       np.ones(n), centres, np.ones(n), np.full(n, float(radius_px)), np.full(n, sigma_px), z)


def test_isolated_views_are_those_whose_nearest_spot_of_the_same_lens_is_beyond_the_gap():
    """Spots of radius 1 px + 2 x 0.5 px: two 4.9 px apart in one lens overlap within the 1 px gap, one 5.1 px
    away does not; a spot of another lens at the same place never counts."""
    edge = 2 * (1.0 + 2 * 0.5)
    assert np.isclose(edge + ISOLATED_GAP_PX, 5.0)
    spots = _spots([[10.0, 10.0], [14.9, 10.0], [40.0, 40.0], [45.1, 40.0], [10.0, 10.0]],
                   [[0, 0], [0, 0], [1, 0], [1, 0], [2, 0]], radius_px=1.0)
    assert isolated_views(spots).tolist() == [False, False, True, True, True]


def test_noise_free_frames_render_the_same_particles_without_noise():
    """The same truth, and an image that does not change between renders (no shot or read noise)."""
    drawn = draw_camera(2)
    frames = family_frames(drawn, 40, 1, seed=3)
    first, second = noise_free_frames(drawn, frames), noise_free_frames(drawn, frames)
    assert np.array_equal(first[0][1].xyz_mm, frames[0][1].xyz_mm)
    assert np.array_equal(first[0][0], second[0][0])
    assert not np.array_equal(first[0][0], frames[0][0])


def test_the_centroid_ceiling_puts_the_images_on_their_true_spots_and_scores_no_worse():
    """CentroidCeiling: exactly the particle images measured within 1 px of a true spot lie on noise-free spot
    centroids, and the ceiling scores like the measured centroids or better (one particle here or there may go:
    150 particles, per_type) on a small family frame; the noise-free scatter is filled in."""
    drawn = draw_camera(2)
    white = average_white(drawn.render_white(np.random.default_rng([drawn.seed, 1]), n=1))
    frames = family_frames(drawn, 150, 1, seed=11)
    measured = EtcLocator(drawn.calibration, white)
    scored, _, matchings, _ = score(measured, frames)
    ceiling = CentroidCeiling(EtcLocator(drawn.calibration, white), frames)
    perfect, _, _, _ = score(ceiling, frames)
    spots = frames[0][1].micro_images.centroid_px
    spots = spots[np.isfinite(spots).all(axis=1)]
    on_spot = (np.abs(ceiling.locator.last_images.xy_px[:, None, :] - spots[None]).max(axis=2) < 1e-9).any(axis=1)
    near = (np.hypot(*(measured.last_images.xy_px[:, None, :] - spots[None]).transpose(2, 0, 1)) <= 1.0).any(axis=1)
    assert np.array_equal(on_spot, near) and near.mean() > 0.8
    assert perfect.located_fraction >= scored.located_fraction - 0.02
    assert perfect.ghost_fraction <= scored.ghost_fraction + 0.02
    losses = noise_free_scatter(measured, drawn, frames, stage_losses(measured, frames, matchings))
    assert 0.0 < losses["nf50"] <= losses["nf95"] <= 1.0
    assert 0.0 < losses["iso"] < 1.0 and losses["iso95"] <= losses["ovl95"]


def test_the_exact_ceiling_puts_the_images_on_the_exact_points_and_locates_them_without_error():
    """CentroidCeiling target exact: the images measured within 1 px of a true spot's centroid lie on the exact
    images of their particle centres (truth x_px, y_px), and the particles the joint fit locates from them are
    where the truth says (the calibration is the camera's own: every error left would be the locator's model);
    an unknown target is refused by name."""
    drawn = draw_camera(2)
    white = average_white(drawn.render_white(np.random.default_rng([drawn.seed, 1]), n=1))
    frames = family_frames(drawn, 150, 1, seed=11)
    config = EtcConfig(type_fit=TypeFit.JOINT, large_spot_ratio=2.0)
    measured = EtcLocator(drawn.calibration, white, config)
    scored, _, _, _ = score(measured, frames)
    ceiling = CentroidCeiling(EtcLocator(drawn.calibration, white, config), frames, "exact")
    perfect, _, _, _ = score(ceiling, frames)
    mi = frames[0][1].micro_images
    lit = np.isfinite(mi.centroid_px).all(axis=1)
    exact = np.column_stack([mi.x_px, mi.y_px])[lit]
    spots = mi.centroid_px[lit]
    on_exact = (np.abs(ceiling.locator.last_images.xy_px[:, None, :] - exact[None]).max(axis=2) < 1e-9).any(axis=1)
    near = (np.hypot(*(measured.last_images.xy_px[:, None, :] - spots[None]).transpose(2, 0, 1)) <= 1.0).any(axis=1)
    assert np.array_equal(on_exact, near) and near.mean() > 0.8
    row = perfect.row()
    assert perfect.located_fraction >= scored.located_fraction
    assert row["x95_mm"] < 1e-3 and row["y95_mm"] < 1e-3 and row["z95_mm"] < 1e-2
    with pytest.raises(ValueError, match="target 'noisy'"):
        CentroidCeiling(measured, frames, "noisy")


def test_the_detection_oracle_gives_the_true_images_and_locates_at_least_what_the_exact_ceiling_does():
    """DetectionOracle: its images are the truth's micro-images that see the particle centre inside the usable
    aperture with half the spot's light, at their exact points and in their own lenses; it locates no fewer
    particles than the exact ceiling of the measured detections, with no error."""
    drawn = draw_camera(2)
    white = average_white(drawn.render_white(np.random.default_rng([drawn.seed, 1]), n=1))
    frames = family_frames(drawn, 150, 1, seed=11)
    config = EtcConfig(type_fit=TypeFit.JOINT, large_spot_ratio=2.0)
    oracle = DetectionOracle(EtcLocator(drawn.calibration, white, config), frames)
    located, _, _, _ = score(oracle, frames)
    exact, _, _, _ = score(CentroidCeiling(EtcLocator(drawn.calibration, white, config), frames, "exact"), frames)
    mi = frames[0][1].micro_images
    graph = oracle.locator.graph
    images = oracle.locator.last_images
    shown = mi.inside & (mi.visible_fraction >= 0.5) & (graph.index_of(mi.lens_ij) >= 0)
    assert 0 < len(images.xy_px) <= shown.sum()
    truth_points = {(round(x, 9), round(y, 9), int(lens)) for x, y, lens in
                    zip(mi.x_px[shown], mi.y_px[shown], graph.index_of(mi.lens_ij)[shown])}
    assert {(round(x, 9), round(y, 9), int(lens)) for (x, y), lens in zip(images.xy_px, images.lens)} <= truth_points
    assert np.hypot(*(images.xy_px - graph.centres_px[images.lens]).T).max() <= oracle.locator.usable_radius_px
    assert located.located_fraction >= exact.located_fraction
    assert located.row()["z95_mm"] < 1e-2 and located.ghost_fraction == 0.0
