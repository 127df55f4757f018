"""calibrate_mla against synthetic white images of known lattices (thesis 3.3.1)."""
from __future__ import annotations

import subprocess

import cv2
import numpy as np
import pytest
import yaml

from conftest import executable
from etc_synthetic import small_setup
from plen_driver.synth.render import SyntheticCamera
from plen_driver.synth.whites import white_case
from plen_locate import calibrate_mla_cli
from plen_locate.calibration import load_calibration, save_calibration
from plen_locate.camera import MicroLensArray
from plen_locate.mla_calibration import MlaCalibrationError, calibrate_mla, thesis_same_type_vectors


def _whites(camera: SyntheticCamera, n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [camera.render_white(rng) for _ in range(n)]


def _centre_and_type_errors(fitted: MicroLensArray, true: MicroLensArray, size_px: int):
    table = true.lenses(size_px, size_px, margin_px=15)
    ij, centres = fitted.nearest_lens(table.centres_px)
    distance = np.hypot(*(centres - table.centres_px).T)
    types = fitted.lens_type(ij[:, 0], ij[:, 1])
    return distance.max(), np.mean(types == table.types)


def _rotated(microlens: MicroLensArray, degrees: float) -> MicroLensArray:
    a = np.radians(degrees)
    rotation = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return MicroLensArray(microlens.origin_px, rotation @ microlens.a1_px, rotation @ microlens.a2_px,
                          microlens.radius_px)


@pytest.mark.parametrize("preset", ["macro_f2.4", "micro_f26"])
def test_recovers_the_preset_lattices_and_types(preset):
    setup = small_setup(preset, size_px=512)
    fit = calibrate_mla(_whites(setup.camera, 3, seed=1))
    worst, types_right = _centre_and_type_errors(fit.microlens, setup.calibration.microlens, 512)
    assert worst < 0.05
    assert types_right == 1.0
    assert fit.residual_percentiles()[95.0] < 0.133  # the thesis's 95 % bound
    assert fit.microlens.radius_px == pytest.approx(setup.calibration.microlens.radius_px, abs=0.5)
    # the same-type vectors as the thesis quotes them (5.2: (40.28, -0.003), (20.14, 34.88); 6.2 for f/26)
    expected = {"macro_f2.4": [[40.28, -0.003], [20.14, 34.88]], "micro_f26": [[0.011, 40.73], [35.26, 20.35]]}
    assert np.abs(thesis_same_type_vectors(fit.microlens) - np.array(expected[preset])).max() < 0.01


def test_any_lattice_rotation():
    setup = small_setup("macro_f2.4", size_px=512)
    true = _rotated(setup.calibration.microlens, 17.0)
    camera = SyntheticCamera(true, setup.calibration.metric)
    fit = calibrate_mla(_whites(camera, 2, seed=2))
    worst, types_right = _centre_and_type_errors(fit.microlens, true, 512)
    assert worst < 0.05 and types_right == 1.0


def test_centre_phase_puts_type_0_at_the_central_lens():
    setup = small_setup("macro_f2.4", size_px=512)
    fit = calibrate_mla(_whites(setup.camera, 2, seed=3), type_phase="centre")
    centre = np.array([255.5, 255.5])
    table = fit.microlens.lenses(512, 512)
    nearest = np.argmin(np.hypot(*(table.centres_px - centre).T))
    assert table.types[nearest] == 0
    assert np.allclose(fit.microlens.origin_px, table.centres_px[nearest])


def test_a_black_image_is_refused():
    with pytest.raises(MlaCalibrationError, match="black"):
        calibrate_mla([np.full((256, 256), 7, np.uint8)])


def test_cli_writes_the_microlens_section_and_keeps_the_metric_one(tmp_path):
    setup = small_setup("micro_f26", size_px=512)
    whites = _whites(setup.camera, 2, seed=4)
    paths = []
    for k, white in enumerate(whites):
        paths.append(tmp_path / f"white{k}.png")
        cv2.imwrite(str(paths[-1]), white)
    calibration_path = tmp_path / "camera.yaml"
    save_calibration(type(setup.calibration)(setup.calibration.sensor, None, setup.calibration.metric,
                                             {"note": "kept"}), calibration_path)
    overlay = tmp_path / "overlay.png"
    result = subprocess.run([executable("plen_locate", "calibrate_mla"), *map(str, paths), "-o", str(calibration_path),
                             "--overlay", str(overlay)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "p95" in result.stdout and "same-type neighbour vectors" in result.stdout
    written = load_calibration(calibration_path)
    assert written.metric == setup.calibration.metric
    worst, types_right = _centre_and_type_errors(written.microlens, setup.calibration.microlens, 512)
    assert worst < 0.05 and types_right == 1.0
    document = yaml.safe_load(calibration_path.read_text())
    assert document["note"] == "kept"
    assert document["microlens_fit"]["residual_px_percentiles"]["p95"] < 0.133
    picture = cv2.imread(str(overlay))
    assert picture.shape == (512, 512, 3)


def test_cli_names_an_unreadable_white_image(tmp_path):
    bad = tmp_path / "white.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    result = subprocess.run([executable("plen_locate", "calibrate_mla"), str(bad), "-o", str(tmp_path / "c.yaml")],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert str(bad) in result.stderr
    assert not (tmp_path / "c.yaml").exists()


@pytest.fixture(scope="module")
def small_white():
    setup = small_setup("macro_f2.4", size_px=512)
    return setup, _whites(setup.camera, 1, seed=5)[0]


@pytest.mark.parametrize("factor", [2.0, 0.5])
def test_a_wrong_pitch_is_refused_by_name(small_white, factor):
    setup, white = small_white
    pitch = float(np.hypot(*setup.calibration.microlens.a1_px))
    with pytest.raises(MlaCalibrationError, match=f"pitch_px {factor * pitch:g} disagrees with the fitted lattice"):
        calibrate_mla([white], pitch_px=factor * pitch)


def test_a_radius_beyond_the_pitch_or_negative_is_refused_early(small_white):
    _, white = small_white
    with pytest.raises(MlaCalibrationError, match="radius_px 100 exceeds the lens pitch, 23"):
        calibrate_mla([white], radius_px=100)  # was 45 s and 17 GB on the full sensor
    with pytest.raises(MlaCalibrationError, match="radius_px must be a positive number of pixels, got -1"):
        calibrate_mla([white], radius_px=-1)


def test_cli_refuses_a_bad_overlay_before_writing(small_white, tmp_path):
    _, white = small_white
    cv2.imwrite(str(tmp_path / "white.png"), white)
    for overlay, message in ((tmp_path / "overlay.txt", "not an image file name"), (tmp_path, "is a directory")):
        result = subprocess.run([executable("plen_locate", "calibrate_mla"), str(tmp_path / "white.png"), "-o",
                                 str(tmp_path / "c.yaml"), "--overlay", str(overlay)],
                                capture_output=True, text=True, timeout=60)
        assert result.returncode == 2 and message in result.stderr and str(overlay) in result.stderr
        assert not (tmp_path / "c.yaml").exists()


@pytest.mark.parametrize("seed, overrides", [(0, {"lens_vignetting": (0.01, 0.01, 0.01), "bit_depth": 16}),
                                             (1, {"lens_vignetting": (0.6, 0.5, 0.4), "bit_depth": 8,
                                                  "n_whites": 3}),
                                             (3, {})])
def test_whites_with_lenses_cut_by_the_sensor_edge(seed, overrides):
    # flat discs (vignetting 1 %), 16 bit: stopped with "CentroidWindow: peaks must lie at least 13 px inside"
    # before the edge lenses were windowed on a zero-padded image; then strong vignetting, 8 bit, 3 whites;
    # then a camera of the family as drawn
    case = white_case(seed, size_px=(512, 384), **overrides)
    fit = calibrate_mla(case.whites)
    table = case.microlens.lenses(512, 384, margin_px=case.microlens.radius_px + 1.0)
    _, centres = fit.microlens.nearest_lens(table.centres_px)
    error = np.hypot(*(centres - table.centres_px).T)
    assert np.percentile(error, 95) < 0.05
    _, relabelled = case.camera.type_relabelling(fit.microlens)
    assert relabelled >= 0.99
    assert fit.n_cut_by_edge > 0  # the cut micro-images were found and left out of the fit
    assert fit.report()["lenses_cut_by_edge_left_out"] == fit.n_cut_by_edge


def _bad_whites(good):
    noise = np.random.default_rng(7).integers(0, 200, good.shape, dtype=np.uint8)
    return {
        "blank": (np.zeros_like(good), "black"),
        "saturated": (np.full_like(good, 255), "saturated"),
        "no_lattice": (noise, "no periodic micro-lens structure"),
        "wrong_size": (good[:256], "is 512x256 px"),
        "colour": (np.dstack([good] * 3), "expected one channel"),
    }


def test_cli_refuses_each_bad_white_with_one_message_naming_it(small_white, tmp_path, capsys):
    _, white = small_white
    good = tmp_path / "good.png"
    cv2.imwrite(str(good), white)
    for name, (pixels, message) in _bad_whites(white).items():
        bad = tmp_path / f"{name}.png"
        cv2.imwrite(str(bad), pixels)
        assert calibrate_mla_cli.main([str(good), str(bad), "-o", str(tmp_path / "c.yaml")]) == 2, name
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and str(bad) in lines[0] and message in lines[0], (name, lines)
        assert not (tmp_path / "c.yaml").exists()
