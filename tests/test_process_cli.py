"""process: locate + track + figures offline over a simulate recording, scored against its truth."""
import subprocess

import numpy as np
import pytest

from conftest import executable, vortex_ring_recording


@pytest.fixture(scope="module")
def small_recording(tmp_path_factory):
    return vortex_ring_recording(tmp_path_factory.mktemp("process") / "rec", n_particles=150, n_frames=12, seed=4)


def test_process_a_recording(small_recording, tmp_path):
    out = tmp_path / "results"
    result = subprocess.run([executable("plen_track", "process"), str(small_recording), "-o", str(out), "--jobs", "2",
                             "--fps", "30", "--quiet"], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    for name in ("particles.csv", "tracks.csv", "tracks_raw.png", "tracks_smoothed.png", "velocity_raw.png",
                 "velocity_smoothed.png", "tracks_3d.gif", "summary.txt"):
        assert (out / name).is_file(), name
    summary = (out / "summary.txt").read_text()
    located = float(summary.split("located ")[2].split(" %")[0])
    assert located > 70.0, summary
    assert "correct links" in summary
    header = (out / "tracks.csv").read_text().splitlines()[0]
    assert header.startswith("track_id,frame,x_mm,y_mm,z_mm,x_raw_mm")
    # the 3D animation: one picture per frame of the tracks' span (12 frames < the 60-picture cap), all different
    from PIL import Image, ImageSequence

    from plen_track.plots import animation_frames
    frames = np.loadtxt(out / "tracks.csv", delimiter=",", skiprows=1, usecols=1, dtype=int)
    with Image.open(out / "tracks_3d.gif") as gif:
        pictures = [np.asarray(p.convert("RGB")).astype(int) for p in ImageSequence.Iterator(gif)]
    assert len(pictures) == len(animation_frames(frames.min(), frames.max(), 60)) == frames.max() - frames.min() + 1
    assert all(np.abs(a - b).mean() > 0.5 for a, b in zip(pictures, pictures[1:]))


def test_process_needs_a_calibration(tmp_path):
    result = subprocess.run([executable("plen_track", "process"), str(tmp_path), "-o", str(tmp_path / "o")],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "--calibration and --white are needed" in result.stderr
