"""Tracker accuracy and speed on synthetic flows with identities, side by side with trackpy.

    ./plen run plen_track track --help      # (the CLI this measures the core of)
    eval "$(./plen env 2>/dev/null)"; OMP_NUM_THREADS=1 python benchmarks/bench_tracker.py
    # issue #16's closing table, one flow per run (trackpy needs seconds per frame at 4000 on the fast flows):
    python benchmarks/bench_tracker.py --flows strong_ring --densities 1000,4000

Flows (plen_driver.synth.flows, all in the 60 mm cube of the "vortex" preset, thesis Table 10):

- ``fixed_field``: the ch. 5 dot target stepping 0.5 mm/frame in y, its pitch set so that about
  N dots are in view (dots leave and enter across the y faces); where the pitch is below twice
  the step (4000 dots: 0.95 mm) the row is marked "(aliased)": positions cannot tell the motion
  of a lattice then (`lattice_aliasing`), so it is no bar case. Issue #16's "earlier flows stay at
  >= 99.9 %" are these three flows at 1000 particles, where they were first measured;
- ``vortex_ring``: particles advected by a translating vortex ring (ch. 7), ring speed
  0.4 mm/frame so that the fastest particles (near the core) move 1.15 mm/frame, about the
  thesis's search radius r_T = 1.2 mm;
- ``droplet``: particles around a rising Hadamard-Rybczynski droplet (ch. 6), scaled to the
  same volume so that all flows share one noise model; rise speed 1.4 mm/frame (fastest
  particles ~1.05 mm/frame).
- ``strong_ring`` (plen_driver.synth.fast_flows, issue #16): a strong vortex ring held in place
  (seen from a frame moving with it, fluid streaming through at its 2.2 mm/frame self-speed),
  core particles at up to 3.8 mm/frame = one mean particle spacing at 4000 particles;
- ``turbulence``: random Fourier modes, E(k) ~ k^-5/3 from 60 to 6 mm, fastest particles
  2 mm/frame (99.9th percentile of |u|).
  These two always get the issue's measurement model: 3 % of detections missed per frame
  (``--dropout`` is for the three above), noise as below.

Noise: what the locator gives, in-plane sigma 0.02 mm and z sigma 0.4 mm (x20). The ratio is the
thesis's "out-of-plane uncertainty being roughly 20 times larger" (sec. 5.4; Table 7 smoothed:
0.34 mm out-of-plane vs 0.017 mm in-plane); 0.4 mm is also the z sigma of the calibration
residuals in sec. 5.2 (95 % within (-0.77, 0.80) mm). ``--noise thesis_raw`` uses the raw
spread of Table 7 instead: 95 % of one-frame displacements within +-0.18 mm (x) and +-4.47 mm
(z), i.e. a position sigma of 0.18 / (1.96 sqrt 2) = 0.065 mm in-plane and 1.6 mm in z.

Measures (all against the flows' identities and exact velocities):

- found by |d|: per bin of true displacement (mm/frame), the fraction of true consecutive
  detection pairs that the live tracker (and trackpy) linked;
- a95 raw / smoothed: 95 % half-width of the acceleration error (mm/frame^2), raw = second
  difference of three measured points on correct live links, smoothed = the adaptive window's;
- links ok: fraction of links (consecutive points of one track) joining the same particle;
  "live" = the streaming Tracker's tracks, "post" = after breaking/linkage/smoothing
  (measured points only), "trackpy" = trackpy.link on the same detections;
- yield: fraction of ground-truth particle-frames (detections) on a kept track (>= 5 points)
  whose majority identity is theirs;
- length: mean measured points per kept track / mean frames per particle in the ground truth;
- v95 raw / fixed / adaptive: 95 % half-width (half the 2.5..97.5 percentile range) of the
  velocity error in mm/frame, per axis x/y/z: raw = one-frame displacement of correct links
  minus the true displacement; fixed / adaptive = eq. 37 velocity at measured points of correct
  tracks minus the flow's exact velocity, with the thesis's fixed +-m window
  (``smoothing_window='fixed'``, m = smoothing_half_window_frames) and with the per-frame,
  per-axis adaptive window (``'adaptive'``, plen_track.adaptive_window); ratio = raw / smoothed
  (the thesis's bar, ch. 5: more than an order of magnitude). The other post-processing columns
  (post ok, yield, length) do not depend on the window;
- tp ...: the same measures of trackpy's tracks (its tracks of >= 2 points, on the frames it
  linked), through the same post-processing (breaking, linkage, smoothing) as the live
  tracker's, so that the columns compare the linkers and not the smoothing;
- offline chain (its own table, and the middle number of the by-displacement table): the same
  measures of `plen_track.multiframe.multiframe_track_table` (forward and backward passes
  reconciled, the offline default; ``--multiframe NAME=VALUE`` overrides its settings,
  ``--no-offline`` leaves it out) beside the one forward pass and trackpy, with the CPU seconds
  (process_time) of each tracking step per 1000 frames and per million particle-frames;
- d/s met: the largest displacement-to-spacing ratio the live tracker reported (95th percentile
  of a frame's link lengths / its mean particle spacing), "(warned)" where it warned that links
  beyond ``warn_displacement_spacings`` are unreliable;
- post s fixed/adaptive: wall time of the whole post-processing with each window;
- ms/frame, cpu ms/fr: median wall and thread-CPU time of one `Tracker.next_frame` (frames 4
  on, ``--timing-repeats`` runs; single-threaded, so CPU time is what one core needs even on a
  loaded machine); trackpy's is its total link wall time / frames.

trackpy.link runs on the same detections with z scaled by A_z (= z_weight), so that its
spherical search range is the tracker's ellipsoid, search_range = the tracker's r_T for the
three slow flows, and for the fast flows the 99th percentile of the true z-weighted
displacement (an oracle: trackpy is told the motion it must reach), memory = 3 when detections
are missed, else 0.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
import warnings

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from plen_driver.synth.fast_flows import (  # noqa: E402
    StandingVortexRingFlow,
    TurbulenceLikeFlow,
    material_acceleration,
    observe,
)
from plen_driver.synth.flows import make_flow  # noqa: E402
from plen_locate.presets import get_preset  # noqa: E402
from plen_track.multiframe import MultiFrameConfig, multiframe_track_table  # noqa: E402
from plen_track.postprocess import SMOOTHING_WINDOWS, PostprocessConfig, postprocess  # noqa: E402
from plen_track.tables import RawTracks, segment_starts  # noqa: E402
from plen_track.tracker import Tracker, TrackerConfig, track_table  # noqa: E402

# the fastest particles move about r_T = 1.2 mm (the thesis's search radius) per frame
FLOW_SPEED = {"vortex_ring": {"translation_fraction": 1 / 150},      # ring 0.4, peak 1.15 mm/frame
              "droplet": {"rise_speed_mm_per_frame": 1.4}}          # peak ~1.05 mm/frame
FAST_FLOWS = {"strong_ring": StandingVortexRingFlow, "turbulence": TurbulenceLikeFlow}
FAST_MISSING = 0.03
NOISE = {"locator": (0.02, 0.4), "thesis_raw": (0.065, 1.6)}
MIN_TRACK = 5
DISPLACEMENT_BINS_MM = (0.0, 0.3, 0.6, 1.0, 1.5, 2.5, 4.0, np.inf)


def ground_truth(flow_name: str, n_particles: int, n_frames: int, seed: int, volume: np.ndarray):
    """Per detection: frame, id, true xyz, exact velocity (mm/frame), acceleration (mm/frame^2)."""
    if flow_name == "fixed_field":
        extent = volume[:2, 1] - volume[:2, 0]
        spacing = float(np.sqrt(extent.prod() / n_particles))
        flow = make_flow("fixed_field_y", volume, n_frames=n_frames, spacing_mm=spacing, dot_diameter_mm=spacing / 20)
    else:
        flow = make_flow(flow_name, volume, n_particles=n_particles, seed=seed, **FLOW_SPEED[flow_name])
    frames, ids, xyz, vel, acc = [], [], [], [], []
    for k in range(n_frames):
        i, p = flow.positions(k)
        i2, v = flow.velocity(k)
        assert np.array_equal(i, i2)
        inside = np.all((p >= volume[:, 0]) & (p <= volume[:, 1]), axis=1)
        frames.append(np.full(inside.sum(), k))
        ids.append(i[inside])
        xyz.append(p[inside])
        vel.append(v[inside])
        acc.append(material_acceleration(flow, p[inside], float(k)))
    return tuple(np.concatenate(c) for c in (frames, ids, xyz, vel, acc))


def lattice_aliasing(flow_name: str, n_particles: int, volume: np.ndarray) -> str:
    """For the dot lattice (fixed_field): a note when its pitch is below twice its step per frame, else "".

    Then the dot one pitch behind each dot's new position lies nearer to it than its true partner,
    and a lattice is the same after a one-pitch shift: positions alone cannot tell the motion, for
    any two-frame (or nearest-partner) linker. Such a row is physically ambiguous, not a tracker
    result to hold against a bar. (The issue's earlier flows were measured at 1000 particles, where
    the pitch is 1.9 mm against the 0.5 mm step.)"""
    if flow_name != "fixed_field":
        return ""
    extent = volume[:2, 1] - volume[:2, 0]
    pitch = float(np.sqrt(extent.prod() / n_particles))
    flow = make_flow("fixed_field_y", volume, n_frames=1, spacing_mm=pitch, dot_diameter_mm=pitch / 20)
    step = float(np.linalg.norm(flow.step_mm))
    if pitch >= 2.0 * step:
        return ""
    return f"aliased: lattice pitch {pitch:.2f} mm < 2 x step {step:.2f} mm"


def link_fraction(track_id, frame, truth):
    """Correct links / links over consecutive rows of tracks sorted by (track, frame)."""
    order = np.lexsort((frame, track_id))
    t, g = track_id[order], truth[order]
    same = t[1:] == t[:-1]
    return float((g[1:][same] == g[:-1][same]).mean()) if same.any() else float("nan"), int(same.sum())


def majority_ok(track_id, truth):
    """Per row: does the row's identity equal the majority identity of its track?"""
    order = np.lexsort((truth, track_id))
    t, g = track_id[order], truth[order]
    runs = segment_starts(t * (int(g.max()) + 1) + g)            # runs of (track, identity)
    run_len = np.diff(np.r_[runs, len(t)])
    run_track = t[runs]
    best = {}
    for tr, length, gid in zip(run_track.tolist(), run_len.tolist(), g[runs].tolist()):
        if length > best.get(tr, (0, -1))[0]:
            best[tr] = (length, gid)
    majority = np.array([best[tr][1] for tr in t.tolist()])
    ok = np.empty(len(t), dtype=bool)
    ok[order] = majority == g
    return ok


