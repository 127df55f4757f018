"""sensor_msgs/Image <-> numpy for the raw frames plen handles (mono8, mono16) and depth maps (32FC1).

`array_to_image` fills ``msg.data`` through ``array.array('B').frombytes``: assigning a numpy
array to ``msg.data`` makes rclpy copy it element by element (about 220 ms for 4 MB, against
about 1.4 ms this way). `image_to_array` follows ``msg.step`` (rows may be padded) and
``is_bigendian``.
"""
from __future__ import annotations

import array

import numpy as np
from sensor_msgs.msg import Image

from plen_locate.common.stamps import ns_to_stamp

#: encodings plen accepts as raw frames, with their numpy dtype (native order; byte order from the message)
ENCODINGS = {"mono8": np.dtype(np.uint8), "mono16": np.dtype(np.uint16)}
#: encodings of depth maps (refocus inputs: one float32 virtual depth per pixel)
DEPTH_ENCODINGS = {"32FC1": np.dtype(np.float32)}


class ImageFormatError(ValueError):
    """A raw frame whose encoding, size or buffer cannot be read as a plen frame.

    ``kind`` is a short stable key ('encoding', 'size', 'buffer') for counters.
    """

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


def image_to_array(msg: Image, expected_shape: tuple[int, int] | None = None,
                   encodings: dict[str, np.dtype] = ENCODINGS) -> np.ndarray:
    """Return the pixels of a one-channel image as an (height, width) array [row=y, col=x].

    The array is a view on the message buffer where the layout allows (read-only); copy it
    before writing. Raises `ImageFormatError` for an encoding not in ``encodings`` (raw frames
    by default; pass `DEPTH_ENCODINGS` for 32FC1 depth maps), a buffer shorter than
    ``step * height``, a step shorter than a row, or a size other than ``expected_shape``
    (height, width) when that is given.
    """
    dtype = encodings.get(msg.encoding)
    if dtype is None:
        raise ImageFormatError("encoding", f"encoding '{msg.encoding}' is not one of {sorted(encodings)}")
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if expected_shape is not None and (height, width) != tuple(expected_shape):
        raise ImageFormatError(
            "size", f"frame is {width}x{height} px, the calibration expects {expected_shape[1]}x{expected_shape[0]} px")
    row_bytes = width * dtype.itemsize
    if step < row_bytes:
        raise ImageFormatError("buffer", f"step {step} B is shorter than a row of {row_bytes} B")
    buffer = np.frombuffer(msg.data, dtype=np.uint8)
    if buffer.size < step * height:
        raise ImageFormatError("buffer", f"data holds {buffer.size} B, expected step*height = {step * height} B")
    rows = buffer[: step * height].reshape(height, step)[:, :row_bytes]
    pixel_dtype = dtype.newbyteorder(">" if msg.is_bigendian else "<")
    pixels = rows.view(pixel_dtype)
    if not pixel_dtype.isnative:
        pixels = pixels.astype(dtype)
    return pixels


def array_to_image(pixels: np.ndarray, stamp_ns: int, frame_id: str) -> Image:
    """Return a mono8 (uint8), mono16 (uint16) or 32FC1 (float32) array (height, width) as an Image.

    The message is little-endian (``is_bigendian = 0``) with ``step = width * bytes per pixel``.
    """
    pixels = np.asarray(pixels)
    if pixels.ndim != 2:
        raise ValueError(f"expected a (height, width) array, got shape {pixels.shape}")
    if pixels.dtype == np.uint8:
        encoding = "mono8"
    elif pixels.dtype == np.uint16:
        encoding = "mono16"
    elif pixels.dtype == np.float32:
        encoding = "32FC1"
    else:
        raise ValueError(f"expected uint8, uint16 or float32 pixels, got {pixels.dtype}")
    little = np.ascontiguousarray(pixels, dtype=pixels.dtype.newbyteorder("<"))
    msg = Image()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.height, msg.width = int(pixels.shape[0]), int(pixels.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = 0
    msg.step = int(pixels.shape[1] * pixels.dtype.itemsize)
    data = array.array("B")
    data.frombytes(little.tobytes())
    msg.data = data
    return msg
