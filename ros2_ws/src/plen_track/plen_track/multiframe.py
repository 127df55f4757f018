"""Multi-frame decisions for the offline chain: forward and backward passes, reconciled by a four-frame estimate.

The streaming `Tracker` decides every link from the past alone: a track's first links come from
the two-frame methods (eq. 24-29), its later ones from the polynomial prediction (eq. 30-31), and
a link once made is never revisited. Offline the whole sequence is known, so
`multiframe_track_table` tracks it twice with the same public `track_table`:

1. **Forward** (time as recorded) and **backward** (time reversed). A track's first frames,
   where the forward pass only has the two-frame methods, are its last frames backward, where the
   backward pass predicts them from a long history; a particle the forward pass loses (a missed
   detection, a wrong candidate nearer to its prediction) the backward pass reaches from the
   other side.
2. **Reconciled links.** Every link (two detections consecutive on a track, the earlier first)
   of either pass is a candidate. The links both passes made are kept. Where the passes disagree
   (a detection with two different successors or predecessors) each candidate is scored by the
   **four-frame estimate** of Ouellette et al. (2006, Exp. Fluids 40:301), both ways: the
   quadratic through the candidate's two points and the point before the earlier one (on the
   pass's own track; a line where there is none) predicts the frame after the later point, and
   the distance (z-weighted, A_z) from that prediction to the nearest particle there, capped at
   ``lookahead_radius_mm``, is the forward cost; the same from the later side, one frame before
   the earlier point, is the backward cost. The link whose extrapolations find particles wins: a
   wrong partner bends the path, and its extrapolation a frame on misses by about three times
   the bend. The choice is one global greedy assignment over all frames
   (`plen_track.matching.greedy_one_to_one`: each detection keeps at most one successor and one
   predecessor, agreed links first, then by cost), and the chosen links are chained into tracks.
   A link only one pass made and nobody contests is kept (the union: the yield rises).

Post-processing (breaking, linkage, smoothing, `plen_track.postprocess`) follows as for one pass.
Lengths mm, time frames; the cost costs two tracker runs and a few numpy passes over the links.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np
from scipy.spatial import cKDTree

from plen_locate.settings import check_settings, setting
from plen_track.matching import greedy_one_to_one, z_weighted
from plen_track.tables import RawTracks
from plen_track.tracker import Tracker, TrackerConfig, track_table

#: values of `MultiFrameConfig.passes`
PASSES = ("forward_backward", "forward")


@dataclass(frozen=True)
class MultiFrameConfig:
    """Parameters of the offline multi-frame chain (`multiframe_track_table`). Lengths mm."""

    passes: str = setting("forward_backward", "forward_backward: track forward and backward in time and reconcile "
                          "the links (four-frame estimate); forward: the streaming tracker's one pass.",
                          choices=PASSES)
    # about the prediction radius r_p: beyond it a look-ahead finds only chance neighbours
    lookahead_radius_mm: float = setting(1.0, "Cap of the four-frame estimate's z-weighted distance from a "
                                         "candidate's extrapolation to the nearest particle one frame on.",
                                         minimum=0.0, exclusive_minimum=True, maximum=1e4)

    def __post_init__(self):
        check_settings(self)


@dataclass(frozen=True)
class PassLinks:
    """The links of one pass, in recorded time: detection ``earlier[k]`` and ``later[k]`` are
    consecutive points of one track; ``before[k]`` is the track's point before ``earlier[k]`` and
    ``after[k]`` its point after ``later[k]`` (-1: none). Detections are rows of the input table."""

    earlier: np.ndarray
    later: np.ndarray
    before: np.ndarray
    after: np.ndarray


def pass_links(raw: RawTracks) -> PassLinks:
    """The links of a pass's tracks (``raw.frame`` in recorded time, ``raw.detection`` the rows)."""
    raw = raw.sorted()
    track, det = raw.track_id, raw.detection
    n = len(track)
    i = np.flatnonzero(track[1:] == track[:-1]) if n > 1 else np.zeros(0, np.int64)
    has_before = (i >= 1) & (track[np.maximum(i - 1, 0)] == track[i])
    has_after = (i + 2 < n) & (track[np.minimum(i + 2, n - 1)] == track[i])
    before = np.where(has_before, det[np.maximum(i - 1, 0)], -1)
    after = np.where(has_after, det[np.minimum(i + 2, n - 1)], -1)
    return PassLinks(det[i], det[i + 1], before, after)