def half_width_95(err):
    """Half the width of the central 95 % interval of each column."""
    lo, hi = np.percentile(err, [2.5, 97.5], axis=0)
    return (hi - lo) / 2


def detections(flow_name, n_particles, n_frames, args, noise, rng):
    """frame, id, true xyz, velocity, acceleration, measured xyz and the missed fraction of a case."""
    volume = np.asarray(get_preset("vortex").volume_mm, dtype=np.float64)
    if flow_name in FAST_FLOWS:
        flow = FAST_FLOWS[flow_name](volume, n_particles=n_particles, seed=args.seed)
        obs = observe(flow, n_frames, args.seed, (noise[0], noise[0], noise[1]), FAST_MISSING)
        return (obs.frame, obs.particle_id, obs.true_xyz_mm, obs.true_velocity_mm_per_frame,
                obs.true_acceleration_mm_per_frame2, obs.measured_xyz_mm, FAST_MISSING)
    frame, gid, true_xyz, true_vel, true_acc = ground_truth(flow_name, n_particles, n_frames, args.seed, volume)
    order = np.lexsort((rng.random(len(frame)), frame))          # shuffled within each frame
    frame, gid, true_xyz, true_vel, true_acc = (c[order] for c in (frame, gid, true_xyz, true_vel, true_acc))
    if args.dropout > 0:                                         # detections the locator missed
        seen = rng.random(len(frame)) >= args.dropout
        frame, gid, true_xyz, true_vel, true_acc = (c[seen] for c in (frame, gid, true_xyz, true_vel, true_acc))
    meas = true_xyz + rng.normal(size=true_xyz.shape) * [noise[0], noise[0], noise[1]]
    return frame, gid, true_xyz, true_vel, true_acc, meas, args.dropout


