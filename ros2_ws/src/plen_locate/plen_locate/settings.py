"""Every setting declared once, beside its config dataclass, and one parser for all of them.

A setting is a dataclass field made by `setting` (default, description, unit, range or choices,
read-only or live). From those declarations come the nodes' ROS parameters
(`plen_locate.common.params`), the ``--set NAME=VALUE`` options of the CLIs, the shipped
``config/*.yaml`` files and the README's parameter tables. YAML files, ``--set`` items, ROS
parameter values and direct construction of a config all pass `Setting.parse`, one rule set:

- a bool setting takes only true/false; an int setting only an integer (no bool, no 2.0);
- a float setting takes an integer or a float, never a bool, NaN or an infinity;
- a string setting with choices takes one of them; an enum setting takes its member or its value;
- a list setting takes a list whose items follow the rule of the default's items;
- numbers lie within the inclusive ``minimum``..``maximum`` (``minimum`` exclusive where
  ``exclusive_minimum``);
- a name that no setting has is refused, naming the closest known one.

This module imports no rclpy (the ROS side is `plen_locate.common.params`).
"""
from __future__ import annotations

import array
import dataclasses
import difflib
import enum
import functools
import math
import numbers
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

#: unit of a setting whose name ends so (the names carry their units), longest suffix first
_UNIT_SUFFIXES = (("_mm_per_frame2", "mm/frame^2"), ("_mm_per_frame", "mm/frame"), ("_m_per_s", "m/s"),
                  ("_frames", "frames"), ("_px", "px"), ("_mm", "mm"), ("_hz", "Hz"), ("_us", "us"),
                  ("_mb", "MB"), ("_ns", "ns"), ("_s", "s"), ("_m", "m"))
_METADATA_KEY = "plen_setting"


@dataclass(frozen=True)
class Setting:
    """One setting: name, default (its type is the setting's type), one-line description, bounds.

    ``minimum``/``maximum`` bound numbers (inclusive; ``exclusive_minimum`` makes the lower bound
    exclusive); ``choices`` lists the allowed values of a string (an enum default brings its
    members' values); ``read_only`` settings are fixed once a node runs; ``unit`` defaults to
    the one the name ends with (``_px``, ``_mm``, ``_s``, ...).
    """

    name: str
    default: Any
    description: str
    minimum: float | int | None = None
    maximum: float | int | None = None
    choices: tuple = ()
    read_only: bool = False
    unit: str = ""
    exclusive_minimum: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.default, enum.Enum) and not self.choices:
            object.__setattr__(self, "choices", tuple(m.value for m in type(self.default)))
        if not self.unit:
            object.__setattr__(self, "unit", next((u for s, u in _UNIT_SUFFIXES if self.name.endswith(s)), ""))
        if isinstance(self.default, bool) and (self.minimum is not None or self.maximum is not None):
            raise TypeError(f"{self.name}: a bool setting has no range")
        reason = self.refusal(self.default)
        if reason:
            raise TypeError(f"{self.name}: default {self.default!r} is refused by its own declaration: {reason}")

    @property
    def plain_default(self) -> Any:
        """The default as YAML and ROS hold it (an enum as its value, a tuple as a list)."""
        return plain(self.default)

    @property
    def bounds_text(self) -> str:
        """``low .. high`` or the choices, as the README shows them."""
        if self.choices:
            return " / ".join(str(c) for c in self.choices)
        if self.minimum is None and self.maximum is None:
            return ""
        low = None if self.minimum is None else f"{'>' if self.exclusive_minimum else '>='} {self.minimum}"
        if self.maximum is None:
            return low
        if low is None:
            return f"<= {self.maximum}"
        return f"{'>' if self.exclusive_minimum else ''}{self.minimum} .. {self.maximum}"

    def parse(self, value: Any) -> Any:
        """``value`` as this setting holds it (int -> float, value -> enum); ValueError with the reason."""
        reason = self.refusal(value)
        if reason:
            raise ValueError(f"{self.name}: {reason}")
        default = self.default
        if isinstance(default, enum.Enum):
            return type(default)(value)
        if isinstance(default, bool):
            return bool(value)
        if isinstance(default, float):
            return float(value)
        if isinstance(default, int):
            return int(value)
        if isinstance(default, tuple):
            return tuple(value)
        if isinstance(default, list):
            return list(value)
        return value

    def refusal(self, value: Any) -> str | None:
        """Why ``value`` is not a value of this setting, or None (the rules of the module docstring)."""
        default = self.default
        if isinstance(default, enum.Enum):
            if value in self.choices or isinstance(value, type(default)):
                return None
            return f"{value!r} is not one of {list(self.choices)}"
        if isinstance(default, (list, tuple)):
            if not isinstance(value, (list, tuple, array.array)):  # rclpy gives arrays as array.array
                return f"expected a list, got {value!r}"
            item = Setting(f"{self.name}[]", default[0], "") if default else None
            for entry in value:
                reason = item.refusal(entry) if item else None
                if reason:
                    return f"item {reason}"
            return None
        reason = _type_refusal(default, value)
        if reason:
            return reason
        if self.choices and value not in self.choices:
            return f"{value!r} is not one of {list(self.choices)}"
        if isinstance(value, numbers.Real) and not _is_bool(value):
            too_low = self.minimum is not None and (value <= self.minimum if self.exclusive_minimum
                                                    else value < self.minimum)
            if too_low or (self.maximum is not None and value > self.maximum):
                return f"{value!r} is outside {self.bounds_text}" if self.maximum is not None else \
                    f"{value!r} must be {self.bounds_text}"
        return None


