"""Metric calibration on cameras of the family (#14.3): the bars hold where rectified noise pulled dots outwards, and
every dot estimate seeds all three lens types where one type is far from its focus."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from plen_driver.synth.family import draw_camera
from plen_driver.synth.targets import Pose, plan_target_poses
from plen_locate.metric_calibration.calibrate import calibrate_metric
from plen_locate.metric_calibration.dot_locator import DotTargetLocator
from plen_locate.metric_calibration.targets import TargetPoints, index_target

SPACING_MM = 5.927  # the macro_f2.4 dot target (thesis Table 6)


def test_family_camera_meets_the_metric_bars():
    # family seed 1 (2048x1536 mono8, vignetting 48/39/35 %, its frames' dark offset 101 e- below its white's) with
    # 3 % background: before the noise-scaled threshold of the dot locator its B_i came out +0.57..+0.67 %
    # (bench_metric_calibration F), noise-free frames +0.01..+0.08 %; with it -0.04..-0.12 % (8 poses)
    drawn = draw_camera(1).with_background(0.03)
    truth = drawn.calibration
    rng = np.random.default_rng(1001)
    white = np.mean(drawn.render_white(rng), axis=0).astype(np.float32)
    locator = DotTargetLocator(truth, white)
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


def test_a_type_far_from_its_focus_is_seeded_by_the_others():
    # family camera 4: lens type 0 is focused at v = 2.09, so the target's dots at v = 3-4 are defocused discs in its
    # (49 % vignetted) micro-images and its ETC triangles seldom form; the plain ETC locator found 1 of the 13 dots
    # below that a 1024x768 crop shows in two or more rim-free type-0 views (8 poses, full sensor: 6 of 50), and
    # B_0 rested on 9-15 dots; with every estimate seeding all types, 12 of 13
    drawn = draw_camera(4, size_px=(1024, 768)).with_background(0.03)
    truth = drawn.calibration
    rng = np.random.default_rng(1004)
    locator = DotTargetLocator(truth, drawn.render_white(rng)[0].astype(np.float32))
    pose = plan_target_poses(draw_camera(4).volume_mm, 8, 30.0, np.random.default_rng(1004))[0]
    target = drawn.render_dot_target(Pose(*pose), SPACING_MM, SPACING_MM / 20, rng, grid_shape=(13, 13))
    table = locator.locate(target.image)
    micro = target.truth.micro_images
    offset = np.hypot(*(np.column_stack([micro.x_px, micro.y_px]) - micro.lens_centre_px).T)
    usable = micro.inside & ~micro.cut & (offset <= locator.config.completion_radius_px) & (micro.lens_type == 0)
    dots, views = np.unique(micro.particle_index[usable], return_counts=True)
    seen = dots[(views >= 2) & (target.truth.virtual_depth[dots, 0] < 4.0)]
    assert seen.size >= 10
    rows = table[table["lens_type"] == 0]
    distance, nearest = cKDTree(np.column_stack([target.truth.x_px[seen, 0], target.truth.y_px[seen, 0]])).query(
        np.column_stack([rows["x_px"], rows["y_px"]]))
    matched = distance < 1.0
    assert np.unique(nearest[matched]).size >= 0.75 * seen.size
    v_error = rows["virtual_depth"][matched] / target.truth.virtual_depth[seen[nearest[matched]], 0] - 1.0
    assert np.median(np.abs(v_error)) < 0.003
    # each type-0 view's centroid against its true image point, along the lens centre -> point direction: the
    # re-centred centroids (metric_calibration.dot_centroid) 0.022 px RMS, +0.005 px mean over 36 rim-free views;
    # the frame pass's 3.5 px window (DotTargetLocator(recentre=False)) 0.075 px RMS: it cuts the 2.8-3.4 px discs
    images = locator.last_images
    true_xy = np.column_stack([micro.x_px, micro.y_px])
    distance, view = cKDTree(true_xy).query(images.xy_px, distance_upper_bound=1.5)
    same = np.isfinite(distance)
    same[same] = np.hypot(*(locator.graph.centres_px[images.lens[same]] - micro.lens_centre_px[view[same]]).T) < 1.0
    view = view[same]
    outward = true_xy[view] - micro.lens_centre_px[view]
    radius = np.hypot(*outward.T)
    radial = np.sum((images.xy_px[same] - true_xy[view]) * outward / np.maximum(radius, 1e-9)[:, None], axis=1)
    clean = (micro.lens_type[view] == 0) & ~micro.cut[view] & (radius <= locator.config.completion_radius_px)
    assert clean.sum() >= 20
    assert np.sqrt(np.mean(radial[clean] ** 2)) < 0.035 and abs(np.mean(radial[clean])) < 0.012
