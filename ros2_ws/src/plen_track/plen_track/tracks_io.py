"""CSV files of the tracker: the `locate` particle table in, the `track` table out.

Column sets are those of docs/interfaces.md ("Files users exchange"):

- particles (from ``locate``): ``frame,stamp_ns,x_mm,y_mm,z_mm,...``; only ``frame, x_mm,
  y_mm, z_mm`` are required here (``stamp_ns`` is used when present), other columns ignored.
- tracks: `TRACK_COLUMNS`; x..z smoothed, the raw columns empty where linkage bridged a gap.
"""
from __future__ import annotations

import csv
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from plen_track.tables import SmoothedTracks

TRACK_COLUMNS = ("track_id", "frame", "x_mm", "y_mm", "z_mm", "x_raw_mm", "y_raw_mm", "z_raw_mm",
                 "u_mm_per_frame", "v_mm_per_frame", "w_mm_per_frame",
                 "ax_mm_per_frame2", "ay_mm_per_frame2", "az_mm_per_frame2")
PARTICLE_REQUIRED_COLUMNS = ("frame", "x_mm", "y_mm", "z_mm")


class TrackFileError(ValueError):
    """A particle or track file that cannot be read; the message starts with the path."""


@dataclass(frozen=True)
class ParticleTable:
    """Particles read from a `locate` CSV, NaN rows removed.

    Attributes
    ----------
    frame : (P,) int64
    stamp_ns : (P,) int64
        0 where the file has no ``stamp_ns`` column or the cell is empty.
    xyz_mm : (P, 3) float64
        Finite positions [x, y, z] in mm.
    source_line : (P,) int64
        Line number in the file (header = line 1) of each row.
    n_nan_rows : int
        Rows skipped because a position was empty or not finite.
    """

    frame: np.ndarray
    stamp_ns: np.ndarray
    xyz_mm: np.ndarray
    source_line: np.ndarray
    n_nan_rows: int


def _float(cell: str) -> float:
    return float(cell) if cell.strip() else np.nan


@contextmanager
def _csv_rows(path: Path) -> Iterator[tuple[list[str] | None, Iterator[tuple[int, list[str]]]]]:
    """The header (None for an empty file) and the (line number, cells) of the rows after it, read as they go."""
    try:
        handle = path.open(newline="")
    except OSError as error:
        raise TrackFileError(f"{path}: cannot open ({error.strerror})") from None
    with handle:
        reader = csv.reader(handle)
        yield next(reader, None), enumerate(reader, start=2)


def read_particles_csv(path: str | Path) -> ParticleTable:
    """Read the particle table the tracker needs from a `locate` CSV.

    Raises
    ------
    TrackFileError
        Missing file, empty file, missing required columns, or a cell that is not a number
        (the message names the path, the line and the column). Rows with an empty or
        non-finite x_mm/y_mm/z_mm are not an error: they are skipped and counted in
        ``n_nan_rows``.
    """
    path = Path(path)
    with _csv_rows(path) as (header, rows):
        if header is None:
            raise TrackFileError(f"{path}: empty file, expected a header with columns "
                                 f"{', '.join(PARTICLE_REQUIRED_COLUMNS)}")
        header = [h.strip() for h in header]
        missing = [c for c in PARTICLE_REQUIRED_COLUMNS if c not in header]
        if missing:
            raise TrackFileError(f"{path}: missing column(s) {', '.join(missing)}; found {', '.join(header)}")
        col = {name: header.index(name) for name in header}
        i_frame, i_x, i_y, i_z = (col[c] for c in PARTICLE_REQUIRED_COLUMNS)
        i_stamp = col.get("stamp_ns")
        frames, stamps, xyz, lines = [], [], [], []
        width = len(header)
        for line_no, row in rows:
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) < width:
                raise TrackFileError(f"{path}: line {line_no} has {len(row)} cells, the header has {width}")
            try:
                frames.append(int(row[i_frame]))
            except ValueError:
                raise TrackFileError(f"{path}: line {line_no}: frame {row[i_frame]!r} is not an integer") from None
            try:
                xyz.append((_float(row[i_x]), _float(row[i_y]), _float(row[i_z])))
            except ValueError:
                raise TrackFileError(f"{path}: line {line_no}: x_mm/y_mm/z_mm "
                                     f"{row[i_x]!r}, {row[i_y]!r}, {row[i_z]!r} is not a number") from None
            if i_stamp is not None and row[i_stamp].strip():
                try:
                    stamps.append(int(row[i_stamp]))
                except ValueError:
                    raise TrackFileError(
                        f"{path}: line {line_no}: stamp_ns {row[i_stamp]!r} is not an integer") from None
            else:
                stamps.append(0)
            lines.append(line_no)
    frame = np.asarray(frames, dtype=np.int64)
    xyz_arr = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    if (frame < 0).any():
        raise TrackFileError(f"{path}: line {lines[int(np.argmax(frame < 0))]}: negative frame index")
    finite = np.isfinite(xyz_arr).all(axis=1)
    return ParticleTable(frame=frame[finite], stamp_ns=np.asarray(stamps, dtype=np.int64)[finite],
                         xyz_mm=xyz_arr[finite], source_line=np.asarray(lines, dtype=np.int64)[finite],
                         n_nan_rows=int((~finite).sum()))


