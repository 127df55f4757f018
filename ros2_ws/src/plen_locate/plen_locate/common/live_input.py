"""Live input of a locator: a bounded queue of its shard's frames, the oldest skipped when it falls behind.

A camera (or replay_node at ``rate`` 1 without flow control) does not wait for the graph. A
locator that is slower than its share of the frames would otherwise work through an ever older
backlog until DDS's keep-last queue silently drops frames in front of it. With
``max_waiting_frames`` n > 0 the locator instead takes every frame waiting in its subscription
each time it comes to the next one (`take_waiting`), keeps the newest n of its shard
(`WaitingFrames`) and skips the older ones by name: counted (``skipped.behind``) and announced
by header on ``/plen/skipped_frames``, so that the tracker bridges them at once and nothing is
lost unnoticed. The latency stays bounded by n + 1 locator steps. n = 0 keeps every frame
(a replay that waits for the graph).
"""
from __future__ import annotations

from collections import deque
from typing import Any, Iterator


def take_waiting(subscription: Any, with_info: bool = False) -> Iterator[Any]:
    """Every message waiting in ``subscription``'s queue now, oldest first.

    The executor delivers one message per callback; this takes the rest in the callback, with
    the call rclpy's own executor and ``wait_for_message`` make (raw bytes for a raw subscription).
    With ``with_info``, (message, rclpy MessageInfo) pairs: the info's ``received_timestamp``
    (ns, system clock) is when the middleware received the message.
    """
    while True:
        with subscription.handle:
            taken = subscription.handle.take_message(subscription.msg_type, subscription.raw)
        if taken is None:
            return
        yield taken if with_info else taken[0]


class WaitingFrames:
    """Frames of one shard waiting to be located, in arrival order, at most ``max_waiting`` (0: no limit).

    Parameters
    ----------
    max_waiting : int
        Frames kept; when one more arrives, the oldest leaves and is returned by `add` (skipped).
    """

    def __init__(self, max_waiting: int = 0):
        if max_waiting < 0:
            raise ValueError(f"max_waiting must be >= 0, got {max_waiting}")
        self.max_waiting = int(max_waiting)
        self._frames: deque[tuple[int, Any]] = deque()

    def __len__(self) -> int:
        return len(self._frames)

    def add(self, stamp_ns: int, frame: Any) -> list[tuple[int, Any]]:
        """Queue a frame; returns the (stamp ns, frame) pairs pushed out (oldest first), to be skipped."""
        self._frames.append((int(stamp_ns), frame))
        pushed_out = []
        while self.max_waiting and len(self._frames) > self.max_waiting:
            pushed_out.append(self._frames.popleft())
        return pushed_out

    def pop(self) -> tuple[int, Any] | None:
        """The oldest waiting (stamp ns, frame), or None."""
        return self._frames.popleft() if self._frames else None
