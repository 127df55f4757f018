"""Post-processing of raw tracks (thesis sec. 4.3): break, link, smooth.

1. `break_tracks` (sec. 4.3.1, eq. 32, Table 4): split tracks where the z-weighted acceleration
   exceeds a threshold, iterated until none does.
2. `link_segments` (sec. 4.3.2, Table 5): join a segment's end to a later segment's start when
   the polynomial extrapolation of the first (x, y quadratic; z mean or line, by length) lands
   near the second's first point, with a similar velocity, for gaps m = 1..5 frames; iterated
   until no link is made.
3. `smooth_tracks` (sec. 4.3.3, eq. 36-38): at every frame of a track (bridged frames included),
   a second-order polynomial over the measured points within +-m frames gives position,
   velocity and acceleration; tracks with fewer than 5 measured points are dropped. m is either
   fixed (the thesis) or chosen per frame and axis by a bias-variance estimate
   (`plen_track.adaptive_window`, the default).

All three work on every track at once (array operations over the sorted point table, batched
polynomial fits), not one track at a time. Positions mm, time frames.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from plen_locate.settings import check_settings, setting
from plen_track.adaptive_window import adaptive_quadratic_fits
from plen_track.matching import greedy_one_to_one, z_weighted
from plen_track.polyfit import evaluate, fit_polynomials
from plen_track.tables import RawTracks, SmoothedTracks, segment_starts

SMOOTHING_WINDOWS = ("adaptive", "fixed")


@dataclass(frozen=True)
class PostprocessConfig:
    """Parameters of the post-processing chain, each declared once. Lengths mm, time frames.

    The comments give the thesis's values (Appendix B.1/C.2, E.4/E.5) and the measurements behind
    the defaults.
    """

    # B.1/C.2 art = 2 ("acceleration rejection threshold in mm/frame^2")
    acceleration_threshold_mm_per_frame2: float = setting(2.0, "a_T of eq. 32: accelerations above it break a "
                                                          "track.", minimum=0.0, exclusive_minimum=True)
    # B.1 zaf = 0.05, applied here to the z difference like A_z in eq. 31 (E.4 multiplies the *squared* z term by
    # zaf, i.e. 0.22 on the difference; at the thesis's raw noise, Table 7, that lets z noise exceed a_T at ~2 % of
    # the points and break most tracks, see bench_tracker)
    acceleration_z_weight: float = setting(0.05, "Factor on the z component of the acceleration in eq. 32.",
                                           minimum=0.0, exclusive_minimum=True)
    # sec. 4.3.2 "m = 1...5", B.1/C.2 fp = 5
    link_max_gap_frames: int = setting(5, "Largest gap m from a segment's end to the next one's start.", minimum=0)
    # E.5; B.1/C.2 range = 1
    link_position_radius_mm: float = setting(1.0, "r_p of the linkage: z-weighted distance between the predicted "
                                             "and the actual start (grows as m^(1/8)).", minimum=0.0,
                                             exclusive_minimum=True)
    # E.5 uses vrange = range = 1
    link_velocity_radius_mm_per_frame: float = setting(1.0, "r_v: z-weighted difference between the predicted "
                                                       "velocity and the later segment's first displacement.",
                                                       minimum=0.0, exclusive_minimum=True)
    # B.1 lzdt = 0.05, applied to the difference as above (E.5 applies it to the squared difference)
    link_z_weight: float = setting(0.05, "Factor on z differences in the linkage.", minimum=0.0,
                                   exclusive_minimum=True)
    # adaptive: the window minimising an estimate of the velocity's mean squared error (plen_track.adaptive_window);
    # bench_tracker: at least as good as the fixed window on every flow and axis, 10-23x instead of 3.5-15x at 1000
    # particles
    smoothing_window: str = setting("adaptive", "adaptive: m of eq. 36 per frame and axis; fixed: the thesis's one "
                                    "m, smoothing_half_window_frames.", choices=SMOOTHING_WINDOWS)
    # measured points within +-m frames enter each fit; C.2 smoothstrength = 10 (B.1: 16; "generally want at least 5
    # and not more than 20")
    smoothing_half_window_frames: int = setting(10, "m of eq. 36 with smoothing_window fixed (a quadratic needs 3 "
                                                "points).", minimum=2)
    # 2: 5 points, the shortest window a quadratic's slope is over-determined in; 20: the thesis's upper bound
    smoothing_min_half_window_frames: int = setting(2, "Smallest m with smoothing_window adaptive.", minimum=2)
    # also sets the pilot (cubic over +-max) that estimates the path's curvature change
    smoothing_max_half_window_frames: int = setting(20, "Largest m with smoothing_window adaptive (also the "
                                                    "pilot fit's).", minimum=2)
    # 0 is the thesis; > 0 catches gross z errors of the locator, which the A_z-weighted breaking test does not see
    smoothing_outlier_sigma: float = setting(0.0, "Points whose z residual exceeds this many robust standard "
                                             "deviations leave a second smoothing fit (0: off).", minimum=0.0)
    # sec. 4.3.3 "tracks of l >= 5"
    min_track_frames: int = setting(5, "Measured points a track needs to be smoothed and kept.", minimum=3)
    max_iterations: int = setting(200, "Safety bound on the break and link iterations.", minimum=1)

    def __post_init__(self):
        check_settings(self)
        if self.smoothing_min_half_window_frames > self.smoothing_max_half_window_frames:
            raise ValueError("PostprocessConfig.smoothing_min_half_window_frames and "
                             "smoothing_max_half_window_frames must satisfy 2 <= min <= max, got "
                             f"{self.smoothing_min_half_window_frames} and {self.smoothing_max_half_window_frames}")


@dataclass(frozen=True)
class PostprocessStats:
    """What the chain did (counts of points and segments)."""

    points_in: int
    points_removed_by_breaking: int
    splits: int
    links: int
    tracks_out: int
    tracks_dropped_short: int
    points_out: int
    bridged_points: int


def _segments(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Starts, lengths and per-row segment index of the runs of equal labels."""
    starts = segment_starts(labels)
    lengths = np.diff(np.r_[starts, len(labels)])
    seg = np.repeat(np.arange(len(starts)), lengths)
    return starts, lengths, seg


