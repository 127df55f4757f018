"""A small /diagnostics updater (diagnostic_updater is not on PyPI).

Each node owns one `StageDiagnostics`: it counts frames in and out, skipped frames by reason,
processing time, and any extra values the node sets; once per period it publishes one
`diagnostic_msgs/DiagnosticStatus` named after the node on /diagnostics, with level WARN when
the measured input rate falls under ``rate_warn_fraction`` of the expected rate, frames were lost
upstream (`StampGaps`, from the stamps given to `stamp_in`), or frames were skipped or warned
about (`warn`: located, but doubtful) since the last report, and ERROR when the node has an error set.
"""
from __future__ import annotations

import time
from collections import Counter, deque

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node

from plen_locate import topics
from plen_locate.common.qos import diagnostics_qos


class StampGaps:
    """Frames lost upstream of a node, from the gaps in the stamps of the frames that reach it.

    A DDS keep-last queue overflowing in front of a slow node, or a publisher dropping frames,
    leaves no trace but the stamps: a gap of n periods between two arrivals is n - 1 frames lost.
    The period is the expected one where given, else a low percentile (`PERIOD_PERCENTILE`) of
    the recent stamp differences, which are mostly single periods even when frames are lost in
    runs. A gap of more than ``max_gap_periods`` is a jump (a pause, a restart), counted apart;
    stamps that go backwards restart the count.
    """

    PERIOD_PERCENTILE = 10.0

    def __init__(self, window: int = 64, min_deltas: int = 3, max_gap_periods: float = 100.0):
        self.min_deltas = int(min_deltas)
        self.max_gap_periods = float(max_gap_periods)
        self.lost = 0
        self.jumps = 0
        self._last_ns: int | None = None
        self._deltas: deque[int] = deque(maxlen=window)

    def period_ns(self, expected_period_ns: float = 0.0) -> float:
        """The period the gaps are measured in (0 while unknown)."""
        if expected_period_ns > 0:
            return float(expected_period_ns)
        if len(self._deltas) < self.min_deltas:
            return 0.0
        deltas = sorted(self._deltas)
        return float(deltas[int(len(deltas) * self.PERIOD_PERCENTILE / 100.0)])

    def update(self, stamp_ns: int, expected_period_ns: float = 0.0) -> int:
        """Register the stamp of an arriving frame; returns how many frames were lost just before it."""
        last, self._last_ns = self._last_ns, int(stamp_ns)
        if last is None or stamp_ns <= last:
            return 0
        delta = int(stamp_ns) - last
        period = self.period_ns(expected_period_ns)
        self._deltas.append(delta)
        if period <= 0 or delta < 1.5 * period:
            return 0
        if delta > self.max_gap_periods * period:
            self.jumps += 1
            return 0
        lost = int(round(delta / period)) - 1
        self.lost += lost
        return lost


class FrameClock:
    """The cost of one frame in a node, stage by stage (ms of CPU time), for `StageDiagnostics.stage_times`.

    Every time is CPU time of the calling thread (``time.thread_time``), not wall time: on a
    shared machine a stage that is preempted would otherwise count other processes' work.
    `begin` starts a frame (``receive`` is then the CPU time the thread spent since the last frame
    ended: rclpy's executor taking this frame, and frames of other shards, from DDS); `lap` closes
    the stage named since the last lap; `end` adds ``dds_threads`` (the CPU time of the process's
    other threads over the same span: the middleware moving the frames), ``total`` (the thread's)
    and ``beyond_locator`` (``total`` minus ``locate``) and returns the times. Laps outside a frame
    (a node that does not time its frames) are ignored.
    """

    def __init__(self) -> None:
        self.times: dict[str, float] = {}
        self._active = False
        self._thread_cpu_s = self._lap_s = time.thread_time()
        self._process_cpu_s = time.process_time()

    def begin(self) -> None:
        """Start a frame."""
        self._lap_s = time.thread_time()
        self.times = {"receive": 1e3 * (self._lap_s - self._thread_cpu_s)}
        self._active = True

    def lap(self, stage: str) -> None:
        """Close ``stage``: the thread's CPU time since `begin` or the last lap."""
        if self._active:
            now = time.thread_time()
            self.times[stage] = self.times.get(stage, 0.0) + 1e3 * (now - self._lap_s)
            self._lap_s = now

    def end(self) -> dict[str, float]:
        """Close the frame; its stage times (ms), empty when no frame was begun."""
        thread_cpu_s, process_cpu_s = time.thread_time(), time.process_time()
        others_s = (process_cpu_s - self._process_cpu_s) - (thread_cpu_s - self._thread_cpu_s)
        total_s = thread_cpu_s - self._thread_cpu_s
        self._thread_cpu_s, self._process_cpu_s = thread_cpu_s, process_cpu_s
        if not self._active:
            return {}
        self._active = False
        times = self.times
        times["dds_threads"] = max(0.0, 1e3 * others_s)
        times["total"] = 1e3 * total_s
        times["beyond_locator"] = times["total"] - times.get("locate", 0.0)
        return times


