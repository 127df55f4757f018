"""rosbag2 bags through rosbags: one typestore with plen_msgs, readers and segmented writers.

No rclpy here: the offline tools and the recorder share this module. Bags are MCAP by default,
sqlite3 on request; both are read. A rosbags writer that is never closed leaves no readable bag
(its metadata is written on close), so `SegmentedBagWriter` splits a recording into segments
that each close on their own: a killed recorder loses at most the open segment.

A truncated MCAP file (disk full, power cut, kill -9) has no summary section or end magic, and
rosbags refuses it whole. `McapSalvage` reads its record stream from the start with the mcap
library (no summary needed) up to the first incomplete record: every complete chunk's messages
survive. `read_messages` falls back to it, names the bag and says how much was lost; the
``recover`` executable (`plen_locate.recover_cli`) rewrites a readable bag from it. An open
segment of a killed recorder (an .mcap without metadata.yaml) is read the same way.

Every bag is written by `BagWriter`: rosbags' writer, whose MCAP storage writes each large
message (a raw frame) as a chunk of its own straight from the caller's buffer
(`FrameChunkMcapWriter`).
"""
from __future__ import annotations

import io
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Sequence

from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import Connection
from rosbags.rosbag2 import StoragePlugin, Writer, storage_mcap
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

STORAGE_PLUGINS = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
#: messages of at least this many bytes (raw frames) are written as a chunk of their own, from the caller's buffer
FRAME_CHUNK_BYTES = 1 << 20
PLEN_MSG_TYPES = ("FrameInfo", "Track", "TrackArray")  # Track before TrackArray: it is used there


class BagError(RuntimeError):
    """A bag that cannot be opened or read; the message names the path and the cause."""


