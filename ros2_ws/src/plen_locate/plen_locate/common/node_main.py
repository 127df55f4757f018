"""The one `main()` shape of every plen node, and its clean stop on Ctrl-C and SIGTERM.

rclpy's own signal handlers shut the context down inside the signal, before the node has
stopped its threads or closed its files: a replay thread publishing then, or a final log line,
fails with "publisher's context is invalid". So `run_node` installs its own: SIGINT and SIGTERM
only *request* a stop (`StopSignals`); the spin loop ends after the callback that is running,
the node's `close` runs (threads joined, files closed, last diagnostics sent) while the context
is still valid, and only then is the node destroyed and rclpy shut down. A second signal while
a callback still runs interrupts it (KeyboardInterrupt), for a node stuck in a long step.

`run_node` also keeps freed memory in the process (`reuse_freed_memory`): a node that moves 4 MB
frames allocates and frees buffers of that size for every frame, and glibc's defaults hand such
memory back to the kernel at once, so that every frame paid its page faults again.
"""
from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Callable

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

#: topics every rclpy node has, left out of the "ready" line
_INFRASTRUCTURE_TOPICS = ("/rosout", "/parameter_events")
#: longest wait of the spin loop, s: how soon a stop request is noticed when nothing arrives
_SPIN_TICK_S = 0.1
#: how often a node waiting for subscribers to be matched (a `wait_for_subscribers` parameter) looks again, s
SUBSCRIBER_POLL_S = 0.02
#: glibc mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
#: allocations up to this size come from the heap, not a fresh mmap: glibc's largest on 64-bit, above any frame
_MMAP_THRESHOLD_B = 32 * 1024 * 1024
#: free memory the heap keeps rather than returning it to the kernel (a few frames' worth of buffers)
_TRIM_THRESHOLD_B = 256 * 1024 * 1024
#: when this module was imported (`process_age_s` without /proc)
_IMPORTED_MONOTONIC_S = time.monotonic()


def process_age_s() -> float:
    """Seconds since this process started (Linux /proc; elsewhere since this module was imported)."""
    try:
        # /proc/self/stat field 22 (starttime, clock ticks after boot); fields counted after the ")" of the name
        start_ticks = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        uptime_s = float(Path("/proc/uptime").read_text().split()[0])
        return max(0.0, uptime_s - start_ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return time.monotonic() - _IMPORTED_MONOTONIC_S


def reuse_freed_memory() -> bool:
    """Make glibc's malloc keep freed memory for the next allocation; True where it could (glibc).

    By default glibc serves an allocation of a few MB with a fresh mmap, or gives the top of its
    heap back to the kernel once more than twice that is free; either way the next buffer of that
    size is new memory, zeroed page by page by the kernel on first touch. rclpy allocates such a
    buffer for every serialized frame it takes or publishes. Fixing both thresholds keeps buffers
    up to `_MMAP_THRESHOLD_B` on the heap and up to `_TRIM_THRESHOLD_B` of freed memory in the
    process (the resident size stays at its peak instead of following each frame).
    """
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the C library the process runs on
    except (OSError, AttributeError):  # not glibc (macOS, Windows): nothing to tune
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD_B)) and bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_B))


class StopSignals:
    """SIGINT and SIGTERM as a stop request instead of an exception at a random place.

    `install` replaces the handlers of both signals (main thread only). The first signal sets
    `requested`; a second one raises KeyboardInterrupt in the main thread, unless `closing`
    was called (then it is ignored: clean-up is not cut short).
    """

    def __init__(self) -> None:
        self.requested = threading.Event()
        self._closing = False

    def install(self) -> "StopSignals":
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, self._on_signal)
        return self

    def _on_signal(self, signum: int, frame: object) -> None:
        again = self.requested.is_set()
        self.requested.set()
        if again and not self._closing:
            raise KeyboardInterrupt

    def closing(self) -> None:
        """From now on signals are only recorded: the node is closing."""
        self._closing = True


#: the `StopSignals` of the `run_node` running in this process (None outside it)
_running: StopSignals | None = None


def ready_line(node: Node) -> str:
    """The node's start-up line: what it subscribes and publishes, once it takes frames."""
    def names(endpoints) -> str:
        found = sorted({e.topic_name for e in endpoints} - set(_INFRASTRUCTURE_TOPICS))
        return ", ".join(found) or "nothing yet"

    return (f"ready: subscribed to {names(node.subscriptions)}; publishing {names(node.publishers)} "
            f"({process_age_s():.1f} s after the process started)")


