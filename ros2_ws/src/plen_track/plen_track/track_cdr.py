"""plen_msgs/TrackArray serialised straight from numpy arrays (no rclpy, no message objects).

Building one ``plen_msgs/Track`` Python object per track costs ~35 us (the generated setters
check every field), i.e. ~35 ms per frame at 1000 tracks, ten times the tracking itself. The
node therefore publishes the CDR bytes (rclpy ``Publisher.publish`` accepts serialised
messages) written here with one structured-array copy. The layout is plain little-endian CDR
(XCDR1, as rmw serialises ROS 2 messages): primitives aligned to their size relative to the
start of the payload after the 4-byte encapsulation header; tests compare the bytes with
``rclpy.serialization.serialize_message``.
"""
from __future__ import annotations

import numpy as np

_ENCAPSULATION_CDR_LE = b"\x00\x01\x00\x00"

#: one plen_msgs/Track in CDR: id, position, velocity, acceleration, n_frames, first_stamp_ns, state
TRACK_CDR_DTYPE = np.dtype({
    "names": ["id", "position", "velocity", "acceleration", "n_frames", "first_stamp_ns", "state"],
    "formats": ["<u8", ("<f8", 3), ("<f8", 3), ("<f8", 3), "<u4", "<i8", "u1"],
    "offsets": [0, 8, 32, 56, 80, 88, 96],
    "itemsize": 104,      # 97 bytes + padding so that the next element's uint64 id is aligned
})
_TRACK_CDR_SIZE = 97


def _pad(buffer: bytearray, alignment: int) -> None:
    # offsets count from the end of the encapsulation header
    buffer.extend(b"\x00" * (-(len(buffer) - 4) % alignment))


def serialize_track_array(stamp_sec: int, stamp_nanosec: int, frame_id: str, frame_index: int,
                          track_id: np.ndarray, position_m: np.ndarray, velocity_m_per_s: np.ndarray,
                          acceleration_m_per_s2: np.ndarray, n_frames: np.ndarray, first_stamp_ns: np.ndarray,
                          state: np.ndarray) -> bytes:
    """CDR bytes of a plen_msgs/TrackArray (header, frame_index, tracks).

    Array arguments have one row per track: ``track_id (M,)``, ``position_m (M, 3)`` [m],
    ``velocity_m_per_s (M, 3)``, ``acceleration_m_per_s2 (M, 3)``, ``n_frames (M,)``,
    ``first_stamp_ns (M,)``, ``state (M,)`` (plen_msgs/Track STATE_*).
    """
    out = bytearray(_ENCAPSULATION_CDR_LE)
    out += np.array([stamp_sec], "<i4").tobytes() + np.array([stamp_nanosec], "<u4").tobytes()
    name = frame_id.encode("utf-8") + b"\x00"
    out += np.array([len(name)], "<u4").tobytes() + name
    _pad(out, 8)
    out += np.array([frame_index], "<u8").tobytes()
    n = len(track_id)
    _pad(out, 4)
    out += np.array([n], "<u4").tobytes()
    if n:
        _pad(out, 8)
        records = np.zeros(n, dtype=TRACK_CDR_DTYPE)
        records["id"] = track_id
        records["position"] = position_m
        records["velocity"] = velocity_m_per_s
        records["acceleration"] = acceleration_m_per_s2
        records["n_frames"] = n_frames
        records["first_stamp_ns"] = first_stamp_ns
        records["state"] = state
        out += records.tobytes()[: (n - 1) * TRACK_CDR_DTYPE.itemsize + _TRACK_CDR_SIZE]
    return bytes(out)
