"""plen's own depth maps and total focus from raw frames, correlation links, and the refocus methods of locate."""
from __future__ import annotations

import csv
import subprocess

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from conftest import executable
from etc_synthetic import particles_in_view, small_setup
from plen_driver.synth.rxlive import refocus_outputs
from plen_locate.calibration import save_calibration
from plen_locate.etc.detection import find_peaks
from plen_locate.evaluation import locatable, match_to_truth
from plen_locate.refocus import CorrelationEtcConfig, RawDepthConfig
from plen_locate.refocus.correlation import correlate_candidates, mutual_best
from plen_locate.refocus.etc_correlation import CorrelationEtcLocator
from plen_locate.refocus.raw_depth import RawDepthEstimator, RawRefocusLocator
from plen_locate.refocus.rxlive_io import write_rxlive_set


@pytest.fixture(scope="module")
def scene():
    setup = small_setup("macro_f2.4", size_px=512)
    rng = np.random.default_rng(808)
    white = setup.camera.render_white(rng)
    frames = [setup.camera.render(particles_in_view(setup, 30, rng), rng, frame_index=k) for k in range(2)]
    return setup, white, frames


def _images_with_truth(estimator, image, truth):
    """The estimator's particle images, and the truth micro-image each one shows (-1: none within 1.5 px)."""
    corrected, peaks, lens, xy = estimator.particle_images(image)
    micro = truth.micro_images
    distance, row = cKDTree(np.column_stack([micro.x_px, micro.y_px])).query(peaks.astype(float))
    return corrected, peaks, lens, np.where(distance < 1.5, row, -1), xy


def test_correlation_displacements_against_truth_and_cut_images(scene):
    setup, white, frames = scene
    estimator = RawDepthEstimator(setup.calibration, white)
    image, truth = frames[0]
    corrected, peaks, lens, row, xy = _images_with_truth(estimator, image, truth)
    links = correlate_candidates(corrected, estimator.type_map, peaks, lens, estimator.graph, 2, 1.5, 1.6, 14.0,
                                 guide_xy_px=xy, min_correlation=0.8)
    links = mutual_best(links, len(peaks), 0.8, 0.6, 12, 1.6, 14.0, 0.04)
    micro = truth.micro_images
    a, b = row[links.first], row[links.second]
    same = (a >= 0) & (b >= 0)
    same &= micro.particle_index[np.maximum(a, 0)] == micro.particle_index[np.maximum(b, 0)]
    assert same.mean() > 0.85 and same.sum() > 100
    a, b = a[same], b[same]
    exact = np.column_stack([micro.x_px[b] - micro.x_px[a], micro.y_px[b] - micro.y_px[a]])
    error = np.hypot(*(links.displacement_px[same] - exact).T)
    by_centroids = np.hypot(*((xy[links.second] - xy[links.first])[same] - exact).T)
    assert np.median(error) < 0.12
    cut = micro.cut[a] | micro.cut[b]
    assert cut.sum() > 20
    # where the aperture cuts a particle image the masked correlation beats the centroids
    assert np.median(error[cut]) < 0.7 * np.median(by_centroids[cut])
    v = links.virtual_depth[same]
    v_true = truth.virtual_depth[micro.particle_index[a], micro.lens_type[a]]
    assert np.median(np.abs(v - v_true) / v_true) < 0.02


def test_depth_maps_and_total_focus_against_truth(scene):
    setup, white, frames = scene
    estimator = RawDepthEstimator(setup.calibration, white)
    image, truth = frames[0]
    out = estimator.estimate(image)
    assert out.total_focus.shape == image.shape and out.depth_maps.shape == (3,) + image.shape
    assert (out.weight_maps[out.depth_maps > 0] > 0).all() and (out.weight_maps[out.depth_maps == 0] == 0).all()
    # a lens type far from its focus depth gives no depth (its micro-images are too blurred to
    # correlate), as RxLive's maps: every particle has a depth in some map, and the depths are right
    found = written = good = 0
    seen = locatable(truth.n_views)
    for k in np.flatnonzero(seen):
        values = []
        for t in range(3):
            x, y = int(round(truth.x_px[k, t])), int(round(truth.y_px[k, t]))
            depth = out.depth_maps[t, y, x] if (0 <= x < 512 and 0 <= y < 512) else 0.0
            if depth > 0:
                values.append(abs(depth - truth.virtual_depth[k, t]) / truth.virtual_depth[k, t])
        found += bool(values)
        written += len(values)
        good += sum(v < 0.03 for v in values)
    assert found >= 0.9 * seen.sum() and good >= 0.85 * written, (found, seen.sum(), good, written)
    # refocused particles: a bright spot at the true virtual point of most of them
    peaks = find_peaks(cv2.GaussianBlur(out.total_focus, (0, 0), 1.5), 0.05, 4, 5).astype(float)
    distance, _ = cKDTree(peaks).query(np.column_stack([truth.x_px[:, 1], truth.y_px[:, 1]]))
    assert (distance[seen] < 2.0).mean() >= 0.8
    assert estimator.last_counts["groups"] > 0 and set(estimator.last_timing_ms) == {
        "images", "correlation", "groups", "depth_maps", "render"}


