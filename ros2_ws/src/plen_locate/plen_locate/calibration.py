"""The calibration file (YAML): sensor, micro-lens lattice and metric model.

Layout (docs/interfaces.md, "The calibration file"; every key and unit is documented in README.md)::

    sensor: {width_px: 2048, height_px: 2048, pixel_size_mm: 0.0055}
    microlens:
      origin_px: [x, y]
      a1_px: [x, y]
      a2_px: [x, y]
      radius_px: r
    metric:
      focal_length_mm: 85.0
      focus_distance_mm: 624.82
      mla_sensor_distance_mm: [B0, B1, B2]
      x0_mm: 2.91
      y0_mm: 1.54
      k1: 5.54e-05
      k2: 5.83e-07
      d1: 4.81e-06
      d2: 1.52e-09
      dD: 3.88

``microlens`` and ``metric`` are optional; other top-level keys are kept in
:attr:`Calibration.extra` and written back unchanged.  Unknown keys inside the
three sections are refused (they are almost always typos).
"""

from __future__ import annotations

import copy
import math
import os
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .camera import MetricModel, MicroLensArray

__all__ = [
    "Calibration",
    "CalibrationError",
    "SensorSpec",
    "load_calibration",
    "save_calibration",
    "update_calibration",
]

SECTIONS = ("sensor", "microlens", "metric")
SENSOR_KEYS = ("width_px", "height_px", "pixel_size_mm")
MICROLENS_KEYS = ("origin_px", "a1_px", "a2_px", "radius_px")
METRIC_KEYS = ("focal_length_mm", "focus_distance_mm", "mla_sensor_distance_mm", "x0_mm", "y0_mm",
               "k1", "k2", "d1", "d2", "dD")
METRIC_OPTIONAL_KEYS = ("magnifying_conjugate",)

# Plausible ranges; values outside are refused with the expected unit in the message.
PIXEL_SIZE_RANGE_MM = (0.0005, 0.05)  # 0.5 um .. 50 um
SENSOR_SIZE_RANGE_PX = (1, 100_000)
# below ~6 px a micro-image cannot hold a particle image and its ETC neighbours (the R5: 23.3 px)
LENS_PITCH_RANGE_PX = (6.0, 1000.0)
LATTICE_ANGLE_RANGE_DEG = (50.0, 70.0)
FOCAL_LENGTH_RANGE_MM = (1.0, 5000.0)
MLA_DISTANCE_RANGE_MM = (0.01, 20.0)
# B / lens pitch is the micro-lenses' working f-number, matched to the main lens's (no lens is
# faster than ~f/0.7; past f/40 diffraction blurs a 5 um pixel): the R5 f/2.4 preset has 2.7
MLA_F_NUMBER_RANGE = (0.7, 40.0)


class CalibrationError(ValueError):
    """A calibration file that cannot be used; the message starts with the path."""


@dataclass
class SensorSpec:
    """Sensor geometry: pixel counts and pixel pitch (mm, e.g. 0.0055 for 5.5 um)."""

    width_px: int
    height_px: int
    pixel_size_mm: float

    @property
    def size_mm(self) -> tuple[float, float]:
        """(width, height) of the active area in mm."""
        return self.width_px * self.pixel_size_mm, self.height_px * self.pixel_size_mm


@dataclass
class Calibration:
    """Contents of a calibration file.

    Attributes
    ----------
    sensor : SensorSpec
    microlens : MicroLensArray or None
        None until ``calibrate_mla`` has run.
    metric : MetricModel or None
        None until ``calibrate_metric`` has run; its sensor fields equal ``sensor``.
    extra : dict
        Other top-level keys (residual reports, provenance), kept on save.
    """

    sensor: SensorSpec
    microlens: MicroLensArray | None = None
    metric: MetricModel | None = None
    extra: dict = field(default_factory=dict)

    def metric_sensor_mismatch(self) -> str | None:
        """Why ``metric`` disagrees with ``sensor``, or None when they agree."""
        if self.metric is None:
            return None
        m, s = self.metric, self.sensor
        if (m.sensor_width_px, m.sensor_height_px) != (s.width_px, s.height_px) or m.pixel_size_mm != s.pixel_size_mm:
            return (
                f"metric model is for a {m.sensor_width_px}x{m.sensor_height_px} px sensor with "
                f"{m.pixel_size_mm} mm pixels but sensor is {s.width_px}x{s.height_px} px, {s.pixel_size_mm} mm"
            )
        return None


