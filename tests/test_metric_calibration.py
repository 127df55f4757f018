"""Metric calibration core (thesis 3.4) against ground truth: exact synthetic dots with noise."""
from dataclasses import replace

import numpy as np
import pytest

from plen_driver.synth.targets import plan_target_poses, simulate_target_points
from plen_locate.camera import MetricModel
from plen_locate.metric_calibration.calibrate import _covariance, calibrate_metric
from plen_locate.metric_calibration.fit import INTRINSIC_NAMES, FitOptions
from plen_locate.metric_calibration.plots import plot_detected_vs_model, plot_residual_histograms
from plen_locate.metric_calibration.start import estimate_start_model
from plen_locate.metric_calibration.targets import (
    DOT_CENTROID_RADIUS_PX,
    DOT_RIM_MARGIN_PX,
    TargetError,
    TargetPoints,
    dot_target_etc_config,
    index_dot_grid,
    index_target,
)
from plen_locate.presets import get_preset

SPACING_MM = {"macro_f2.4": 5.927, "micro_f26": 0.677}


def _targets(preset_name, n_poses, seed, sigma_xy_px=0.2, sigma_v_relative=0.005, grid=(11, 11), max_tilt_deg=30.0):
    """Exact dots of planned poses with noise; the default noise is about what the ETC locator gives
    on rendered targets for lens types near their focus (0.1-0.2 px, 0.3-0.5 % of v)."""
    preset = get_preset(preset_name)
    rng = np.random.default_rng(seed)
    targets = []
    for k, (rotation, translation) in enumerate(plan_target_poses(preset.volume_mm, n_poses, max_tilt_deg, rng)):
        points, _ = simulate_target_points(preset.metric, rotation, translation, SPACING_MM[preset_name], grid, rng,
                                           sigma_xy_px, sigma_v_relative, (2.0, preset.max_virtual_depth),
                                           source=f"pose{k}")
        targets.append(index_target(points))
    return preset, targets


def _relative_errors(result, truth: MetricModel):
    t_l = result.model.focus_distance_mm / truth.focus_distance_mm - 1.0
    b = result.model.mla_sensor_distance_mm / truth.mla_sensor_distance_mm - 1.0
    return t_l, b


@pytest.mark.parametrize("preset_name", ["macro_f2.4", "micro_f26"])
def test_recovers_known_parameters_from_noisy_dots(preset_name):
    preset, targets = _targets(preset_name, 8, seed=3)
    truth = preset.metric
    result = calibrate_metric(targets, SPACING_MM[preset_name], truth.focal_length_mm, preset.calibration.sensor)
    assert result.success
    t_l, b = _relative_errors(result, truth)
    assert abs(t_l) < 0.002 and np.all(np.abs(b) < 0.005), (t_l, b)
    # the standard errors describe the actual errors
    se = result.standard_errors
    assert abs(result.model.focus_distance_mm - truth.focus_distance_mm) < 4 * se["focus_distance_mm"]
    for i in range(3):
        assert abs(result.model.mla_sensor_distance_mm[i] - truth.mla_sensor_distance_mm[i]) < 4 * se[f"B{i}"]
    assert result.model.magnifying_conjugate == truth.magnifying_conjugate
    # the fitted model maps points like the true one (in-plane to a few um, depth to a fraction of its noise)
    rng = np.random.default_rng(0)
    x = rng.uniform(100, 1948, 200)
    y = rng.uniform(100, 1948, 200)
    v = rng.uniform(3.0, 7.0, 200)
    types = rng.integers(0, 3, 200)
    fitted = np.column_stack(result.model.image_to_object(x, y, v, types))
    expected = np.column_stack(truth.image_to_object(x, y, v, types))
    z_sigma = np.std(result.residual_mm[:, 2])
    assert np.median(np.abs(fitted - expected)[:, 2]) < 0.2 * z_sigma
    interval = result.residual_interval95_mm()
    for axis in "xyz":
        lo, hi = interval[axis]
        assert lo < 0 < hi
    assert result.warnings == []


def test_noise_free_dots_give_the_true_model_exactly():
    preset, targets = _targets("micro_f26", 6, seed=1, sigma_xy_px=0.0, sigma_v_relative=0.0)
    truth = preset.metric
    result = calibrate_metric(targets, SPACING_MM["micro_f26"], truth.focal_length_mm, preset.calibration.sensor)
    fitted = dict(zip(INTRINSIC_NAMES, (result.model.focus_distance_mm, *result.model.mla_sensor_distance_mm)))
    assert fitted["focus_distance_mm"] == pytest.approx(truth.focus_distance_mm, rel=1e-8)
    np.testing.assert_allclose(result.model.mla_sensor_distance_mm, truth.mla_sensor_distance_mm, rtol=1e-8)
    for name in ("x0_mm", "y0_mm", "k1", "k2", "d1", "d2", "dD"):
        assert getattr(result.model, name) == pytest.approx(getattr(truth, name), rel=1e-5, abs=1e-9), name
    assert np.max(np.abs(result.residual_mm)) < 1e-8
    gain = 1.0 + truth.dD * truth.main_lens_image_distance_mm
    assert result.petzval_combinations()["c1"] == pytest.approx(truth.d1 * gain, rel=1e-6)
    assert result.petzval_combinations()["e_per_mm"] == pytest.approx(truth.dD / gain, rel=1e-6)


