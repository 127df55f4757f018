"""Tracker cost against density (issue #19.4): ms and MB per frame at 1k .. 100k particles per frame.

    eval "$(./plen env 2>/dev/null)"; OMP_NUM_THREADS=1 python benchmarks/bench_tracker_scale.py

Particles uniformly random in the 60 mm cube of the "vortex" preset, moving by a smooth shear
(0.3 mm/frame in x plus up to 0.2 mm/frame in y across z) with the locator's noise (0.02 mm
in-plane, 0.4 mm z). Per density: the median thread-CPU ms of `Tracker.next_frame` over the
frames after the first two (start-up: every particle is an open end there, so those frames are
reported apart as "first link ms"), the peak of Python-tracked memory (tracemalloc: numpy
arrays included) during one frame, the correct-link fraction against the identities, and
`track_table` on frames 0 and 10,000,000 (cost must not grow with the frame span).
"""
from __future__ import annotations

import argparse
import os
import time
import tracemalloc

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from plen_track.tracker import Tracker, track_table  # noqa: E402

LO, HI = np.array([-30.0, -30.0, 823.5]), np.array([30.0, 30.0, 883.5])
NOISE_MM = np.array([0.02, 0.02, 0.4])


def frames(n_particles: int, n_frames: int, seed: int):
    """[(ids, noisy shuffled xyz)] per frame of the sheared cloud."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(LO, HI, (n_particles, 3))
    shear = np.c_[np.full(n_particles, 0.3), 0.2 * (start[:, 2] - LO[2]) / (HI[2] - LO[2]), np.zeros(n_particles)]
    out = []
    for f in range(n_frames):
        ids = rng.permutation(n_particles)
        out.append((ids, start[ids] + f * shear[ids] + rng.normal(size=(n_particles, 3)) * NOISE_MM))
    return out


def run(n_particles: int, n_frames: int, seed: int) -> dict:
    """Per-frame CPU ms, peak MB and correct links of one density."""
    data = frames(n_particles, n_frames, seed)
    tracker = Tracker()
    ms, mb, correct, total = [], [], 0, 0
    for f, (ids, xyz) in enumerate(data):
        tracemalloc.start()
        c0 = time.thread_time()
        result = tracker.next_frame(xyz, f, f)
        ms.append((time.thread_time() - c0) * 1e3)
        mb.append(tracemalloc.get_traced_memory()[1] / 2 ** 20)
        tracemalloc.stop()
        links = result.links
        prev_ids = data[f - 1][0] if f else ids
        correct += int((prev_ids[links.from_particle] == ids[links.to_particle]).sum())
        total += len(links)
    steady = ms[2:] if len(ms) > 2 else ms
    return {"ms": float(np.median(steady)), "first_ms": ms[1] if len(ms) > 1 else float("nan"),
            "mb": float(max(mb)), "ok": correct / max(total, 1)}


def main(argv=None) -> None:
    """Print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--densities", default="1000,4000,30000,100000")
    parser.add_argument("--frames", type=int, default=6, help="frames per density (100k: 3)")
    parser.add_argument("--seed", type=int, default=4)
    args = parser.parse_args(argv)
    print("| particles/frame | frames | steady ms/frame (CPU) | first link ms | peak MB/frame | links ok % |")
    print("|---|---|---|---|---|---|")
    for n in (int(d) for d in args.densities.split(",")):
        n_frames = 3 if n >= 100_000 else args.frames
        r = run(n, n_frames, args.seed)
        print(f"| {n} | {n_frames} | {r['ms']:.1f} | {r['first_ms']:.1f} | {r['mb']:.0f} | {100 * r['ok']:.2f} |",
              flush=True)
    c0 = time.thread_time()
    raw = track_table(np.array([0, 10_000_000]), np.array([[1.0, 2.0, 850.0], [1.1, 2.0, 850.0]]))
    print(f"\ntrack_table on frames 0 and 10,000,000: {(time.thread_time() - c0) * 1e3:.1f} ms CPU, "
          f"{len(raw)} points on tracks")


if __name__ == "__main__":
    main()
