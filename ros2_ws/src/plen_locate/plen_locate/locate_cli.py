"""locate: particles of raw plenoptic frames, offline, into one CSV.

    locate --calibration camera.yaml --white WHITE FRAME [FRAME ...] -o particles.csv
    locate --calibration camera.yaml --white WHITE --bag PATH --topic /plen/image_raw -o particles.csv
    locate ... --bag PATH -o particles.csv --scheduler tcp://HOST:PORT   (on a dask.distributed cluster)

The same cores as the live nodes. Frames are PNG/TIFF files (8/16 bit, one channel), numbered
from 0 in input order and stamped ``index / --fps`` (bags keep their recorded stamps). CSV
columns: ``frame,stamp_ns,x_mm,y_mm,z_mm,x_px,y_px,virtual_depth,lens_type,n_views,residual_px,
intensity``; the metric columns are empty without a metric calibration. A frame that cannot be
read or located (truncated file, wrong size) is named on stderr, counted and skipped.

The input is cut into frame ranges (`plen_locate.frame_ranges`: image files by 32, bags by
segment, or at most ``--frames-per-task`` frames each). ``--jobs N`` runs them in N processes here,
``--scheduler`` on the workers of a dask.distributed scheduler, which read their frames from the
same paths themselves (`plen_locate.cluster`); the CSV is the same bytes either way. A range that
cannot be read (a worker without the path, a worker lost too often) is named with its worker
and its frames are counted as skipped.

Exit status: 0 when every frame was located, 1 when some were skipped (the CSV holds the
others), 2 when nothing could be done (bad calibration, white image or options, an unreadable
bag, an unreachable scheduler).
"""
from __future__ import annotations

import argparse
import csv
import math
import multiprocessing
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Iterator

from plen_locate import topics
from plen_locate.bags import BagError
from plen_locate.calibration import CalibrationError, load_calibration
from plen_locate.cluster import ClusterError
from plen_locate.frame_ranges import (
    FRAMES_PER_RANGE,
    FrameRange,
    RangeResult,
    locate_range,
    plan_bag_ranges,
    plan_file_ranges,
)
from plen_locate.locate_methods import available_methods
from plen_locate.particles import PARTICLE_COLUMNS

CSV_COLUMNS = ("frame", "stamp_ns") + PARTICLE_COLUMNS
_FLOAT_FORMAT = {"x_mm": "{:.5f}", "y_mm": "{:.5f}", "z_mm": "{:.5f}", "x_px": "{:.4f}", "y_px": "{:.4f}",
                 "virtual_depth": "{:.5f}", "residual_px": "{:.5f}", "intensity": "{:.6g}"}


