"""The ``refocus`` method of the `locate` tool: RxLive export sets (thesis 3.2).

FRAME arguments are the sets' total-focus files (``<name>_Focus_Depth.png``) or directories of
export sets; each set's three depth maps are read next to its focus file (`rxlive_io`). Sets are
numbered from 0 in input order and stamped ``index / --fps``; a set that cannot be read is
named and skipped.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from plen_locate.locate_methods import LocateMethod
from plen_locate.refocus.config import RefocusConfig
from plen_locate.refocus.locator import RefocusLocator
from plen_locate.refocus.method_options import add_refocus_settings, config_of
from plen_locate.refocus.rxlive_io import (
    BYTE_ORDERS,
    FOCUS_SUFFIX,
    RxLiveFormatError,
    find_rxlive_sets,
    read_rxlive_set,
)

NS_PER_S = 1_000_000_000


def _add_arguments(group: argparse._ArgumentGroup) -> None:
    group.add_argument("--byte-order", choices=BYTE_ORDERS, default="little",
                       help="byte order of the float32 depth in the RGBA channels: little = R holds the least "
                            "significant byte (default %(default)s)")
    group.add_argument("--lens-types", default="0,1,2", metavar="FAR,MID,NEAR",
                       help="lens type of the _Depth_Far, _Depth_Mid, _Depth_Near maps (default %(default)s)")
    add_refocus_settings(group)


def _lens_types(args) -> tuple[int, ...]:
    try:
        return tuple(int(t) for t in str(args.lens_types).split(","))
    except ValueError:
        raise ValueError(f"--lens-types {args.lens_types}: expected three integers, e.g. 0,1,2") from None


def set_names(frames: list[Path]) -> list[tuple[Path, str]]:
    """(directory, set name) of every FRAME argument: a focus file, or a directory of sets."""
    out = []
    for path in frames:
        path = Path(path)
        if path.is_dir():
            out.extend((path, name) for name in find_rxlive_sets(path))
        elif path.stem.endswith(FOCUS_SUFFIX):
            out.append((path.parent, path.stem[: -len(FOCUS_SUFFIX)]))
        else:
            raise ValueError(f"{path}: --method refocus takes <name>{FOCUS_SUFFIX} files or directories of "
                             f"RxLive exports")
    return out


def read_frames(args):
    """SourceFrame items whose ``pixels`` is the `RxLiveSet` (None with ``error`` when unreadable)."""
    from plen_locate.sources import SourceFrame

    if args.bag is not None:
        raise ValueError("--method refocus reads RxLive export files, not --bag")
    lens_types = _lens_types(args)
    for index, (directory, name) in enumerate(set_names(args.frames)):
        stamp_ns = round(index * NS_PER_S / args.fps)
        label = str(Path(directory) / f"{name}{FOCUS_SUFFIX}")
        try:
            export = read_rxlive_set(directory, name, args.byte_order, lens_types)
            yield SourceFrame(index, stamp_ns, export, label)
        except (RxLiveFormatError, OSError) as error:
            yield SourceFrame(index, stamp_ns, None, label, error=str(error))


class RxLiveSetLocator:
    """`RefocusLocator` over `RxLiveSet` items (the `FrameLocator` of this method)."""

    def __init__(self, calibration, config: RefocusConfig):
        self.locator = RefocusLocator(calibration, config)

    def locate(self, export) -> np.ndarray:
        return self.locator.locate(export.focus, export.depth_maps)


def _build(args: argparse.Namespace, calibration) -> RxLiveSetLocator:
    from plen_locate.refocus.config import check_lens_type_mapping

    check_lens_type_mapping(_lens_types(args))
    set_names(args.frames)  # names a bad argument before any work
    return RxLiveSetLocator(calibration, config_of(RefocusConfig, args.refocus_set, "--refocus-set"))


METHOD = LocateMethod(name="refocus", summary="refocus method on RxLive exports: total focus + 3 depth maps "
                      "(thesis 3.2)", add_arguments=_add_arguments, build=_build, read_frames=read_frames)