def plen_msgs_dir() -> Path:
    """The directory of plen_msgs' .msg files: installed share directory, else the source tree."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
        try:
            return Path(get_package_share_directory("plen_msgs")) / "msg"
        except PackageNotFoundError:
            pass
    except ImportError:
        pass
    return Path(__file__).resolve().parents[2] / "plen_msgs" / "msg"


def typestore() -> Typestore:
    """Typestore of ROS 2 Kilted with the plen_msgs types registered from their .msg files."""
    store = get_typestore(Stores.ROS2_KILTED)
    msg_dir = plen_msgs_dir()
    types = {}
    for name in PLEN_MSG_TYPES:
        types.update(get_types_from_msg((msg_dir / f"{name}.msg").read_text(), f"plen_msgs/msg/{name}"))
    store.register(types)
    return store


@dataclass(frozen=True)
class BagMessage:
    """One message read from a bag: topic, type name, log time (ns), raw CDR bytes."""

    topic: str
    msgtype: str
    log_time_ns: int
    rawdata: bytes


def bag_paths(path: str | os.PathLike) -> list[Path]:
    """The bag directories of a recording: the bag itself, or the segments under a split recording.

    A directory with an .mcap file but no metadata.yaml (a killed recorder's open segment) counts.
    """
    path = Path(path)
    if (path / "metadata.yaml").is_file() or path.suffix in (".mcap", ".db3") or _open_segment_files(path):
        return [path]
    # a SEGMENT.broken is what `recover` set aside after rewriting it
    segments = sorted(p for p in path.glob("*") if not p.name.endswith(".broken")
                      and ((p / "metadata.yaml").is_file() or _open_segment_files(p)))
    if not segments:
        raise BagError(f"{path}: no rosbag2 bag (no metadata.yaml) here or in its segment folders")
    return segments


def read_messages(path: str | os.PathLike, topics: Sequence[str] | None = None,
                  report: Callable[[str], None] | None = None) -> Iterator[BagMessage]:
    """Yield the messages of a bag (or of every segment of a split recording) in log-time order.

    A truncated MCAP bag (or open segment) yields its intact messages (in file
    order); ``report`` (default: stderr) gets one line naming it and what was lost (`McapSalvage`). Raises
    `BagError` naming the bag for a missing, empty or corrupt file with nothing to salvage.
    """
    report = report or _stderr
    bags = bag_paths(path)
    for bag in bags:
        yield from segment_messages(bag, topics, report, alone=len(bags) == 1)


def segment_messages(bag: str | os.PathLike, topics: Sequence[str] | None = None,
                     report: Callable[[str], None] | None = None, alone: bool = True) -> Iterator[BagMessage]:
    """The messages of one bag or one segment of a split recording (a path from `bag_paths`).

    As `read_messages` for that bag; ``alone`` False (a segment of a longer recording): a segment
    with nothing intact is reported, not raised.
    """
    bag, report = Path(bag), report or _stderr
    files = mcap_files(bag)
    if files and not is_readable(bag):
        for salvage in map(McapSalvage, files):
            yield from (m for m in salvage if topics is None or m.topic in topics)
            if not salvage.messages_read and alone:
                raise BagError(f"{salvage.path}: cannot read bag, and nothing in it is intact: {salvage.error}")
            report(salvage.summary())  # a recording's open segment may hold nothing yet: said, not raised
        return
    try:
        with AnyReader([bag], default_typestore=typestore()) as reader:
            connections = [c for c in reader.connections if topics is None or c.topic in topics]
            if not connections:  # rosbags reads every connection when given none
                return
            for connection, log_time, rawdata in reader.messages(connections=connections):
                yield BagMessage(connection.topic, connection.msgtype, int(log_time), bytes(rawdata))
    except (AnyReaderError, OSError, ValueError, KeyError, IndexError) as error:
        raise BagError(f"{bag}: cannot read bag: {error}") from error
    except Exception as error:  # noqa: BLE001 - storage plugins raise their own errors on corrupt files
        raise BagError(f"{bag}: cannot read bag ({type(error).__name__}): {error}") from error


def count_messages(bag: str | os.PathLike, topic: str) -> int:
    """How many messages on ``topic`` `segment_messages` yields for one bag or segment.

    From the bag's index where rosbags opens it (no message is read); a truncated or open MCAP
    segment is counted by reading its intact records (as they would be read). Raises `BagError`.
    """
    bag = Path(bag)
    if mcap_files(bag) and not is_readable(bag):
        return sum(1 for salvage in map(McapSalvage, mcap_files(bag)) for m in salvage if m.topic == topic)
    try:
        with AnyReader([bag], default_typestore=typestore()) as reader:
            return sum(c.msgcount for c in reader.connections if c.topic == topic)
    except Exception as error:  # noqa: BLE001 - rosbags and its storage plugins raise several types
        raise BagError(f"{bag}: cannot read bag ({type(error).__name__}): {error}") from error


class McapSalvage:
    """The messages of the complete records of an MCAP file, read as a stream up to the first broken one.

    Iterate it for the messages (`BagMessage`, in file order, one at a time); afterwards
    ``messages_read``, ``topics`` (topic -> type), ``intact_bytes`` (up to the end of the last
    complete record), ``file_bytes`` and ``error`` (why reading stopped; '' for a complete file)
    say what was read, and `summary` says it in one line.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.file_bytes = self.path.stat().st_size
        self.messages_read = 0
        self.topics: dict[str, str] = {}
        self.intact_bytes = 0
        self.error = ""

    def __iter__(self) -> Iterator[BagMessage]:
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import StreamReader

        schemas: dict[int, str] = {}
        channels: dict[int, tuple[str, str]] = {}
        with open(self.path, "rb") as stream:
            try:
                for record in StreamReader(stream, validate_crcs=True, record_size_limit=self.file_bytes).records:
                    if isinstance(record, Schema):
                        schemas[record.id] = record.name
                    elif isinstance(record, Channel):
                        channels[record.id] = (record.topic, schemas.get(record.schema_id, ""))
                        self.topics[record.topic] = channels[record.id][1]
                    elif isinstance(record, Message) and record.channel_id in channels:
                        topic, msgtype = channels[record.channel_id]
                        self.messages_read += 1
                        yield BagMessage(topic, msgtype, int(record.log_time), bytes(record.data))
                    self.intact_bytes = stream.tell()
            except Exception as stop:  # noqa: BLE001 - the first broken record ends the stream, whatever it raises
                self.error = f"{type(stop).__name__}: {stop}" if str(stop) else type(stop).__name__

    def summary(self) -> str:
        """One line: the file, what was read, what was lost."""
        lost = self.file_bytes - self.intact_bytes
        return (f"{self.path}: {'truncated or corrupt' if self.error else 'no summary'}, read the intact "
                f"{self.messages_read} messages ({self.intact_bytes / 1e6:.1f} of {self.file_bytes / 1e6:.1f} MB); "
                f"{lost / 1e6:.1f} MB after them lost" + (f" ({self.error})" if self.error else "")
                + "; `recover` rewrites a readable bag")


def mcap_files(bag: Path) -> list[Path]:
    """The .mcap files of a bag (directory or file)."""
    if bag.suffix == ".mcap":
        return [bag]
    return sorted(bag.glob("*.mcap")) if bag.is_dir() else []


def _open_segment_files(path: Path) -> list[Path]:
    return mcap_files(path) if path.is_dir() and not (path / "metadata.yaml").is_file() else []


def is_readable(bag: Path) -> bool:
    """Whether rosbags opens the bag (a truncated MCAP has no end magic; an open segment no metadata)."""
    if _open_segment_files(bag):
        return False
    try:
        with AnyReader([bag], default_typestore=typestore()):
            return True
    except Exception:  # noqa: BLE001 - any failure to open: salvage instead
        return False


def _stderr(line: str) -> None:
    print(line, file=sys.stderr)


def topic_types(path: str | os.PathLike) -> dict[str, str]:
    """Topic name -> message type of a bag (first segment of a split recording)."""
    bag = bag_paths(path)[0]
    try:
        with AnyReader([bag], default_typestore=typestore()) as reader:
            return {c.topic: c.msgtype for c in reader.connections}
    except Exception as error:  # noqa: BLE001
        raise BagError(f"{bag}: cannot read bag: {error}") from error


class FrameChunkMcapWriter(storage_mcap.McapWriter):
    """rosbags' MCAP storage writer, writing each message of `FRAME_CHUNK_BYTES` or more as a chunk of its own.

    rosbags builds every message record in a buffer, copies it into the chunk's buffer, that
    into the chunk record's and that into the file: four copies of each 4 MB frame, ~3 ms of the
    recorder's CPU per frame on the 2-core machine (#17). A large message's chunk here (the
    MCAP spec's Chunk, MessageIndex and ChunkIndex records, uncompressed, no CRC: what rosbags
    writes too) is a header followed by the caller's buffer, written to the file as it is. The
    pending chunk of smaller messages (and schemas, channels) is closed first, so that the
    chunks stay in the order their messages were written. Compressed storage is rosbags' own.
    """

    def write(self, connection: Connection, timestamp: int, data: bytes | memoryview) -> None:
        size = memoryview(data).nbytes
        if size < FRAME_CHUNK_BYTES or self.compression:
            super().write(connection, timestamp, data)
            return
        if self.chunk.bio.tell():
            if not self.chunk.msgs:  # schemas and channels alone: timed as the frame, so that they sort before it
                self.chunk.message_start_time = self.chunk.message_end_time = timestamp
            self.close_chunk()
        self.message_start_time = min(timestamp, self.message_start_time)
        self.message_end_time = max(timestamp, self.message_end_time)
        self.channel_stats[connection.id] += 1
        message_length = 2 + 4 + 8 + 8 + size  # channel id, sequence, log and publish time, data
        records_length = 1 + 8 + message_length
        head = io.BytesIO()
        for value, width in ((timestamp, 8), (timestamp, 8), (records_length, 8), (0, 4)):
            head.write(value.to_bytes(width, "little"))  # start, end, uncompressed size, CRC (0: none)
        storage_mcap.write_string(head, self.compression)
        head.write(records_length.to_bytes(8, "little"))
        head.write(b"\x05" + message_length.to_bytes(8, "little") + connection.id.to_bytes(2, "little")
                   + (0).to_bytes(4, "little") + timestamp.to_bytes(8, "little") + timestamp.to_bytes(8, "little"))
        chunk_start = self.bio.tell()
        self.bio.write(b"\x06" + (head.tell() + size).to_bytes(8, "little") + head.getbuffer())
        self.bio.write(data)  # larger than the file's buffer: one write from the caller's memory
        chunk_end = self.bio.tell()
        index = io.BytesIO()
        for value, width in ((connection.id, 2), (16, 4), (timestamp, 8), (0, 8)):
            index.write(value.to_bytes(width, "little"))  # the message at offset 0 of the chunk's records
        storage_mcap.write_record(self.bio, 0x07, index)
        chunk_index = io.BytesIO()
        for value, width in ((timestamp, 8), (timestamp, 8), (chunk_start, 8), (chunk_end - chunk_start, 8),
                             (10, 4), (connection.id, 2), (chunk_end, 8), (self.bio.tell() - chunk_end, 8)):
            chunk_index.write(value.to_bytes(width, "little"))
        storage_mcap.write_string(chunk_index, self.compression)
        chunk_index.write(records_length.to_bytes(8, "little") + records_length.to_bytes(8, "little"))
        self.chunks.append(chunk_index)


class BagWriter(Writer):
    """rosbags' rosbag2 writer with `FrameChunkMcapWriter` as its MCAP storage: the writer of every plen bag."""

    STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: FrameChunkMcapWriter}


