"""Scoring located particles against ground truth (the synthetic camera's), LPT-challenge style.

Detections and true particles of one frame are matched one to one inside an ellipsoidal
tolerance (in-plane and depth tolerances differ: a plenoptic camera's depth error is ~20x its
in-plane error), by minimum total normalised distance (Hungarian assignment on the candidate
pairs). A true particle with a match is *located*; a detection without one is a *ghost*.
Error figures are 95 % half-widths: the 95th percentile of |error| per axis, i.e. the half-width
of the interval around zero that holds 95 % of the matched errors (bias included).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class Matching:
    """Index pairs of matched detections and true particles, and the sizes of both sets."""

    detected: np.ndarray
    truth: np.ndarray
    n_detected: int
    n_truth: int


def match_to_truth(detected_xyz_mm: np.ndarray, truth_xyz_mm: np.ndarray, tolerance_xy_mm: float,
                   tolerance_z_mm: float) -> Matching:
    """Match detections to true particles one to one within the tolerance ellipsoid.

    Parameters
    ----------
    detected_xyz_mm, truth_xyz_mm : (N, 3), (M, 3) arrays [x, y, z] in mm
        Rows with a non-finite coordinate never match.
    tolerance_xy_mm, tolerance_z_mm : float
        Semi-axes of the ellipsoid: a pair matches when
        ``(dx^2 + dy^2) / txy^2 + dz^2 / tz^2 <= 1``.
    """
    detected = np.asarray(detected_xyz_mm, float).reshape(-1, 3)
    truth = np.asarray(truth_xyz_mm, float).reshape(-1, 3)
    scale = np.array([1 / tolerance_xy_mm, 1 / tolerance_xy_mm, 1 / tolerance_z_mm])
    ok_d = np.flatnonzero(np.isfinite(detected).all(1))
    ok_t = np.flatnonzero(np.isfinite(truth).all(1))
    empty = Matching(np.zeros(0, np.int64), np.zeros(0, np.int64), len(detected), len(truth))
    if ok_d.size == 0 or ok_t.size == 0:
        return empty
    pairs = cKDTree(detected[ok_d] * scale).sparse_distance_matrix(
        cKDTree(truth[ok_t] * scale), max_distance=1.0, output_type="coo_matrix")
    if pairs.nnz == 0:
        return empty
    rows, cols = _assign(pairs.row, pairs.col, pairs.data, ok_d.size, ok_t.size)
    return Matching(ok_d[rows], ok_t[cols], len(detected), len(truth))


def _assign(rows: np.ndarray, cols: np.ndarray, cost: np.ndarray, n_rows: int, n_cols: int):
    """Maximum-cardinality, minimum-cost one-to-one assignment on sparse candidate pairs.

    Solved per connected component of the candidate graph (small in practice), each with the
    dense Hungarian solver; a candidate always beats no match (costs shifted above the
    'no pair' penalty's complement).
    """
    graph = coo_matrix((np.ones(len(rows)), (rows, n_rows + cols)), shape=(n_rows + n_cols,) * 2)
    _, label = connected_components(graph, directed=False)
    component = label[rows]
    order = np.argsort(component, kind="stable")
    rows, cols, cost, component = rows[order], cols[order], cost[order], component[order]
    bounds = np.flatnonzero(np.r_[True, component[1:] != component[:-1], True])
    out_rows, out_cols = [], []
    for a, b in zip(bounds[:-1], bounds[1:]):
        r, c, w = rows[a:b], cols[a:b], cost[a:b]
        if b - a == 1:
            out_rows.append(r)
            out_cols.append(c)
            continue
        ur, ri = np.unique(r, return_inverse=True)
        uc, ci = np.unique(c, return_inverse=True)
        no_pair = 1e6
        dense = np.full((len(ur), len(uc)), no_pair)
        dense[ri, ci] = w
        a_idx, b_idx = linear_sum_assignment(dense)
        keep = dense[a_idx, b_idx] < no_pair
        out_rows.append(ur[a_idx[keep]])
        out_cols.append(uc[b_idx[keep]])
    return np.concatenate(out_rows).astype(np.int64), np.concatenate(out_cols).astype(np.int64)


def locatable(n_views_per_type: np.ndarray, min_views: int = 3) -> np.ndarray:
    """True particles a raw-image locator can find: imaged by >= ``min_views`` micro-images of one lens type.

    ``n_views_per_type`` is (N, 3): the synthetic camera's count of micro-images per lens type in
    which the particle is visible. Three views of one type are the fewest that form an ETC
    triangle (thesis 3.3.5).
    """
    return (np.asarray(n_views_per_type) >= min_views).any(axis=1)


@dataclass
class LocationScore:
    """Accumulated scores over frames (add frames with `add`)."""

    tolerance_xy_mm: float
    tolerance_z_mm: float
    n_truth: int = 0
    n_detected: int = 0
    n_matched: int = 0
    n_matched_any: int = 0
    errors_mm: list = field(default_factory=list)

    def add(self, detected_xyz_mm: np.ndarray, truth_xyz_mm: np.ndarray,
            counted: np.ndarray | None = None) -> Matching:
        """Score one frame; returns its matching.

        ``counted`` (bool per true particle) says which true particles a locator should find
        (e.g. those imaged often enough); all true particles take part in the matching, so a
        detection of an uncounted particle is no ghost, but only counted ones enter the
        located fraction.
        """
        matching = match_to_truth(detected_xyz_mm, truth_xyz_mm, self.tolerance_xy_mm, self.tolerance_z_mm)
        counted = np.ones(matching.n_truth, bool) if counted is None else np.asarray(counted, bool)
        self.n_truth += int(counted.sum())
        self.n_detected += matching.n_detected
        self.n_matched += int(counted[matching.truth].sum())
        self.n_matched_any += len(matching.truth)
        self.errors_mm.append(np.asarray(detected_xyz_mm, float).reshape(-1, 3)[matching.detected]
                              - np.asarray(truth_xyz_mm, float).reshape(-1, 3)[matching.truth])
        return matching

    @property
    def located_fraction(self) -> float:
        return self.n_matched / self.n_truth if self.n_truth else float("nan")

    @property
    def ghost_fraction(self) -> float:
        return (self.n_detected - self.n_matched_any) / self.n_detected if self.n_detected else float("nan")

    def errors(self) -> np.ndarray:
        return np.concatenate(self.errors_mm) if self.errors_mm else np.zeros((0, 3))

    def half_width_95_mm(self) -> np.ndarray:
        """95th percentile of |error| in x, y, z (mm); NaN without matches."""
        errors = self.errors()
        return np.percentile(np.abs(errors), 95, axis=0) if len(errors) else np.full(3, np.nan)

    def row(self) -> dict[str, float]:
        hw = self.half_width_95_mm()
        return {"truth": self.n_truth, "detected": self.n_detected, "located": self.located_fraction,
                "ghosts": self.ghost_fraction, "x95_mm": hw[0], "y95_mm": hw[1], "z95_mm": hw[2]}
