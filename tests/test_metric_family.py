"""Metric calibration on a camera of the family (#14.3): the bars hold where rectified noise pulled dots outwards."""
from __future__ import annotations

import numpy as np

from plen_driver.synth.family import draw_camera
from plen_driver.synth.targets import Pose, plan_target_poses
from plen_locate.calibration import Calibration
from plen_locate.etc import EtcLocator
from plen_locate.metric_calibration.calibrate import calibrate_metric
from plen_locate.metric_calibration.targets import TargetPoints, dot_target_etc_config, index_target

SPACING_MM = 5.927  # the macro_f2.4 dot target (thesis Table 6)


def test_family_camera_meets_the_metric_bars():
    # family seed 1 (2048x1536 mono8, vignetting 48/39/35 %, its frames' dark offset 101 e- below its white's) with
    # 3 % background: before the noise-scaled threshold of the dot locator its B_i came out +0.57..+0.67 %
    # (bench_metric_calibration F), noise-free frames +0.01..+0.08 %; with it -0.04..-0.12 % (8 poses)
    drawn = draw_camera(1).with_background(0.03)
    truth = drawn.calibration
    rng = np.random.default_rng(1001)
    white = np.mean(drawn.render_white(rng), axis=0).astype(np.float32)
    locator = EtcLocator(Calibration(truth.sensor, truth.microlens), white,
                         dot_target_etc_config(truth.microlens.radius_px))
    targets = []
    for k, (rotation, translation) in enumerate(plan_target_poses(drawn.volume_mm, 8, 30.0, rng)):
        target = drawn.render_dot_target(Pose(rotation, translation), SPACING_MM, SPACING_MM / 20, rng,
                                         grid_shape=(13, 13))
        targets.append(index_target(TargetPoints.from_particle_table(locator.locate(target.image), f"pose{k}")))
        # the background found: 3 % of the white level less the 101 e- darker frames (1.8 %)
        assert 0.012 < locator.last_background_fraction < 0.024
    result = calibrate_metric(targets, SPACING_MM, truth.metric.focal_length_mm, truth.sensor)
    t_l = 100.0 * (result.model.focus_distance_mm / truth.metric.focus_distance_mm - 1.0)
    b = 100.0 * (np.asarray(result.model.mla_sensor_distance_mm) / truth.metric.mla_sensor_distance_mm - 1.0)
    assert abs(t_l) < 0.2
    # the bar is 0.5 %; 0.35 % fails where the outward pull returns (+0.57 % and more) and leaves 0.2 % for the
    # scatter of 8 poses
    assert np.max(np.abs(b)) < 0.35, b
    # end to end over the volume: points imaged by the true model, mapped back by the fitted one
    (x_lo, x_hi), (y_lo, y_hi), (z_lo, z_hi) = drawn.volume_mm
    grid = np.stack(np.meshgrid(np.linspace(0.85 * x_lo, 0.85 * x_hi, 9), np.linspace(0.85 * y_lo, 0.85 * y_hi, 9),
                                np.linspace(z_lo, z_hi - 0.2 * (z_hi - z_lo), 9)), -1).reshape(-1, 3)
    for lens_type in range(3):
        image = truth.metric.object_to_image(*grid.T, lens_type)
        xyz = np.column_stack(result.model.image_to_object(*image, lens_type))
        assert np.percentile(np.abs(xyz[:, 2] - grid[:, 2]), 95) <= 0.3
        assert np.percentile(np.hypot(*(xyz[:, :2] - grid[:, :2]).T), 95) <= 0.02
