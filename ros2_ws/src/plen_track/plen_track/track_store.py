"""The tracker's track storage: one row per open track, a ring buffer of its measured points."""
from __future__ import annotations

import numpy as np

from plen_track.kernels import compact_kernel, kinematics_kernel, polynomial_fit_kernel
from plen_track.polyfit import evaluate, fit_polynomials


class TrackStore:
    """Open tracks as parallel arrays (rows ``0 .. n - 1``), grown by doubling, compacted per frame.

    Parameters
    ----------
    history : int
        Measured points kept per track (the newest ``history``; older ones are overwritten).
    """

    #: every per-track array, so that growing and compacting treat them all alike
    FIELDS = ("ids", "hist_xyz", "hist_frame", "n_measured", "last_frame", "last_particle", "first_stamp")

    def __init__(self, history: int, capacity: int = 64):
        self.history = int(history)
        self.n = 0
        self.next_id = 0
        self.ids = np.zeros(capacity, np.int64)
        self.hist_xyz = np.zeros((capacity, self.history, 3))     # mm
        self.hist_frame = np.zeros((capacity, self.history), np.int64)
        self.n_measured = np.zeros(capacity, np.int64)
        self.last_frame = np.zeros(capacity, np.int64)
        self.last_particle = np.zeros(capacity, np.int64)         # index in the last measured frame
        self.first_stamp = np.zeros(capacity, np.int64)           # ns

    def reserve(self, extra: int) -> None:
        """Make room for ``extra`` more rows (for kernels that add tracks in place)."""
        self._grow(extra)

    def _grow(self, extra: int) -> None:
        need = self.n + extra
        cap = len(self.ids)
        if need <= cap:
            return
        new_cap = max(need, 2 * cap)
        for name in self.FIELDS:
            old = getattr(self, name)
            new = np.zeros((new_cap,) + old.shape[1:], dtype=old.dtype)
            new[:cap] = old
            setattr(self, name, new)

    def add(self, count: int, first_stamp_ns: int) -> np.ndarray:
        """Open ``count`` new tracks without points; returns their rows."""
        self._grow(count)
        rows = np.arange(self.n, self.n + count)
        self.ids[rows] = self.next_id + np.arange(count)
        self.next_id += count
        self.n_measured[rows] = 0
        self.first_stamp[rows] = first_stamp_ns
        self.n += count
        return rows

    def append(self, rows: np.ndarray, xyz_mm: np.ndarray, frame: int, particles: np.ndarray) -> None:
        """Add one measured point (xyz_mm (K, 3), particle index of ``frame``) to each track row (rows
        distinct). The live tracker's compiled steps do this inside (`plen_track.step_kernels`)."""
        slot = self.n_measured[rows] % self.history
        self.hist_xyz[rows, slot] = xyz_mm
        self.hist_frame[rows, slot] = frame
        self.n_measured[rows] += 1
        self.last_frame[rows] = frame
        self.last_particle[rows] = particles

    def last_xyz(self, rows: np.ndarray) -> np.ndarray:
        """Latest measured position (K, 3) of each row, mm."""
        return self.hist_xyz[rows, (self.n_measured[rows] - 1) % self.history]

    def fit(self, rows: np.ndarray, frame: int, order: int, max_points: int | None = None, *,
            compiled: bool = True) -> np.ndarray:
        """Least-squares polynomials (K, order + 1, 3) in t = frame index - ``frame`` over the newest
        ``max_points`` (default all kept) measured points of each row (NaN: fewer than order + 1).

        ``compiled=False``: the masked batch of `plen_track.polyfit.fit_polynomials`, the reference the
        tests compare `plen_track.kernels.polynomial_fit_kernel` (degree <= 2) with."""
        if compiled and order <= 2:
            out = np.empty((len(rows), order + 1, 3))
            polynomial_fit_kernel(self.hist_xyz, self.hist_frame, self.n_measured, np.asarray(rows, np.int64),
                                  int(frame), int(order), self.history if max_points is None else int(max_points),
                                  out)
            return out
        n_valid = np.minimum(self.n_measured[rows], self.history)
        age = (self.n_measured[rows, None] - 1 - np.arange(self.history)[None, :]) % self.history
        valid = age < n_valid[:, None]
        if max_points is not None:
            valid &= age < max_points
        t = (self.hist_frame[rows] - frame).astype(np.float64)
        return fit_polynomials(t, self.hist_xyz[rows], valid, order)

    def kinematics(self, frame: int, t_eval: np.ndarray, *,
                   compiled: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position (mm), velocity (mm/frame) and acceleration (mm/frame^2), each (n, 3), of every
        track at t = ``t_eval`` (n,) frames after ``frame``: the least-squares line through a
        two-point track, the quadratic through all kept points of a longer one (zeros below two).

        ``compiled=False``: `fit` per degree and `plen_track.polyfit.evaluate`, the reference the
        tests compare `plen_track.kernels.kinematics_kernel` with."""
        n = self.n
        position, velocity, acceleration = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
        t_eval = np.asarray(t_eval, np.float64)
        if compiled:
            kinematics_kernel(self.hist_xyz, self.hist_frame, self.n_measured, n, int(frame), t_eval, position,
                              velocity, acceleration)
            return position, velocity, acceleration
        for order, rows in ((1, np.flatnonzero(self.n_measured[:n] == 2)),
                            (2, np.flatnonzero(self.n_measured[:n] >= 3))):
            if rows.size == 0:
                continue
            coeffs = self.fit(rows, frame, order, compiled=False)
            position[rows], velocity[rows] = evaluate(coeffs, t_eval[rows])
            if order == 2:
                acceleration[rows] = 2.0 * coeffs[:, 2]
        return position, velocity, acceleration

    def compact(self, keep: np.ndarray, *, compiled: bool = True) -> np.ndarray:
        """Keep the rows where ``keep`` (n,) is true, in order; returns old row -> new row (-1 dropped),
        with one extra entry -1 at the end so that ``remap[-1] == -1``. ``compiled=False``: the numpy
        copies below, the reference of `compact_kernel`."""
        remap = np.full(self.n + 1, -1, dtype=np.int64)
        if compiled:
            self.n = compact_kernel(np.asarray(keep, np.bool_), self.ids, self.hist_xyz, self.hist_frame,
                                    self.n_measured, self.last_frame, self.last_particle, self.first_stamp, remap)
            return remap
        n_keep = int(keep.sum())
        remap[: self.n][keep] = np.arange(n_keep)
        for name in self.FIELDS:
            array = getattr(self, name)
            array[:n_keep] = array[: self.n][keep]
        self.n = n_keep
        return remap
