"""Refocus locator on RxLive-style inputs (thesis 3.2): file format, depth association, particles vs truth."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from etc_synthetic import particles_in_view, small_setup
from plen_driver.synth.rxlive import RefocusParams, refocus_outputs
from plen_locate.evaluation import match_to_truth
from plen_locate.refocus import RefocusConfig, RefocusInputError, RefocusLocator
from plen_locate.refocus.association import associate_depths, robust_median
from plen_locate.refocus.rxlive_io import (
    RxLiveFormatError,
    decode_depth,
    encode_depth,
    find_rxlive_sets,
    read_depth_file,
    read_rxlive_set,
    write_rxlive_set,
)


@pytest.fixture(scope="module")
def scene():
    setup = small_setup("macro_f2.4", size_px=512)
    rng = np.random.default_rng(2026)
    _, truth = setup.camera.render(particles_in_view(setup, 30, rng), rng)
    return setup, truth, refocus_outputs(setup.camera, truth, rng)


# ---- RxLive files -----------------------------------------------------------------------------
def test_depth_bytes_follow_the_documented_rgba_order():
    one = np.array([[1.0]], np.float32)  # IEEE 754: 0x3F800000
    assert encode_depth(one, "little")[0, 0].tolist() == [0x00, 0x00, 0x80, 0x3F]  # R = least significant byte
    assert encode_depth(one, "big")[0, 0].tolist() == [0x3F, 0x80, 0x00, 0x00]
    assert decode_depth(np.array([[[0x00, 0x00, 0x80, 0x3F]]], np.uint8))[0, 0] == 1.0
    with pytest.raises(ValueError, match="byte_order"):
        encode_depth(one, "middle")


@pytest.mark.parametrize("fmt, byte_order", [("png", "little"), ("tiff", "big")])
def test_export_set_round_trip_is_bit_exact(tmp_path, fmt, byte_order):
    rng = np.random.default_rng(3)
    focus = rng.integers(0, 65535, (21, 34), dtype=np.uint16)
    maps = rng.uniform(1.5, 12.0, (3, 21, 34)).astype(np.float32)
    maps[:, :4, :5] = 0.0
    maps[1, 7, 7] = np.nan
    paths = write_rxlive_set(tmp_path, "Image_0042", focus, maps, fmt=fmt, byte_order=byte_order,
                             lens_types=(2, 0, 1))
    assert paths[2].name == f"Image_0042_Depth_Far.{fmt}"
    export = read_rxlive_set(tmp_path, "Image_0042", byte_order=byte_order, lens_types=(2, 0, 1))
    assert np.array_equal(export.focus, focus)
    assert np.array_equal(export.depth_maps.view(np.uint32), maps.view(np.uint32))  # NaN payloads too
    # on disk: 4 x 8 bit, R holding the least (little) or most (big) significant byte
    bgra = cv2.imread(str(paths[0]), cv2.IMREAD_UNCHANGED)
    assert bgra.shape == (21, 34, 4) and bgra.dtype == np.uint8
    first = maps[0, 10, 10].astype("<f4").tobytes()
    assert bgra[10, 10, 2] == (first[0] if byte_order == "little" else first[3])
    assert find_rxlive_sets(tmp_path) == ["Image_0042"]


def test_one_channel_float_tiff_is_read_as_depth(tmp_path):
    depth = np.linspace(2.0, 9.0, 60, dtype=np.float32).reshape(6, 10)
    cv2.imwrite(str(tmp_path / "d.tiff"), depth)
    assert np.array_equal(read_depth_file(tmp_path / "d.tiff"), depth)


def test_bad_sets_are_refused_naming_the_file(tmp_path):
    focus = np.zeros((10, 12), np.uint8)
    write_rxlive_set(tmp_path, "a", focus, np.ones((3, 10, 12), np.float32))
    small = write_rxlive_set(tmp_path / "other", "b", np.zeros((8, 12), np.uint8), np.ones((3, 8, 12), np.float32))
    (tmp_path / "a_Depth_Mid.png").write_bytes(small[1].read_bytes())
    with pytest.raises(RxLiveFormatError, match="a_Depth_Mid.png: depth map is 12x8 px") as error:
        read_rxlive_set(tmp_path, "a")
    assert error.value.kind == "size"
    (tmp_path / "a_Depth_Mid.png").unlink()
    with pytest.raises(RxLiveFormatError, match="a_Depth_Mid.png: no such file") as error:
        read_rxlive_set(tmp_path, "a")
    assert error.value.kind == "missing"
    (tmp_path / "a_Depth_Mid.png").write_bytes(b"")
    with pytest.raises(RxLiveFormatError, match="empty file"):
        read_rxlive_set(tmp_path, "a")
    cv2.imwrite(str(tmp_path / "a_Depth_Mid.png"), np.zeros((10, 12), np.uint8))
    with pytest.raises(RxLiveFormatError, match="4 x 8-bit channels") as error:
        read_rxlive_set(tmp_path, "a")
    assert error.value.kind == "format"


# ---- depth association ----------------------------------------------------------------------
def test_robust_median_matches_the_iterated_rejection():
    rng = np.random.default_rng(11)
    values = rng.normal(5.0, 0.2, (200, 40))
    values[rng.random(values.shape) < 0.3] = np.nan
    wild = rng.random(values.shape) < 0.06
    values[wild] = rng.uniform(1.0, 12.0, wild.sum())
    values[0] = np.nan
    values[1] = 4.0  # all equal: nothing is rejected (the thesis's strict '<' would reject all)

    def reference(row):
        v = row[np.isfinite(row)]
        while v.size > 1:
            keep = np.abs(v - np.median(v)) <= 2.0 * np.std(v, ddof=1)
            if keep.all():
                break
            v = v[keep]
        return (np.median(v), v.size) if v.size else (np.nan, 0)

    median, count, _ = robust_median(values, 2.0, 100)
    expected = np.array([reference(r) for r in values])
    assert np.allclose(median, expected[:, 0], equal_nan=True) and np.array_equal(count, expected[:, 1])
    assert np.isnan(median[0]) and count[0] == 0 and median[1] == 4.0 and count[1] == 40
    # the outliers of the clean rows are gone: their medians sit at the true depth
    assert np.nanpercentile(np.abs(median[2:] - 5.0), 95) < 0.15


def test_shared_pixels_go_to_the_nearer_particle_and_outliers_are_rejected():
    maps = np.zeros((3, 64, 64), np.float32)
    yy, xx = np.mgrid[:64, :64]
    near = (xx - 24) ** 2 + (yy - 32) ** 2 <= 36
    far = (xx - 33) ** 2 + (yy - 32) ** 2 <= 36
    maps[0][far] = 3.0
    maps[0][near] = 7.0                                     # the nearer surface covers the overlap
    maps[0][30, 23] = 11.0                                  # an outlier inside the near circle
    maps[1][near] = 7.2
    centres = np.array([[24.0, 32.0], [33.0, 32.0], [50.0, 10.0]])
    result = associate_depths(centres, maps, radius_px=6.0, min_samples=5)
    assert result.virtual_depth[0, 0] == 7.0
    assert result.virtual_depth[1, 0] == 3.0                            # not pulled by the shared pixels
    assert result.virtual_depth[0, 1] == pytest.approx(7.2) and np.isnan(result.virtual_depth[1, 1])
    assert np.isnan(result.virtual_depth[2]).all() and (result.count[2] == 0).all()  # no depth there
    assert result.shared_pixels > 0
    # the shared pixels were given to particle 0: particle 1 keeps only its own
    own_far = far & ~near
    assert result.count[1, 0] == own_far.sum()
    assert result.count[0, 0] == near.sum() - 1  # all of its circle but the outlier


def test_too_few_samples_give_no_depth():
    maps = np.zeros((3, 32, 32), np.float32)
    maps[2, 10:12, 10:12] = 5.0  # 4 samples
    result = associate_depths(np.array([[10.5, 10.5]]), maps, 4.0, min_samples=5)
    assert np.isnan(result.virtual_depth).all()
    result = associate_depths(np.array([[10.5, 10.5]]), maps, 4.0, min_samples=4)
    assert result.virtual_depth[0, 2] == 5.0 and result.count[0, 2] == 4


# ---- the locator ----------------------------------------------------------------------------
def _score(table, truth, refocus):
    xyz = np.column_stack([table["x_mm"], table["y_mm"], table["z_mm"]])
    match = match_to_truth(xyz, truth.xyz_mm, 0.5, 3.0)
    error = xyz[match.detected] - truth.xyz_mm[match.truth]
    with_depth = refocus.truth.has_depth.any(axis=1)
    return len(match.truth) / with_depth.sum(), error, len(xyz) - len(match.detected)


def test_particles_against_ground_truth(scene):
    setup, truth, refocus = scene
    locator = RefocusLocator(setup.calibration)
    table = locator.locate(refocus.total_focus, refocus.depth_maps)
    located, error, ghosts = _score(table, truth, refocus)
    assert located >= 0.85 and ghosts <= 2
    assert np.percentile(np.abs(error[:, :2]), 95) < 0.05
    assert np.percentile(np.abs(error[:, 2]), 95) < 1.0
    assert set(np.unique(table["lens_type"])) <= {0, 1, 2, 255}
    assert (table["n_views"] >= RefocusConfig().min_depth_samples).all()
    # image-space columns agree with the truth's virtual points
    near = match_to_truth(np.column_stack([table["x_mm"], table["y_mm"], table["z_mm"]]), truth.xyz_mm, 0.5, 3.0)
    dx = table["x_px"][near.detected] - truth.x_px[near.truth, 0]
    assert np.percentile(np.abs(dx), 95) < 1.5


def test_reduced_output_scale_is_inferred(scene):
    setup, truth, _ = scene
    rng = np.random.default_rng(9)
    half = refocus_outputs(setup.camera, truth, rng, RefocusParams(scale=0.5))
    assert half.total_focus.shape == (256, 256)
    config = RefocusConfig(background_half_width_px=6, peak_half_width_px=4, centroid_radius_px=4.0,
                           depth_radius_px=4.0, min_depth_samples=4)
    table = RefocusLocator(setup.calibration, config).locate(half.total_focus, half.depth_maps)
    located, error, _ = _score(table, truth, half)
    assert located >= 0.8
    assert np.percentile(np.abs(error[:, :2]), 95) < 0.08


def test_bad_sets_are_refused_with_a_reason(scene):
    setup, _, refocus = scene
    locator = RefocusLocator(setup.calibration)
    maps = list(refocus.depth_maps)
    with pytest.raises(RefocusInputError, match=r"lens type\(s\) \[1\] missing") as error:
        locator.locate(refocus.total_focus, [maps[0], None, maps[2]])
    assert error.value.kind == "missing_map"
    with pytest.raises(RefocusInputError, match="lens type 2 is 100x512 px, its total-focus image 512x512") as error:
        locator.locate(refocus.total_focus, [maps[0], maps[1], maps[2][:, :100]])
    assert error.value.kind == "size_mismatch"
    with pytest.raises(RefocusInputError, match="not the 512x512 px sensor at one scale") as error:
        locator.locate(refocus.total_focus[:, :300], [m[:, :300] for m in maps])
    assert error.value.kind == "scale"
    with pytest.raises(RefocusInputError) as error:
        locator.locate(refocus.total_focus, [m.astype(np.int32) for m in maps])
    assert error.value.kind == "depth_format"
    with pytest.raises(ValueError, match="depth_radius_px"):
        RefocusConfig(depth_radius_px=0.0)
