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


#: the stages of `latency_by_stage`: (name, from, to), each a topic's log time in the recording (or replay's schedule)
LATENCY_STAGES = (("frame_delivery", "published", topics.IMAGE_RAW),
                  ("locating", topics.IMAGE_RAW, topics.PARTICLES),
                  ("tracking", topics.PARTICLES, topics.TRACKS),
                  ("camera_to_tracks", "published", topics.TRACKS))


def log_times_s(bag: Path, wanted: tuple[str, ...] = (topics.IMAGE_RAW, topics.PARTICLES, topics.TRACKS)
                ) -> dict[str, dict[int, float]]:
    """topic -> header stamp (ns) -> log time (s) of its first message in a recording (the recorder's reception)."""
    from plen_driver.demo import header_stamp_ns

    times: dict[str, dict[int, float]] = {topic: {} for topic in wanted}
    for message in read_messages(bag, list(wanted)):
        times[message.topic].setdefault(header_stamp_ns(message.rawdata), message.log_time_ns / 1e9)
    return times


def latency_by_stage(times: dict[str, dict[int, float]], live_rate: float | None) -> dict[str, dict[str, float]]:
    """p50 / p99 / max (ms) of each stage of `LATENCY_STAGES` over the tracked frames, from the recorder's log times.

    ``published`` is replay's schedule (`plen_driver.demo.publication_time` of the raw frames'
    log times; with ``live_rate`` None, flow-controlled, the frames' reception). A frame's
    ``locating`` runs from the recorder's reception of the frame to that of its cloud: the
    locator's wait for the frames ahead of it, its step and the cloud's delivery.
    """
    from plen_driver.demo import publication_time

    points = dict(times, published={})
    published = publication_time(times[topics.IMAGE_RAW], live_rate)
    for stamp in times[topics.TRACKS]:
        if published(stamp) is not None:
            points["published"][stamp] = published(stamp)
    out = {}
    for name, start, end in LATENCY_STAGES:
        ms = [1e3 * (points[end][s] - points[start][s]) for s in times[topics.TRACKS]
              if s in points[start] and s in points[end]]
        out[name] = ({"p50": round(float(np.percentile(ms, 50)), 1), "p99": round(float(np.percentile(ms, 99)), 1),
                      "max": round(max(ms), 1), "frames": len(ms)} if ms else {"frames": 0})
    return out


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
                 live_mode: bool = False, live_rate: float = 1.0) -> int:
    """Print the summary, write summary.yaml and the PNGs; exit status 0 when every frame came through.

    ``live_mode`` (the camera-like run, replayed at ``live_rate`` x the recording's speed): every
    frame recorded and none lost, skipped frames allowed.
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
    stage_latency = latency_by_stage(log_times_s(bag), live_rate if live_mode else None)
    lines.append("latency by stage, from the recorder's receptions, ms p50 / p99 / max: " + "; ".join(
        f"{name} {v['p50']:.0f} / {v['p99']:.0f} / {v['max']:.0f}" for name, v in stage_latency.items() if v["frames"]))
    lines += [f"first track {live['first_track_s']:.1f} s after the graph started (node start-up included)",
              f"throughput: {live['throughput_fps']:.1f} frames/s over {live['elapsed_s']:.1f} s",
              f"latency camera-to-tracks: p50 {live['latency_p50_ms']:.0f} ms, p99 {live['latency_p99_ms']:.0f} ms"]
    lines += summary_lines(results)
    lines += ["figures: " + ", ".join(str(p) for p in figures)]
    print("\n".join(lines))
    summary = {"live": {k: live[k] for k in LIVE_KEYS}, "latency_by_stage_ms": stage_latency,
               "stages": live["diagnostics"],
               "recording_counts": counts, "text": lines[2:]}
    (results_dir / "summary.yaml").write_text(yaml.safe_dump(summary, sort_keys=False))
    if live_mode:
        complete = live["frames_lost"] == 0 and live["frames_recorded"] == live["frames_replayed"] > 0
    else:
        complete = live["frames_tracked"] == live["frames_replayed"] and live["frames_replayed"] > 0
    return 0 if complete else 1
