"""Frame ranges: the unit of work that ``locate --jobs`` and ``locate --scheduler`` hand out.

A `FrameRange` names frames of the input without holding them: image files by path, or the
messages ``skip .. skip + count - 1`` on one topic of one bag segment. Whoever runs a range (this
process, a job process, a dask worker on another host) reads its frames itself, where they lie,
and returns a small `RangeResult`; only ranges and results travel, never raw frames. The
results of `plan_file_ranges` / `plan_bag_ranges`, joined in range order, are the frames of
reading the whole input in one pass, in the same order with the same indices, stamps and names.

No rclpy and no dask here: the job pool and the dask glue (`plen_locate.cluster`) both run
`locate_range`.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from plen_locate.bags import BagError, bag_paths, count_messages, segment_messages, typestore
from plen_locate.sources import SourceFrame, image_file_frames, image_message_frame

#: most frames one range of image files holds by default: what a lost worker costs to redo, the progress step
FRAMES_PER_RANGE = 32


@dataclass(frozen=True)
class FrameRange:
    """Frames ``first .. first + count - 1`` of the input, named so that any host can read them.

    Attributes
    ----------
    first : int
        Index of the range's first frame in the whole input (frames count from 0 in input order).
    count : int or None
        Frames in the range; None: everything the method's own reader yields (one range only).
    files : tuple of str
        Image files, one per frame (image-file input).
    fps : float
        Frame rate of image files (Hz): their stamps are ``index / fps``.
    bag : str
        One bag, or one segment of a split recording (bag input).
    recording : str
        The bag or recording as given: frames are named ``<recording>:<topic>#<index>``.
    topic : str
        Image topic in the bag.
    skip : int
        Messages on ``topic`` in ``bag`` before the range's first one.
    alone : bool
        ``bag`` is the whole input (a salvage that finds nothing in it raises, as for one bag).
    ends_segment : bool
        The range reads ``bag`` to its end (and passes on what a salvaged segment reports).
    """

    first: int
    count: int | None
    files: tuple[str, ...] = ()
    fps: float = 10.0
    bag: str = ""
    recording: str = ""
    topic: str = ""
    skip: int = 0
    alone: bool = True
    ends_segment: bool = True

    def describe(self) -> str:
        """'frames A-B of WHERE' for messages."""
        where = self.bag or (f"{self.files[0]} .." if self.files else "the method's reader")
        last = "end" if self.count is None else self.first + self.count - 1
        return f"frames {self.first}-{last} of {where}"


@dataclass
class FrameOutcome:
    """One frame's result: its particle table, or why it was skipped (``error``)."""

    index: int
    stamp_ns: int
    table: np.ndarray | None
    warning: str = ""
    error: str = ""


@dataclass
class RangeResult:
    """What running a `FrameRange` gave: one outcome per frame read, in order.

    ``error`` says why reading stopped before the range's end (its remaining frames were not
    located); ``notes`` are lines for the user (a salvaged segment's summary); ``where`` names the
    process or worker that ran it.
    """

    frame_range: FrameRange
    frames: list[FrameOutcome] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    error: str = ""
    where: str = ""

    @property
    def frames_missing(self) -> int:
        """Frames of the range without an outcome (0 when its count is unknown)."""
        return 0 if self.frame_range.count is None else self.frame_range.count - len(self.frames)


def _split(count: int, parts: int) -> list[tuple[int, int]]:
    """(offset, size) of ``parts`` near-equal consecutive pieces of ``count`` items."""
    parts = max(1, min(parts, count))
    bounds = [round(k * count / parts) for k in range(parts + 1)]
    return [(a, b - a) for a, b in zip(bounds, bounds[1:])]


def plan_file_ranges(paths: Sequence[str | Path], fps: float, min_ranges: int = 1,
                     frames_per_range: int = FRAMES_PER_RANGE) -> list[FrameRange]:
    """Ranges of an image-file sequence: at least ``min_ranges`` where frames allow, ``frames_per_range`` at most."""
    paths = [str(p) for p in paths]
    parts = max(min_ranges, math.ceil(len(paths) / frames_per_range))
    return [FrameRange(first, size, files=tuple(paths[first:first + size]), fps=fps)
            for first, size in _split(len(paths), parts)]


