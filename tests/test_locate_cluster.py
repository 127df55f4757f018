"""locate over frame ranges: --jobs and a dask.distributed cluster (--scheduler) give the same CSV bytes.

A split recording of two segments (three 512 px frames each) is the input; the cluster is a
LocalCluster of two one-thread worker processes started by the test.
"""
from __future__ import annotations

import contextlib
import io
import os
import signal
import socket
import threading
import time
from argparse import Namespace

import cv2
import numpy as np
import pytest

from etc_synthetic import particles_in_view, small_setup
from plen_locate.bags import SegmentedBagWriter, image_bag_message
from plen_locate.frame_ranges import FrameOutcome, FrameRange, RangeResult, locate_range, plan_bag_ranges
from plen_locate.sources import bag_frames

TOPIC = "/plen/image_raw"
N_FRAMES = 6


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    directory = tmp_path_factory.mktemp("cluster")
    setup = small_setup("macro_f2.4", size_px=512)
    rng = np.random.default_rng(17)
    cv2.imwrite(str(directory / "white.png"), setup.camera.render_white(rng))
    from plen_locate.calibration import save_calibration

    save_calibration(setup.calibration, directory / "camera.yaml")
    frame_bytes = 512 * 512
    with SegmentedBagWriter(directory / "rec", max_segment_bytes=3 * frame_bytes) as writer:
        writer.add_topic(TOPIC, "sensor_msgs/msg/Image")
        for k in range(N_FRAMES):
            image, _ = setup.camera.render(particles_in_view(setup, 25, rng), rng, frame_index=k)
            stamp_ns = 1_000_000_000 + k * 50_000_000
            writer.write_message(TOPIC, stamp_ns, image_bag_message(writer.store, image, stamp_ns, "cam"))
    assert writer.segments_closed == 2
    common = ["--calibration", directory / "camera.yaml", "--white", directory / "white.png",
              "--bag", directory / "rec"]
    reference = directory / "jobs1.csv"
    status, stderr = _locate(*common, "-o", reference)
    assert status == 0, stderr
    return directory, common, reference.read_bytes()


@pytest.fixture(scope="module")
def cluster():
    import dask
    from distributed import Client, LocalCluster

    # the nanny starts worker processes by spawn: no fork of this threaded process (the known deadlock)
    assert dask.config.get("distributed.worker.multiprocessing-method") == "spawn"
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as local:
        with Client(local) as client:
            yield local, client


def _locate(*args) -> tuple[int, str]:
    """``locate ARGS --quiet`` in this process (its kernels and locator load once per module): status, stderr."""
    from plen_locate.locate_cli import main

    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr):
        status = main([*map(str, args), "--quiet"])
    return status, stderr.getvalue()


def test_ranges_cover_the_recording_in_order_and_read_the_same_frames(recording):
    """Ranges cut inside segments; their frames, joined, are the one-pass frames (index, stamp, name, pixels)."""
    directory, _, _ = recording
    ranges = plan_bag_ranges(directory / "rec", TOPIC, min_ranges=4, frames_per_range=32)
    assert [(r.first, r.count, r.skip) for r in ranges] == [(0, 2, 0), (2, 1, 2), (3, 2, 0), (5, 1, 2)]
    assert len({r.bag for r in ranges}) == 2
    whole = list(bag_frames(directory / "rec", TOPIC))

    class Echo:
        def locate(self, pixels):
            return pixels

    joined = [f for r in ranges for f in locate_range(r, Echo()).frames]
    assert [(f.index, f.stamp_ns) for f in joined] == [(f.index, f.stamp_ns) for f in whole]
    assert all(np.array_equal(a.table, b.pixels) for a, b in zip(joined, whole))


def test_a_range_that_cannot_be_read_names_the_path_and_where(tmp_path):
    missing = tmp_path / "gone" / "segment_0003"
    result = locate_range(FrameRange(12, 4, bag=str(missing), recording=str(tmp_path), topic=TOPIC), None,
                          where="worker tcp://10.0.0.7:4242 on node7")
    assert result.frames == [] and result.frames_missing == 4
    assert "worker tcp://10.0.0.7:4242 on node7" in result.error and str(missing) in result.error


