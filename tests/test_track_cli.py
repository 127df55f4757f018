"""`track` CLI and the track CSV: the offline chain on a locate-like CSV with known identities."""
import csv
import subprocess

import numpy as np
import pytest

from conftest import executable
from plen_track.tables import SmoothedTracks
from plen_track.track_cli import main
from plen_track.tracks_io import TRACK_COLUMNS, TrackFileError, read_particles_csv, read_tracks_csv, write_tracks_csv

LOCATE_COLUMNS = ("frame,stamp_ns,x_mm,y_mm,z_mm,x_px,y_px,virtual_depth,lens_type,n_views,residual_px,intensity")


def _write_locate_csv(path, n_particles=80, n_frames=25, seed=21, nan_rows=0):
    """A locate CSV of particles in uniform translation; returns the true id of each data row."""
    rng = np.random.default_rng(seed)
    start = rng.uniform([-10, -10, -5], [10, 10, 5], (n_particles, 3))
    velocity = np.array([0.4, 0.15, 0.05])
    ids = []
    with open(path, "w", newline="") as handle:
        handle.write(LOCATE_COLUMNS + "\n")
        for f in range(n_frames):
            order = rng.permutation(n_particles)
            xyz = start[order] + velocity * f + rng.normal(size=(n_particles, 3)) * [0.02, 0.02, 0.4]
            for pid, (x, y, z) in zip(order, xyz):
                handle.write(f"{f},{f * 5_000_000},{x:.6f},{y:.6f},{z:.6f},1000.5,990.25,4.2,1,7,0.3,0.8\n")
                ids.append(pid)
        for _ in range(nan_rows):
            handle.write(f"{n_frames - 1},0,,,,1000.5,990.25,4.2,1,7,0.3,0.8\n")
    return np.array(ids), velocity


