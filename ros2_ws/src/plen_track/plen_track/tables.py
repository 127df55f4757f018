"""Track tables: the arrays the offline chain passes between its stages.

Rows are sorted by (track_id, frame); one row per track and frame. Positions in mm in the
camera optical frame (x right, y down, z forward), time in frames.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RawTracks:
    """Measured track points, before smoothing.

    Attributes
    ----------
    track_id : (P,) int64
    frame : (P,) int64
        Frame index of each point; strictly increasing within a track (gaps allowed).
    xyz_mm : (P, 3) float64
        Measured position [x, y, z] in mm.
    detection : (P,) int64
        Row of the point in the particle table the tracker was given (for ground-truth
        bookkeeping); -1 where unknown.
    """

    track_id: np.ndarray
    frame: np.ndarray
    xyz_mm: np.ndarray
    detection: np.ndarray

    def __post_init__(self):
        n = len(self.track_id)
        if not (len(self.frame) == len(self.detection) == n and np.shape(self.xyz_mm) == (n, 3)):
            raise ValueError("RawTracks arrays must have matching lengths and xyz_mm shape (P, 3)")

    def __len__(self) -> int:
        return len(self.track_id)

    def sorted(self) -> "RawTracks":
        """The same points sorted by (track_id, frame)."""
        order = np.lexsort((self.frame, self.track_id))
        return RawTracks(self.track_id[order], self.frame[order], self.xyz_mm[order], self.detection[order])

    def with_ids(self, track_id: np.ndarray, keep: np.ndarray | None = None) -> "RawTracks":
        """New table with relabelled tracks (and only rows where ``keep``), sorted."""
        keep = np.ones(len(self), dtype=bool) if keep is None else keep
        return RawTracks(np.asarray(track_id)[keep], self.frame[keep], self.xyz_mm[keep],
                         self.detection[keep]).sorted()

    @staticmethod
    def empty() -> "RawTracks":
        return RawTracks(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64))


@dataclass(frozen=True)
class SmoothedTracks:
    """Tracks after smoothing: one row per track and frame from its first to its last frame.

    Attributes
    ----------
    track_id, frame : (P,) int64
    xyz_mm : (P, 3) float64
        Smoothed position (eq. 36), mm.
    xyz_raw_mm : (P, 3) float64
        Measured position, NaN on frames that linkage bridged (no particle measured).
    velocity_mm_per_frame : (P, 3) float64
        Eq. 37 [u, v, w].
    acceleration_mm_per_frame2 : (P, 3) float64
        Eq. 38 [ax, ay, az].
    detection : (P,) int64
        Particle-table row of the measured point, -1 on bridged frames.
    """

    track_id: np.ndarray
    frame: np.ndarray
    xyz_mm: np.ndarray
    xyz_raw_mm: np.ndarray
    velocity_mm_per_frame: np.ndarray
    acceleration_mm_per_frame2: np.ndarray
    detection: np.ndarray

    def __len__(self) -> int:
        return len(self.track_id)


def segment_starts(labels: np.ndarray) -> np.ndarray:
    """Indices where a run of equal consecutive ``labels`` starts (labels grouped, e.g. sorted)."""
    labels = np.asarray(labels)
    if labels.size == 0:
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(np.r_[True, labels[1:] != labels[:-1]])
