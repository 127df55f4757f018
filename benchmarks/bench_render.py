"""Synthetic R5 render speed: median ms per 2048x2048 mono8 frame on one core.

For 250 / 1000 / 4000 particles seeded uniformly in the preset's volume, renders ``--repeats``
frames and prints the median total time and its parts (object->image, stamps, sensor noise
and quantisation), plus the micro-images per frame. Run inside the workspace environment:

    eval "$(./plen env 2>/dev/null)"
    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/bench_render.py [--preset macro_f2.4] [--repeats 7]
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(variable, "1")  # one core, before numpy loads

import numpy as np  # noqa: E402

from plen_driver.synth.render import SyntheticCamera  # noqa: E402
from plen_driver.synth.truth import Particles  # noqa: E402
from plen_locate.presets import get_preset  # noqa: E402


def main() -> None:
    """Time the renderer and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="macro_f2.4")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--counts", type=int, nargs="+", default=[250, 1000, 4000])
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    preset = get_preset(args.preset)
    started = time.perf_counter()
    camera = SyntheticCamera.from_preset(args.preset)
    build_s = time.perf_counter() - started
    volume = np.asarray(preset.volume_mm)
    rng = np.random.default_rng(0)
    print(f"preset {args.preset}, 2048x2048 mono8, one core, median of {args.repeats} frames "
          f"(camera set-up {build_s * 1e3:.0f} ms, once)")
    print(f"{'particles':>9} {'total ms':>9} {'model ms':>9} {'stamps ms':>10} {'sensor ms':>10} {'micro-images':>13}")
    for count in args.counts:
        totals, models, stamps, sensors, micro_counts = [], [], [], [], []
        for repeat in range(args.repeats):
            xyz = volume[:, 0] + (volume[:, 1] - volume[:, 0]) * rng.random((count, 3))
            particles = Particles(np.arange(count), xyz, np.mean(preset.particle_diameters_mm))
            t0 = time.perf_counter()
            points = camera.image_points(particles)
            t1 = time.perf_counter()
            signal, micro = camera.signal_e(points, particles.ids)
            signal += camera.background_e()
            t2 = time.perf_counter()
            image = camera.digitize(camera.expose(signal, rng), 8)
            t3 = time.perf_counter()
            # the same work as SyntheticCamera.render, timed in parts
            assert image.dtype == np.uint8
            totals.append(t3 - t0)
            models.append(t1 - t0)
            stamps.append(t2 - t1)
            sensors.append(t3 - t2)
            micro_counts.append(len(micro))
        print(f"{count:>9} {1e3 * statistics.median(totals):>9.0f} {1e3 * statistics.median(models):>9.1f} "
              f"{1e3 * statistics.median(stamps):>10.0f} {1e3 * statistics.median(sensors):>10.0f} "
              f"{int(statistics.median(micro_counts)):>13}")


if __name__ == "__main__":
    main()
