"""Frames without copies in Python: bags read in place (mapped_bag), rcl's serialized calls (rcl_serialized)."""
from __future__ import annotations

import time

import numpy as np
import pytest

from conftest import spin_until
from plen_driver.mapped_bag import NotMapped, mapped_messages
from plen_locate.bags import image_bag_message, read_messages, typestore, write_bag

TOPIC = "/plen/image_raw"


def write_two_topic_bag(path, storage: str = "mcap") -> None:
    """Frames of two sizes on two topics, interleaved, log times out of order between the topics."""
    store = typestore()
    rng = np.random.default_rng(3)
    messages = []
    for i in range(6):
        stamp = 1_000_000_000 + i * 10_000_000
        messages.append((TOPIC, stamp, image_bag_message(store, rng.integers(0, 255, (64, 80), np.uint8), stamp, "a")))
        messages.append(("/other", stamp - 5_000_000, image_bag_message(
            store, rng.integers(0, 65535, (8, 8), np.uint16), stamp, "b")))
    write_bag(path, {TOPIC: "sensor_msgs/msg/Image", "/other": "sensor_msgs/msg/Image"}, iter(messages), storage)


def as_tuples(messages) -> list[tuple]:
    return [(m.topic, m.msgtype, m.log_time_ns, bytes(m.rawdata)) for m in messages]


def test_mapped_messages_are_the_bags_messages(tmp_path):
    write_two_topic_bag(tmp_path / "bag")
    for topics in ([TOPIC], None):
        mapped = list(mapped_messages(tmp_path / "bag", topics))
        assert all(isinstance(m.rawdata, memoryview) for m in mapped)  # views on the file, not copies
        assert as_tuples(mapped) == as_tuples(read_messages(tmp_path / "bag", topics))
    assert len(as_tuples(mapped_messages(tmp_path / "bag", [TOPIC]))) == 6


def test_bags_not_read_in_place_are_refused_before_reading(tmp_path):
    write_two_topic_bag(tmp_path / "sqlite", storage="sqlite3")
    with pytest.raises(NotMapped, match="not MCAP"):
        mapped_messages(tmp_path / "sqlite", [TOPIC])
    write_two_topic_bag(tmp_path / "bag")
    with pytest.raises(NotMapped, match="none of the topics"):
        mapped_messages(tmp_path / "bag", ["/absent"])
    mcap = next((tmp_path / "bag").glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[:-200])  # a cut file: no summary
    with pytest.raises(NotMapped):
        mapped_messages(tmp_path / "bag", [TOPIC])


def test_serialized_publish_and_take_round_trip_and_reuse_buffers(rclpy_context):
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import Image

    from plen_locate.common import rcl_serialized
    from plen_locate.common.image_cdr import SerializedImage, image_cdr
    from plen_locate.common.qos import data_qos

    node = Node("zero_copy_test", context=rclpy_context)
    executor = SingleThreadedExecutor(context=rclpy_context)
    executor.add_node(node)
    received = []
    subscription = rcl_serialized.subscribe_serialized(
        node, Image, "/zero_copy", data_qos(10),
        lambda data, received_ns: received.append((bytes(data), received_ns, SerializedImage.parse(data).stamp_ns)))
    publisher = node.create_publisher(Image, "/zero_copy", data_qos(10))
    assert spin_until(node, lambda: publisher.get_subscription_count() == 1, 10.0, executor)
    rng = np.random.default_rng(5)
    sent = [image_cdr(rng.integers(0, 255, shape, np.uint8), 7_000_000_000 + i, "f")
            for i, shape in enumerate([(16, 16), (600, 700), (20, 30)])]
    for i, message in enumerate(sent):
        rcl_serialized.publish_serialized(publisher, message if i % 2 else memoryview(message))
    assert spin_until(node, lambda: len(received) == len(sent), 10.0, executor)
    assert [data for data, _, _ in received] == sent
    assert [stamp for _, _, stamp in received] == [7_000_000_000 + i for i in range(len(sent))]
    now_ns = time.time_ns()
    assert all(0 < received_ns <= now_ns for _, received_ns, _ in received) or not rcl_serialized.available
    if rcl_serialized.available:  # every view is gone: the buffers are back for the next takes, grown to fit
        assert len(subscription.taker._free) >= 1
        assert max(m.buffer_capacity for m in subscription.taker._free) >= len(sent[1])
        assert subscription.take() is None  # nothing waiting
    node.destroy_node()
