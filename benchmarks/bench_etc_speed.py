"""ETC locator speed: median ms per 2048 x 2048 frame at 1000 particles on one core, by stage.

    eval "$(./plen env 2>/dev/null)"
    python benchmarks/bench_etc_speed.py [--particles 1000] [--repeats 7] [--method joint-ls2]

One thread everywhere (OpenCV, BLAS, numba); the frame is the synthetic R5 of bench_etc_accuracy
(macro_f2.4, 8 bit). The numba kernels are compiled (or loaded from their cache) when the
locator is built, outside the timed calls. White correction, band-pass, peaks, lens
assignment and centroids are one pass over the frame, printed as one stage. Each stage's CPU
time (`EtcLocator.last_cpu_ms`, the thread's) and wall time (`last_timing_ms`), medians over the
runs; the CPU time of the whole call from `time.process_time`, and what it spent outside the
stages (the frame's level and background checks); apart, the CPU time of the locator's first
frame (one-off work left there lands in a live node's first latencies). On a shared machine
compare CPU times, in paired runs. Side by side: trackpy.locate on the same (white-corrected)
frame, the 2D stage only (band-pass, peaks, centroids), with a feature size matching the ETC
centroid window.
``--method``: the locator settings of `bench_etc_accuracy.FAMILY_METHODS` to time (default
``per_type``, etc_node's defaults; ``joint-ls2`` is the one whose accuracy #15 reports: its
"grouping" row is the whole joint stage, links to the last completion round).
"""
from __future__ import annotations

import os

for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import copy  # noqa: E402
import dataclasses  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_etc_accuracy import FAMILY_METHODS, camera_and_preset, particles_in_view  # noqa: E402
from plen_locate.etc import STAGES  # noqa: E402

TWO_D_STAGES = ("frame", "images")
#: the `FAMILY_METHODS` that are ETC locators with per-stage times (not the refocus ones)
ETC_METHODS = ("per_type", "per_type-ls2", "joint", "joint-ls2", "joint-ls2-db")
#: what each stage of `EtcLocator.last_timing_ms` covers
STAGE_LABELS = {"frame": "frame pass (white, band-pass, peaks, lens, centroids)",
                "images": "micro-image checks of the centroids"}


