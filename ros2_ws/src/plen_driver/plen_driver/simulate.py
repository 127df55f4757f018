"""simulate: write a synthetic R5 recording (frames or a bag, white image, calibration, truth).

A thin command line over `plen_locate.synth.recording`; see there for the layout. Example::

    simulate --preset vortex --flow vortex_ring --particles 1000 --frames 50 --fps 20 \\
             --format mcap -o results/vortex_sim
"""
from __future__ import annotations

import argparse
import sys
import time

from plen_locate.presets import PRESETS
from plen_locate.synth.flows import FLOW_NAMES
from plen_locate.synth.recording import FORMATS, RecordingConfig, write_recording


def build_parser() -> argparse.ArgumentParser:
    """The command line options of ``simulate``."""
    parser = argparse.ArgumentParser(prog="simulate", description=__doc__.split("\n")[0].split(": ", 1)[1])
    parser.add_argument("--preset", default="macro_f2.4", choices=sorted(PRESETS), help="camera preset")
    parser.add_argument("--flow", default="vortex_ring", choices=FLOW_NAMES, help="flow (sized for the preset volume)")
    parser.add_argument("--particles", type=int, default=1000, help="particles of the advected flows")
    parser.add_argument("--frames", type=int, default=10, help="number of frames")
    parser.add_argument("--fps", type=float, default=10.0, help="frame rate (Hz): sets the stamps")
    parser.add_argument("--seed", type=int, default=0, help="random seed (same seed, same bytes)")
    parser.add_argument("--format", dest="fmt", default="png", choices=FORMATS, help="image files or rosbag2 storage")
    parser.add_argument("--bit-depth", type=int, default=8, choices=(8, 16), help="mono8 or mono16")
    parser.add_argument("--start-ns", type=int, default=0, help="stamp of frame 0 (ns)")
    parser.add_argument("--npz", action="store_true", help="also write ground_truth.npz with every micro-image")
    parser.add_argument("-o", "--output", required=True, help="output directory (created)")
    parser.add_argument("--jobs", type=int, default=1, help="render in this many processes (same bytes)")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``simulate`` with the command line ``argv`` (default: sys.argv); returns the exit status."""
    args = build_parser().parse_args(argv)
    try:
        config = RecordingConfig(preset=args.preset, flow=args.flow, n_particles=args.particles,
                                 n_frames=args.frames, fps=args.fps, seed=args.seed, fmt=args.fmt,
                                 bit_depth=args.bit_depth, start_ns=args.start_ns, write_npz=args.npz)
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
