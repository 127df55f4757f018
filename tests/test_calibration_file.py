"""Calibration file: exact round trip, docs/interfaces.md layout, merging, one clear error per kind of bad file."""
from __future__ import annotations

import copy
import os

import numpy as np
import pytest
import yaml

from plen_locate.calibration import (
    Calibration,
    CalibrationError,
    SensorSpec,
    load_calibration,
    save_calibration,
    update_calibration,
)
from plen_locate.camera import MetricModel, MicroLensArray
from plen_locate.presets import PRESETS

DESIGN_EXAMPLE = """\
sensor:    {width_px: 2048, height_px: 2048, pixel_size_mm: 0.0055}
microlens:                       # written by calibrate_mla
  origin_px: [1023.87, 1023.21]  # centre of a lens of type 0
  a1_px: [20.14, 11.626]         # nearest-neighbour lattice vectors, 60 degrees apart
  a2_px: [0, 23.254]
  radius_px: 11
  # the lens at origin + i*a1 + j*a2 has type (i + 2*j) mod 3
metric:                          # written by calibrate_metric
  focal_length_mm: 85.0
  focus_distance_mm: 624.82      # T_L
  mla_sensor_distance_mm: [0.334, 0.336, 0.347]   # per lens type
  x0_mm: 2.91
  y0_mm: 1.54
  k1: 5.54e-5
  k2: 5.83e-7
  d1: 4.81e-6
  d2: 1.52e-9
  dD: 3.88
"""


