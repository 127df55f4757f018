"""`calibrate_metric` on rendered dot targets (synthetic camera + ETC locator) against ground truth."""
import re
import subprocess

import cv2
import numpy as np
import pytest

from conftest import executable
from plen_driver.synth.render import SyntheticCamera
from plen_driver.synth.targets import Pose, plan_target_poses
from plen_locate.calibrate_metric_cli import main
from plen_locate.calibration import Calibration, load_calibration, save_calibration
from plen_locate.presets import get_preset

PRESET = "macro_f2.4"
SPACING_MM = 5.927


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """White image, 8 rendered target poses, a corrupt, a blank and a too-few-dots image, and a
    calibration file with only the microlens section (plus an extra key)."""
    root = tmp_path_factory.mktemp("calibrate_metric")
    preset = get_preset(PRESET)
    camera = SyntheticCamera.from_preset(PRESET)
    rng = np.random.default_rng(17)
    cv2.imwrite(str(root / "white.png"), camera.render_white(rng))
    cv2.imwrite(str(root / "white_2.png"), camera.render_white(rng))
    targets = []
    for k, (rotation, translation) in enumerate(plan_target_poses(preset.volume_mm, 8, 30.0, rng)):
        path = root / f"target_{k}.png"
        image = camera.render_dot_target(Pose(rotation, translation), SPACING_MM, SPACING_MM / 20, rng,
                                         grid_shape=(13, 13)).image
        cv2.imwrite(str(path), image)
        targets.append(path)
    corrupt = root / "corrupt.png"
    corrupt.write_bytes(cv2.imencode(".png", np.zeros((64, 64), np.uint8))[1].tobytes()[:40])
    blank = root / "blank.png"
    cv2.imwrite(str(blank), np.full((2048, 2048), 4, np.uint8))
    few = root / "few_dots.png"
    cv2.imwrite(str(few), camera.render_dot_target(Pose(np.eye(3), [0.0, 0.0, 495.0]), SPACING_MM, SPACING_MM / 20,
                                                   rng, grid_shape=(2, 3)).image)
    calibration = root / "camera.yaml"
    save_calibration(Calibration(preset.calibration.sensor, preset.calibration.microlens, None,
                                 {"provenance": "calibrate_mla test"}), calibration)
    return {"root": root, "targets": targets, "bad": [corrupt, blank, few], "calibration": calibration,
            "truth": preset.metric, "microlens": preset.calibration.microlens}


def _args(session, output, targets):
    return ["--calibration", str(session["calibration"]), "--white", str(session["root"] / "white.png"),
            "--spacing-mm", str(SPACING_MM), "--focal-length-mm", "85", *map(str, targets), "-o", str(output)]


def test_calibrates_from_rendered_targets_skipping_bad_ones(session, tmp_path, capsys):
    output = tmp_path / "calibrated.yaml"
    targets = [session["bad"][0], *session["targets"][:4], session["bad"][1], *session["targets"][4:],
               session["bad"][2]]
    args = _args(session, output, targets)
    args[4:4] = ["--white", str(session["root"] / "white_2.png")]  # two white images, averaged
    rc = main(args)
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    corrupt, blank, few = (str(p) for p in session["bad"])
    assert f"skipping {corrupt}: not a readable" in captured.err
    assert f"skipping {blank}: no dots found" in captured.err
    assert f"skipping {few}: only" in captured.err
    assert "skipped 3 of 11 target image(s)" in captured.err
    # the background each image's estimate removed, per image and over all (no light the white lacks here)
    assert "background 0.00 % of the white level removed" in captured.err
    # (over the 10 images located: the blank one and the one with too few dots too)
    assert re.search(r"background removed \(light the white lacks\), % of the white level: median -?0\.0\d, range "
                     r"-?\d\.\d\d\.\.-?\d\.\d\d over 10 image\(s\)", captured.err)

    calibration = load_calibration(output)
    assert calibration.microlens == session["microlens"]
    assert calibration.extra["provenance"] == "calibrate_mla test"
    truth, fitted = session["truth"], calibration.metric
    assert fitted.focus_distance_mm == pytest.approx(truth.focus_distance_mm, rel=0.002)
    # type 0 (focused near v = 2) sees the dots only at v = 3-4, where B0 = (z' - B_L) / (v - 2) takes any
    # error of v 1 / (v - 2) fold; views near the micro-image rim (centroids pulled inwards) are left out
    np.testing.assert_allclose(fitted.mla_sensor_distance_mm, truth.mla_sensor_distance_mm, rtol=0.01)

    report = calibration.extra["metric_report"]
    assert report["targets_used"] == 8
    assert report["white"] == [str(session["root"] / n) for n in ("white.png", "white_2.png")]
    assert report["rim_margin_px"] == pytest.approx(3.5)
    assert [s["source"] for s in report["skipped"]] == [corrupt, blank, few]
    assert all(s["reason"].startswith(s["source"] + ": ") for s in report["skipped"])
    assert report["parameters"]["focus_distance_mm"]["standard_error"] > 0
    lo, hi = report["residual_95_mm"]["x"]
    assert -0.2 < lo < 0 < hi < 0.2  # thesis Table 6 set-up: (-0.18, 0.18) mm
    for plot in report["plots"]:
        assert cv2.imread(plot) is not None
    assert "95% residual" in captured.out