def test_track_cli_end_to_end(tmp_path, capsys):
    particles = tmp_path / "particles.csv"
    ids, velocity = _write_locate_csv(particles, nan_rows=3)
    out = tmp_path / "tracks.csv"
    rc = main([str(particles), "-o", str(out), "--search-radius-mm", "1.0", "--trust-radius-mm", "0.15",
               "--prediction-radius-mm", "0.2", "--neighbourhood-radius-mm", "4"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "skipped 3 row(s)" in err
    with open(out, newline="") as handle:
        header = next(csv.reader(handle))
    assert tuple(header) == TRACK_COLUMNS
    tracks = read_tracks_csv(out)
    # every particle on one track over all 25 frames: 80 tracks of 25 rows
    assert len(np.unique(tracks.track_id)) == 80 and len(tracks) == 80 * 25
    # the raw columns are the input positions: each track holds one true particle
    table = read_particles_csv(particles)
    key = {tuple(np.round(p, 6)): i for p, i in zip(table.xyz_mm, ids)}
    truth = np.array([key[tuple(np.round(p, 6))] for p in tracks.xyz_raw_mm])
    for tid in np.unique(tracks.track_id):
        assert len(np.unique(truth[tracks.track_id == tid])) == 1
    median_velocity = np.median(tracks.velocity_mm_per_frame, axis=0)
    assert (np.abs(median_velocity - velocity) < [0.005, 0.005, 0.05]).all()


def test_track_executable_runs_like_ros2_run(tmp_path):
    particles = tmp_path / "particles.csv"
    _write_locate_csv(particles, n_particles=20, n_frames=12)
    out = tmp_path / "tracks.csv"
    proc = subprocess.run([executable("plen_track", "track"), str(particles), "-o", str(out), "--quiet"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    # the installed executable is the same program: byte-identical output to main() in this process
    in_process = tmp_path / "tracks_in_process.csv"
    assert main([str(particles), "-o", str(in_process), "--quiet"]) == 0
    assert out.read_bytes() == in_process.read_bytes()
    assert len(np.unique(read_tracks_csv(out).track_id)) >= 15      # most of the 20 particles tracked
    help_text = subprocess.run([executable("plen_track", "track"), "--help"], capture_output=True, text=True,
                               timeout=60).stdout
    for flag in ("--search-radius-mm", "--z-weight", "--acceleration-threshold-mm-per-frame2",
                 "--smoothing-half-window-frames", "--smoothing-window", "--link-max-gap-frames"):
        assert flag in help_text


@pytest.mark.parametrize("content, message", [
    ("", "empty file"),
    ("frame,x_mm,y_mm\n0,1,2\n", "missing column(s) z_mm"),
    ("frame,x_mm,y_mm,z_mm\n0,1,2,abc\n", "line 2"),
    ("frame,x_mm,y_mm,z_mm\nzero,1,2,3\n", "is not an integer"),
    ("frame,x_mm,y_mm,z_mm\n0,,,\n1,nan,1,1\n", "no particle with a finite position"),
])
def test_track_cli_bad_input(tmp_path, capsys, content, message):
    path = tmp_path / "bad.csv"
    path.write_text(content)
    rc = main([str(path), "-o", str(tmp_path / "t.csv"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and message in err and str(path) in err
    assert not (tmp_path / "t.csv").exists()


def test_track_cli_missing_file_and_bad_parameter(tmp_path, capsys):
    assert main([str(tmp_path / "nope.csv"), "-o", str(tmp_path / "t.csv")]) == 2
    assert "cannot open" in capsys.readouterr().err
    particles = tmp_path / "p.csv"
    _write_locate_csv(particles, n_particles=5, n_frames=3)
    assert main([str(particles), "-o", str(tmp_path / "t.csv"), "--z-weight", "-1"]) == 2
    assert "z_weight" in capsys.readouterr().err
    assert main([str(particles), "-o", str(tmp_path / "t.csv"), "--smoothing-window", "gaussian"]) == 2
    assert "smoothing_window: 'gaussian' is not one of ['adaptive', 'fixed']" in capsys.readouterr().err


def test_tracks_csv_round_trip(tmp_path):
    rng = np.random.default_rng(22)
    n = 50
    raw = rng.normal(size=(n, 3)) * 10
    raw[[3, 17, 18]] = np.nan                       # bridged frames: raw cells empty
    tracks = SmoothedTracks(track_id=np.repeat(np.arange(5), 10), frame=np.tile(np.arange(10), 5) + 100,
                            xyz_mm=rng.normal(size=(n, 3)) * 10, xyz_raw_mm=raw,
                            velocity_mm_per_frame=rng.normal(size=(n, 3)),
                            acceleration_mm_per_frame2=rng.normal(size=(n, 3)) * 1e-3,
                            detection=np.arange(n))
    path = tmp_path / "tracks.csv"
    write_tracks_csv(tracks, path)
    lines = path.read_text().splitlines()
    assert lines[0] == ",".join(TRACK_COLUMNS) and len(lines) == n + 1
    assert lines[4].split(",")[5:8] == ["", "", ""]
    back = read_tracks_csv(path)
    np.testing.assert_array_equal(back.track_id, tracks.track_id)
    np.testing.assert_array_equal(back.frame, tracks.frame)
    np.testing.assert_allclose(back.xyz_mm, tracks.xyz_mm, atol=1e-6)
    np.testing.assert_allclose(back.xyz_raw_mm, tracks.xyz_raw_mm, atol=1e-6)     # NaN == NaN here
    np.testing.assert_allclose(back.velocity_mm_per_frame, tracks.velocity_mm_per_frame, rtol=1e-6)
    np.testing.assert_allclose(back.acceleration_mm_per_frame2, tracks.acceleration_mm_per_frame2, rtol=1e-6)
    path.write_text("track_id,frame\n1,2\n")
    with pytest.raises(TrackFileError, match="header"):
        read_tracks_csv(path)
