"""Serialized sensor_msgs/Image (plen_locate.common.image_cdr) against rclpy's own (de)serialization."""
import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Image

from plen_locate.common.image_cdr import CdrFormatError, SerializedImage, image_cdr
from plen_locate.common.images import DEPTH_ENCODINGS, ENCODINGS, ImageFormatError, array_to_image, image_to_array

ALL_ENCODINGS = {**ENCODINGS, **DEPTH_ENCODINGS}
CASES = [((16, 24), np.uint8, "plen_camera_optical"), ((3, 5), np.uint16, "a"), ((4, 7), np.float32, ""),
         ((2, 3), np.uint8, "ab"), ((5, 2), np.uint16, "abc")]  # frame ids of every length mod 4


@pytest.mark.parametrize("shape, dtype, frame_id", CASES)
def test_image_cdr_is_the_message_rclpy_reads(shape, dtype, frame_id):
    pixels = (np.random.default_rng(0).random(shape) * 200).astype(dtype)
    msg = deserialize_message(image_cdr(pixels, 1_234_567_890_123, frame_id), Image)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (1234, 567_890_123, frame_id)
    assert np.array_equal(image_to_array(msg, encodings=ALL_ENCODINGS), pixels)
    reference = array_to_image(pixels, 1_234_567_890_123, frame_id)
    assert (msg.encoding, msg.step, msg.is_bigendian) == (reference.encoding, reference.step, 0)


@pytest.mark.parametrize("shape, dtype, frame_id", CASES)
def test_parse_reads_what_rclpy_wrote_and_rewrites_the_header(shape, dtype, frame_id):
    pixels = (np.random.default_rng(1).random(shape) * 200).astype(dtype)
    raw = serialize_message(array_to_image(pixels, 7_000_000_005, frame_id))
    image = SerializedImage.parse(raw)
    assert (image.stamp_ns, image.frame_id, image.height, image.width) == (7_000_000_005, frame_id, *shape)
    view = image_to_array(image, encodings=ALL_ENCODINGS)
    assert np.array_equal(view, pixels) and not view.flags.owndata  # a view on the received bytes
    assert image.with_header(image.stamp_ns, frame_id) is raw  # unchanged: not copied
    moved = deserialize_message(image.with_header(12_000_000_001, "elsewhere"), Image)
    assert (moved.header.stamp.sec, moved.header.stamp.nanosec, moved.header.frame_id) == (12, 1, "elsewhere")
    assert np.array_equal(image_to_array(moved, encodings=ALL_ENCODINGS), pixels)


def test_big_endian_pixels_keep_their_byte_order():
    msg = array_to_image(np.arange(12, dtype=np.uint16).reshape(3, 4), 5, "f")
    msg.is_bigendian = 1
    msg.data = bytes(np.arange(12, dtype=">u2").tobytes())
    image = SerializedImage.parse(serialize_message(msg))
    assert image.is_bigendian == 1
    assert np.array_equal(image_to_array(image), np.arange(12).reshape(3, 4))
    again = deserialize_message(image.with_header(6, "g"), Image)
    assert again.is_bigendian == 1 and np.array_equal(image_to_array(again), np.arange(12).reshape(3, 4))


def test_broken_bytes_are_refused_by_name():
    raw = serialize_message(array_to_image(np.zeros((8, 8), np.uint8), 1, "f"))
    for broken in (b"", b"\x07\x01\x00\x00" + raw[4:], raw[:30], raw[:-1]):
        with pytest.raises(CdrFormatError) as error:
            SerializedImage.parse(broken)
        assert error.value.kind == "cdr"
    with pytest.raises(ImageFormatError):  # a whole message of the wrong size is the image checks' case
        image_to_array(SerializedImage.parse(raw), expected_shape=(2048, 2048))
