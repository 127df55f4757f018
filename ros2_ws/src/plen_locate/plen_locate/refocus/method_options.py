"""Command-line settings shared by the refocus methods of the `locate` tool: ``--X-set NAME=VALUE``."""
from __future__ import annotations

import yaml

from plen_locate.refocus.config import config_from_mapping


def settings(items: list[str], option: str) -> dict:
    """NAME=VALUE items (values in YAML syntax) as a mapping; ValueError naming the option."""
    values = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep:
            raise ValueError(f"{option} {item}: expected NAME=VALUE")
        values[name.strip()] = yaml.safe_load(text)
    return values


def config_of(cls, items: list[str], option: str, base=None):
    """A settings dataclass from ``option`` items over ``base`` (unknown names and bad values raise ValueError)."""
    return config_from_mapping(cls, settings(items, option), source=option, base=base)


def add_refocus_settings(group, option: str = "--refocus-set") -> None:
    """Add the repeatable ``NAME=VALUE`` option that overrides RefocusConfig settings to ``group``."""
    group.add_argument(option, dest=option.lstrip("-").replace("-", "_"), action="append", default=[],
                       metavar="NAME=VALUE",
                       help="override one RefocusConfig setting (repeatable), e.g. --refocus-set depth_radius_px=12")