def true_steps(frame, gid):
    """Row pairs (a, b): the same particle detected in consecutive frames."""
    key = gid * (int(frame.max()) + 2) + frame
    order = np.argsort(key)
    k = key[order]
    consecutive = np.flatnonzero(k[1:] - k[:-1] == 1)
    same = gid[order][consecutive] == gid[order][consecutive + 1]
    return order[consecutive[same]], order[consecutive[same] + 1]


def found_by_displacement(label, frame, gid, true_xyz):
    """Fraction of true consecutive pairs linked (same label on both rows), per displacement bin.

    label (P,) int per detection, -1 if none."""
    a, b = true_steps(frame, gid)
    d = np.linalg.norm(true_xyz[b] - true_xyz[a], axis=1)
    found = (label[a] >= 0) & (label[a] == label[b])
    bins = np.digitize(d, DISPLACEMENT_BINS_MM[1:-1])
    n_bins = len(DISPLACEMENT_BINS_MM) - 1
    total = np.bincount(bins, minlength=n_bins)
    hit = np.bincount(bins, weights=found, minlength=n_bins)
    return hit / np.maximum(total, 1), total


def measure_tracks(raw, frame, gid, true_xyz, true_vel, true_acc, post_config, n_detections):
    """Everything the table reports about one set of raw tracks (live tracker or trackpy) against the truth.

    Links ok, found by displacement bin, raw velocity/acceleration errors of correct links, and after
    `postprocess` (each smoothing window): post ok, yield, mean length and the smoothed errors."""
    row = {}
    row["ok"], row["links"] = link_fraction(raw.track_id, raw.frame, gid[raw.detection])
    # velocity errors, raw: one-frame displacements of correct links
    r_order = np.lexsort((raw.frame, raw.track_id))
    rt, rf, rx, rd = raw.track_id[r_order], raw.frame[r_order], raw.xyz_mm[r_order], raw.detection[r_order]
    step = (rt[1:] == rt[:-1]) & (rf[1:] - rf[:-1] == 1) & (gid[rd[1:]] == gid[rd[:-1]])
    raw_err = (rx[1:] - rx[:-1])[step] - (true_xyz[rd[1:]] - true_xyz[rd[:-1]])[step]
    row["v95_raw"] = half_width_95(raw_err) if step.any() else np.full(3, np.nan)
    triple = step[:-1] & step[1:] & (rt[2:] == rt[:-2])
    raw_acc = (rx[2:] - 2 * rx[1:-1] + rx[:-2])[triple] - true_acc[rd[1:-1]][triple]
    row["a95_raw"] = half_width_95(raw_acc) if triple.any() else np.full(3, np.nan)
    label = np.full(len(frame), -1)
    label[raw.detection] = raw.track_id
    row["found"], row["bin_total"] = found_by_displacement(label, frame, gid, true_xyz)
    smoothed, row["post_s"] = {}, {}
    for window in SMOOTHING_WINDOWS:     # breaking and linkage are the same for both
        t0 = time.perf_counter()
        smoothed[window] = postprocess(raw, dataclasses.replace(post_config, smoothing_window=window))
        row["post_s"][window] = time.perf_counter() - t0
    tracks, row["stats"] = smoothed[post_config.smoothing_window]
    measured = tracks.detection >= 0
    det = tracks.detection[measured]
    row["post_ok"], _ = link_fraction(tracks.track_id[measured], tracks.frame[measured], gid[det])
    ok = majority_ok(tracks.track_id[measured], gid[det]) if measured.any() else np.zeros(0, bool)
    row["yield"] = ok.sum() / n_detections
    row["length"] = np.bincount(tracks.track_id[measured]).mean() if measured.any() else 0.0
    for window, (window_tracks, _) in smoothed.items():
        # same tracks and rows whatever the window: only the smoothed kinematics differ
        assert np.array_equal(window_tracks.detection, tracks.detection)
        smooth_err = window_tracks.velocity_mm_per_frame[measured][ok] - true_vel[det][ok]
        row[f"v95_{window}"] = half_width_95(smooth_err) if ok.any() else np.full(3, np.nan)
    acc_err = tracks.acceleration_mm_per_frame2[measured][ok] - true_acc[det][ok]
    acc_err = acc_err[np.isfinite(acc_err).all(axis=1)]
    row["a95_smooth"] = half_width_95(acc_err) if len(acc_err) else np.full(3, np.nan)
    return row


