"""``locate --scheduler``: the frame ranges of `plen_locate.frame_ranges` run on a dask.distributed cluster.

The client sends each worker a `FrameRange` (paths and indices, a few hundred bytes) and gets a
`RangeResult` back (particle tables): the worker reads the bag segment or image files itself, so
raw frames never pass through the client. The bag is planned (segments listed and counted) on a
worker too: the client need not see the data. Every worker needs plen installed and the input,
calibration and white image readable under the same paths (a shared or identically mounted
file system). Start workers with one thread each (``dask worker tcp://HOST:PORT --nthreads 1
--nworkers N``): each thread holds a locator and the numba kernels hold the GIL.

A worker that dies mid-task is replaced by its nanny and the scheduler runs the task again
elsewhere (dask's ``allowed-failures``); a range that still fails, or that a worker cannot read,
comes back as a `RangeResult` with ``error`` naming the worker and the path, and `locate` counts
its frames as skipped. Nothing is dropped silently.
"""
from __future__ import annotations

import argparse
import socket
import threading
from typing import Iterator

from plen_locate.bags import BagError
from plen_locate.calibration import CalibrationError
from plen_locate.frame_ranges import FrameRange, RangeResult

#: times a range whose task raised is tried again (a worker lost mid-task is dask's to retry, not counted here)
TASK_RETRIES = 1


class ClusterError(RuntimeError):
    """The scheduler cannot be reached, has no workers, or a worker cannot read the input."""


def connect(address: str, timeout_s: float):
    """A `distributed.Client` of the scheduler at ``address`` with at least one worker, or `ClusterError`."""
    from distributed import Client

    try:
        client = Client(address, timeout=timeout_s, set_as_default=False)
    except Exception as error:  # noqa: BLE001 - OSError, TimeoutError, ValueError for a malformed address
        raise ClusterError(f"cannot reach the dask scheduler at {address} within {timeout_s:g} s "
                           f"({type(error).__name__}: {error})") from None
    try:
        client.wait_for_workers(1, timeout=timeout_s)
    except Exception:  # noqa: BLE001 - distributed raises TimeoutError here
        client.close()
        raise ClusterError(f"the dask scheduler at {address} has no workers (waited {timeout_s:g} s)") from None
    return client


def plan_on_a_worker(client, args: argparse.Namespace) -> list[FrameRange]:
    """The frame ranges of the input, planned on a worker for a bag (it lists and counts the segments there)."""
    from plen_locate.locate_cli import plan

    min_ranges = sum(client.nthreads().values())
    if args.bag is None:
        return plan(args, min_ranges)  # the file names are the plan: nothing to read
    return client.submit(_plan_here, args, min_ranges, pure=False).result()


def range_results(client, args: argparse.Namespace, ranges: list[FrameRange]) -> Iterator[RangeResult]:
    """`RangeResult` of every range in input order, each run on some worker of ``client``."""
    futures = [client.submit(_run_range_here, args, frame_range, pure=False, retries=TASK_RETRIES)
               for frame_range in ranges]
    for frame_range, future in zip(ranges, futures):
        try:
            yield future.result()
        except Exception as error:  # noqa: BLE001 - KilledWorker (lost too often), a task that raised twice
            yield RangeResult(frame_range, error=f"failed on the cluster ({type(error).__name__}: {error})")
        finally:
            future.release()


# ---- on the workers ------------------------------------------------------------------------
_LOCATORS = threading.local()  # a dask worker runs tasks in threads: one locator per thread
#: options that do not change the locator: a worker keeps its locator from run to run across them
_NOT_THE_LOCATORS = {"output", "quiet", "jobs", "scheduler", "scheduler_timeout", "frames_per_task"}


def _where() -> str:
    from distributed import get_worker

    try:
        return f"worker {get_worker().address} on {socket.gethostname()}"
    except ValueError:  # not on a worker
        return f"host {socket.gethostname()}"


def _plan_here(args: argparse.Namespace, min_ranges: int) -> list[FrameRange]:
    from plen_locate.locate_cli import plan

    try:
        return plan(args, min_ranges)
    except (BagError, OSError, ValueError) as error:
        raise ClusterError(f"{_where()} cannot read {args.bag}: {error}") from None


def _locator_here(args: argparse.Namespace):
    from plen_locate.locate_cli import build_locator

    key = repr(sorted((k, v) for k, v in vars(args).items() if k not in _NOT_THE_LOCATORS))
    if getattr(_LOCATORS, "key", None) != key:
        _LOCATORS.locator, _LOCATORS.key = build_locator(args), key
    return _LOCATORS.locator


def _run_range_here(args: argparse.Namespace, frame_range: FrameRange) -> RangeResult:
    from plen_locate.locate_cli import run_range

    where = _where()
    try:
        locator = _locator_here(args)
    except (CalibrationError, ValueError, OSError) as error:
        return RangeResult(frame_range, error=f"{where} cannot build the locator: {error}", where=where)
    return run_range(args, frame_range, locator, where)
