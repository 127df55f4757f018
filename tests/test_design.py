"""Optics design calculator against its own algebra, the camera model and the thesis's numbers."""
from __future__ import annotations

import subprocess

import numpy as np
import pytest

from conftest import executable
from plen_locate.calibration import SensorSpec
from plen_locate.design import (
    R5_SENSOR_SIZE_MM,
    _crossing,
    _volume,
    design_camera,
    design_for_image_distance,
    focal_length_for_depth_of_field,
    main,
)
from plen_locate.presets import PRESETS

S = R5_SENSOR_SIZE_MM


def thesis_far_fov(metric) -> float:
    """F_MAX that the thesis's model (eq. 2 with Table 1) gives for a calibrated camera."""
    b_l = metric.main_lens_image_distance_mm
    return S * (metric.focus_distance_mm - b_l) / b_l


@pytest.mark.parametrize("f, fov", [(35.0, 20.0), (85.0, 60.0), (105.0, 6.0), (50.0, 11.264)])
def test_thesis_model_is_eq4_and_eq5(f, fov):
    r = design_camera(f, fov, 0.347, 7.5)
    assert r.main_lens_image_distance_mm == pytest.approx(f * (fov + S) / fov, rel=1e-13)  # eq. 5
    assert r.focus_distance_mm == pytest.approx(f * (fov + S) ** 2 / (fov * S), rel=1e-13)  # eq. 4
    assert r.field_of_view_max_mm == pytest.approx(fov, rel=1e-13)
    # thin lens (eq. 1) at both ends of the volume
    assert 1 / r.main_lens_image_distance_mm + 1 / r.far_object_distance_mm == pytest.approx(1 / f, rel=1e-12)
    assert 1 / r.near_image_distance_mm + 1 / r.near_object_distance_mm == pytest.approx(1 / f, rel=1e-12)
    assert r.near_image_distance_mm == pytest.approx(r.main_lens_image_distance_mm + 5.5 * 0.347, rel=1e-13)  # eq. 6
    assert r.magnifying == (fov < S)


def test_exact_model_matches_the_pinhole_through_the_real_sensor_position():
    for f, fov, b in ((85.0, 60.0, 0.347), (50.0, 30.0, 1.452), (105.0, 6.0, 2.02)):
        r = design_camera(f, fov, b, 7.5, model="exact")
        b_l = r.main_lens_image_distance_mm
        assert S * r.far_object_distance_mm / (b_l - b) == pytest.approx(fov, rel=1e-12)
        assert r.field_of_view_min_mm == pytest.approx(S * r.near_object_distance_mm / (b_l - b), rel=1e-12)
        # the thesis's simplification under-predicts the field of view of the same lens position
        simplified = design_for_image_distance(f, b_l, b, 7.5, model="thesis")
        assert simplified.field_of_view_max_mm < r.field_of_view_max_mm


@pytest.mark.parametrize("name", ["macro_f2.4", "micro_f26", "vortex"])
def test_design_reproduces_the_calibrated_focus_distance(name):
    """Eq. 4-5 and eq. 19 are two sides of one thin lens: the thesis tables must come back."""
    preset = PRESETS[name]
    metric = preset.metric
    r = design_camera(metric.focal_length_mm, thesis_far_fov(metric), float(np.max(metric.mla_sensor_distance_mm)),
                      preset.max_virtual_depth)
    assert r.focus_distance_mm == pytest.approx(metric.focus_distance_mm, rel=1e-12)
    assert r.main_lens_image_distance_mm == pytest.approx(metric.main_lens_image_distance_mm, rel=1e-12)
    assert r.magnifying == metric.magnifying_conjugate
    # the design's start-value model is the calibrated one without distortion: same far and near planes
    start = r.metric_model(SensorSpec(2048, 2048, 0.0055), metric.mla_sensor_distance_mm)
    cx, cy = start.principal_point_px
    b_type = int(np.argmax(metric.mla_sensor_distance_mm))
    assert start.image_to_object(cx, cy, 2.0, b_type)[2] == pytest.approx(r.far_object_distance_mm, rel=1e-12)
    assert start.image_to_object(cx, cy, preset.max_virtual_depth, b_type)[2] == pytest.approx(
        r.near_object_distance_mm, rel=1e-12)
    edge = start.image_to_object(np.array([cx - 1024.0, cx + 1024.0]), cy, 2.0, b_type)[0]
    assert np.ptp(edge) == pytest.approx(r.field_of_view_max_mm, rel=1e-12)


