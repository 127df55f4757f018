"""The camera family (#14.1): seeded draws within their ranges, point-spread models, calibrate_mla over it."""
from __future__ import annotations

import numpy as np
import pytest

from plen_driver.synth.family import FAMILY_RANGES, SENSOR_SIZES_PX, draw_camera
from plen_driver.synth.psf import PSF_MODELS, VIGNETTING_PROFILES, spot_extent_px, stamp_profile
from plen_driver.synth.truth import Particles
from plen_locate.mla_calibration import calibrate_mla
from plen_locate.presets import get_preset

SMALL = (320, 256)


def _within(value, name: str) -> bool:
    low, high = FAMILY_RANGES[name]
    return bool(np.all((np.asarray(value) >= low) & (np.asarray(value) <= high)))


def _pitch(lattice) -> float:
    """Mean nearest-neighbour distance (px): the same for either colouring's basis."""
    return float(np.mean([np.hypot(*v) for v in (lattice.a1_px, lattice.a2_px, lattice.a1_px - lattice.a2_px)]))


def test_same_seed_same_camera_and_whites_and_an_override_shifts_no_other_draw():
    first, second = draw_camera(11, size_px=SMALL), draw_camera(11, size_px=SMALL)
    assert first.parameters == second.parameters and first.describe() == second.describe()
    assert first.microlens == second.microlens and first.metric == second.metric
    for a, b in zip(first.render_white(np.random.default_rng(5)), second.render_white(np.random.default_rng(5))):
        np.testing.assert_array_equal(a, b)
    other = draw_camera(12, size_px=SMALL)
    assert other.parameters != first.parameters and other.microlens != first.microlens
    ring = draw_camera(11, size_px=SMALL, psf="ring", bit_depth=16)
    assert ring.psf == "ring" and ring.bit_depth == 16 and ring.camera.optics.psf == "ring"
    changed = {k for k in first.parameters if ring.parameters[k] != first.parameters[k]}
    assert changed <= {"psf", "bit_depth"}
    with pytest.raises(ValueError, match="unknown camera parameter.*colour.*known: size_px"):
        draw_camera(1, colour=True)


def test_every_drawn_parameter_stays_in_its_range_over_many_seeds():
    preset = get_preset("macro_f2.4")
    true = preset.microlens
    pitch0, angle0 = _pitch(true), np.degrees(np.arctan2(true.a1_px[1], true.a1_px[0]))
    seen = {"size": set(), "psf": set(), "profile": set(), "bits": set(), "arrangement": set(), "cos4": set()}
    for seed in range(300):
        cam = draw_camera(seed)
        p, lattice, metric, sensor = cam.parameters, cam.microlens, cam.metric, cam.sensor
        width, height = cam.size_px
        # the lattice as the calibration states it, not as drawn: pitch, rotation (mod 60 degrees), origin
        assert _within(_pitch(lattice) / pitch0, "pitch_scale")
        # the preset's lattice (thesis vectors to 0.01 px) is hexagonal to 1e-4
        assert np.isclose(np.hypot(*lattice.a2_px), np.hypot(*lattice.a1_px), rtol=1e-4)
        assert np.isclose(lattice.radius_px / _pitch(lattice), true.radius_px / pitch0)
        turn = (np.degrees(np.arctan2(lattice.a1_px[1], lattice.a1_px[0])) - angle0 + 30.0) % 60.0 - 30.0
        assert abs(turn) <= 0.5 + 0.01 and abs(turn - p["rotation_deg"]) < 0.01  # mirrored: a1 - a2, not quite 60
        offset = np.linalg.solve(np.column_stack(lattice.same_type_vectors()),
                                 lattice.origin_px - [(width - 1) / 2.0, (height - 1) / 2.0])
        assert np.all((offset >= 0.0) & (offset <= 1.0))  # uniform over one same-type cell: anywhere
        assert _within(metric.focus_distance_mm / preset.metric.focus_distance_mm, "focus_distance_scale")
        assert _within(metric.mla_sensor_distance_mm / preset.metric.mla_sensor_distance_mm,
                       "mla_sensor_distance_scale")
        assert (metric.sensor_width_px, metric.sensor_height_px) == (width, height)
        falloff = np.asarray(cam.optics.lens_vignetting)
        assert _within(falloff, "rim_falloff") and np.all(np.diff(falloff) <= 0)  # type 0 vignettes most
        focus = np.asarray(cam.optics.best_virtual_depth)
        assert np.all(np.diff(focus) > 0) and np.all(focus > 1.0)
        assert np.all(np.abs(focus / np.asarray(preset.best_focus_virtual_depth) - 1.0) <= 0.3)
        assert _within(cam.background_fraction, "background_fraction")
        assert np.isclose(cam.optics.ambient_e, cam.background_fraction * cam.white_level * sensor.full_well_e)
        assert _within([sensor.dark_offset_e, cam.white_dark_offset_e], "dark_offset_e")
        assert sensor.dark_offset_e != cam.white_dark_offset_e
        assert _within(sensor.full_well_e, "full_well_e") and _within(sensor.read_noise_e, "read_noise_e")
        # the gain leaves the top DN above full well plus either dark offset: no white or frame clips early
        assert sensor.full_scale_e >= sensor.full_well_e + max(sensor.dark_offset_e, cam.white_dark_offset_e)
        assert _within(cam.white_level, "white_level") and _within(cam.n_whites, "n_whites")
        assert cam.volume_mm[2][1] > cam.volume_mm[2][0]
        seen["size"].add((width, height))
        seen["psf"].add(cam.psf)
        seen["profile"].update(cam.optics.lens_vignetting_profile)
        seen["bits"].add(cam.bit_depth)
        seen["arrangement"].add(cam.arrangement())
        seen["cos4"].add(cam.optics.main_lens_cos4)
    assert seen["size"] == set(SENSOR_SIZES_PX) and seen["psf"] == set(PSF_MODELS)
    assert seen["profile"] == set(VIGNETTING_PROFILES) and seen["bits"] == {8, 16} and seen["cos4"] == {True, False}
    assert seen["arrangement"] == {"0", "1", "2", "0m", "1m", "2m"}  # all six type arrangements