def test_start_values_come_from_the_targets_alone():
    preset, targets = _targets("macro_f2.4", 8, seed=5)
    truth = preset.metric
    start = estimate_start_model(targets, SPACING_MM["macro_f2.4"], truth.focal_length_mm, preset.calibration.sensor)
    assert start.focus_distance_mm == pytest.approx(truth.focus_distance_mm, rel=0.01)
    np.testing.assert_allclose(start.mla_sensor_distance_mm, truth.mla_sensor_distance_mm, rtol=0.05)
    assert start.k1 == 0.0 and start.d1 == 0.0
    # dots all at one virtual depth cannot separate B_L from the B_i
    flat = []
    for target in targets[:3]:
        p = target.points
        v = np.full(len(p), 4.0) + np.random.default_rng(0).normal(0, 0.01, len(p))
        flat.append(replace(target, points=TargetPoints(p.x_px, p.y_px, v, p.lens_type, p.source)))
    with pytest.raises(ValueError, match="do not vary enough"):
        estimate_start_model(flat, SPACING_MM["macro_f2.4"], truth.focal_length_mm, preset.calibration.sensor)


def test_a_given_start_model_converges_to_the_same_solution():
    preset, targets = _targets("micro_f26", 6, seed=12)
    truth, sensor = preset.metric, preset.calibration.sensor
    options = FitOptions(loss="linear")
    default = calibrate_metric(targets, 0.677, truth.focal_length_mm, sensor, options=options)
    off = replace(truth, focus_distance_mm=truth.focus_distance_mm * 1.02,
                  mla_sensor_distance_mm=truth.mla_sensor_distance_mm * 0.95, k1=0.0, k2=0.0, d1=0.0, d2=0.0, dD=0.0)
    given = calibrate_metric(targets, 0.677, truth.focal_length_mm, sensor, start=off, options=options)
    assert given.model.focus_distance_mm == pytest.approx(default.model.focus_distance_mm, rel=1e-6)
    np.testing.assert_allclose(given.model.mla_sensor_distance_mm, default.model.mla_sensor_distance_mm, rtol=1e-5)


def test_standard_errors_shrink_with_more_poses():
    preset, few = _targets("macro_f2.4", 4, seed=11, grid=(9, 9))
    _, many = _targets("macro_f2.4", 12, seed=11, grid=(9, 9))
    sensor, f = preset.calibration.sensor, preset.metric.focal_length_mm
    plain = FitOptions(loss="linear", noise_weighting=False)
    se_few = calibrate_metric(few, SPACING_MM["macro_f2.4"], f, sensor, options=plain).standard_errors
    se_many = calibrate_metric(many, SPACING_MM["macro_f2.4"], f, sensor, options=plain).standard_errors
    # three times the dots: sqrt(3) ~ 1.7 times smaller errors for the depth-scale parameters
    for name in ("focus_distance_mm", "B0", "B1", "B2", "x0_mm", "y0_mm"):
        assert se_many[name] < 0.7 * se_few[name], name


def _perspective_image(ab, rng, spacing_px=120.0):
    """Image of target points (a, b) of a tilted square grid (a homography) with 0.3 px jitter."""
    h = np.array([[spacing_px * np.cos(0.2), -spacing_px * np.sin(0.2) * 0.85, 1000.0],
                  [spacing_px * np.sin(0.2), spacing_px * np.cos(0.2) * 0.85, 1010.0],
                  [2e-3, 1e-2, 1.0]])
    projected = np.column_stack([ab, np.ones(len(ab))]) @ h.T
    return projected[:, :2] / projected[:, 2:] + rng.normal(0, 0.3, (len(ab), 2))


def _consistent_lattice(found_ab, true_ab):
    """found = M true + c with M one of the 8 signed permutations."""
    for m in (np.array(m) for m in ([[1, 0], [0, 1]], [[0, 1], [1, 0]])):
        for signs in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
            mm = m * np.array(signs)[:, None]
            offset = found_ab - true_ab @ mm.T
            if np.all(offset == offset[0]):
                return True
    return False