class SegmentedBagWriter:
    """Writes raw CDR messages into a recording split in segments by size or duration.

    Parameters
    ----------
    directory : path
        Created; segments are ``<directory>/<prefix>_NNNN`` bag directories.
    storage : {'mcap', 'sqlite3'}
    max_segment_bytes : int
        Start a new segment once this many payload bytes were written to the open one (0: no limit).
    max_segment_s : float
        Start a new segment after this many seconds of log time (0: no limit).
    """

    def __init__(self, directory: str | os.PathLike, storage: str = "mcap", max_segment_bytes: int = 0,
                 max_segment_s: float = 0.0, prefix: str = "segment"):
        if storage not in STORAGE_PLUGINS:
            raise ValueError(f"storage '{storage}' is not one of {sorted(STORAGE_PLUGINS)}")
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=False)
        self.storage = storage
        self.max_segment_bytes = int(max_segment_bytes)
        self.max_segment_ns = int(max_segment_s * 1e9)
        self.prefix = prefix
        self.store = typestore()
        self._topics: dict[str, str] = {}
        self._writer: BagWriter | None = None
        self._connections: dict[str, Connection] = {}
        self._segment_bytes = 0
        self._segment_start_ns: int | None = None
        self.segments_closed = 0
        self.messages_written = 0

    def add_topic(self, topic: str, msgtype: str) -> None:
        """Declare a topic before writing to it (type names like 'sensor_msgs/msg/Image')."""
        if msgtype not in self.store.types:
            raise ValueError(f"topic {topic}: type {msgtype} is not known to the typestore")
        self._topics[topic] = msgtype
        if self._writer is not None:
            self._connections[topic] = self._writer.add_connection(topic, msgtype, typestore=self.store)

    def _open_segment(self) -> None:
        path = self.directory / f"{self.prefix}_{self.segments_closed:04d}"
        self._writer = BagWriter(path, version=9, storage_plugin=STORAGE_PLUGINS[self.storage])
        self._writer.open()
        self._connections = {t: self._writer.add_connection(t, m, typestore=self.store)
                             for t, m in self._topics.items()}
        self._segment_bytes = 0
        self._segment_start_ns = None

    def _close_segment(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
            self.segments_closed += 1

    def write(self, topic: str, log_time_ns: int, rawdata: bytes | memoryview) -> None:
        """Write one serialized message; rolls over to a new segment when a limit is reached."""
        if topic not in self._topics:
            raise KeyError(f"topic {topic} was not added")
        if self._writer is not None and (
            (self.max_segment_bytes and self._segment_bytes >= self.max_segment_bytes)
            or (self.max_segment_ns and self._segment_start_ns is not None
                and log_time_ns - self._segment_start_ns >= self.max_segment_ns)):
            self._close_segment()
        if self._writer is None:
            self._open_segment()
        if self._segment_start_ns is None:
            self._segment_start_ns = log_time_ns
        self._writer.write(self._connections[topic], int(log_time_ns), rawdata)
        self._segment_bytes += len(rawdata)
        self.messages_written += 1

    def write_message(self, topic: str, log_time_ns: int, message: object) -> None:
        """Serialize a rosbags message object of the topic's type and write it."""
        self.write(topic, log_time_ns, self.store.serialize_cdr(message, self._topics[topic]))

    def close(self) -> None:
        """Close the open segment; the recording is then complete."""
        self._close_segment()

    def __enter__(self) -> "SegmentedBagWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_bag(path: str | os.PathLike, topics: dict[str, str], messages: Iterator[tuple[str, int, object]],
              storage: str = "mcap") -> int:
    """Write one unsegmented bag at ``path`` from (topic, log_time_ns, rosbags message) tuples.

    Returns the number of messages written. The writer is closed even when ``messages`` raises.
    """
    store = typestore()
    count = 0
    writer = BagWriter(Path(path), version=9, storage_plugin=STORAGE_PLUGINS[storage])
    writer.open()
    try:
        connections = {t: writer.add_connection(t, m, typestore=store) for t, m in topics.items()}
        for topic, log_time_ns, message in messages:
            writer.write(connections[topic], int(log_time_ns), store.serialize_cdr(message, topics[topic]))
            count += 1
    finally:
        writer.close()
    return count


