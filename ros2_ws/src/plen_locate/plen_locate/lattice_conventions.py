"""Our micro-lens lattice in the row-aligned hexagonal convention of other tools.

Our lattice (`plen_locate.camera.MicroLensArray`) is affine: lens (i, j) sits at
``origin + i a1 + j a2`` with a1, a2 free 2-vectors, and "the pitch" is the length of a
nearest-neighbour vector, ``|a1|`` and ``|a2|``.

The hexagonal grid mesh of libpleno/COMPOTE (Labussiere et al.; ``geometry: 1``,
"HexagonalRowsAligned") has two pitches with another meaning: node (k, l) sits at
``R(theta) [p0 (k + 1/2 [l even]), p1 l sin 60 deg] + t``, so ``p0`` is the distance
between neighbours *along a row* and ``p1`` the *distance between rows divided by sin 60 deg*.
On a lattice that is not exactly regular the two definitions differ: the second
nearest-neighbour vector has length ``sqrt(p0^2 / 4 + 3 p1^2 / 4)``, not ``p1``. Compare
pitches of two tools only after converting one lattice into the other's convention.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plen_locate.camera import MicroLensArray

SIN60 = float(np.sin(np.pi / 3.0))


@dataclass(frozen=True)
class RowAlignedHex:
    """A hexagonal lattice with rows of lenses, as libpleno's rows-aligned grid mesh states it.

    Attributes
    ----------
    row_pitch_px : float
        Distance between neighbouring lenses along a row (libpleno ``pitch[0]``).
    row_spacing_px : float
        Distance between neighbouring rows (px).
    rotation_rad : float
        Angle of the row direction against the image x axis (y down, so positive turns
        clockwise on screen).
    shear_px : float
        Along-row offset of the next row from half a row pitch (0 on libpleno's model, which
        has no such term).
    """

    row_pitch_px: float
    row_spacing_px: float
    rotation_rad: float
    shear_px: float

    @property
    def across_pitch_px(self) -> float:
        """Row spacing divided by sin 60 degrees (libpleno ``pitch[1]``)."""
        return self.row_spacing_px / SIN60


def _cross(u: np.ndarray, v: np.ndarray) -> float:
    return float(u[0] * v[1] - u[1] * v[0])


def row_aligned(microlens: MicroLensArray) -> RowAlignedHex:
    """Express a lattice in the row-aligned convention, rows along the vector closest to +x.

    Parameters
    ----------
    microlens : MicroLensArray
        Lattice in pixels, [x, y], y down.
    """
    a1, a2 = np.asarray(microlens.a1_px, float), np.asarray(microlens.a2_px, float)
    candidates = [a1, a2, a2 - a1]
    candidates += [-c for c in candidates]
    row = max(candidates, key=lambda v: v[0] / np.linalg.norm(v))
    others = [c for c in candidates if abs(_cross(row, c)) > 1e-9 * float(np.dot(row, row))]
    # the next row's nearest lens at +60 degrees from the row vector (y down: cross > 0)
    step = max((c for c in others if _cross(row, c) > 0), key=lambda v: float(np.dot(v, row)))
    row_pitch = float(np.linalg.norm(row))
    direction = row / row_pitch
    spacing = float(_cross(direction, step))
    shear = float(np.dot(step, direction) - 0.5 * row_pitch)
    return RowAlignedHex(row_pitch, spacing, float(np.arctan2(row[1], row[0])), shear)


def fit_row_aligned_mesh(column: np.ndarray, row: np.ndarray, centres_px: np.ndarray) -> np.ndarray:
    """Least squares of libpleno's rows-aligned mesh model itself on indexed centres.

    Node (k, l) at ``R(theta) [p0 (k + 1/2 [l even]), p1 l sin 60] + (tx, ty)`` (libpleno
    ``GridMesh::node`` and ``nodeInWorld``); what COMPOTE's ``calibration_MIA`` minimises.

    Parameters
    ----------
    column, row : (N,) integer arrays
        libpleno indices k (along a row) and l (row number).
    centres_px : (N, 2) float64
        Measured centres [x, y].

    Returns
    -------
    (5,) float64
        p0 (px), p1 (px), theta (rad), tx (px), ty (px).
    """
    from scipy.optimize import least_squares

    x0 = np.asarray(column, float) + 0.5 * (np.asarray(row) % 2 == 0)
    y0 = np.asarray(row, float) * SIN60
    centres = np.asarray(centres_px, float)

    def error(p):
        p0, p1, theta, tx, ty = p
        c, s = np.cos(theta), np.sin(theta)
        x, y = p0 * x0, p1 * y0
        return np.concatenate([c * x - s * y + tx - centres[:, 0], s * x + c * y + ty - centres[:, 1]])

    # start: the row pitch from the extent of the centres along x over that of the columns
    start_pitch = float(np.ptp(centres[:, 0]) / np.ptp(x0)) if np.ptp(x0) > 0 else 1.0
    return least_squares(error, [start_pitch, start_pitch, 0.0, 0.0, 0.0], x_scale=[1, 1, 1e-3, 1, 1],
                         xtol=1e-14).x
