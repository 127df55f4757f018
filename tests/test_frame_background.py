"""Backgrounds that the white lacks (#14.3): found between the micro-images and removed before centroiding."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from etc_synthetic import particles_in_view
from plen_driver.synth.render import SyntheticCamera
from plen_locate.etc import EtcConfig, EtcLocator
from plen_locate.etc.detection import bandpass
from plen_locate.refocus.raw_depth import RawDepthEstimator, RawRefocusLocator

WHITE_LEVEL = 0.7  # render_white's default, a fraction of full well


@pytest.fixture(scope="module")
def white(setup):
    rng = np.random.default_rng(3)
    return np.mean([setup.camera.render_white(rng) for _ in range(8)], axis=0).astype(np.float32)


def _frame(setup, fraction: float, seed: int, n_particles: int = 30, noiseless: bool = False):
    """A particle frame with light on every pixel of ``fraction`` of the white level that the white lacks."""
    optics = replace(setup.camera.optics, ambient_e=fraction * WHITE_LEVEL * setup.camera.sensor.full_well_e)
    sensor = replace(setup.camera.sensor, shot_noise=False, read_noise_e=0.0) if noiseless else setup.camera.sensor
    camera = SyntheticCamera(setup.camera.microlens, setup.camera.metric, optics, sensor)
    rng = np.random.default_rng(seed)
    return camera.render(particles_in_view(setup, n_particles, rng), rng)


def _image_xy_px(locator, image) -> np.ndarray:
    """The centroids (K, 2) of a frame's particle images, by the ETC locator or the raw depth estimator."""
    if isinstance(locator, RawDepthEstimator):
        return locator.particle_images(image)[3]
    return locator.particle_images(image).xy_px


def _radial_bias_px(locator, rendered) -> float:
    """Median outward displacement (px) of the located particle images from their true positions."""
    micro = rendered.truth.micro_images
    truth = np.column_stack([micro.x_px, micro.y_px])[micro.inside & ~micro.cut]
    centres = micro.lens_centre_px[micro.inside & ~micro.cut]
    xy_px = _image_xy_px(locator, rendered.image)
    distance = np.hypot(*(xy_px[:, None, :] - truth[None, :, :]).transpose(2, 0, 1))
    nearest = np.argmin(distance, axis=1)
    ok = distance[np.arange(nearest.size), nearest] < 0.5
    error = xy_px[ok] - truth[nearest[ok]]
    outward = truth[nearest[ok]] - centres[nearest[ok]]
    length = np.hypot(*outward.T)
    far = length > 3.0  # the radial direction is defined away from the lens centre
    return float(np.median(np.sum(error[far] * outward[far], axis=1) / length[far]))


@pytest.mark.parametrize("fraction", [0.0, 0.03, 0.10])
def test_the_background_level_is_found(setup, white, fraction):
    locator = EtcLocator(setup.calibration, white)
    rendered = _frame(setup, fraction, seed=5)
    locator.locate(rendered.image)
    sensor = setup.camera.sensor
    ambient_dn = fraction * WHITE_LEVEL * sensor.full_well_e * sensor.gain_dn_per_e(8)
    # within 0.15 DN: the white's gaps are 0.08-0.10 DN brighter than its dark offset (mono8 rounding of 0.24 DN
    # read noise), the frame's not (the background's shot noise dithers them)
    assert locator.frame_pass.last_background == pytest.approx(ambient_dn, abs=0.15 if fraction else 0.03)
    assert locator.last_background_fraction == pytest.approx(fraction, abs=0.003)


def test_frame_pass_with_the_background_equals_the_reference(setup, white):
    locator = EtcLocator(setup.calibration, white)
    cfg = locator.config
    rendered = _frame(setup, 0.05, seed=6)
    kept = np.empty(rendered.image.shape, np.float32)
    locator.frame_pass(rendered.image, filtered_out=kept)
    background = locator.frame_pass.last_background
    assert background > 1.0
    corrected = locator._correction(rendered.image.dtype)(rendered.image, background=background)
    np.testing.assert_allclose(kept, bandpass(corrected, cfg.background_half_width_px, cfg.noise_threshold),
                               atol=2e-6)


