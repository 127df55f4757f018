"""Streaming 3-D particle tracker (thesis ch. 4.1-4.2), one frame in, one result out.

Per frame, in this order (sec. 4.2, last paragraph):

1. **Prediction** (eq. 30-31). Every track with at least ``min_frames_for_prediction`` measured
   points gets a least-squares polynomial (``fit_order``, over its last ``fit_points_max``
   measured points) per coordinate, evaluated at the new frame ``t + m`` where m is the number
   of frames since its last measured point (1..``max_prediction_frames``, i.e. gaps bridged).
   The nearest particle within ``prediction_radius_mm`` under the z-weighted distance is a
   candidate; the fits of all tracks are one batched solve, candidates come from one cKDTree
   query, and two tracks wanting one particle are resolved globally by distance
   (`plen_track.matching.greedy_one_to_one`).
2. **Neighbourhood two-frame initialisation** (eq. 24-28) between the open ends of the
   previous frame (unlinked particles, tentative tracks, and predicted tracks whose prediction
   just failed) and the particles still free: for every candidate displacement within
   ``search_radius_mm``, count the previous-frame neighbours (within
   ``neighbourhood_radius_mm``) that the same displacement carries onto some particle of the
   new frame within ``trust_radius_mm``; the displacement with most such neighbours wins.
3. **Nearest neighbour** (eq. 29) within ``search_radius_mm`` for whatever is left.

The z weighting (A_z) multiplies z differences in steps 1-3 (and in r_q of step 2) so that the
acceptance regions are ellipsoids elongated along z, where the locator is ~20x noisier.

Time is counted in frames: velocities are mm/frame, accelerations mm/frame^2. Callers that
know the frame period convert (the node does, for its SI messages).
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from typing import Callable, Iterable

import numpy as np
from scipy.spatial import cKDTree

from plen_track.matching import greedy_one_to_one, z_weighted
from plen_track.polyfit import evaluate, fit_polynomials
from plen_track.tables import RawTracks


class TrackState(IntEnum):
    """Track states; the values are those of plen_msgs/Track STATE_*."""

    TENTATIVE = 0   # from two-frame initialisation, fewer than min_frames_for_prediction points
    PREDICTED = 1   # continued by polynomial prediction, measured in this frame
    COASTING = 2    # predicted track without a particle in this frame; may still be bridged
    ENDED = 3       # finished in this frame


class LinkMethod(IntEnum):
    """How a link of a `FrameResult` was made."""

    PREDICTION = 0
    NEIGHBOURHOOD = 1
    NEAREST_NEIGHBOUR = 2


@dataclass(frozen=True)
class TrackerConfig:
    """Parameters of `Tracker`. Lengths in mm, time in frames.

    Defaults follow the thesis's ETC settings (Appendix C.2, ``A_RUN_JH_Plen_PTV``, "particle
    tracking (units of mm)"), which were chosen for ~6 mm particle spacing and ~0.5 mm/frame
    motion: scale the radii to the particle spacing and motion of an experiment.

    Attributes
    ----------
    search_radius_mm : float
        r_T of eq. 25/29: largest z-weighted displacement a two-frame link may have.
        C.2 ``search = 1.2`` (B.1, refocusing: 2).
    neighbourhood_radius_mm : float
        r_n of eq. 24, plain 3-D distance. C.2 ``neighbor = 3`` (B.1: 20).
    trust_radius_mm : float
        r_q of eq. 28 (quasi-rigidity radius), z-weighted. C.2/B.1 ``quasi = .3``.
    prediction_radius_mm : float
        r_p of eq. 31, z-weighted. C.2/B.1 ``range = 1``.
    z_weight : float
        A_z: factor on z differences in all distances above (dimensionless, > 0). The thesis's
        refocusing setting ``zdt = 0.05`` (B.1, applied to dz in E.1) equals 1/20, the ratio of
        in-plane to out-of-plane uncertainty measured in ch. 5 (Table 7: "roughly 20 times");
        its ETC setting was 0.4.
    fit_points_max : int
        Most recent measured points per prediction fit; sec. 4.2 "typically, up to 10".
    fit_order : int
        Degree of the prediction polynomial; sec. 4.2 "second-order polynomial" (eq. 30).
    min_frames_for_prediction : int
        Measured points after which a track is continued by prediction; sec. 4.1 "tracked
        continuously through 4 frames".
    max_prediction_frames : int
        Largest m in the search at t+m (sec. 4.2 "typically m = 1, 2, 3"; E.3 ``ap = 3``): a
        predicted track without a particle for this many frames ends.
    min_neighbour_matches : int
        Neighbours that must confirm a displacement (eq. 28) for the neighbourhood method to
        accept it; otherwise nearest neighbour (eq. 29) decides. E.1 accepts any count > 0.
    continue_failed_predictions : bool
        Let a predicted track whose prediction found nothing be continued by the two-frame
        methods in the same frame (E.3 leaves its particle in the two-frame set, E.2 then
        extends the track).
    """

    search_radius_mm: float = 1.2
    neighbourhood_radius_mm: float = 3.0
    trust_radius_mm: float = 0.3
    prediction_radius_mm: float = 1.0
    z_weight: float = 0.05
    fit_points_max: int = 10
    fit_order: int = 2
    min_frames_for_prediction: int = 4
    max_prediction_frames: int = 3
    min_neighbour_matches: int = 1
    continue_failed_predictions: bool = True

    def __post_init__(self):
        for name in ("search_radius_mm", "neighbourhood_radius_mm", "trust_radius_mm",
                     "prediction_radius_mm", "z_weight"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"TrackerConfig.{name} must be a finite number > 0, got {value!r}")
        if not 1 <= self.fit_order <= 3:
            raise ValueError(f"TrackerConfig.fit_order must be 1..3, got {self.fit_order}")
        if self.min_frames_for_prediction < max(2, self.fit_order + 1):
            raise ValueError("TrackerConfig.min_frames_for_prediction must be >= max(2, fit_order + 1), "
                             f"got {self.min_frames_for_prediction}")
        if self.fit_points_max < self.min_frames_for_prediction:
            raise ValueError("TrackerConfig.fit_points_max must be >= min_frames_for_prediction, "
                             f"got {self.fit_points_max}")
        if self.max_prediction_frames < 1:
            raise ValueError(f"TrackerConfig.max_prediction_frames must be >= 1, got {self.max_prediction_frames}")
        if self.min_neighbour_matches < 1:
            raise ValueError(f"TrackerConfig.min_neighbour_matches must be >= 1, got {self.min_neighbour_matches}")


@dataclass(frozen=True)
class FrameLinks:
    """Links made in one frame: the particle ``to_particle`` of this frame joined track
    ``track_id``, whose previous measured point is particle ``from_particle`` of frame
    ``from_frame`` (for a new track: its first point, in the previous frame)."""

    track_id: np.ndarray       # (K,) int64
    from_frame: np.ndarray     # (K,) int64
    from_particle: np.ndarray  # (K,) int64, index in that frame's positions
    to_particle: np.ndarray    # (K,) int64, index in this frame's positions
    method: np.ndarray         # (K,) int8, LinkMethod

    def __len__(self) -> int:
        return len(self.track_id)


@dataclass(frozen=True)
class FrameResult:
    """What `Tracker.next_frame` returns for one frame.

    Track arrays have one row per track that is active after this frame, plus the tracks that
    ended in it (state ENDED, reported once). Positions in mm (latest measurement; the
    prediction while coasting; the last measurement for ENDED), velocity in mm/frame and
    acceleration in mm/frame^2 from the rolling polynomial at this frame (at the last measured
    frame for ENDED).
    """

    frame_index: int
    stamp_ns: int
    links: FrameLinks
    particle_track_id: np.ndarray            # (N,) int64, track of each particle of the frame, -1 if none
    track_id: np.ndarray                     # (M,) int64
    position_mm: np.ndarray                  # (M, 3)
    velocity_mm_per_frame: np.ndarray        # (M, 3)
    acceleration_mm_per_frame2: np.ndarray   # (M, 3)
    n_frames: np.ndarray                     # (M,) measured points so far
    first_stamp_ns: np.ndarray               # (M,) int64
    state: np.ndarray                        # (M,) uint8, TrackState


def _empty_links() -> FrameLinks:
    z = np.zeros(0, dtype=np.int64)
    return FrameLinks(z, z, z, z, np.zeros(0, dtype=np.int8))


class Tracker:
    """Streaming tracker: feed frames in time order with `next_frame`, like trackpy's
    ``Linker.next_level``; all state lives in the object.

    Parameters
    ----------
    config : TrackerConfig
    """

    def __init__(self, config: TrackerConfig | None = None):
        self.config = config or TrackerConfig()
        cfg = self.config
        self._history = cfg.fit_points_max
        self._n = 0
        cap = 64
        self._ids = np.zeros(cap, np.int64)
        self._hist_xyz = np.zeros((cap, self._history, 3))
        self._hist_frame = np.zeros((cap, self._history), np.int64)
        self._n_measured = np.zeros(cap, np.int64)
        self._last_frame = np.zeros(cap, np.int64)
        self._last_particle = np.zeros(cap, np.int64)
        self._first_stamp = np.zeros(cap, np.int64)
        self._next_id = 0
        self._frame: int | None = None
        self._prev_xyz = np.zeros((0, 3))
        self._prev_owner = np.zeros(0, np.int64)
        self._prev_tree: cKDTree | None = None
        self._prev_stamp = 0

    def reconfigure(self, config: TrackerConfig) -> None:
        """Use new parameters from the next frame on (tracks are kept). ``fit_points_max`` sizes
        the stored history and cannot change; raises ValueError if it does."""
        if config.fit_points_max != self._history:
            raise ValueError("fit_points_max cannot change while tracking "
                             f"({self._history} -> {config.fit_points_max})")
        self.config = config

    @property
    def frame_index(self) -> int | None:
        """Index of the last frame processed (None before the first)."""
        return self._frame

    @property
    def n_tracks(self) -> int:
        """Tracks currently held (tentative, predicted and coasting)."""
        return self._n

    # ------------------------------------------------------------------ storage
    def _grow(self, extra: int) -> None:
        need = self._n + extra
        cap = len(self._ids)
        if need <= cap:
            return
        new_cap = max(need, 2 * cap)
        for name in ("_ids", "_hist_xyz", "_hist_frame", "_n_measured", "_last_frame",
                     "_last_particle", "_first_stamp"):
            old = getattr(self, name)
            new = np.zeros((new_cap,) + old.shape[1:], dtype=old.dtype)
            new[:cap] = old
            setattr(self, name, new)

    def _append_points(self, rows: np.ndarray, xyz: np.ndarray, frame: int, particles: np.ndarray) -> None:
        slot = self._n_measured[rows] % self._history
        self._hist_xyz[rows, slot] = xyz
        self._hist_frame[rows, slot] = frame
        self._n_measured[rows] += 1
        self._last_frame[rows] = frame
        self._last_particle[rows] = particles

    def _fit(self, rows: np.ndarray, frame: int, order: int) -> np.ndarray:
        """Polynomial coefficients (len(rows), order+1, 3) in t = frame_index - ``frame``."""
        n_valid = np.minimum(self._n_measured[rows], self._history)
        valid = np.arange(self._history)[None, :] < n_valid[:, None]
        t = (self._hist_frame[rows] - frame).astype(np.float64)
        return fit_polynomials(t, self._hist_xyz[rows], valid, order)

    # ------------------------------------------------------------------ the frame step
    def next_frame(self, xyz_mm: np.ndarray, stamp_ns: int, frame_index: int | None = None) -> FrameResult:
        """Track one frame.

        Parameters
        ----------
        xyz_mm : (N, 3) array
            Particle positions [x, y, z] in mm (camera optical frame); finite values only
            (drop NaN rows before, and count them). N may be 0.
        stamp_ns : int
            Acquisition stamp, integer ns.
        frame_index : int, optional
            Index of this frame; default: previous + 1 (0 for the first). Pass it to tell the
            tracker that frames were lost: a jump of k means k - 1 frames without data.

        Returns
        -------
        FrameResult
        """
        cfg = self.config
        xyz = np.array(xyz_mm, dtype=np.float64)      # a copy: kept as the previous frame
        if xyz.size == 0:
            xyz = np.zeros((0, 3))
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise ValueError(f"positions must have shape (N, 3), got {np.shape(xyz_mm)}")
        if not np.isfinite(xyz).all():
            raise ValueError("positions contain NaN or inf; drop those rows before tracking")
        if frame_index is None:
            frame_index = 0 if self._frame is None else self._frame + 1
        frame = int(frame_index)
        if self._frame is not None and frame <= self._frame:
            raise ValueError(f"frame_index {frame} is not after the previous frame {self._frame}")

        n_particles = len(xyz)
        xyz_w = z_weighted(xyz, cfg.z_weight)
        tree_w = cKDTree(xyz_w) if n_particles else None
        owner = np.full(n_particles, -1, dtype=np.int64)          # track row of each new particle
        n = self._n
        matched = np.zeros(n, dtype=bool)
        links_rows, links_from_frame, links_from_particle, links_to, links_method = [], [], [], [], []

        # 1. prediction (eq. 30-31), all tracks in one batched fit
        since = frame - self._last_frame[:n]
        predicting = np.flatnonzero((self._n_measured[:n] >= cfg.min_frames_for_prediction)
                                    & (since <= cfg.max_prediction_frames))
        if predicting.size and n_particles:
            predicted = self._fit(predicting, frame, cfg.fit_order)[:, 0]
            k = min(3, n_particles)
            dist, idx = tree_w.query(z_weighted(predicted, cfg.z_weight), k=k,
                                     distance_upper_bound=cfg.prediction_radius_mm)
            dist, idx = dist.reshape(len(predicting), k), idx.reshape(len(predicting), k)
            found = np.isfinite(dist)
            cand_track = np.broadcast_to(np.arange(len(predicting))[:, None], dist.shape)[found]
            chosen = greedy_one_to_one(cand_track, idx[found], dist[found])
            rows, particles = predicting[cand_track[chosen]], idx[found][chosen]
            owner[particles] = rows
            matched[rows] = True
            links_rows.append(rows)
            links_from_frame.append(self._last_frame[rows].copy())
            links_from_particle.append(self._last_particle[rows].copy())
            links_to.append(particles)
            links_method.append(np.full(len(rows), LinkMethod.PREDICTION, np.int8))
            self._append_points(rows, xyz[particles], frame, particles)

        # 2.-3. two-frame methods between the previous frame's open ends and the free particles
        new_rows = np.zeros(0, dtype=np.int64)
        if self._frame is not None and frame - self._frame == 1 and n_particles and len(self._prev_xyz):
            prev_owner = self._prev_owner
            tentative = self._n_measured[:n] < cfg.min_frames_for_prediction
            open_owned = ~matched & (tentative | cfg.continue_failed_predictions)
            is_open = prev_owner < 0
            is_open[~is_open] = open_owned[prev_owner[~is_open]]
            open_prev = np.flatnonzero(is_open)
            free_new = np.flatnonzero(owner < 0)
            if open_prev.size and free_new.size:
                a, b, method = self._two_frame(open_prev, xyz, xyz_w, tree_w, free_new)
                if a.size:
                    a_owner = prev_owner[a]
                    extend = a_owner >= 0
                    rows = a_owner[extend]
                    matched[rows] = True
                    owner[b[extend]] = rows
                    links_rows.append(rows)
                    links_from_frame.append(self._last_frame[rows].copy())
                    links_from_particle.append(self._last_particle[rows].copy())
                    links_to.append(b[extend])
                    links_method.append(method[extend])
                    self._append_points(rows, xyz[b[extend]], frame, b[extend])
                    # new tracks: first point in the previous frame, second in this one
                    starts = ~extend
                    n_new = int(starts.sum())
                    self._grow(n_new)
                    new_rows = np.arange(self._n, self._n + n_new)
                    self._ids[new_rows] = self._next_id + np.arange(n_new)
                    self._next_id += n_new
                    self._n_measured[new_rows] = 0
                    self._first_stamp[new_rows] = self._prev_stamp
                    self._append_points(new_rows, self._prev_xyz[a[starts]], self._frame, a[starts])
                    self._append_points(new_rows, xyz[b[starts]], frame, b[starts])
                    self._n += n_new
                    owner[b[starts]] = new_rows
                    links_rows.append(new_rows)
                    links_from_frame.append(np.full(n_new, self._frame, np.int64))
                    links_from_particle.append(a[starts])
                    links_to.append(b[starts])
                    links_method.append(method[starts])

        # states after this frame
        n = self._n
        matched = np.r_[matched, np.ones(n - len(matched), dtype=bool)]
        since = frame - self._last_frame[:n]
        long_enough = self._n_measured[:n] >= cfg.min_frames_for_prediction
        state = np.where(long_enough, TrackState.PREDICTED, TrackState.TENTATIVE).astype(np.uint8)
        coasting = ~matched & long_enough & (since < cfg.max_prediction_frames)
        state[coasting] = TrackState.COASTING
        state[~matched & ~coasting] = TrackState.ENDED

        # kinematics from a rolling quadratic (a line for two-point tracks)
        position = np.zeros((n, 3))
        velocity = np.zeros((n, 3))
        acceleration = np.zeros((n, 3))
        t_eval = np.where(state == TrackState.ENDED, self._last_frame[:n] - frame, 0).astype(np.float64)
        for order, rows in ((1, np.flatnonzero(self._n_measured[:n] == 2)),
                            (2, np.flatnonzero(self._n_measured[:n] >= 3))):
            if rows.size == 0:
                continue
            coeffs = self._fit(rows, frame, order)
            value, slope = evaluate(coeffs, t_eval[rows])
            position[rows] = value
            velocity[rows] = slope
            if order == 2:
                acceleration[rows] = 2.0 * coeffs[:, 2]
        measured_now = matched | (state == TrackState.ENDED)
        last_slot = (self._n_measured[:n] - 1) % self._history
        position[measured_now] = self._hist_xyz[np.arange(n), last_slot][measured_now]

        if links_rows:
            rows = np.concatenate(links_rows)
            links = FrameLinks(self._ids[rows].copy(), np.concatenate(links_from_frame),
                               np.concatenate(links_from_particle), np.concatenate(links_to),
                               np.concatenate(links_method).astype(np.int8))
        else:
            links = _empty_links()
        particle_track_id = np.where(owner >= 0, self._ids[:n][owner], -1) if n else np.full(n_particles, -1)
        result = FrameResult(
            frame_index=frame, stamp_ns=int(stamp_ns), links=links, particle_track_id=particle_track_id,
            track_id=self._ids[:n].copy(), position_mm=position, velocity_mm_per_frame=velocity,
            acceleration_mm_per_frame2=acceleration, n_frames=self._n_measured[:n].copy(),
            first_stamp_ns=self._first_stamp[:n].copy(), state=state)

        # drop ended tracks; this frame becomes the previous one
        keep = state != TrackState.ENDED
        remap = np.full(n + 1, -1, dtype=np.int64)   # remap[-1] == -1 for particles without track
        remap[:n][keep] = np.arange(int(keep.sum()))
        for name in ("_ids", "_hist_xyz", "_hist_frame", "_n_measured", "_last_frame",
                     "_last_particle", "_first_stamp"):
            arr = getattr(self, name)
            arr[: int(keep.sum())] = arr[:n][keep]
        self._n = int(keep.sum())
        self._prev_owner = remap[owner]
        self._prev_xyz = xyz
        self._prev_tree = None
        self._prev_stamp = int(stamp_ns)
        self._frame = frame
        return result

    def _two_frame(self, open_prev: np.ndarray, xyz: np.ndarray, xyz_w: np.ndarray, tree_w: cKDTree,
                   free_new: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Neighbourhood (eq. 24-28) then nearest-neighbour (eq. 29) links.

        Returns indices into the previous frame, into this frame, and the LinkMethod of each.
        """
        cfg = self.config
        prev = self._prev_xyz
        a_xyz = prev[open_prev]
        a_tree_w = cKDTree(z_weighted(a_xyz, cfg.z_weight))
        b_tree_w = cKDTree(xyz_w[free_new])
        cand = a_tree_w.sparse_distance_matrix(b_tree_w, cfg.search_radius_mm, output_type="ndarray")
        ci, cj, cd = cand["i"].astype(np.int64), cand["j"].astype(np.int64), cand["v"]
        empty = np.zeros(0, dtype=np.int64)
        if ci.size == 0:
            return empty, empty, np.zeros(0, np.int8)

        # eq. 24: neighbours of each open end among all previous-frame particles (plain 3-D)
        if self._prev_tree is None:
            self._prev_tree = cKDTree(prev)
        nbr = cKDTree(a_xyz).sparse_distance_matrix(self._prev_tree, cfg.neighbourhood_radius_mm,
                                                    output_type="ndarray")
        ni, nk = nbr["i"].astype(np.int64), nbr["j"].astype(np.int64)
        not_self = nk != open_prev[ni]
        ni, nk = ni[not_self], nk[not_self]
        order = np.argsort(ni, kind="stable")
        ni, nk = ni[order], nk[order]
        n_count = np.bincount(ni, minlength=len(open_prev))
        n_start = np.cumsum(n_count) - n_count

        # eq. 26-28: carry every candidate displacement onto the neighbours, count confirmations
        per_cand = n_count[ci]
        total = int(per_cand.sum())
        hits = np.zeros(len(ci))
        residual_sum = np.zeros(len(ci))
        if total:
            rep = np.repeat(np.arange(len(ci)), per_cand)
            within = np.arange(total) - np.repeat(np.cumsum(per_cand) - per_cand, per_cand)
            neighbour = nk[n_start[ci][rep] + within]
            displacement = xyz[free_new[cj]] - a_xyz[ci]
            carried = prev[neighbour] + displacement[rep]
            d, _ = tree_w.query(z_weighted(carried, cfg.z_weight), k=1,
                                distance_upper_bound=cfg.trust_radius_mm)
            hit = np.isfinite(d)
            hits = np.bincount(rep, weights=hit, minlength=len(ci))
            residual_sum = np.bincount(rep[hit], weights=d[hit], minlength=len(ci))
        confirmed = np.flatnonzero(hits >= cfg.min_neighbour_matches)
        # most confirmations first; among equals, the smaller mean residual (< r_q, so the
        # fraction added below stays < 0.5 and never outweighs one confirmation)
        mean_residual = residual_sum[confirmed] / hits[confirmed]
        cost = -hits[confirmed] + mean_residual / (2.0 * cfg.trust_radius_mm)
        chosen = confirmed[greedy_one_to_one(ci[confirmed], cj[confirmed], cost)]

        # eq. 29: nearest neighbour among the pairs whose both ends are still free
        a_used = np.zeros(len(open_prev), dtype=bool)
        a_used[ci[chosen]] = True
        b_used = np.zeros(len(free_new), dtype=bool)
        b_used[cj[chosen]] = True
        rest = np.flatnonzero(~a_used[ci] & ~b_used[cj])
        nearest = rest[greedy_one_to_one(ci[rest], cj[rest], cd[rest])]

        pairs = np.r_[chosen, nearest]
        method = np.r_[np.full(len(chosen), LinkMethod.NEIGHBOURHOOD, np.int8),
                       np.full(len(nearest), LinkMethod.NEAREST_NEIGHBOUR, np.int8)]
        return open_prev[ci[pairs]], free_new[cj[pairs]], method


