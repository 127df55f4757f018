"""``track``: the offline tracking chain, `locate` CSV in, `track` CSV out.

    track particles.csv -o tracks.csv [--search-radius-mm 1.2 ...]

Runs the streaming `Tracker` over all frames forward and backward in time and reconciles the
two passes' links (`plen_track.multiframe`; ``--passes forward``: the forward pass alone; tqdm
progress bar of the forward pass on stderr), then breaking, linkage and smoothing
(`plen_track.postprocess`). Every field of `TrackerConfig`, `MultiFrameConfig` and
`PostprocessConfig` is an option named after it (``--prediction-radius-mm``, ...).
"""
from __future__ import annotations

import argparse
import sys
import time
import warnings

from plen_locate.settings import add_options, config_from_options
from plen_track.multiframe import MultiFrameConfig, multiframe_track_table
from plen_track.postprocess import PostprocessConfig, postprocess
from plen_track.tracker import Tracker, TrackerConfig
from plen_track.tracks_io import TrackFileError, read_particles_csv, write_tracks_csv

_FIELD_HELP_SOURCE = {TrackerConfig: "tracker", MultiFrameConfig: "multi-frame", PostprocessConfig: "post-processing"}


def _add_config_options(parser: argparse.ArgumentParser, config_type: type) -> None:
    group = parser.add_argument_group(f"{_FIELD_HELP_SOURCE[config_type]} parameters "
                                      f"(defaults from the thesis, see {config_type.__name__})")
    add_options(group, config_type)


def build_parser() -> argparse.ArgumentParser:
    """The ``track`` argument parser: files, --quiet, and one option per config field."""
    parser = argparse.ArgumentParser(
        prog="track", description="Track particles of a locate CSV (frame,x_mm,y_mm,z_mm; other columns "
        "ignored) and write the track CSV: two-frame initialisation, polynomial prediction (forward and "
        "backward in time, links reconciled by a four-frame estimate), acceleration breaking, linkage, "
        "polynomial smoothing (thesis ch. 4).")
    parser.add_argument("particles", help="locate CSV")
    parser.add_argument("-o", "--output", required=True, help="track CSV to write")
    parser.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    _add_config_options(parser, TrackerConfig)
    _add_config_options(parser, MultiFrameConfig)
    _add_config_options(parser, PostprocessConfig)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``track``; returns the exit status (0 done, 2 bad input or parameters)."""
    args = build_parser().parse_args(argv)
    log = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    try:
        tracker_config = config_from_options(args, TrackerConfig)
        multiframe_config = config_from_options(args, MultiFrameConfig)
        post_config = config_from_options(args, PostprocessConfig)
    except ValueError as error:
        print(f"track: {error}", file=sys.stderr)
        return 2
    try:
        particles = read_particles_csv(args.particles)
    except TrackFileError as error:
        print(f"track: {error}", file=sys.stderr)
        return 2
    if particles.n_nan_rows:
        log(f"track: {args.particles}: skipped {particles.n_nan_rows} row(s) with an empty or non-finite "
            "x_mm/y_mm/z_mm")
    if len(particles.frame) == 0:
        print(f"track: {args.particles}: no particle with a finite position (x_mm/y_mm/z_mm are empty when "
              "locate ran without a metric calibration)", file=sys.stderr)
        return 2

    progress = None
    if not args.quiet:
        from tqdm import tqdm

        def progress(frames):
            return tqdm(frames, desc="track", unit="frame", file=sys.stderr)

    t0 = time.perf_counter()
    tracker = Tracker(tracker_config)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuntimeWarning)
        raw = multiframe_track_table(particles.frame, particles.xyz_mm, tracker_config, multiframe_config,
                                     particles.stamp_ns, progress, tracker)
    for warning in caught:
        print(f"track: warning: {warning.message}", file=sys.stderr)
    t1 = time.perf_counter()
    tracks, stats = postprocess(raw, post_config)
    t2 = time.perf_counter()
    try:
        write_tracks_csv(tracks, args.output)
    except OSError as error:
        print(f"track: {args.output}: cannot write ({error.strerror})", file=sys.stderr)
        return 2
    log(f"track: {len(particles.frame)} particles in {particles.frame.max() - particles.frame.min() + 1} frames; "
        f"{len(raw)} on raw tracks ({multiframe_config.passes}, {t1 - t0:.1f} s; particles moved up to "
        f"{tracker.max_displacement_to_spacing:.2f} mean spacings per frame, 95th percentile); "
        f"breaking removed {stats.points_removed_by_breaking} "
        f"point(s) and split {stats.splits} time(s); linkage made {stats.links} link(s); "
        f"{stats.tracks_out} tracks of >= {post_config.min_track_frames} points kept, "
        f"{stats.tracks_dropped_short} shorter dropped; {stats.points_out} rows "
        f"({stats.bridged_points} bridged) written to {args.output} ({t2 - t1:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
