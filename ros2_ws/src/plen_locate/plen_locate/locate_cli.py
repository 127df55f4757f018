"""locate: particles of raw plenoptic frames, offline, into one CSV.

    locate --calibration camera.yaml --white WHITE FRAME [FRAME ...] -o particles.csv
    locate --calibration camera.yaml --white WHITE --bag PATH --topic /plen/image_raw -o particles.csv

The same cores as the live nodes. Frames are PNG/TIFF files (8/16 bit, one channel), numbered
from 0 in input order and stamped ``index / --fps`` (bags keep their recorded stamps). CSV
columns: ``frame,stamp_ns,x_mm,y_mm,z_mm,x_px,y_px,virtual_depth,lens_type,n_views,residual_px,
intensity``; the metric columns are empty without a metric calibration. A frame that cannot be
read or located (truncated file, wrong size) is named on stderr, counted and skipped.

Exit status: 0 when every frame was located, 1 when some were skipped (the CSV holds the
others), 2 when nothing could be done (bad calibration, white image or options).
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

import numpy as np

from plen_locate import topics
from plen_locate.calibration import CalibrationError, load_calibration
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
    parser.add_argument("--fps", type=float, default=10.0, help="frame rate of image files: their stamps (Hz)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    for method in methods.values():
        method.add_arguments(parser.add_argument_group(f"--method {method.name}"))
    return parser


def frames_of(args) -> Iterator:
    """SourceFrame items of the input (files or bag, or the method's own reader), in input order."""
    from plen_locate.sources import bag_frames, image_file_frames

    read_frames = available_methods()[args.method].read_frames
    if read_frames is not None:
        yield from read_frames(args)
    elif args.bag is not None:
        yield from bag_frames(args.bag, args.topic)
    else:
        yield from image_file_frames(list(args.frames), args.fps)


# ---- worker processes: one locator each ------------------------------------------------------
_WORKER_LOCATOR = None


def _init_worker(args: argparse.Namespace) -> None:
    global _WORKER_LOCATOR
    import cv2

    cv2.setNumThreads(1)  # the processes are the parallelism
    method = available_methods()[args.method]
    _WORKER_LOCATOR = method.build(args, load_calibration(args.calibration))


def _locate_in_worker(pixels: np.ndarray) -> tuple[np.ndarray, str]:
    return _WORKER_LOCATOR.locate(pixels), _level_warning(_WORKER_LOCATOR)


def _level_warning(locator) -> str:
    """The locator's warning about the last frame's level ("key: message"), empty for none."""
    level = getattr(locator, "last_level", None)
    return f"{level.warning}: {level.message}" if level is not None and level.warning else ""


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
    if args.jobs < 1:
        parser.error("--jobs must be at least 1")
    try:
        calibration = load_calibration(args.calibration)
        locator = methods[args.method].build(args, calibration)  # also checks the method's inputs
    except (CalibrationError, ValueError, OSError) as error:
        print(f"locate: {error}", file=sys.stderr)
        return 2

    from tqdm import tqdm

    total = None if args.bag is not None else len(args.frames)
    progress = tqdm(total=total, unit="frame", disable=args.quiet, file=sys.stderr)
    skipped = located = particles = 0
    warned: dict[str, int] = {}
    args.output.parent.mkdir(parents=True, exist_ok=True)
    try:
        with open(args.output, "w", newline="") as stream:
            writer = csv.writer(stream)
            writer.writerow(CSV_COLUMNS)
            for frame, result in _results(args, locator):
                progress.update(1)
                if isinstance(result, str):
                    skipped += 1
                    progress.write(f"locate: skipped frame {frame.index}: {result}", file=sys.stderr)
                    continue
                result, warning = result
                if warning:
                    key = warning.partition(":")[0]
                    if key not in warned:
                        progress.write(f"locate: warning, frame {frame.index}: {warning} (further ones counted)",
                                       file=sys.stderr)
                    warned[key] = warned.get(key, 0) + 1
                located += 1
                particles += result.shape[0]
                writer.writerows(_format_row(frame.index, frame.stamp_ns, row) for row in result)
    except Exception as error:  # noqa: BLE001 - a bag that breaks mid-way: report what was done
        progress.close()
        print(f"locate: {error}", file=sys.stderr)
        print(f"locate: {located} frames located before the error, written to {args.output}", file=sys.stderr)
        return 2
    progress.close()
    print(f"locate: {located} frames, {particles} particles -> {args.output}"
          + (f"; {skipped} frames skipped" if skipped else "")
          + "".join(f"; {n} frames with warning {key}" for key, n in warned.items()), file=sys.stderr)
    return 1 if skipped else 0


def _results(args, locator):
    """(SourceFrame, table or error text) in input order, locating in this or in worker processes."""
    if args.jobs == 1:
        for frame in frames_of(args):
            yield frame, _locate_here(locator, frame)
        return
    window = 2 * args.jobs
    pending = []
    # spawn, not fork: a forked child of a process with threads (DDS, OpenCV) can deadlock
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=args.jobs, mp_context=context, initializer=_init_worker,
                             initargs=(args,)) as pool:
        for frame in frames_of(args):
            if frame.pixels is None:
                pending.append((frame, frame.error))
            else:
                pending.append((frame, pool.submit(_locate_in_worker, frame.pixels)))
                frame.pixels = None  # the worker has its copy
            while len(pending) >= window:
                yield _collect(*pending.pop(0))
        while pending:
            yield _collect(*pending.pop(0))


def _locate_here(locator, frame):
    if frame.pixels is None:
        return frame.error
    try:
        return locator.locate(frame.pixels), _level_warning(locator)
    except ValueError as error:
        return f"{frame.name}: {error}"


def _collect(frame, future_or_error):
    if isinstance(future_or_error, str):
        return frame, future_or_error
    try:
        return frame, future_or_error.result()
    except ValueError as error:
        return frame, f"{frame.name}: {error}"


if __name__ == "__main__":
    sys.exit(main())
