"""Frame sources without ROS: numbered image files and rosbag2 bags.

Each source yields `SourceFrame` items in input order; a frame that cannot be read is yielded
with ``pixels = None`` and ``error`` set, so the caller counts and reports it and goes on.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np

from plen_locate.bags import BagError, BagMessage, read_messages, typestore
from plen_locate.common.image_cdr import CdrFormatError, SerializedImage
from plen_locate.common.images import ImageFormatError, image_to_array

IMAGE_SUFFIXES = (".png", ".tif", ".tiff")
NS_PER_S = 1_000_000_000


@dataclass
class SourceFrame:
    """One frame of a source, or the reason it could not be read.

    ``index`` counts frames in input order from 0 (unreadable ones included); ``stamp_ns`` is the
    acquisition stamp (recorded for bags, ``start + index / fps`` for image files); ``pixels`` is
    (height, width) uint8 or uint16 (or the serialized message: `bag_frames` ``serialized``); ``name`` names
    the input (file path, bag:index).
    """

    index: int
    stamp_ns: int
    pixels: np.ndarray | SerializedImage | None
    name: str
    error: str | None = None
    frame_id: str | None = None


def _natural_key(path: Path) -> list:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]


def list_image_files(path: str | os.PathLike) -> list[Path]:
    """Image files of a sequence: a directory's PNG/TIFF files in natural order, or one file."""
    path = Path(path)
    if path.is_dir():
        files = sorted((p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=_natural_key)
        if not files:
            raise FileNotFoundError(f"{path}: no PNG or TIFF files")
        return files
    if path.is_file():
        return [path]
    raise FileNotFoundError(f"{path}: no such file or directory")


def read_image_file(path: str | os.PathLike) -> np.ndarray:
    """Read one single-channel 8- or 16-bit PNG/TIFF as a (height, width) array.

    Raises `ValueError` naming the file when it is empty, truncated, not an image, or not one
    channel of 8 or 16 bits.
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{path}: is a directory, not an image file (give its files, e.g. {path}/*.png)")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: empty file")
    pixels = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if pixels is None:
        raise ValueError(f"{path}: not a readable PNG/TIFF image (truncated or corrupt)")
    if pixels.ndim != 2:
        raise ValueError(f"{path}: expected one channel, got shape {pixels.shape}")
    if pixels.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"{path}: expected 8 or 16 bit pixels, got {pixels.dtype}")
    return pixels


def image_file_frames(paths: Sequence[Path], fps: float, start_stamp_ns: int = 0,
                      first_index: int = 0) -> Iterator[SourceFrame]:
    """Frames of an image-file sequence, stamped ``start_stamp_ns + index / fps``.

    ``first_index``: the index of ``paths[0]`` in the whole sequence (a part of it read elsewhere).
    """
    if fps <= 0:
        raise ValueError(f"fps must be > 0 for image files, got {fps}")
    for index, path in enumerate(paths, start=first_index):
        stamp_ns = start_stamp_ns + round(index * NS_PER_S / fps)
        try:
            yield SourceFrame(index, stamp_ns, read_image_file(path), str(path))
        except (ValueError, OSError) as error:
            yield SourceFrame(index, stamp_ns, None, str(path), error=str(error))


def bag_frames(path: str | os.PathLike, topic: str, serialized: bool = False) -> Iterator[SourceFrame]:
    """Frames of the sensor_msgs/Image messages on ``topic`` of a bag, with their recorded stamps.

    With ``serialized`` each frame's ``pixels`` is the message as recorded, a
    `plen_locate.common.image_cdr.SerializedImage` (encoding and layout checked, the pixels not
    copied): what a node that republishes the frames needs. Raises `BagError` when the bag cannot
    be opened or read on (the frames before are yielded).
    """
    store = typestore()
    found = False
    for index, message in enumerate(read_messages(path, [topic])):
        found = True
        yield image_message_frame(store, message, index, f"{path}:{topic}#{index}", serialized)
    if not found:
        raise BagError(f"{path}: no messages on topic {topic}")


def image_message_frame(store, message: BagMessage, index: int, name: str, serialized: bool = False) -> SourceFrame:
    """The `SourceFrame` of one bag message that should be a sensor_msgs/Image (``error`` set when not).

    With ``serialized`` its ``pixels`` is the message as recorded (`bag_frames`).
    """
    if message.msgtype != "sensor_msgs/msg/Image":
        return SourceFrame(index, message.log_time_ns, None, name,
                           error=f"{name}: type {message.msgtype} is not sensor_msgs/msg/Image")
    try:
        if serialized:
            frame = SerializedImage.parse(message.rawdata)
            image_to_array(frame)  # the checks of a decoded frame, on a view
            return SourceFrame(index, frame.stamp_ns, frame, name, frame_id=frame.frame_id)
        image = store.deserialize_cdr(message.rawdata, message.msgtype)
        stamp_ns = image.header.stamp.sec * NS_PER_S + image.header.stamp.nanosec
        return SourceFrame(index, stamp_ns, np.array(image_to_array(image)), name, frame_id=image.header.frame_id)
    except (ImageFormatError, CdrFormatError) as error:
        return SourceFrame(index, message.log_time_ns, None, name, error=f"{name}: {error}")
    except Exception as error:  # noqa: BLE001 - rosbags raises several types on corrupt CDR
        return SourceFrame(index, message.log_time_ns, None, name,
                           error=f"{name}: cannot deserialize ({type(error).__name__}: {error})")


def is_bag(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a rosbag2 bag or a split recording of bags (not an image sequence)."""
    path = Path(path)
    if path.suffix in (".mcap", ".db3") or (path / "metadata.yaml").is_file():
        return True
    # an .mcap without metadata.yaml: a killed recorder's open segment (read as far as it is intact)
    return path.is_dir() and (any(path.glob("*.mcap")) or any(
        (p / "metadata.yaml").is_file() or any(p.glob("*.mcap")) for p in path.iterdir() if p.is_dir()))
