"""A small /diagnostics updater (diagnostic_updater is not on PyPI).

Each node owns one `StageDiagnostics`: it counts frames in and out, skipped frames by reason,
processing time, and any extra values the node sets; once per period it publishes one
`diagnostic_msgs/DiagnosticStatus` named after the node on /diagnostics, with level WARN when
the measured input rate falls under ``rate_warn_fraction`` of the expected rate or frames were
skipped since the last report, and ERROR when the node has an error set.
"""
from __future__ import annotations

import time
from collections import Counter, deque

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node

from plen_locate import topics
from plen_locate.common.qos import diagnostics_qos


class StageDiagnostics:
    """Counters of one pipeline stage and their periodic /diagnostics report.

    Parameters
    ----------
    node : Node
        The node that publishes; its fully qualified name names the status.
    expected_rate_hz : float
        Frame rate the stage should keep up with; 0 disables the rate check.
    period_s : float
        Report period in seconds.
    rate_warn_fraction : float
        WARN when the input rate over the last window is below this fraction of the expected rate.
    """

    def __init__(self, node: Node, expected_rate_hz: float = 0.0, period_s: float = 1.0,
                 rate_warn_fraction: float = 0.9):
        self._node = node
        self.expected_rate_hz = float(expected_rate_hz)
        self.rate_warn_fraction = float(rate_warn_fraction)
        self.frames_in = 0
        self.frames_out = 0
        self.skipped: Counter[str] = Counter()
        self.values: dict[str, str] = {}
        self.error: str | None = None
        self._arrivals: deque[float] = deque(maxlen=200)
        self._processing_s: deque[float] = deque(maxlen=200)
        self._skipped_reported = 0
        self._publisher = node.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, diagnostics_qos())
        self._timer = node.create_timer(period_s, self.publish)

    def frame_in(self) -> None:
        """Count one frame arriving at the stage."""
        self.frames_in += 1
        self._arrivals.append(time.monotonic())

    def frame_out(self, processing_s: float) -> None:
        """Count one frame leaving the stage after ``processing_s`` seconds of work."""
        self.frames_out += 1
        self._processing_s.append(processing_s)

    def skip(self, reason: str, n: int = 1, message: str | None = None) -> None:
        """Count ``n`` frames (or items) skipped for ``reason`` (a short stable key).

        ``message`` is logged as an error the first time a reason occurs; later ones are only
        counted, so that a stream of bad frames cannot flood the log.
        """
        if message is not None and reason not in self.skipped:
            self._node.get_logger().error(message + " (further ones are counted on /diagnostics as "
                                          f"skipped.{reason}, not logged)")
        self.skipped[reason] += n

    def set(self, key: str, value: object) -> None:
        """Report ``key: value`` with every status from now on (queue depth, particles per frame...)."""
        self.values[key] = f"{value:.6g}" if isinstance(value, float) else str(value)

    def input_rate_hz(self) -> float:
        """Measured input rate over the recent arrivals (0 without two arrivals in the last 5 s)."""
        now = time.monotonic()
        recent = [t for t in self._arrivals if now - t < 5.0]
        if len(recent) < 2 or recent[-1] == recent[0]:
            return 0.0
        return (len(recent) - 1) / (recent[-1] - recent[0])

    def status(self) -> DiagnosticStatus:
        """The current status message (also what `publish` sends)."""
        rate = self.input_rate_hz()
        processing = sorted(self._processing_s)
        median_ms = 1e3 * processing[len(processing) // 2] if processing else 0.0
        skipped_total = sum(self.skipped.values())
        level, message = DiagnosticStatus.OK, "ok"
        if self.error:
            level, message = DiagnosticStatus.ERROR, self.error
        elif skipped_total > self._skipped_reported:
            skipped_now = skipped_total - self._skipped_reported
            level, message = DiagnosticStatus.WARN, f"skipped {skipped_now} since last report"
        elif self.expected_rate_hz > 0 and 0 < rate < self.rate_warn_fraction * self.expected_rate_hz:
            level, message = DiagnosticStatus.WARN, f"input {rate:.1f} Hz below expected {self.expected_rate_hz:.1f} Hz"
        elif self.expected_rate_hz > 0 and median_ms > 1e3 / self.expected_rate_hz:
            level, message = DiagnosticStatus.WARN, f"falling behind: {median_ms:.1f} ms per frame"
        self._skipped_reported = skipped_total
        pairs = {
            "frames_in": self.frames_in,
            "frames_out": self.frames_out,
            "input_rate_hz": f"{rate:.2f}",
            "expected_rate_hz": f"{self.expected_rate_hz:.2f}",
            "processing_ms_median": f"{median_ms:.2f}",
            "skipped_total": skipped_total,
        }
        pairs.update({f"skipped.{reason}": n for reason, n in sorted(self.skipped.items())})
        pairs.update(self.values)
        return DiagnosticStatus(level=level, name=self._node.get_fully_qualified_name(), message=message,
                                hardware_id="plen", values=[KeyValue(key=k, value=str(v)) for k, v in pairs.items()])

    def publish(self) -> None:
        """Publish the status now."""
        array_msg = DiagnosticArray()
        array_msg.header.stamp = self._node.get_clock().now().to_msg()
        array_msg.status = [self.status()]
        self._publisher.publish(array_msg)

    def publish_final(self, timeout_s: float = 2.0) -> None:
        """Publish the status and wait until subscribers have it: the last report of a node that ends."""
        from rclpy.duration import Duration

        self.publish()
        self._publisher.wait_for_all_acked(Duration(seconds=timeout_s))
