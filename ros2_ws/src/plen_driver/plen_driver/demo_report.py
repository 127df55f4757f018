"""The demo's summary: live figures from the probe, accuracy from the recording it made."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from plen_locate import topics
from plen_locate.bags import read_messages, typestore
from plen_locate.common.clouds import cloud_to_array
from plen_track.report import FrameParticles, analyse, summary_lines, write_figures

STAGE_KEYS = ("frames_in", "frames_out", "skipped_total", "lost_upstream", "processing_ms_median")
#: the ``live:`` section of summary.yaml, in order (docs/interfaces.md describes each)
LIVE_KEYS = ("frames_replayed", "frames_recorded", "frames_tracked", "frames_skipped", "frames_lost",
             "particle_clouds", "elapsed_s", "first_track_s", "throughput_fps", "latency_p50_ms", "latency_p99_ms")


def particles_from_recording(bag: Path) -> tuple[FrameParticles, dict[str, int]]:
    """Particles (mm) of every /plen/particles cloud in a recording, and message counts per topic."""
    store = typestore()
    stamps, xyz = [], []
    counts: dict[str, int] = {}
    for message in read_messages(bag):
        counts[message.topic] = counts.get(message.topic, 0) + 1
        if message.topic != topics.PARTICLES:
            continue
        cloud = store.deserialize_cdr(message.rawdata, message.msgtype)
        points = cloud_to_array(cloud)
        stamps.append(cloud.header.stamp.sec * 1_000_000_000 + cloud.header.stamp.nanosec)
        xyz.append(1e3 * np.stack([points["x"], points["y"], points["z"]], 1).astype(float))
    return FrameParticles.from_frames(stamps, xyz), counts


def write_report(results_dir: Path, bag: Path, live: dict, truth_csv: Path | None, fps: float,
                 live_mode: bool = False) -> int:
    """Print the summary, write summary.yaml and the PNGs; exit status 0 when every frame came through.

    ``live_mode`` (the camera-like run): every frame recorded and none lost, skipped frames allowed.
    """
    from plen_locate.ground_truth import read_ground_truth_csv

    particles, counts = particles_from_recording(bag)
    live = dict(live, frames_recorded=counts.get(topics.IMAGE_RAW, 0))
    truth = read_ground_truth_csv(truth_csv) if truth_csv and Path(truth_csv).exists() else None
    results = analyse(particles, truth)
    figures = write_figures(results, results_dir, fps, "demo")
    lines = ["", "=== plen demo summary ===",
             f"frames: replayed {live['frames_replayed']}, recorded {live['frames_recorded']}, tracked "
             f"{live['frames_tracked']}, skipped {live['frames_skipped']} (bridged), lost {live['frames_lost']}, "
             f"particle clouds {live['particle_clouds']}",
             f"recording {bag}: " + ", ".join(f"{t} {n}" for t, n in sorted(counts.items()))]
    for name, values in sorted(live["diagnostics"].items()):
        lines.append(f"  {name:<24} " + "  ".join(f"{k} {values.get(k, '?')}" for k in STAGE_KEYS))
    lines += [f"first track {live['first_track_s']:.1f} s after the graph started (node start-up included)",
              f"throughput: {live['throughput_fps']:.1f} frames/s over {live['elapsed_s']:.1f} s",
              f"latency camera-to-tracks: p50 {live['latency_p50_ms']:.0f} ms, p99 {live['latency_p99_ms']:.0f} ms"]
    lines += summary_lines(results)
    lines += ["figures: " + ", ".join(str(p) for p in figures)]
    print("\n".join(lines))
    summary = {"live": {k: live[k] for k in LIVE_KEYS}, "stages": live["diagnostics"],
               "recording_counts": counts, "text": lines[2:]}
    (results_dir / "summary.yaml").write_text(yaml.safe_dump(summary, sort_keys=False))
    if live_mode:
        complete = live["frames_lost"] == 0 and live["frames_recorded"] == live["frames_replayed"] > 0
    else:
        complete = live["frames_tracked"] == live["frames_replayed"] and live["frames_replayed"] > 0
    return 0 if complete else 1
