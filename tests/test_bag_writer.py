"""`BagWriter`: raw frames as chunks of their own, written from the caller's buffer (#17); every reader agrees.

The MCAP files must read back through rosbags, the mcap library (its indexed reader and its
stream reader, which salvage relies on) and the mapped reader replay uses, message for message
and in order, the same as what rosbags' own writer makes of the same messages.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from rosbags.rosbag2 import Writer

from plen_driver.mapped_bag import mapped_messages
from plen_locate.bags import (
    FRAME_CHUNK_BYTES,
    STORAGE_PLUGINS,
    McapSalvage,
    SegmentedBagWriter,
    image_bag_message,
    read_messages,
    typestore,
)

FRAMES, CLOUDS = "/plen/image_raw", "/plen/particles"


def _messages():
    """Frames (1 MiB and more) and small messages, interleaved as a recorder gets them, as (topic, ns, bytes)."""
    store = typestore()
    rng = np.random.default_rng(3)
    out = []
    for k in range(7):
        frame = rng.integers(0, 256, (1024, 1024 + 8 * k), np.uint8)
        out.append((FRAMES, 10**9 + k * 33_000_000, store.serialize_cdr(
            image_bag_message(store, frame, k, "plen_camera_optical"), "sensor_msgs/msg/Image")))
        for j in range(k % 3):  # none, one or two small messages between frames
            small = rng.integers(0, 256, (4, 4 + j), np.uint8)
            out.append((CLOUDS, 10**9 + k * 33_000_000 + 1000 + j, store.serialize_cdr(
                image_bag_message(store, small, k, "x"), "sensor_msgs/msg/Image")))
    assert sum(len(data) >= FRAME_CHUNK_BYTES for _, _, data in out) == 7
    return out


def _as_tuples(messages):
    return [(m.topic, m.log_time_ns, bytes(m.rawdata)) for m in messages]


def test_frames_as_their_own_chunks_read_back_the_same_through_every_reader(tmp_path):
    written = _messages()
    with SegmentedBagWriter(tmp_path / "ours") as writer:
        for topic in (FRAMES, CLOUDS):
            writer.add_topic(topic, "sensor_msgs/msg/Image")
        for topic, ns, data in written:  # memoryviews, as the recorder has them from rcl
            writer.write(topic, ns, memoryview(data))
    (segment,) = (tmp_path / "ours").iterdir()
    (mcap_file,) = segment.glob("*.mcap")

    # rosbags' own writer, the reference
    store = typestore()
    reference = Writer(tmp_path / "reference", version=9, storage_plugin=STORAGE_PLUGINS["mcap"])
    reference.open()
    connections = {t: reference.add_connection(t, "sensor_msgs/msg/Image", typestore=store) for t in (FRAMES, CLOUDS)}
    for topic, ns, data in written:
        reference.write(connections[topic], ns, data)
    reference.close()

    expected = sorted(written, key=lambda m: m[1])
    assert _as_tuples(read_messages(tmp_path / "reference")) == expected
    assert _as_tuples(read_messages(segment)) == expected
    assert _as_tuples(mapped_messages(segment)) == expected
    assert _as_tuples(McapSalvage(mcap_file)) == expected  # the stream reader: no summary used
    with open(mcap_file, "rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        indexed = [(channel.topic, message.log_time, bytes(message.data))
                   for _, channel, message in reader.iter_messages(log_time_order=True)]
    assert indexed == expected
    assert summary.statistics.message_count == len(written)
    # each frame is a chunk of one message, the small messages in chunks between them
    frame_chunks = [c for c in summary.chunk_indexes if c.uncompressed_size >= FRAME_CHUNK_BYTES]
    assert len(frame_chunks) == 7
    assert all(c.message_start_time == c.message_end_time and c.compressed_size == c.uncompressed_size
               for c in frame_chunks)
    # the first chunk holds the schemas and channels alone (the first message is a frame): timed as that frame
    assert all(c.message_start_time <= c.message_end_time for c in summary.chunk_indexes)


def test_a_truncated_recording_of_frame_chunks_keeps_every_complete_frame(tmp_path):
    written = [m for m in _messages() if m[0] == FRAMES]
    with SegmentedBagWriter(tmp_path / "rec") as writer:
        writer.add_topic(FRAMES, "sensor_msgs/msg/Image")
        for topic, ns, data in written:
            writer.write(topic, ns, data)
    (mcap_file,) = Path(tmp_path / "rec").glob("*/*.mcap")
    data = mcap_file.read_bytes()
    cut = int(len(data) * 0.6)  # a power cut inside the fifth frame's chunk
    mcap_file.write_bytes(data[:cut])
    salvaged = _as_tuples(McapSalvage(mcap_file))
    assert salvaged == written[:len(salvaged)] and len(salvaged) == 4
