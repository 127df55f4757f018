"""The particle table every locator returns: one row per located particle of one frame.

Columns (numpy structured dtype `PARTICLE_TABLE_DTYPE`), the same as the `locate` CSV after its
``frame`` and ``stamp_ns`` columns:

x_mm, y_mm, z_mm : float64
    Object-space position in the camera optical frame (mm; z forward from the main lens, x right,
    y down); NaN without a metric calibration.
x_px, y_px : float64
    Image-space (virtual) point on the sensor grid, px.
virtual_depth : float64
    v of the winning lens type (for a merged estimate: the weighted mean of the types' v).
lens_type : uint8
    Lens type 0, 1, 2 whose estimate was kept, or `MERGED_LENS_TYPE` (255) for an estimate
    merged from several types.
n_views : uint16
    Particle images (micro-images) the estimate used.
residual_px : float64
    RMS image-space triangulation residual of those views, px.
intensity : float64
    Mean band-passed mass of those views (fraction of the white level x px).
"""
from __future__ import annotations

import numpy as np

PARTICLE_COLUMNS = ("x_mm", "y_mm", "z_mm", "x_px", "y_px", "virtual_depth", "lens_type", "n_views",
                    "residual_px", "intensity")

PARTICLE_TABLE_DTYPE = np.dtype([
    ("x_mm", np.float64), ("y_mm", np.float64), ("z_mm", np.float64),
    ("x_px", np.float64), ("y_px", np.float64), ("virtual_depth", np.float64),
    ("lens_type", np.uint8), ("n_views", np.uint16),
    ("residual_px", np.float64), ("intensity", np.float64),
])

#: lens_type of an estimate merged from several lens types
MERGED_LENS_TYPE = 255


def empty_particle_table(n: int = 0) -> np.ndarray:
    """A particle table of ``n`` rows, metric columns NaN, the rest 0."""
    table = np.zeros(n, dtype=PARTICLE_TABLE_DTYPE)
    for name in ("x_mm", "y_mm", "z_mm"):
        table[name] = np.nan
    return table