def test_grid_indexing_ignores_points_off_the_grid():
    rng = np.random.default_rng(2)
    a, b = np.meshgrid(np.arange(9) - 4, np.arange(9) - 4, indexing="ij")
    grid_ab = np.column_stack([a.ravel(), b.ravel()])
    grid_ab = np.delete(grid_ab, [5, 23, 40, 41, 66], axis=0)  # holes: undetected dots
    grid_xy = _perspective_image(grid_ab, rng)
    # clutter between grid points (half a step along a row, a column, a diagonal) and far away
    half = grid_ab[::6] + np.array([[0.5, 0.0], [0.0, 0.5], [0.5, 0.5]])[np.arange(len(grid_ab[::6])) % 3]
    far = _perspective_image(np.array([[-9.0, 0.0], [0.0, 11.0], [12.0, 12.0], [-10.0, -10.0]]), rng)
    points = np.concatenate([grid_xy, _perspective_image(half, rng), far])
    order = rng.permutation(len(points))
    found_ab, on_grid = index_dot_grid(points[order])
    is_grid = order < len(grid_xy)
    np.testing.assert_array_equal(on_grid, is_grid)
    assert _consistent_lattice(found_ab[on_grid], grid_ab[order[on_grid]])


def test_index_target_merges_lens_types_and_names_bad_images():
    preset = get_preset("macro_f2.4")
    rng = np.random.default_rng(4)
    rotation, translation = plan_target_poses(preset.volume_mm, 3, 25.0)[1]
    points, true_ab = simulate_target_points(preset.metric, rotation, translation, 5.927, (9, 9), rng, source="img7")
    target = index_target(points)
    # one dot index per dot, shared by its lens types; the lattice is the true one
    assert target.n_dots == len(np.unique(true_ab, axis=0))
    assert len(target) == len(points) and target.n_ignored == 0
    assert _consistent_lattice(target.grid_ab, true_ab)
    # a non-finite row and a merged estimate (lens type 255) are left out and counted
    extras = ((points.x_px, [1.0, 2.0]), (points.y_px, [np.nan, 3.0]), (points.virtual_depth, [4.0, 4.0]),
              (points.lens_type, [0, 255]))
    x, y, v, t = (np.append(a, extra) for a, extra in extras)
    with_invalid = TargetPoints(x, y, v, t, "img7")
    assert with_invalid.n_invalid == 2 and len(with_invalid) == len(points)
    assert index_target(with_invalid).n_ignored == 2
    with pytest.raises(TargetError, match="img7: no dots"):
        index_target(TargetPoints(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0, int), "img7"))
    few = points.subset(np.flatnonzero(np.isin(true_ab, [[0, 0], [1, 0], [0, 1]]).all(axis=1)))
    with pytest.raises(TargetError, match="img7: only"):
        index_target(few)


def test_robust_loss_resists_mislocated_dots():
    preset, targets = _targets("macro_f2.4", 8, seed=8)
    rng = np.random.default_rng(9)
    corrupted = []
    for target in targets:
        p = target.points
        v = p.virtual_depth.copy()
        bad = rng.random(v.size) < 0.03
        v[bad] *= rng.choice([0.85, 1.2], bad.sum())
        corrupted.append(replace(target, points=TargetPoints(p.x_px, p.y_px, v, p.lens_type, p.source)))
    truth, sensor = preset.metric, preset.calibration.sensor
    robust = calibrate_metric(corrupted, 5.927, 85.0, sensor, options=FitOptions(loss="soft_l1"))
    t_l, b = _relative_errors(robust, truth)
    assert abs(t_l) < 0.002 and np.all(np.abs(b) < 0.005), (t_l, b)


def test_fixed_parameters_and_coverage_warnings(tmp_path):
    preset, targets = _targets("macro_f2.4", 4, seed=6, max_tilt_deg=3.0)
    result = calibrate_metric(targets, 5.927, 85.0, preset.calibration.sensor,
                              options=FitOptions(fixed=("k2", "d2"), method="trf", loss="linear"))
    assert result.standard_errors["k2"] is None and result.model.k2 == 0.0 and result.model.d2 == 0.0
    assert result.standard_errors["k1"] > 0
    text = " ".join(result.warnings)
    assert "only 4 target image(s)" in text and "tilted" in text
    report = result.report()
    assert report["parameters"]["k2"]["standard_error"] is None
    assert len(report["targets"]) == 4 and report["targets"][0]["source"] == "pose0"
    plot_residual_histograms(result, tmp_path / "h.png")
    plot_detected_vs_model(result, tmp_path / "v.png")
    assert (tmp_path / "h.png").stat().st_size > 10_000 and (tmp_path / "v.png").stat().st_size > 10_000
    with pytest.raises(ValueError, match="unknown parameter"):
        FitOptions(fixed=("T_L",))
    with pytest.raises(ValueError, match="need at least 2"):
        calibrate_metric(targets[:1], 5.927, 85.0, preset.calibration.sensor)


