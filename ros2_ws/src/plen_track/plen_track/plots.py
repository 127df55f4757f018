"""Figures a fluid dynamicist expects from a PTV run (matplotlib, written as PNG, no display).

- `plot_track_views`: tracks as lines in the x-y and x-z planes coloured by speed (thesis
  Figures 47-48, 54-57).
- `plot_velocity_histograms`: histograms of the u, v, w velocity components (Figures 33-36).
- `animate_tracks_3d`: the tracks in 3D, cycling through groups of frames (a GIF): the view the
  thesis found readable where still vector plots of a whole run are not (ch. 6).
Positions in mm, velocities in mm/frame (mm/s when ``fps`` is given).
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import PillowWriter  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Line3DCollection  # noqa: E402

from plen_track.tables import segment_starts  # noqa: E402


def _track_segments(track_id: np.ndarray, frame: np.ndarray, xyz_mm: np.ndarray, axes: tuple[int, ...]):
    """Consecutive point pairs of each track (sorted by track, frame) in the given axes (2 or 3 of x, y, z)."""
    same = (track_id[1:] == track_id[:-1]) & (frame[1:] == frame[:-1] + 1)
    starts = np.stack([xyz_mm[:-1, a] for a in axes], axis=1)[same]
    ends = np.stack([xyz_mm[1:, a] for a in axes], axis=1)[same]
    return np.stack([starts, ends], axis=1), same


def _longest_tracks(track_id: np.ndarray, max_tracks: int) -> np.ndarray:
    """Row mask of the ``max_tracks`` longest tracks (rows sorted by track), all rows when there are fewer."""
    starts = segment_starts(track_id)
    if len(starts) <= max_tracks:
        return np.ones(len(track_id), bool)
    lengths = np.diff(np.r_[starts, len(track_id)])
    return np.isin(track_id, track_id[starts[np.argsort(lengths, kind="stable")[-max_tracks:]]])


def _speed_scale(velocity_mm_per_frame: np.ndarray, fps: float | None) -> tuple[np.ndarray, str, float]:
    """Speeds per row (mm/s with ``fps``, else mm/frame), their unit, and the colour scale's top (99th percentile)."""
    speed = np.linalg.norm(velocity_mm_per_frame, axis=1) * (fps or 1.0)
    finite = speed[np.isfinite(speed)]
    vmax = float(np.percentile(finite, 99)) if finite.size else 1.0
    return speed, "mm/s" if fps else "mm/frame", vmax or 1.0