def test_the_white_and_the_frames_have_their_own_dark_offset_and_the_frames_their_background():
    cam = draw_camera(4, size_px=SMALL, bit_depth=16, dark_offset_e=900.0, white_dark_offset_e=200.0,
                      background_fraction=0.05)
    gain = cam.sensor.gain_dn_per_e(16)
    gaps = cam.camera.aperture.reshape(cam.camera.shape) == 0
    white = cam.render_white(np.random.default_rng(1), n=1)[0]
    frame = cam.render(Particles(np.zeros(0, int), np.zeros((0, 3)), 0.1), np.random.default_rng(2)).image
    assert frame.dtype == white.dtype == np.uint16  # the camera's bit depth, frames and whites
    noise_dn = cam.sensor.read_noise_e * gain
    assert abs(white[gaps].mean() - 200.0 * gain) < 0.5 * noise_dn
    assert abs(frame[gaps].mean() - (900.0 + cam.optics.ambient_e) * gain) < 0.5 * noise_dn
    assert np.isclose(cam.with_background(0.0).optics.ambient_e, 0.0)
    assert cam.with_background(0.1).describe().count("bg 10.0%") == 1


@pytest.mark.parametrize("model", PSF_MODELS)
@pytest.mark.parametrize("rho", [0.0, 0.8, 2.5])
def test_each_psf_conserves_flux_and_is_centred_on_the_true_point(model, rho):
    """Flux: the stamp window holds the whole spot: on a 0.1 px grid twice as wide it holds >= 1 - 1e-4 of it
    (a window 4 sigma beyond the outermost feature: a Gaussian's tail beyond 4 sigma is 3e-5 per side).

    Centre: on a 0.1 px grid (pixel-locking there is below 1e-4 px for sigma >= 0.29 px) the spot's
    centroid is the true point to 1e-3 px for any sub-pixel position. On the 1 px grid the centroid
    shows the pixel-locking of any sampled spot: odd in the sub-pixel offset and below 0.07 px for
    the renderer's narrowest spots (sigma 0.43 px); the truth records it (`MicroImages.centroid_px`).
    """
    sigma = 0.43  # the R5 f/2.4 camera's spot sigma (diffraction, pixel, aberration)
    rng = np.random.default_rng(3)
    extent = float(spot_extent_px(model, rho, sigma))
    offsets = rng.uniform(-0.5, 0.5, (40, 2))

    def centroids(step_px: float, half_px: float):
        grid = np.arange(-half_px, half_px + step_px / 2, step_px)
        gx, gy = (g.ravel() for g in np.meshgrid(grid, grid))
        dx = (gx[None, :] - offsets[:, :1]).astype(np.float32)
        dy = (gy[None, :] - offsets[:, 1:]).astype(np.float32)
        profile, norm = stamp_profile(model, np.sqrt(dx * dx + dy * dy), np.full(len(offsets), rho), sigma)
        edge = np.ceil(extent) + 0.5  # the renderer's window: pixels within ceil(extent) of the nearest one
        inside = (np.abs(gx) <= edge) & (np.abs(gy) <= edge)
        held = profile[:, inside].sum(axis=1, dtype=np.float64) / norm
        return (np.column_stack([(profile * dx).sum(axis=1), (profile * dy).sum(axis=1)]) / norm[:, None], held)

    fine, held = centroids(0.1, 2.0 * np.ceil(extent))
    assert np.all(held >= 1.0 - 1e-4)
    assert np.abs(fine).max() < 1e-3
    coarse, _ = centroids(1.0, np.ceil(extent))
    assert np.abs(coarse).max() < 0.07
    offsets = np.vstack([offsets, -offsets, [[0.0, 0.0], [0.5, 0.5]]])
    coarse, _ = centroids(1.0, np.ceil(extent) + 1.0)
    np.testing.assert_allclose(coarse[:40], -coarse[40:80], atol=1e-5)
    assert np.abs(coarse[80]).max() < 1e-5  # on a pixel centre: no pixel-locking


