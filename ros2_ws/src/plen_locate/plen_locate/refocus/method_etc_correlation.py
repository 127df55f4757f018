"""The ``etc-correlation`` method of the `locate` tool: ETC with cross-correlation links.

Raw frames, ``--white`` and the ETC settings (``--etc-config``, ``--set``) as for ``--method etc``;
``--correlation-set`` overrides `CorrelationEtcConfig` settings.
"""
from __future__ import annotations

import argparse

from plen_locate.locate_methods import LocateMethod
from plen_locate.refocus.config import CorrelationEtcConfig
from plen_locate.refocus.etc_correlation import CorrelationEtcLocator
from plen_locate.refocus.method_options import add_set_option, config_of, white_of


def _add_arguments(group: argparse._ArgumentGroup) -> None:
    add_set_option(group, "--correlation-set", CorrelationEtcConfig,
                   "; ETC settings from --etc-config and --set, white images from --white")


def _build(args: argparse.Namespace, calibration) -> CorrelationEtcLocator:
    from plen_locate.etc.method import config_from_args

    correlation = config_of(CorrelationEtcConfig, args.correlation_set, "--correlation-set")
    return CorrelationEtcLocator(calibration, white_of(args, "etc-correlation"), config_from_args(args), correlation)


METHOD = LocateMethod(name="etc-correlation", summary="ETC with particle images matched by cross-correlation "
                      "(thesis ch. 8 proposal)", add_arguments=_add_arguments, build=_build)
