"""Truncated MCAP bags and a killed recorder's open segment: read what is intact, `recover` a readable bag (#19.6)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from conftest import executable
from etc_synthetic import particles_in_view, small_setup
from plen_locate.bags import (
    BagError,
    McapSalvage,
    bag_paths,
    image_bag_message,
    is_readable,
    read_messages,
    typestore,
    write_bag,
)

TOPIC = "/plen/image_raw"
N_FRAMES = 20


def _messages(store, n=N_FRAMES, size=512):
    for k in range(n):  # 256 KB frames: about 4 per 1 MB chunk of the rosbags writer
        yield TOPIC, k * 100_000_000, image_bag_message(store, np.full((size, size), k, np.uint8), k * 100_000_000,
                                                        "plen_camera_optical")


@pytest.fixture
def truncated(tmp_path):
    bag = tmp_path / "bag"
    write_bag(bag, {TOPIC: "sensor_msgs/msg/Image"}, _messages(typestore()))
    (mcap,) = bag.glob("*.mcap")
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])  # a disk full / power cut half-way
    return bag


def _frame_values(messages):
    store = typestore()
    return [int(store.deserialize_cdr(m.rawdata, m.msgtype).data[0]) for m in messages]


def test_a_half_truncated_bag_yields_its_intact_frames_and_says_what_was_lost(truncated):
    assert not is_readable(truncated)
    reports = []
    messages = list(read_messages(truncated, [TOPIC], report=reports.append))
    values = _frame_values(messages)
    assert 4 <= len(values) < N_FRAMES and values == list(range(len(values)))  # the first chunks, in order
    (line,) = reports
    assert f"read the intact {len(values)} messages" in line and "MB after them lost" in line and "recover" in line


def test_a_bag_with_nothing_intact_is_one_error(tmp_path):
    bag = tmp_path / "bag"
    write_bag(bag, {TOPIC: "sensor_msgs/msg/Image"}, _messages(typestore(), n=2))
    (mcap,) = bag.glob("*.mcap")
    mcap.write_bytes(mcap.read_bytes()[:100])
    with pytest.raises(BagError, match="nothing in it is intact"):
        list(read_messages(bag, report=lambda line: None))


def test_recover_rewrites_a_readable_bag(truncated, tmp_path):
    intact = len(list(read_messages(truncated, report=lambda line: None)))
    done = subprocess.run([executable("plen_locate", "recover"), str(truncated)], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    recovered = tmp_path / "bag_recovered"
    assert is_readable(recovered) and f"wrote {intact} messages to {recovered}" in done.stderr
    assert _frame_values(read_messages(recovered, [TOPIC])) == list(range(intact))
    again = subprocess.run([executable("plen_locate", "recover"), str(recovered)], capture_output=True, text=True,
                           timeout=60)
    assert again.returncode == 0 and "nothing to recover" in again.stderr
    missing = subprocess.run([executable("plen_locate", "recover"), str(tmp_path / "nope")], capture_output=True,
                             text=True, timeout=60)
    assert missing.returncode == 2 and "no such file" in missing.stderr


def test_locate_reads_the_intact_frames_of_a_truncated_bag(tmp_path):
    import cv2

    from plen_locate.calibration import save_calibration

    setup = small_setup("macro_f2.4")
    rng = np.random.default_rng(3)
    store = typestore()
    frames = [setup.camera.render(particles_in_view(setup, 20, rng), rng)[0] for _ in range(12)]
    bag = tmp_path / "frames"
    write_bag(bag, {TOPIC: "sensor_msgs/msg/Image"},
          ((TOPIC, k * 10**8, image_bag_message(store, f, k * 10**8, "cam")) for k, f in enumerate(frames)))
    (mcap,) = bag.glob("*.mcap")
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    cv2.imwrite(str(tmp_path / "white.png"), setup.camera.render_white(rng))
    save_calibration(setup.calibration, tmp_path / "camera.yaml")
    out = tmp_path / "particles.csv"
    done = subprocess.run([executable("plen_locate", "locate"), "--calibration", str(tmp_path / "camera.yaml"),
                           "--white", str(tmp_path / "white.png"), "--bag", str(bag), "-o", str(out), "--quiet"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "truncated or corrupt, read the intact" in done.stderr
    located = {int(line.split(",")[0]) for line in out.read_text().splitlines()[1:]}
    assert len(located) >= 4 and located == set(range(len(located)))


RECORDER = textwrap.dedent("""
    import sys, time
    import numpy as np
    from plen_locate.bags import SegmentedBagWriter, image_bag_message
    writer = SegmentedBagWriter(sys.argv[1], max_segment_bytes=3_000_000)
    writer.add_topic("/plen/image_raw", "sensor_msgs/msg/Image")
    for k in range(1000):
        writer.write_message("/plen/image_raw", k * 10**8,
                             image_bag_message(writer.store, np.full((512, 512), k % 250, np.uint8), k * 10**8, "c"))
        if k == 21:
            print("written", flush=True)
            time.sleep(60)  # killed here, with a segment open
""")


def test_a_killed_recorders_open_segment_is_read_and_recovered(tmp_path):
    recording = tmp_path / "recording"
    process = subprocess.Popen([sys.executable, "-c", RECORDER, str(recording)], stdout=subprocess.PIPE, text=True,
                               env=os.environ)
    try:
        assert process.stdout.readline().strip() == "written"
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=30)
    time.sleep(0.1)
    segments = bag_paths(recording)
    assert len(segments) == 2 and not (segments[-1] / "metadata.yaml").exists()  # the open one
    reports = []
    values = _frame_values(read_messages(recording, [TOPIC], report=reports.append))
    # segment 0 closed with frames 0-11; of 12-21 in the open one, the chunks written before the kill
    assert len(reports) == 1 and values == list(range(len(values))) and 16 <= len(values) < 22
    done = subprocess.run([executable("plen_locate", "recover"), str(recording)], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    assert all(is_readable(segment) for segment in bag_paths(recording))
    assert _frame_values(read_messages(recording, [TOPIC], report=reports.append)) == values and len(reports) == 1
    assert McapSalvage(next((segments[-1].with_name(segments[-1].name + ".broken")).glob("*.mcap"))).file_bytes > 0
