"""The results of one run, scored against ground truth where there is one, as text and PNG.

Shared by `demo` (live graph, read back from its recording) and `process` (offline chain): the
particles of every frame go through the offline tracking chain (`multiframe_track_table` + `postprocess`),
then the located particles, links and velocities are scored against the synthetic camera's
ground truth, and the figures are drawn. No rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from plen_locate.evaluation import LocationScore, locatable
from plen_track.multiframe import MultiFrameConfig, multiframe_track_table
from plen_track.plots import plot_track_views, plot_velocity_histograms
from plen_track.postprocess import PostprocessConfig, postprocess
from plen_track.tables import RawTracks, SmoothedTracks
from plen_track.tracker import TrackerConfig


@dataclass
class FrameParticles:
    """Particles of a run: one row per particle, frames numbered from 0 in stamp order."""

    frame: np.ndarray
    stamp_ns: np.ndarray
    xyz_mm: np.ndarray

    @staticmethod
    def from_frames(stamps_ns: list[int], xyz_per_frame: list[np.ndarray]) -> "FrameParticles":
        order = np.argsort(np.asarray(stamps_ns, np.int64), kind="stable")
        frame = np.concatenate([np.full(len(xyz_per_frame[i]), k, np.int64) for k, i in enumerate(order)] or [[]])
        stamp = np.concatenate([np.full(len(xyz_per_frame[i]), stamps_ns[i], np.int64) for i in order] or [[]])
        xyz = np.concatenate([np.asarray(xyz_per_frame[i], float).reshape(-1, 3) for i in order] or [np.zeros((0, 3))])
        return FrameParticles(frame.astype(np.int64), stamp.astype(np.int64), xyz)


@dataclass
class RunResults:
    """Everything the report prints."""

    n_frames: int
    particles_per_frame: float
    raw_tracks: RawTracks
    smoothed: SmoothedTracks
    location: LocationScore | None = None
    correct_link_fraction: float = float("nan")
    velocity_95_raw_mm_per_frame: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    velocity_95_smoothed_mm_per_frame: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))


def truth_by_stamp(truth: dict[str, np.ndarray]) -> dict[int, np.ndarray]:
    """Row indices of a ground-truth table (read_ground_truth_csv) per frame stamp."""
    order = np.argsort(truth["stamp_ns"], kind="stable")
    stamps = truth["stamp_ns"][order]
    bounds = np.flatnonzero(np.r_[True, stamps[1:] != stamps[:-1], True])
    return {int(stamps[a]): order[a:b] for a, b in zip(bounds[:-1], bounds[1:])}


def analyse(particles: FrameParticles, truth: dict[str, np.ndarray] | None = None,
            tracker: TrackerConfig | None = None, post: PostprocessConfig | None = None,
            tolerance_xy_mm: float = 0.2, tolerance_z_mm: float = 2.0,
            multiframe: MultiFrameConfig | None = None) -> RunResults:
    """Track the particles offline (``multiframe``: the passes, default forward and backward) and
    score the run against ``truth`` (optional).

    Tolerances are the semi-axes of the matching ellipsoid (see plen_locate.evaluation).
    """
    n_frames = int(particles.frame.max()) + 1 if len(particles.frame) else 0
    raw = multiframe_track_table(particles.frame, particles.xyz_mm, tracker, multiframe, particles.stamp_ns)
    smoothed, _ = postprocess(raw, post)
    results = RunResults(n_frames, len(particles.frame) / max(n_frames, 1), raw, smoothed)
    if truth is None:
        return results
    rows_of_stamp = truth_by_stamp(truth)
    truth_xyz = np.stack([truth["x_mm"], truth["y_mm"], truth["z_mm"]], 1)
    truth_velocity = np.stack([truth["u_mm_per_frame"], truth["v_mm_per_frame"], truth["w_mm_per_frame"]], 1)
    score = LocationScore(tolerance_xy_mm, tolerance_z_mm)
    views = [truth[f"n_views_t{t}"] for t in range(3) if f"n_views_t{t}" in truth]
    counted = locatable(np.stack(views, 1)) if views else np.ones(len(truth_xyz), bool)
    truth_row_of_detection = np.full(len(particles.frame), -1, np.int64)
    for f in range(n_frames):
        rows = np.flatnonzero(particles.frame == f)
        stamp = int(particles.stamp_ns[rows[0]]) if rows.size else None
        truth_rows = rows_of_stamp.get(stamp, np.zeros(0, np.int64)) if stamp is not None else np.zeros(0, np.int64)
        matching = score.add(particles.xyz_mm[rows], truth_xyz[truth_rows], counted[truth_rows])
        truth_row_of_detection[rows[matching.detected]] = truth_rows[matching.truth]
    results.location = score
    truth_id = np.where(truth_row_of_detection >= 0, truth["particle_id"][np.maximum(truth_row_of_detection, 0)], -1)

    # links: consecutive points of a raw track whose detections are the same true particle
    same_track = raw.track_id[1:] == raw.track_id[:-1]
    a, b = truth_id[raw.detection[:-1]][same_track], truth_id[raw.detection[1:]][same_track]
    known = (a >= 0) & (b >= 0)
    results.correct_link_fraction = float(np.mean(a[known] == b[known])) if known.any() else float("nan")

    # velocities: raw = forward difference over one frame, smoothed = eq. 37; truth at the detection
    step = same_track & (raw.frame[1:] == raw.frame[:-1] + 1)
    raw_velocity = (raw.xyz_mm[1:] - raw.xyz_mm[:-1])[step]
    first = truth_row_of_detection[raw.detection[:-1]][step]
    second = truth_row_of_detection[raw.detection[1:]][step]
    ok = (first >= 0) & (second >= 0)
    if ok.any():
        expected = 0.5 * (truth_velocity[first[ok]] + truth_velocity[second[ok]])
        results.velocity_95_raw_mm_per_frame = np.percentile(np.abs(raw_velocity[ok] - expected), 95, axis=0)
    measured = smoothed.detection >= 0
    rows = truth_row_of_detection[smoothed.detection[measured]]
    ok = rows >= 0
    if ok.any():
        errors = smoothed.velocity_mm_per_frame[measured][ok] - truth_velocity[rows[ok]]
        results.velocity_95_smoothed_mm_per_frame = np.percentile(np.abs(errors), 95, axis=0)
    return results


def raw_velocities(raw: RawTracks) -> tuple[np.ndarray, np.ndarray]:
    """Forward-difference velocities of consecutive points (mm/frame) and the rows they start at."""
    step = (raw.track_id[1:] == raw.track_id[:-1]) & (raw.frame[1:] == raw.frame[:-1] + 1)
    rows = np.flatnonzero(step)
    return raw.xyz_mm[rows + 1] - raw.xyz_mm[rows], rows


def write_figures(results: RunResults, directory: Path, fps: float | None, label: str) -> list[Path]:
    """Track views (raw and smoothed) and velocity histograms (raw and smoothed) as PNG."""
    directory.mkdir(parents=True, exist_ok=True)
    raw = results.raw_tracks
    velocity, rows = raw_velocities(raw)
    raw_v = np.full((len(raw), 3), np.nan)
    raw_v[rows] = velocity
    s = results.smoothed
    return [
        plot_track_views(raw.track_id, raw.frame, raw.xyz_mm, raw_v, directory / "tracks_raw.png",
                         title=f"{label}: raw tracks", fps=fps),
        plot_track_views(s.track_id, s.frame, s.xyz_mm, s.velocity_mm_per_frame, directory / "tracks_smoothed.png",
                         title=f"{label}: smoothed tracks", fps=fps),
        plot_velocity_histograms(velocity, directory / "velocity_raw.png", title=f"{label}: raw velocities", fps=fps),
        plot_velocity_histograms(s.velocity_mm_per_frame, directory / "velocity_smoothed.png",
                                 title=f"{label}: smoothed velocities", fps=fps),
    ]


def summary_lines(results: RunResults) -> list[str]:
    """The accuracy part of a run summary."""
    n_raw = len(np.unique(results.raw_tracks.track_id))
    n_smooth = len(np.unique(results.smoothed.track_id))
    lines = [f"particles per frame: {results.particles_per_frame:.1f} over {results.n_frames} frames",
             f"tracks: {n_raw} raw, {n_smooth} after breaking, linkage and smoothing (>= 5 frames)"]
    if results.location is not None:
        loc = results.location
        hw = loc.half_width_95_mm()
        lines += [
            f"located {100 * loc.located_fraction:.1f} % of {loc.n_truth} true particles imaged by >= 3 micro-images "
            "of a lens type, "
            f"ghosts {100 * loc.ghost_fraction:.1f} % of {loc.n_detected} detections "
            f"(match within {loc.tolerance_xy_mm} mm in x/y, {loc.tolerance_z_mm} mm in z)",
            f"position error 95 % half-width: x {hw[0]:.3f} mm, y {hw[1]:.3f} mm, z {hw[2]:.3f} mm",
            f"correct links: {100 * results.correct_link_fraction:.2f} %",
            "velocity error 95 % half-width (mm/frame): raw " + " ".join(
                f"{c} {v:.4f}" for c, v in zip("uvw", results.velocity_95_raw_mm_per_frame))
            + ", smoothed " + " ".join(
                f"{c} {v:.4f}" for c, v in zip("uvw", results.velocity_95_smoothed_mm_per_frame)),
        ]
    return lines