def main(argv=None):
    """Run the benchmark and print its table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--particles", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--no-trackpy", action="store_true")
    parser.add_argument("--method", default="per_type", choices=ETC_METHODS,
                        help="the locator settings (bench_etc_accuracy.FAMILY_METHODS) to time")
    parser.add_argument("--split", action="store_true",
                        help="also split the frame pass: the same pass without its centroid windows, alternating")
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    camera, preset = camera_and_preset()
    rng = np.random.default_rng(7)
    white = camera.render_white(rng, level=0.7)
    image, truth = camera.render(particles_in_view(camera, preset, args.particles, rng), rng)
    locator = FAMILY_METHODS[args.method](preset.calibration, white)
    started_cpu = time.process_time()
    locator.locate(image)  # warm-up (allocations, caches): a fresh locator's first frame, printed apart
    first_cpu_ms = 1e3 * (time.process_time() - started_cpu)
    stage_ms, stage_cpu_ms, wall_ms, cpu_ms = [], [], [], []
    for _ in range(args.repeats):
        start_wall, start_cpu = time.perf_counter(), time.process_time()
        table = locator.locate(image)
        wall_ms.append(1e3 * (time.perf_counter() - start_wall))
        cpu_ms.append(1e3 * (time.process_time() - start_cpu))
        stage_ms.append([locator.last_timing_ms.get(s, 0.0) for s in STAGES])
        stage_cpu_ms.append([locator.last_cpu_ms.get(s, 0.0) for s in STAGES])
    outside_ms = np.median(np.array(cpu_ms) - np.sum(stage_cpu_ms, axis=1))
    stage_ms = np.median(np.array(stage_ms), axis=0)
    stage_cpu_ms = np.median(np.array(stage_cpu_ms), axis=0)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"bench_etc_speed: {args.method}, {args.particles} particles, 2048x2048 mono8, one thread, "
          f"{args.repeats} runs, load average {load:.1f} on {os.cpu_count()} CPUs")
    print(f"counts: {locator.last_counts}")
    rows = [(STAGE_LABELS.get(stage, stage), f"{cpu:.1f}", f"{ms:.1f}")
            for stage, cpu, ms in zip(STAGES, stage_cpu_ms, stage_ms)]
    two_d = sum(ms for stage, ms in zip(STAGES, stage_ms) if stage in TWO_D_STAGES)
    two_d_cpu = sum(ms for stage, ms in zip(STAGES, stage_cpu_ms) if stage in TWO_D_STAGES)
    rows += [("outside the stages (level, background checks)", f"{outside_ms:.1f}", ""),
             ("2D stages", f"{two_d_cpu:.1f}", f"{two_d:.1f}"),
             ("total", f"{np.median(cpu_ms):.1f} (min {np.min(cpu_ms):.1f})",
              f"{np.median(wall_ms):.1f} (min {np.min(wall_ms):.1f})"),
             ("target (#15; #17 item 5: 12.0)", "20.0", ""),
             ("first frame of the fresh locator (not in the medians)", f"{first_cpu_ms:.1f}", "")]
    width = max(len(label) for label, *_ in rows)
    print(f"{'stage':<{width}}  {'cpu ms':>17}  {'wall ms':>17}")
    for label, cpu, wall in rows:
        print(f"{label:<{width}}  {cpu:>17}  {wall:>17}")
    print(f"particles located: {len(table)} of {len(truth)}")
    if args.split:
        print_split(locator.frame_pass, image, args.repeats)
    if args.no_trackpy:
        return
    import logging

    import trackpy

    trackpy.quiet()
    logging.getLogger("trackpy").setLevel(logging.ERROR)
    corrected = locator._correction(image.dtype)(image)  # the same input the ETC 2D stage sees
    diameter = 2 * int(np.ceil(locator.config.centroid_radius_px)) + 1
    kwargs = dict(diameter=diameter, minmass=0, separation=locator.config.peak_half_width_px + 1,
                  threshold=locator.config.noise_threshold, preprocess=True, engine="auto")
    trackpy.locate(corrected, **kwargs)  # warm-up (numba compilation if available)
    times, n_found = [], 0
    for _ in range(max(3, args.repeats // 2)):
        start = time.perf_counter()
        found = trackpy.locate(corrected, **kwargs)
        times.append(1e3 * (time.perf_counter() - start))
        n_found = len(found)
    print(f"\n2D stage side by side ({'same frame'}):")
    print(f"{'locator':<34} {'median ms':>10} {'features':>9}")
    print(f"{'ETC 2D stages (white..centroids)':<34} {two_d:>10.1f} {locator.last_counts.get('images', 0):>9d}")
    print(f"{'trackpy.locate diameter=' + str(diameter):<34} {np.median(times):>10.1f} {n_found:>9d}")


def print_split(frame_pass, image, repeats):
    """The frame pass with and without its centroid windows, alternating (thread CPU ms, medians).

    The pass without windows (a shallow copy whose `WindowSet` has no rows: `frame_kernel` then
    takes peaks and their lenses only) is white correction, band-pass and peaks; the difference
    is what the centroids cost inside the pass.
    """
    peaks_only = copy.copy(frame_pass)
    windows = frame_pass.windows
    peaks_only.windows = dataclasses.replace(windows, table=np.zeros((0,) + windows.table.shape[1:]),
                                             radius_px=np.zeros(0))
    peaks_only(image)  # warm-up
    full_ms, pixels_ms = [], []
    for _ in range(repeats):
        for passes, times in ((frame_pass, full_ms), (peaks_only, pixels_ms)):
            start = time.thread_time()
            passes(image)
            times.append(1e3 * (time.thread_time() - start))
    full, pixels = np.median(full_ms), np.median(pixels_ms)
    print(f"\nframe pass split ({repeats} alternating runs, thread CPU ms, medians):")
    print(f"{'whole pass (FramePass call)':<44} {full:>8.1f}")
    print(f"{'  white correction, band-pass, peaks, lenses':<44} {pixels:>8.1f}")
    print(f"{'  centroids (the difference)':<44} {full - pixels:>8.1f}")


if __name__ == "__main__":
    main()
