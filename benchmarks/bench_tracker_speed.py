"""Live tracker speed (issue #16's bar: <= 5 ms per frame at 1000 particles, <= 20 ms at 4000, one core).

    eval "$(./plen env 2>/dev/null)"
    python benchmarks/bench_tracker_speed.py                         # the table: CPU ms per frame, median and p95
    python benchmarks/bench_tracker_speed.py --stages --profile 25   # where the time goes
    # paired, alternating A/B against another checkout's plen_track (e.g. git worktree add /tmp/base c1c5d31):
    python benchmarks/bench_tracker_speed.py --against /tmp/base

What is timed is the path tracker_node runs: `plen_track.tracker.Tracker.next_frame`, one frame in, one
result out, on the fast flows of bench_tracker (the same seeded input: ``strong_ring`` and ``turbulence``
of plen_driver.synth.fast_flows, 40 frames, noise 0.02 / 0.02 / 0.4 mm, 3 % missed per frame). Per frame,
the CPU time of the calling thread (``time.thread_time``: the tracker is single-threaded, so this is what
one core needs, and it counts less of the other processes of a shared machine than wall time does);
frames 4 on (the first frames link every particle cold); ``--repeats`` runs of each case pooled; the
median and the 95th percentile over frames, and the median wall time beside them. ``--stages`` times
the tracker's steps in a separate pass (wrapping them adds a little); ``--profile N`` prints cProfile's
top N functions by own CPU time over frames 4 on.

``--against DIR`` pairs this checkout's tracker (B) with DIR's plen_track (A, imported from a renamed
copy) in one process: every frame goes to both, one right after the other, which one first
alternating frame by frame, and the table gives both medians and the median of the per-frame ratios
B/A. Both sides see the same load within milliseconds, so on a loaded machine the ratio is the figure
to trust; "same links" says whether every frame's links (track ids, frames, particles, methods) agree.
The "links sha1" column of the plain table identifies the links too (compare it between checkouts).
"""
from __future__ import annotations

import argparse
import cProfile
import hashlib
import os
import pstats
import sys
import tempfile
import time
import warnings
from collections import defaultdict
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

SKIP_FRAMES = 4
NOISE_MM = (0.02, 0.02, 0.4)
MISSING = 0.03
#: the tracker's steps timed by --stages: (object path, attribute, label)
STAGES = (("tracker.Tracker", "_predict", "predict"), ("tracker.Tracker", "_initialise", "initialise"),
          ("tracker.Tracker", "_field_round", "  field rounds"), ("tracker.Tracker", "_vote_round", "  vote"),
          ("tracker.Tracker", "_thesis_two_frame", "  thesis two-frame"), ("tracker.Tracker", "_result", "result"),
          ("tracker.Tracker", "_advance", "advance"), ("tracker", "mean_spacing_mm", "spacing"))


def frames_of(flow_name: str, n_particles: int, n_frames: int, seed: int, cache: Path | None) -> list[np.ndarray]:
    """Measured positions (N_k, 3) mm per frame of one case (cached as .npz in ``cache`` if given)."""
    path = cache / f"{flow_name}_{n_particles}_{n_frames}_{seed}.npz" if cache else None
    if path is not None and path.exists():
        data = np.load(path)
        frame, xyz = data["frame"], data["xyz"]
    else:
        from plen_driver.synth.fast_flows import StandingVortexRingFlow, TurbulenceLikeFlow, observe
        from plen_locate.presets import get_preset

        flows = {"strong_ring": StandingVortexRingFlow, "turbulence": TurbulenceLikeFlow}
        volume = np.asarray(get_preset("vortex").volume_mm, dtype=np.float64)
        obs = observe(flows[flow_name](volume, n_particles=n_particles, seed=seed), n_frames, seed, NOISE_MM, MISSING)
        frame, xyz = obs.frame, obs.measured_xyz_mm
        if path is not None:
            np.savez(path, frame=frame, xyz=xyz)
    bounds = np.searchsorted(frame, np.arange(n_frames + 1))
    return [xyz[bounds[k]:bounds[k + 1]] for k in range(n_frames)]


