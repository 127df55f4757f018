"""Command-line settings shared by the refocus methods of the `locate` tool: ``--X-set NAME=VALUE``."""
from __future__ import annotations

from plen_locate.settings import config_from_mapping, parse_assignments


def config_of(cls, items: list[str], option: str, base=None):
    """A settings dataclass from ``option`` items over ``base`` (unknown names and bad values raise ValueError)."""
    return config_from_mapping(cls, parse_assignments(items, option), source=option, base=base)


def add_refocus_settings(group, option: str = "--refocus-set") -> None:
    group.add_argument(option, dest=option.lstrip("-").replace("-", "_"), action="append", default=[],
                       metavar="NAME=VALUE",
                       help="override one RefocusConfig setting (repeatable), e.g. --refocus-set depth_radius_px=12")
