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
   of either pass is a candidate. The links both passes made are kept (~99.8 % correct on the
   fast flows of bench_tracker). Every other one is scored by the **four-frame estimate** of
   Ouellette et al. (2006, Exp. Fluids 40:301), both ways (`link_costs`): forward, the quadratic
   through the earlier point and the two before it on the pass's own track predicts the later
   point's frame, and the cost is the z-weighted (A_z) distance to the later point; where the
   track has no point before, the look-ahead the other way: the quadratic through the later
   point, the one after it and the earlier point predicts the frame before the earlier point,
   and the cost is the distance to the nearest particle there. Backward mirrors it; each
   distance is capped at ``lookahead_radius_mm``. A wrong partner bends the path, and its
   extrapolation misses by about three times the bend.
3. **One global choice** over all frames (`plen_track.matching.greedy_one_to_one`): each
   detection keeps at most one successor and one predecessor, agreed links first, then the
   cheaper; a link only one pass made is kept only where its cost (mean of both ways) is at most
   ``single_pass_cost_medians`` times the median cost of the agreed links (what the flow's noise
   and curvature give a correct link). The choice is made twice: the second time every
   candidate's context is taken from the first choice's chains (`with_chain_context`), where a
   pass's own track may hold that pass's wrong links. The chosen links are chained into tracks.
   ``assignment="optimal"`` replaces the greedy step by the least-total-cost choice
   (`plen_track.matching.optimal_one_to_one`, a link not made costing the single-pass bound) on
   the detections the agreed links leave free. On bench_tracker's strong ring and turbulence at
   4000 particles it makes 62 / 73 more correct links (of 131493 / 145266; 99.20 -> 99.22 %,
   99.57 -> 99.60 %), yield +0.1 / +0.2 %, at 1000 particles 2-3; its two reconcile calls cost
   the same CPU within 10 % (0.56 / 0.59 s against 0.55 / 0.54 s): greedy loses almost nothing
   and stays the default.

The remaining misses of the fast bins are physical: on the strong vortex ring at 4000 particles,
the true pairs of 2.5-4 mm/frame that no pass links turn by 31 degrees per frame (median; 51 at
the 90th percentile; the linked ones 5), so the true path's third difference (0.75 mm, z-weighted)
is five times the noise of any polynomial extrapolation: the motion is undersampled there.

Post-processing (breaking, linkage, smoothing, `plen_track.postprocess`) follows as for one pass.
Lengths mm, time frames; it costs two tracker runs and a few numpy passes over the links.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np
from scipy.spatial import cKDTree

from plen_locate.settings import check_settings, setting
from plen_track.matching import greedy_one_to_one, optimal_one_to_one, z_weighted
from plen_track.polyfit import evaluate, fit_polynomials
from plen_track.tables import RawTracks
from plen_track.tracker import Tracker, TrackerConfig, track_table

#: values of `MultiFrameConfig.passes`
PASSES = ("forward_backward", "forward")
#: values of `MultiFrameConfig.assignment`
ASSIGNMENTS = ("greedy", "optimal")


@dataclass(frozen=True)
class MultiFrameConfig:
    """Parameters of the offline multi-frame chain (`multiframe_track_table`). Lengths mm."""

    passes: str = setting("forward_backward", "forward_backward: track forward and backward in time and reconcile "
                          "the links (four-frame estimate); forward: the streaming tracker's one pass.",
                          choices=PASSES)
    # about the prediction radius r_p: beyond it a look-ahead finds only chance neighbours
    lookahead_radius_mm: float = setting(1.0, "Cap of the four-frame estimate's z-weighted distances (a "
                                         "candidate's extrapolation to its track's next point or to the nearest "
                                         "particle one frame on).", minimum=0.0, exclusive_minimum=True, maximum=1e4)
    # the agreed links are ~99.8 % correct (bench_tracker): their typical cost is what noise and curvature give
    single_pass_cost_medians: float = setting(4.0, "A link only one pass made is kept where its four-frame estimate "
                                              "(mean of both ways) is at most this many times the median estimate "
                                              "of the links both passes made.", minimum=0.0, exclusive_minimum=True,
                                              maximum=1000.0)
    assignment: str = setting("greedy", "How the links not both passes made are chosen one-to-one: greedy: "
                              "cheapest first; optimal: the least total cost, a link not made costing the "
                              "single-pass bound (scipy min_weight_full_bipartite_matching).", choices=ASSIGNMENTS)

    def __post_init__(self):
        check_settings(self)


@dataclass(frozen=True)
class PassLinks:
    """The links of one pass, in recorded time: detections ``earlier[k]`` and ``later[k]`` are
    consecutive points of one track; ``before[k, j]`` is the track's point j + 1 places before
    ``earlier[k]`` and ``after[k, j]`` the one j + 1 places after ``later[k]`` (-1: none).
    Detections are rows of the input table."""

    earlier: np.ndarray     # (K,)
    later: np.ndarray       # (K,)
    before: np.ndarray      # (K, C)
    after: np.ndarray       # (K, C)