def time_case(frames: list[np.ndarray], repeats: int) -> dict:
    """CPU and wall ms per `Tracker.next_frame` (frames SKIP_FRAMES on), pooled over ``repeats`` runs."""
    from plen_track.tracker import Tracker

    cpu, wall = [], []
    links = hashlib.sha1()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")       # the displacement-to-spacing warning
        for repeat in range(repeats):
            tracker = Tracker()
            for k, xyz in enumerate(frames):
                c0, t0 = time.thread_time(), time.perf_counter()
                result = tracker.next_frame(xyz, k, k)
                if k >= SKIP_FRAMES:
                    cpu.append((time.thread_time() - c0) * 1e3)
                    wall.append((time.perf_counter() - t0) * 1e3)
                if repeat == 0:
                    for field in ("track_id", "from_frame", "from_particle", "to_particle", "method"):
                        links.update(np.ascontiguousarray(getattr(result.links, field), np.int64).tobytes())
    return {"cpu_median": float(np.median(cpu)), "cpu_p95": float(np.percentile(cpu, 95)),
            "wall_median": float(np.median(wall)), "frames": len(cpu), "links_sha1": links.hexdigest()[:12]}


def stage_times(frames: list[np.ndarray]) -> dict[str, float]:
    """Median CPU ms per frame of each step in `STAGES` (frames SKIP_FRAMES on), one instrumented run."""
    import plen_track.tracker as tracker_module

    spent: dict[str, float] = defaultdict(float)
    originals = []
    for owner_path, attribute, label in STAGES:
        owner = tracker_module
        for part in owner_path.split(".")[1:]:
            owner = getattr(owner, part)
        original = getattr(owner, attribute)
        originals.append((owner, attribute, original))

        def timed(*args, _original=original, _label=label, **kwargs):
            c0 = time.thread_time()
            try:
                return _original(*args, **kwargs)
            finally:
                spent[_label] += time.thread_time() - c0

        setattr(owner, attribute, timed)
    per_frame: dict[str, list[float]] = defaultdict(list)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            tracker = tracker_module.Tracker()
            for k, xyz in enumerate(frames):
                spent.clear()
                c0 = time.thread_time()
                tracker.next_frame(xyz, k, k)
                if k >= SKIP_FRAMES:
                    per_frame["total"].append(time.thread_time() - c0)
                    for _, _, label in STAGES:
                        per_frame[label].append(spent.get(label, 0.0))
    finally:
        for owner, attribute, original in originals:
            setattr(owner, attribute, original)
    return {label: float(np.median(v)) * 1e3 for label, v in per_frame.items()}


def profile(frames: list[np.ndarray], top: int) -> None:
    """cProfile (CPU time of this thread) of frames SKIP_FRAMES on, the ``top`` functions by own time."""
    from plen_track.tracker import Tracker

    profiler = cProfile.Profile(time.thread_time)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tracker = Tracker()
        for k, xyz in enumerate(frames):
            if k >= SKIP_FRAMES:
                profiler.enable()
            tracker.next_frame(xyz, k, k)
            profiler.disable()
    pstats.Stats(profiler).sort_stats("tottime").print_stats(top)


def table_header(title: str, columns: tuple[str, ...]) -> None:
    """Print ``# title`` and a markdown table's header."""
    print(f"# {title}")
    print("| " + " | ".join(columns) + " |")
    print("|" + "---|" * len(columns))


def cases(args) -> list[tuple[str, int]]:
    """(flow, particles) of every case asked for."""
    return [(flow, int(n)) for flow in args.flows.split(",") for n in args.densities.split(",")]


def renamed_copy(checkout: Path) -> str:
    """Import ``checkout``'s plen_track as the package ``plen_track_base`` (a copy with its imports
    renamed, kept in the temp folder so that numba's cache of it lasts); returns the package name."""
    source = checkout.resolve() / "ros2_ws" / "src" / "plen_track" / "plen_track"
    if not (source / "tracker.py").exists():
        raise SystemExit(f"--against: no plen_track under {source.parent}")
    digest = hashlib.sha1(b"".join(f.read_bytes() for f in sorted(source.glob("*.py")))).hexdigest()[:12]
    root = Path(tempfile.gettempdir()) / f"bench_tracker_speed_{digest}"
    package = root / "plen_track_base"
    if not (package / "tracker.py").exists():
        package.mkdir(parents=True, exist_ok=True)
        for file in source.glob("*.py"):
            text = file.read_text().replace("from plen_track.", "from plen_track_base.").replace(
                "import plen_track.", "import plen_track_base.")
            (package / file.name).write_text(text)
    sys.path.insert(0, str(root))
    return "plen_track_base"


