"""Input that cannot be what it claims is refused by name (#19.2): noise frames, particle frames as whites."""
from __future__ import annotations

import numpy as np
import pytest

from etc_synthetic import particles_in_view, small_setup
from plen_locate.etc.consistency import FrameBackground, FrameRefused, check_white
from plen_locate.etc.locator import EtcLocator


@pytest.fixture(scope="module")
def scene():
    setup = small_setup("macro_f2.4")
    rng = np.random.default_rng(23)
    white = setup.camera.render_white(rng)
    frames = {n: setup.camera.render(particles_in_view(setup, n, rng), rng)[0] for n in (25, 500)}
    return setup, rng, white, frames, EtcLocator(setup.calibration, white)


def test_noise_and_half_white_frames_are_refused_real_ones_are_not(scene):
    setup, rng, white, frames, locator = scene
    noise = rng.integers(0, 256, white.shape).astype(np.uint8)
    half = np.clip(white // 2 + rng.integers(0, 30, white.shape), 0, 255).astype(np.uint8)
    for frame in (noise, half, white):
        with pytest.raises(FrameRefused, match="not a particle frame") as refused:
            locator.locate(frame)
        assert refused.value.kind == "not_a_particle_frame"
    # 25 and 500 particles per 512 x 512 px (400 and 8000 on the full sensor) are located
    assert len(locator.locate(frames[25])) >= 20
    assert len(locator.locate(frames[500])) >= 100
    background = FrameBackground(white, locator.pixel_lens >= 0)
    assert background.background_fraction(frames[500]) < 0.1 < 0.5 < background.background_fraction(half)


def test_noise_frame_is_refused_before_the_frame_pass(scene, monkeypatch):
    """The refusal is cheap because it comes before the compiled pass over the frame: that pass is never run."""
    _, rng, white, _, locator = scene
    noise = rng.integers(0, 256, white.shape).astype(np.uint8)

    class UnreachedFramePass:
        """The locator's frame pass with its size and bit depth, failing when it is run."""
        shape = locator.frame_pass.shape
        bit_depth = locator.frame_pass.bit_depth

        def __call__(self, *args, **kwargs):
            raise AssertionError("the frame pass ran on a frame that was to be refused before it")

    monkeypatch.setattr(locator, "frame_pass", UnreachedFramePass())
    with pytest.raises(FrameRefused):
        locator.locate(noise)


def test_a_particle_frame_or_a_saturated_white_is_no_white(scene):
    setup, _, white, frames, _ = scene
    with pytest.raises(ValueError, match="does not look like a white.*particle frame"):
        EtcLocator(setup.calibration, frames[25])
    with pytest.raises(ValueError, match="does not look like a white"):
        check_white(frames[500])
    saturated = np.full_like(white, 255)
    saturated[::7] = 3
    with pytest.raises(ValueError, match="saturated: 8[0-9] %"):
        EtcLocator(setup.calibration, saturated)
    with pytest.raises(ValueError, match="black"):
        check_white(np.zeros((8, 8)))
    check_white(white)  # the real one passes


def test_noise_or_another_lattice_as_white_is_refused(scene):
    import dataclasses

    setup, rng, white, _, _ = scene
    with pytest.raises(ValueError, match="shows no micro-images where the calibration puts them"):
        EtcLocator(setup.calibration, rng.integers(0, 256, white.shape).astype(np.uint8))
    microlens = setup.calibration.microlens
    # the lattice shifted by half a lens: centres fall on the gaps of the white
    shifted = dataclasses.replace(microlens, origin_px=microlens.origin_px + 0.5 * (microlens.a1_px + microlens.a2_px))
    with pytest.raises(ValueError, match="wrong calibration"):
        EtcLocator(dataclasses.replace(setup.calibration, microlens=shifted), white)


def test_fainter_noise_puts_peaks_everywhere_and_is_refused(scene):
    setup, rng, white, frames, locator = scene
    for top in (30, 60, 90):  # 15-50 % of the white level: the median test passes them
        noise = rng.integers(0, top + 1, white.shape).astype(np.uint8)
        assert locator.background.background_fraction(noise) < 0.25
        with pytest.raises(FrameRefused, match="peaks per micro-image"):
            locator.locate(noise)
    locator.locate(frames[500])
    assert locator.last_counts["peaks"] / locator.graph.n_lenses < 25 / 2
