"""Import of RxLive RayCalibData files (tests/data/raytrix) into our calibration file."""
from __future__ import annotations

import math
import xml.etree.ElementTree as ElementTree
from pathlib import Path

import numpy as np
import pytest

from plen_locate.calibrate_mla_cli import main as calibrate_mla_main
from plen_locate.calibration import load_calibration
from plen_locate.camera import MicroLensArray
from plen_locate.raytrix_calibration import RaytrixCalibrationError, read_raytrix_calibration

DATA = Path(__file__).parent / "data" / "raytrix"
FILES = sorted(DATA.glob("*.xml"))
SENSOR = (6576, 4384)


def _stated(path: Path) -> dict:
    """The numbers as the XML states them, read without our reader."""
    root = ElementTree.parse(path).getroot()

    def pair(element, keys=("x", "y")):
        return [float(element.find(k).text) for k in keys]

    return {
        "diameter": float(root.find("diameter").text),
        "rotation": float(root.find("rotation").text),
        "border": float(root.find("lens_border").text),
        "offset": pair(root.find("offset")),
        "types": {int(t.get("id")): (pair(t.find("offset")), pair(t.find("depth_range"), ("min", "max")))
                  for t in root.findall("lens_type")},
        "distortion": [float(v) for v in root.find("distortion/parameter").text.split(";")
                       if int(root.find("distortion/parameter").get("count")) > 0],
    }


def _type_of_position(microlens: MicroLensArray, xy) -> int:
    ij = np.rint(np.linalg.solve(microlens.basis, np.asarray(xy) - microlens.origin_px)).astype(int)
    return int((ij[0] + 2 * ij[1]) % 3)


def test_four_samples_are_found():
    """The samples this test file covers are there."""
    assert [p.name for p in FILES] == ["R29_Cards2_Processed.xml", "R29_Specular_Processed.xml",
                                       "R42_sc2_klein.xml", "tree_Calibration.xml"]


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_each_file_imports_to_the_lattice_it_states(path):
    """Pitch, rotation, usable radius, origin and lens types follow the stated values."""
    stated = _stated(path)
    raytrix = read_raytrix_calibration(path)
    assert raytrix.diameter_px == stated["diameter"]
    assert raytrix.rotation_rad == stated["rotation"]
    assert [t.depth_range for t in raytrix.lens_types] == [tuple(stated["types"][i][1]) for i in range(3)]
    assert list(raytrix.distortion_parameters) == stated["distortion"]
    m = raytrix.microlens(*SENSOR)
    d = stated["diameter"]
    assert np.linalg.norm(m.a1_px) == pytest.approx(d, rel=1e-9)
    assert np.linalg.norm(m.a2_px) == pytest.approx(d, rel=1e-9)
    cos = float(np.dot(m.a1_px, m.a2_px)) / d**2
    assert math.degrees(math.acos(cos)) == pytest.approx(60.0, abs=1e-3)
    assert m.radius_px == pytest.approx(d / 2 - stated["border"])
    centre = np.array([(SENSOR[0] - 1) / 2 + stated["offset"][0], (SENSOR[1] - 1) / 2 - stated["offset"][1]])
    # every sample has type 0 at lens (0, 0): our origin is the file's offset (y up) from the sensor centre
    np.testing.assert_allclose(m.origin_px, centre, atol=1e-9)
    # the rows turn by the stated rotation, modulo the hexagonal 60 degrees, counter-clockwise on screen (y up)
    row_angle = -math.atan2(m.a1_px[1], m.a1_px[0])
    assert (row_angle - stated["rotation"] + math.pi / 6) % (math.pi / 3) - math.pi / 6 == pytest.approx(0, abs=1e-7)
    for type_id, (offset, _) in stated["types"].items():
        position = centre + d * np.array([offset[0], -offset[1]])
        assert _type_of_position(m, position) == type_id


