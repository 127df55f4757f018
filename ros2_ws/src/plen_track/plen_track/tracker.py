"""Streaming 3-D particle tracker (thesis ch. 4.1-4.2), one frame in, one result out.

Per frame, in this order (sec. 4.2, last paragraph), each a method of `Tracker` over one
`plen_track.track_store.TrackStore`:

1. **Prediction** (`Tracker._predict`, eq. 30-31). Every track with at least
   ``min_frames_for_prediction`` measured points gets a least-squares polynomial (``fit_order``,
   over its newest ``prediction_points`` measured points) per coordinate, evaluated at the new
   frame ``t + m`` where m is the number of frames since its last measured point
   (1..``max_prediction_frames``, i.e. gaps bridged); tentative tracks (2-3 points) follow with
   their straight line, or their parabola where three points bend beyond the noise. The nearest
   particles within the prediction radius under the z-weighted distance are candidates, two
   tracks wanting one particle are resolved globally by distance
   (`plen_track.matching.greedy_one_to_one`). The radius follows the prediction error the flow
   gives: ``prediction_radius_residuals`` times the last frame's median residual, within
   [``trust_radius_mm``, ``prediction_radius_mm``].
2. **Two-frame initialisation** (`Tracker._initialise`, eq. 24-29 generalised,
   `plen_track.initialisation`) between the open ends of the previous frame (unlinked
   particles, tentative tracks, and predicted tracks whose prediction just failed) and the
   particles still free: the local displacement is taken from the tracks linked into this
   frame nearby (an affine fit), the partner searched around it; where no track is near, a
   vote over bounded candidate lists (eq. 24-28 within about one mean spacing) seeds links the
   field then grows from; where no track was ever near, the thesis's vote within
   ``search_radius_mm`` and nearest neighbour (eq. 29) as before.
3. **New tracks** (`Tracker._join`): a two-frame link of a particle without a track opens one
   with its first point in the previous frame.
4. **Kinematics** (`Tracker._result`): states, and position, velocity and acceleration from a
   rolling quadratic over the newest ``fit_points_max`` points (a line for two-point tracks).

The z weighting (A_z) multiplies z differences wherever a measurement is compared with a
prediction, so that the acceptance regions are ellipsoids elongated along z, where the locator
is ~20x noisier; a radius that bounds a displacement (the cold vote's) is plain 3-D. The
tracker measures the mean particle spacing of every frame and reports the displacement-to-
spacing ratio it met (`FrameResult.displacement_to_spacing`, a RuntimeWarning once above
``warn_displacement_spacings``).

Time is counted in frames: velocities are mm/frame, accelerations mm/frame^2. Callers that
know the frame period convert (the node does, for its SI messages).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np
from scipy.spatial import cKDTree

from plen_locate.settings import check_settings, setting
from plen_track.frame_result import FrameResult, LinkMethod, TrackState
from plen_track.initialisation import (
    FramePoints,
    field_estimate,
    mean_spacing_mm,
    neighbourhood_vote,
    predicted_links,
)
from plen_track.matching import greedy_one_to_one, quantile, z_weighted
from plen_track.step_kernels import (
    LinkBuffer,
    field_round_kernel,
    join_kernel,
    predict_kernel,
    result_kernel,
    step_quantile_kernel,
    vote_round_kernel,
)
from plen_track.tables import RawTracks
from plen_track.track_store import TrackStore


@dataclass(frozen=True)
class TrackerConfig:
    """Parameters of `Tracker`, each declared once. Lengths in mm, time in frames.

    The radii follow the thesis's ETC settings (Appendix C.2, ``A_RUN_JH_Plen_PTV``, "particle
    tracking (units of mm)"), chosen for ~6 mm particle spacing and ~0.5 mm/frame motion; the
    two-frame search no longer depends on them bounding the displacement (it is estimated from
    tracked neighbours and bounded in mean spacings measured per frame), so the same defaults
    serve 0.05 to ~4 mm/frame and up to 4000 particles per frame (bench_tracker). The comments
    give the thesis's values.
    """

    # C.2 search = 1.2 (B.1, refocusing: 2)
    search_radius_mm: float = setting(1.2, "r_T (eq. 25/29): largest z-weighted two-frame displacement.",
                                      minimum=1e-6, maximum=1e4)
    # C.2 neighbor = 3 (B.1: 20)
    neighbourhood_radius_mm: float = setting(3.0, "r_n (eq. 24): neighbourhood of the two-frame vote (plain 3-D "
                                             "distance).", minimum=1e-6, maximum=1e4)
    # quasi-rigidity radius; C.2/B.1 quasi = .3
    trust_radius_mm: float = setting(0.3, "r_q (eq. 28): z-weighted tolerance of a neighbour's carried position.",
                                     minimum=1e-6, maximum=1e4)
    # C.2/B.1 range = 1
    prediction_radius_mm: float = setting(1.0, "r_p (eq. 31): z-weighted acceptance radius around the polynomial "
                                          "prediction.", minimum=1e-6, maximum=1e4)
    # the thesis's refocusing setting zdt = 0.05 (B.1, applied to dz in E.1) equals 1/20, the ratio of in-plane to
    # out-of-plane uncertainty measured in ch. 5 (Table 7: "roughly 20 times"); its ETC setting was 0.4
    z_weight: float = setting(0.05, "A_z: factor on z differences in all distances (z noise is ~20x the in-plane "
                              "noise).", minimum=1e-6, maximum=100.0)
    # sec. 4.2 "typically, up to 10"
    fit_points_max: int = setting(10, "Most recent points per prediction fit.", minimum=2, maximum=1000,
                                  read_only=True)
    # sec. 4.2 "second-order polynomial" (eq. 30)
    fit_order: int = setting(2, "Degree of the prediction polynomial.", minimum=1, maximum=3)
    # sec. 4.1 "tracked continuously through 4 frames"
    min_frames_for_prediction: int = setting(4, "Measured points after which a track is continued by prediction.",
                                             minimum=2, maximum=1000)
    # sec. 4.2 "typically m = 1, 2, 3"; E.3 ap = 3
    max_prediction_frames: int = setting(3, "Largest m in the search at t+m; a predicted track unmatched this long "
                                         "ends.", minimum=1, maximum=100)
    # the neighbourhood method (eq. 28) accepts with this many, else nearest neighbour (eq. 29); E.1 accepts any > 0
    min_neighbour_matches: int = setting(1, "Neighbours that must confirm a two-frame displacement, else nearest "
                                         "neighbour decides.", minimum=1, maximum=100000)
    # E.3 leaves its particle in the two-frame set, E.2 then extends the track
    continue_failed_predictions: bool = setting(True, "Let the two-frame methods continue a predicted track whose "
                                                "prediction found nothing.")
    # a quadratic over fewer points follows a path whose curvature changes (turbulence, a vortex core)
    prediction_points: int = setting(5, "Newest measured points in a prediction fit (min_frames_for_prediction .. "
                                     "fit_points_max).", minimum=2, maximum=1000)
    prediction_radius_residuals: float = setting(4.0, "Prediction radius used: this many times the median "
                                                 "z-weighted residual of the last frame's prediction links, within "
                                                 "[trust_radius_mm, prediction_radius_mm].", minimum=0.0,
                                                 exclusive_minimum=True, maximum=1000.0)
    # a start is confirmed by where it leads, the idea of Ouellette et al. 2006's multi-frame estimate
    predict_tentative: bool = setting(True, "Continue tracks of 2 .. min_frames_for_prediction - 1 points along "
                                      "their straight line within prediction_radius_mm before the two-frame methods.")
    field_neighbours: int = setting(8, "Most tracks (nearest first) whose displacements estimate an open end's "
                                    "displacement (local affine field).", minimum=1, maximum=1000)
    field_min_neighbours: int = setting(3, "Fewest such tracks for a field estimate.", minimum=1, maximum=1000)
    field_radius_spacings: float = setting(2.5, "Those tracks lie within this many mean particle spacings "
                                           "(measured per frame).", minimum=0.0, exclusive_minimum=True,
                                           maximum=100.0)
    # where the tracks scatter more than this about their affine field, the field is no guide (a vortex core)
    field_max_radius_mm: float = setting(0.8, "Largest z-weighted search radius around the field's prediction "
                                         "(three times the tracks' scatter about it, at least trust_radius_mm).",
                                         minimum=0.0, exclusive_minimum=True, maximum=1e4)
    cold_search_spacings: float = setting(1.2, "Where no track is near: search radius of the bounded neighbourhood "
                                          "vote in mean particle spacings (at least search_radius_mm).", minimum=0.0,
                                          exclusive_minimum=True, maximum=100.0)
    # a chance coincidence of one neighbour is common in dense frames; several are not
    cold_min_matches: int = setting(3, "Confirmations that vote needs (at least min_neighbour_matches).",
                                    minimum=1, maximum=1000)
    max_candidates: int = setting(8, "Most candidates per end in the two-frame methods (cost stays linear in "
                                  "the particles whatever the density).", minimum=1, maximum=1000)
    max_neighbours: int = setting(8, "Most neighbours per end in the two-frame methods.", minimum=1, maximum=1000)
    growth_rounds: int = setting(2, "Rounds of field links and vote seeds: each round's links are the next one's "
                                 "tracked neighbours.", minimum=1, maximum=100)
    warn_displacement_spacings: float = setting(1.0, "Warn once when the 95th percentile of a frame's link "
                                                "displacements exceeds this many mean particle spacings.",
                                                minimum=0.0, exclusive_minimum=True, maximum=100.0)

    def __post_init__(self):
        check_settings(self)
        if self.min_frames_for_prediction < max(2, self.fit_order + 1):
            raise ValueError("TrackerConfig.min_frames_for_prediction must be >= max(2, fit_order + 1), "
                             f"got {self.min_frames_for_prediction}")
        if self.fit_points_max < self.min_frames_for_prediction:
            raise ValueError("TrackerConfig.fit_points_max must be >= min_frames_for_prediction, "
                             f"got {self.fit_points_max}")
        if not self.min_frames_for_prediction <= self.prediction_points <= self.fit_points_max:
            raise ValueError("TrackerConfig.prediction_points must be within [min_frames_for_prediction, "
                             f"fit_points_max], got {self.prediction_points}")


_MIN_RESIDUALS = 20


@dataclass
class _Frame:
    """The frame being tracked: its particles and who owns them so far."""

    index: int
    xyz: np.ndarray            # (N, 3) mm
    points_w: FramePoints      # the z-weighted positions and their search structures
    points: FramePoints        # the positions and their search structures
    owner: np.ndarray          # (N,) track row of each particle, -1 while free
    links: LinkBuffer          # (a track row is measured in this frame where its last_frame is this index)
    spacing_mm: float


class Tracker:
    """Streaming tracker: feed frames in time order with `next_frame`, like trackpy's
    ``Linker.next_level``; all state lives in the object.

    Parameters
    ----------
    config : TrackerConfig
    first_track_id : int
        Id of the first track it starts (a new segment of a live stream continues the ids of the last).
    compiled : bool
        Run the steps of `plen_track.step_kernels` (default); False: their readable references
        (the same links and numbers, slower).
    """

    def __init__(self, config: TrackerConfig | None = None, first_track_id: int = 0, *, compiled: bool = True):
        self.config = config or TrackerConfig()
        self.compiled = bool(compiled)
        self._store = TrackStore(self.config.fit_points_max)
        self._store.next_id = int(first_track_id)
        self._frame: int | None = None
        self._prev_xyz = np.zeros((0, 3))
        self._prev_owner = np.zeros(0, np.int64)
        self._prev_points = FramePoints(np.zeros((0, 3)))
        self._prev_spacing = float("inf")
        self._prev_stamp = 0
        self._warned = False
        # prediction radius per group (established, tentative), from the last frame's residuals
        self._prediction_radius = [self.config.prediction_radius_mm, self.config.prediction_radius_mm]
        #: largest displacement-to-spacing ratio met so far (95th percentile of a frame's links)
        self.max_displacement_to_spacing = 0.0

    def reconfigure(self, config: TrackerConfig) -> None:
        """Use new parameters from the next frame on (tracks are kept). ``fit_points_max`` sizes
        the stored history and cannot change; raises ValueError if it does."""
        if config.fit_points_max != self._store.history:
            raise ValueError(f"fit_points_max cannot change while tracking ({self._store.history} -> "
                             f"{config.fit_points_max})")
        self.config = config

    @property
    def frame_index(self) -> int | None:
        """Index of the last frame processed (None before the first)."""
        return self._frame

    @property
    def next_track_id(self) -> int:
        """Id the next new track gets (one more than any id given so far, or ``first_track_id``)."""
        return self._store.next_id

    @property
    def n_tracks(self) -> int:
        """Tracks currently held (tentative, predicted and coasting)."""
        return self._store.n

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

        points_w = FramePoints(z_weighted(xyz, self.config.z_weight))
        now = _Frame(frame, xyz, points_w, FramePoints(xyz), np.full(len(xyz), -1, np.int64), LinkBuffer(len(xyz)),
                     mean_spacing_mm(xyz, compiled=self.compiled))
        if self.compiled:
            self._predict(now)
        else:
            self._predict_reference(now)
        self._initialise(now)
        result = self._result(now, int(stamp_ns))
        self._advance(now, result.state, int(stamp_ns))
        return result

    # ------------------------------------------------------------------ steps
    def _link(self, now: _Frame, rows: np.ndarray, particles: np.ndarray, method) -> None:
        """Continue track ``rows`` with ``particles`` of this frame (``method``: one LinkMethod, or one per
        link): the numpy reference of the bookkeeping that `plen_track.step_kernels`' steps do inside
        (``_link_one``)."""
        st = self._store
        now.links.add(rows, st.last_frame[rows], st.last_particle[rows], particles, method)
        st.append(rows, now.xyz[particles], now.index, particles)
        now.owner[particles] = rows

    def _predict(self, now: _Frame) -> None:
        """Step 1 as one kernel (`plen_track.step_kernels.predict_kernel`), the same links and radii as
        `_predict_reference`."""
        cfg, st = self.config, self._store
        if st.n == 0 or len(now.xyz) == 0:
            return
        grid = now.points_w.grid(cfg.prediction_radius_mm)
        radius = np.array(self._prediction_radius, np.float64)
        predict_kernel(st.hist_xyz, st.hist_frame, st.n_measured, st.last_frame, st.last_particle, st.n, now.index,
                       cfg.max_prediction_frames, cfg.min_frames_for_prediction, cfg.fit_order, cfg.prediction_points,
                       cfg.predict_tentative, cfg.trust_radius_mm, cfg.z_weight, cfg.prediction_radius_residuals,
                       cfg.prediction_radius_mm, _MIN_RESIDUALS, radius, now.xyz, 3, grid.sorted_xyz, grid.order,
                       grid.lo, grid.cell, grid.dims, grid.cell_start, now.owner, *now.links.columns(),
                       np.int8(LinkMethod.PREDICTION))
        self._prediction_radius = [float(radius[0]), float(radius[1])]

    def _predict_reference(self, now: _Frame) -> None:
        """Step 1 (eq. 30-31): tracks continued at their polynomial prediction, the established ones
        (>= min_frames_for_prediction points) first, then the tentative ones by their straight line
        (2-3 points, the four-frame estimate's idea: a start is confirmed by where it leads), or by
        the parabola through three points where those bend by more than half of r_q (z-weighted
        second difference): there a line misses by 5/3 of the bend, which in a turning flow (a
        rotation at 2 mm/frame, a vortex core) is more than the distance to a wrong particle, while
        below it the parabola's larger noise (19 against 2.3 sigma^2) costs more than the bend."""
        cfg, st = self.config, self._store
        n = st.n
        if n == 0 or len(now.xyz) == 0:
            return
        since = now.index - st.last_frame[:n]
        reachable = since <= cfg.max_prediction_frames
        established = st.n_measured[:n] >= cfg.min_frames_for_prediction
        groups = [(np.nonzero(reachable & established)[0], cfg.fit_order, cfg.prediction_points)]
        if cfg.predict_tentative:
            groups.append((np.nonzero(reachable & ~established & (st.n_measured[:n] >= 2))[0], 1,
                           cfg.prediction_points))
        for group, (rows, order, points) in enumerate(groups):
            if rows.size == 0:
                continue
            predicted = st.fit(rows, now.index, order, points, compiled=False)[:, 0]
            if group == 1:
                three = np.nonzero(st.n_measured[rows] >= 3)[0]
                if three.size:
                    curve = st.fit(rows[three], now.index, 2, points, compiled=False)
                    bend = z_weighted(2.0 * curve[:, 2], cfg.z_weight)
                    bent = np.einsum("ij,ij->i", bend, bend) > (0.5 * cfg.trust_radius_mm) ** 2
                    predicted[three[bent]] = curve[bent, 0]
            # a tentative track's line is no better a predictor than an established track's polynomial
            radius = np.full(len(rows), min(self._prediction_radius[: group + 1]))
            a, b = predicted_links(predicted, radius, now.points_w, now.owner < 0, cfg.z_weight, k=3, compiled=False)
            self._link(now, rows[a], b, LinkMethod.PREDICTION)
            if a.size >= _MIN_RESIDUALS:
                # the next frame's radius: a multiple of this one's typical residual, within
                # [r_q, r_p]; a wrong link's residual is as large as the radius allows, so the
                # median (not a high percentile) keeps them from widening it
                residual = z_weighted(now.xyz[b] - predicted[a], cfg.z_weight)
                residual = np.sqrt(np.einsum("ij,ij->i", residual, residual))
                self._prediction_radius[group] = min(max(cfg.prediction_radius_residuals * quantile(residual, 0.5),
                                                         cfg.trust_radius_mm), cfg.prediction_radius_mm)

    def _open_ends(self, now: _Frame) -> np.ndarray:
        """Previous-frame particles the two-frame methods may link: without a track, on a tentative
        track not continued, or (``continue_failed_predictions``) on any track not continued."""
        cfg, st = self.config, self._store
        owner = self._prev_owner
        tentative = st.n_measured[: st.n] < cfg.min_frames_for_prediction
        open_owned = (st.last_frame[: st.n] != now.index) & (tentative | cfg.continue_failed_predictions)
        is_open = owner < 0
        is_open[~is_open] = open_owned[owner[~is_open]]
        return np.nonzero(is_open)[0]

    def _initialise(self, now: _Frame) -> None:
        """Step 2 (eq. 24-29 generalised, `plen_track.initialisation`): link the previous frame's open
        ends, first where tracked neighbours give the local displacement, growing from the links of
        a bounded neighbourhood vote where none do, then the thesis's vote and nearest neighbour
        for ends that never had tracked neighbours."""
        cfg = self.config
        if (self._frame is None or now.index - self._frame != 1 or len(now.xyz) == 0
                or len(self._prev_xyz) == 0):
            return
        prev = self._prev_xyz
        spacing = min(now.spacing_mm, self._prev_spacing)
        spacing = spacing if np.isfinite(spacing) else cfg.search_radius_mm
        open_prev = self._open_ends(now)
        ever_supported = np.zeros(len(open_prev), dtype=bool)
        ever_near = np.zeros(len(open_prev), dtype=bool)
        for round_index in range(cfg.growth_rounds):
            if open_prev.size == 0 or not (now.owner < 0).any():
                break
            # after the first round only the ends without support can gain it (from new links)
            ask = np.nonzero(~ever_supported)[0]
            linked = np.zeros(len(open_prev), dtype=bool)
            if self.compiled:
                supported, near = self._field_round(now, open_prev, ask, spacing, linked)
            else:
                supported, near = self._field_round_reference(now, open_prev, ask, spacing, linked)
            ever_supported[ask] |= supported
            ever_near[ask] |= near
            if round_index == 0:
                # seeds where the field is no guide; the later rounds grow the field from them (the
                # vote itself would find again what it found: its candidates only get taken)
                cold = np.nonzero(~ever_supported)[0]
                vote = (max(cfg.search_radius_mm, cfg.cold_search_spacings * spacing), 1.0,
                        max(cfg.neighbourhood_radius_mm, 2.0 * spacing), cfg.trust_radius_mm, cfg.z_weight,
                        cfg.max_candidates, cfg.max_neighbours, max(cfg.cold_min_matches, cfg.min_neighbour_matches))
                if self.compiled:       # as below, in one call (plen_track.step_kernels.vote_round_kernel)
                    self._vote_round(now, open_prev, cold, vote, linked)
                else:
                    free = np.nonzero(now.owner < 0)[0]
                    c, d, _ = neighbourhood_vote(prev[open_prev[cold]], prev, self._prev_points, open_prev[cold],
                                                 now.xyz[free], now.points_w, *vote, compiled=False)
                    self._join(now, open_prev[cold[c]], free[d], LinkMethod.NEIGHBOURHOOD)
                    linked[cold[c]] = True
            open_prev, ever_supported, ever_near = open_prev[~linked], ever_supported[~linked], ever_near[~linked]
            if not linked.any():      # nothing new to grow from
                break
        # the thesis's two-frame methods (eq. 24-29, r_T) where no track was ever near
        cold = open_prev[~ever_near]
        free = np.nonzero(now.owner < 0)[0]
        if cold.size and free.size:
            a, b, method = self._thesis_two_frame(cold, now, free)
            self._join(now, a, b, method)

    def _field_round(self, now: _Frame, open_prev: np.ndarray, ask: np.ndarray, spacing: float,
                     linked: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One round of field links as one compiled call (`plen_track.step_kernels.field_round_kernel`),
        the same links as `_field_round_reference`."""
        cfg, st = self.config, self._store
        supported, near = np.zeros(len(ask), dtype=bool), np.zeros(len(ask), dtype=bool)
        max_search = min(cfg.field_max_radius_mm, cfg.search_radius_mm)
        grid = now.points_w.grid(max(max_search, cfg.prediction_radius_mm))
        st.reserve(len(ask))
        started = field_round_kernel(
            self._prev_xyz, open_prev, ask, now.xyz, now.index, cfg.field_neighbours, cfg.field_min_neighbours,
            cfg.field_radius_spacings * spacing, cfg.z_weight, cfg.trust_radius_mm, max_search, 4, grid.sorted_xyz,
            grid.order, grid.lo, grid.cell, grid.dims, grid.cell_start, self._prev_owner, self._prev_stamp, st.ids,
            st.hist_xyz, st.hist_frame, st.n_measured, st.last_frame, st.last_particle, st.first_stamp, st.n,
            st.next_id, now.owner, *now.links.columns(), np.array([LinkMethod.FIELD], np.int8), supported, near,
            linked)
        st.n += started
        st.next_id += started
        return supported, near

    def _vote_round(self, now: _Frame, open_prev: np.ndarray, cold: np.ndarray, vote: tuple,
                    linked: np.ndarray) -> None:
        """The first round's vote from the open ends ``open_prev[cold]`` (``vote``: the search, its z
        weight, the neighbourhood and trust radii, the z weight, the candidate and neighbour counts, the
        confirmations needed), joined; sets ``linked``."""
        st = self._store
        prev_grid, grid = self._prev_points.grid(vote[2], cell_radii=0.7), now.points_w.grid(vote[3])
        st.reserve(len(cold))
        started = vote_round_kernel(
            self._prev_xyz, open_prev, cold, now.xyz, *vote, prev_grid.sorted_xyz, prev_grid.order, prev_grid.lo,
            prev_grid.cell, prev_grid.dims, prev_grid.cell_start, grid.sorted_xyz, grid.lo, grid.cell, grid.dims,
            grid.cell_start, self._prev_owner, self._prev_stamp, st.ids, st.hist_xyz, st.hist_frame, st.n_measured,
            st.last_frame, st.last_particle, st.first_stamp, st.n, st.next_id, now.index, now.owner,
            *now.links.columns(), np.array([LinkMethod.NEIGHBOURHOOD], np.int8), linked)
        st.n += started
        st.next_id += started

    def _field_round_reference(self, now: _Frame, open_prev: np.ndarray, ask: np.ndarray, spacing: float,
                               linked: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One round of field links: the displacement at the open ends ``open_prev[ask]`` from the links
        into this frame so far (`plen_track.initialisation.field_estimate`), their partners around it
        (`plen_track.initialisation.predicted_links`), the new links joined; sets ``linked`` (per
        ``open_prev``) and returns ``supported`` and ``near`` (per ``ask``)."""
        cfg, prev = self.config, self._prev_xyz
        source_from, source_to = self._sources(now)
        est = field_estimate(prev[open_prev[ask]], prev[source_from], now.xyz[source_to] - prev[source_from],
                             cfg.field_neighbours, cfg.field_min_neighbours, cfg.field_radius_spacings * spacing,
                             cfg.z_weight, cfg.trust_radius_mm, min(cfg.field_max_radius_mm, cfg.search_radius_mm),
                             compiled=False)
        sup = np.nonzero(est.supported)[0]
        a, b = predicted_links(prev[open_prev[ask[sup]]] + est.displacement_mm[sup], est.radius_mm[sup],
                               now.points_w, now.owner < 0, cfg.z_weight, grid_radius_mm=cfg.prediction_radius_mm,
                               compiled=False)
        sup = ask[sup]
        self._join(now, open_prev[sup[a]], b, LinkMethod.FIELD)
        linked[sup[a]] = True
        return est.supported, est.near

    def _sources(self, now: _Frame) -> tuple[np.ndarray, np.ndarray]:
        """(previous-frame particle, this-frame particle) of every link into this frame so far from
        the frame just before: the displacements that estimate the local field."""
        _, from_frame, from_particle, to, _ = now.links.arrays()
        one_step = from_frame == now.index - 1
        return from_particle[one_step], to[one_step]

    def _join(self, now: _Frame, prev_particles: np.ndarray, particles: np.ndarray, method) -> None:
        """Two-frame links: extend the open end's track, or start a track (step 3, new tracks) with its
        first point in the previous frame and its second in this one: one compiled call
        (`plen_track.step_kernels.join_kernel`), or (``compiled=False``) the numpy reference below."""
        if prev_particles.size == 0:
            return
        st = self._store
        if self.compiled:
            st.reserve(prev_particles.size)
            started = join_kernel(self._prev_owner, np.asarray(prev_particles, np.int64),
                                  np.asarray(particles, np.int64), np.asarray(method, np.int8).reshape(-1),
                                  self._prev_xyz, self._frame, self._prev_stamp, st.ids, st.hist_xyz, st.hist_frame,
                                  st.n_measured, st.last_frame, st.last_particle, st.first_stamp, st.n, st.next_id,
                                  now.xyz, now.index, now.owner, *now.links.columns())
            st.n += started
            st.next_id += started
            return
        owner = self._prev_owner[prev_particles]
        extend = owner >= 0
        if np.ndim(method) == 0:
            self._link(now, owner[extend], particles[extend], method)
        else:
            for m in np.unique(method[extend]):
                pick = extend & (method == m)
                self._link(now, owner[pick], particles[pick], LinkMethod(int(m)))
        starts = np.nonzero(~extend)[0]
        if starts.size == 0:
            return
        rows = st.add(starts.size, self._prev_stamp)
        # the first point, in the previous frame; then the link from it, as any other
        st.append(rows, self._prev_xyz[prev_particles[starts]], self._frame, prev_particles[starts])
        self._prev_owner[prev_particles[starts]] = rows
        self._link(now, rows, particles[starts], method if np.ndim(method) == 0 else method[starts])

    def _thesis_two_frame(self, open_prev: np.ndarray, now: _Frame,
                          free_new: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Neighbourhood (eq. 24-28, r_T z-weighted) then nearest-neighbour (eq. 29) links.

        Returns indices into the previous frame, into this frame, and the LinkMethod of each.
        """
        cfg = self.config
        prev, xyz = self._prev_xyz, now.xyz
        a, b, _ = neighbourhood_vote(prev[open_prev], prev, self._prev_points, open_prev, xyz[free_new], now.points_w,
                                     cfg.search_radius_mm, cfg.z_weight, cfg.neighbourhood_radius_mm,
                                     cfg.trust_radius_mm, cfg.z_weight,
                                     cfg.max_candidates, cfg.max_neighbours, cfg.min_neighbour_matches,
                                     compiled=self.compiled)
        a_used = np.zeros(len(open_prev), dtype=bool)
        a_used[a] = True
        b_used = np.zeros(len(free_new), dtype=bool)
        b_used[b] = True
        # eq. 29: nearest neighbour among the pairs whose both ends are still free
        rest_a, rest_b = np.nonzero(~a_used)[0], np.nonzero(~b_used)[0]
        na = nb = np.zeros(0, np.int64)
        if rest_a.size and rest_b.size:
            free_tree = cKDTree(z_weighted(xyz[free_new[rest_b]], cfg.z_weight))
            k = min(cfg.max_candidates, len(rest_b))
            d, j = free_tree.query(z_weighted(prev[open_prev[rest_a]], cfg.z_weight), k=k,
                                   distance_upper_bound=cfg.search_radius_mm)
            d, j = d.reshape(len(rest_a), k), j.reshape(len(rest_a), k)
            ok = np.isfinite(d)
            i = np.nonzero(ok)[0]
            chosen = greedy_one_to_one(i, j[ok], d[ok], compiled=self.compiled)
            na, nb = rest_a[i[chosen]], rest_b[j[ok][chosen]]
        method = np.r_[np.full(len(a), LinkMethod.NEIGHBOURHOOD, np.int8),
                       np.full(len(na), LinkMethod.NEAREST_NEIGHBOUR, np.int8)]
        return open_prev[np.r_[a, na]], free_new[np.r_[b, nb]], method

    def _result(self, now: _Frame, stamp_ns: int) -> FrameResult:
        """Step 4: states and kinematics (rolling quadratic; a line for two-point tracks):
        `plen_track.step_kernels.result_kernel`, or (``compiled=False``) `_states_reference`."""
        st = self._store
        n = st.n
        if self.compiled:
            state, position, velocity, acceleration, particle_track_id = self._states(now)
        else:
            state, position, velocity, acceleration, particle_track_id = self._states_reference(now)
        return FrameResult(
            frame_index=now.index, stamp_ns=stamp_ns, links=now.links.frame_links(st.ids),
            particle_track_id=particle_track_id, track_id=st.ids[:n].copy(), position_mm=position,
            velocity_mm_per_frame=velocity, acceleration_mm_per_frame2=acceleration,
            n_frames=st.n_measured[:n].copy(), first_stamp_ns=st.first_stamp[:n].copy(), state=state,
            displacement_to_spacing=self._displacement_to_spacing(now))

    def _states(self, now: _Frame) -> tuple[np.ndarray, ...]:
        """State (n,), position, velocity, acceleration (n, 3) per track row and the track id of each
        particle (-1: none), by `plen_track.step_kernels.result_kernel`."""
        cfg, st = self.config, self._store
        n = st.n
        state = np.empty(n, np.uint8)
        position, velocity, acceleration = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
        particle_track_id = np.empty(len(now.owner), np.int64)
        result_kernel(st.hist_xyz, st.hist_frame, st.n_measured, st.last_frame, st.ids, n, now.index,
                      cfg.min_frames_for_prediction, cfg.max_prediction_frames, now.owner, state, position, velocity,
                      acceleration, particle_track_id)
        return state, position, velocity, acceleration, particle_track_id

    def _states_reference(self, now: _Frame) -> tuple[np.ndarray, ...]:
        """The readable reference of `_states` (numpy over the track rows)."""
        cfg, st = self.config, self._store
        n = st.n
        matched = st.last_frame[:n] == now.index
        since = now.index - st.last_frame[:n]
        long_enough = st.n_measured[:n] >= cfg.min_frames_for_prediction
        state = np.where(long_enough, TrackState.PREDICTED, TrackState.TENTATIVE).astype(np.uint8)
        coasting = ~matched & long_enough & (since < cfg.max_prediction_frames)
        state[coasting] = TrackState.COASTING
        state[~matched & ~coasting] = TrackState.ENDED

        t_eval = np.where(state == TrackState.ENDED, st.last_frame[:n] - now.index, 0).astype(np.float64)
        position, velocity, acceleration = st.kinematics(now.index, t_eval, compiled=False)
        measured_now = matched | (state == TrackState.ENDED)
        position[measured_now] = st.last_xyz(np.nonzero(measured_now)[0])

        owner = now.owner
        particle_track_id = np.where(owner >= 0, st.ids[:n][owner], -1) if n else np.full(len(owner), -1)
        return state, position, velocity, acceleration, particle_track_id

    def _displacement_to_spacing(self, now: _Frame) -> float:
        """95th percentile of this frame's one-frame link displacements / the mean particle spacing;
        warns once when it passes ``config.warn_displacement_spacings``."""
        if not (np.isfinite(now.spacing_mm) and now.spacing_mm > 0):
            return float("nan")
        if self.compiled:
            step = step_quantile_kernel(*now.links.columns()[1:4], now.links.count, now.index - 1, now.xyz,
                                        self._prev_xyz, 0.95, 10)
            if not np.isfinite(step):
                return float("nan")
            ratio = float(step) / now.spacing_mm
        else:
            prev_particle, particle = self._sources(now)
            if particle.size < 10:
                return float("nan")
            delta = now.xyz[particle] - self._prev_xyz[prev_particle]
            ratio = quantile(np.sqrt(np.einsum("ij,ij->i", delta, delta)), 0.95) / now.spacing_mm
        self.max_displacement_to_spacing = max(self.max_displacement_to_spacing, ratio)
        if ratio > self.config.warn_displacement_spacings and not self._warned:
            self._warned = True
            warnings.warn(f"frame {now.index}: particles move {ratio:.2f} mean spacings per frame (95th "
                          f"percentile, spacing {now.spacing_mm:.2f} mm); links beyond "
                          f"{self.config.warn_displacement_spacings:g} spacings are unreliable", RuntimeWarning,
                          stacklevel=3)
        return ratio

    def _advance(self, now: _Frame, state: np.ndarray, stamp_ns: int) -> None:
        """Drop ended tracks; this frame becomes the previous one."""
        remap = self._store.compact(state != TrackState.ENDED, compiled=self.compiled)
        self._prev_owner = remap[now.owner]
        self._prev_xyz = now.xyz
        self._prev_points = now.points
        self._prev_spacing = now.spacing_mm
        self._prev_stamp = stamp_ns
        self._frame = now.index


def track_table(frame: np.ndarray, xyz_mm: np.ndarray, config: TrackerConfig | None = None,
                stamp_ns: np.ndarray | None = None,
                progress: Callable[[Iterable], Iterable] | None = None, tracker: Tracker | None = None) -> RawTracks:
    """Run `Tracker` over a whole particle table (the offline chain's first step).

    Parameters
    ----------
    frame : (P,) int
        Frame index of each particle (any order; frames without particles may be absent: the
        tracker is told the jump, and only frames with particles are iterated).
    xyz_mm : (P, 3) float
        Finite positions in mm.
    config : TrackerConfig, optional
    stamp_ns : (P,) int, optional
        Acquisition stamps (only carried into ``first_stamp_ns``); default 0.
    progress : callable, optional
        Wraps the iterable of frames (e.g. ``tqdm``).
    tracker : Tracker, optional
        A fresh tracker to use (to read its ``max_displacement_to_spacing`` afterwards); default
        a new one from ``config``.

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
    # only the frames that hold particles: a frame index jump tells the tracker about the gap,
    # so the cost grows with the particles, not with the frame span
    present = np.unique(frames_sorted)
    bounds = np.searchsorted(frames_sorted, np.r_[present, present[-1] + 1])
    stamps = np.zeros(len(frame), np.int64) if stamp_ns is None else np.asarray(stamp_ns, np.int64)
    tracker = tracker if tracker is not None else Tracker(config)
    track_of = np.full(len(frame), -1, dtype=np.int64)
    frames_iter: Iterable[int] = range(len(present))
    if progress is not None:
        frames_iter = progress(frames_iter)
    prev_rows = np.zeros(0, dtype=np.int64)
    prev_frame = None
    for k in frames_iter:
        f = int(present[k])
        rows = order[bounds[k]: bounds[k + 1]]
        result = tracker.next_frame(xyz_mm[rows], int(stamps[rows[0]]), f)
        links = result.links
        track_of[rows] = result.particle_track_id
        starts = links.from_frame == prev_frame
        if starts.any():   # first points of new tracks (and re-stated previous points)
            track_of[prev_rows[links.from_particle[starts]]] = links.track_id[starts]
        prev_rows, prev_frame = rows, f
    on_track = np.nonzero(track_of >= 0)[0]
    return RawTracks(track_of[on_track], frame[on_track], xyz_mm[on_track], on_track).sorted()