# ---------------------------------------------------------------------------------------------
# YAML reading: PyYAML implements YAML 1.1, where ``1e-5`` (no dot) is a string.  Calibration
# files are hand-edited, so floats are resolved the YAML 1.2 way.
class _DuplicateKey(yaml.YAMLError):
    """A mapping with the same key twice (PyYAML would keep the last one silently)."""


class _Loader(yaml.SafeLoader):
    def construct_mapping(self, node, deep=False):
        # PyYAML keeps the last of two equal keys without a word: a hand-edited file's typo
        seen: dict = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            if isinstance(key, (str, int, float, bool)) and key in seen:
                lines = f"lines {seen[key] + 1} and {key_node.start_mark.line + 1}"
                raise _DuplicateKey(f"duplicate key '{key}' ({lines}): which value is meant? remove one")
            if isinstance(key, (str, int, float, bool)):
                seen[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


_Loader.yaml_implicit_resolvers = {
    first: [(tag, regexp) for tag, regexp in resolvers if tag != "tag:yaml.org,2002:float"]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*\.[0-9_]*|\.[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)?
            |[-+]?[0-9][0-9_]*[eE][-+]?[0-9]+
            |[-+]?\.(?:inf|Inf|INF)
            |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


class _Checker:
    """Typed access to one parsed file; every failure names the path and the key."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = str(path)

    def fail(self, what: str) -> CalibrationError:
        return CalibrationError(f"{self.path}: {what}")

    def section(self, data: dict, name: str, required: bool) -> dict | None:
        if name not in data or data[name] is None:
            if required:
                raise self.fail(f"missing section '{name}'")
            return None
        value = data[name]
        if not isinstance(value, dict):
            raise self.fail(f"'{name}' must be a mapping of keys, got {type(value).__name__}")
        return value

    def no_unknown(self, section: dict, name: str, allowed: tuple[str, ...]) -> None:
        unknown = sorted(str(k) for k in section if k not in allowed)
        if unknown:
            raise self.fail(
                f"unknown key(s) {', '.join(f'{name}.{k}' for k in unknown)} (allowed: {', '.join(allowed)}; "
                f"put other information in a top-level key)"
            )

    def number(self, section: dict, name: str, key: str, unit: str = "") -> float:
        if key not in section:
            raise self.fail(f"missing key '{name}.{key}'")
        value = section[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(f"'{name}.{key}' must be a number{unit_text(unit)}, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise self.fail(f"'{name}.{key}' must be finite, got {value}")
        return value

    def integer(self, section: dict, name: str, key: str) -> int:
        if key not in section:
            raise self.fail(f"missing key '{name}.{key}'")
        value = section[key]
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(f"'{name}.{key}' must be an integer (pixels), got {value!r}")
        return value

    def vector(self, section: dict, name: str, key: str, length: int, unit: str) -> list[float]:
        if key not in section:
            raise self.fail(f"missing key '{name}.{key}'")
        value = section[key]
        if not isinstance(value, list) or len(value) != length:
            raise self.fail(f"'{name}.{key}' must be a list of {length} numbers{unit_text(unit)}, got {value!r}")
        out = []
        for index, item in enumerate(value):
            if isinstance(item, bool) or not isinstance(item, (int, float)):
                raise self.fail(f"'{name}.{key}[{index}]' must be a number{unit_text(unit)}, got {item!r}")
            if not math.isfinite(float(item)):
                raise self.fail(f"'{name}.{key}[{index}]' must be finite, got {item}")
            out.append(float(item))
        return out

    def in_range(self, value: float, key: str, bounds: tuple[float, float], unit_hint: str) -> None:
        lo, hi = bounds
        if not lo <= value <= hi:
            raise self.fail(f"'{key}' = {value} is out of range [{lo}, {hi}]: {unit_hint}")


def unit_text(unit: str) -> str:
    return f" ({unit})" if unit else ""


def _parse_sensor(check: _Checker, data: dict) -> SensorSpec:
    section = check.section(data, "sensor", required=True)
    check.no_unknown(section, "sensor", SENSOR_KEYS)
    width = check.integer(section, "sensor", "width_px")
    height = check.integer(section, "sensor", "height_px")
    for key, value in (("sensor.width_px", width), ("sensor.height_px", height)):
        check.in_range(value, key, SENSOR_SIZE_RANGE_PX, "a pixel count")
    pixel = check.number(section, "sensor", "pixel_size_mm", "mm")
    lo, hi = PIXEL_SIZE_RANGE_MM
    if not lo <= pixel <= hi:
        if 1000 * lo <= pixel <= 1000 * hi:
            hint = (f"wrong units: pixel_size_mm is in millimetres; {pixel} looks like micrometres "
                    f"(use {pixel / 1000:g})")
        else:
            hint = "wrong units: pixel_size_mm is in millimetres (0.0055 for 5.5 um pixels)"
        raise check.fail(f"'sensor.pixel_size_mm' = {pixel} is out of range [{lo}, {hi}] mm: {hint}")
    return SensorSpec(width, height, pixel)


def _parse_microlens(check: _Checker, data: dict) -> MicroLensArray | None:
    section = check.section(data, "microlens", required=False)
    if section is None:
        return None
    check.no_unknown(section, "microlens", MICROLENS_KEYS)
    origin = check.vector(section, "microlens", "origin_px", 2, "[x, y] px")
    a1 = check.vector(section, "microlens", "a1_px", 2, "[x, y] px")
    a2 = check.vector(section, "microlens", "a2_px", 2, "[x, y] px")
    radius = check.number(section, "microlens", "radius_px", "px")
    lengths = []
    for key, vec in (("microlens.a1_px", a1), ("microlens.a2_px", a2)):
        length = math.hypot(*vec)
        check.in_range(length, f"|{key}|", LENS_PITCH_RANGE_PX,
                       "nearest-neighbour lens distance in pixels (~23.3 on the R5)")
        lengths.append(length)
    cosine = (a1[0] * a2[0] + a1[1] * a2[1]) / (lengths[0] * lengths[1])
    angle = math.degrees(math.acos(max(-1.0, min(1.0, cosine))))
    lo, hi = LATTICE_ANGLE_RANGE_DEG
    if not lo <= angle <= hi:
        raise check.fail(
            f"'microlens.a1_px' and 'microlens.a2_px' are {angle:.2f} degrees apart; nearest-neighbour vectors of "
            f"a hexagonal lattice must be about 60 degrees apart (allowed {lo}..{hi}); "
            "for a 120 degree pair use a2 - a1"
        )
    if not 0.0 < radius <= min(lengths):
        raise check.fail(f"'microlens.radius_px' = {radius} must be in (0, {min(lengths):.4g}] px "
                         "(at most the lens pitch)")
    return MicroLensArray(np.array(origin), np.array(a1), np.array(a2), radius)


def _check_lattice_on_sensor(check: _Checker, microlens: MicroLensArray, sensor: SensorSpec) -> None:
    """The origin is a lens centre: on the sensor or within one sensor size of it; lenses must fit on it."""
    x, y = (float(v) for v in microlens.origin_px)
    width, height = sensor.width_px, sensor.height_px
    if not (-width <= x <= 2 * width and -height <= y <= 2 * height):
        raise check.fail(f"'microlens.origin_px' = [{x:.6g}, {y:.6g}] px is far off the {width}x{height} px sensor "
                         "(the origin is the centre of a lens on or near the sensor)")
    pitch = max(math.hypot(*microlens.a1_px), math.hypot(*microlens.a2_px))
    if 3 * pitch > min(width, height):
        raise check.fail(f"the micro-lens pitch {pitch:.4g} px leaves fewer than 3 lenses across the "
                         f"{width}x{height} px sensor (an ETC triangle needs three neighbouring lenses)")


def implausible_f_number(microlens: MicroLensArray, metric: MetricModel, pixel_size_mm: float) -> str | None:
    """What is implausible about B / lens pitch, the micro-lenses' working f-number (`MLA_F_NUMBER_RANGE`), or None."""
    pitch_mm = math.hypot(*microlens.a1_px) * pixel_size_mm
    lo, hi = MLA_F_NUMBER_RANGE
    for index, distance in enumerate(np.asarray(metric.mla_sensor_distance_mm, dtype=float)):
        f_number = float(distance) / pitch_mm
        if not lo <= f_number <= hi:
            return (f"'metric.mla_sensor_distance_mm[{index}]' = {distance:.4g} mm is implausible: with the lens pitch "
                    f"{pitch_mm:.4g} mm it makes the micro-lenses f/{f_number:.3g} (a camera has f/{lo:g}..f/{hi:g}; "
                    "R5 f/2.4: 0.34 mm); a wrong target spacing in calibrate_metric?")
    return None


def _parse_metric(check: _Checker, data: dict, sensor: SensorSpec) -> MetricModel | None:
    section = check.section(data, "metric", required=False)
    if section is None:
        return None
    check.no_unknown(section, "metric", METRIC_KEYS + METRIC_OPTIONAL_KEYS)
    focal = check.number(section, "metric", "focal_length_mm", "mm")
    check.in_range(focal, "metric.focal_length_mm", FOCAL_LENGTH_RANGE_MM, "main lens focal length in millimetres")
    focus = check.number(section, "metric", "focus_distance_mm", "mm")
    if focus < 4.0 * focal:
        raise check.fail(
            f"'metric.focus_distance_mm' = {focus} mm must be at least 4 x focal_length_mm = {4 * focal} mm "
            f"(T_L is the TCP-to-object conjugate distance; eq. 19 has no real solution below 4 f)"
        )
    distances = check.vector(section, "metric", "mla_sensor_distance_mm", 3, "[B0, B1, B2] mm")
    for index, value in enumerate(distances):
        check.in_range(value, f"metric.mla_sensor_distance_mm[{index}]", MLA_DISTANCE_RANGE_MM,
                       "wrong units? micro-lens-to-sensor distance in millimetres (~0.34 on the R5 f/2.4)")
    values = {key: check.number(section, "metric", key, unit) for key, unit in (
        ("x0_mm", "mm"), ("y0_mm", "mm"), ("k1", "1/mm^2"), ("k2", "1/mm^4"), ("d1", "1/mm"),
        ("d2", "1/mm^3"), ("dD", "1/mm"))}
    # The thesis's vortex calibration puts x0 at -9.22 mm, beyond the sensor's half-diagonal,
    # so only values beyond a full diagonal (pixels by mistake) are refused.
    diagonal_mm = math.hypot(*sensor.size_mm)
    for key in ("x0_mm", "y0_mm"):
        check.in_range(values[key], f"metric.{key}", (-diagonal_mm, diagonal_mm),
                       "distortion centre in sensor-side millimetres from the sensor centre (not pixels)")
    magnifying = section.get("magnifying_conjugate", False)
    if not isinstance(magnifying, bool):
        raise check.fail(f"'metric.magnifying_conjugate' must be true or false, got {magnifying!r}")
    try:
        return MetricModel(
            focal_length_mm=focal, focus_distance_mm=focus, mla_sensor_distance_mm=np.array(distances),
            pixel_size_mm=sensor.pixel_size_mm, sensor_width_px=sensor.width_px,
            sensor_height_px=sensor.height_px, magnifying_conjugate=magnifying, **values,
        )
    except ValueError as error:
        raise check.fail(f"metric: {error}") from None


def load_calibration(path: str | os.PathLike) -> Calibration:
    """Read and validate a calibration file.

    Raises
    ------
    CalibrationError
        ``"<path>: <what is wrong>"`` for an unreadable, empty or malformed file,
        a missing key, a wrong type, a non-finite value or a value out of range
        (wrong units are named as such).
    """
    check = _Checker(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise check.fail(f"cannot read calibration file ({error.__class__.__name__}: {error})") from None
    if not text.strip():
        raise check.fail("calibration file is empty")
    try:
        data = yaml.load(text, Loader=_Loader)  # noqa: S506 - a SafeLoader subclass
    except _DuplicateKey as error:
        raise check.fail(str(error)) from None
    except yaml.YAMLError as error:
        raise check.fail(f"not valid YAML (truncated or corrupted?): {error}") from None
    if data is None:
        raise check.fail("calibration file holds no data (only comments?)")
    if not isinstance(data, dict):
        raise check.fail(f"top level must be a mapping with a 'sensor' section, got {type(data).__name__}")
    sensor = _parse_sensor(check, data)
    microlens = _parse_microlens(check, data)
    metric = _parse_metric(check, data, sensor)
    if microlens is not None:
        _check_lattice_on_sensor(check, microlens, sensor)
        problem = None if metric is None else implausible_f_number(microlens, metric, sensor.pixel_size_mm)
        if problem:
            raise check.fail(problem)
    extra = {key: value for key, value in data.items() if key not in SECTIONS}
    return Calibration(sensor=sensor, microlens=microlens, metric=metric, extra=extra)


# ---------------------------------------------------------------------------------------------
def _float_text(value: float) -> str:
    """Shortest round-trip text that every YAML 1.1 reader also takes as a float."""
    text = repr(float(value))
    if "e" in text:
        mantissa, exponent = text.split("e")
        if "." not in mantissa:
            mantissa += ".0"
        sign = exponent[0] if exponent[0] in "+-" else "+"
        text = f"{mantissa}e{sign}{exponent.lstrip('+-')}"
    elif "." not in text:
        text += ".0"
    return text


def _list_text(values) -> str:
    return "[" + ", ".join(_float_text(v) for v in values) + "]"


def _field_lines(section: Any, keys: tuple[str, ...]) -> list[str]:
    """The indented ``key: value`` lines of a section's fields, each a number or a list of numbers."""
    return [f"  {key}: {_float_text(value) if np.ndim(value) == 0 else _list_text(value)}"
            for key, value in ((key, getattr(section, key)) for key in keys)]


def calibration_yaml(cal: Calibration) -> str:
    """The file text for a calibration, in the docs/interfaces.md layout."""
    problem = cal.metric_sensor_mismatch()
    if problem:
        raise ValueError(problem)
    s = cal.sensor
    lines = [f"sensor: {{width_px: {int(s.width_px)}, height_px: {int(s.height_px)}, "
             f"pixel_size_mm: {_float_text(s.pixel_size_mm)}}}"]
    if cal.microlens is not None:
        m = cal.microlens
        lines += ["microlens:", *_field_lines(m, ("origin_px", "a1_px", "a2_px", "radius_px")),
                  "  # the lens at origin + i*a1 + j*a2 has type (i + 2*j) mod 3"]
    if cal.metric is not None:
        m = cal.metric
        lines += ["metric:", *_field_lines(m, ("focal_length_mm", "focus_distance_mm", "mla_sensor_distance_mm",
                                               "x0_mm", "y0_mm", "k1", "k2", "d1", "d2", "dD"))]
        if m.magnifying_conjugate:
            lines.append("  magnifying_conjugate: true")
    text = "\n".join(lines) + "\n"
    if cal.extra:
        clash = [key for key in cal.extra if key in SECTIONS]
        if clash:
            raise ValueError(f"extra keys {clash} clash with calibration sections")
        text += yaml.safe_dump(_plain(cal.extra), default_flow_style=False, sort_keys=False)
    return text


def _plain(value: Any) -> Any:
    """Extra data as plain YAML types (numpy scalars/arrays become floats/lists)."""
    if isinstance(value, dict):
        return {key: _plain(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(item) for item in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


def save_calibration(cal: Calibration, path: str | os.PathLike) -> None:
    """Write ``cal`` to ``path`` (atomically: readers never see half a file)."""
    text = calibration_yaml(cal)
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(prefix=f".{target.name}.", dir=target.parent)
    try:
        with os.fdopen(handle, "w", encoding="utf-8") as stream:
            stream.write(text)
        os.replace(temporary, target)
    except BaseException:
        if os.path.exists(temporary):
            os.unlink(temporary)
        raise


def update_calibration(
    path: str | os.PathLike,
    *,
    sensor: SensorSpec | None = None,
    microlens: MicroLensArray | None = None,
    metric: MetricModel | None = None,
    extra: dict | None = None,
) -> Calibration:
    """Replace the given sections of a calibration file, keeping all others.

    Writing ``metric`` keeps the ``microlens`` section and the extra keys;
    ``extra`` entries are merged into (not replacing) the existing ones.  A file
    that does not exist yet is created; it then needs ``sensor`` (or ``metric``,
    whose sensor fields are used).

    Returns
    -------
    Calibration
        What was written.

    Raises
    ------
    CalibrationError
        If the existing file is broken, or the new metric model disagrees with the sensor.
    """
    if Path(path).exists():
        cal = load_calibration(path)
        if sensor is not None:
            cal.sensor = sensor
    else:
        if sensor is None and metric is not None:
            sensor = SensorSpec(metric.sensor_width_px, metric.sensor_height_px, metric.pixel_size_mm)
        if sensor is None:
            raise CalibrationError(f"{path}: file does not exist; give sensor= to create it")
        cal = Calibration(sensor=sensor)
    if microlens is not None:
        cal.microlens = microlens
    if metric is not None:
        cal.metric = metric
    if extra:
        cal.extra = {**cal.extra, **copy.deepcopy(extra)}
    problem = cal.metric_sensor_mismatch()
    if problem:
        raise CalibrationError(f"{path}: {problem}")
    save_calibration(cal, path)
    return cal