def test_orientations_of_the_samples():
    """R42: rows along x; tree: rotated 90 degrees, rows along y; R29: turned by 2.5e-5 rad."""
    r42 = read_raytrix_calibration(DATA / "R42_sc2_klein.xml").microlens(*SENSOR)
    assert abs(r42.a1_px[1]) < 1e-9 and r42.a1_px[0] > 0
    tree = read_raytrix_calibration(DATA / "tree_Calibration.xml").microlens(*SENSOR)
    assert abs(tree.a1_px[0]) < 1e-5 * np.linalg.norm(tree.a1_px)
    r29 = read_raytrix_calibration(DATA / "R29_Cards2_Processed.xml").microlens(*SENSOR)
    # counter-clockwise on screen: y down, so minus the pixel angle of its rows (a1 points along -x)
    assert -math.atan2(-r29.a1_px[1], -r29.a1_px[0]) == pytest.approx(2.54233651836e-05, abs=1e-9)


def test_cli_writes_a_valid_calibration_with_the_raytrix_values(tmp_path, capsys):
    """calibrate_mla --from-raytrix writes the microlens section and keeps the file's values as read."""
    out = tmp_path / "camera.yaml"
    xml = DATA / "R29_Cards2_Processed.xml"
    assert calibrate_mla_main(["--from-raytrix", str(xml), "-o", str(out), "--sensor-size", *map(str, SENSOR)]) == 0
    cal = load_calibration(out)
    assert cal.microlens == read_raytrix_calibration(xml).microlens(*SENSOR)
    assert (cal.sensor.width_px, cal.sensor.height_px) == SENSOR
    section = cal.extra["raytrix_calibration"]
    assert section["tcp_virtual_depth"] == pytest.approx(2.11002731323)
    assert section["distortion"]["function"] == "Brown"
    assert section["lens_types"][2]["depth_range_virtual_depth"] == [pytest.approx(3.79999995232), 100.0]
    # a second import onto the existing file takes its sensor
    assert calibrate_mla_main(["--from-raytrix", str(DATA / "R29_Specular_Processed.xml"), "-o", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out


def test_cli_needs_a_sensor_size_for_a_new_file(tmp_path, capsys):
    """Without --sensor-size and without an existing file the import stops with one message."""
    out = tmp_path / "camera.yaml"
    assert calibrate_mla_main(["--from-raytrix", str(DATA / "R42_sc2_klein.xml"), "-o", str(out)]) == 2
    assert "--sensor-size" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("text, problem", [
    ("not xml at all", "cannot read as XML"),
    ("<Other/>", "not <RayCalibData>"),
    ("<RayCalibData><offset><x>1</x><y>2</y></offset></RayCalibData>", "no <diameter>"),
    ("<RayCalibData><diameter>abc</diameter></RayCalibData>", "not a number"),
])
def test_bad_files_are_refused_naming_the_file(tmp_path, capsys, text, problem):
    """A broken file gives exit status 2 and one message with its path and the problem."""
    path = tmp_path / "broken.xml"
    path.write_text(text)
    with pytest.raises(RaytrixCalibrationError, match=problem):
        read_raytrix_calibration(path)
    assert calibrate_mla_main(["--from-raytrix", str(path), "-o", str(tmp_path / "c.yaml"),
                               "--sensor-size", "100", "100"]) == 2
    assert str(path) in capsys.readouterr().err


def test_bases_that_are_not_hexagonal_are_refused(tmp_path):
    """lens_base_y at 90 degrees to lens_base_x is not a hexagonal grid."""
    text = (DATA / "R42_sc2_klein.xml").read_text().replace(
        "<x>0.500000000000</x>\n    <y>-0.866025388241</y>", "<x>0.0</x>\n    <y>-1.0</y>")
    path = tmp_path / "square.xml"
    path.write_text(text)
    with pytest.raises(RaytrixCalibrationError, match="not 60"):
        read_raytrix_calibration(path)


def _first_shell(image: np.ndarray, min_lag_px: float = 15.0, max_lag_px: float = 45.0) -> np.ndarray:
    """The six strongest autocorrelation peaks between the lags given, sub-pixel ([dx, dy] px)."""
    from scipy.ndimage import maximum_filter

    signal = image.astype(np.float64) - image.mean()
    h, w = signal.shape
    spectrum = np.fft.rfft2(signal, s=(2 * h, 2 * w))
    correlation = np.fft.fftshift(np.fft.irfft2(np.abs(spectrum) ** 2, s=(2 * h, 2 * w)))
    yy, xx = np.mgrid[:2 * h, :2 * w]
    lag = np.hypot(xx - w, yy - h)
    peaks = (correlation == maximum_filter(correlation, size=9)) & (lag > min_lag_px) & (lag < max_lag_px)
    ys, xs = np.nonzero(peaks)
    strongest = np.argsort(correlation[ys, xs])[::-1][:6]
    shell = []
    for y, x in zip(ys[strongest], xs[strongest]):
        left, mid, right = correlation[y, x - 1:x + 2]
        up, _, down = correlation[y - 1:y + 2, x]
        dx = 0.5 * (left - right) / (left - 2 * mid + right)
        dy = 0.5 * (up - down) / (up - 2 * mid + down)
        shell.append([x + dx - w, y + dy - h])
    return np.array(shell)


def test_r42_raw_crop_shows_the_imported_orientation_not_its_pitch():
    """The scene frame's six-fold pattern lies along the imported R42 lattice's directions.

    Its radius (30.0 px) is not the stated diameter (34.86 px): in a scene frame the pattern is the
    scene repeated by neighbouring micro-images, shifted by the disparity (docs/raytrix.md).
    """
    import cv2

    image = cv2.imread(str(DATA / "R42_sc2_klein_grey_480.png"), cv2.IMREAD_UNCHANGED)
    shell = _first_shell(image)
    angles = np.arctan2(shell[:, 1], shell[:, 0])
    measured = np.angle(np.mean(np.exp(6j * angles))) / 6.0
    lattice = read_raytrix_calibration(DATA / "R42_sc2_klein.xml").microlens(7716, 5364)
    imported = math.atan2(lattice.a1_px[1], lattice.a1_px[0])
    difference = (measured - imported + math.pi / 6) % (math.pi / 3) - math.pi / 6
    assert abs(math.degrees(difference)) < 0.5
    # all six at one radius: a regular hexagonal pattern, as the file's single diameter says
    radius = np.hypot(*shell.T)
    assert radius.std() < 0.02 * radius.mean()
    assert radius.mean() == pytest.approx(30.0, abs=0.5)


def test_type_1_against_lens_base_y_swaps_our_vectors(tmp_path):
    """Type offsets swapped (type 1 at -lens_base_x): our a1 still points to a type-1 lens."""
    text = (DATA / "R42_sc2_klein.xml").read_text()
    one = "<lens_type id=\"1\">\n    <offset units=\"lens\">\n      <x>1.000000000000</x>"
    two = "<lens_type id=\"2\">\n    <offset units=\"lens\">\n      <x>-1.000000000000</x>"
    assert one in text and two in text
    text = text.replace(one, one.replace("<x>1.0", "<x>-1.0")).replace(two, two.replace("<x>-1.0", "<x>1.0"))
    path = tmp_path / "swapped.xml"
    path.write_text(text)
    m = read_raytrix_calibration(path).microlens(*SENSOR)
    d = 2.0 * (m.radius_px + 1.0)  # diameter = 2 (radius + border), border 1 px
    np.testing.assert_allclose(m.a1_px, [0.5 * d, 0.5 * math.sqrt(3.0) * d], atol=1e-6)  # swapped: along base_y
    assert _type_of_position(m, m.origin_px + [-d, 0.0]) == 1
    assert _type_of_position(m, m.origin_px + [d, 0.0]) == 2
    assert _type_of_position(m, m.origin_px + m.a1_px) == 1
