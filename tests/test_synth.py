"""The synthetic R5 camera against exact ground truth: projection, apertures, blur, noise, whites, targets."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from plen_driver.synth.render import OpticsParams, SensorParams, SyntheticCamera
from plen_driver.synth.rxlive import RefocusParams, refocus_outputs, sensor_to_output_px
from plen_driver.synth.targets import Pose
from plen_driver.synth.truth import Particles
from plen_locate.camera import N_LENS_TYPES, project_to_lenses, visible
from plen_locate.presets import get_preset


@pytest.fixture(scope="module")
def camera() -> SyntheticCamera:
    return SyntheticCamera.from_preset("macro_f2.4")


def object_point_at(camera: SyntheticCamera, x_px: float, y_px: float, v: float, lens_type: int) -> np.ndarray:
    x, y, z = camera.metric.image_to_object(x_px, y_px, v, lens_type)
    return np.array([float(x), float(y), float(z)])


def lens_pixels(camera: SyntheticCamera, centre: np.ndarray):
    """Pixel coordinates and flat indices of the pixels within 0.5 px of a micro-image disc."""
    half = int(np.ceil(camera.radius_px)) + 1
    base = np.rint(centre).astype(int)
    ys, xs = np.mgrid[base[1] - half:base[1] + half + 1, base[0] - half:base[0] + half + 1]
    inside = np.hypot(xs - centre[0], ys - centre[1]) < camera.radius_px + 0.5
    return xs[inside], ys[inside]


def measured_centroid(image: np.ndarray, camera: SyntheticCamera, centre: np.ndarray, white=None):
    xs, ys = lens_pixels(camera, centre)
    values = image[ys, xs].astype(np.float64)
    if white is not None:
        w = white[ys, xs]
        values = np.where(w > 0.05, values / np.maximum(w, 1e-9), 0.0)
    total = values.sum()
    return np.array([(values * xs).sum() / total, (values * ys).sum() / total]), total


def peak_centroid(image, white, camera, centre, window_px: float) -> np.ndarray:
    """Flat-fielded centroid in a disc window around the brightest pixel of a micro-image (thesis 3.1)."""
    xs, ys = lens_pixels(camera, centre)
    flat = np.where(white[ys, xs] > 0.05, image[ys, xs] / np.maximum(white[ys, xs], 1e-9), 0.0)
    peak = np.argmax(flat)
    near = np.hypot(xs - xs[peak], ys - ys[peak]) <= window_px
    w = np.maximum(flat[near], 0.0)
    return np.array([(w * xs[near]).sum() / w.sum(), (w * ys[near]).sum() / w.sum()])


@pytest.mark.parametrize("diameter_mm, tolerance_px", [(0.3, 0.02), (0.01, 0.1)])
def test_isolated_in_focus_particle_centroids_lie_at_projections(camera, diameter_mm, tolerance_px):
    """Flat-fielded centroids of uncut micro-images sit on x = c + (p - c) / v, raw and noisy.

    A point-like particle (0.01 mm, spot sigma ~0.43 px) shows the pixel-locking bias of any
    sampled small spot (< 0.1 px); a 0.3 mm dot (spot radius ~1.2 px) is centred to 0.02 px.
    """
    t = 2
    v = camera.best_virtual_depth[t]
    rng = np.random.default_rng(3)
    white = camera.white_transmission()
    checked = 0
    for x_px, y_px in ((1003.3, 1011.7), (1010.25, 1000.1), (1500.6, 611.45)):
        xyz = object_point_at(camera, x_px, y_px, v, t)
        particles = Particles([7], [xyz], diameter_mm)
        points = camera.image_points(particles)
        signal, micro = camera.signal_e(points, particles.ids)
        sharp = micro.select(micro.inside & ~micro.cut & (micro.lens_type == t))
        assert len(sharp) >= 3
        noisy = camera.expose(signal + camera.background_e(), rng) - camera.sensor.dark_offset_e
        noisy -= camera.background_e()
        p = np.array([points.x_px[0, t], points.y_px[0, t]])
        for row in range(len(sharp)):
            centre = sharp.lens_centre_px[row]
            expected = np.array([sharp.x_px[row], sharp.y_px[row]])
            np.testing.assert_allclose(expected, centre + (p - centre) / v, atol=1e-9)
            found, _ = measured_centroid(signal, camera, centre, white)
            assert np.linalg.norm(found - expected) < tolerance_px
            # the truth's rendered centroid is that of the (vignetted) raw spot
            raw, _ = measured_centroid(signal, camera, centre)
            np.testing.assert_allclose(raw, sharp.centroid_px[row], atol=1e-6)
            window_px = sharp.spot_radius_px[row] + 3 * camera.spot_sigma_px
            found_noisy = peak_centroid(noisy, white, camera, centre, window_px)
            assert np.linalg.norm(found_noisy - expected) < 2 * tolerance_px + 0.1
            checked += 1
    assert checked >= 9


def test_lenses_that_see_a_point_are_those_of_the_projection(camera):
    """Truth 'inside' micro-images = lenses whose projection falls within radius_px (camera model)."""
    rng = np.random.default_rng(11)
    xyz = np.column_stack([rng.uniform(-20, 20, 20), rng.uniform(-20, 20, 20), rng.uniform(470, 520, 20)])
    particles = Particles(np.arange(20) + 100, xyz, 0.1)
    points = camera.image_points(particles)
    _, micro = camera.signal_e(points, particles.ids)
    table = camera.microlens.lenses(camera.width_px, camera.height_px, margin_px=-(camera.radius_px + 1))
    for n in range(20):
        for t in range(N_LENS_TYPES):
            centres = table.centres_px[table.types == t]
            ij = table.ij[table.types == t]
            x = project_to_lenses([points.x_px[n, t], points.y_px[n, t]], points.virtual_depth[n, t], centres)
            seen = visible(x, centres, camera.radius_px)
            expected = {tuple(k) for k in ij[seen]}
            rows = (micro.particle_index == n) & (micro.lens_type == t) & micro.inside
            assert {tuple(k) for k in micro.lens_ij[rows]} == expected


def test_projection_outside_a_lens_leaves_it_dark_and_border_cuts_are_flagged():
    """No light where the projection misses the lens; cut images are flagged and pulled towards the centre."""
    camera = SyntheticCamera.from_preset("macro_f2.4", OpticsParams(lens_vignetting=(0, 0, 0), main_lens_cos4=False))
    t = 2
    v = 8.0
    xyz = object_point_at(camera, 1050.0, 990.0, v, t)
    particles = Particles([1], [xyz], 0.15)
    points = camera.image_points(particles)
    signal, micro = camera.signal_e(points, particles.ids)
    p = np.array([points.x_px[0, t], points.y_px[0, t]])
    table = camera.microlens.lenses(camera.width_px, camera.height_px, margin_px=camera.radius_px + 2)
    mine = table.types == t
    centres = table.centres_px[mine]
    x = project_to_lenses(p, v, centres)
    distance = np.linalg.norm(x - centres, axis=1)
    rho = np.hypot(points.radius_px[0, t] / v, 0.5 * camera.pitch_px * abs(1 / v - 1 / camera.best_virtual_depth[t]))
    extent = rho + 4.0 * camera.spot_sigma_px
    far_outside = (distance > camera.radius_px + extent) & (distance < camera.radius_px + 30)
    assert far_outside.sum() >= 3
    for centre in centres[far_outside]:
        xs, ys = lens_pixels(camera, centre)
        assert signal[ys, xs].sum() == 0.0
    rows = micro.lens_type == t
    assert set(map(tuple, micro.lens_ij[rows])) >= set(map(tuple, table.ij[mine][distance <= camera.radius_px]))
    cut = micro.select(rows & micro.cut & micro.inside & (micro.visible_fraction < 0.9))
    whole = micro.select(rows & ~micro.cut & micro.inside)
    assert len(cut) >= 2 and len(whole) >= 2
    for sel, is_cut in ((cut, True), (whole, False)):
        for row in range(len(sel)):
            centre = sel.lens_centre_px[row]
            _, total = measured_centroid(signal, camera, centre)
            # light arriving in the lens relative to the unclipped spot's flux (no vignetting here)
            unclipped = sel.flux_e[row] / sel.visible_fraction[row]
            assert total / unclipped == pytest.approx(sel.visible_fraction[row], rel=1e-6)
            found, _ = measured_centroid(signal, camera, centre)
            true_r = np.hypot(sel.x_px[row] - centre[0], sel.y_px[row] - centre[1])
            if is_cut:
                assert np.linalg.norm(found - centre) < true_r - 0.1  # the thesis's edge bias (3.3.2)
            else:
                assert np.linalg.norm(found - [sel.x_px[row], sel.y_px[row]]) < 0.05


def spot_rms_radius(camera, lens_type: int, v: float) -> float:
    """RMS radius of a point's image in a central lens of this type, the point projecting onto its centre."""
    near = np.flatnonzero(camera.lens_types == lens_type)
    centre = camera.lens_centres_px[near[np.argmin(np.linalg.norm(camera.lens_centres_px[near] - 1024, axis=1))]]
    xyz = object_point_at(camera, centre[0], centre[1], v, lens_type)
    signal, _ = camera.signal_e(camera.image_points(Particles([0], [xyz], 1e-4)))
    xs, ys = lens_pixels(camera, centre)
    w = signal[ys, xs] / np.maximum(camera.white_transmission()[ys, xs], 1e-9)
    cx, cy = (w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()
    return float(np.sqrt((w * ((xs - cx) ** 2 + (ys - cy) ** 2)).sum() / w.sum()))


@pytest.mark.parametrize("lens_type", [0, 1, 2])
def test_defocus_blur_is_smallest_at_the_type_best_depth(camera, lens_type):
    best = camera.best_virtual_depth[lens_type]
    offsets = np.array([-0.05, -0.025, 0.0, 0.025, 0.05])  # in 1/v
    sizes = np.array([spot_rms_radius(camera, lens_type, 1.0 / (1.0 / best + d)) for d in offsets])
    centre = 2
    assert int(np.argmin(sizes)) == centre
    # blur grows monotonically with |1/v - 1/v_best| on both sides
    assert np.all(np.diff(sizes[centre:]) > 0.01)
    assert np.all(np.diff(sizes[:centre + 1][::-1]) > 0.01)
    # the other types are blurrier at this type's best depth
    others = [spot_rms_radius(camera, t, best) for t in range(N_LENS_TYPES) if t != lens_type]
    assert min(others) > sizes[centre] + 0.01


def test_noise_statistics_match_the_sensor_parameters(camera):
    sensor = camera.sensor
    rng = np.random.default_rng(5)
    dark = camera.expose(np.zeros(camera.shape), rng)
    assert dark.mean() == pytest.approx(sensor.dark_offset_e, abs=0.05)
    assert dark.std() == pytest.approx(sensor.read_noise_e, rel=0.005)
    level = 2000.0
    lit = camera.expose(np.full(camera.shape, level), rng)
    assert lit.mean() == pytest.approx(level + sensor.dark_offset_e, abs=0.2)
    assert lit.var() == pytest.approx(level + sensor.read_noise_e**2, rel=0.01)  # Poisson + read
    gain = sensor.gain_dn_per_e(16)
    dn = camera.digitize(lit, 16)
    assert dn.dtype == np.uint16
    assert dn.mean() == pytest.approx(gain * (level + sensor.dark_offset_e), rel=1e-3)
    assert dn.std() == pytest.approx(gain * np.sqrt(level + sensor.read_noise_e**2), rel=0.01)
    saturated = camera.digitize(camera.expose(np.full((64, 64), 50 * sensor.full_well_e), rng), 8)
    assert saturated.min() >= 253 and np.mean(saturated == 255) > 0.3
    quiet = SyntheticCamera(camera.microlens, camera.metric, camera.optics, SensorParams(shot_noise=False))
    flat = quiet.expose(np.full((256, 256), level), rng)
    assert flat.var() == pytest.approx(sensor.read_noise_e**2, rel=0.03)


def test_white_image_has_lens_centres_where_the_lattice_says(camera):
    white = camera.render_white(np.random.default_rng(2), level=0.7, bit_depth=16)
    assert white.dtype == np.uint16 and white.shape == (2048, 2048)
    dark_level = camera.sensor.dark_offset_e * camera.sensor.gain_dn_per_e(16)
    bright = white > dark_level + 0.5 * (np.percentile(white, 99) - dark_level)
    count, labels, stats, centroids = cv2.connectedComponentsWithStats(bright.astype(np.uint8), connectivity=4)
    table = camera.microlens.lenses(2048, 2048, margin_px=camera.radius_px + 2)
    ij, centres = camera.microlens.nearest_lens(centroids[1:])
    interior = np.isin(ij[:, 0] * 100000 + ij[:, 1], table.ij[:, 0] * 100000 + table.ij[:, 1])
    area = stats[1:, cv2.CC_STAT_AREA]
    assert interior.sum() > 0.95 * len(table)
    assert np.all(np.abs(area[interior] - np.pi * camera.radius_px**2) < 0.15 * np.pi * camera.radius_px**2)
    # intensity-weighted centres of the discs
    residuals = []
    signal = white.astype(np.float64) - dark_level
    for label in np.flatnonzero(interior)[::7] + 1:
        x0, y0 = (int(c) - 14 for c in centroids[label])
        ys, xs = np.nonzero(labels[y0:y0 + 29, x0:x0 + 29] == label)
        xs, ys = xs + x0, ys + y0
        w = signal[ys, xs]
        found = np.array([(w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()])
        residuals.append(np.linalg.norm(found - centres[label - 1]))
    assert np.median(residuals) < 0.03 and np.max(residuals) < 0.1
    # gaps between the discs stay at the dark level
    gap = camera.white_transmission() == 0.0
    assert abs(white[gap].mean() - dark_level) < 3 * camera.sensor.read_noise_e * camera.sensor.gain_dn_per_e(16)


def test_light_is_shared_between_the_lenses_that_see_a_particle():
    """Without vignetting the micro-images of a particle hold its flux (each lens its footprint share)."""
    plain = SyntheticCamera.from_preset("macro_f2.4", OpticsParams(lens_vignetting=(0, 0, 0), main_lens_cos4=False))
    for v in (5.0, 8.0):
        xyz = object_point_at(plain, 1000.0, 1030.0, v, 1)
        signal, micro = plain.signal_e(plain.image_points(Particles([0], [xyz], 0.1)))
        assert signal.sum() / plain.optics.particle_flux_e == pytest.approx(1.0, rel=0.08)
        assert signal.sum() == pytest.approx(micro.flux_e.sum(), rel=1e-6)
        # every lens of a type gets the same share; the sliver images outside get the rest of theirs
        whole = micro.select(~micro.cut)
        expected = plain.optics.particle_flux_e * plain.cell_area_px2 / np.pi
        for t in range(N_LENS_TYPES):
            rows = whole.lens_type == t
            v_t = plain.image_points(Particles([0], [xyz], 0.1)).virtual_depth[0, t]
            np.testing.assert_allclose(whole.flux_e[rows] / whole.visible_fraction[rows],
                                       expected / (v_t * plain.radius_px) ** 2, rtol=1e-9)


def test_dot_target_truth_round_trips_through_the_model(camera):
    preset = get_preset("macro_f2.4")
    z_far = preset.volume_mm[2][1]
    pose = Pose.from_euler_deg(18.0, -12.0, 5.0, [1.5, -2.0, z_far - 20.0])
    spacing = 5.927
    target = camera.render_dot_target(pose, spacing, spacing / 20.0, np.random.default_rng(4), grid_shape=(9, 9))
    truth = target.truth
    np.testing.assert_allclose(truth.xyz_mm, pose.apply(target.target_mm), atol=1e-12)
    assert np.allclose(np.diff(np.unique(target.target_mm[:, 0])), spacing)
    for t in range(N_LENS_TYPES):
        back = camera.metric.image_to_object(truth.x_px[:, t], truth.y_px[:, t], truth.virtual_depth[:, t], t)
        np.testing.assert_allclose(np.column_stack(back), truth.xyz_mm, atol=1e-6)
    # tilted target: dots nearer the camera have larger v and more micro-images
    order = np.argsort(truth.xyz_mm[:, 2])
    assert truth.virtual_depth[order[0], 1] > truth.virtual_depth[order[-1], 1]
    assert truth.n_views[order[0]].sum() > truth.n_views[order[-1]].sum()
    # the image is bright at the rendered centroid of every whole, sharp micro-image
    micro = truth.micro_images
    sharp = micro.select(micro.inside & ~micro.cut & (micro.defocus_radius_px < 1.0))
    assert len(sharp) > 100
    pixels = target.image[np.rint(sharp.centroid_px[:, 1]).astype(int), np.rint(sharp.centroid_px[:, 0]).astype(int)]
    background = np.median(target.image)
    assert np.mean(pixels > background + 10) > 0.95


def test_rendering_is_deterministic_and_rejects_bad_input(camera):
    particles = Particles([0, 1], [[1.0, 2.0, 500.0], [-3.0, 0.5, 480.0]], 0.3)
    a = camera.render(particles, np.random.default_rng(9), bit_depth=8)
    b = camera.render(particles, np.random.default_rng(9), bit_depth=8)
    c = camera.render(particles, np.random.default_rng(10), bit_depth=8)
    assert a.image.dtype == np.uint8 and np.array_equal(a.image, b.image) and not np.array_equal(a.image, c.image)
    assert camera.render(particles, np.random.default_rng(9), bit_depth=16).image.dtype == np.uint16
    with pytest.raises(ValueError, match="bit_depth"):
        camera.render(particles, np.random.default_rng(9), bit_depth=12)
    with pytest.raises(ValueError, match="finite"):
        Particles([0], [[np.nan, 0.0, 500.0]], 0.3)
    with pytest.raises(ValueError, match="diameter"):
        Particles([0], [[0.0, 0.0, 500.0]], -1.0)
    # a particle behind the main lens focus has no image and no micro-images
    behind = camera.render(Particles([5], [[0.0, 0.0, 50.0]], 0.3), np.random.default_rng(1))
    assert len(behind.truth.micro_images) == 0 and behind.truth.n_views.sum() == 0


def test_particle_image_size_follows_the_diameter():
    """The vortex's 0.5-0.6 mm particles: image radius linear in diameter, in the raw micro-images too."""
    cam = SyntheticCamera.from_preset("vortex")
    preset = get_preset("vortex")
    z = float(np.mean(preset.volume_mm[2]))
    points = cam.image_points(Particles([0, 1, 2], [[0.0, 0.0, z]] * 3, [0.5, 0.6, 0.0]))
    assert points.radius_px[1, 1] / points.radius_px[0, 1] == pytest.approx(1.2, rel=1e-6)
    assert points.radius_px[2, 1] == 0.0
    # a lens whose centre the particle projects onto, same type for both diameters
    t = 1
    near = np.flatnonzero(cam.lens_types == t)
    centre = cam.lens_centres_px[near[np.argmin(np.linalg.norm(cam.lens_centres_px[near] - 1024, axis=1))]]
    xyz = object_point_at(cam, centre[0], centre[1], 3.0, t)
    radii = []
    for diameter in (0.5, 0.6, 1.2):
        signal, _ = cam.signal_e(cam.image_points(Particles([0], [xyz], diameter)))
        xs, ys = lens_pixels(cam, centre)
        w = signal[ys, xs] / np.maximum(cam.white_transmission()[ys, xs], 1e-9)
        radii.append(np.sqrt((w * ((xs - centre[0]) ** 2 + (ys - centre[1]) ** 2)).sum() / w.sum()))
    assert radii[0] < radii[1] < radii[2] and radii[2] > 1.5 * radii[0]


def test_refocus_outputs_have_depth_only_near_seen_particles_with_geometric_errors():
    cam = SyntheticCamera.from_preset("vortex")
    preset = get_preset("vortex")
    rng = np.random.default_rng(21)
    n = 400
    volume = np.array(preset.volume_mm)
    xyz = volume[:, 0] + (volume[:, 1] - volume[:, 0]) * rng.random((n, 3))
    particles = Particles(np.arange(n), xyz, 0.55)
    _, truth = cam.render(particles, rng)
    params = RefocusParams(ghost_probability=0.0, outlier_fraction=0.0)
    frame = refocus_outputs(cam, truth, np.random.default_rng(1), params)
    rt = frame.truth
    assert frame.depth_maps.shape == (3, 2048, 2048) and frame.depth_maps.dtype == np.float32
    assert frame.total_focus.shape == (2048, 2048)
    # depth exists exactly where enough sharp micro-images are
    np.testing.assert_array_equal(rt.has_depth, rt.sharp_views >= params.min_views)
    assert 0 < rt.has_depth.sum() < rt.has_depth.size
    # fewer sharp views at lower v: the far particles lack depths more often
    with_depth = rt.virtual_depth[rt.has_depth[:, 1], 1]
    without = rt.virtual_depth[~rt.has_depth[:, 1], 1]
    assert np.median(without) < np.median(with_depth)
    # errors are consistent with the stated sigma (z-scores ~ N(0, 1))
    z = ((rt.assigned_depth - rt.virtual_depth) / rt.depth_sigma)[rt.has_depth]
    assert abs(np.std(z) - 1.0) < 0.1 and abs(np.mean(z)) < 0.15
    # map values at isolated particles are their assigned depth (+ pixel noise); 0 far from all particles
    xs, ys = sensor_to_output_px(rt.x_px, 1.0), sensor_to_output_px(rt.y_px, 1.0)
    for t in range(3):
        rows = np.flatnonzero(rt.has_depth[:, t])
        values = frame.depth_maps[t, np.rint(ys[rows]).astype(int), np.rint(xs[rows]).astype(int)]
        close = np.abs(values - rt.assigned_depth[rows, t]) < 4 * params.pixel_noise_ratio * rt.depth_sigma[rows, t]
        assert np.mean(close) > 0.9  # the rest are covered by a nearer (higher v) neighbour's patch
        # particles without any depth, farther than a patch from every particle with depth: no depth there
        depth_xy = np.column_stack([rt.x_px, rt.y_px])[np.any(rt.has_depth, axis=1)]
        rows = np.flatnonzero(~np.any(rt.has_depth, axis=1))
        gaps = np.min(np.linalg.norm(np.column_stack([rt.x_px, rt.y_px])[rows, None] - depth_xy[None], axis=2), axis=1)
        rows = rows[gaps > 15.0]
        assert rows.size > 5
        assert np.all(frame.depth_maps[t, np.rint(ys[rows]).astype(int), np.rint(xs[rows]).astype(int)] == 0)
    empty = np.all(frame.depth_maps == 0, axis=0)
    assert empty.mean() > 0.8 and np.all(frame.total_focus[empty] == 0)


def test_refocus_ghost_depth_between_neighbours_follows_the_wrong_disparity():
    cam = SyntheticCamera.from_preset("vortex")
    t = 1
    v = 3.2
    a = object_point_at(cam, 1000.0, 1000.0, v, t)
    b = object_point_at(cam, 1012.0, 1000.0, v, t)
    _, truth = cam.render(Particles([0, 1], [a, b], 0.55), np.random.default_rng(0))
    params = RefocusParams(ghost_probability=1.0, ghost_radius_px=1000.0, disparity_sigma_px=0.0,
                           outlier_fraction=0.0)
    frame = refocus_outputs(cam, truth, np.random.default_rng(2), params)
    ghosts = frame.truth.ghosts
    assert len(ghosts) >= 1
    g = np.flatnonzero(ghosts.lens_type == t)
    assert g.size == 1
    assert (ghosts.x_px[g[0]], ghosts.y_px[g[0]]) == pytest.approx((1006.0, 1000.0), abs=1e-6)
    # equal depths: 1/v_g = (1/v) (1 -/+ (p_b - p_a) . b / |b|^2) for the chosen same-type baseline b
    vectors = cam.microlens.same_type_vectors()
    vectors = np.vstack([vectors, vectors[0] - vectors[1]])
    b = vectors[np.argmax(np.abs(vectors @ [12.0, 0.0]))]
    expected = {v / (1 - s * 12.0 * b[0] / (b @ b)) for s in (-1, 1)}
    assert min(abs(ghosts.virtual_depth[g[0]] - e) for e in expected) < 1e-6
    row = int(round(sensor_to_output_px(1000.0, 1.0)))
    col = int(round(sensor_to_output_px(1006.0, 1.0)))
    assert frame.depth_maps[t, row, col] == pytest.approx(ghosts.virtual_depth[g[0]], rel=1e-5)
