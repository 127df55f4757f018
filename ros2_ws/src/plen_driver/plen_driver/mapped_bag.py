"""The messages of uncompressed MCAP bags as views on the mapped file: what replay_node publishes, with no copy.

rosbags reads each chunk of an MCAP file into a buffer and each message out of it again: two
copies of every 4 MB frame (about 3 ms of CPU per frame on the 2-core machine) before the frame
is published. A bag whose chunks are not compressed (what `plen_driver.synth` and the recorder
write) holds every message's bytes as they are published, so `mapped_messages` maps each chunk
of the file (``mmap``, its pages mapped at once) and yields each message as a memoryview on it:
rcl reads the frame straight from the page cache (`plen_locate.common.rcl_serialized`).

Only the MCAP layout is read here (https://mcap.dev/spec: records of opcode, uint64 length and
body; a Chunk's body holds Schema, Channel and Message records). Anything else, a compressed
chunk, sqlite3 storage, a file without a summary (a killed recorder's segment), raises
`NotMapped` before the first message, and the caller reads the bag with rosbags instead.
"""
from __future__ import annotations

import mmap
import os
import struct
from pathlib import Path
from typing import Iterator, Sequence

from plen_locate.bags import BagError, BagMessage, bag_paths, mcap_files, topic_types

MAGIC = b"\x89MCAP0\r\n"
OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x04, 0x05, 0x06
#: Message record body before its data: channel id (uint16), sequence (uint32), log time, publish time (uint64)
_MESSAGE_HEAD = struct.Struct("<HIQQ")


class NotMapped(ValueError):
    """A bag that `mapped_messages` does not read in place (the reason in the message)."""


def _chunks(path: Path) -> list:
    """The chunk indexes of one MCAP file, in log-time order, and its channels (id -> topic); `NotMapped`."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as stream:
            summary = make_reader(stream).get_summary()
    except (McapError, OSError, ValueError, struct.error) as error:
        raise NotMapped(f"{path}: no readable summary ({error})") from None
    if summary is None or not summary.chunk_indexes:
        raise NotMapped(f"{path}: no chunk index")
    compressed = sorted({c.compression for c in summary.chunk_indexes} - {""})
    if compressed:
        raise NotMapped(f"{path}: compressed chunks ({', '.join(compressed)})")
    topics = {channel.id: channel.topic for channel in summary.channels.values()}
    return [(index, topics) for index in sorted(summary.chunk_indexes,
                                               key=lambda c: (c.message_start_time, c.chunk_start_offset))]


def _chunk_messages(mapped: memoryview, base: int, index, topics: dict[int, str], msgtypes: dict[str, str],
                    wanted: Sequence[str] | None) -> list[BagMessage]:
    """The messages of one chunk (``mapped``: the file's bytes from offset ``base``), by log time."""
    start = index.chunk_start_offset - base
    opcode, length = mapped[start], struct.unpack_from("<Q", mapped, start + 1)[0]
    if opcode != OP_CHUNK or length != index.chunk_length - 9:
        raise NotMapped(f"no chunk record at offset {index.chunk_start_offset}")
    offset = start + 9 + 8 + 8 + 8 + 4  # start, end times, uncompressed size, crc
    compression_length = struct.unpack_from("<I", mapped, offset)[0]
    offset += 4 + compression_length
    records_length = struct.unpack_from("<Q", mapped, offset)[0]
    offset += 8
    end = offset + records_length
    messages = []
    while offset < end:
        opcode, length = mapped[offset], struct.unpack_from("<Q", mapped, offset + 1)[0]
        body = offset + 9
        if opcode == OP_MESSAGE:
            channel, _, log_time, _ = _MESSAGE_HEAD.unpack_from(mapped, body)
            topic = topics.get(channel)
            if topic is not None and (wanted is None or topic in wanted):
                messages.append(BagMessage(topic, msgtypes[topic], int(log_time),
                                           mapped[body + _MESSAGE_HEAD.size:body + length]))
        offset = body + length
    messages.sort(key=lambda message: message.log_time_ns)
    return messages


def mapped_messages(path: str | os.PathLike, topics: Sequence[str] | None = None) -> Iterator[BagMessage]:
    """The messages of a bag (or every segment of a split recording) with ``rawdata`` a view on the mapped file.

    In log-time order per segment, as `plen_locate.bags.read_messages`. Each chunk is mapped on
    its own (its pages populated at once) and unmapped once no view on it is left, so the
    process maps a few chunks at a time, whatever the size of the recording. Raises `NotMapped`
    here, before any message is read, for a bag it does not read in place, or one without ``topics``.
    """
    plan = []
    for bag in bag_paths(path):
        files = mcap_files(Path(bag))
        if not files:
            raise NotMapped(f"{bag}: not MCAP storage")
        try:
            msgtypes = topic_types(bag)
        except BagError as error:
            raise NotMapped(str(error)) from None
        if topics is not None and not set(topics) & set(msgtypes):
            raise NotMapped(f"{bag}: none of the topics {', '.join(topics)}")
        plan += [(file, _chunks(file), msgtypes) for file in files]
    return _read(plan, topics)


def _read(plan: list, topics: Sequence[str] | None) -> Iterator[BagMessage]:
    for file, chunks, msgtypes in plan:
        with open(file, "rb") as stream:
            for index, channels in chunks:
                base = index.chunk_start_offset // mmap.ALLOCATIONGRANULARITY * mmap.ALLOCATIONGRANULARITY
                size = index.chunk_start_offset + index.chunk_length - base
                mapped = mmap.mmap(stream.fileno(), size, flags=mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0),
                                   prot=mmap.PROT_READ, offset=base)
                try:  # the messages' views keep the mapping until the last of them is gone
                    messages = _chunk_messages(memoryview(mapped), base, index, channels, msgtypes, topics)
                except (NotMapped, struct.error, IndexError, KeyError) as error:
                    raise BagError(f"{file}: cannot read the chunk at offset {index.chunk_start_offset}: "
                                   f"{error}") from None
                yield from messages
