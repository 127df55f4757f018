"""Precomputed micro-lens tables for the ETC locator: index lookup and same-type neighbours."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: number of same-type neighbours of a lens in the hexagonal three-type array
N_DIRECTIONS = 6


@dataclass(frozen=True)
class LensRuns:
    """Items (particle images, predictions) grouped by lens: a counting sort.

    Attributes
    ----------
    order : (K,) int64
        Item indices sorted by lens (stable: items of one lens keep their order).
    start, count : (L,) int64
        Lens l's items are ``order[start[l]:start[l] + count[l]]``.
    """

    order: np.ndarray
    start: np.ndarray
    count: np.ndarray

    @classmethod
    def of(cls, lens: np.ndarray, n_lenses: int) -> "LensRuns":
        """The runs of ``lens`` ((K,) lens index of each item, all in [0, n_lenses))."""
        lens = np.asarray(lens, dtype=np.int64)
        count = np.bincount(lens, minlength=n_lenses)
        return cls(np.argsort(lens, kind="stable"), np.cumsum(count) - count, count)


class LensGraph:
    """The lenses of one sensor with their six same-type neighbours, ordered by angle.

    Direction k (0..5) points at angle ``theta_0 + k * 60`` degrees in image coordinates, so
    direction ``(k + 3) % 6`` is its opposite and ``n_{k+1} - n_k = n_{k+2}`` (the lens
    triangles used by the ETC criterion are (L, L+n_k, L+n_{k+1})).

    Parameters
    ----------
    microlens : plen_locate.camera.MicroLensArray
    width_px, height_px : int
        Sensor size; lenses whose centre lies outside it are not in the table.
    """

    def __init__(self, microlens, width_px: int, height_px: int):
        self.microlens = microlens
        table = microlens.lenses(width_px, height_px)
        self.centres_px = np.asarray(table.centres_px, dtype=np.float64)
        self.ij = np.asarray(table.ij, dtype=np.int64)
        self.types = np.asarray(table.types, dtype=np.int64)
        self.centres_x = np.ascontiguousarray(self.centres_px[:, 0])
        self.centres_y = np.ascontiguousarray(self.centres_px[:, 1])
        n = self.centres_px.shape[0]
        self._ij_min = self.ij.min(axis=0)
        span = self.ij.max(axis=0) - self._ij_min + 1
        self._lookup = np.full((int(span[0]), int(span[1])), -1, dtype=np.int64)
        self._lookup[self.ij[:, 0] - self._ij_min[0], self.ij[:, 1] - self._ij_min[1]] = np.arange(n)
        steps = np.asarray(microlens.same_type_neighbour_offsets(), dtype=np.int64).reshape(-1, 2)
        if steps.shape[0] != N_DIRECTIONS:
            raise ValueError(f"expected {N_DIRECTIONS} same-type neighbour offsets, got {steps.shape[0]}")
        a1 = np.asarray(microlens.a1_px, dtype=np.float64)
        a2 = np.asarray(microlens.a2_px, dtype=np.float64)
        vectors = steps[:, :1] * a1 + steps[:, 1:] * a2
        order = np.argsort(np.arctan2(vectors[:, 1], vectors[:, 0]))
        self.direction_steps = steps[order]
        self.direction_vectors_px = vectors[order]
        self.neighbours = np.stack([self.index_of(self.ij + step) for step in self.direction_steps], axis=1)

    @property
    def lattice_lookup(self) -> tuple[np.ndarray, np.ndarray]:
        """(table, ij_min): ``table[i - i_min, j - j_min]`` is the index of lens (i, j), -1 off-sensor."""
        return self._lookup, self._ij_min

    @property
    def n_lenses(self) -> int:
        return int(self.centres_px.shape[0])

    def index_of(self, ij: np.ndarray) -> np.ndarray:
        """Table index of lattice indices ``ij`` ((M, 2) int); -1 for lenses not on the sensor."""
        ij = np.asarray(ij, dtype=np.int64).reshape(-1, 2)
        rel = ij - self._ij_min
        inside = ((rel[:, 0] >= 0) & (rel[:, 1] >= 0)
                  & (rel[:, 0] < self._lookup.shape[0]) & (rel[:, 1] < self._lookup.shape[1]))
        out = np.full(ij.shape[0], -1, dtype=np.int64)
        out[inside] = self._lookup[rel[inside, 0], rel[inside, 1]]
        return out

    def assign(self, xy_px: np.ndarray) -> np.ndarray:
        """Table index of the lens whose centre is nearest to each point ((M, 2) [x, y]); -1 off-table."""
        if len(xy_px) == 0:
            return np.zeros(0, dtype=np.int64)
        ij, _ = self.microlens.nearest_lens(np.asarray(xy_px, dtype=np.float64))
        return self.index_of(ij)

    def pixel_owner(self, width_px: int, height_px: int, radius_px: float) -> np.ndarray:
        """(H, W) int32: table index of the lens whose micro-image holds each pixel, -1 for none.

        A pixel belongs to the nearest lens centre when its centre lies within ``radius_px`` of
        it (discs of neighbouring lenses cannot overlap unless ``radius_px`` exceeds half the
        pitch; then the nearer centre wins).
        """
        best = np.full(height_px * width_px, np.inf)
        owner = np.full(height_px * width_px, -1, dtype=np.int32)
        reach = int(np.ceil(radius_px))
        dy, dx = np.mgrid[-reach:reach + 1, -reach:reach + 1]
        dx, dy = dx.ravel(), dy.ravel()
        for chunk in np.array_split(np.arange(self.n_lenses), max(1, self.n_lenses // 2000)):
            centres = self.centres_px[chunk]
            base = np.rint(centres).astype(np.int64)
            px = base[:, :1] + dx[None, :]
            py = base[:, 1:] + dy[None, :]
            d2 = (px - centres[:, :1]) ** 2 + (py - centres[:, 1:]) ** 2
            inside = (d2 <= radius_px ** 2) & (px >= 0) & (px < width_px) & (py >= 0) & (py < height_px)
            flat = (py * width_px + px)[inside]
            distance = d2[inside]
            lens = np.broadcast_to(chunk[:, None], inside.shape)[inside]
            np.minimum.at(best, flat, distance)
            win = distance <= best[flat]
            owner[flat[win]] = lens[win]
        return owner.reshape(height_px, width_px)

    def disk_mask(self, width_px: int, height_px: int, radius_px: float) -> np.ndarray:
        """(H, W) bool: pixels whose centre lies within ``radius_px`` of a lens centre."""
        return self.pixel_owner(width_px, height_px, radius_px) >= 0
