"""monitor: status lines from /diagnostics and the falling-behind warning."""
import subprocess

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

from conftest import executable
from plen_driver.monitor import StageState, format_line, warnings
from test_replay import write_image_bag


def status(frames_in: int, frames_out: int, level=DiagnosticStatus.OK, message="ok"):
    values = {"frames_in": frames_in, "frames_out": frames_out, "skipped_total": 0, "input_rate_hz": "30.00",
              "expected_rate_hz": "30.00", "processing_ms_median": "12.00", "particles": 998}
    return DiagnosticStatus(name="/etc_node", level=level, message=message,
                            values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])


def test_growing_backlog_warns_and_a_steady_one_does_not():
    steady = StageState(status(100, 100), 0.0, backlog_history=[2, 3, 2, 3, 2])
    behind = StageState(status(100, 60), 0.0, backlog_history=[5, 9, 14, 22, 40])
    lines = warnings({"/etc_node": steady, "/tracker_node": behind})
    assert lines == ["WARNING /tracker_node is falling behind: backlog 5 -> 40 frames"]
    line = format_line("/etc_node", steady, now_s=1.0)
    assert "OK" in line and "frames 100/100" in line and "particles 998" in line
    assert "STALE" in format_line("/etc_node", steady, now_s=10.0)
    warn = StageState(status(10, 10, DiagnosticStatus.WARN, "skipped 3 since last report"), 0.0)
    assert warnings({"/etc_node": warn}) == ["WARNING /etc_node: skipped 3 since last report"]


def test_monitor_shows_a_running_node(nodes, tmp_path, ros_env):
    write_image_bag(tmp_path / "bag", [np.zeros((64, 64), np.uint8)] * 5)
    nodes.start("plen_driver", "replay_node", ros_args=(
        "-p", f"source:={tmp_path / 'bag'}", "-p", "shutdown_when_done:=false", "-p", "wait_for_subscribers:=0"))
    result = subprocess.run([executable("plen_driver", "monitor"), "--duration-s", "4", "--period-s", "0.5"],
                            env=ros_env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    lines = [line for line in result.stdout.splitlines() if line.startswith("/replay_node")]
    assert lines and "frames 5/5" in lines[-1], result.stdout
