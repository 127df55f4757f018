"""The ``refocus-raw`` method of the `locate` tool: the refocus method on plen's own depth maps.

Raw frames (FRAME files or ``--bag``) and the set-up's ``--white`` image(s) (the option of the
etc method); `RawDepthEstimator` makes the total-focus image and depth maps, `RefocusLocator`
locates on them, weighting the lens types by the estimator's inverse variances.
"""
from __future__ import annotations

import argparse

from plen_locate.locate_methods import LocateMethod
from plen_locate.refocus.config import RAW_REFOCUS_CONFIG, RawDepthConfig, RefocusConfig
from plen_locate.refocus.method_options import add_set_option, config_of, white_of
from plen_locate.refocus.raw_depth import RawRefocusLocator


def _add_arguments(group: argparse._ArgumentGroup) -> None:
    add_set_option(group, "--raw-depth-set", RawDepthConfig, ", e.g. --raw-depth-set patch_radius_px=3; the "
                   "RefocusConfig settings come from --refocus-set; white images from --white")


def _build(args: argparse.Namespace, calibration) -> RawRefocusLocator:
    raw = config_of(RawDepthConfig, args.raw_depth_set, "--raw-depth-set")
    refocus = config_of(RefocusConfig, args.refocus_set, "--refocus-set", base=RAW_REFOCUS_CONFIG)
    return RawRefocusLocator(calibration, white_of(args, "refocus-raw"), raw, refocus)


METHOD = LocateMethod(name="refocus-raw", summary="refocus method on depth maps plen estimates from raw frames by "
                      "micro-image cross-correlation", add_arguments=_add_arguments, build=_build)
