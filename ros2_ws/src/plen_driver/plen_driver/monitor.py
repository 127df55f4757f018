"""monitor: one live status line per plen node, from /diagnostics.

Each line shows the node, its level, input rate against the expected rate, frames in/out,
skipped frames, median processing time and the node's own values (particles, active tracks,
queue depth). A stage whose status is WARN/ERROR, or whose backlog (frames in - frames out)
keeps growing, gets a warning line saying so. On a terminal the block is redrawn in place.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from plen_locate import topics
from plen_locate.common.node_main import StopSignals, ready_line
from plen_locate.common.qos import diagnostics_qos

LEVELS = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}
SHOWN_VALUES = ("particles", "tracks", "pending_sets", "reordered_frames", "reconnects")


@dataclass
class StageState:
    """The latest status of one node and the backlog history used to spot a stage falling behind."""

    status: DiagnosticStatus
    received_s: float
    backlog_history: list[int] = field(default_factory=list)

    @property
    def values(self) -> dict[str, str]:
        return {kv.key: kv.value for kv in self.status.values}

    @property
    def level(self) -> int:
        level = self.status.level
        return level[0] if isinstance(level, (bytes, bytearray)) else int(level)


def backlog(values: dict[str, str]) -> int:
    """Frames a node took in but neither published nor skipped, from its /diagnostics values."""
    try:
        return int(values.get("frames_in", 0)) - int(values.get("frames_out", 0)) - int(values.get("skipped_total", 0))
    except ValueError:
        return 0


def format_line(name: str, state: StageState, now_s: float, stale_after_s: float = 3.0) -> str:
    """One status line of a node."""
    v = state.values
    level = "STALE" if now_s - state.received_s > stale_after_s else LEVELS.get(state.level, "?")
    parts = [f"{name:<28}", f"{level:<5}", f"in {v.get('input_rate_hz', '?'):>7} Hz"]
    if float(v.get("expected_rate_hz", 0) or 0) > 0:
        parts.append(f"(want {float(v['expected_rate_hz']):.1f})")
    parts += [f"frames {v.get('frames_in', '?')}/{v.get('frames_out', '?')}",
              f"skipped {v.get('skipped_total', '0')}", f"{v.get('processing_ms_median', '?')} ms"]
    parts += [f"{key} {v[key]}" for key in SHOWN_VALUES if key in v]
    if state.status.message and state.status.message != "ok":
        parts.append(f"- {state.status.message}")
    return "  ".join(parts)


def warnings(stages: dict[str, StageState], window: int = 5) -> list[str]:
    """Warning lines for stages that report trouble or whose backlog grew over the last reports."""
    lines = []
    for name, state in sorted(stages.items()):
        history = state.backlog_history[-window:]
        if len(history) == window and all(b > a for a, b in zip(history, history[1:])):
            lines.append(f"WARNING {name} is falling behind: backlog {history[0]} -> {history[-1]} frames")
        elif state.level >= 1:
            lines.append(f"WARNING {name}: {state.status.message}")
    return lines


def update_stages(stages: dict[str, StageState], statuses, now_s: float) -> list[tuple[StageState | None, StageState]]:
    """Take one /diagnostics array's statuses into ``stages``; returns (previous or None, new) per status."""
    changes = []
    for status in statuses:
        previous = stages.get(status.name)
        state = StageState(status, now_s, previous.backlog_history if previous else [])
        state.backlog_history.append(backlog(state.values))
        del state.backlog_history[:-50]
        stages[status.name] = state
        changes.append((previous, state))
    return changes


class Monitor(Node):
    def __init__(self):
        super().__init__("plen_monitor")
        self.stages: dict[str, StageState] = {}
        self.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, self._on_diagnostics, diagnostics_qos())

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        update_stages(self.stages, msg.status, time.monotonic())

    def render(self) -> list[str]:
        now = time.monotonic()
        lines = [format_line(name, state, now) for name, state in sorted(self.stages.items())]
        return (lines or ["(no /diagnostics yet)"]) + warnings(self.stages)


def main(argv: list[str] | None = None) -> int:
    """Run ``monitor`` with the command line ``argv`` (default: sys.argv); returns the exit status."""
    parser = argparse.ArgumentParser(prog="monitor", description=__doc__.split("\n\n")[0])
    parser.add_argument("--period-s", type=float, default=1.0, help="redraw period in seconds")
    parser.add_argument("--duration-s", type=float, default=0.0, help="end after this long (0 = until Ctrl-C)")
    args, ros_args = parser.parse_known_args(argv)
    rclpy.init(args=ros_args, signal_handler_options=SignalHandlerOptions.NO)
    stop = StopSignals().install()  # Ctrl-C and SIGTERM end the loop below, with the context still valid
    node = Monitor()
    node.get_logger().info(ready_line(node))
    tty = sys.stdout.isatty()
    started = time.monotonic()
    drawn = 0
    try:
        next_draw = started + args.period_s
        while rclpy.ok() and not stop.requested.is_set() and not (
                args.duration_s and time.monotonic() - started > args.duration_s):
            rclpy.spin_once(node, timeout_sec=0.05)
            if time.monotonic() >= next_draw:
                next_draw += args.period_s
                lines = node.render()
                if tty and drawn:
                    sys.stdout.write(f"\x1b[{drawn}F\x1b[J")
                sys.stdout.write("\n".join(lines) + "\n")
                sys.stdout.flush()
                drawn = len(lines)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        stop.closing()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
