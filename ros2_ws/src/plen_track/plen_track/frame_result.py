"""What the tracker returns per frame: track states, link methods, the links and the tracks."""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class TrackState(IntEnum):
    """Track states; the values are those of plen_msgs/Track STATE_*."""

    TENTATIVE = 0   # from two-frame initialisation, fewer than min_frames_for_prediction points
    PREDICTED = 1   # continued by polynomial prediction, measured in this frame
    COASTING = 2    # predicted track without a particle in this frame; may still be bridged
    ENDED = 3       # finished in this frame


class LinkMethod(IntEnum):
    """How a link of a `FrameResult` was made."""

    PREDICTION = 0
    NEIGHBOURHOOD = 1
    NEAREST_NEIGHBOUR = 2
    FIELD = 3           # around the displacement of tracked neighbours (plen_track.initialisation)


@dataclass(frozen=True)
class FrameLinks:
    """Links made in one frame: the particle ``to_particle`` of this frame joined track
    ``track_id``, whose previous measured point is particle ``from_particle`` of frame
    ``from_frame`` (for a new track: its first point, in the previous frame)."""

    track_id: np.ndarray       # (K,) int64
    from_frame: np.ndarray     # (K,) int64
    from_particle: np.ndarray  # (K,) int64, index in that frame's positions
    to_particle: np.ndarray    # (K,) int64, index in this frame's positions
    method: np.ndarray         # (K,) int8, LinkMethod

    def __len__(self) -> int:
        return len(self.track_id)


@dataclass(frozen=True)
class FrameResult:
    """What `Tracker.next_frame` returns for one frame.

    Track arrays have one row per track that is active after this frame, plus the tracks that
    ended in it (state ENDED, reported once). Positions in mm (latest measurement; the
    prediction while coasting; the last measurement for ENDED), velocity in mm/frame and
    acceleration in mm/frame^2 from the rolling polynomial at this frame (at the last measured
    frame for ENDED).
    """

    frame_index: int
    stamp_ns: int
    links: FrameLinks
    particle_track_id: np.ndarray            # (N,) int64, track of each particle of the frame, -1 if none
    track_id: np.ndarray                     # (M,) int64
    position_mm: np.ndarray                  # (M, 3)
    velocity_mm_per_frame: np.ndarray        # (M, 3)
    acceleration_mm_per_frame2: np.ndarray   # (M, 3)
    n_frames: np.ndarray                     # (M,) measured points so far
    first_stamp_ns: np.ndarray               # (M,) int64
    state: np.ndarray                        # (M,) uint8, TrackState
    displacement_to_spacing: float = float("nan")   # 95th pct. one-frame link length / mean spacing


def empty_links() -> FrameLinks:
    """A FrameLinks without links."""
    z = np.zeros(0, dtype=np.int64)
    return FrameLinks(z, z, z, z, np.zeros(0, dtype=np.int8))