def test_dot_target_config_uses_only_views_away_from_the_rim():
    config = dot_target_etc_config(11.05)
    assert config.best_estimate.value == "none" and config.centroid_radius_px == DOT_CENTROID_RADIUS_PX
    assert config.completion and config.completion_radius_px == pytest.approx(11.05 - DOT_RIM_MARGIN_PX)
    assert dot_target_etc_config(11.05, 2.0).completion_radius_px == pytest.approx(9.05)
    wide = dot_target_etc_config(11.05, centroid_radius_px=5.0, min_views=3)
    assert wide.centroid_radius_px == 5.0 and wide.completion_radius_px == pytest.approx(7.55)
    assert wide.min_views == 3

    with pytest.raises(ValueError, match=r"rim margin 11.05 px must be in \[0, 11.05\) px"):
        dot_target_etc_config(11.05, 11.05)


def test_dot_target_locator_measures_unbiased_virtual_depths():
    """Rendered f/2.4 targets at the far end of the volume, where lens type 0 sees the dots at v = 3-4 with
    only 2-4 views each, most of them cut by the micro-image rim: the located dots' v against the truth."""
    from scipy.spatial import cKDTree

    from plen_driver.synth.render import SyntheticCamera
    from plen_driver.synth.targets import Pose
    from plen_locate.calibration import Calibration
    from plen_locate.etc import EtcLocator

    preset = get_preset("macro_f2.4")
    camera = SyntheticCamera.from_preset("macro_f2.4")
    rng = np.random.default_rng(21)
    white = np.mean([camera.render_white(rng) for _ in range(4)], axis=0).astype(np.float32)
    microlens = preset.calibration.microlens
    locator = EtcLocator(Calibration(preset.calibration.sensor, microlens), white,
                         dot_target_etc_config(microlens.radius_px))
    errors = {t: [] for t in range(3)}
    for rotation, translation in plan_target_poses(preset.volume_mm, 8, 30.0, rng)[:3]:
        target = camera.render_dot_target(Pose(rotation, translation), 5.927, 5.927 / 20, rng, grid_shape=(13, 13))
        table = locator.locate(target.image)
        for t in range(3):
            rows = table[table["lens_type"] == t]
            distance, index = cKDTree(np.column_stack([target.truth.x_px[:, t], target.truth.y_px[:, t]])).query(
                np.column_stack([rows["x_px"], rows["y_px"]]))
            ok = distance < 1.0
            errors[t].append(rows["virtual_depth"][ok] / target.truth.virtual_depth[index[ok], t] - 1.0)
    for t in range(3):
        e = np.concatenate(errors[t])
        assert e.size >= 20, (t, e.size)
        # the ETC defaults give type 0 here +1.7..+3 % (cut views); B0 needs a few 0.1 % at v = 3
        assert abs(np.median(e)) < 0.002 and np.percentile(np.abs(e), 90) < 0.01, (t, np.median(e))


def test_a_wrongly_indexed_target_is_left_out_with_a_warning():
    preset, targets = _targets("macro_f2.4", 8, seed=8)
    # every dot of one image indexed at twice its grid position (every other dot missing, so the
    # indexer's grid step was two dots)
    wrong = replace(targets[3], grid_ab=targets[3].grid_ab * 2)
    result = calibrate_metric([*targets[:3], wrong, *targets[4:]], 5.927, 85.0, preset.calibration.sensor)
    assert [t.source for t in result.targets] == [t.source for k, t in enumerate(targets) if k != 3]
    assert any(w.startswith("pose3: left out, its dots lie") for w in result.warnings)
    t_l, b = _relative_errors(result, preset.metric)
    assert abs(t_l) < 0.002 and np.all(np.abs(b) < 0.005), (t_l, b)


def test_covariance_stays_finite_when_outliers_lie_beyond_the_cauchy_turning_point():
    # a parameter seen mostly by outliers: their psi' < 0 had made A's diagonal negative (NaN errors)
    rng = np.random.default_rng(0)
    jacobian = rng.normal(size=(120, 3))
    residual = rng.normal(scale=0.01, size=120)
    outlier = np.arange(120) % 7 == 0
    residual[outlier] += 0.05
    jacobian[~outlier, 2] *= 0.01
    covariance, sigma2 = _covariance(jacobian, residual, 117, "cauchy", np.full(3, 0.01))
    assert np.all(np.isfinite(covariance)) and np.all(np.diag(covariance) > 0) and sigma2 > 0