def test_removing_the_background_removes_the_outward_pull(setup, white):
    # the cause: the white correction divides the background by the vignetted white, a ring rising
    # towards each rim that the band-pass leaves; it pulls particle images outwards
    removed = EtcLocator(setup.calibration, white, EtcConfig())
    kept = EtcLocator(setup.calibration, white, EtcConfig())
    kept.frame_pass.background = None
    clean = _radial_bias_px(removed, _frame(setup, 0.0, seed=7, n_particles=60))
    with_removal = _radial_bias_px(removed, _frame(setup, 0.10, seed=7, n_particles=60))
    without = _radial_bias_px(kept, _frame(setup, 0.10, seed=7, n_particles=60))
    assert without - clean > 0.004  # px, median over ~500 particle images
    assert abs(with_removal - clean) < 0.3 * (without - clean)


def test_the_raw_depth_path_finds_and_removes_the_background(setup, white):
    # the refocus raw-depth path takes the same estimate (GapBackground.between_lenses) from the same frame pass
    estimator = RawDepthEstimator(setup.calibration, white)
    rendered = _frame(setup, 0.10, seed=8, n_particles=60)
    estimator.estimate(rendered.image)
    assert estimator.last_background_fraction == pytest.approx(0.10, abs=0.003)
    # what the correlation and the rendering read: the white-corrected frame, ~0 in the micro-images
    # where no particle's light falls (truth: no micro-image of any particle within 6 px)
    micro = rendered.truth.micro_images
    lit = np.zeros(rendered.image.shape, bool)
    for x, y in np.column_stack([micro.x_px, micro.y_px]).astype(int):
        lit[max(y - 6, 0):y + 7, max(x - 6, 0):x + 7] = True
    dark = (estimator.owner >= 0) & ~lit
    corrected = estimator.particle_images(rendered.image)[0]
    # (of the white's reference level); without the removal 0.077 (0.10 / the white's level there, rising to the rims)
    assert abs(float(np.median(corrected[dark]))) < 0.005
    kept = RawDepthEstimator(setup.calibration, white)
    kept.frame_pass.background = None
    assert float(np.median(kept.particle_images(rendered.image)[0][dark])) > 0.05
    # and its centroids are no longer pulled outwards by the ring the white correction made of it
    clean = _radial_bias_px(estimator, _frame(setup, 0.0, seed=8, n_particles=60))
    with_removal = _radial_bias_px(estimator, rendered)
    without = _radial_bias_px(kept, rendered)
    assert without - clean > 0.004
    assert abs(with_removal - clean) < 0.3 * (without - clean)
    # the raw refocus locator reports the level it removed
    locator = RawRefocusLocator(setup.calibration, white)
    locator.locate(rendered.image)
    assert locator.last_background_fraction == pytest.approx(estimator.last_background_fraction)


def test_the_noise_floor_is_found_and_sets_the_threshold(setup, white):
    # the gaps' spread is the frame's additive noise: read noise and the background's shot noise (+ mono8 rounding)
    locator = EtcLocator(setup.calibration, white, EtcConfig(noise_threshold_sigmas=3.0))
    rendered = _frame(setup, 0.05, seed=9)
    locator.locate(rendered.image)
    sensor = setup.camera.sensor
    ambient_e = 0.05 * WHITE_LEVEL * sensor.full_well_e
    expected_dn = np.sqrt((sensor.read_noise_e ** 2 + ambient_e) * sensor.gain_dn_per_e(8) ** 2 + 1.0 / 12.0)
    frame_pass = locator.frame_pass
    assert frame_pass.background.last_noise == pytest.approx(expected_dn, rel=0.15)
    gains = frame_pass.correction(np.uint8).gain
    assert frame_pass.rim_gain(np.uint8) == pytest.approx(np.percentile(gains[gains > 0], 95.0), rel=1e-6)
    assert frame_pass.last_noise_threshold == pytest.approx(3.0 * frame_pass.background.last_noise
                                                            * frame_pass.rim_gain(np.uint8))
    assert frame_pass.last_noise_threshold < locator.config.peak_threshold
    # 0 sigmas: the configured threshold alone
    assert EtcLocator(setup.calibration, white).frame_pass.frame_noise_threshold(rendered.image) == 0.0