def write(tmp_path, text: str, name: str = "cal.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def example_dict() -> dict:
    return yaml.safe_load(DESIGN_EXAMPLE)


def dump(tmp_path, data) -> os.PathLike:
    return write(tmp_path, yaml.safe_dump(data, sort_keys=False))


def test_design_md_example_loads_with_its_values(tmp_path):
    cal = load_calibration(write(tmp_path, DESIGN_EXAMPLE))
    assert cal.sensor == SensorSpec(2048, 2048, 0.0055)
    np.testing.assert_array_equal(cal.microlens.a1_px, [20.14, 11.626])
    assert cal.microlens.radius_px == 11.0
    m = cal.metric
    assert (m.focal_length_mm, m.focus_distance_mm, m.k1, m.d2, m.dD) == (85.0, 624.82, 5.54e-5, 1.52e-9, 3.88)
    assert m.mla_sensor_distance_mm.tolist() == [0.334, 0.336, 0.347]
    assert (m.pixel_size_mm, m.sensor_width_px, m.sensor_height_px) == (0.0055, 2048, 2048)
    assert not m.magnifying_conjugate and cal.extra == {}


def test_yaml12_floats_without_a_dot_are_numbers(tmp_path):
    text = DESIGN_EXAMPLE.replace("k1: 5.54e-5", "k1: 1e-5").replace("d2: 1.52e-9", "d2: 2E-9")
    m = load_calibration(write(tmp_path, text)).metric
    assert (m.k1, m.d2) == (1e-5, 2e-9)


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_save_load_round_trip_is_exact(tmp_path, name):
    cal = copy.deepcopy(PRESETS[name].calibration)
    cal.extra = {"provenance": {"tool": "test", "frames": [1, 2, 3]}, "rms_px": np.float64(0.133)}
    path = tmp_path / "sub" / "cal.yaml"
    save_calibration(cal, path)
    back = load_calibration(path)
    assert back.sensor == cal.sensor and back.microlens == cal.microlens and back.metric == cal.metric
    assert back.extra == {"provenance": {"tool": "test", "frames": [1, 2, 3]}, "rms_px": 0.133}
    # any plain YAML 1.1 reader gets the same numbers (floats always carry a dot)
    plain = yaml.safe_load(path.read_text())
    assert plain["metric"]["k1"] == cal.metric.k1 and isinstance(plain["metric"]["d2"], float)
    assert list(plain) == ["sensor", "microlens", "metric", "provenance", "rms_px"]
    assert not list(tmp_path.joinpath("sub").glob(".cal.yaml.*"))  # no temporary left behind


def test_saved_layout_is_the_design_md_layout(tmp_path):
    path = tmp_path / "cal.yaml"
    save_calibration(load_calibration(write(tmp_path, DESIGN_EXAMPLE, "in.yaml")), path)
    lines = path.read_text().splitlines()
    assert lines[0] == "sensor: {width_px: 2048, height_px: 2048, pixel_size_mm: 0.0055}"
    keys = [line.split(":")[0] for line in lines if not line.lstrip().startswith("#")]
    assert keys == ["sensor", "microlens", "  origin_px", "  a1_px", "  a2_px", "  radius_px", "metric",
                    "  focal_length_mm", "  focus_distance_mm", "  mla_sensor_distance_mm", "  x0_mm", "  y0_mm",
                    "  k1", "  k2", "  d1", "  d2", "  dD"]
    assert "  mla_sensor_distance_mm: [0.334, 0.336, 0.347]" in lines
    assert "  k1: 5.54e-05" in lines


def test_image_space_only_file_is_valid_and_metric_merge_keeps_the_rest(tmp_path):
    data = example_dict()
    del data["metric"]
    data["mla_fit"] = {"residual_p95_px": 0.133}
    path = dump(tmp_path, data)
    cal = load_calibration(path)
    assert cal.metric is None and cal.microlens is not None
    metric = PRESETS["macro_f2.4"].metric
    written = update_calibration(path, metric=metric)
    back = load_calibration(path)
    assert back.metric == metric and back.microlens == cal.microlens
    assert back.extra == {"mla_fit": {"residual_p95_px": 0.133}} == written.extra
    # and the other way round: a new lattice keeps the metric section
    lattice = MicroLensArray([1000.0, 1001.0], [23.0, 0.0], [11.5, 19.9186], 11.0)
    update_calibration(path, microlens=lattice, extra={"note": "refit"})
    back = load_calibration(path)
    assert back.microlens == lattice and back.metric == metric
    assert back.extra == {"mla_fit": {"residual_p95_px": 0.133}, "note": "refit"}


def test_update_creates_a_file_and_checks_the_sensor(tmp_path):
    path = tmp_path / "new.yaml"
    with pytest.raises(CalibrationError, match="does not exist"):
        update_calibration(path, microlens=PRESETS["macro_f2.4"].microlens)
    update_calibration(path, metric=PRESETS["macro_f2.4"].metric)
    assert load_calibration(path).sensor == SensorSpec(2048, 2048, 0.0055)
    other = MetricModel(85.0, 624.82, [0.334, 0.336, 0.347], 0, 0, 0, 0, 0, 0, 0, 0.0055, 1024, 1024)
    with pytest.raises(CalibrationError, match=r"new\.yaml: metric model is for a 1024x1024"):
        update_calibration(path, metric=other)
    with pytest.raises(ValueError, match="1024x1024"):
        save_calibration(Calibration(SensorSpec(2048, 2048, 0.0055), metric=other), tmp_path / "x.yaml")


def test_magnifying_conjugate_round_trips_and_is_written_only_when_true(tmp_path):
    save_calibration(PRESETS["micro_f26"].calibration, tmp_path / "micro.yaml")
    assert "magnifying_conjugate: true" in (tmp_path / "micro.yaml").read_text()
    assert load_calibration(tmp_path / "micro.yaml").metric.magnifying_conjugate
    save_calibration(PRESETS["macro_f2.4"].calibration, tmp_path / "macro.yaml")
    assert "magnifying_conjugate" not in (tmp_path / "macro.yaml").read_text()


def _mutate(edit):
    data = example_dict()
    edit(data)
    return data


BAD_FILES = [
    # (id, text or data-edit, message fragment)
    ("empty", "", "is empty"),
    ("only-comments", "# nothing\n", "holds no data"),
    ("truncated", DESIGN_EXAMPLE[: DESIGN_EXAMPLE.index("[0.334") + 7], "not valid YAML"),
    ("not-a-mapping", "- 1\n- 2\n", "top level must be a mapping"),
    ("no-sensor", lambda d: d.pop("sensor"), "missing section 'sensor'"),
    ("sensor-not-mapping", lambda d: d.update(sensor=[2048, 2048]), "'sensor' must be a mapping"),
    ("missing-width", lambda d: d["sensor"].pop("width_px"), "missing key 'sensor.width_px'"),
    ("width-float", lambda d: d["sensor"].update(width_px=2048.5), "'sensor.width_px' must be an integer"),
    ("width-zero", lambda d: d["sensor"].update(width_px=0), "'sensor.width_px' = 0 is out of range"),
    ("pixel-um", lambda d: d["sensor"].update(pixel_size_mm=5.5), "wrong units.*millimetres.*use 0.0055"),
    ("pixel-m", lambda d: d["sensor"].update(pixel_size_mm=5.5e-6), "wrong units.*millimetres"),
    ("pixel-string", lambda d: d["sensor"].update(pixel_size_mm="5.5um"), "'sensor.pixel_size_mm' must be a number"),
    ("pixel-bool", lambda d: d["sensor"].update(pixel_size_mm=True), "'sensor.pixel_size_mm' must be a number"),
    ("pixel-nan", lambda d: d["sensor"].update(pixel_size_mm=float("nan")), "'sensor.pixel_size_mm' must be finite"),
    ("sensor-typo", lambda d: d["sensor"].update(pixel_size=0.0055), "unknown key.*sensor.pixel_size "),
    ("origin-short", lambda d: d["microlens"].update(origin_px=[1.0]), "'microlens.origin_px' must be a list of 2"),
    ("origin-inf", lambda d: d["microlens"].update(origin_px=[1.0, float("inf")]),
     r"'microlens.origin_px\[1\]' must be finite"),
    ("a1-string", lambda d: d["microlens"].update(a1_px=["a", 1]), r"'microlens.a1_px\[0\]' must be a number"),
    ("a2-parallel", lambda d: d["microlens"].update(a2_px=[40.28, 23.252]), "degrees apart"),
    ("a2-120deg", lambda d: d["microlens"].update(a2_px=[-20.14, 11.628]), "120.00 degrees apart"),
    ("pitch-mm", lambda d: d["microlens"].update(a1_px=[0.11, 0.06], a2_px=[0.0, 0.128]), r"\|microlens.a1_px\|"),
    ("radius-missing", lambda d: d["microlens"].pop("radius_px"), "missing key 'microlens.radius_px'"),
    ("radius-big", lambda d: d["microlens"].update(radius_px=30), "'microlens.radius_px' = 30.0 must be in"),
    ("radius-negative", lambda d: d["microlens"].update(radius_px=-1), "'microlens.radius_px'"),
    ("metric-missing-k2", lambda d: d["metric"].pop("k2"), "missing key 'metric.k2'"),
    ("focal-m", lambda d: d["metric"].update(focal_length_mm=0.085),
     "'metric.focal_length_mm' = 0.085 is out of range"),
    ("focus-below-4f", lambda d: d["metric"].update(focus_distance_mm=300.0), "at least 4 x focal_length_mm"),
    ("b-um", lambda d: d["metric"].update(mla_sensor_distance_mm=[334, 336, 347]),
     r"mla_sensor_distance_mm\[0\]' = 334.0 is out of range.*millimetres"),
    ("b-two", lambda d: d["metric"].update(mla_sensor_distance_mm=[0.3, 0.3]), "must be a list of 3"),
    ("x0-pixels", lambda d: d["metric"].update(x0_mm=529.0), "'metric.x0_mm' = 529.0 is out of range.*not pixels"),
    ("dD-null", lambda d: d["metric"].update(dD=None), "'metric.dD' must be a number"),
    ("dD-nan", lambda d: d["metric"].update(dD=float("nan")), "'metric.dD' must be finite"),
    ("metric-typo", lambda d: d["metric"].update(focal_length=85.0), "unknown key.*metric.focal_length "),
    ("magnifying-string", lambda d: d["metric"].update(magnifying_conjugate="yes please"),
     "'metric.magnifying_conjugate' must be true or false"),
    ("metric-list", lambda d: d.update(metric=[1, 2]), "'metric' must be a mapping"),
    # implausible against the optics (#19.3)
    ("duplicate-key", DESIGN_EXAMPLE.replace("  radius_px: 11\n", "  radius_px: 11\n  radius_px: 5\n"),
     "duplicate key 'radius_px' .lines 6 and 7.: which value"),
    ("origin-far", lambda d: d["microlens"].update(origin_px=[1e9, 1e9]),
     "'microlens.origin_px'.*far off the 2048x2048"),
    ("pitch-2.3", lambda d: d["microlens"].update(a1_px=[1.992, 1.15], a2_px=[0.0, 2.3], radius_px=1.1),
     r"\|microlens.a1_px\|' = 2.3.* out of range \[6.0"),
    ("pitch-huge", lambda d: (d["sensor"].update(width_px=100, height_px=100), d["metric"].update(x0_mm=0, y0_mm=0),
                              d["microlens"].update(origin_px=[50, 50], a1_px=[34.64, 20], a2_px=[0, 40])),
     "fewer than 3 lenses across"),
    ("b-tenth", lambda d: d["metric"].update(mla_sensor_distance_mm=[0.0334, 0.0336, 0.0347]),
     r"mla_sensor_distance_mm\[0\]' = 0.0334 mm is implausible.*f/0.261"),
]


@pytest.mark.parametrize("case", BAD_FILES, ids=[c[0] for c in BAD_FILES])
def test_bad_files_get_one_clear_error_naming_the_file_and_key(tmp_path, case):
    _, content, fragment = case
    if callable(content):
        path = dump(tmp_path, _mutate(content))
    else:
        path = write(tmp_path, content)
    with pytest.raises(CalibrationError, match=fragment) as info:
        load_calibration(path)
    assert str(info.value).startswith(f"{path}: ")


def test_unreadable_paths(tmp_path):
    missing = tmp_path / "missing.yaml"
    with pytest.raises(CalibrationError, match=r"missing\.yaml: cannot read calibration file"):
        load_calibration(missing)
    with pytest.raises(CalibrationError, match="cannot read"):
        load_calibration(tmp_path)  # a directory
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(b"\xff\xfe\x00\x81garbage")
    with pytest.raises(CalibrationError, match="binary.yaml"):
        load_calibration(binary)
