"""Significant bit depth of 10-/12-bit frames in 16-bit containers, and frames far off their white (#19.1)."""
from __future__ import annotations

import subprocess

import cv2
import numpy as np
import pytest

from conftest import executable
from etc_synthetic import particles_in_view, small_setup
from plen_locate.calibration import save_calibration
from plen_locate.etc.config import EtcConfig
from plen_locate.etc.levels import FrameLevels, bits_covering
from plen_locate.etc.locator import EtcLocator


@pytest.fixture(scope="module")
def scene():
    """A 16-bit white and frame of the small set-up, and the same cut to 12, 10 and 8 bits."""
    setup = small_setup("macro_f2.4")
    rng = np.random.default_rng(19)
    white16 = setup.camera.render_white(rng, bit_depth=16)
    frame16, _ = setup.camera.render(particles_in_view(setup, 60, rng), rng, bit_depth=16)
    cut = {bits: (white16 >> (16 - bits), frame16 >> (16 - bits)) for bits in (12, 10)}
    cut[8] = tuple((image >> 8).astype(np.uint8) for image in (white16, frame16))
    return setup, cut


def test_bits_covering_picks_the_smallest_standard_depth():
    assert [bits_covering(v) for v in (0, 255, 256, 1023, 1024, 4095, 4096, 65535, 1e9)] == \
        [8, 8, 10, 10, 12, 12, 14, 16, 16]


@pytest.mark.parametrize("bits", [12, 10])
def test_deep_frames_in_16_bit_containers_locate_like_8_bit(scene, bits):
    setup, cut = scene
    count8 = len(EtcLocator(setup.calibration, cut[8][0]).locate(cut[8][1]))
    assert count8 > 30
    white, frame = cut[bits]
    assert white.dtype == frame.dtype == np.uint16 and white.max() < 2 ** bits
    locator = EtcLocator(setup.calibration, white)
    count = len(locator.locate(frame))
    assert locator.last_level.bit_depth == bits and not locator.last_level.warning
    assert count >= 0.9 * count8
    # the same through a float white (the average of several white files)
    assert len(EtcLocator(setup.calibration, white.astype(np.float64)).locate(frame)) == count


def test_a_set_bit_depth_is_used_as_given(scene):
    setup, cut = scene
    white, frame = cut[12]
    locator = EtcLocator(setup.calibration, white, EtcConfig(bit_depth=16))
    assert len(locator.locate(frame)) == 0  # read as 16 bit, the frame is 1/16 of the white level
    assert locator.last_level.bit_depth == 16


def test_frames_far_darker_or_brighter_than_their_white_are_warned_about(scene):
    setup, cut = scene
    white12, frame12 = cut[12]
    white16, frame16 = white12 << 4, frame12 << 4
    dark = EtcLocator(setup.calibration, white16)
    dark.locate(frame12)
    assert dark.last_level.warning == "frame_far_darker_than_white"
    assert "bit depth" in dark.last_level.message
    bright = EtcLocator(setup.calibration, white12)
    bright.locate(frame16)
    assert bright.last_level.warning == "frame_far_brighter_than_white"
    assert bright.last_level.bit_depth == 16
    levels = FrameLevels(white16)
    assert not levels.check(frame16).warning and levels.check(frame16).bit_depth == 16


def test_locate_cli_on_12_bit_pngs_and_its_warning(scene, tmp_path):
    setup, cut = scene
    calibration = tmp_path / "camera.yaml"
    save_calibration(setup.calibration, calibration)
    paths = {}
    for name, image in (("white12", cut[12][0]), ("frame12", cut[12][1]), ("white8", cut[8][0]),
                        ("frame8", cut[8][1]), ("white16", cut[12][0] << 4)):
        paths[name] = tmp_path / f"{name}.png"
        cv2.imwrite(str(paths[name]), image)

    def run(white, frame):
        out = tmp_path / f"{white}_{frame}.csv"
        done = subprocess.run([executable("plen_locate", "locate"), "--calibration", str(calibration), "--white",
                               str(paths[white]), str(paths[frame]), "-o", str(out), "--quiet"],
                              capture_output=True, text=True, timeout=120)
        return done, len(out.read_text().splitlines()) - 1

    done8, count8 = run("white8", "frame8")
    done12, count12 = run("white12", "frame12")
    assert done8.returncode == done12.returncode == 0, done12.stderr
    assert count12 >= 0.9 * count8 > 0
    mixed, _ = run("white16", "frame12")
    assert "frame_far_darker_than_white" in mixed.stderr and "1 frames with warning" in mixed.stderr
