"""Node processes started the way `ros2 run` starts them, with their logs in files.

Used by the demo, the graph benchmarks and the tests: each process runs
``<prefix>/lib/<package>/<exe>`` (found through the ament index) in its own process session,
and stops like Ctrl-C would (SIGINT, then SIGKILL after a timeout).
"""
from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path


def executable(package: str, name: str) -> str:
    """The file `ros2 run package name` starts: <prefix>/lib/<package>/<name> from the ament index."""
    from ament_index_python.packages import get_package_prefix

    path = Path(get_package_prefix(package)) / "lib" / package / name
    if not os.access(path, os.X_OK):
        raise FileNotFoundError(f"{path} is not an executable")
    return str(path)


def process_cpu_s(pid: int) -> float | None:
    """CPU seconds (user + system) process ``pid`` has used so far (None where /proc does not say)."""
    try:
        # /proc/PID/stat fields 14 and 15 (utime, stime, clock ticks), counted after the ")" of the name
        fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def ros_arguments(name: str | None = None, params: dict | None = None) -> list[str]:
    """``--ros-args`` items: a node-name remap and ``-p key:=value`` per parameter."""
    out = ["-r", f"__node:={name}"] if name else []
    for key, value in (params or {}).items():
        if isinstance(value, bool):
            value = str(value).lower()
        out += ["-p", f"{key}:={value}"]
    return out


class NodeProcesses:
    """A set of node processes sharing one environment; logs go to ``log_dir/<name>-<n>.log``."""

    def __init__(self, env: dict[str, str], log_dir: Path):
        self.env = env
        self.log_dir = Path(log_dir)
        self.procs: list[tuple[str, subprocess.Popen, Path]] = []
        #: label -> CPU seconds (user + system) of each process when `stop` was called
        self.cpu_s: dict[str, float] = {}

    def start(self, package: str, exe: str, *args: str, name: str | None = None, params: dict | None = None,
              ros_args: tuple[str, ...] = ()) -> subprocess.Popen:
        """Start ``exe`` of ``package`` with plain ``args`` then ``--ros-args`` (name, params, ros_args)."""
        cmd = [executable(package, exe), *args]
        extra = ros_arguments(name, params) + list(ros_args)
        if extra:
            cmd += ["--ros-args", *extra]
        label = name or exe
        log = self.log_dir / f"{label}-{len(self.procs)}.log"
        proc = subprocess.Popen(cmd, env=self.env, stdout=log.open("wb"), stderr=subprocess.STDOUT,
                                start_new_session=True)
        self.procs.append((label, proc, log))
        return proc

    def named(self, label: str) -> subprocess.Popen:
        """The latest process started under ``label`` (its name, or its executable)."""
        for name, proc, _ in reversed(self.procs):
            if name == label:
                return proc
        raise KeyError(label)

    def log_of(self, proc: subprocess.Popen) -> str:
        for _, p, log in self.procs:
            if p is proc:
                return log.read_text(errors="replace")
        raise KeyError(proc)

    def stop(self, proc: subprocess.Popen, timeout_s: float = 10.0) -> int:
        """SIGINT, as Ctrl-C would, then SIGKILL if it does not end in time; returns the exit code.

        The CPU time the process used up to then is kept in `cpu_s` (by label; Linux /proc only).
        """
        label = next((name for name, p, _ in self.procs if p is proc), None)
        if label is not None and proc.poll() is None and (cpu := process_cpu_s(proc.pid)) is not None:
            self.cpu_s[label] = cpu
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        return proc.returncode

    def stop_all(self, last: str | None = None) -> None:
        """Stop every process, the one labelled ``last`` (e.g. the recorder) after the others."""
        for name, proc, _ in self.procs:
            if name != last:
                self.stop(proc)
        for name, proc, _ in self.procs:
            if name == last:
                self.stop(proc)
