"""simulate: recordings of every flow x preset, bags that read back with rosbags, same seed -> same bytes."""
from __future__ import annotations

import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from conftest import executable
from plen_driver import simulate
from plen_driver.synth.flows import FLOW_NAMES, make_flow
from plen_locate.calibration import load_calibration
from plen_locate.ground_truth import GROUND_TRUTH_COLUMNS, read_ground_truth_csv
from plen_locate.presets import PRESETS, get_preset


def run(out: Path, *args: str) -> int:
    return simulate.main(["-q", "-o", str(out), *args])


def files_of(directory: Path) -> dict[str, bytes]:
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


# every flow and every preset, each flow with two presets (rendering does not depend on the flow;
# every flow x preset volume is checked at the flow level in test_flows)
PAIRS = [("macro_f2.4", "fixed_field_y"), ("vortex", "fixed_field_z"), ("vortex", "vortex_ring"),
         ("micro_f26", "vortex_ring"), ("micro_f26", "droplet"), ("macro_f2.4", "droplet")]


def test_pairs_cover_every_flow_and_preset():
    assert {p for p, _ in PAIRS} == set(PRESETS) and {f for _, f in PAIRS} == set(FLOW_NAMES)


@pytest.mark.parametrize("preset, flow", PAIRS)
def test_flow_and_preset_are_written_with_one_command(tmp_path, preset, flow):
    out = tmp_path / flow
    assert run(out, "--preset", preset, "--flow", flow, "--particles", "40", "--frames", "1", "--seed", "3") == 0
    frame = cv2.imread(str(out / "frames" / "000000.png"), cv2.IMREAD_UNCHANGED)
    white = cv2.imread(str(out / "white.png"), cv2.IMREAD_UNCHANGED)
    assert frame.shape == white.shape == (2048, 2048) and frame.dtype == np.uint8
    assert white.mean() > 5 * frame.mean()
    assert load_calibration(out / "calibration.yaml").microlens == get_preset(preset).calibration.microlens
    truth = read_ground_truth_csv(out / "ground_truth.csv")
    expected = make_flow(flow, get_preset(preset).volume_mm, n_particles=40, seed=3, n_frames=1,
                         particle_diameters_mm=get_preset(preset).particle_diameters_mm)
    ids, xyz = expected.positions(0)
    np.testing.assert_array_equal(truth["particle_id"], ids)
    np.testing.assert_allclose(np.column_stack([truth["x_mm"], truth["y_mm"], truth["z_mm"]]), xyz, atol=1e-6)
    assert (out / "recording.yaml").is_file()
    # some particles are in view: micro-images were counted for them
    assert np.sum(truth["n_views_t1"]) > 0


def read_bag(path: Path):
    store = get_typestore(Stores.ROS2_KILTED)
    with AnyReader([path], default_typestore=store) as reader:
        assert [(c.topic, c.msgtype) for c in reader.connections] == [("/plen/image_raw", "sensor_msgs/msg/Image")]
        out = []
        for connection, log_time, raw in reader.messages():
            out.append((log_time, reader.deserialize(raw, connection.msgtype)))
        return out


@pytest.mark.parametrize("fmt, bit_depth", [("mcap", 16), ("sqlite3", 8)])
def test_bag_reads_back_with_rosbags_and_matches_the_image_files(tmp_path, fmt, bit_depth):
    common = ["--preset", "vortex", "--flow", "vortex_ring", "--particles", "100", "--frames", "2", "--fps", "30",
              "--seed", "11", "--bit-depth", str(bit_depth)]
    assert run(tmp_path / "bag", *common, "--format", fmt) == 0
    assert run(tmp_path / "tiff", *common, "--format", "tiff") == 0
    messages = read_bag(tmp_path / "bag" / "bag")
    assert len(messages) == 2
    truth = read_ground_truth_csv(tmp_path / "bag" / "ground_truth.csv")
    dtype = np.uint16 if bit_depth == 16 else np.uint8
    for k, (log_time, msg) in enumerate(messages):
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        assert stamp == log_time == round(k * 1e9 / 30)
        assert set(truth["stamp_ns"][truth["frame"] == k]) == {stamp}
        assert msg.header.frame_id == "plen_camera_optical"
        assert msg.encoding == ("mono16" if bit_depth == 16 else "mono8")
        assert (msg.height, msg.width, msg.is_bigendian) == (2048, 2048, 0)
        assert msg.step == 2048 * np.dtype(dtype).itemsize
        pixels = np.frombuffer(msg.data.tobytes(), dtype=np.dtype(dtype).newbyteorder("<")).reshape(2048, 2048)
        from_file = cv2.imread(str(tmp_path / "tiff" / "frames" / f"{k:06d}.tiff"), cv2.IMREAD_UNCHANGED)
        assert from_file.dtype == dtype
        np.testing.assert_array_equal(pixels, from_file)
    assert (tmp_path / "tiff" / "white.tiff").is_file()


