"""Shared fixtures: an isolated ROS graph per test, and node processes started like `ros2 run`."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import zlib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def executable(package: str, name: str) -> str:
    """The file `ros2 run package name` starts: <prefix>/lib/<package>/<name> from the ament index."""
    from ament_index_python.packages import get_package_prefix

    path = Path(get_package_prefix(package)) / "lib" / package / name
    assert os.access(path, os.X_OK), f"{path} is not an executable"
    return str(path)


class NodeProcesses:
    """Starts node processes in one test's ROS domain and stops them all at teardown."""

    def __init__(self, env: dict[str, str], log_dir: Path):
        self.env = env
        self.log_dir = log_dir
        self._procs: list[tuple[subprocess.Popen, Path]] = []

    def start(self, package: str, name: str, *args: str, ros_args: tuple[str, ...] = ()) -> subprocess.Popen:
        log = self.log_dir / f"{name}-{len(self._procs)}.log"
        cmd = [executable(package, name), *args]
        if ros_args:
            cmd += ["--ros-args", *ros_args]
        proc = subprocess.Popen(cmd, env=self.env, stdout=log.open("wb"), stderr=subprocess.STDOUT,
                                start_new_session=True)
        self._procs.append((proc, log))
        return proc

    def log_of(self, proc: subprocess.Popen) -> str:
        for p, log in self._procs:
            if p is proc:
                return log.read_text(errors="replace")
        raise KeyError(proc)

    def stop(self, proc: subprocess.Popen, timeout_s: float = 10.0) -> int:
        """SIGINT, as Ctrl-C would, then SIGKILL if it does not end in time; returns the exit code."""
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        return proc.returncode

    def stop_all(self) -> None:
        for proc, _ in self._procs:
            self.stop(proc)


def _domain_for(nodeid: str) -> int:
    # Different tests, and test runs of different processes, land on different domains.
    return 1 + (zlib.crc32(f"{nodeid}:{os.getpid()}".encode()) % 200)


@pytest.fixture
def ros_env(request, monkeypatch) -> dict[str, str]:
    """Environment of an isolated ROS graph for this test (also applied to the test process)."""
    domain = str(_domain_for(request.node.nodeid))
    monkeypatch.setenv("ROS_DOMAIN_ID", domain)
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("PYTHONUNBUFFERED", "1")
    return dict(os.environ)


@pytest.fixture
def nodes(ros_env, tmp_path):
    """Start node processes with `nodes.start(pkg, exe, *args)`; all are stopped after the test."""
    procs = NodeProcesses(ros_env, tmp_path)
    yield procs
    procs.stop_all()


@pytest.fixture
def rclpy_context(ros_env):
    """An initialised rclpy context in this test's domain, shut down afterwards."""
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context, domain_id=int(ros_env["ROS_DOMAIN_ID"]))
    yield context
    rclpy.try_shutdown(context=context)


def spin_until(node, predicate, timeout_s: float, executor=None) -> bool:
    """Spin ``node`` until ``predicate()`` is true or ``timeout_s`` passes; returns the predicate."""
    import rclpy

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        if executor is not None:
            executor.spin_once(timeout_sec=0.05)
        else:
            rclpy.spin_once(node, timeout_sec=0.05)
    return predicate()


def run_python_without_rclpy(code: str) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter in which importing rclpy fails."""
    prelude = "import sys\nsys.modules['rclpy'] = None\n"
    return subprocess.run([sys.executable, "-c", prelude + code], capture_output=True, text=True, timeout=120)