def now_ns() -> int:
    """Wall-clock time in integer nanoseconds (log time of live recordings)."""
    return time.time_ns()


def image_bag_message(store: Typestore, pixels, stamp_ns: int, frame_id: str) -> object:
    """A rosbags sensor_msgs/msg/Image of a mono8/mono16 (height, width) array (little-endian)."""
    import numpy as np

    pixels = np.ascontiguousarray(pixels)
    encodings = {np.dtype(np.uint8): "mono8", np.dtype(np.uint16): "mono16"}
    if pixels.ndim != 2 or pixels.dtype not in encodings:
        raise ValueError(f"expected a 2-D uint8 or uint16 array, got {pixels.dtype} {pixels.shape}")
    image_type = store.types["sensor_msgs/msg/Image"]
    header_type = store.types["std_msgs/msg/Header"]
    time_type = store.types["builtin_interfaces/msg/Time"]
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return image_type(
        header=header_type(stamp=time_type(sec=sec, nanosec=nanosec), frame_id=frame_id),
        height=pixels.shape[0], width=pixels.shape[1], encoding=encodings[pixels.dtype], is_bigendian=0,
        step=pixels.shape[1] * pixels.itemsize,
        data=pixels.astype(pixels.dtype.newbyteorder("<"), copy=False).reshape(-1).view(np.uint8))