def _median(values) -> float:
    ordered = sorted(values)
    return ordered[len(ordered) // 2] if ordered else 0.0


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
        self.warnings: Counter[str] = Counter()
        self.values: dict[str, str] = {}
        self.error: str | None = None
        self._arrivals: deque[float] = deque(maxlen=200)
        self._processing_s: deque[float] = deque(maxlen=200)
        self._stage_ms: dict[str, deque[float]] = {}
        self._skipped_reported = 0
        self._warnings_reported = 0
        self.stamp_gaps = StampGaps()
        self._lost_reported = 0
        self._publisher = node.create_publisher(DiagnosticArray, topics.DIAGNOSTICS, diagnostics_qos())
        self._timer = node.create_timer(period_s, self.publish)

    def frame_in(self) -> None:
        """Count one frame arriving at the stage."""
        self.frames_in += 1
        self._arrivals.append(time.monotonic())

    def stamp_in(self, stamp_ns: int) -> int:
        """Register the stamp of every frame reaching the node (before any shard test); frames lost before it."""
        period_ns = 1e9 / self.expected_rate_hz if self.expected_rate_hz > 0 else 0.0
        return self.stamp_gaps.update(stamp_ns, period_ns)

    def frame_out(self, processing_s: float) -> None:
        """Count one frame leaving the stage after ``processing_s`` seconds of work."""
        self.frames_out += 1
        self._processing_s.append(processing_s)

    def stage_times(self, times_ms: dict[str, float]) -> None:
        """Add one frame's time per stage (ms); the status reports each stage's median as ``node_ms.<stage>``."""
        for stage, ms in times_ms.items():
            self._stage_ms.setdefault(stage, deque(maxlen=self._processing_s.maxlen)).append(ms)

    def skip(self, reason: str, n: int = 1, message: str | None = None) -> None:
        """Count ``n`` frames (or items) skipped for ``reason`` (a short stable key).

        ``message`` is logged as an error the first time a reason occurs; later ones are only
        counted, so that a stream of bad frames cannot flood the log.
        """
        if message is not None and reason not in self.skipped:
            self._node.get_logger().error(message + " (further ones are counted on /diagnostics as "
                                          f"skipped.{reason}, not logged)")
        self.skipped[reason] += n

    def warn(self, reason: str, n: int = 1, message: str | None = None) -> None:
        """Count ``n`` frames processed despite a problem ``reason`` (a short stable key), as ``warnings.<reason>``.

        ``message`` is logged as a warning the first time a reason occurs, later ones only counted.
        """
        if message is not None and reason not in self.warnings:
            self._node.get_logger().warning(message + " (further ones are counted on /diagnostics as "
                                            f"warnings.{reason}, not logged)")
        self.warnings[reason] += n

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
        warnings_total = sum(self.warnings.values())
        level, message = DiagnosticStatus.OK, "ok"
        if self.error:
            level, message = DiagnosticStatus.ERROR, self.error
        elif skipped_total > self._skipped_reported:
            level = DiagnosticStatus.WARN
            message = f"skipped {skipped_total - self._skipped_reported} since last report"
        elif self.stamp_gaps.lost > self._lost_reported:
            level, message = DiagnosticStatus.WARN, (f"{self.stamp_gaps.lost - self._lost_reported} frames lost "
                                                     "upstream since last report (stamp gaps)")
        elif warnings_total > self._warnings_reported:
            level, message = DiagnosticStatus.WARN, (f"{warnings_total - self._warnings_reported} warnings since last "
                                                     f"report: {', '.join(sorted(self.warnings))}")
        elif self.expected_rate_hz > 0 and 0 < rate < self.rate_warn_fraction * self.expected_rate_hz:
            level, message = DiagnosticStatus.WARN, f"input {rate:.1f} Hz below expected {self.expected_rate_hz:.1f} Hz"
        elif self.expected_rate_hz > 0 and median_ms > 1e3 / self.expected_rate_hz:
            level, message = DiagnosticStatus.WARN, f"falling behind: {median_ms:.1f} ms per frame"
        self._skipped_reported = skipped_total
        self._warnings_reported = warnings_total
        self._lost_reported = self.stamp_gaps.lost
        pairs = {
            "frames_in": self.frames_in,
            "frames_out": self.frames_out,
            "input_rate_hz": f"{rate:.2f}",
            "expected_rate_hz": f"{self.expected_rate_hz:.2f}",
            "processing_ms_median": f"{median_ms:.2f}",
            "skipped_total": skipped_total,
            "lost_upstream": self.stamp_gaps.lost,
            "stamp_jumps": self.stamp_gaps.jumps,
        }
        pairs.update({f"skipped.{reason}": n for reason, n in sorted(self.skipped.items())})
        pairs.update({f"warnings.{reason}": n for reason, n in sorted(self.warnings.items())})
        pairs.update({f"node_ms.{stage}": f"{_median(times):.2f}" for stage, times in self._stage_ms.items()})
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
