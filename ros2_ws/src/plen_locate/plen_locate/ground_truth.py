"""The ground-truth file of a synthetic recording, ground_truth.csv: its columns and its reader.

One row per particle and frame: frame index, stamp (integer ns), particle id, object-space
centre and diameter (mm, camera optical frame), velocity (mm per frame), and per lens type t
the image-space point (x_px, y_px, virtual depth) and the number of micro-images that see it.
The synthetic camera (plen_driver.synth.recording) writes it; the trackers' reports and the
demo score against it.
"""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from plen_locate.camera import N_LENS_TYPES

__all__ = ["GROUND_TRUTH_COLUMNS", "read_ground_truth_csv"]

GROUND_TRUTH_COLUMNS = (
    ["frame", "stamp_ns", "particle_id", "x_mm", "y_mm", "z_mm", "diameter_mm",
     "u_mm_per_frame", "v_mm_per_frame", "w_mm_per_frame"]
    + [f"{name}_t{t}" for t in range(N_LENS_TYPES) for name in ("x_px", "y_px", "virtual_depth", "n_views")]
)


def read_ground_truth_csv(path) -> dict[str, np.ndarray]:
    """Columns of a ground_truth.csv as arrays (empty cells -> NaN); raises ValueError naming the file."""
    path = Path(path)
    with open(path, newline="") as stream:
        reader = csv.reader(stream)
        try:
            header = next(reader)
        except StopIteration:
            raise ValueError(f"{path}: empty ground-truth file") from None
        if header != GROUND_TRUTH_COLUMNS:
            raise ValueError(f"{path}: not a plen ground-truth CSV (header {header[:4]}...)")
        rows = list(reader)
    integer = {"frame", "stamp_ns", "particle_id"} | {f"n_views_t{t}" for t in range(N_LENS_TYPES)}
    columns = {}
    for index, name in enumerate(header):
        values = [r[index] for r in rows]
        if name in integer:
            columns[name] = np.array([int(v) for v in values], dtype=np.int64)
        else:
            columns[name] = np.array([float(v) if v else np.nan for v in values], dtype=np.float64)
    return columns