def pass_links(raw: RawTracks, context: int = 2) -> PassLinks:
    """The links of a pass's tracks (``raw.frame`` in recorded time, ``raw.detection`` the rows),
    with up to ``context`` points of the track on either side of each."""
    raw = raw.sorted()
    track, det = raw.track_id, raw.detection
    n = len(track)
    i = np.flatnonzero(track[1:] == track[:-1]) if n > 1 else np.zeros(0, np.int64)

    def along(offsets: np.ndarray) -> np.ndarray:
        j = i[:, None] + offsets[None, :]
        inside = (j >= 0) & (j < n)
        j = np.clip(j, 0, max(n - 1, 0))
        same = inside & (track[j] == track[i][:, None])
        return np.where(same, det[j], -1)

    steps = np.arange(1, context + 1)
    return PassLinks(det[i], det[i + 1], along(-steps), along(1 + steps))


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


def _history_prediction(frame: np.ndarray, xyz_w: np.ndarray, anchor: np.ndarray, history: np.ndarray,
                        extra: np.ndarray, target_frame: np.ndarray) -> np.ndarray:
    """Where a track's points predict it at ``target_frame`` (M,): the least-squares quadratic (a line
    for two points) through ``anchor`` (M,), the valid (>= 0) detections of ``history`` (M, C) and
    ``extra`` (M,), z-weighted, in frames from the anchor; NaN where there are fewer than two."""
    pts = np.c_[anchor, extra, history]
    valid = pts >= 0
    idx = np.maximum(pts, 0)
    t = (frame[idx] - frame[anchor][:, None]).astype(np.float64)
    y = np.where(valid[..., None], xyz_w[idx], 0.0)
    count = valid.sum(axis=1)
    out = np.full((len(anchor), 3), np.nan)
    for order, sel in ((2, count >= 3), (1, count == 2)):
        rows = np.flatnonzero(sel)
        if rows.size:
            coeffs = fit_polynomials(t[rows], y[rows], valid[rows], order)
            out[rows] = evaluate(coeffs, (target_frame[rows] - frame[anchor[rows]]).astype(np.float64))[0]
    return out


def link_costs(frame: np.ndarray, xyz_w: np.ndarray, links: PassLinks, cap_mm: float,
               index: _FrameIndex | None = None, lookahead: bool = True) -> np.ndarray:
    """How well each candidate link continues its track's points, each way (module docstring).

    Side 0 (forward): the polynomial through ``earlier`` and the points before it predicts the
    frame of ``later``; the cost is the distance to ``later``. Where ``earlier`` has no point
    before it, the four-frame estimate the other way: the polynomial through ``later``, the points
    after it and ``earlier`` predicts the frame before ``earlier``, and the cost is the distance
    to the nearest particle there (Ouellette et al. 2006's look-ahead). Side 1 mirrors side 0.

    Parameters
    ----------
    frame : (P,) int
        Frame of every detection.
    xyz_w : (P, 3) float
        Z-weighted positions (mm; z times A_z) of every detection.
    links : PassLinks
        The candidates (K links) with their tracks' points.
    cap_mm : float
        A distance's cap.

    Returns
    -------
    (K, 2) float
        Forward and backward cost, z-weighted mm, 0 .. ``cap_mm``; NaN where a search looks into
        a frame without particles (before the first, after the last).
    """
    index = index or _FrameIndex(frame, xyz_w)
    n = len(links.earlier)
    none = np.full(n, -1)
    cost = np.full((n, 2), np.nan)
    for side in (0, 1):
        anchor, partner, history, other_history, step = (
            (links.earlier, links.later, links.before, links.after, -1) if side == 0 else
            (links.later, links.earlier, links.after, links.before, 1))
        has = history[:, 0] >= 0
        mine = np.flatnonzero(has)
        predicted = _history_prediction(frame, xyz_w, anchor[mine], history[mine], none[mine], frame[partner[mine]])
        cost[mine, side] = np.minimum(np.linalg.norm(predicted - xyz_w[partner[mine]], axis=1), cap_mm)
        # no history this side: does the link, continued from the other side, find a particle one frame on?
        look = np.flatnonzero(~has & lookahead)
        target = frame[anchor[look]] + step
        predicted = _history_prediction(frame, xyz_w, partner[look], other_history[look], anchor[look], target)
        for f in np.unique(target):
            pick = np.flatnonzero(target == f)
            cost[look[pick], side] = index.nearest(int(f), predicted[pick], cap_mm)
    return cost


