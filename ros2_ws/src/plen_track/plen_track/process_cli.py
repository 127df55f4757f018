"""process: the whole chain offline over a recording, without DDS: locate + track + figures.

    process BAG -o results/ --calibration camera.yaml --white white.png [--jobs N] [--truth ground_truth.csv]
    process BAG -o results/ ... --scheduler tcp://HOST:PORT   (locate on a dask.distributed cluster's workers)
    process RECORDING_DIR -o results/          (a `simulate` recording: its bag, calibration, white, truth)

Writes ``particles.csv`` (the `locate` CSV), ``tracks.csv`` (the `track` CSV), the track views and
velocity histograms as PNG, ``tracks_3d.gif`` (the smoothed tracks in 3D cycling through groups of
frames, coloured by speed: at most ``--animation-frames`` pictures and the 500 longest tracks) and
``summary.txt``; with ground truth the summary scores the run.
Locating runs in ``--jobs`` processes, or on the workers of a dask.distributed scheduler
(``--scheduler``: each worker reads its frame ranges of the bag itself; see `plen_locate.cluster`),
so archives are reprocessed as fast as the cores, or the hosts, allow.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from plen_locate import topics
from plen_track.multiframe import PASSES, MultiFrameConfig
from plen_track.plots import animate_tracks_3d
from plen_track.report import FrameParticles, analyse, summary_lines, write_figures
from plen_track.tracks_io import TrackFileError, read_particles_csv, write_tracks_csv


def recording_defaults(source: Path) -> dict[str, Path | None]:
    """Inputs of a `simulate` recording directory (None where absent)."""
    if not (source / "recording.yaml").is_file():
        return {}
    found = lambda *names: next((source / n for n in names if (source / n).exists()), None)  # noqa: E731
    return {"bag": found("bag"), "frames": found("frames"), "calibration": found("calibration.yaml"),
            "white": found("white.png", "white.tiff"), "truth": found("ground_truth.csv")}


def main(argv: list[str] | None = None) -> int:
    """Run ``process`` with the command line ``argv`` (default: sys.argv); returns the exit status."""
    parser = argparse.ArgumentParser(prog="process", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("source", type=Path, help="bag, split recording, image directory, or simulate recording")
    parser.add_argument("-o", "--output", type=Path, required=True, help="results directory (created)")
    parser.add_argument("--calibration", type=Path, help="calibration YAML (default: the recording's)")
    parser.add_argument("--white", type=Path, help="white image (default: the recording's)")
    parser.add_argument("--truth", type=Path, help="ground_truth.csv to score against (default: the recording's)")
    parser.add_argument("--topic", default=topics.IMAGE_RAW, help="image topic of a bag (default %(default)s)")
    parser.add_argument("--jobs", type=int, default=2, help="locator processes (default %(default)s)")
    parser.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                        help="locate on this dask.distributed scheduler's workers instead of --jobs processes")
    parser.add_argument("--scheduler-timeout", type=float, default=10.0, metavar="S",
                        help="seconds to reach the scheduler and find a worker (default %(default)s)")
    parser.add_argument("--fps", type=float, default=10.0, help="frame rate: stamps of image files, units of figures")
    parser.add_argument("--animation-frames", type=int, default=60,
                        help="most pictures in tracks_3d.gif, spread over the run (0: none; default %(default)s)")
    parser.add_argument("--passes", choices=PASSES, default=MultiFrameConfig().passes,
                        help="tracking passes: forward_backward (links of both reconciled, plen_track.multiframe) "
                        "or forward (the live tracker's one pass); default %(default)s")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)

    defaults = recording_defaults(args.source)
    calibration = args.calibration or defaults.get("calibration")
    white = args.white or defaults.get("white")
    truth_path = args.truth or defaults.get("truth")
    if calibration is None or white is None:
        parser.error("--calibration and --white are needed (or give a simulate recording directory)")
    from plen_locate import locate_cli
    from plen_locate.sources import is_bag, list_image_files

    source = defaults.get("bag") or defaults.get("frames") or args.source
    args.output.mkdir(parents=True, exist_ok=True)
    particles_csv = args.output / "particles.csv"
    where = (["--scheduler", args.scheduler, "--scheduler-timeout", str(args.scheduler_timeout)] if args.scheduler
             else ["--jobs", str(args.jobs)])
    locate_args = ["--calibration", str(calibration), "--white", str(white), *where,
                   "--fps", str(args.fps), "-o", str(particles_csv)] + (["--quiet"] if args.quiet else [])
    if is_bag(source):
        locate_args += ["--bag", str(source), "--topic", args.topic]
    else:
        locate_args += [str(p) for p in list_image_files(source)]
    started = time.perf_counter()
    status = locate_cli.main(locate_args)
    located_s = time.perf_counter() - started
    if status == 2:
        return 2
    try:
        table = read_particles_csv(particles_csv)
    except TrackFileError as error:
        print(f"process: {error}", file=sys.stderr)
        return 2
    particles = FrameParticles(table.frame, table.stamp_ns, table.xyz_mm)
    truth = None
    if truth_path is not None:
        from plen_locate.ground_truth import read_ground_truth_csv
        truth = read_ground_truth_csv(truth_path)
    results = analyse(particles, truth, multiframe=MultiFrameConfig(passes=args.passes))
    write_tracks_csv(results.smoothed, args.output / "tracks.csv")
    figures = write_figures(results, args.output, args.fps, args.source.name)
    if args.animation_frames > 0:
        s = results.smoothed
        figures.append(animate_tracks_3d(s.track_id, s.frame, s.xyz_mm, s.velocity_mm_per_frame,
                                         args.output / "tracks_3d.gif", title=args.source.name, fps=args.fps,
                                         max_frames=args.animation_frames))
    n_frames = results.n_frames
    by = f"the workers of {args.scheduler}" if args.scheduler else f"{args.jobs} process(es)"
    lines = [f"process: {args.source}", f"located {n_frames} frames in {located_s:.1f} s with {by}: "
             f"{n_frames / located_s:.2f} frames/s"] + summary_lines(results)
    lines += [f"wrote {particles_csv}, {args.output / 'tracks.csv'}, " + ", ".join(p.name for p in figures)]
    (args.output / "summary.txt").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return status


if __name__ == "__main__":
    sys.exit(main())
