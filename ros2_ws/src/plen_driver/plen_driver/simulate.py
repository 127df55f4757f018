"""simulate: write a synthetic R5 recording (frames or a bag, white image, calibration, truth).

A thin command line over `plen_driver.synth.recording`; see there for the layout. Example::

    simulate --preset vortex --flow vortex_ring --particles 1000 --frames 50 --fps 20 \\
             --format mcap -o results/vortex_sim
"""
from __future__ import annotations

import argparse
import sys
import time

from plen_driver.synth.recording import RecordingConfig, write_recording
from plen_locate.settings import add_options, config_from_options


def build_parser() -> argparse.ArgumentParser:
    """The command line options of ``simulate``."""
    parser = argparse.ArgumentParser(prog="simulate", description=__doc__.split("\n")[0].split(": ", 1)[1])
    add_options(parser, RecordingConfig, flags={"n_particles": "--particles", "n_frames": "--frames",
                                                 "fmt": "--format", "write_npz": "--npz"})
    parser.add_argument("-o", "--output", required=True, help="output directory (created)")
    parser.add_argument("--jobs", type=int, default=1, help="render in this many processes (same bytes)")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``simulate`` with the command line ``argv`` (default: sys.argv); returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        config = config_from_options(args, RecordingConfig)
    except ValueError as error:
        print(f"simulate: {error}", file=sys.stderr)
        return 2
    started = time.monotonic()

    def progress(done: int, total: int) -> None:
        if not args.quiet:
            print(f"\rsimulate: frame {done}/{total}", end="" if done < total else "\n", file=sys.stderr, flush=True)

    try:
        summary = write_recording(args.output, config, progress, jobs=args.jobs)
    except (OSError, ValueError, KeyError) as error:
        print(f"simulate: {error}", file=sys.stderr)
        return 1
    print(f"simulate: wrote {summary.frames} frames ({summary.particle_rows} particle rows) of {args.flow} "
          f"seen by {args.preset} to {summary.directory} in {time.monotonic() - started:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