def backward_track_table(frame: np.ndarray, xyz_mm: np.ndarray, config: TrackerConfig | None = None,
                         tracker: Tracker | None = None) -> RawTracks:
    """`track_table` with time reversed; the tracks come back in recorded frame numbers."""
    frame = np.asarray(frame, np.int64)
    if len(frame) == 0:
        return RawTracks.empty()
    last = int(frame.max())
    raw = track_table(last - frame, xyz_mm, config, tracker=tracker)
    return RawTracks(raw.track_id, last - raw.frame, raw.xyz_mm, raw.detection).sorted()


class _FrameIndex:
    """Nearest z-weighted particle of any frame (one k-d tree per frame, built on first use)."""

    def __init__(self, frame: np.ndarray, xyz_w: np.ndarray):
        order = np.argsort(frame, kind="stable")
        self._frames, starts = np.unique(frame[order], return_index=True)
        self._bounds = np.r_[starts, len(order)]
        self._order, self._xyz_w = order, xyz_w
        self._trees: dict[int, cKDTree] = {}

    def nearest(self, frame: int, query_w: np.ndarray, cap: float) -> np.ndarray:
        """Distances (M,) from ``query_w`` (M, 3) to the nearest particle of ``frame``, capped at ``cap``
        (NaN where the frame holds no particle)."""
        k = int(np.searchsorted(self._frames, frame))
        if k == len(self._frames) or self._frames[k] != frame:
            return np.full(len(query_w), np.nan)
        if k not in self._trees:
            self._trees[k] = cKDTree(self._xyz_w[self._order[self._bounds[k]: self._bounds[k + 1]]])
        d, _ = self._trees[k].query(query_w, k=1, distance_upper_bound=cap)
        return np.minimum(d, cap)


def _extrapolated(t: np.ndarray, x: np.ndarray, t_new: np.ndarray, n_points: np.ndarray) -> np.ndarray:
    """Lagrange polynomial through the first ``n_points`` (2 or 3, per row) of (t, x) (M, 3) and
    (M, 3, 3), evaluated at ``t_new`` (M,): the line or the parabola a candidate continues on."""
    t0, t1, t2 = t[:, 0], t[:, 1], t[:, 2]
    s = t_new
    line1 = (s - t0) / (t1 - t0)
    lin = x[:, 0] + line1[:, None] * (x[:, 1] - x[:, 0])
    three = n_points == 3
    with np.errstate(divide="ignore", invalid="ignore"):
        l0 = (s - t1) * (s - t2) / ((t0 - t1) * (t0 - t2))
        l1 = (s - t0) * (s - t2) / ((t1 - t0) * (t1 - t2))
        l2 = (s - t0) * (s - t1) / ((t2 - t0) * (t2 - t1))
    quad = l0[:, None] * x[:, 0] + l1[:, None] * x[:, 1] + l2[:, None] * x[:, 2]
    return np.where(three[:, None], quad, lin)


def four_frame_costs(frame: np.ndarray, xyz_w: np.ndarray, earlier: np.ndarray, later: np.ndarray,
                     before: np.ndarray, after: np.ndarray, cap_mm: float,
                     index: _FrameIndex | None = None, own_targets: bool = True) -> np.ndarray:
    """The four-frame estimate of candidate links, each way (see the module docstring).

    Parameters
    ----------
    frame : (P,) int
        Frame of every detection.
    xyz_w : (P, 3) float
        Z-weighted positions (mm; z times A_z) of every detection.
    earlier, later, before, after : (K,) int
        Detections of each candidate link and of its track's neighbours (-1: none).
    cap_mm : float
        A distance's cap.

    Returns
    -------
    (K, 2) float
        Forward and backward cost, z-weighted mm, 0 .. ``cap_mm``; NaN where the frame looked
        into holds no particle (before the first frame, after the last).
    """
    index = index or _FrameIndex(frame, xyz_w)
    cost = np.full((len(earlier), 2), np.nan)
    for side, forward in enumerate((True, False)):
        # forward: points (before, earlier, later) -> `after`, or the frame after `later`; backward mirrored
        near, far, extra, own = (later, earlier, before, after) if forward else (earlier, later, after, before)
        has = extra >= 0
        rows = np.where(has[:, None], np.stack([extra, far, near], 1), np.stack([far, near, near], 1))
        t = frame[rows].astype(np.float64)
        # the track's own next point where it has one (a third difference), else a search one frame on
        if own_targets:
            target = np.where(own >= 0, frame[np.maximum(own, 0)], frame[near] + (1 if forward else -1))
        else:
            own = np.full(len(own), -1)
            target = frame[near] + (1 if forward else -1)
        predicted = _extrapolated(t, xyz_w[rows], target.astype(np.float64), np.where(has, 3, 2))
        mine = np.flatnonzero(own >= 0)
        cost[mine, side] = np.minimum(np.linalg.norm(predicted[mine] - xyz_w[own[mine]], axis=1), cap_mm)
        search = np.flatnonzero(own < 0)
        for f in np.unique(target[search]):
            pick = search[target[search] == f]
            cost[pick, side] = index.nearest(int(f), predicted[pick], cap_mm)
    return cost


