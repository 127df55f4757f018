"""The compiled loops of the raw depth estimator (plen_locate.refocus.kernels) against their numpy references."""
from __future__ import annotations

import numpy as np
import pytest

from etc_synthetic import particles_in_view, small_setup
from plen_locate.refocus.correlation import _QUADRATIC_FIT, correlate_candidates, mutual_best
from plen_locate.refocus.kernels import correlate_pairs_kernel
from plen_locate.refocus.raw_depth import RawDepthEstimator, image_depths, link_groups


@pytest.fixture(scope="module")
def crowded_scene():
    """A 512 px macro_f2.4 sensor with 120 particles: enough pairs that cut, blurred and moved ones all occur."""
    setup = small_setup("macro_f2.4", size_px=512)
    rng = np.random.default_rng(5)
    white = setup.camera.render_white(rng)
    frames = [setup.camera.render(particles_in_view(setup, 120, rng), rng, frame_index=k)[0] for k in range(2)]
    return setup, white, frames


def test_correlation_kernel_equals_numpy_reference(crowded_scene):
    setup, white, frames = crowded_scene
    estimator = RawDepthEstimator(setup.calibration, white)
    cfg = estimator.config
    corrected, peaks, lens, xy = estimator.particle_images(frames[0])
    reference, compiled = (correlate_candidates(corrected, estimator.type_map, peaks, lens, estimator.graph,
                                                cfg.patch_radius_px, cfg.epipolar_tolerance_px, cfg.virtual_depth_min,
                                                cfg.virtual_depth_max, guide_xy_px=xy,
                                                min_correlation=cfg.min_correlation, compiled=flag)
                           for flag in (False, True))
    assert len(reference) > 3000
    # the pairs themselves (candidate_pairs_kernel against the numpy search)
    for field in ("first", "second", "direction"):
        np.testing.assert_array_equal(getattr(compiled, field), getattr(reference, field))
    np.testing.assert_array_equal(compiled.overlap_px, reference.overlap_px)
    # float64 sums against float32 einsums
    np.testing.assert_allclose(compiled.correlation, reference.correlation, atol=1e-5)
    scored = reference.correlation > -1.0
    moved = np.hypot(*(reference.displacement_px - (xy[reference.second] - xy[reference.first])).T) > 0.6
    assert scored.sum() > 0.8 * len(reference) and (scored & moved).sum() > 100
    np.testing.assert_allclose(compiled.sharpness[scored], reference.sharpness[scored], atol=1e-5)
    # float64 sums against float32 einsums: a flat correlation peak amplifies their difference
    # in its sub-pixel fit, so a few pairs in ten thousand may differ by more than 2e-3 px
    error = np.abs(compiled.displacement_px[scored] - reference.displacement_px[scored]).max(axis=1)
    assert np.mean(error <= 2e-3) > 0.999 and error.max() < 1e-2
    accepted = [mutual_best(links, len(peaks), cfg.min_correlation, cfg.match_tolerance_px, cfg.min_overlap_px,
                            cfg.virtual_depth_min, cfg.virtual_depth_max, cfg.min_sharpness, compiled=flag)
                for links, flag in ((reference, False), (compiled, True), (reference, True))]
    assert 1000 < len(accepted[0]) < 0.8 * len(reference)
    np.testing.assert_array_equal(accepted[0].first, accepted[1].first)
    np.testing.assert_array_equal(accepted[0].second, accepted[1].second)
    # mutual_best_kernel on the same links: the same selection
    for field in accepted[0].__dataclass_fields__:
        np.testing.assert_array_equal(getattr(accepted[2], field), getattr(accepted[0], field))
    # the per-image depth vote over the accepted links, with the agreement strict enough to drop some
    for agreement, min_links in ((0.1, 1), (0.01, 2)):
        voted = [image_depths(accepted[1], len(peaks), agreement, min_links, compiled=flag) for flag in (False, True)]
        assert np.isfinite(voted[0].virtual_depth).sum() > 300 and np.isnan(voted[0].virtual_depth).sum() > 300
        np.testing.assert_allclose(voted[1].virtual_depth, voted[0].virtual_depth, rtol=1e-12)
        np.testing.assert_array_equal(voted[1].n_links, voted[0].n_links)
        np.testing.assert_allclose(voted[1].confidence, voted[0].confidence, rtol=1e-12)
    # union-find components against scipy's, numbered alike
    centres = estimator.graph.centres_px[lens]
    for min_views in (2, 4):
        grouped = [link_groups(accepted[1], xy, centres, cfg.link_agreement, cfg.position_tolerance_px, min_views,
                               compiled=flag) for flag in (False, True)]
        assert grouped[0].n_groups > 100 and grouped[1].n_groups == grouped[0].n_groups
        for field in ("image", "group", "n_views", "n_links", "first_image"):
            np.testing.assert_array_equal(getattr(grouped[1], field), getattr(grouped[0], field))
        np.testing.assert_allclose(grouped[1].virtual_depth, grouped[0].virtual_depth, rtol=1e-12)
        np.testing.assert_allclose(grouped[1].confidence, grouped[0].confidence, rtol=1e-10)


def test_correlation_kernel_rejects_windows_off_the_sensor():
    width = height = 32
    y, x = np.mgrid[0:height, 0:width]
    image = np.exp(-((x - 16.0) ** 2 + (y - 16.0) ** 2) / 4.0).astype(np.float32).reshape(-1)
    type_map = np.zeros(width * height, np.int8)
    peaks = np.array([16, 16], np.int64)
    # second window centred 1 px from the left edge: its 9 x 9 gather would leave the sensor
    centre_x, centre_y = np.array([16, 1], np.int64), np.array([16, 16], np.int64)
    pair = np.zeros(2, np.int64)
    out = [np.zeros((2, 2), np.int64), np.zeros(2), np.zeros(2), np.zeros(2, np.int64), np.zeros((2, 2))]
    correlate_pairs_kernel(image, type_map, width, height, 2, peaks[:1], peaks[1:], np.zeros(1, np.int8), pair, pair,
                           centre_x, centre_y, np.arange(2), _QUADRATIC_FIT, 0.8, *out)
    shift, correlation, _, overlap, _ = out
    # a spot against itself: a perfect match at the centre; off the sensor: none
    assert correlation[0] == pytest.approx(1.0) and overlap[0] == 25 and not shift[0].any()
    assert correlation[1] == -1.0 and overlap[1] == 0


def test_estimator_kernels_equal_numpy_reference(crowded_scene):
    setup, white, frames = crowded_scene
    reference = RawDepthEstimator(setup.calibration, white, reuse_outputs=True, compiled=False)
    compiled = RawDepthEstimator(setup.calibration, white, reuse_outputs=True, compiled=True)
    for frame in frames:  # the second frame also checks that reused outputs are cleared alike
        a, b = reference.estimate(frame), compiled.estimate(frame)
        assert compiled.last_counts == reference.last_counts and compiled.last_counts["groups"] > 50
        written = a.depth_maps > 0
        np.testing.assert_array_equal(b.depth_maps > 0, written)
        np.testing.assert_allclose(b.depth_maps[written], a.depth_maps[written], rtol=1e-5)
        np.testing.assert_allclose(b.weight_maps, a.weight_maps, rtol=1e-4, atol=1e-12)
        assert (a.total_focus > 0).sum() > 5000
        np.testing.assert_allclose(b.total_focus, a.total_focus, atol=1e-5)