def test_jobs_and_scheduler_give_the_same_csv_bytes(recording, cluster):
    directory, common, reference = recording
    local, _ = cluster
    jobs = directory / "jobs2.csv"
    status, stderr = _locate(*common, "-o", jobs, "--jobs", 2, "--frames-per-task", 2)
    assert status == 0, stderr
    assert jobs.read_bytes() == reference
    for per_task in (32, 1):
        out = directory / f"scheduler_{per_task}.csv"
        status, stderr = _locate(*common, "-o", out, "--scheduler", local.scheduler_address,
                                 "--frames-per-task", per_task)
        assert status == 0, stderr
        assert out.read_bytes() == reference, per_task
        assert f"locate: {N_FRAMES} frames" in stderr


def test_process_passes_the_scheduler_on(recording, cluster, capsys):
    """``process --scheduler``: its particles.csv is the --jobs CSV, its summary names the scheduler."""
    from plen_track.process_cli import main as process

    directory, _, reference = recording
    local, _ = cluster
    out = directory / "processed"
    status = process([str(directory / "rec"), "-o", str(out), "--calibration", str(directory / "camera.yaml"),
                      "--white", str(directory / "white.png"), "--scheduler", local.scheduler_address,
                      "--animation-frames", "0", "--quiet"])
    assert status == 0, capsys.readouterr().err
    assert (out / "particles.csv").read_bytes() == reference
    assert f"with the workers of {local.scheduler_address}" in (out / "summary.txt").read_text()


def test_a_bag_path_no_worker_can_read_is_named_with_the_worker(recording, cluster):
    directory, common, _ = recording
    local, _ = cluster
    missing = directory / "not_here"
    args = [a if a != directory / "rec" else missing for a in common]
    status, stderr = _locate(*args, "-o", directory / "x.csv", "--scheduler", local.scheduler_address)
    assert status == 2
    assert str(missing) in stderr and "worker tcp://127.0.0.1:" in stderr, stderr


def test_an_unreachable_scheduler_is_one_message_and_status_2(recording):
    directory, common, _ = recording
    with socket.socket() as probe:  # a port nothing listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    started = time.monotonic()
    status, stderr = _locate(*common, "-o", directory / "y.csv", "--scheduler", f"tcp://127.0.0.1:{port}",
                             "--scheduler-timeout", 1)
    assert status == 2
    assert stderr.splitlines() == [stderr.splitlines()[0]], stderr  # one line
    assert f"locate: cannot reach the dask scheduler at tcp://127.0.0.1:{port} within 1 s" in stderr
    assert time.monotonic() - started < 30


def test_a_worker_lost_mid_run_loses_no_frame(recording, cluster):
    """A worker is killed while it holds a range: the range runs again elsewhere, the CSV is the same."""
    directory, common, reference = recording
    local, client = cluster
    out = directory / "lost.csv"
    for _ in range(3):  # a run can end before a worker was seen holding a range: then run again
        pids = client.run(os.getpid)
        run = threading.Thread(target=lambda: outcome.append(
            _locate(*common, "-o", out, "--scheduler", local.scheduler_address, "--frames-per-task", 1)))
        outcome, victim = [], None
        run.start()
        while victim is None and run.is_alive():
            busy = [address for address, keys in client.processing().items() if keys and address in pids]
            if busy:
                victim = busy[0]
                os.kill(pids[victim], signal.SIGKILL)
            time.sleep(0.005)
        run.join(timeout=180)
        if victim is not None:
            break
        client.wait_for_workers(2, timeout=60)
    assert victim is not None, "no run had a worker holding a range"
    status, stderr = outcome[0]
    assert status == 0, stderr
    assert out.read_bytes() == reference


def test_a_failed_range_is_counted_as_skipped(recording, tmp_path, capsys):
    """A range the cluster gave up on: its frames are counted and named, the exit status is 1."""
    from plen_locate.locate_cli import _write_csv

    ranges = [FrameRange(0, 2, bag="seg0"), FrameRange(2, 3, bag="seg1")]
    table = np.zeros(0, dtype=[("x", "f8")])
    results = [RangeResult(ranges[0], frames=[FrameOutcome(0, 10, table), FrameOutcome(1, 20, table)]),
               RangeResult(ranges[1], frames=[FrameOutcome(2, 30, table)],
                           error="failed on the cluster (KilledWorker: lost 3 times)")]
    args = Namespace(output=tmp_path / "p.csv", quiet=True)
    assert _write_csv(args, ranges, iter(results)) == 1
    err = capsys.readouterr().err
    assert "KilledWorker" in err and "frames 3-4 of seg1 not located (skipped)" in err
    assert "locate: 3 frames, 0 particles" in err and "; 2 frames skipped" in err

