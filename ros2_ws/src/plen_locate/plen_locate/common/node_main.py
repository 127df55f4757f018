"""The one `main()` shape of every plen node."""
from __future__ import annotations

import sys
import threading
import time
from typing import Callable

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node


def run_node(make_node: Callable[[], Node], args: list[str] | None = None) -> int:
    """Initialise rclpy, build the node, spin it until Ctrl-C or shutdown, then clean up.

    ``make_node`` is called after ``rclpy.init``; a `ValueError` or `OSError` it raises (bad
    parameters, unreadable calibration) is printed as one line and gives exit status 2.
    """
    rclpy.init(args=sys.argv if args is None else args)
    node = None
    try:
        node = make_node()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, OSError) as error:
        print(error, file=sys.stderr)
        return 2
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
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


class Worker:
    """A node's background loop (acquisition, replay, rendering): a daemon thread and its stop flag.

    Built before anything in the node's constructor can fail, started at its end; `stop` (from the
    node's `close`) sets the flag and joins, unless the loop itself is shutting the node down.
    """

    def __init__(self, target: Callable[[], None], name: str):
        self.stop_event = threading.Event()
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

    def stop(self, timeout_s: float = 2.0) -> None:
        self.stop_event.set()
        if self._started and threading.current_thread() is not self._thread:
            self._thread.join(timeout=timeout_s)