def accelerations(frame: np.ndarray, xyz_mm: np.ndarray, labels: np.ndarray, z_weight: float) -> np.ndarray:
    """Eq. 32 acceleration magnitude at every interior point of every segment, mm/frame^2.

    For equally spaced frames this is ``|x[t+1] - 2 x[t] + x[t-1]|``; across a gap it is the
    second divided difference ``2 ([x3-x2]/(t3-t2) - [x2-x1]/(t2-t1)) / (t3-t1)``. The z
    component is multiplied by ``z_weight``. End points of segments get -1.
    """
    n = len(frame)
    out = np.full(n, -1.0)
    if n < 3:
        return out
    interior = np.zeros(n, dtype=bool)
    interior[1:-1] = (labels[:-2] == labels[1:-1]) & (labels[1:-1] == labels[2:])
    r = np.flatnonzero(interior)
    t1, t2, t3 = frame[r - 1], frame[r], frame[r + 1]
    v1 = (xyz_mm[r] - xyz_mm[r - 1]) / (t2 - t1)[:, None]
    v2 = (xyz_mm[r + 1] - xyz_mm[r]) / (t3 - t2)[:, None]
    acc = 2.0 * (v2 - v1) / (t3 - t1)[:, None]
    acc[:, 2] *= z_weight
    out[r] = np.sqrt((acc ** 2).sum(axis=1))
    return out