def test_same_seed_same_bytes_other_seed_other_frames(tmp_path):
    common = ["--preset", "micro_f26", "--flow", "droplet", "--particles", "300", "--fps", "50"]
    for name, seed, fmt, frames in (("a", "5", "mcap", "2"), ("b", "5", "mcap", "2"), ("c", "6", "mcap", "1"),
                                    ("d", "5", "png", "1"), ("e", "5", "png", "1")):
        extra = ["--npz"] if name in "ab" else []
        assert run(tmp_path / name, *common, "--frames", frames, "--seed", seed, "--format", fmt, *extra) == 0
    a, b, c = files_of(tmp_path / "a"), files_of(tmp_path / "b"), files_of(tmp_path / "c")
    assert set(a) >= {"bag/metadata.yaml", "calibration.yaml", "ground_truth.csv", "ground_truth.npz", "white.png",
                      "recording.yaml"}
    assert a == b
    assert a["bag/bag.mcap"] != c["bag/bag.mcap"]
    first = [line for line in a["ground_truth.csv"].decode().splitlines() if not line.startswith("1,")]
    assert first != c["ground_truth.csv"].decode().splitlines()
    assert files_of(tmp_path / "d") == files_of(tmp_path / "e")
    header = (tmp_path / "a" / "ground_truth.csv").read_text().splitlines()[0].split(",")
    assert header == GROUND_TRUTH_COLUMNS
    assert header[:6] == ["frame", "stamp_ns", "particle_id", "x_mm", "y_mm", "z_mm"]
    # the npz holds every micro-image with its frame and particle
    data = np.load(tmp_path / "a" / "ground_truth.npz")
    assert set(data["micro_frame"]) == {0, 1}
    assert np.all(np.isin(data["micro_particle_id"], data["particle_id"]))
    assert data["micro_lens_ij"].shape[1] == 2 and data["micro_cut"].dtype == bool


def test_console_script_and_bad_arguments(tmp_path):
    exe = executable("plen_driver", "simulate")
    done = subprocess.run([exe, "--preset", "macro_f2.4", "--flow", "fixed_field_y", "--frames", "1", "-q",
                           "-o", str(tmp_path / "ok")], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "wrote 1 frames" in done.stdout
    truth = read_ground_truth_csv(tmp_path / "ok" / "ground_truth.csv")
    assert truth["diameter_mm"][0] == pytest.approx(5.927 / 20, abs=1e-6)
    bad = subprocess.run([exe, "--frames", "0", "-o", str(tmp_path / "bad")], capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 2 and "n_frames: 0 must be >= 1" in bad.stderr
    again = subprocess.run([exe, "--frames", "1", "-q", "-o", str(tmp_path / "ok")], capture_output=True, text=True,
                           timeout=120)
    assert again.returncode == 1 and "already exists" in again.stderr
    unknown = subprocess.run([exe, "--flow", "tornado", "-o", str(tmp_path / "x")], capture_output=True, text=True,
                             timeout=60)
    assert unknown.returncode == 2 and "tornado" in unknown.stderr


def test_parallel_rendering_gives_the_same_bytes(tmp_path):
    from plen_driver.synth.recording import RecordingConfig, write_recording

    config = RecordingConfig(preset="macro_f2.4", flow="vortex_ring", n_particles=30, n_frames=4, fps=30.0, seed=9,
                             fmt="png")
    write_recording(tmp_path / "one", config, jobs=1)
    write_recording(tmp_path / "two", config, jobs=2)
    for name in ["ground_truth.csv", "white.png"] + [f"frames/{k:06d}.png" for k in range(4)]:
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes(), name
