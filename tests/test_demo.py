"""`demo` end to end on a tiny built-in recording: every frame tracked, first_track_s in the summary.

Also the locator's start-up log: one line per stage, in order, before its first frame.
"""
from __future__ import annotations

import math
import re
import subprocess
import sys
import time

import yaml

from conftest import executable

STARTUP_STAGES = ("loading calibration", "loading white image", "building the locator", "ready: subscribed",
                  "first frame located")


def test_demo_tracks_every_frame_and_reports_first_track_s(ros_env, tmp_path):
    env = dict(ros_env, PLEN_CACHE_DIR=str(tmp_path / "cache"))
    results = tmp_path / "results"
    started = time.monotonic()
    out = subprocess.run([sys.executable, executable("plen_driver", "demo"), "--frames", "6", "--particles", "30",
                          "--timeout-s", "120", "-o", str(results)], env=env, capture_output=True, text=True,
                         timeout=300)
    wall_s = time.monotonic() - started
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    live = yaml.safe_load((results / "summary.yaml").read_text())["live"]
    assert live["frames_replayed"] == live["frames_tracked"] == 6

    (log_file,) = (results / "logs").glob("etc_node_0*.log")
    log = log_file.read_text()
    positions = [log.find(stage) for stage in STARTUP_STAGES]
    assert -1 not in positions and positions == sorted(positions), log[-3000:]
    ready_age_s = float(re.search(r"ready: .*\((\d+\.\d) s after the process started\)", log).group(1))
    first_frame_age_s = float(re.search(r"first frame located (\d+\.\d) s after", log).group(1))
    assert 0.0 < ready_age_s <= first_frame_age_s
    # the graph starts before the locator's process, and its first tracks follow the locator's first frame
    first_track_s = live["first_track_s"]
    assert math.isfinite(first_track_s)
    assert first_frame_age_s - 0.1 <= first_track_s < wall_s


def test_live_latency_counts_from_replays_schedule_not_from_a_late_probe():
    from plen_driver.demo import Probe, camera_to_tracks_s

    period_ns, t0, stamp0 = 33_333_333, 100.0, 7 * 10**9
    # replay's schedule: frame k due at t0 + k periods (its /diagnostics); tracks 0.05 s after each is due
    schedule = {"/replay_node": {"schedule_origin_monotonic_ns": str(round(t0 * 1e9)),
                                 "schedule_origin_stamp_ns": str(stamp0)}}
    due = {stamp0 + k * period_ns: t0 + k * period_ns / 1e9 for k in range(5)}
    # the probe took frames 1-3 late (starved): live, its arrivals are not the start
    arrivals = {s: t + (0.4 if s - stamp0 in (period_ns, 2 * period_ns, 3 * period_ns) else 0.002)
                for s, t in due.items()}
    probe = Probe(image_arrival=arrivals, tracks_arrival={s: t + 0.05 for s, t in due.items()}, diagnostics=schedule)
    live = camera_to_tracks_s(probe, live_rate=1.0)
    assert len(live) == 5 and max(abs(latency - 0.05) for latency in live) < 1e-6, live
    flow_controlled = camera_to_tracks_s(probe)  # arrival at the probe: negative for the late-taken frames
    assert min(flow_controlled) < 0 < max(flow_controlled)
    # a camera at half the recording's speed: the stamps' steps take twice as long
    half_rate = Probe(tracks_arrival={s: t0 + 2 * (t - t0) + 0.05 for s, t in due.items()}, diagnostics=schedule)
    assert max(abs(latency - 0.05) for latency in camera_to_tracks_s(half_rate, live_rate=0.5)) < 1e-6
    # without replay's schedule no latency is made up
    assert camera_to_tracks_s(Probe(image_arrival=arrivals, tracks_arrival=probe.tracks_arrival), 1.0) == []


def test_demo_prepare_makes_the_recording_the_demo_then_finds_and_starts_no_node(tmp_path, monkeypatch):
    # ./plen demo runs `demo --prepare ARGS` beside its build: the recording `demo ARGS` then uses, nothing more
    import argparse
    from dataclasses import fields

    from plen_driver.demo import DemoConfig, ensure_recording

    monkeypatch.setenv("PLEN_CACHE_DIR", str(tmp_path / "cache"))
    out = subprocess.run([sys.executable, "-m", "plen_driver.demo", "--prepare", "--frames", "2", "--particles", "10",
                          "-o", str(tmp_path / "results")], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    (recording,) = (tmp_path / "cache").iterdir()
    assert (recording / "recording.yaml").is_file() and (recording / "bag").is_dir()
    assert not (tmp_path / "results").exists()  # no graph ran
    options = {f.name: f.default for f in fields(DemoConfig)} | {"frames": 2, "particles": 10}
    assert ensure_recording(argparse.Namespace(**options)) == recording  # found: not generated again
