"""Figures a fluid dynamicist expects from a PTV run (matplotlib, written as PNG, no display).

- `plot_track_views`: tracks as lines in the x-y and x-z planes coloured by speed (thesis
  Figures 47-48, 54-57).
- `plot_velocity_histograms`: histograms of the u, v, w velocity components (Figures 33-36).
Positions in mm, velocities in mm/frame (mm/s when ``fps`` is given).
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

from plen_track.tables import segment_starts  # noqa: E402


def _track_segments(track_id: np.ndarray, frame: np.ndarray, xyz_mm: np.ndarray, axes: tuple[int, int]):
    """Consecutive point pairs of each track (sorted by track, frame) in the two given axes."""
    same = (track_id[1:] == track_id[:-1]) & (frame[1:] == frame[:-1] + 1)
    a, b = axes
    starts = np.stack([xyz_mm[:-1, a], xyz_mm[:-1, b]], axis=1)[same]
    ends = np.stack([xyz_mm[1:, a], xyz_mm[1:, b]], axis=1)[same]
    return np.stack([starts, ends], axis=1), same


def plot_track_views(track_id, frame, xyz_mm, velocity_mm_per_frame, path, title: str = "",
                     fps: float | None = None, max_tracks: int = 3000) -> Path:
    """Write the x-y and x-z views of tracks coloured by speed; returns the PNG path.

    Rows must be sorted by (track_id, frame). At most ``max_tracks`` tracks (the longest) are
    drawn, so that a dense run stays readable.
    """
    track_id, frame = np.asarray(track_id), np.asarray(frame)
    xyz_mm, velocity = np.asarray(xyz_mm, float), np.asarray(velocity_mm_per_frame, float)
    starts = segment_starts(track_id)
    lengths = np.diff(np.r_[starts, len(track_id)])
    if len(starts) > max_tracks:
        keep_ids = track_id[starts[np.argsort(lengths)[-max_tracks:]]]
        keep = np.isin(track_id, keep_ids)
        track_id, frame, xyz_mm, velocity = track_id[keep], frame[keep], xyz_mm[keep], velocity[keep]
    scale = fps or 1.0
    speed = np.linalg.norm(velocity, axis=1) * scale
    unit = "mm/s" if fps else "mm/frame"
    fig, panels = plt.subplots(1, 2, figsize=(13, 6), constrained_layout=True)
    finite = speed[np.isfinite(speed)]
    vmax = float(np.percentile(finite, 99)) if finite.size else 1.0
    for panel, axes, names in ((panels[0], (0, 1), ("x", "y")), (panels[1], (0, 2), ("x", "z"))):
        segments, same = _track_segments(track_id, frame, xyz_mm, axes)
        lines = LineCollection(segments, cmap="viridis", linewidths=0.8)
        lines.set_array(speed[:-1][same])
        lines.set_clim(0.0, vmax or 1.0)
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
