"""The locate tool: image files and bags in, the particle CSV of docs/interfaces.md out, bad frames skipped."""
from __future__ import annotations

import csv
import subprocess

import cv2
import numpy as np
import pytest

from conftest import executable
from etc_synthetic import particles_in_view, small_setup
from plen_locate.bags import image_bag_message, typestore, write_bag
from plen_locate.calibration import Calibration, save_calibration
from plen_locate.evaluation import match_to_truth

COLUMNS = "frame,stamp_ns,x_mm,y_mm,z_mm,x_px,y_px,virtual_depth,lens_type,n_views,residual_px,intensity".split(",")


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    directory = tmp_path_factory.mktemp("locate")
    setup = small_setup("macro_f2.4", size_px=512)
    rng = np.random.default_rng(21)
    white_path = directory / "white.png"
    cv2.imwrite(str(white_path), setup.camera.render_white(rng))
    frames, truths = [], []
    for k in range(2):
        image, truth = setup.camera.render(particles_in_view(setup, 25, rng), rng, frame_index=k)
        frames.append(directory / f"frame{k}.png")
        cv2.imwrite(str(frames[-1]), image)
        truths.append(truth)
    calibration = directory / "camera.yaml"
    save_calibration(setup.calibration, calibration)
    image_only = directory / "image_only.yaml"
    save_calibration(Calibration(setup.calibration.sensor, setup.calibration.microlens), image_only)
    return directory, setup, white_path, frames, truths, calibration, image_only


def _run(*args, timeout=180):
    return subprocess.run([executable("plen_locate", "locate"), *map(str, args), "--quiet"],
                          capture_output=True, text=True, timeout=timeout)


def _read(path):
    with open(path, newline="") as stream:
        reader = csv.reader(stream)
        header = next(reader)
        return header, list(reader)


def _frame_xyz(rows, frame):
    return np.array([[float(r[2]), float(r[3]), float(r[4])] for r in rows if int(r[0]) == frame])


def test_csv_against_truth_and_a_corrupt_file_is_skipped_and_named(scene):
    directory, _, white, frames, truths, calibration, _ = scene
    corrupt = directory / "corrupt.png"
    corrupt.write_bytes(frames[0].read_bytes()[:3000])
    out = directory / "particles.csv"
    result = _run("--calibration", calibration, "--white", white, frames[0], corrupt, frames[1], "-o", out,
                  "--fps", 20)
    assert result.returncode == 1, result.stderr  # one frame skipped
    assert str(corrupt) in result.stderr
    header, rows = _read(out)
    assert header == COLUMNS
    assert {int(r[0]) for r in rows} == {0, 2}  # numbered in input order, the corrupt one is frame 1
    assert {int(r[1]) for r in rows if r[0] == "2"} == {100_000_000}  # 2 / 20 fps
    for frame, truth in ((0, truths[0]), (2, truths[1])):
        xyz = _frame_xyz(rows, frame)
        match = match_to_truth(xyz, truth.xyz_mm, 0.5, 3.0)
        assert len(match.truth) >= 0.75 * len(truth)
    assert all(r[8] in ("0", "1", "2", "255") for r in rows)


def test_without_metric_calibration_the_metric_columns_are_empty(scene):
    directory, _, white, frames, _, _, image_only = scene
    out = directory / "image_only.csv"
    result = _run("--calibration", image_only, "--white", white, frames[0], "-o", out)
    assert result.returncode == 0, result.stderr
    _, rows = _read(out)
    assert rows and all(r[2] == r[3] == r[4] == "" for r in rows)
    assert all(float(r[7]) > 1.0 for r in rows)


def test_bag_input_and_parallel_jobs_give_the_same_particles(scene):
    directory, _, white, frames, truths, calibration, _ = scene
    store = typestore()
    stamps = [1_000_000_000, 1_050_000_000]
    bag = directory / "frames_bag"
    messages = ((("/plen/image_raw", s, image_bag_message(store, cv2.imread(str(f), cv2.IMREAD_UNCHANGED), s,
                                                          "plen_camera_optical"))) for f, s in zip(frames, stamps))
    write_bag(bag, {"/plen/image_raw": "sensor_msgs/msg/Image"}, messages)
    from_bag = directory / "bag.csv"
    result = _run("--calibration", calibration, "--white", white, "--bag", bag, "--topic", "/plen/image_raw",
                  "-o", from_bag, "--jobs", 2)
    assert result.returncode == 0, result.stderr
    _, bag_rows = _read(from_bag)
    assert {int(r[1]) for r in bag_rows} == set(stamps)
    from_files = directory / "files.csv"
    assert _run("--calibration", calibration, "--white", white, *frames, "-o", from_files).returncode == 0
    _, file_rows = _read(from_files)
    assert [r[2:] for r in bag_rows] == [r[2:] for r in file_rows]


def test_bad_calibration_and_missing_white_stop_with_status_2(scene):
    directory, _, white, frames, _, calibration, _ = scene
    broken = directory / "broken.yaml"
    broken.write_text("sensor: {width_px: 512}\n")
    result = _run("--calibration", broken, "--white", white, frames[0], "-o", directory / "x.csv")
    assert result.returncode == 2 and str(broken) in result.stderr
    result = _run("--calibration", calibration, frames[0], "-o", directory / "y.csv")
    assert result.returncode == 2 and "--white" in result.stderr
    result = _run("--calibration", calibration, "--white", white, "--set", "peak_treshold=1", frames[0],
                  "-o", directory / "z.csv")
    assert result.returncode == 2 and "peak_treshold" in result.stderr
