"""sensor_msgs/Image in its serialized (CDR) form: read and written without rclpy's message objects.

A 2048x2048 frame is 4 MB. rclpy's typed path copies it several times per message (into an
``array.array``, into the C message, into the serialized buffer) and a subscriber's take copies it
into a Python message again: about 10 ms per frame each way on the 2-core machine. The nodes
that move raw frames (replay_node, etc_node) publish and subscribe the serialized bytes instead
(rclpy's ``publish(bytes)`` and ``raw=True``): `SerializedImage.parse` reads header and layout
with a few ``struct`` reads and gives the pixels as a view on the received bytes; `image_cdr`
and `SerializedImage.with_header` write a message with one copy of the pixels (none when the
header is unchanged). No rclpy import: the layout is the ROS 2 plain CDR (XCDR1) encoding of
sensor_msgs/msg/Image that rmw_fastrtps and rosbag2 use (a 4-byte encapsulation header, then
each field aligned to its size from the end of that header); tests compare it byte for byte
with rclpy's ``serialize_message``.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

#: encapsulation header of little-endian plain CDR (what `image_cdr` writes)
CDR_LE = b"\x00\x01\x00\x00"
NS_PER_S = 1_000_000_000


class CdrFormatError(ValueError):
    """Bytes that are not a serialized sensor_msgs/Image; ``kind`` is the counter key ('cdr')."""

    kind = "cdr"


def _pad4(offset: int) -> int:
    return (offset + 3) & ~3


def _header_bytes(stamp_ns: int, frame_id: str, height: int, width: int, encoding: str, is_bigendian: int,
                  step: int, data_size: int) -> bytes:
    """Everything of a little-endian Image message before its pixel bytes."""
    if stamp_ns < 0:
        raise ValueError(f"stamp must be >= 0 ns, got {stamp_ns}")
    sec, nanosec = divmod(int(stamp_ns), NS_PER_S)
    frame = frame_id.encode() + b"\0"
    name = encoding.encode() + b"\0"
    out = bytearray(CDR_LE)
    out += struct.pack("<iII", sec, nanosec, len(frame)) + frame
    out += bytes(_pad4(len(out) - 4) - (len(out) - 4))
    out += struct.pack("<III", height, width, len(name)) + name
    out += struct.pack("<B", is_bigendian)
    out += bytes(_pad4(len(out) - 4) - (len(out) - 4))
    out += struct.pack("<II", step, data_size)
    return bytes(out)


def image_cdr(pixels: np.ndarray, stamp_ns: int, frame_id: str) -> bytes:
    """A (height, width) mono8 (uint8), mono16 (uint16) or 32FC1 (float32) array as serialized Image bytes.

    The same message as ``serialize_message(images.array_to_image(pixels, stamp_ns, frame_id))``
    (little-endian, ``step = width * bytes per pixel``), with one copy of the pixels.
    """
    pixels = np.asarray(pixels)
    encodings = {np.dtype(np.uint8): "mono8", np.dtype(np.uint16): "mono16", np.dtype(np.float32): "32FC1"}
    encoding = encodings.get(pixels.dtype.newbyteorder("="))
    if pixels.ndim != 2 or encoding is None:
        raise ValueError(f"expected a (height, width) uint8, uint16 or float32 array, got {pixels.dtype} "
                         f"{pixels.shape}")
    little = np.ascontiguousarray(pixels, dtype=pixels.dtype.newbyteorder("<"))
    height, width = little.shape
    head = _header_bytes(stamp_ns, frame_id, height, width, encoding, 0, width * little.itemsize, little.nbytes)
    return b"".join((head, memoryview(little).cast("B")))


@dataclass(frozen=True)
class SerializedImage:
    """A serialized sensor_msgs/Image, its fields read and its pixels left in place.

    It has the attributes `plen_locate.common.images.image_to_array` reads (``height``,
    ``width``, ``step``, ``encoding``, ``is_bigendian``, ``data``), so that function turns it into
    a pixel array without a copy.

    Attributes
    ----------
    raw : bytes or memoryview
        The whole serialized message (encapsulation header included).
    stamp_ns : int
        ``header.stamp`` in integer nanoseconds.
    frame_id : str
    height, width, step : int
        Rows, columns and bytes per row of the image.
    encoding : str
    is_bigendian : int
    data_offset, data_size : int
        Where the pixel bytes lie in ``raw`` and how many there are.
    """

    raw: bytes | memoryview
    stamp_ns: int
    frame_id: str
    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data_offset: int
    data_size: int

    @classmethod
    def parse(cls, raw: bytes | memoryview) -> "SerializedImage":
        """Read a serialized Image (plain CDR, either byte order); `CdrFormatError` when the bytes are not one."""
        try:
            if len(raw) < 4 or raw[0] != 0 or raw[1] not in (0, 1):
                raise CdrFormatError(f"not plain CDR (encapsulation header {bytes(raw[:4]).hex() or 'missing'})")
            order = "<" if raw[1] == 1 else ">"
            sec, nanosec, frame_len = struct.unpack_from(order + "iII", raw, 4)
            offset = 16 + frame_len
            frame_id = bytes(raw[16:offset - 1]).decode()
            offset = 4 + _pad4(offset - 4)
            height, width, name_len = struct.unpack_from(order + "III", raw, offset)
            offset += 12 + name_len
            encoding = bytes(raw[offset - name_len:offset - 1]).decode()
            is_bigendian = raw[offset]
            offset = 4 + _pad4(offset + 1 - 4)
            step, data_size = struct.unpack_from(order + "II", raw, offset)
            offset += 8
        except (struct.error, UnicodeDecodeError, IndexError) as error:
            raise CdrFormatError(f"not a serialized sensor_msgs/Image ({error})") from None
        if offset + data_size > len(raw):
            raise CdrFormatError(f"truncated: the pixel sequence of {data_size} B ends past the message's {len(raw)} B")
        return cls(raw, sec * NS_PER_S + nanosec, frame_id, height, width, encoding, is_bigendian, step, offset,
                   data_size)

    @property
    def data(self) -> memoryview:
        """The pixel bytes (a view on `raw`)."""
        return memoryview(self.raw)[self.data_offset:self.data_offset + self.data_size]

    def with_header(self, stamp_ns: int, frame_id: str) -> bytes | memoryview:
        """The serialized message with another stamp and frame id (little-endian; `raw` itself when unchanged)."""
        if stamp_ns == self.stamp_ns and frame_id == self.frame_id and self.raw[1] == 1:
            return self.raw
        head = _header_bytes(stamp_ns, frame_id, self.height, self.width, self.encoding, self.is_bigendian,
                             self.step, self.data_size)
        return b"".join((head, self.data))