@pytest.mark.parametrize("model", PSF_MODELS)
def test_each_psf_renders_a_spot_that_carries_its_flux(model):
    """Through the renderer: a whole micro-image holds the lens's share of the particle's light,
    ``flux A_cell / (pi v^2 R^2)``, times the vignetting at the spot (quartic, 10 % at the rim)."""
    cam = draw_camera(2, size_px=SMALL, psf=model, lens_vignetting=(0.1, 0.1, 0.1),
                      lens_vignetting_profile=("quartic",) * 3, main_lens_cos4=False)
    camera = cam.camera
    t = 1
    xyz = camera.metric.image_to_object(160.3, 128.6, 6.5, t)
    points = camera.image_points(Particles([0], [np.ravel(xyz)], 0.05))
    signal, micro = camera.signal_e(points)
    owner = camera.owner.reshape(camera.shape)
    share = camera.cell_area_px2 / (np.pi * (points.virtual_depth[0, t] * camera.radius_px) ** 2)
    lens_of = {tuple(ij): k for k, ij in enumerate(camera.lens_ij)}
    whole = np.flatnonzero((micro.visible_fraction > 0.9999) & (micro.lens_type == t))
    assert whole.size >= 3
    for row in whole:
        lens = lens_of[tuple(micro.lens_ij[row])]
        u = np.hypot(*(camera.lens_centres_px[lens] - [micro.x_px[row], micro.y_px[row]])) / camera.radius_px
        held = signal[owner == lens].sum() / (points.flux_e[0] * share)
        assert abs(held - (1.0 - 0.1 * u**4)) < 0.01, (row, held, u)


@pytest.mark.parametrize("seed, overrides", [(0, {"mirrored": True, "bit_depth": 8}),
                                             (5, {"mirrored": False, "bit_depth": 16})])
def test_family_cameras_through_calibrate_mla_recover_the_lattice(seed, overrides):
    cam = draw_camera(seed, size_px=(448, 320), **overrides)
    fit = calibrate_mla(cam.render_white(np.random.default_rng(seed)))
    width, height = cam.size_px
    table = cam.microlens.lenses(width, height, margin_px=cam.microlens.radius_px + 1.0)
    _, centres = fit.microlens.nearest_lens(table.centres_px)
    assert np.percentile(np.hypot(*(centres - table.centres_px).T), 95) < 0.05
    order, share = cam.type_relabelling(fit.microlens)
    assert share >= 0.99
    assert fit.n_cut_by_edge > 0
    assert np.isclose(np.hypot(*fit.microlens.a1_px), np.hypot(*cam.microlens.a1_px), rtol=1e-4)