def break_tracks(raw: RawTracks, threshold_mm_per_frame2: float, z_weight: float,
                 max_iterations: int = 200) -> tuple[RawTracks, int, int]:
    """Acceleration-based track breaking (eq. 32, Table 4), iterated.

    In each iteration, every segment whose largest acceleration exceeds the threshold is
    treated at its worst point w (all segments at once):

    1. a segment of 3 points is removed entirely (the points should not be linked);
    2. w at the first (last) interior point: the first (last) point is removed;
    3. otherwise the segment is split between w and whichever neighbour of w has the larger
       acceleration (a wrong link between p-1 and p makes both a[p-1] and a[p] large; a single
       outlier is cut off and then removed as case 2 in a later iteration).

    Parameters
    ----------
    raw : RawTracks
    threshold_mm_per_frame2, z_weight : float
        See `PostprocessConfig`.

    Returns
    -------
    RawTracks, int, int
        The segments (new track ids; single points left over are dropped), the number of
        points removed (including dropped single points), and the number of splits made.
    """
    raw = raw.sorted()
    n_in = len(raw)
    rows = np.arange(n_in)
    labels = raw.track_id.copy()
    next_label = int(labels.max()) + 1 if n_in else 0
    splits = 0
    for _ in range(max_iterations):
        frame, xyz = raw.frame[rows], raw.xyz_mm[rows]
        acc = accelerations(frame, xyz, labels, z_weight)
        starts, lengths, seg = _segments(labels)
        # worst row of each segment: sort by (segment, -acc), first of each segment
        order = np.lexsort((-acc, seg))
        first_of_seg = order[segment_starts(seg[order])]
        worst = first_of_seg  # row index of the largest acceleration, one per segment
        bad = acc[worst] > threshold_mm_per_frame2
        if not bad.any():
            break
        bad_seg = np.flatnonzero(bad)
        w = worst[bad_seg]
        pos = w - starts[bad_seg]
        length = lengths[bad_seg]
        remove = np.zeros(len(rows), dtype=bool)
        case1 = length == 3
        remove[np.repeat(starts[bad_seg[case1]], 3) + np.tile(np.arange(3), int(case1.sum()))] = True
        first = ~case1 & (pos == 1)
        remove[starts[bad_seg[first]]] = True
        last = ~case1 & ~first & (pos == length - 2)
        remove[starts[bad_seg[last]] + length[last] - 1] = True
        middle = ~case1 & ~first & ~last
        wm = w[middle]
        split_at = np.where(acc[wm - 1] > acc[wm + 1], wm, wm + 1)   # first row of the tail
        split_of_seg = np.full(len(starts), -1)
        new_label_of_seg = np.zeros(len(starts), dtype=np.int64)
        split_of_seg[bad_seg[middle]] = split_at
        new_label_of_seg[bad_seg[middle]] = next_label + np.arange(len(wm))
        next_label += len(wm)
        splits += len(wm)
        tail = (split_of_seg[seg] >= 0) & (np.arange(len(rows)) >= split_of_seg[seg])
        labels = np.where(tail, new_label_of_seg[seg], labels)
        rows, labels = rows[~remove], labels[~remove]
    # single points are not tracks
    starts, lengths, seg = _segments(labels)
    keep = lengths[seg] >= 2
    rows, labels = rows[keep], labels[keep]
    out = RawTracks(labels, raw.frame[rows], raw.xyz_mm[rows], raw.detection[rows]).sorted()
    return out, n_in - len(rows), splits