def _cells(values: np.ndarray, fmt: str) -> list[str]:
    return ["" if not np.isfinite(v) else fmt % v for v in values.tolist()]


def write_tracks_csv(tracks: SmoothedTracks, path: str | Path) -> None:
    """Write tracks as the `track` CSV (`TRACK_COLUMNS`); NaN cells are written empty."""
    path = Path(path)
    columns = [tracks.track_id.astype(np.int64).astype(str).tolist(),
               tracks.frame.astype(np.int64).astype(str).tolist()]
    for block, fmt in ((tracks.xyz_mm, "%.6f"), (tracks.xyz_raw_mm, "%.6f"),
                       (tracks.velocity_mm_per_frame, "%.7g"), (tracks.acceleration_mm_per_frame2, "%.7g")):
        for axis in range(3):
            columns.append(_cells(np.asarray(block[:, axis], dtype=np.float64), fmt))
    with path.open("w", newline="") as handle:
        handle.write(",".join(TRACK_COLUMNS) + "\n")
        handle.writelines(",".join(cells) + "\n" for cells in zip(*columns))


def read_tracks_csv(path: str | Path) -> SmoothedTracks:
    """Read a `track` CSV back (empty raw cells become NaN; ``detection`` is -1 throughout).

    Raises `TrackFileError` for a missing file, a header other than `TRACK_COLUMNS`, or a
    cell that is not a number.
    """
    path = Path(path)
    with _csv_rows(path) as (header, rows):
        if header is None or tuple(h.strip() for h in header) != TRACK_COLUMNS:
            raise TrackFileError(f"{path}: header must be {','.join(TRACK_COLUMNS)}")
        ids, frames, values = [], [], []
        for line_no, row in rows:
            if not row:
                continue
            if len(row) != len(TRACK_COLUMNS):
                raise TrackFileError(f"{path}: line {line_no} has {len(row)} cells, expected {len(TRACK_COLUMNS)}")
            try:
                ids.append(int(row[0]))
                frames.append(int(row[1]))
                values.append([_float(c) for c in row[2:]])
            except ValueError:
                raise TrackFileError(f"{path}: line {line_no}: a cell is not a number") from None
    v = np.asarray(values, dtype=np.float64).reshape(-1, 12)
    return SmoothedTracks(track_id=np.asarray(ids, dtype=np.int64), frame=np.asarray(frames, dtype=np.int64),
                          xyz_mm=v[:, 0:3], xyz_raw_mm=v[:, 3:6], velocity_mm_per_frame=v[:, 6:9],
                          acceleration_mm_per_frame2=v[:, 9:12], detection=np.full(len(ids), -1, dtype=np.int64))