def run_node(make_node: Callable[[], Node], args: list[str] | None = None) -> int:
    """Initialise rclpy, build the node, spin it until a stop is requested, then close it cleanly.

    ``make_node`` is called after ``rclpy.init``; a `ValueError` or `OSError` it raises (bad
    parameters, unreadable calibration) is printed as one line and gives exit status 2. SIGINT,
    SIGTERM and `PlenNode.request_shutdown` end the spin loop with exit status 0 (see the module
    docstring for the order of the clean-up).
    """
    global _running
    reuse_freed_memory()
    rclpy.init(args=sys.argv if args is None else args, signal_handler_options=SignalHandlerOptions.NO)
    stop = _running = StopSignals().install()
    node = None
    executor = SingleThreadedExecutor()
    try:
        node = make_node()
        executor.add_node(node)
        node.get_logger().info(ready_line(node))
        while not stop.requested.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=_SPIN_TICK_S)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, OSError) as error:
        print(error, file=sys.stderr)
        return 2
    finally:
        stop.closing()
        if node is not None:
            node.destroy_node()
        executor.shutdown(timeout_sec=1.0)
        rclpy.try_shutdown()
        _running = None
    return 0


class PlenNode(Node):
    """A Node whose `close` (release files, stop threads, print a summary) runs exactly once.

    rclpy destroys a node both when its context shuts down and when `run_node` ends; nodes put
    their clean-up in `close` rather than overriding `destroy_node`.
    """

    def destroy_node(self) -> None:
        if not getattr(self, "_plen_closed", False):
            self._plen_closed = True
            self.close()
        super().destroy_node()

    def close(self) -> None:
        """Release what the node holds; called once, before the node is destroyed."""

    def log_startup(self, doing: str) -> None:
        """Log one start-up stage before the node takes frames (``doing``: what it does now)."""
        self.get_logger().info(f"start-up ({process_age_s():.1f} s): {doing}")

    @property
    def stop_requested(self) -> bool:
        """Whether `run_node` was asked to stop (a signal, `request_shutdown`): long callbacks end early."""
        return _running is not None and _running.requested.is_set()

    def request_shutdown(self) -> None:
        """End the process as a stop signal would (the node's work is done); any thread may call it."""
        if _running is not None:
            _running.requested.set()
        else:  # a node spun by someone else (a test): end its context
            self.context.try_shutdown()


class Worker:
    """A node's background loop (acquisition, replay, rendering): a daemon thread and its stop flag.

    Built before anything in the node's constructor can fail, started at its end; `stop` (from the
    node's `close`) sets the flag, joins the loop (unless the loop itself is shutting the node
    down) and marks the worker `closed`. A loop that may still be busy when the join times out
    (a long render, a wait for acknowledgements) publishes and logs only inside
    ``with worker.guard:`` and only while ``not worker.closed``: nothing then reaches a node or
    context that is being destroyed.
    """

    def __init__(self, target: Callable[[], None], name: str):
        self.stop_event = threading.Event()
        self.guard = threading.Lock()
        self.closed = False
        self._thread = threading.Thread(target=target, name=name, daemon=True)
        self._started = False

    def start(self) -> None:
        self._started = True
        self._thread.start()

    @property
    def stopping(self) -> bool:
        """Whether the loop should end now."""
        return self.stop_event.is_set()

    def sleep_until(self, due_monotonic_s: float) -> bool:
        """Sleep until ``time.monotonic()`` reaches the due time; False if asked to stop first."""
        while not self.stop_event.is_set():
            wait = due_monotonic_s - time.monotonic()
            if wait <= 0:
                return True
            time.sleep(min(wait, 0.05))
        return False

    def wait_for_acks(self, publishers, timeout_s: float = 5.0) -> bool:
        """Wait until the subscribers acknowledged everything ``publishers`` sent (reliable QoS).

        Gives up after ``timeout_s`` in all, or at once when asked to stop; True if all were acknowledged.
        """
        from rclpy.duration import Duration

        deadline = time.monotonic() + timeout_s
        for publisher in publishers:
            while True:
                with self.guard:
                    if self.closed or self.stopping or time.monotonic() > deadline:
                        return False
                    if publisher.wait_for_all_acked(Duration(seconds=0.1)):
                        break
        return True

    def stop(self, timeout_s: float = 2.0) -> None:
        """Ask the loop to end, wait for it (at most ``timeout_s``), then close it to publishing."""
        self.stop_event.set()
        if threading.current_thread() is self._thread:
            return
        if self._started:
            self._thread.join(timeout=timeout_s)
        with self.guard:
            self.closed = True