def reconcile(frame: np.ndarray, xyz_mm: np.ndarray, passes: list[PassLinks], z_weight: float,
              lookahead_radius_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """One global choice among the links of several passes: each detection keeps at most one successor
    and one predecessor; links every pass made first, then the four-frame estimate decides.

    Returns the chosen (earlier, later) detection pairs.
    """
    n_rows = len(frame)
    earlier = np.concatenate([p.earlier for p in passes])
    later = np.concatenate([p.later for p in passes])
    if earlier.size == 0:
        return earlier, later
    key = earlier * n_rows + later
    unique_key, first, votes = np.unique(key, return_index=True, return_counts=True)
    before = np.concatenate([p.before for p in passes])[first]
    after = np.concatenate([p.after for p in passes])[first]
    earlier, later = earlier[first], later[first]
    # only contested links need a score: a detection with two candidate successors or predecessors
    successors = np.bincount(earlier, minlength=n_rows)[earlier]
    predecessors = np.bincount(later, minlength=n_rows)[later]
    contested = (successors > 1) | (predecessors > 1)
    cost = np.zeros(len(earlier))
    pick = np.flatnonzero(contested)
    if pick.size:
        sides = four_frame_costs(frame, z_weighted(xyz_mm, z_weight), earlier[pick], later[pick], before[pick],
                                 after[pick], lookahead_radius_mm)
        cost[pick] = np.nanmean(np.where(np.isnan(sides).all(1, keepdims=True), lookahead_radius_mm, sides), 1)
    # agreement first (below any single pass's cost range), then the cheaper estimate
    priority = cost - (votes == len(passes)) * (4.0 * lookahead_radius_mm)
    chosen = greedy_one_to_one(earlier, later, priority)
    return earlier[chosen], later[chosen]


def chain_links(n_rows: int, earlier: np.ndarray, later: np.ndarray) -> np.ndarray:
    """Track label of every detection (-1: on no link) from one-to-one (earlier, later) links:
    the label of a chain is its first detection."""
    successor = np.full(n_rows, -1, np.int64)
    successor[earlier] = later
    has_predecessor = np.zeros(n_rows, bool)
    has_predecessor[later] = True
    label = np.full(n_rows, -1, np.int64)
    heads = np.flatnonzero((successor >= 0) & ~has_predecessor)
    current, head = heads, heads
    while current.size:          # one step along every chain at once
        label[current] = head
        current_next = successor[current]
        keep = current_next >= 0
        current, head = current_next[keep], head[keep]
    return label


def multiframe_track_table(frame: np.ndarray, xyz_mm: np.ndarray, config: TrackerConfig | None = None,
                           multiframe: MultiFrameConfig | None = None, stamp_ns: np.ndarray | None = None,
                           progress: Callable[[Iterable], Iterable] | None = None,
                           tracker: Tracker | None = None) -> RawTracks:
    """The offline chain's first step with multi-frame decisions (module docstring); the same
    arguments and result as `plen_track.tracker.track_table`, plus ``multiframe``.

    ``tracker`` (a fresh one) runs the forward pass, so that its ``max_displacement_to_spacing``
    can be read afterwards; the backward pass gets its own from ``config``.
    """
    multiframe = multiframe or MultiFrameConfig()
    config = config or (tracker.config if tracker is not None else TrackerConfig())
    frame = np.asarray(frame, np.int64)
    xyz_mm = np.asarray(xyz_mm, np.float64)
    forward = track_table(frame, xyz_mm, config, stamp_ns, progress, tracker)
    if multiframe.passes == "forward" or len(frame) == 0:
        return forward
    backward = backward_track_table(frame, xyz_mm, config)
    earlier, later = reconcile(frame, xyz_mm, [pass_links(forward), pass_links(backward)], config.z_weight,
                               multiframe.lookahead_radius_mm)
    label = chain_links(len(frame), earlier, later)
    on_track = np.flatnonzero(label >= 0)
    return RawTracks(label[on_track], frame[on_track], xyz_mm[on_track], on_track).sorted()