def track_table(frame: np.ndarray, xyz_mm: np.ndarray, config: TrackerConfig | None = None,
                stamp_ns: np.ndarray | None = None,
                progress: Callable[[Iterable], Iterable] | None = None) -> RawTracks:
    """Run `Tracker` over a whole particle table (the offline chain's first step).

    Parameters
    ----------
    frame : (P,) int
        Frame index of each particle (any order; frames without particles may be absent and
        are tracked as empty frames).
    xyz_mm : (P, 3) float
        Finite positions in mm.
    config : TrackerConfig, optional
    stamp_ns : (P,) int, optional
        Acquisition stamps (only carried into ``first_stamp_ns``); default 0.
    progress : callable, optional
        Wraps the iterable of frames (e.g. ``tqdm``).

    Returns
    -------
    RawTracks
        Every particle that ended on a track of two or more points; ``detection`` is its row
        in the input.
    """
    frame = np.asarray(frame, dtype=np.int64)
    xyz_mm = np.asarray(xyz_mm, dtype=np.float64)
    if len(frame) == 0:
        return RawTracks.empty()
    order = np.argsort(frame, kind="stable")
    frames_sorted = frame[order]
    first, last = int(frames_sorted[0]), int(frames_sorted[-1])
    bounds = np.searchsorted(frames_sorted, np.arange(first, last + 2))
    stamps = np.zeros(len(frame), np.int64) if stamp_ns is None else np.asarray(stamp_ns, np.int64)
    tracker = Tracker(config)
    track_of = np.full(len(frame), -1, dtype=np.int64)
    frames_iter: Iterable[int] = range(first, last + 1)
    if progress is not None:
        frames_iter = progress(frames_iter)
    prev_rows = np.zeros(0, dtype=np.int64)
    for f in frames_iter:
        rows = order[bounds[f - first]: bounds[f - first + 1]]
        stamp = int(stamps[rows[0]]) if rows.size else 0
        result = tracker.next_frame(xyz_mm[rows], stamp, f)
        links = result.links
        track_of[rows] = result.particle_track_id
        starts = links.from_frame == f - 1
        if starts.any():   # first points of new tracks (and re-stated previous points)
            track_of[prev_rows[links.from_particle[starts]]] = links.track_id[starts]
        prev_rows = rows
    on_track = np.flatnonzero(track_of >= 0)
    return RawTracks(track_of[on_track], frame[on_track], xyz_mm[on_track], on_track).sorted()