def _is_bool(value: Any) -> bool:
    kind = type(value)
    return isinstance(value, bool) or (kind.__module__ == "numpy" and kind.__name__ in ("bool", "bool_"))


def _type_refusal(default: Any, value: Any) -> str | None:
    # numbers.Integral/Real: numpy's integers and floats count as integers and numbers
    if isinstance(default, bool):
        return None if _is_bool(value) else f"expected true or false, got {value!r}"
    if isinstance(default, int):
        return None if isinstance(value, numbers.Integral) and not _is_bool(value) else \
            f"expected an integer, got {value!r}"
    if isinstance(default, float):
        if _is_bool(value) or not isinstance(value, numbers.Real):
            return f"expected a number, got {value!r}"
        return None if math.isfinite(value) else f"expected a finite number, got {value!r}"
    if isinstance(default, str):
        return None if isinstance(value, str) else f"expected a string, got {value!r}"
    return None


def plain(value: Any) -> Any:
    """``value`` with enums as their values and tuples as lists (what YAML and ROS hold)."""
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, (tuple, list)):
        return [plain(v) for v in value]
    return value


def setting(default: Any, description: str, *, minimum: float | int | None = None, maximum: float | int | None = None,
            choices: Sequence = (), read_only: bool = False, unit: str = "", exclusive_minimum: bool = False) -> Any:
    """A dataclass field declaring one setting (see `Setting`; the field's name is the setting's).

    A list default is stored as a tuple (dataclass defaults must be immutable).
    """
    if isinstance(default, list):
        default = tuple(default)
    declaration = Setting("", default, description, minimum, maximum, tuple(choices), read_only, unit,
                          exclusive_minimum)
    return field(default=default, metadata={_METADATA_KEY: declaration})


@functools.cache
def settings_of(config_type: type) -> tuple[Setting, ...]:
    """The `Setting` of every field of ``config_type`` declared with `setting`, in field order."""
    return tuple(dataclasses.replace(f.metadata[_METADATA_KEY], name=f.name)
                 for f in dataclasses.fields(config_type) if _METADATA_KEY in f.metadata)


def check_settings(config: Any) -> None:
    """Validate every declared field of a config dataclass instance and normalise its value.

    For `__post_init__`: ints of float settings become floats, enum values their members,
    lists tuples; ValueError names the class and the setting.
    """
    for declaration in settings_of(type(config)):
        try:
            value = declaration.parse(getattr(config, declaration.name))
        except ValueError as error:
            raise ValueError(f"{type(config).__name__}.{error}") from None
        object.__setattr__(config, declaration.name, value)


def check_below(config: Any, low_name: str, high_name: str) -> None:
    """ValueError unless setting ``low_name`` of ``config`` is below setting ``high_name``."""
    low, high = getattr(config, low_name), getattr(config, high_name)
    if low >= high:
        raise ValueError(f"{type(config).__name__}: {low_name} {low} must be below {high_name} {high}")


def closest_name(name: str, known: Iterable[str]) -> str | None:
    """The known name ``name`` most likely misspells, or None."""
    known = list(known)
    matches = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
    if not matches:
        matches = [k for k in known if name and (k.startswith(name) or name.startswith(k))][:1]
    return matches[0] if matches else None


