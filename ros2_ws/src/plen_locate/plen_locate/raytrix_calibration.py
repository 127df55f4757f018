"""Import of Raytrix RxLive micro-lens calibration files (``RayCalibData`` XML).

Every assumption about the format is listed in docs/raytrix.md; in short:

* Pixel frame of the file: origin at the sensor centre ``((W - 1) / 2, (H - 1) / 2)``, x right,
  **y up**; ``offset`` is the centre of the lens of index (0, 0) in that frame (px).
* ``diameter`` (px) is the lens pitch (neighbouring micro-images touch); ``lens_border`` (px)
  is the rim left out, so the usable radius is ``diameter / 2 - lens_border``.
* ``lens_base_x``, ``lens_base_y`` (lens units) are the two nearest-neighbour directions in
  that frame; they carry the grid's orientation rounded to its 60 degree symmetry, and
  ``rotation`` (rad, counter-clockwise on screen) the exact angle: the part of ``rotation``
  not yet in ``lens_base_x`` (reduced to (-30, 30] degrees) turns both bases.
* ``lens_type`` ``id`` t has its ``offset`` (lens units, same frame) from the lens (0, 0); its
  ``depth_range`` is in virtual depth. Raytrix type t becomes our type t (type 0: the lowest
  virtual depths, the far field), which fixes our origin and the order of (a1, a2).
* ``tcp``, ``sub_grid_base`` and the ``distortion`` block are kept verbatim in the calibration
  file's ``raytrix_calibration`` section; the distortion is not applied to the lattice.
"""
from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ElementTree
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plen_locate.camera import N_LENS_TYPES, MicroLensArray

#: how far (lens units) a base vector may be from unit length, or a type offset from a lattice step
LENS_UNIT_TOLERANCE = 1e-3
#: how far (degrees) the two bases may be from 60 degrees apart
BASE_ANGLE_TOLERANCE_DEG = 0.1


class RaytrixCalibrationError(ValueError):
    """A RayCalibData file that cannot be imported; the message starts with the path."""


@dataclass(frozen=True)
class RaytrixLensType:
    """One lens type of the file: offset from lens (0, 0) in lens units [x, y up], virtual-depth range."""

    type_id: int
    offset_lens: tuple[float, float]
    depth_range: tuple[float, float]


@dataclass(frozen=True)
class RaytrixCalibration:
    """The values of a RayCalibData file, as stated there (Raytrix frame: sensor centre, y up)."""

    offset_px: tuple[float, float]
    diameter_px: float
    rotation_rad: float
    lens_border_px: float
    tcp_virtual_depth: float | None
    lens_base_x: tuple[float, float]
    lens_base_y: tuple[float, float]
    sub_grid_base: tuple[float, float] | None
    distortion_function: str | None
    distortion_parameters: tuple[float, ...]
    distortion_offset_px: tuple[float, float] | None
    lens_types: tuple[RaytrixLensType, ...]

    def microlens(self, width_px: int, height_px: int) -> MicroLensArray:
        """The lattice in our pixel frame ([x, y], y down, origin at the top-left pixel's centre).

        Parameters
        ----------
        width_px, height_px : int
            Sensor size (px) the file belongs to; the file's offset is relative to its centre.
        """
        base_x, base_y = np.array(self.lens_base_x), np.array(self.lens_base_y)
        base_angle = math.atan2(base_x[1], base_x[0])
        fine = (self.rotation_rad - base_angle + math.pi / 6) % (math.pi / 3) - math.pi / 6
        turn = np.array([[math.cos(fine), -math.sin(fine)], [math.sin(fine), math.cos(fine)]])
        flip = np.array([1.0, -1.0])
        a1 = self.diameter_px * flip * (turn @ (base_x / np.linalg.norm(base_x)))
        a2 = self.diameter_px * flip * (turn @ (base_y / np.linalg.norm(base_y)))
        centre = np.array([(width_px - 1) / 2.0, (height_px - 1) / 2.0]) + flip * np.array(self.offset_px)
        steps = self._type_steps()
        origin = centre + steps[0] @ np.column_stack([a1, a2]).T
        relative = np.mod(steps[:, 0] + 2 * steps[:, 1] - (steps[0, 0] + 2 * steps[0, 1]), N_LENS_TYPES)
        if relative[1] == 2:
            # type 1 sits at origin + a2: swap the vectors, which maps class c to 2c (mod 3)
            a1, a2 = a2, a1
        return MicroLensArray(origin, a1, a2, self.diameter_px / 2.0 - self.lens_border_px)

    def _type_steps(self) -> np.ndarray:
        """Integer lattice steps (along lens_base_x, lens_base_y) of lens types 0, 1, 2 from lens (0, 0)."""
        basis = np.column_stack([self.lens_base_x, self.lens_base_y])
        steps = []
        for lens_type in self.lens_types[:N_LENS_TYPES]:
            step = np.linalg.solve(basis, np.array(lens_type.offset_lens))
            steps.append(np.rint(step).astype(np.int64))
        steps = np.array(steps)
        classes = np.mod(steps[:, 0] + 2 * steps[:, 1], N_LENS_TYPES)
        if len(set(classes.tolist())) != N_LENS_TYPES:
            raise ValueError(f"lens type offsets {[t.offset_lens for t in self.lens_types]} do not put the "
                             "three types on the three interlaced sub-lattices")
        return steps

    def report(self) -> dict:
        """Plain values for the calibration file's ``raytrix_calibration`` section (units in the names)."""
        return {
            "offset_px": list(self.offset_px),
            "diameter_px": self.diameter_px,
            "rotation_rad": self.rotation_rad,
            "lens_border_px": self.lens_border_px,
            "tcp_virtual_depth": self.tcp_virtual_depth,
            "lens_base_x": list(self.lens_base_x),
            "lens_base_y": list(self.lens_base_y),
            "sub_grid_base": None if self.sub_grid_base is None else list(self.sub_grid_base),
            "distortion": {"function": self.distortion_function, "parameters": list(self.distortion_parameters),
                           "offset_px": None if self.distortion_offset_px is None
                           else list(self.distortion_offset_px)},
            "lens_types": [{"id": t.type_id, "offset_lens": list(t.offset_lens),
                            "depth_range_virtual_depth": list(t.depth_range)} for t in self.lens_types],
            "frame": "RayCalibData: origin at the sensor centre, y up (docs/raytrix.md)",
        }


