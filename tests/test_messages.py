"""Each misuse gets its own one-line message and a non-zero exit where nothing was done (#19.8)."""
from __future__ import annotations

import subprocess

import cv2
import numpy as np
import pytest

from conftest import executable
from etc_synthetic import small_setup
from plen_locate.calibration import save_calibration
from plen_locate.mla_calibration import MlaCalibrationError, calibrate_mla


@pytest.mark.parametrize("make_source, message", [
    (lambda tmp: tmp / "missing", "no such file or directory"),
    (lambda tmp: (tmp / "empty").mkdir() or tmp / "empty", "no PNG or TIFF files"),
])
def test_replay_node_with_nothing_to_replay_exits_2_with_one_line(ros_env, tmp_path, make_source, message):
    source = make_source(tmp_path)
    done = subprocess.run([executable("plen_driver", "replay_node"), "--ros-args", "-p", f"source:={source}"],
                          env=ros_env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    assert message in done.stderr and str(source) in done.stderr and "Traceback" not in done.stderr


def test_a_saturated_white_is_called_saturated_not_black():
    setup = small_setup("macro_f2.4", size_px=256)
    white = setup.camera.render_white(np.random.default_rng(2))
    white = np.clip(white.astype(np.int64) * 4, 0, 255).astype(np.uint8)  # four times over-exposed
    with pytest.raises(MlaCalibrationError, match=r"saturated: \d+ % of its pixels are at its maximum 255"):
        calibrate_mla([white])
    with pytest.raises(MlaCalibrationError, match="black"):
        calibrate_mla([np.full((256, 256), 7, np.uint8)])


def test_locate_names_a_directory_given_as_a_frame(tmp_path):
    setup = small_setup("macro_f2.4")
    cv2.imwrite(str(tmp_path / "white.png"), setup.camera.render_white(np.random.default_rng(1)))
    save_calibration(setup.calibration, tmp_path / "camera.yaml")
    (tmp_path / "frames").mkdir()
    done = subprocess.run([executable("plen_locate", "locate"), "--calibration", str(tmp_path / "camera.yaml"),
                           "--white", str(tmp_path / "white.png"), str(tmp_path / "frames"), "-o",
                           str(tmp_path / "p.csv"), "--quiet"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 1 and "is a directory, not an image file" in done.stderr, done.stderr