def against(args, cache: Path | None) -> None:
    """Paired runs of DIR's plen_track (A) and this checkout's (B) in one process: every frame is
    tracked by both, one right after the other (which goes first alternates), so that both see the
    same load; per-frame CPU ms, the median of the per-frame ratios B/A, and whether the links agree."""
    import importlib

    from plen_track.tracker import Tracker

    base = importlib.import_module(renamed_copy(Path(args.against)))
    base_tracker = importlib.import_module(base.__name__ + ".tracker")
    importlib.import_module(base.__name__ + ".kernels").warm_up()     # compiles the copy once (then cached)
    table_header(f"paired in one process, every frame by A then B or B then A (alternating), {args.repeats} runs, "
                 f"frames {SKIP_FRAMES} on; CPU ms per frame (time.thread_time); A = {args.against}, B = this checkout",
                 ("flow", "N", "A median ms", "B median ms", "B/A (median of per-frame ratios)", "B/A IQR",
                  "same links"))
    for flow, n in cases(args):
        frames = frames_of(flow, n, args.frames, args.seed, cache)
        spent: dict[str, list[float]] = {"A": [], "B": []}
        same = True
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for repeat in range(args.repeats):
                trackers = {"A": base_tracker.Tracker(), "B": Tracker()}
                for k, xyz in enumerate(frames):
                    results = {}
                    for side in (("A", "B") if (k + repeat) % 2 == 0 else ("B", "A")):
                        c0 = time.thread_time()
                        results[side] = trackers[side].next_frame(xyz, k, k)
                        if k >= SKIP_FRAMES:
                            spent[side].append((time.thread_time() - c0) * 1e3)
                    for field in ("track_id", "from_frame", "from_particle", "to_particle", "method"):
                        same &= np.array_equal(getattr(results["A"].links, field), getattr(results["B"].links, field))
        a, b = np.array(spent["A"]), np.array(spent["B"])
        ratio = b / a
        q1, q3 = np.percentile(ratio, [25, 75])
        print(f"| {flow} | {n} | {np.median(a):.2f} | {np.median(b):.2f} | {np.median(ratio):.3f} | "
              f"{q1:.3f}-{q3:.3f} | {'yes' if same else 'NO'} |", flush=True)


def main(argv=None) -> None:
    """Print the table (or the A/B table, the stage times, the profile)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--flows", default="strong_ring,turbulence")
    parser.add_argument("--densities", default="1000,4000")
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cache", default="", help="folder for the generated input (.npz per case)")
    parser.add_argument("--stages", action="store_true", help="also time the tracker's steps")
    parser.add_argument("--profile", type=int, default=0, metavar="N", help="cProfile's top N functions per case")
    parser.add_argument("--against", default="", metavar="DIR", help="paired A/B against DIR's plen_track")
    args = parser.parse_args(argv)
    from plen_track.kernels import warm_up

    warm_up()
    cache = Path(args.cache) if args.cache else None
    if cache is not None:
        cache.mkdir(parents=True, exist_ok=True)
    if args.against:
        against(args, cache)
        return
    table_header(f"Tracker.next_frame, CPU ms per frame (time.thread_time), frames {SKIP_FRAMES}-{args.frames - 1} "
                 f"of {args.repeats} runs; bar <= 5 ms at 1000, <= 20 ms at 4000",
                 ("flow", "N", "particles/frame", "CPU ms median", "CPU ms p95", "wall ms median", "links sha1"))
    for flow, n in cases(args):
        frames = frames_of(flow, n, args.frames, args.seed, cache)
        r = time_case(frames, args.repeats)
        per_frame = np.mean([len(f) for f in frames])
        print(f"| {flow} | {n} | {per_frame:.0f} | {r['cpu_median']:.2f} | {r['cpu_p95']:.2f} | "
              f"{r['wall_median']:.2f} | {r['links_sha1']} |", flush=True)
        if args.stages:
            print(f"# {flow} {n}: median CPU ms per frame by step: " + ", ".join(
                f"{label.strip()} {ms:.2f}" for label, ms in stage_times(frames).items()), flush=True)
        if args.profile:
            print(f"# {flow} {n}: profile")
            profile(frames, args.profile)


if __name__ == "__main__":
    main()
