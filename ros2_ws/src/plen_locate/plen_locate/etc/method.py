"""The ETC method of the `locate` tool: ``--white`` images and `EtcConfig` settings."""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import yaml

from plen_locate.etc.config import EtcConfig, config_from_mapping
from plen_locate.etc.locator import EtcLocator
from plen_locate.locate_methods import LocateMethod
from plen_locate.settings import parse_assignments


def _add_arguments(group: argparse._ArgumentGroup) -> None:
    group.add_argument("--white", type=Path, action="append", default=[], metavar="WHITE",
                       help="white image of the set-up; repeat for several (averaged); required by --method etc")
    group.add_argument("--etc-config", type=Path, metavar="YAML",
                       help="EtcConfig settings: a mapping of setting names, or an etc_node parameter file")
    group.add_argument("--set", dest="etc_set", action="append", default=[], metavar="NAME=VALUE",
                       help="override one EtcConfig setting (repeatable), e.g. --set peak_threshold=0.03")


def load_white(paths) -> np.ndarray:
    """The average of the white image files (PNG/TIFF, one channel, 8/16 bit), float64 [row=y, col=x].

    Raises ValueError (or OSError) naming the file that cannot be read or whose size differs
    from the first one's.
    """
    from plen_locate.mla_calibration import average_white
    from plen_locate.sources import read_image_file

    paths = [str(path) for path in paths]
    images = [read_image_file(path) for path in paths]
    for path, image in zip(paths[1:], images[1:]):
        if image.shape != images[0].shape:
            raise ValueError(f"{path}: white image is {image.shape[1]}x{image.shape[0]} px, {paths[0]} "
                             f"{images[0].shape[1]}x{images[0].shape[0]} px")
    return average_white(images)


def config_from_args(args: argparse.Namespace) -> EtcConfig:
    """EtcConfig from ``--etc-config`` and ``--set`` (a bad name or value raises ValueError)."""
    values: dict = {}
    if args.etc_config is not None:
        try:
            document = yaml.safe_load(Path(args.etc_config).read_text())
        except (OSError, yaml.YAMLError) as error:
            raise ValueError(f"{args.etc_config}: cannot read settings: {error}") from error
        values.update(settings_of_document(document, str(args.etc_config)))
    values.update(parse_assignments(args.etc_set, "--set"))
    return config_from_mapping(values, source="locate settings")


def settings_of_document(document, source: str) -> dict:
    """The EtcConfig entries of a YAML document: a flat mapping, or ``etc_node: ros__parameters:``.

    Entries of an etc_node parameter file that are node settings, not EtcConfig's
    (calibration_file, shard_index, ...), are left out.
    """
    if not isinstance(document, dict):
        raise ValueError(f"{source}: expected a mapping of settings")
    if len(document) == 1 and isinstance(next(iter(document.values())), dict) \
            and "ros__parameters" in next(iter(document.values())):
        from plen_locate.etc.config import NODE_ONLY_PARAMETERS

        parameters = next(iter(document.values()))["ros__parameters"]
        return {k: v for k, v in parameters.items() if k not in NODE_ONLY_PARAMETERS}
    return dict(document)


def _build(args: argparse.Namespace, calibration) -> EtcLocator:
    if not args.white:
        raise ValueError("--method etc needs --white WHITE (repeat for several white images)")
    return EtcLocator(calibration, load_white(args.white), config_from_args(args))


METHOD = LocateMethod(name="etc", summary="epipolar triangular connectivity on raw frames (thesis 3.3)",
                      add_arguments=_add_arguments, build=_build)