def _link_fits(frame: np.ndarray, xyz: np.ndarray, starts: np.ndarray,
               lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Table 5 extrapolation polynomials of each segment's end, in t = frame - end frame:
    x-y coefficients (n, 3, 2) and z coefficients (n, 3, 1), padded with zeros to degree 2."""
    n_seg = len(starts)
    window = 5
    ends = starts + lengths - 1
    offs = np.arange(-window + 1, 1)
    idx = ends[:, None] + offs[None, :]
    valid = idx >= starts[:, None]
    idx = np.maximum(idx, 0)
    t = (frame[idx] - frame[ends][:, None]).astype(np.float64)
    y = xyz[idx]
    xy = np.zeros((n_seg, 3, 2))
    z = np.zeros((n_seg, 3, 1))
    two = lengths == 2
    short = (lengths > 2) & (lengths < 5)
    long = lengths >= 5
    for mask, xy_order, z_order in ((two, 1, 0), (short, 2, 0), (long, 2, 1)):
        sel = np.flatnonzero(mask)
        if sel.size == 0:
            continue
        cxy = fit_polynomials(t[sel], y[sel, :, :2], valid[sel], xy_order)
        cz = fit_polynomials(t[sel], y[sel, :, 2:], valid[sel], z_order)
        xy[sel, : xy_order + 1] = cxy
        z[sel, : z_order + 1] = cz
    return xy, z


def link_segments(raw: RawTracks, config: PostprocessConfig) -> tuple[RawTracks, int]:
    """Join segments across gaps of 1..``link_max_gap_frames`` frames (sec. 4.3.2, Table 5).

    For every segment of two or more points, its end is extrapolated to frames end + m with the
    Table 5 polynomials: length 2: x, y linear, z the mean; length 3-4: x, y quadratic, z the
    mean; length >= 5: over the last 5 points, x, y quadratic and z linear. A later segment is a
    candidate when its first point lies within ``link_position_radius_mm * m^(1/8)`` of the
    prediction for its start frame and its first displacement within
    ``link_velocity_radius_mm_per_frame`` of the predicted velocity (both z-weighted). Each end
    takes at most one start and vice versa, chosen globally by the sum of the two normalised
    deviations; iterated until no link is made.

    Returns
    -------
    RawTracks, int
        The relabelled tracks (the earlier segment's id) and the number of links made.
    """
    raw = raw.sorted()
    labels = raw.track_id.copy()
    frame, xyz = raw.frame, raw.xyz_mm
    total_links = 0
    max_gap = config.link_max_gap_frames
    if max_gap == 0 or len(raw) == 0:
        return raw, 0
    # frames of different starts are kept apart in a 4th coordinate farther than any radius
    radius_max = config.link_position_radius_mm * max_gap ** 0.125
    frame_scale = 4.0 * radius_max + 1.0
    for _ in range(config.max_iterations):
        order = np.lexsort((frame, labels))
        labels, frame, xyz = labels[order], frame[order], xyz[order]
        raw = RawTracks(labels, frame, xyz, raw.detection[order])
        starts, lengths, _ = _segments(labels)
        linkable = np.flatnonzero(lengths >= 2)
        if linkable.size < 2:
            break
        s0, ln = starts[linkable], lengths[linkable]
        ends = s0 + ln - 1
        xy_c, z_c = _link_fits(frame, xyz, s0, ln)
        start_xyz = xyz[s0]
        start_velocity = (xyz[s0 + 1] - xyz[s0]) / (frame[s0 + 1] - frame[s0])[:, None]
        start_key = np.c_[z_weighted(start_xyz, config.link_z_weight), frame[s0] * frame_scale]
        tree = cKDTree(start_key)
        n_seg = len(linkable)
        cand_end, cand_start, cand_cost = [], [], []
        for m in range(1, max_gap + 1):
            t = np.full(n_seg, float(m))
            pxy, vxy = evaluate(xy_c, t)
            pz, vz = evaluate(z_c, t)
            predicted = np.c_[pxy, pz]
            predicted_velocity = np.c_[vxy, vz]
            radius = config.link_position_radius_mm * m ** 0.125
            key = np.c_[z_weighted(predicted, config.link_z_weight), (frame[ends] + m) * frame_scale]
            hits = tree.query_ball_point(key, radius, return_sorted=False)
            counts = np.fromiter((len(h) for h in hits), dtype=np.int64, count=n_seg)
            if counts.sum() == 0:
                continue
            e = np.repeat(np.arange(n_seg), counts)
            s = np.fromiter((j for h in hits for j in h), dtype=np.int64, count=int(counts.sum()))
            keep = e != s
            e, s = e[keep], s[keep]
            pdiff = np.linalg.norm(z_weighted(predicted[e] - start_xyz[s], config.link_z_weight), axis=1)
            vdiff = np.linalg.norm(z_weighted(predicted_velocity[e] - start_velocity[s], config.link_z_weight),
                                   axis=1)
            ok = vdiff < config.link_velocity_radius_mm_per_frame
            cand_end.append(e[ok])
            cand_start.append(s[ok])
            cand_cost.append(pdiff[ok] / radius + vdiff[ok] / config.link_velocity_radius_mm_per_frame)
        if not cand_end or sum(len(c) for c in cand_end) == 0:
            break
        e, s, cost = np.concatenate(cand_end), np.concatenate(cand_start), np.concatenate(cand_cost)
        chosen = greedy_one_to_one(e, s, cost)
        if chosen.size == 0:
            break
        # union: the later segment takes the earlier one's label; chains collapse to their root
        parent = np.arange(n_seg)
        parent[s[chosen]] = e[chosen]
        while True:
            grand = parent[parent]
            if np.array_equal(grand, parent):
                break
            parent = grand
        seg_label = labels[starts]
        new_label = seg_label.copy()
        new_label[linkable] = seg_label[linkable][parent]
        labels = new_label[_segments(labels)[2]]
        total_links += int(chosen.size)
    order = np.lexsort((frame, labels))
    return RawTracks(labels[order], frame[order], xyz[order], raw.detection[order]), total_links


def smooth_tracks(raw: RawTracks, half_window_frames: int = 10, min_track_frames: int = 5,
                  outlier_sigma: float = 0.0, window: str = "adaptive", min_half_window_frames: int = 2,
                  max_half_window_frames: int = 20) -> SmoothedTracks:
    """Moving second-order polynomial smoothing (eq. 36-38) at every frame of every track.

    At each frame t from a track's first to its last frame (frames bridged by linkage
    included), a quadratic in (frame - t) is fitted to the measured points within +-m frames;
    its value, slope and twice its curvature are position (mm), velocity (mm/frame) and
    acceleration (mm/frame^2). Near the ends the window is one-sided. Tracks with fewer than
    ``min_track_frames`` measured points are dropped. Output track ids are renumbered 0.. in
    order of first frame.

    ``window='fixed'`` (the thesis): m = ``half_window_frames`` everywhere; where fewer than 3
    points are in the window a line (2 points) or the value (1 point) is used.
    ``window='adaptive'``: m is chosen per frame and axis in [``min_half_window_frames``,
    ``max_half_window_frames``] as the window with the smallest estimated mean squared error of
    the velocity (noise variance from 4th differences of the measured points, bias from a cubic
    pilot's third-order coefficient; `plen_track.adaptive_window`), so that strongly curved
    paths get short windows and straight ones long windows; ``half_window_frames`` is unused.
    Slots where no candidate window holds 2 min + 1 points fall back to the fixed rule with
    m = ``max_half_window_frames``.

    ``outlier_sigma > 0`` (not in the thesis) refits once without the measured points whose z
    residual from the first fit exceeds that many robust standard deviations (1.4826 x median
    absolute deviation over all points); their raw values stay in ``xyz_raw_mm``. Only z is
    tested: in-plane residuals are dominated by the window's curvature bias on fast curved
    paths, not by locator errors.
    """
    raw = raw.sorted()
    starts, lengths, seg = _segments(raw.track_id)
    long_enough = lengths >= min_track_frames
    keep_rows = long_enough[seg]
    tid, frame = raw.track_id[keep_rows], raw.frame[keep_rows]
    xyz, det = raw.xyz_mm[keep_rows], raw.detection[keep_rows]
    starts, lengths, seg = _segments(tid)
    n_tracks = len(starts)
    if n_tracks == 0:
        z3, z1 = np.zeros((0, 3)), np.zeros(0, np.int64)
        return SmoothedTracks(z1, z1, z3, z3, z3, z3, z1)
    first = frame[starts]
    last = frame[starts + lengths - 1]
    span = last - first + 1
    # renumber by first frame (then old id), so ids read in time order
    rank = np.empty(n_tracks, dtype=np.int64)
    rank[np.lexsort((tid[starts], first))] = np.arange(n_tracks)
    slot_offset = np.cumsum(span) - span
    n_slots = int(span.sum())
    slot_track = np.repeat(np.arange(n_tracks), span)
    slot_frame = first[slot_track] + np.arange(n_slots) - slot_offset[slot_track]
    slot_of_row = slot_offset[seg] + (frame - first[seg])
    raw_xyz = np.full((n_slots, 3), np.nan)
    raw_xyz[slot_of_row] = xyz
    measured = np.zeros(n_slots, dtype=bool)
    measured[slot_of_row] = True
    detection = np.full(n_slots, -1, dtype=np.int64)
    detection[slot_of_row] = det
    slot_lo = slot_offset[slot_track]
    slot_hi = slot_lo + span[slot_track]

    if window not in SMOOTHING_WINDOWS:
        raise ValueError(f"smooth_tracks: window must be one of {', '.join(SMOOTHING_WINDOWS)}, got {window!r}")
    fixed_half_window = half_window_frames if window == "fixed" else max_half_window_frames
    offsets = np.arange(-fixed_half_window, fixed_half_window + 1)

    def fixed_window_fits(used: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        position = np.full((n_slots, 3), np.nan)
        velocity = np.full((n_slots, 3), np.nan)
        acceleration = np.zeros((n_slots, 3))
        chunk = max(1, 400_000 // len(offsets))
        for c0 in range(0, n_slots, chunk):
            s = np.arange(c0, min(n_slots, c0 + chunk))
            nb = s[:, None] + offsets[None, :]
            inside = (nb >= slot_lo[s, None]) & (nb < slot_hi[s, None])
            nb = np.clip(nb, 0, n_slots - 1)
            valid = inside & used[nb]
            t = np.broadcast_to(offsets.astype(np.float64), nb.shape)
            y = np.where(valid[..., None], raw_xyz[nb], 0.0)
            count = valid.sum(axis=1)
            for order, sel in ((2, count >= 3), (1, count == 2), (0, count == 1)):
                rows = np.flatnonzero(sel)
                if rows.size == 0:
                    continue
                coeffs = fit_polynomials(t[rows], y[rows], valid[rows], order)
                position[s[rows]] = coeffs[:, 0]
                velocity[s[rows]] = coeffs[:, 1] if order >= 1 else 0.0
                if order == 2:
                    acceleration[s[rows]] = 2.0 * coeffs[:, 2]
        return position, velocity, acceleration

    def windowed_fits(used: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if window == "fixed":
            return fixed_window_fits(used)
        position, velocity, acceleration, _, _ = adaptive_quadratic_fits(
            raw_xyz, used, slot_track, slot_lo, slot_hi, min_half_window_frames, max_half_window_frames)
        missing = np.isnan(position).any(axis=1)
        if missing.any():
            fallback = fixed_window_fits(used)
            for mine, theirs in zip((position, velocity, acceleration), fallback):
                mine[missing] = theirs[missing]
        return position, velocity, acceleration

    position, velocity, acceleration = windowed_fits(measured)
    if outlier_sigma > 0:
        # one pass of rejection in z, where the locator's gross errors are: points farther from
        # their own fit than outlier_sigma robust standard deviations (over all points) are
        # left out of a second fit; slots whose window would then be empty keep the first fit
        residual = (raw_xyz[:, 2] - position[:, 2])[measured]
        spread = 1.4826 * np.median(np.abs(residual - np.median(residual)))
        outlier = np.zeros(n_slots, dtype=bool)
        outlier[measured] = np.abs(residual) > outlier_sigma * max(spread, 1e-12)
        if outlier.any():
            refit = windowed_fits(measured & ~outlier)
            ok = np.isfinite(refit[0][:, 0])
            position[ok], velocity[ok], acceleration[ok] = refit[0][ok], refit[1][ok], refit[2][ok]
    return SmoothedTracks(track_id=rank[slot_track], frame=slot_frame.astype(np.int64), xyz_mm=position,
                          xyz_raw_mm=raw_xyz, velocity_mm_per_frame=velocity,
                          acceleration_mm_per_frame2=acceleration, detection=detection)


def postprocess(raw: RawTracks, config: PostprocessConfig | None = None) -> tuple[SmoothedTracks, PostprocessStats]:
    """Break, link and smooth raw tracks (the whole of sec. 4.3); returns tracks and counts."""
    config = config or PostprocessConfig()
    broken, removed, splits = break_tracks(raw, config.acceleration_threshold_mm_per_frame2,
                                           config.acceleration_z_weight, config.max_iterations)
    linked, links = link_segments(broken, config)
    smoothed = smooth_tracks(linked, config.smoothing_half_window_frames, config.min_track_frames,
                             config.smoothing_outlier_sigma, config.smoothing_window,
                             config.smoothing_min_half_window_frames, config.smoothing_max_half_window_frames)
    n_linked_tracks = len(segment_starts(linked.track_id))
    n_out = len(segment_starts(smoothed.track_id))
    stats = PostprocessStats(points_in=len(raw), points_removed_by_breaking=removed, splits=splits, links=links,
                             tracks_out=n_out, tracks_dropped_short=n_linked_tracks - n_out,
                             points_out=len(smoothed), bridged_points=int((smoothed.detection < 0).sum()))
    return smoothed, stats