def test_updates_the_input_file_in_place(session, tmp_path, capsys):
    calibration = tmp_path / "camera.yaml"
    calibration.write_text(session["calibration"].read_text())
    args = _args(session, calibration, session["targets"][:5])
    args[1] = str(calibration)
    assert main(args + ["--loss", "soft_l1", "--robust-scale", "2.5", "--no-plots"]) == 0, capsys.readouterr().err
    updated = load_calibration(calibration)
    assert updated.microlens == session["microlens"] and updated.metric is not None
    assert updated.extra["provenance"] == "calibrate_mla test"
    assert updated.extra["metric_report"]["loss"] == "soft_l1"
    assert any("only 5 target image(s)" in w for w in updated.extra["metric_report"]["warnings"])


def test_too_few_usable_targets_is_an_error(session, tmp_path, capsys):
    output = tmp_path / "out.yaml"
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((480, 640), np.uint8))
    rc = main(_args(session, output, [*session["bad"], small, session["targets"][2]]))
    err = capsys.readouterr().err
    assert rc == 2
    assert f"skipping {small}: frame is 640x480 px" in err
    assert "only 1 usable target image(s) of 5, need at least 3" in err
    assert not output.exists()
    rc = main(_args(session, output, session["targets"][:3]) + ["--start", "calibration"])
    assert rc == 2 and "--start calibration needs a metric section" in capsys.readouterr().err


def test_bad_calibration_and_white_are_named(session, tmp_path, capsys):
    broken = tmp_path / "broken.yaml"
    broken.write_text("sensor: [1, 2\n")
    args = _args(session, tmp_path / "o.yaml", session["targets"][:3])
    args[1] = str(broken)
    assert main(args) == 2
    assert f"{broken}: not valid YAML" in capsys.readouterr().err
    args = _args(session, tmp_path / "o.yaml", session["targets"][:3])
    args[3] = str(session["bad"][0])
    assert main(args) == 2
    assert f"{session['bad'][0]}: not a readable" in capsys.readouterr().err
    small = tmp_path / "small_white.png"
    cv2.imwrite(str(small), np.zeros((480, 640), np.uint8))
    args = _args(session, tmp_path / "o.yaml", session["targets"][:3])
    args[4:4] = ["--white", str(small)]
    assert main(args) == 2
    assert f"{small}: white image is 640x480 px" in capsys.readouterr().err
    args = _args(session, tmp_path / "o.yaml", session["targets"][:3]) + ["--rim-margin-px", "12"]
    assert main(args) == 2
    assert "--rim-margin-px: rim margin 12.0 px must be in [0, 11.05) px" in capsys.readouterr().err


def test_executable_is_installed():
    result = subprocess.run([executable("plen_locate", "calibrate_metric"), "--help"], capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 0 and "--spacing-mm" in result.stdout


def test_a_tenfold_target_spacing_is_refused_by_name(session, tmp_path, capsys):
    output = tmp_path / "tenfold.yaml"
    args = _args(session, output, session["targets"][:5]) + ["--no-plots"]
    args[args.index("--spacing-mm") + 1] = str(10 * SPACING_MM)
    rc = main(args)
    err = capsys.readouterr().err
    assert rc == 2 and not output.exists()
    assert "implausible" in err and "mla_sensor_distance_mm" in err and "target spacing" in err
