"""Putting frames back in stamp order before tracking (no rclpy).

Several locator processes (shards) publish the particle clouds of successive frames; they can
arrive out of order. `ReorderBuffer` holds up to ``depth_frames`` frames and releases them in
stamp order (a frame that directly follows the last released one leaves at once), each with the
frame index the tracker should use: frames lost on the way (a stamp
gap of k expected periods) advance the index by k, so the tracker's predictions skip them
instead of treating the next frame as adjacent. A frame older than one already released is
*late*: it is refused and counted, never merged into the stream. A stamp far behind or far
ahead of the stream (more than ``segment_jump_s`` and `SEGMENT_JUMP_MIN_PERIODS` frame periods:
a restarted source, a replay from the start) is no late frame: the frames held are released and
a new *segment* starts with that frame (``new_segment`` of the frame, `segments_started`); frame
indices go on increasing.
"""
from __future__ import annotations

import heapq
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

#: a jump must also exceed this many frame periods to start a segment (at slow frame rates one
#: period can be longer than ``segment_jump_s``)
SEGMENT_JUMP_MIN_PERIODS = 10


@dataclass(frozen=True)
class ReleasedFrame:
    """A frame leaving the buffer: its tracker frame index, stamp, payload, the number of
    frames missing between it and the previous released frame, and whether it starts a new
    segment (the stamps jumped: see the module docstring)."""

    frame_index: int
    stamp_ns: int
    item: Any
    missing_before: int
    new_segment: bool = False


class ReorderBuffer:
    """Bounded stamp-order buffer.

    Parameters
    ----------
    depth_frames : int
        Frames held back at most (0: release at once, no reordering).
    max_wait_s : float
        A frame is released after waiting this long (arrival clock) even if the buffer is not
        full, so the last frames of a stream do not stay stuck.
    frame_period_s : float
        Expected frame period; 0 estimates it as the median of recent stamp differences.
    segment_jump_s : float
        A stamp more than this (and `SEGMENT_JUMP_MIN_PERIODS` periods) behind or ahead of the
        newest one starts a new segment, s.
    """

    def __init__(self, depth_frames: int = 4, max_wait_s: float = 0.5, frame_period_s: float = 0.0,
                 segment_jump_s: float = 5.0):
        if depth_frames < 0:
            raise ValueError(f"depth_frames must be >= 0, got {depth_frames}")
        if not max_wait_s >= 0:
            raise ValueError(f"max_wait_s must be >= 0, got {max_wait_s}")
        if not frame_period_s >= 0:
            raise ValueError(f"frame_period_s must be >= 0, got {frame_period_s}")
        if not segment_jump_s > 0:
            raise ValueError(f"segment_jump_s must be > 0, got {segment_jump_s}")
        self.depth_frames = int(depth_frames)
        self.max_wait_s = float(max_wait_s)
        self.frame_period_s = float(frame_period_s)
        self.segment_jump_s = float(segment_jump_s)
        self._heap: list[tuple[int, int, float, Any]] = []
        self._pending_stamps: set[int] = set()
        self._arrivals = 0
        self._last_stamp: int | None = None
        self._last_index = -1
        self._diffs: deque[int] = deque(maxlen=32)
        self.late_frames = 0
        self.duplicate_frames = 0
        self.missing_frames = 0
        self.reordered_frames = 0
        self.segments_started = 0
        self._segment_starts = False

    def __len__(self) -> int:
        return len(self._heap)

    @property
    def period_s(self) -> float:
        """The configured frame period, else the estimate from stamps (0 while unknown)."""
        if self.frame_period_s > 0:
            return self.frame_period_s
        if not self._diffs:
            return 0.0
        return float(np.median(self._diffs)) * 1e-9

    def push(self, stamp_ns: int, item: Any, now_s: float) -> tuple[str, list[ReleasedFrame]]:
        """Add a frame; returns its status (``"ok"``, ``"late"``, ``"duplicate"``) and the frames
        released now, in stamp order. Late and duplicate frames are dropped (and counted); a
        frame whose stamp jumped starts a new segment (the held frames are released first)."""
        stamp_ns = int(stamp_ns)
        released = []
        if self._jumped(stamp_ns):
            released = self.drain()
            self._last_stamp = None
            self._diffs.clear()
            self.segments_started += 1
            self._segment_starts = True
        if self._last_stamp is not None and stamp_ns < self._last_stamp:
            self.late_frames += 1
            return "late", released + self.due(now_s)
        if stamp_ns in self._pending_stamps or stamp_ns == self._last_stamp:
            self.duplicate_frames += 1
            return "duplicate", released + self.due(now_s)
        if self._heap and stamp_ns < max(s for s, *_ in self._heap):
            self.reordered_frames += 1
        heapq.heappush(self._heap, (stamp_ns, self._arrivals, now_s, item))
        self._arrivals += 1
        self._pending_stamps.add(stamp_ns)
        # the frame right after the last released one can never be overtaken: holding it back
        # would only add latency (and stall a source that waits for the tracker's output)
        while self._heap and (len(self._heap) > self.depth_frames or self._is_successor(self._heap[0][0])):
            released.append(self._pop())
        released.extend(self.due(now_s))
        return "ok", released

    def _jumped(self, stamp_ns: int) -> bool:
        """Whether ``stamp_ns`` is too far from the newest stamp seen to belong to the same stream."""
        newest = max([s for s, *_ in self._heap] + ([self._last_stamp] if self._last_stamp is not None else []),
                     default=None)
        if newest is None:
            return False
        limit_s = max(self.segment_jump_s, SEGMENT_JUMP_MIN_PERIODS * self.period_s)
        return abs(stamp_ns - newest) * 1e-9 > limit_s

    def _is_successor(self, stamp_ns: int) -> bool:
        period = self.period_s
        if self._last_stamp is None or period <= 0:
            return False
        return abs((stamp_ns - self._last_stamp) * 1e-9 - period) < 0.5 * period

    def due(self, now_s: float) -> list[ReleasedFrame]:
        """Release the frames that have waited ``max_wait_s`` (and all older ones)."""
        released = []
        while self._heap:
            oldest_arrival = min(arrival for _, _, arrival, _ in self._heap)
            if now_s - oldest_arrival < self.max_wait_s:
                break
            released.append(self._pop())
        return released

    def drain(self) -> list[ReleasedFrame]:
        """Release everything held, in stamp order."""
        return [self._pop() for _ in range(len(self._heap))]

    def _pop(self) -> ReleasedFrame:
        stamp_ns, _, _, item = heapq.heappop(self._heap)
        self._pending_stamps.discard(stamp_ns)
        steps = 1
        if self._last_stamp is not None:
            diff = stamp_ns - self._last_stamp
            period = self.period_s
            if period > 0:
                steps = max(1, int(round(diff * 1e-9 / period)))
            self._diffs.append(diff)
        index = self._last_index + steps
        self.missing_frames += steps - 1
        self._last_stamp, self._last_index = stamp_ns, index
        new_segment, self._segment_starts = self._segment_starts, False
        return ReleasedFrame(frame_index=index, stamp_ns=stamp_ns, item=item, missing_before=steps - 1,
                             new_segment=new_segment)