def build_parser(methods) -> argparse.ArgumentParser:
    """The command line options of ``locate``."""
    parser = argparse.ArgumentParser(prog="locate", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    parser.add_argument("frames", nargs="*", type=Path, metavar="FRAME", help="raw frames (PNG/TIFF)")
    parser.add_argument("--bag", type=Path, help="read the frames from a rosbag2 bag (or split recording)")
    parser.add_argument("--topic", default=topics.IMAGE_RAW, help="image topic in --bag (default %(default)s)")
    parser.add_argument("--calibration", type=Path, required=True, help="calibration YAML")
    parser.add_argument("--method", choices=list(methods), default=next(iter(methods)),
                        help="location method (default %(default)s)")
    parser.add_argument("-o", "--output", type=Path, required=True, help="particle CSV to write")
    parser.add_argument("--jobs", type=int, default=1, help="worker processes, one locator each (default 1)")
    parser.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                        help="locate on the workers of this dask.distributed scheduler instead of --jobs: each "
                             "worker reads its frames from the bag or file paths itself (they must be readable "
                             "there under the same path)")
    parser.add_argument("--scheduler-timeout", type=float, default=10.0, metavar="S",
                        help="seconds to reach the scheduler and find a worker (default %(default)s)")
    parser.add_argument("--frames-per-task", type=int, metavar="N",
                        help=f"most frames one job or worker task locates (default: {FRAMES_PER_RANGE} image files; "
                             "a bag segment, cut only to give each job or worker a task)")
    parser.add_argument("--fps", type=float, default=10.0, help="frame rate of image files: their stamps (Hz)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    for method in methods.values():
        method.add_arguments(parser.add_argument_group(f"--method {method.name}"))
    return parser


def plan(args, min_ranges: int) -> list[FrameRange]:
    """The `FrameRange` items of the input (files or bag; one range for a method's own reader), read here."""
    if available_methods()[args.method].read_frames is not None:
        return [FrameRange(0, None)]
    if args.bag is not None:
        return plan_bag_ranges(args.bag, args.topic, min_ranges, args.frames_per_task)
    return plan_file_ranges(args.frames, args.fps, min_ranges, args.frames_per_task or FRAMES_PER_RANGE)


def run_range(args, frame_range: FrameRange, locator, where: str = "") -> RangeResult:
    """`locate_range` of one range; a method's own reader supplies the frames of its range."""
    read_frames = available_methods()[args.method].read_frames
    return locate_range(frame_range, locator, read_frames(args) if frame_range.count is None else None, where)


# ---- worker processes: one locator each ------------------------------------------------------
_WORKER_LOCATOR = None


def build_locator(args: argparse.Namespace):
    """The locator of a worker process or thread (one OpenCV thread: the workers are the parallelism)."""
    import cv2

    cv2.setNumThreads(1)
    return available_methods()[args.method].build(args, load_calibration(args.calibration))


def _init_worker(args: argparse.Namespace) -> None:
    global _WORKER_LOCATOR
    _WORKER_LOCATOR = build_locator(args)


def _run_range_in_worker(args: argparse.Namespace, frame_range: FrameRange) -> RangeResult:
    return run_range(args, frame_range, _WORKER_LOCATOR)


def _format_row(frame: int, stamp_ns: int, row) -> list[str]:
    out = [str(frame), str(stamp_ns)]
    for name in PARTICLE_COLUMNS:
        value = row[name]
        if name in _FLOAT_FORMAT:
            value = float(value)
            out.append("" if not math.isfinite(value) else _FLOAT_FORMAT[name].format(value))
        else:
            out.append(str(int(value)))
    return out


def main(argv: list[str] | None = None) -> int:
    """Run ``locate`` with the command line ``argv`` (default: sys.argv); returns the exit status."""
    methods = available_methods()
    parser = build_parser(methods)
    args = parser.parse_args(argv)
    if (args.bag is None) == (not args.frames):
        parser.error("give either FRAME files or --bag PATH")
    if args.jobs < 1 or (args.frames_per_task is not None and args.frames_per_task < 1):
        parser.error("--jobs and --frames-per-task must be at least 1")
    if args.scheduler and args.jobs != 1:
        parser.error("give --jobs (processes here) or --scheduler (a dask cluster's workers), not both")
    client = None
    try:
        calibration = load_calibration(args.calibration)
        locator = methods[args.method].build(args, calibration)  # also checks the method's inputs
        if args.scheduler:
            from plen_locate import cluster

            client = cluster.connect(args.scheduler, args.scheduler_timeout)
            ranges = cluster.plan_on_a_worker(client, args)
            results = cluster.range_results(client, args, ranges)
        else:
            ranges = plan(args, args.jobs)
            results = _range_results(args, locator, ranges)
        return _write_csv(args, ranges, results)
    except (CalibrationError, BagError, ClusterError, ValueError, OSError) as error:
        print(f"locate: {error}", file=sys.stderr)
        return 2
    finally:
        if client is not None:
            client.close()


def _write_csv(args, ranges: list[FrameRange], results: Iterator[RangeResult]) -> int:
    """Write the CSV from the range results in input order; say what was skipped; the exit status."""
    from tqdm import tqdm

    total = None if any(r.count is None for r in ranges) else sum(r.count for r in ranges)
    progress = tqdm(total=total, unit="frame", disable=args.quiet, file=sys.stderr)
    skipped = located = particles = 0
    warned: dict[str, int] = {}
    args.output.parent.mkdir(parents=True, exist_ok=True)
    with open(args.output, "w", newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(CSV_COLUMNS)
        for result in results:
            for note in result.notes:
                progress.write(f"locate: {note}", file=sys.stderr)
            for frame in result.frames:
                progress.update(1)
                if frame.error:
                    skipped += 1
                    progress.write(f"locate: skipped frame {frame.index}: {frame.error}", file=sys.stderr)
                    continue
                if frame.warning:
                    key = frame.warning.partition(":")[0]
                    if key not in warned:
                        progress.write(f"locate: warning, frame {frame.index}: {frame.warning} "
                                       "(further ones counted)", file=sys.stderr)
                    warned[key] = warned.get(key, 0) + 1
                located += 1
                particles += frame.table.shape[0]
                writer.writerows(_format_row(frame.index, frame.stamp_ns, row) for row in frame.table)
            if result.error and result.frame_range.count is None:  # the method's reader broke: nothing to count
                progress.close()
                print(f"locate: {result.error}", file=sys.stderr)
                print(f"locate: {located} frames located before the error, written to {args.output}",
                      file=sys.stderr)
                return 2
            if result.error:
                rest = result.frame_range.first + len(result.frames)
                skipped += result.frames_missing
                progress.update(result.frames_missing)
                progress.write(f"locate: {result.error}; frames {rest}-{rest + result.frames_missing - 1} of "
                               f"{result.frame_range.describe().split(' of ', 1)[1]} not located (skipped)",
                               file=sys.stderr)
    progress.close()
    print(f"locate: {located} frames, {particles} particles -> {args.output}"
          + (f"; {skipped} frames skipped" if skipped else "")
          + "".join(f"; {n} frames with warning {key}" for key, n in warned.items()), file=sys.stderr)
    return 1 if skipped else 0


def _range_results(args, locator, ranges: list[FrameRange]) -> Iterator[RangeResult]:
    """`RangeResult` of every range in input order, located here (``--jobs 1``) or in job processes."""
    if args.jobs == 1:
        for frame_range in ranges:
            yield run_range(args, frame_range, locator)
        return
    # spawn, not fork: a forked child of a process with threads (DDS, OpenCV) can deadlock
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=context, initializer=_init_worker,
                             initargs=(args,)) as pool:
        futures = [pool.submit(_run_range_in_worker, args, frame_range) for frame_range in ranges]
        for frame_range, future in zip(ranges, futures):
            try:
                yield future.result()
            except Exception as error:  # noqa: BLE001 - a job process that died or raised: its frames are counted
                yield RangeResult(frame_range, error=f"job process failed ({type(error).__name__}: {error})")


if __name__ == "__main__":
    sys.exit(main())
