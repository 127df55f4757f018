"""The particle-location methods the `locate` tool (and anything else offline) can run.

A method is a `LocateMethod`: its name, the command-line options it adds, and a ``build``
function that makes one `FrameLocator` from the parsed options and the calibration (called
once per worker process). A `FrameLocator` turns one raw frame into a particle table
(`plen_locate.particles.PARTICLE_TABLE_DTYPE`).

To add a method, write a module that defines ``METHOD = LocateMethod(...)`` and add its name to
`METHOD_MODULES`; modules are imported on first use, so a method's dependencies load only when
it is used.
"""
from __future__ import annotations

import argparse
import importlib
from dataclasses import dataclass
from typing import Callable, Iterator, Protocol

import numpy as np

#: modules that each define ``METHOD``; the first is the default
METHOD_MODULES = ["plen_locate.etc.method", "plen_locate.refocus.method_etc_correlation",
                  "plen_locate.refocus.method_refocus", "plen_locate.refocus.method_refocus_raw"]


class FrameLocator(Protocol):
    """One locator instance: ``locate(frame) -> particle table``; may keep state between frames."""

    def locate(self, frame: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class LocateMethod:
    """A location method of the `locate` tool.

    Attributes
    ----------
    name : str
        Value of ``--method``.
    summary : str
        One line for ``--help``.
    add_arguments : callable(argparse group)
        Adds the method's own options (prefix them with the method name where they could clash).
    build : callable(args, calibration) -> FrameLocator
        Makes a locator; raise ValueError/OSError with a message naming the bad input.
    read_frames : callable(args) -> iterator of plen_locate.sources.SourceFrame, optional
        The method's own input reader, for inputs that are not raw frames (e.g. RxLive export
        sets): ``pixels`` of each item is what the method's ``locate`` takes. None: the FRAME
        files or ``--bag`` as raw frames.
    """

    name: str
    summary: str
    add_arguments: Callable[[argparse._ArgumentGroup], None]
    build: Callable[[argparse.Namespace, object], FrameLocator]
    read_frames: Callable[[argparse.Namespace], Iterator] | None = None


def available_methods() -> dict[str, LocateMethod]:
    """Name -> method, in `METHOD_MODULES` order."""
    methods = {}
    for module_name in METHOD_MODULES:
        method = importlib.import_module(module_name).METHOD
        if method.name in methods:
            raise ValueError(f"two location methods are named '{method.name}'")
        methods[method.name] = method
    return methods