def run_case(flow_name, n_particles, args, tracker_config, post_config, noise, rng):
    """Track one flow at one density, live and post-processed (and with trackpy), against its truth."""
    n_frames = args.fast_frames if flow_name in FAST_FLOWS else args.frames
    frame, gid, true_xyz, true_vel, true_acc, meas, missing = detections(flow_name, n_particles, n_frames, args,
                                                                          noise, rng)
    if args.z_outliers > 0:                                      # wrong depths (locator ghosts)
        bad = rng.random(len(frame)) < args.z_outliers
        meas[bad, 2] += rng.uniform(-args.z_outlier_mm, args.z_outlier_mm, int(bad.sum()))

    tracker = Tracker(tracker_config)
    with warnings.catch_warnings(record=True) as warned:
        warnings.simplefilter("always")
        c0 = time.process_time()
        raw = track_table(frame, meas, tracker_config, tracker=tracker)
        live_table_s = time.process_time() - c0
    # speed: the live tracker alone, frame by frame, repeated (the machine is shared)
    bounds = np.searchsorted(frame, np.arange(n_frames + 1))
    per_frame = [meas[bounds[k]:bounds[k + 1]] for k in range(n_frames)]
    ms, cpu_ms = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(args.timing_repeats):
            timed = Tracker(tracker_config)
            for k, xyz in enumerate(per_frame):
                t0, c0 = time.perf_counter(), time.thread_time()
                timed.next_frame(xyz, k, k)
                if k >= 4:                                            # after the start-up frames
                    ms.append((time.perf_counter() - t0) * 1e3)
                    cpu_ms.append((time.thread_time() - c0) * 1e3)
    _, per_id = np.unique(gid, return_counts=True)
    row = {"flow": flow_name, "N": n_particles, "n_per_frame": len(frame) / n_frames, "frames": n_frames,
           "gt_len": per_id.mean(), "ms": float(np.median(ms)), "cpu_ms": float(np.median(cpu_ms)),
           "ratio_met": tracker.max_displacement_to_spacing,
           "warned": any(issubclass(w.category, RuntimeWarning) for w in warned)}
    live = measure_tracks(raw, frame, gid, true_xyz, true_vel, true_acc, post_config, len(frame))
    row.update(live)
    row["live_ok"], row["live_links"] = live["ok"], live["links"]
    row["live_table_s"] = live_table_s
    if not args.no_offline:
        # the offline chain's multi-frame tracking (plen_track.multiframe): forward and backward, reconciled
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            c0 = time.process_time()
            mf_raw = multiframe_track_table(frame, meas, tracker_config, args.multiframe)
            row["mf_table_s"] = time.process_time() - c0
        mf = measure_tracks(mf_raw, frame, gid, true_xyz, true_vel, true_acc, post_config, len(frame))
        row.update({f"mf_{key}": value for key, value in mf.items()})

    if not args.no_trackpy:
        import pandas as pd
        import trackpy as tp

        tp.quiet()
        # memory bridges missed detections, but without prediction it also joins a vanished
        # particle to a newcomer; it only helps when detections are missed
        tp_memory = 3 if missing > 0 else 0
        zw = tracker_config.z_weight
        tp_frames = n_frames
        tp_range = tracker_config.search_radius_mm
        if flow_name in FAST_FLOWS:
            tp_frames = min(n_frames, args.tp_fast_frames)
            a, b = true_steps(frame, gid)
            tp_range = float(np.percentile(np.linalg.norm((true_xyz[b] - true_xyz[a]) * [1, 1, zw], axis=1), 99))
        row["tp_range"], row["tp_frames"] = tp_range, tp_frames
        rows = np.flatnonzero(frame < tp_frames)
        df = pd.DataFrame({"x": meas[rows, 0], "y": meas[rows, 1], "zw": meas[rows, 2] * zw, "frame": frame[rows],
                           "row": rows})
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            linked = tp.link(df, tp_range, pos_columns=["x", "y", "zw"], memory=tp_memory,
                             adaptive_stop=0.05 * tp_range, adaptive_step=0.9)
        row["tp_ms"] = (time.perf_counter() - t0) * 1e3 / tp_frames
        # trackpy's tracks (singletons dropped: our tracker reports tracks of >= 2 points) through the same
        # measures and post-processing as the live tracker's, on the frames it linked
        particle, det = linked["particle"].to_numpy(), linked["row"].to_numpy()
        on_track = np.bincount(particle)[particle] >= 2
        tp_raw = RawTracks(particle[on_track], frame[det[on_track]], meas[det[on_track]], det[on_track]).sorted()
        sub = np.zeros(len(frame), np.int64) - 1
        sub[rows] = np.arange(len(rows))           # rows -> the sub-table of the frames trackpy saw
        tp_raw = RawTracks(tp_raw.track_id, tp_raw.frame, tp_raw.xyz_mm, sub[tp_raw.detection])
        tp_row = measure_tracks(tp_raw, frame[rows], gid[rows], true_xyz[rows], true_vel[rows], true_acc[rows],
                                post_config, len(rows))
        row.update({f"tp_{key}": value for key, value in tp_row.items()})
    return row


