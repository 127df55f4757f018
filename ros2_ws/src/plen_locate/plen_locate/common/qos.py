"""QoS profiles of plen's topics (after REP 2003).

Data topics (frames, particles, tracks) are reliable so that replay and the graph lose nothing;
the depth bounds memory when a subscriber falls behind (the publisher then blocks or the
reliable protocol throttles it, which is what a recording replay wants).
"""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy


def data_qos(depth: int = 10) -> QoSProfile:
    """Reliable, volatile, keep-last ``depth``: frames, particle clouds, tracks."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


#: queue depth of /plen/skipped_frames (a header each: deep enough for any burst of skips, for no memory to speak of)
SKIPPED_FRAMES_DEPTH = 1000


def diagnostics_qos() -> QoSProfile:
    """The /diagnostics profile of diagnostic_updater: reliable, keep-last 10."""
    return data_qos(10)


def latched_qos() -> QoSProfile:
    """Reliable, transient-local, depth 1: static information a late subscriber still gets."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
