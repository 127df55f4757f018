"""Shared fixtures: an isolated ROS graph per test, and node processes started like `ros2 run`."""
from __future__ import annotations

import fcntl
import os
import subprocess
import sys
import tempfile
import time
import zlib
from collections.abc import Iterator
from pathlib import Path

import pytest

from plen_driver.processes import NodeProcesses, executable  # noqa: F401 - executable re-exported to the tests

REPO = Path(__file__).resolve().parents[1]


_DOMAINS = 200
_RUN = os.environ.get("PYTEST_XDIST_TESTRUNUID", str(os.getpid()))  # shared by the workers of one run
_WORKER, _WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:]), int(
    os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
_tests_started = 0


def _next_domain() -> int:
    # The workers of one run take turns through the domains (two tests running at once never share one);
    # separate runs, such as several sessions on one machine, start at different places.
    global _tests_started
    _tests_started += 1
    offset = zlib.crc32(_RUN.encode()) // _WORKERS * _WORKERS
    return 1 + (offset + _tests_started * _WORKERS + _WORKER) % (_DOMAINS // _WORKERS * _WORKERS)


def _locked_domain():
    """A domain (int) and the open lock file that holds it: the first from `_next_domain`'s turn that no
    other test process on this machine holds. Another run's walk can reach the same domain while this
    one's test is in it (seen with two checkouts tested at once: the other's tracks arrived here)."""
    first = _next_domain()
    for k in range(_DOMAINS):
        domain = 1 + (first - 1 + k * _WORKERS) % _DOMAINS
        lock = open(Path(tempfile.gettempdir()) / f"plen-test-ros-domain-{domain}.lock", "a")
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.close()
            continue
        return domain, lock
    raise RuntimeError(f"all {_DOMAINS} test ROS domains are held by other test processes on this machine")


@pytest.fixture
def ros_env(request, monkeypatch) -> Iterator[dict[str, str]]:
    """Environment of an isolated ROS graph for this test (also applied to the test process)."""
    domain, lock = _locked_domain()
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.setenv("PYTHONUNBUFFERED", "1")
    yield dict(os.environ)
    lock.close()  # after the fixtures that use it (nodes, rclpy_context) have stopped their processes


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


def diagnostic_values(arrays, name_part: str) -> dict:
    """The key/values of the last /diagnostics status whose name contains ``name_part``."""
    values = {}
    for array in arrays:
        for status in array.status:
            if name_part in status.name:
                values = {kv.key: kv.value for kv in status.values}
    return values


def spinning_node(context, name: str = "feeder"):
    """A node of the test process in ``context`` and a single-threaded executor spinning it."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    node = rclpy.create_node(name, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    return node, executor


def collected(node, msg_type, topic: str, qos) -> list:
    """A list to which ``node`` appends every message it receives on ``topic``."""
    messages = []
    node.create_subscription(msg_type, topic, messages.append, qos)
    return messages


def collected_diagnostics(node) -> list:
    """A list to which ``node`` appends every /diagnostics array it receives."""
    from diagnostic_msgs.msg import DiagnosticArray

    from plen_locate import topics
    from plen_locate.common.qos import diagnostics_qos

    return collected(node, DiagnosticArray, topics.DIAGNOSTICS, diagnostics_qos())


def vortex_ring_recording(path: Path, n_particles: int, n_frames: int, seed: int) -> Path:
    """Write a `simulate` recording (mcap, f/2.4 preset, vortex ring at 30 fps) at ``path``; returns ``path``."""
    from plen_driver.synth.recording import RecordingConfig, write_recording

    write_recording(path, RecordingConfig(preset="macro_f2.4", flow="vortex_ring", n_particles=n_particles,
                                          n_frames=n_frames, fps=30.0, seed=seed, fmt="mcap"))
    return path


@pytest.fixture(scope="module")
def setup():
    """The small synthetic macro_f2.4 set-up of the ETC core tests (tests/etc_synthetic.py), built once per module."""
    from etc_synthetic import small_setup

    return small_setup("macro_f2.4")
