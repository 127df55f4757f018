"""ETC locator core against ground truth: centroids, grouping and triangulation, metric output."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.special import erf

from etc_synthetic import particles_in_view
from plen_locate.etc import STAGES, BorderMode, EtcConfig, EtcLocator, ParticleImages
from plen_locate.etc.config import config_from_mapping
from plen_locate.etc.detection import GAIN_CODE_MAX, CentroidWindow, WhiteCorrection, bandpass, find_peaks
from plen_locate.etc.grouping import epipolar_links, etc_groups
from plen_locate.etc.lenses import LensGraph
from plen_locate.etc.triangulation import triangulate
from plen_locate.evaluation import match_to_truth


@pytest.fixture(scope="module")
def rendered(setup):
    rng = np.random.default_rng(11)
    white = setup.camera.render_white(rng)
    particles = particles_in_view(setup, 25, rng)
    image, truth = setup.camera.render(particles, rng)
    return white, image, truth


def _spot(shape, centre, sigma=0.7, rho=0.6):
    yy, xx = np.mgrid[:shape[0], :shape[1]]
    r = np.hypot(xx - centre[0], yy - centre[1])
    return erf((rho - r) / (np.sqrt(2) * sigma)) + erf((rho + r) / (np.sqrt(2) * sigma))


# ---- 2D stages ---------------------------------------------------------------------------------
def test_centroids_of_isolated_spots_within_a_few_hundredths_of_a_pixel():
    rng = np.random.default_rng(1)
    centres = np.column_stack([np.arange(20, 480, 23.0) + rng.uniform(-0.5, 0.5, 20),
                               rng.uniform(20, 80, 20)])
    image = sum(_spot((100, 500), c) for c in centres) * 0.3 + 0.02
    image = (image + rng.normal(0, 0.003, image.shape)).astype(np.float32)
    filtered = bandpass(image, 3, 0.0)
    peaks = find_peaks(filtered, 0.05, 1, 6)
    assert len(peaks) == len(centres)
    result = CentroidWindow(2.5, 2)(filtered, peaks)
    order = np.argsort(result.xy_px[:, 0])
    error = result.xy_px[order] - centres
    assert np.abs(error).max() < 0.05
    assert np.abs(error).max() > 0  # noise is there: the check could fail


def test_aperture_symmetric_window_removes_the_pull_of_the_lens_border():
    rng = np.random.default_rng(2)
    lens_centre, radius = np.array([32.3, 31.8]), 11.05
    yy, xx = np.mgrid[:64, :64]
    coverage = np.clip(radius + 0.5 - np.hypot(xx - lens_centre[0], yy - lens_centre[1]), 0, 1)
    plain_error, symmetric_error = [], []
    window = CentroidWindow(2.5, 4)
    for _ in range(60):
        angle, distance = rng.uniform(0, 2 * np.pi), rng.uniform(9.5, 10.6)
        true = lens_centre + distance * np.array([np.cos(angle), np.sin(angle)])
        image = (_spot((64, 64), true) * (coverage > 0.2)).astype(np.float32)
        peak = np.rint(true).astype(np.int64)[None, :]
        outward = (true - lens_centre) / distance
        plain_error.append((window(image, peak).xy_px[0] - true) @ outward)
        symmetric = window(image, peak, lens_centre[None, :], radius)
        symmetric_error.append((symmetric.xy_px[0] - true) @ outward)
    # the plain centroid is pulled towards the lens centre; the symmetric one much less
    assert np.mean(plain_error) < -0.05
    assert abs(np.mean(symmetric_error)) < 0.4 * abs(np.mean(plain_error))
    assert np.percentile(np.abs(symmetric_error), 95) < 0.6 * np.percentile(np.abs(plain_error), 95)


def test_white_correction_removes_dark_level_and_vignetting():
    white = np.full((8, 8), 10.0)
    white[2:6, 2:6] = 10.0 + 200.0 * np.linspace(0.5, 1.0, 4)[None, :]
    correction = WhiteCorrection(white, white_floor=0.2, full_scale=255.0)
    frame = 10.0 + 0.5 * (white - 10.0)  # half the white signal everywhere, same dark level
    corrected = correction(frame.astype(np.float32))
    inside = corrected[2:6, 2:6]
    # to the rounding of the gain's 16-bit codes (half a step: 1 part in 65535 of the largest gain)
    assert np.allclose(inside, inside[0, 0], rtol=2.0 / GAIN_CODE_MAX)
    assert corrected[0, 0] == 0.0  # gaps between micro-images are masked


# ---- 3D stages on exact micro-image positions ---------------------------------------------------
def test_triangulate_is_exact_for_noise_free_views():
    rng = np.random.default_rng(4)
    n_groups, views = 50, 6
    p = rng.uniform(100, 400, (n_groups, 2))
    v = rng.uniform(2.5, 10.0, n_groups)
    centres = p[:, None, :] + rng.uniform(-30, 30, (n_groups, views, 2))
    x = centres + (p[:, None, :] - centres) / v[:, None, None]
    group = np.repeat(np.arange(n_groups), views)
    result = triangulate(group, n_groups, x.reshape(-1, 2), centres.reshape(-1, 2))
    assert np.allclose(result.xy_px, p, atol=1e-8)
    assert np.allclose(result.virtual_depth, v, rtol=1e-10)
    assert result.residual_px.max() < 1e-8
    assert (result.n_views == views).all()


def test_grouping_and_triangulation_exact_on_true_micro_image_positions(setup, rendered):
    _, _, truth = rendered
    micro = truth.micro_images
    white, _, _ = rendered
    locator = EtcLocator(setup.calibration, white, EtcConfig(border_mode=BorderMode.OFF))
    lens = locator.graph.index_of(micro.lens_ij)
    keep = micro.inside & (lens >= 0)
    images = ParticleImages(np.column_stack([micro.x_px, micro.y_px])[keep], np.ones(keep.sum()), lens[keep],
                            np.zeros(keep.sum(), bool))
    estimates = locator.type_estimates(images)
    assert len(estimates) > 0.8 * len(truth) * 2  # most particles, in at least two lens types
    # every estimate is one true particle's exact virtual point of its lens type
    for row in range(len(estimates)):
        t = estimates.lens_type[row]
        distance = np.hypot(truth.x_px[:, t] - estimates.xy_px[row, 0], truth.y_px[:, t] - estimates.xy_px[row, 1])
        k = int(np.nanargmin(distance))
        assert distance[k] < 1e-6
        assert estimates.virtual_depth[row] == pytest.approx(truth.virtual_depth[k, t], rel=1e-8)
        assert estimates.residual_px[row] < 1e-6


def test_epipolar_links_are_mutual_and_within_tolerance(setup, rendered):
    _, _, truth = rendered
    micro = truth.micro_images
    graph = LensGraph(setup.calibration.microlens, setup.size_px, setup.size_px)
    lens = graph.index_of(micro.lens_ij)
    keep = micro.inside & (lens >= 0)
    xy = np.column_stack([micro.x_px, micro.y_px])[keep] + np.random.default_rng(5).normal(0, 0.05, (keep.sum(), 2))
    links = epipolar_links(xy, lens[keep], graph, 0.3, 2.0, 12.0)
    rows, dirs = np.nonzero(links.partner >= 0)
    assert rows.size > 0
    partner = links.partner[rows, dirs]
    assert (links.partner[partner, (dirs + 3) % 6] == rows).all()
    assert np.nanmax(links.distance_px) <= 0.3
    # links join images of the same particle
    same = micro.particle_id[keep][rows] == micro.particle_id[keep][partner]
    assert same.mean() > 0.98
    groups = etc_groups(links, 1.0, 0.0, 0.1, 3)
    assert groups.n_groups > 0 and groups.image.size >= 3 * groups.n_groups


# ---- whole locator on a rendered frame ------------------------------------------------------------
def test_metric_particles_against_ground_truth(setup, rendered):
    white, image, truth = rendered
    locator = EtcLocator(setup.calibration, white)
    table = locator.locate(image)
    detected = np.column_stack([table["x_mm"], table["y_mm"], table["z_mm"]])
    match = match_to_truth(detected, truth.xyz_mm, 0.5, 3.0)
    assert len(match.truth) >= 0.75 * len(truth)
    assert len(match.detected) >= 0.9 * len(table)
    error = detected[match.detected] - truth.xyz_mm[match.truth]
    half_width = np.percentile(np.abs(error), 95, axis=0)
    assert half_width[0] < 0.1 and half_width[1] < 0.1
    assert half_width[2] < 1.5
    assert set(np.unique(table["lens_type"])) <= {0, 1, 2}
    assert (table["n_views"] >= 3).all()
    assert set(locator.last_timing_ms) == set(STAGES)


def test_without_metric_calibration_the_metric_columns_are_nan(setup, rendered):
    white, image, truth = rendered
    calibration = type(setup.calibration)(setup.calibration.sensor, setup.calibration.microlens, None)
    table = EtcLocator(calibration, white).locate(image)
    assert len(table) > 0.8 * len(truth)
    assert np.isnan(table["z_mm"]).all()
    # the image-space columns are the same as with the metric model: mapped through it, they match
    x_mm, y_mm, z_mm = setup.calibration.metric.image_to_object(table["x_px"], table["y_px"], table["virtual_depth"],
                                                                 table["lens_type"].astype(np.int64))
    match = match_to_truth(np.column_stack([x_mm, y_mm, z_mm]), truth.xyz_mm, 0.5, 3.0)
    assert len(match.truth) >= 0.75 * len(truth)


def test_border_modes_trade_views_against_the_pull_of_the_lens_border(setup):
    """Cut micro-images pull centroids towards the lens centre, which biases z towards the camera.

    Pooled over three frames (75 particles): `exclude` drops the cut images (a third fewer views,
    little bias), the default `symmetric` keeps them (as many views as `off`) with less bias than `off`.
    """
    assert EtcConfig().border_mode is BorderMode.SYMMETRIC
    frames = []
    for seed in (11, 12, 13):
        rng = np.random.default_rng(seed)
        white = setup.camera.render_white(rng)
        image, truth = setup.camera.render(particles_in_view(setup, 25, rng), rng)
        frames.append((white, image, truth))
    found, views, z_bias_mm = {}, {}, {}
    for mode in (BorderMode.OFF, BorderMode.SYMMETRIC, BorderMode.EXCLUDE):
        errors, n_views = [], []
        for white, image, truth in frames:
            table = EtcLocator(setup.calibration, white, EtcConfig(border_mode=mode)).locate(image)
            detected = np.column_stack([table["x_mm"], table["y_mm"], table["z_mm"]])
            match = match_to_truth(detected, truth.xyz_mm, 0.5, 3.0)
            errors.append(detected[match.detected] - truth.xyz_mm[match.truth])
            n_views.append(table["n_views"])
        found[mode] = sum(len(e) for e in errors)
        views[mode] = float(np.concatenate(n_views).mean())
        z_bias_mm[mode] = float(np.concatenate(errors)[:, 2].mean())
    report = f"found {found}, mean views {views}, mean z error {z_bias_mm} mm"
    assert views[BorderMode.EXCLUDE] < 0.8 * views[BorderMode.OFF], report
    assert views[BorderMode.SYMMETRIC] > 0.95 * views[BorderMode.OFF], report
    assert z_bias_mm[BorderMode.OFF] < -0.03, report                        # the pull is there to remove
    assert abs(z_bias_mm[BorderMode.SYMMETRIC]) < abs(z_bias_mm[BorderMode.OFF]), report
    assert abs(z_bias_mm[BorderMode.EXCLUDE]) < abs(z_bias_mm[BorderMode.OFF]), report
    assert found[BorderMode.SYMMETRIC] >= found[BorderMode.EXCLUDE] >= 0.85 * 75, report


def test_wrong_frame_size_is_refused_with_both_sizes(setup, rendered):
    white, _, _ = rendered
    locator = EtcLocator(setup.calibration, white)
    with pytest.raises(ValueError, match="256x256.*512x512"):
        locator.locate(np.zeros((256, 256), np.uint8))


def test_config_validation_names_the_setting():
    with pytest.raises(ValueError, match="epipolar_tolerance_px"):
        EtcConfig(epipolar_tolerance_px=-1.0)
    with pytest.raises(ValueError, match="virtual_depth_min"):
        EtcConfig(virtual_depth_min=8.0, virtual_depth_max=4.0)
    with pytest.raises(ValueError, match="unknown ETC setting"):
        config_from_mapping({"peak_treshold": 0.1})
    with pytest.raises(ValueError, match="border_mode"):
        config_from_mapping({"border_mode": "sometimes"})
    assert config_from_mapping({"peak_threshold": 1, "border_mode": "off"}).border_mode is BorderMode.OFF


# ---- compiled kernels against the OpenCV / single-window formulations -----------------------
def test_fused_frame_pass_equals_white_bandpass_and_peaks(setup, rendered):
    white, image, _ = rendered
    # the OpenCV steps' peaks, not moved to large spots' centres (tests/test_etc_large_spots.py)
    locator = EtcLocator(setup.calibration, white, EtcConfig(large_spot_ratio=0.0))
    cfg = locator.config
    images = locator.particle_images(image)
    # with the frame's own background (`background.GapBackground`, here ~0: the white's light only)
    corrected = locator._correction(image.dtype)(image, background=locator.frame_pass.last_background)
    filtered = bandpass(corrected, cfg.background_half_width_px, cfg.noise_threshold)
    expected = find_peaks(filtered, cfg.peak_threshold, cfg.peak_half_width_px, locator.edge_px)
    assert locator.last_counts["peaks"] == len(expected) > 50
    # the pass itself keeps only a ring of band-passed rows; the whole frame on request
    kept = np.full(image.shape, np.nan, np.float32)
    assert locator.frame_pass(image).filtered is None
    assert locator.frame_pass(image, filtered_out=kept).filtered is kept
    np.testing.assert_allclose(kept, filtered, atol=2e-6)
    # every particle image sits on (one of) the OpenCV peaks it was found from
    on_peak = np.abs(images.xy_px[:, None, :] - expected[None, :, :]).max(axis=2).min(axis=1)
    assert np.all(on_peak <= locator.window.reach_px)


@pytest.mark.parametrize("half_width_px, peak_half_width_px", [(1, 1), (3, 1), (4, 2), (7, 3), (15, 1)])
def test_frame_kernel_equals_opencv_bandpass_and_peaks_for_any_window(half_width_px, peak_half_width_px):
    from plen_locate.etc.frame_pass import frame_kernel

    rng = np.random.default_rng(11)
    raw = cv2.GaussianBlur(rng.integers(0, 256, (150, 211)).astype(np.float32), (0, 0), 1.2).astype(np.uint8)
    gain = rng.uniform(0.5, 2.0, raw.shape).astype(np.float32) / 255
    offset = (gain * 3.0).astype(np.float32)
    corrected = cv2.subtract(cv2.multiply(raw, gain, dtype=cv2.CV_32F), offset)
    expected_filtered = bandpass(corrected, half_width_px, 0.01)
    edge_px = 5
    expected_peaks = find_peaks(expected_filtered, 0.02, peak_half_width_px, edge_px)
    filtered = np.empty_like(corrected)
    peaks = np.empty((4096, 2), np.int64)
    no_windows = np.zeros((0, 2, 1)), np.zeros(0)
    kept = np.empty_like(corrected)
    n = frame_kernel(raw, gain, 1.0, 3.0, half_width_px, 0.01, 0.02, peak_half_width_px, edge_px, filtered, kept, peaks,
                     np.zeros(raw.shape[0], np.int64), np.full(raw.shape[0], -1, np.int64),
                     np.arange(raw.shape[0] + 1, dtype=np.int64), np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1),
                     *no_windows, 1, False, 0.0, 0.0, np.empty(4096, np.int64), np.empty(4096, bool),
                     np.empty((5, 0, 4096)), np.empty((0, 4096), bool))
    np.testing.assert_allclose(kept, corrected, atol=1e-6)
    np.testing.assert_allclose(filtered, expected_filtered, atol=2e-6)
    assert n == len(expected_peaks) > 20
    np.testing.assert_array_equal(peaks[:n], expected_peaks)


def test_lens_row_runs_describe_the_lens_map_and_give_each_peak_its_lens(setup, rendered):
    from plen_locate.etc.frame_pass import LensRowRuns

    white, image, _ = rendered
    locator = EtcLocator(setup.calibration, white, EtcConfig())
    runs = locator.frame_pass.lens_runs
    np.testing.assert_array_equal(runs.to_map(locator.width_px), locator.pixel_lens)
    assert runs.lens.size > 2 * locator.graph.n_lenses  # a run per disc and gap, not a run per row
    found = locator.frame_pass(image)
    lens_at = locator.pixel_lens[found.peaks_xy[:, 1], found.peaks_xy[:, 0]]
    # large spots' peaks moved onto one pixel (`large_spots`): one keeps its lens, the others have none
    dropped = (found.lens < 0) & (lens_at >= 0)
    assert dropped.sum() == locator.frame_pass.last_large_duplicates
    np.testing.assert_array_equal(found.lens[~dropped], lens_at[~dropped])
    tiny = np.array([[-1, -1, 3, 3], [5, -1, -1, 7]])
    np.testing.assert_array_equal(LensRowRuns.of(tiny).to_map(4), tiny)


def test_shared_gather_windows_equal_separate_windows():
    rng = np.random.default_rng(5)
    image = rng.random((64, 64)).astype(np.float32)
    peaks = rng.integers(8, 56, (40, 2))
    centres = peaks + rng.uniform(-9, 9, (40, 2))
    outer, inner = CentroidWindow(2.5, 1), CentroidWindow(1.8, 1)
    from plen_locate.etc.detection import centroids_in_windows

    both = centroids_in_windows((outer, inner), image, peaks, centres, 10.0)
    for window, shared in zip((outer, inner), both):
        alone = window(image, peaks, centres, 10.0)
        # float32 arithmetic (kernels): equal to its rounding, whatever order LLVM sums in
        np.testing.assert_allclose(shared.xy_px, alone.xy_px, atol=1e-6)
        np.testing.assert_allclose(shared.mass, alone.mass, rtol=1e-6)
        np.testing.assert_array_equal(shared.cut, alone.cut)
    assert np.abs(both[0].xy_px - both[1].xy_px).max() > 0.01  # the windows do differ


def test_kernels_refuse_out_of_range_indices():
    xy = np.zeros((3, 2))
    with pytest.raises(ValueError, match="group labels"):
        triangulate(np.array([0, 1, 5]), 2, xy, xy)
    with pytest.raises(ValueError, match="inside"):
        CentroidWindow(2.5, 1)(np.zeros((20, 20), np.float32), np.array([[1, 10]]))


@pytest.mark.parametrize("symmetric, reject", [(True, False), (True, True), (False, False), (False, True)])
def test_usable_images_kernel_equals_the_numpy_selection(symmetric, reject):
    from plen_locate.etc.lenses import usable_images_kernel, usable_images_reference

    rng = np.random.default_rng(21)
    k, n_lenses, usable, min_kept, particle_radius = 5000, 40, 10.0, 0.3, 2.5
    centres = rng.uniform(0, 500, (n_lenses, 2))
    lens = rng.integers(-1, n_lenses, k)
    xy = centres[np.maximum(lens, 0)] + rng.uniform(-12, 12, (k, 2))
    mass = rng.uniform(-0.2, 2.0, k)
    mass[rng.random(k) < 0.01] = np.nan
    kept = rng.uniform(0, 1, k)
    cut_in = rng.random(k) < 0.4
    crowded = rng.random(k) < 0.3
    out = np.empty((k, 2)), np.empty(k), np.empty(k, np.int64), np.empty(k, bool)
    n, on_table, n_crowded = usable_images_kernel(
        lens, xy[:, 0].copy(), xy[:, 1].copy(), mass, kept, cut_in, crowded, centres[:, 0].copy(),
        centres[:, 1].copy(), usable, min_kept if symmetric else 0.0, -1.0 if symmetric else particle_radius, reject,
        *out)
    # the selection as the numpy formulation makes it
    reference = usable_images_reference(
        lens, xy[:, 0].copy(), xy[:, 1].copy(), mass, kept, cut_in, crowded, centres[:, 0].copy(),
        centres[:, 1].copy(), usable, min_kept if symmetric else 0.0, -1.0 if symmetric else particle_radius, reject)
    assert (on_table, n_crowded) == reference[4:]
    assert n == reference[0].shape[0] > 100
    for compiled, expected in zip(out, reference[:4]):
        np.testing.assert_array_equal(compiled[:n], expected)