class _Reader:
    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, what: str) -> RaytrixCalibrationError:
        return RaytrixCalibrationError(f"{self.path}: {what}")

    def number(self, parent: ElementTree.Element, tag: str, where: str, required: bool = True) -> float | None:
        element = parent.find(tag)
        if element is None:
            if required:
                raise self.fail(f"no <{tag}> in <{where}>")
            return None
        try:
            value = float((element.text or "").strip())
        except ValueError:
            raise self.fail(f"<{where}/{tag}> is '{element.text}', not a number") from None
        if not math.isfinite(value):
            raise self.fail(f"<{where}/{tag}> is {value}")
        return value

    def integer(self, text: str, where: str) -> int:
        try:
            return int(text)
        except ValueError:
            raise self.fail(f"{where} is '{text}', not an integer") from None

    def pair(self, parent: ElementTree.Element, tag: str, keys: tuple[str, str], where: str,
             required: bool = True) -> tuple[float, float] | None:
        element = parent.find(tag)
        if element is None:
            if required:
                raise self.fail(f"no <{tag}> in <{where}>")
            return None
        return tuple(self.number(element, key, f"{where}/{tag}") for key in keys)


def read_raytrix_calibration(path: str | os.PathLike) -> RaytrixCalibration:
    """Read a ``RayCalibData`` XML file (RxLive micro-lens calibration).

    Raises
    ------
    RaytrixCalibrationError
        Unreadable or not RayCalibData, a missing or non-numeric value, bases that are not
        unit vectors 60 degrees apart, or lens types off the lattice.
    """
    path = Path(path)
    read = _Reader(path)
    try:
        root = ElementTree.parse(path).getroot()
    except (OSError, ElementTree.ParseError) as error:
        raise read.fail(f"cannot read as XML ({error})") from None
    if root.tag != "RayCalibData":
        raise read.fail(f"root element is <{root.tag}>, not <RayCalibData>")
    xy = ("x", "y")
    diameter = read.number(root, "diameter", "RayCalibData")
    if diameter <= 0:
        raise read.fail(f"<diameter> is {diameter} px; it must be positive")
    lens_border = read.number(root, "lens_border", "RayCalibData", required=False) or 0.0
    if not 0 <= lens_border < diameter / 2:
        raise read.fail(f"<lens_border> is {lens_border} px; it must be in [0, diameter / 2)")
    base_x = read.pair(root, "lens_base_x", xy, "RayCalibData")
    base_y = read.pair(root, "lens_base_y", xy, "RayCalibData")
    for name, base in (("lens_base_x", base_x), ("lens_base_y", base_y)):
        if abs(math.hypot(*base) - 1.0) > LENS_UNIT_TOLERANCE:
            raise read.fail(f"<{name}> {list(base)} is not a unit vector (lens units)")
    between = math.degrees(abs(math.atan2(base_x[0] * base_y[1] - base_x[1] * base_y[0],
                                          base_x[0] * base_y[0] + base_x[1] * base_y[1])))
    if abs(between - 60.0) > BASE_ANGLE_TOLERANCE_DEG:
        raise read.fail(f"<lens_base_x> and <lens_base_y> are {between:.3f} degrees apart, not 60 (hexagonal grid)")
    distortion = root.find("distortion")
    function, parameters, distortion_offset = None, (), None
    if distortion is not None:
        function = (distortion.findtext("function") or "").strip() or None
        parameter = distortion.find("parameter")
        if parameter is not None:
            count = read.integer(parameter.get("count", "0"), "distortion/parameter count")
            texts = [t for t in (parameter.text or "").replace(",", ";").split(";") if t.strip()]
            try:
                values = tuple(float(t) for t in texts)
            except ValueError:
                raise read.fail(f"<distortion/parameter> '{parameter.text}' is not a list of numbers") from None
            parameters = values[:count] if count == 0 or len(values) == count else None
            if parameters is None:
                raise read.fail(f"<distortion/parameter> has count {count} but {len(values)} values")
        distortion_offset = read.pair(distortion, "offset", xy, "distortion", required=False)
    lens_types = []
    for element in root.findall("lens_type"):
        type_id = read.integer(element.get("id", str(len(lens_types))), "lens_type id")
        offset = read.pair(element, "offset", xy, f"lens_type id={type_id}")
        depth = read.pair(element, "depth_range", ("min", "max"), f"lens_type id={type_id}")
        lens_types.append(RaytrixLensType(type_id, offset, depth))
    lens_types.sort(key=lambda t: t.type_id)
    if [t.type_id for t in lens_types] != list(range(N_LENS_TYPES)):
        raise read.fail(f"lens types {[t.type_id for t in lens_types]}; expected ids 0, 1, 2")
    basis = np.column_stack([base_x, base_y])
    for t in lens_types:
        step = np.linalg.solve(basis, np.array(t.offset_lens))
        if np.max(np.abs(step - np.rint(step))) > LENS_UNIT_TOLERANCE:
            raise read.fail(f"<lens_type id={t.type_id}> offset {list(t.offset_lens)} is not a lattice step")
    calibration = RaytrixCalibration(
        offset_px=read.pair(root, "offset", xy, "RayCalibData"),
        diameter_px=diameter,
        rotation_rad=read.number(root, "rotation", "RayCalibData", required=False) or 0.0,
        lens_border_px=lens_border,
        tcp_virtual_depth=read.number(root, "tcp", "RayCalibData", required=False),
        lens_base_x=base_x,
        lens_base_y=base_y,
        sub_grid_base=read.pair(root, "sub_grid_base", xy, "RayCalibData", required=False),
        distortion_function=function,
        distortion_parameters=parameters,
        distortion_offset_px=distortion_offset,
        lens_types=tuple(lens_types),
    )
    try:
        calibration._type_steps()
    except ValueError as error:
        raise read.fail(str(error)) from None
    return calibration