def plan_bag_ranges(path: str | Path, topic: str, min_ranges: int = 1,
                    frames_per_range: int | None = None) -> list[FrameRange]:
    """Ranges of the frames on ``topic`` of a bag or split recording, segment by segment.

    Each segment is counted from its index (no frame is read) and is one range, cut into
    near-equal ranges only to make at least ``min_ranges`` in all (where frames allow) or ranges of
    at most ``frames_per_range`` (None: no limit). A range inside a segment reads past the
    segment's earlier messages without decoding them (rosbags seeks by time, not by index): a
    segment cut in k ranges is read (k + 1) / 2 times over, so segments are cut only when needed.
    Raises `BagError` for an unreadable recording or one without messages on ``topic``.
    """
    segments = bag_paths(path)
    counts = [count_messages(segment, topic) for segment in segments]
    total = sum(counts)
    if total == 0:
        raise BagError(f"{path}: no messages on topic {topic}")
    ranges, first = [], 0
    for segment, count in zip(segments, counts):
        parts = max(math.ceil(count / (frames_per_range or count or 1)), math.ceil(min_ranges * count / total))
        ranges += [FrameRange(first + skip, size, bag=str(segment), recording=str(path), topic=topic, skip=skip,
                              alone=len(segments) == 1, ends_segment=skip + size == count)
                   for skip, size in _split(count, parts)]
        first += count
    return ranges


def frames_of_range(frame_range: FrameRange, report) -> Iterator[SourceFrame]:
    """The `SourceFrame` items of a file or bag range, read here; ``report`` gets the notes of a salvaged segment."""
    r = frame_range
    if r.files:
        yield from image_file_frames([Path(p) for p in r.files], r.fps, first_index=r.first)
        return
    # a salvaged segment is summarised once its reading ends: by the range that reads it to its end
    messages = segment_messages(r.bag, [r.topic], report if r.ends_segment else (lambda line: None), alone=r.alone)
    store = typestore()
    for offset, message in enumerate(itertools.islice(messages, r.skip, r.skip + r.count)):
        index = r.first + offset
        yield image_message_frame(store, message, index, f"{r.recording}:{r.topic}#{index}")
    if r.ends_segment:
        for _ in messages:  # nothing is left (the count said so): this ends the reading and its report
            pass


def level_warning(locator) -> str:
    """The locator's warning about the last frame's level ("key: message"), empty for none."""
    level = getattr(locator, "last_level", None)
    return f"{level.warning}: {level.message}" if level is not None and level.warning else ""


def locate_range(frame_range: FrameRange, locator, frames: Iterator[SourceFrame] | None = None,
                 where: str = "") -> RangeResult:
    """Read and locate the frames of ``frame_range`` (or the given ``frames``) with ``locator``.

    A frame that cannot be read or located becomes an outcome with ``error``; a bag that cannot be
    read on ends the range with `RangeResult.error` (naming ``where``, the host or worker, and the
    path), the frames before it kept.
    """
    result = RangeResult(frame_range, where=where)
    frames = frames if frames is not None else frames_of_range(frame_range, result.notes.append)
    on = f" (on {where})" if where else ""
    try:
        for frame in frames:
            if frame.pixels is None:
                result.frames.append(FrameOutcome(frame.index, frame.stamp_ns, None, error=f"{frame.error}{on}"))
                continue
            try:
                table = locator.locate(frame.pixels)
                result.frames.append(FrameOutcome(frame.index, frame.stamp_ns, table, level_warning(locator)))
            except ValueError as error:
                result.frames.append(FrameOutcome(frame.index, frame.stamp_ns, None, error=f"{frame.name}: {error}"))
    except (BagError, OSError, ValueError) as error:
        result.error = f"{where} cannot read on: {error}" if where else str(error)
    return result
