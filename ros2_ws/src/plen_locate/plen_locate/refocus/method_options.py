"""Command-line settings shared by the locate methods: ``--X-set NAME=VALUE`` and the ``--white`` images."""
from __future__ import annotations

import numpy as np

from plen_locate.settings import config_from_mapping, parse_assignments


def config_of(cls, items: list[str], option: str, base=None):
    """A settings dataclass from ``option`` items over ``base`` (unknown names and bad values raise ValueError)."""
    return config_from_mapping(cls, parse_assignments(items, option), source=option, base=base)


def add_set_option(group, option: str, cls, note: str = "") -> None:
    """A repeatable ``option NAME=VALUE`` that overrides one setting of ``cls`` (destination: the option's name)."""
    group.add_argument(option, dest=option.lstrip("-").replace("-", "_"), action="append", default=[],
                       metavar="NAME=VALUE", help=f"override one {cls.__name__} setting (repeatable){note}")


def add_refocus_settings(group, option: str = "--refocus-set") -> None:
    """The ``--refocus-set`` option of `RefocusConfig`."""
    from plen_locate.refocus.config import RefocusConfig

    add_set_option(group, option, RefocusConfig, ", e.g. --refocus-set depth_radius_px=12")


def white_of(args, method: str) -> np.ndarray:
    """The average of the ``--white`` images, which ``--method`` ``method`` requires (ValueError without)."""
    from plen_locate.etc.method import load_white

    if not args.white:
        raise ValueError(f"--method {method} needs --white WHITE (repeat for several white images)")
    return load_white(args.white)