def import_raytrix_calibration(xml_path: str | os.PathLike, output: str | os.PathLike,
                               sensor_size_px: tuple[int, int] | None = None, pixel_size_mm: float = 0.0055):
    """Write the lattice of a RayCalibData file into the microlens section of a calibration file.

    The file's other sections are kept; the values as read go to its ``raytrix_calibration``
    section. The sensor size (which the XML does not state, but its offset is relative to)
    comes from ``sensor_size_px`` (width, height) or else from the existing file's sensor.

    Returns
    -------
    (RaytrixCalibration, Calibration)
        What was read and what was written.

    Raises
    ------
    RaytrixCalibrationError
        A bad XML file, or no sensor size to place the lattice on.
    CalibrationError
        A broken existing calibration file, or a sensor size that disagrees with it.
    """
    from plen_locate.calibration import CalibrationError, SensorSpec, load_calibration, update_calibration

    raytrix = read_raytrix_calibration(xml_path)
    output = Path(output)
    existing = load_calibration(output).sensor if output.exists() else None
    if sensor_size_px is None:
        if existing is None:
            raise RaytrixCalibrationError(f"{xml_path}: RayCalibData gives no sensor size; give --sensor-size "
                                          f"WIDTH HEIGHT (px) to create {output}")
        sensor_size_px = (existing.width_px, existing.height_px)
    width, height = (int(v) for v in sensor_size_px)
    if existing is not None and (existing.width_px, existing.height_px) != (width, height):
        raise CalibrationError(f"{output}: sensor is {existing.width_px}x{existing.height_px} px, "
                               f"--sensor-size {width}x{height} px")
    sensor = None if existing is not None else SensorSpec(width, height, pixel_size_mm)
    report = {**raytrix.report(), "source": str(xml_path), "sensor_size_px": [width, height]}
    written = update_calibration(output, sensor=sensor, microlens=raytrix.microlens(width, height),
                                 extra={"raytrix_calibration": report})
    return raytrix, written