def test_thesis_macro_numbers():
    """Ch. 5: 85 mm lens, Table 6, 60 x 60 x 60 mm volume, 464.6 mm at v = 9.35 with B = 0.347 mm."""
    metric = PRESETS["macro_f2.4"].metric
    r = design_camera(85.0, thesis_far_fov(metric), 0.347, 9.35, mla_f_number=2.4)
    assert r.main_lens_image_distance_mm == pytest.approx(101.48, abs=0.005)
    assert abs(r.near_object_distance_mm - 464.6) < 1.0
    assert abs(r.depth_of_field_mm - 60.0) < 2.5 and abs(r.field_of_view_max_mm - 60.0) < 2.5
    assert r.aperture_diameter_mm == pytest.approx((r.main_lens_image_distance_mm - 2 * 0.347) / 2.4, rel=1e-13)
    assert 40.0 < r.aperture_diameter_mm < 44.0  # an 85 mm lens at about f/2: feasible


def test_thesis_micro_numbers():
    """Ch. 6: 105 mm lens, Table 9, an overall 6 x 6 x 2 mm field of view (v up to 7.5)."""
    metric = PRESETS["micro_f26"].metric
    r = design_camera(105.0, thesis_far_fov(metric), 2.02, 7.5, mla_f_number=26.0)
    assert r.magnifying and r.field_of_view_max_mm < 6.0
    assert abs(r.depth_of_field_mm - 2.0) < 0.5
    # asking for the stated 6 mm directly lands within 5 % of the calibrated T_L
    assert design_camera(105.0, 6.0, 2.02, 7.5).focus_distance_mm == pytest.approx(485.69, rel=0.05)


@pytest.mark.parametrize("f, window", [(35.0, (45, 65)), (50.0, (70, 90)), (85.0, (130, 150))])
def test_figure9_intersections_fall_in_the_thesis_zoom_windows(f, window):
    """Appendix A zooms Figure 9 (d-f) (B = 1.452 mm, v = 7.5) onto where D meets F_MIN and F_MAX."""
    b_l = np.linspace(f + 3.0, 180.0, 20001)
    c = _volume(f, b_l, 1.452, 7.5, S, "exact")
    for other in ("field_of_view_max_mm", "field_of_view_min_mm"):
        x = _crossing(b_l, c["depth_of_field_mm"], c[other])
        assert x is not None and window[0] < x < window[1], (other, x)


def test_focal_length_for_depth_of_field_inverts_the_design():
    fov, b, v = 58.09, 0.347, 9.35
    for model in ("thesis", "exact"):
        for f in (35.0, 85.0, 150.0):
            depth = design_camera(f, fov, b, v, model=model).depth_of_field_mm
            assert focal_length_for_depth_of_field(fov, depth, b, v, model=model) == pytest.approx(f, rel=1e-7)
    # the closed form agrees with the exact system's numerical root to within the models' difference
    assert focal_length_for_depth_of_field(fov, 58.7, b, v) == pytest.approx(85.0, abs=1.0)
    with pytest.raises(ValueError, match="no focal length"):
        focal_length_for_depth_of_field(fov, 500.0, b, v)


def test_bad_design_inputs_are_named():
    with pytest.raises(ValueError, match="max_virtual_depth"):
        design_camera(85.0, 60.0, 0.347, 1.5)
    with pytest.raises(ValueError, match="field_of_view_mm"):
        design_camera(85.0, -60.0, 0.347, 9.0)
    with pytest.raises(ValueError, match="must exceed the focal length"):
        design_for_image_distance(85.0, 80.0, 0.347, 9.0)
    with pytest.raises(ValueError, match="model"):
        design_camera(85.0, 60.0, 0.347, 9.0, model="paraxial")


def test_cli_prints_the_table_and_writes_the_plot(tmp_path, capsys):
    png = tmp_path / "fig.png"
    assert main(["--preset", "macro_f2.4", "--field-of-view-mm", "60", "--depth-of-field-mm", "58.7",
                 "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    expected = design_camera(85.0, 60.0, 0.347, 9.35, mla_f_number=2.4)
    assert f"{expected.focus_distance_mm:12.3f}" in out and f"{expected.aperture_diameter_mm:12.3f}" in out
    assert "T_L" in out and "F_MIN" in out and "focal length for D = 58.7 mm (thesis)" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    with pytest.raises(SystemExit) as info:
        main(["--field-of-view-mm", "60"])
    assert info.value.code == 2 and "--focal-length-mm" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--preset", "nope", "--field-of-view-mm", "60"])
    assert "macro_f2.4" in capsys.readouterr().err
    assert main(["--focal-length-mm", "85", "--field-of-view-mm", "60", "--mla-sensor-distance-mm", "0.35",
                 "--max-virtual-depth", "1"]) == 2
    assert "max_virtual_depth" in capsys.readouterr().err


def test_installed_design_executable_runs():
    result = subprocess.run([executable("plen_locate", "design"), "--focal-length-mm", "50", "--field-of-view-mm",
                             "30", "--mla-sensor-distance-mm", "1.452", "--max-virtual-depth", "7.5",
                             "--model", "exact"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    expected = design_camera(50.0, 30.0, 1.452, 7.5, model="exact")
    assert f"{expected.depth_of_field_mm:12.3f}" in result.stdout