def reconcile(frame: np.ndarray, xyz_mm: np.ndarray, passes: list[PassLinks], z_weight: float,
              lookahead_radius_mm: float, single_pass_cost_medians: float = np.inf,
              lookahead: bool = True, assignment: str = "greedy") -> tuple[np.ndarray, np.ndarray]:
    """One global choice among the links of several passes: each detection keeps at most one successor
    and one predecessor; links every pass made first, then by `link_costs` (the mean of its sides).
    A link that not every pass made is dropped where its cost exceeds ``single_pass_cost_medians``
    times the median cost of the agreed links (what the flow's noise and curvature give a correct
    link; from up to 20000 of them). ``assignment`` (`ASSIGNMENTS`) chooses among the rest: greedy,
    cheapest first (`greedy_one_to_one`); optimal, the least total cost where a link not made costs
    that bound (`optimal_one_to_one`), on the detections the agreed links leave free (agreed links
    never conflict: each pass's tracks are one-to-one).

    Returns the chosen (earlier, later) detection pairs.
    """
    n_rows = len(frame)
    earlier = np.concatenate([p.earlier for p in passes])
    later = np.concatenate([p.later for p in passes])
    if earlier.size == 0:
        return earlier, later
    _, first, votes = np.unique(earlier * n_rows + later, return_index=True, return_counts=True)
    before = np.concatenate([p.before for p in passes])[first]
    after = np.concatenate([p.after for p in passes])[first]
    earlier, later = earlier[first], later[first]
    agreed = votes == len(passes)
    agreed_rows = np.flatnonzero(agreed)
    pick = np.r_[np.flatnonzero(~agreed), agreed_rows[:: max(1, len(agreed_rows) // 20000)]]
    cost = np.zeros(len(earlier))
    xyz_w = z_weighted(xyz_mm, z_weight)
    sides = link_costs(frame, xyz_w, PassLinks(earlier[pick], later[pick], before[pick], after[pick]),
                       lookahead_radius_mm, lookahead=lookahead)
    sides = np.where(np.isnan(sides).all(1, keepdims=True), lookahead_radius_mm, sides)
    cost[pick] = np.nanmean(sides, axis=1)
    typical = np.median(cost[pick[agreed[pick]]]) if agreed[pick].any() else lookahead_radius_mm
    bound = single_pass_cost_medians * typical
    keep = agreed | (cost <= bound)
    if assignment == "optimal":
        free_e = np.ones(n_rows, bool)
        free_l = np.ones(n_rows, bool)
        free_e[earlier[agreed]], free_l[later[agreed]] = False, False
        rows = np.flatnonzero(keep & ~agreed & free_e[earlier] & free_l[later])
        # links at the bound are worth making (as greedy keeps them): no link costs a hair more
        unmatched = min(bound, lookahead_radius_mm) * (1.0 + 1e-9) + 1e-12
        chosen = np.r_[agreed_rows, rows[optimal_one_to_one(earlier[rows], later[rows], cost[rows], unmatched)]]
        return earlier[chosen], later[chosen]
    # agreement first (below any single pass's cost range), then the cheaper estimate
    priority = np.where(agreed, cost - 2.0 * lookahead_radius_mm, cost)
    rows = np.flatnonzero(keep)
    chosen = rows[greedy_one_to_one(earlier[rows], later[rows], priority[rows])]
    return earlier[chosen], later[chosen]


def with_chain_context(links: PassLinks, earlier: np.ndarray, later: np.ndarray, n_rows: int) -> PassLinks:
    """The same candidate links with their context taken from chosen (earlier, later) links where
    those continue them: the points before ``links.earlier`` and after ``links.later`` on the
    chosen chains (mostly links both passes agree on), else the pass's own track's."""
    successor = np.full(n_rows, -1, np.int64)
    predecessor = np.full(n_rows, -1, np.int64)
    successor[earlier], predecessor[later] = later, earlier

    def walk(start: np.ndarray, step: np.ndarray, depth: int) -> np.ndarray:
        out = [step[start]]
        for _ in range(depth - 1):
            out.append(np.where(out[-1] >= 0, step[np.maximum(out[-1], 0)], -1))
        return np.stack(out, 1)

    depth = links.before.shape[1]
    before, after = walk(links.earlier, predecessor, depth), walk(links.later, successor, depth)
    before = np.where(before[:, :1] >= 0, before, links.before)
    after = np.where(after[:, :1] >= 0, after, links.after)
    return PassLinks(links.earlier, links.later, before, after)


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
    passes = [pass_links(forward), pass_links(backward)]
    earlier, later = reconcile(frame, xyz_mm, passes, config.z_weight, multiframe.lookahead_radius_mm,
                               multiframe.single_pass_cost_medians, assignment=multiframe.assignment)
    # once more, each candidate scored against the chosen chains (a pass's own context may hold its wrong links)
    passes = [with_chain_context(p, earlier, later, len(frame)) for p in passes]
    earlier, later = reconcile(frame, xyz_mm, passes, config.z_weight, multiframe.lookahead_radius_mm,
                               multiframe.single_pass_cost_medians, assignment=multiframe.assignment)
    label = chain_links(len(frame), earlier, later)
    on_track = np.flatnonzero(label >= 0)
    return RawTracks(label[on_track], frame[on_track], xyz_mm[on_track], on_track).sorted()