def plot_track_views(track_id, frame, xyz_mm, velocity_mm_per_frame, path, title: str = "",
                     fps: float | None = None, max_tracks: int = 3000) -> Path:
    """Write the x-y and x-z views of tracks coloured by speed; returns the PNG path.

    Rows must be sorted by (track_id, frame). At most ``max_tracks`` tracks (the longest) are
    drawn, so that a dense run stays readable.
    """
    track_id, frame = np.asarray(track_id), np.asarray(frame)
    xyz_mm, velocity = np.asarray(xyz_mm, float), np.asarray(velocity_mm_per_frame, float)
    keep = _longest_tracks(track_id, max_tracks)
    track_id, frame, xyz_mm, velocity = track_id[keep], frame[keep], xyz_mm[keep], velocity[keep]
    speed, unit, vmax = _speed_scale(velocity, fps)
    fig, panels = plt.subplots(1, 2, figsize=(13, 6), constrained_layout=True)
    for panel, axes, names in ((panels[0], (0, 1), ("x", "y")), (panels[1], (0, 2), ("x", "z"))):
        segments, same = _track_segments(track_id, frame, xyz_mm, axes)
        lines = LineCollection(segments, cmap="viridis", linewidths=0.8)
        lines.set_array(speed[:-1][same])
        lines.set_clim(0.0, vmax)
        panel.add_collection(lines)
        if len(xyz_mm):
            panel.set_xlim(np.nanmin(xyz_mm[:, axes[0]]), np.nanmax(xyz_mm[:, axes[0]]))
            panel.set_ylim(np.nanmax(xyz_mm[:, axes[1]]), np.nanmin(xyz_mm[:, axes[1]]))  # y, z grow downwards/away
        panel.set_xlabel(f"{names[0]} (mm)")
        panel.set_ylabel(f"{names[1]} (mm)")
        panel.set_title(f"{names[0]}-{names[1]} plane")
        panel.set_aspect("equal" if names[1] == "y" else "auto")
    fig.colorbar(lines, ax=panels, label=f"speed ({unit})", shrink=0.8)
    fig.suptitle(title or f"{len(segment_starts(track_id))} tracks")
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_velocity_histograms(velocity_mm_per_frame, path, title: str = "", fps: float | None = None,
                             bins: int = 60) -> Path:
    """Write histograms of the u, v, w components (with median and 95 % interval); returns the path."""
    velocity = np.asarray(velocity_mm_per_frame, float) * (fps or 1.0)
    unit = "mm/s" if fps else "mm/frame"
    fig, panels = plt.subplots(1, 3, figsize=(13, 4), constrained_layout=True)
    for k, (panel, name) in enumerate(zip(panels, "uvw")):
        values = velocity[:, k][np.isfinite(velocity[:, k])]
        if values.size:
            lo, median, hi = np.percentile(values, [2.5, 50, 97.5])
            panel.hist(values, bins=bins, range=(lo - 0.5 * (hi - lo), hi + 0.5 * (hi - lo)), color="steelblue")
            panel.axvline(median, color="k", lw=1)
            panel.set_title(f"{name}: median {median:.4g}, 95 % [{lo:.4g}, {hi:.4g}]", fontsize=9)
        panel.set_xlabel(f"{name} ({unit})")
        panel.set_ylabel("count")
    fig.suptitle(title)
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def animation_frames(first_frame: int, last_frame: int, max_frames: int) -> np.ndarray:
    """The recording frames that end each animation frame: every ``step``-th, at most ``max_frames`` of them.

    ``step = ceil(n / max_frames)`` for the n frames first..last, so the animation covers the whole
    run in at most ``max_frames`` pictures.
    """
    n = last_frame - first_frame + 1
    step = max(1, -(-n // max_frames))
    return np.arange(first_frame + step - 1, last_frame + step, step).clip(max=last_frame)


def animate_tracks_3d(track_id, frame, xyz_mm, velocity_mm_per_frame, path, title: str = "",
                      fps: float | None = None, max_frames: int = 60, window_frames: int = 10,
                      max_tracks: int = 500, frames_per_s: float = 8.0, dpi: int = 80) -> Path:
    """Write an animated GIF of the tracks in 3D over time, coloured by speed; returns its path.

    Each picture shows the track segments of a group of ``window_frames`` recording frames ending at
    one of `animation_frames` (at most ``max_frames`` pictures over the whole run), on fixed axes
    over the whole run, while the view turns a quarter turn about the vertical over the
    animation so that depth reads. At most ``max_tracks`` tracks (the longest) are drawn; the
    title says so when tracks were left out. Rows must be sorted by (track_id, frame); positions
    in mm in the camera optical frame (y drawn downwards), velocities in mm/frame (shown in mm/s
    when ``fps`` is given). ``frames_per_s`` is the GIF's playback rate.
    """
    track_id, frame = np.asarray(track_id), np.asarray(frame)
    xyz_mm, velocity = np.asarray(xyz_mm, float), np.asarray(velocity_mm_per_frame, float)
    n_tracks = len(segment_starts(track_id))
    keep = _longest_tracks(track_id, max_tracks)
    track_id, frame, xyz_mm, velocity = track_id[keep], frame[keep], xyz_mm[keep], velocity[keep]
    speed, unit, vmax = _speed_scale(velocity, fps)
    segments, same = _track_segments(track_id, frame, xyz_mm, (0, 2, 1))  # drawn x, z (depth), y (vertical)
    segment_end_frame, segment_speed = frame[1:][same], speed[:-1][same]
    ends = animation_frames(int(frame.min()), int(frame.max()), max_frames) if len(frame) else np.zeros(1, int)

    fig = plt.figure(figsize=(7, 6))
    axes = fig.add_subplot(projection="3d")
    lines = Line3DCollection(np.zeros((0, 2, 3)), cmap="viridis", linewidths=1.0)
    lines.set_clim(0.0, vmax)
    axes.add_collection3d(lines, autolim=False)
    finite = xyz_mm[np.isfinite(xyz_mm).all(axis=1)]
    if len(finite):
        low, high = finite.min(axis=0), finite.max(axis=0)
        axes.set_xlim(low[0], high[0])
        axes.set_ylim(low[2], high[2])
        axes.set_zlim(high[1], low[1])  # y grows downwards in the camera optical frame
    axes.set_xlabel("x (mm)")
    axes.set_ylabel("z (mm)")
    axes.set_zlabel("y (mm)")
    fig.colorbar(lines, ax=axes, label=f"speed ({unit})", shrink=0.6, pad=0.1)
    shown = f"{n_tracks} tracks" if n_tracks <= max_tracks else f"longest {max_tracks} of {n_tracks} tracks"
    path = Path(path)
    writer = PillowWriter(fps=frames_per_s)
    with writer.saving(fig, str(path), dpi):
        for k, end in enumerate(ends):
            group = (segment_end_frame > end - window_frames) & (segment_end_frame <= end)
            lines.set_segments(segments[group])
            lines.set_array(segment_speed[group])
            axes.view_init(elev=20.0, azim=-60.0 + 90.0 * k / max(len(ends) - 1, 1))
            axes.set_title(f"{title + ': ' if title else ''}{shown}, frames {max(end - window_frames + 1, 0)}-{end}",
                           fontsize=9)
            writer.grab_frame()
    plt.close(fig)
    return path