def fmt3(v):
    """Three numbers as 'a/b/c' with 3 decimals."""
    return "/".join(f"{x:.3f}" for x in v)


def fmt4(v):
    """Three numbers as 'a/b/c' with 4 decimals."""
    return "/".join(f"{x:.4f}" for x in v)


def main(argv=None):
    """Run the benchmark and print its table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--fast-frames", type=int, default=40, help="frames of strong_ring and turbulence")
    parser.add_argument("--tp-fast-frames", type=int, default=8,
                        help="frames trackpy links of the fast flows (with its oracle search range: seconds per frame)")
    parser.add_argument("--densities", default="250,1000,4000")
    parser.add_argument("--flows", default="fixed_field,vortex_ring,droplet,strong_ring,turbulence")
    parser.add_argument("--noise", choices=sorted(NOISE), default="locator")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--no-trackpy", action="store_true")
    parser.add_argument("--no-offline", action="store_true",
                        help="without the offline multi-frame chain's rows (plen_track.multiframe)")
    parser.add_argument("--multiframe", default="", help="MultiFrameConfig overrides, e.g. lookahead_radius_mm=0.5")
    parser.add_argument("--dropout", type=float, default=0.0, help="fraction of detections missed at random")
    parser.add_argument("--timing-repeats", type=int, default=3)
    parser.add_argument("--z-outliers", type=float, default=0.0,
                        help="fraction of detections whose z is off by up to --z-outlier-mm (uniform)")
    parser.add_argument("--z-outlier-mm", type=float, default=10.0)
    parser.add_argument("--tracker", default="",
                        help="TrackerConfig overrides, e.g. prediction_radius_mm=0.3,z_weight=0.05")
    parser.add_argument("--post", default="", help="PostprocessConfig overrides")
    args = parser.parse_args(argv)

    def overrides(text, cls):
        base = cls()
        out = {}
        for item in filter(None, text.split(",")):
            key, value = item.split("=")
            out[key] = type(getattr(base, key))(value) if not isinstance(getattr(base, key), bool) else value == "True"
        return cls(**out)

    tracker_config = overrides(args.tracker, TrackerConfig)
    args.multiframe = overrides(args.multiframe, MultiFrameConfig)
    post_config = overrides(args.post, PostprocessConfig)
    noise = NOISE[args.noise]
    print(f"# {args.frames} frames ({args.fast_frames} for {', '.join(FAST_FLOWS)}, trackpy on their first "
          f"{args.tp_fast_frames}), noise sigma {noise[0]} mm in-plane / {noise[1]} mm z ({args.noise}), "
          f"{100 * args.dropout:g} % detections missed, {100 * args.z_outliers:g} % z outliers "
          f"(+-{args.z_outlier_mm:g} mm), seed {args.seed}")
    print(f"# {tracker_config}")
    print(f"# {post_config}")
    header = ("flow", "N", "N/frame", "live ok", "tp ok", "post ok", "tp post ok", "yield", "tp yield", "length",
              "tp len", "GT len", "v95 raw x/y/z", "tp v95 raw x/y/z", "v95 fixed x/y/z", "v95 adaptive x/y/z",
              "tp v95 adaptive x/y/z", "ratio adaptive", "a95 raw x/y/z", "tp a95 raw x/y/z", "a95 smoothed x/y/z",
              "tp a95 smoothed x/y/z", "d/s met", "ms/frame", "cpu ms/fr", "tp ms/fr", "tp range/frames",
              "post s fixed/adaptive")
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    nan3 = np.full(3, np.nan)
    by_bin, notes = [], []
    volume = np.asarray(get_preset("vortex").volume_mm, dtype=np.float64)
    with warnings.catch_warnings():      # load the compiled kernels before anything is timed
        warnings.simplefilter("ignore")
        track_table(np.repeat(np.arange(3), 20), np.random.default_rng(0).uniform(0, 30, (60, 3)), tracker_config)
    for flow_name in args.flows.split(","):
        for n in (int(d) for d in args.densities.split(",")):
            # one stream per case: a row does not depend on which other rows ran
            rng = np.random.default_rng([args.seed, sum(map(ord, flow_name)), n])
            r = run_case(flow_name, n, args, tracker_config, post_config, noise, rng)
            ratio = r["v95_raw"] / r["v95_adaptive"]
            note = lattice_aliasing(flow_name, n, volume)
            if note:
                notes.append(f"# {flow_name} at {n}: {note}: positions cannot tell the motion (no bar case)")
            cells = (flow_name + (" (aliased)" if note else ""), n, f"{r['n_per_frame']:.0f}",
                     f"{100 * r['live_ok']:.2f}",
                     f"{100 * r.get('tp_ok', np.nan):.2f}", f"{100 * r['post_ok']:.2f}",
                     f"{100 * r.get('tp_post_ok', np.nan):.2f}", f"{100 * r['yield']:.1f}",
                     f"{100 * r.get('tp_yield', np.nan):.1f}", f"{r['length']:.1f}",
                     f"{r.get('tp_length', np.nan):.1f}", f"{r['gt_len']:.1f}", fmt3(r["v95_raw"]),
                     fmt3(r.get("tp_v95_raw", nan3)), fmt4(r["v95_fixed"]), fmt4(r["v95_adaptive"]),
                     fmt4(r.get("tp_v95_adaptive", nan3)), "/".join(f"{x:.1f}" for x in ratio),
                     fmt3(r["a95_raw"]), fmt3(r.get("tp_a95_raw", nan3)), fmt4(r["a95_smooth"]),
                     fmt4(r.get("tp_a95_smooth", nan3)), f"{r['ratio_met']:.2f}{' (warned)' if r['warned'] else ''}",
                     f"{r['ms']:.2f}", f"{r['cpu_ms']:.2f}", f"{r.get('tp_ms', np.nan):.1f}",
                     f"{r.get('tp_range', np.nan):.2f}/{r.get('tp_frames', 0)}",
                     f"{r['post_s']['fixed']:.2f}/{r['post_s']['adaptive']:.2f}")
            print("| " + " | ".join(str(c) for c in cells) + " |", flush=True)
            print(f"#   {r['stats']}", file=sys.stderr)
            by_bin.append(r)
    print("\n".join(notes))
    if not args.no_offline:
        offline_table(by_bin, args.multiframe)
    edges = DISPLACEMENT_BINS_MM
    names = [f"{lo:g}-{hi:g}" if np.isfinite(hi) else f">{lo:g}" for lo, hi in zip(edges[:-1], edges[1:])]
    print("\nTrue consecutive pairs linked, by true displacement (mm/frame): live tracker % / offline multi-frame % / "
          "trackpy % (pairs)")
    print("| flow | N | " + " | ".join(names) + " |")
    print("|" + "---|" * (len(names) + 2))
    for r in by_bin:
        nan = np.full(len(names), np.nan)
        tp_found, mf_found = r.get("tp_found", nan), r.get("mf_found", nan)
        cells = [f"{100 * f:.1f} / {100 * m:.1f} / {100 * t:.1f} ({c})" if c else "-" for f, m, t, c in
                 zip(r["found"], mf_found, tp_found, r["bin_total"])]
        print(f"| {r['flow']} | {r['N']} | " + " | ".join(cells) + " |")


def offline_table(rows, multiframe):
    """The offline chain's rows: the live tracker's one pass, the multi-frame chain and trackpy side by side.

    Links ok before / after post-processing, yield, mean track length, velocity 95 % (adaptive window)
    and the CPU seconds of the tracking step (one pass: `track_table`; multi-frame:
    `multiframe_track_table`) per 1000 frames and per million particle-frames."""
    print(f"\nOffline chain ({multiframe}): live = one forward pass (track_table), mf = multiframe_track_table, "
          "tp = trackpy; post = after breaking/linkage/smoothing")
    header = ("flow", "N", "ok live / mf / tp", "post ok live / mf / tp", "yield live / mf / tp",
              "length live / mf / tp / GT", "mf v95 adaptive x/y/z", "cpu s per 1000 frames live / mf",
              "cpu s per 1e6 particle-frames live / mf")
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for r in rows:
        per_k = 1000.0 / r["frames"]
        per_m = 1e6 / (r["n_per_frame"] * r["frames"])
        cells = (r["flow"], r["N"],
                 f"{100 * r['live_ok']:.2f} / {100 * r['mf_ok']:.2f} / {100 * r.get('tp_ok', np.nan):.2f}",
                 f"{100 * r['post_ok']:.2f} / {100 * r['mf_post_ok']:.2f} / {100 * r.get('tp_post_ok', np.nan):.2f}",
                 f"{100 * r['yield']:.1f} / {100 * r['mf_yield']:.1f} / {100 * r.get('tp_yield', np.nan):.1f}",
                 f"{r['length']:.1f} / {r['mf_length']:.1f} / {r.get('tp_length', np.nan):.1f} / {r['gt_len']:.1f}",
                 fmt4(r["mf_v95_adaptive"]), f"{r['live_table_s'] * per_k:.1f} / {r['mf_table_s'] * per_k:.1f}",
                 f"{r['live_table_s'] * per_m:.1f} / {r['mf_table_s'] * per_m:.1f}")
        print("| " + " | ".join(str(c) for c in cells) + " |")


if __name__ == "__main__":
    main()