def unknown_names_message(unknown: Sequence[str], known: Sequence[str], what: str) -> str:
    """``unknown <what> 'a' (did you mean 'b'?), ...; known: ...``."""
    parts = []
    for name in unknown:
        guess = closest_name(name, known)
        parts.append(f"'{name}'" + (f" (did you mean {guess}?)" if guess else ""))
    return f"unknown {what} {', '.join(parts)}; known: {', '.join(known)}"


def parse_settings(declarations: Sequence[Setting], values: Mapping[str, Any], source: str,
                   what: str = "setting") -> dict[str, Any]:
    """``values`` parsed by their declarations; ValueError naming ``source`` for an unknown ``what`` or bad value."""
    by_name = {d.name: d for d in declarations}
    unknown = [name for name in values if name not in by_name]
    if unknown:
        raise ValueError(f"{source}: " + unknown_names_message(unknown, list(by_name), what))
    parsed = {}
    for name, value in values.items():
        try:
            parsed[name] = by_name[name].parse(value)
        except ValueError as error:
            raise ValueError(f"{source}: {error}") from None
    return parsed


def config_from_mapping(config_type: type, values: Mapping[str, Any], source: str = "settings", base: Any = None,
                        label: str = ""):
    """A ``config_type`` from setting names and values over ``base`` (default: the defaults).

    Unknown names, refused values and refused combinations (the class's own checks) raise
    ValueError naming ``source`` (and ``label``, default the class name, for unknown names).
    """
    parsed = parse_settings(settings_of(config_type), values, source, f"{label or config_type.__name__} setting")
    try:
        return dataclasses.replace(base, **parsed) if base is not None else config_type(**parsed)
    except ValueError as error:
        raise ValueError(f"{source}: {error}") from None


def parse_assignments(items: Sequence[str], option: str = "--set") -> dict[str, Any]:
    """``NAME=VALUE`` items (VALUE in YAML syntax: 0.3, true, off, [1, 2]) as a mapping."""
    import yaml

    values = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or not name.strip():
            raise ValueError(f"{option} {item}: expected NAME=VALUE")
        try:
            values[name.strip()] = yaml.safe_load(text)
        except yaml.YAMLError as error:
            raise ValueError(f"{option} {item}: cannot read the value ({error})") from None
    return values


def add_options(parser: Any, config_type: type, flags: Mapping[str, str] | None = None) -> None:
    """One command-line option per setting of ``config_type`` (``--name-with-dashes`` unless ``flags`` names it).

    The option's destination is the setting's name; bools get ``--x/--no-x``. Values, choices
    included, are checked when the config is built (`config_from_options`), by the rules of
    `Setting.parse`.
    """
    import argparse

    for d in settings_of(config_type):
        flag = (flags or {}).get(d.name, "--" + d.name.replace("_", "-"))
        unit = f" [{d.unit}]" if d.unit else ""
        text = f"{d.description}{unit} (default: {d.plain_default})"
        if isinstance(d.default, bool):
            parser.add_argument(flag, dest=d.name, action=argparse.BooleanOptionalAction, default=d.default,
                                help=text)
        elif isinstance(d.default, (int, float, str)):
            metavar = "{" + ",".join(str(c) for c in d.choices) + "}" if d.choices else None
            parser.add_argument(flag, dest=d.name, type=type(d.default), default=d.default, metavar=metavar,
                                help=text)


def config_from_options(args: Any, config_type: type) -> Any:
    """The ``config_type`` of the options `add_options` made (ValueError for a refused value)."""
    return config_type(**{d.name: getattr(args, d.name) for d in settings_of(config_type)})


def yaml_document(node_name: str, declarations: Sequence[Setting], header: str = "") -> str:
    """The ``config/<node>.yaml`` text of the defaults (``node: ros__parameters:``)."""
    import yaml

    text = yaml.safe_dump({node_name: {"ros__parameters": {d.name: d.plain_default for d in declarations}}},
                          sort_keys=False)
    comments = "".join(f"# {line}\n" if line else "#\n" for line in header.splitlines())
    return comments + text


def markdown_table(declarations: Sequence[Setting]) -> str:
    """A README parameter table: name, default, unit, range or choices, description."""
    rows = ["| parameter | default | unit | range | description |", "| --- | --- | --- | --- | --- |"]
    for d in declarations:
        default = d.plain_default
        default = "''" if default == "" else ("true" if default is True else "false" if default is False else default)
        text = d.description.replace("|", "\\|") + (" (read-only)" if d.read_only else "")
        rows.append(f"| `{d.name}` | `{default}` | {d.unit} | {d.bounds_text} | {text} |")
    return "\n".join(rows)