def test_reused_outputs_equal_fresh_ones(scene):
    setup, white, frames = scene
    fresh = RawDepthEstimator(setup.calibration, white)
    reused = RawDepthEstimator(setup.calibration, white, reuse_outputs=True)
    reused.estimate(frames[0][0])  # leaves its writes behind, which the next frame must clear
    a, b = fresh.estimate(frames[1][0]), reused.estimate(frames[1][0])
    for name in ("total_focus", "depth_maps", "weight_maps"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def _score(table, truth):
    xyz = np.column_stack([table["x_mm"], table["y_mm"], table["z_mm"]])
    match = match_to_truth(xyz, truth.xyz_mm, 0.5, 3.0)
    counted = locatable(truth.n_views)
    error = xyz[match.detected] - truth.xyz_mm[match.truth]
    return counted[match.truth].sum() / counted.sum(), (len(xyz) - len(match.detected)) / max(len(xyz), 1), error


@pytest.mark.parametrize("method", ["refocus-raw", "etc-correlation"])
def test_raw_methods_against_ground_truth(scene, method):
    setup, white, frames = scene
    if method == "refocus-raw":
        locator = RawRefocusLocator(setup.calibration, white)
    else:
        locator = CorrelationEtcLocator(setup.calibration, white)
    located, ghosts, errors = [], [], []
    for image, truth in frames:
        fraction, ghost, error = _score(locator.locate(image), truth)
        located.append(fraction)
        ghosts.append(ghost)
        errors.append(error)
    errors = np.concatenate(errors)
    assert min(located) >= 0.8 and max(ghosts) <= 0.1, (located, ghosts)
    assert np.percentile(np.abs(errors[:, :2]), 95) < 0.08
    assert np.percentile(np.abs(errors[:, 2]), 95) < 1.5
    with pytest.raises(ValueError, match="frame is 100x512 px"):
        locator.locate(frames[0][0][:, :100])


def test_bad_settings_are_named():
    with pytest.raises(ValueError, match="RawDepthConfig.min_correlation"):
        RawDepthConfig(min_correlation=2.0)
    with pytest.raises(ValueError, match="virtual_depth_min"):
        RawDepthConfig(virtual_depth_min=20.0)
    with pytest.raises(ValueError, match="link_sigma_px"):
        CorrelationEtcConfig(link_sigma_px=0.0)


def _csv_xyz(path, frame):
    with open(path, newline="") as stream:
        rows = [r for r in csv.DictReader(stream) if int(r["frame"]) == frame]
    return np.array([[float(r["x_mm"]), float(r["y_mm"]), float(r["z_mm"])] for r in rows])


def test_locate_cli_runs_the_refocus_methods(scene, tmp_path):
    setup, white, frames = scene
    calibration = tmp_path / "camera.yaml"
    save_calibration(setup.calibration, calibration)
    cv2.imwrite(str(tmp_path / "white.png"), white)
    rng = np.random.default_rng(4)
    raw_files = []
    for k, (image, truth) in enumerate(frames):
        raw_files.append(tmp_path / f"raw{k}.png")
        cv2.imwrite(str(raw_files[-1]), image)
        refocus = refocus_outputs(setup.camera, truth, rng)
        write_rxlive_set(tmp_path / "exports", f"Image_{k:04d}", refocus.total_focus, refocus.depth_maps)
    (tmp_path / "exports" / "Image_0002_Focus_Depth.png").write_bytes(b"")
    locate = executable("plen_locate", "locate")
    runs = {
        "refocus": [str(tmp_path / "exports")],
        "refocus-raw": ["--white", str(tmp_path / "white.png"), *map(str, raw_files)],
        "etc-correlation": ["--white", str(tmp_path / "white.png"), *map(str, raw_files)],
    }
    for method, args in runs.items():
        out = tmp_path / f"{method}.csv"
        result = subprocess.run([locate, "--quiet", "--calibration", str(calibration), "--method", method, *args,
                                 "-o", str(out)], capture_output=True, text=True, timeout=180)
        if method == "refocus":
            assert result.returncode == 1 and "Image_0002_Focus_Depth.png: empty file" in result.stderr, result.stderr
        else:
            assert result.returncode == 0, result.stderr
        for k, (_, truth) in enumerate(frames):
            match = match_to_truth(_csv_xyz(out, k), truth.xyz_mm, 0.5, 3.0)
            assert len(match.truth) >= 0.7 * locatable(truth.n_views).sum(), method
    result = subprocess.run([locate, "--quiet", "--calibration", str(calibration), "--method", "refocus-raw",
                             "--white", str(tmp_path / "white.png"), "--raw-depth-set", "patch_radius=3",
                             str(raw_files[0]), "-o", str(tmp_path / "x.csv")], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 2
    assert "unknown RawDepthConfig setting 'patch_radius' (did you mean patch_radius_px?)" in result.stderr
