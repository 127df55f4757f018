"""Adaptive half-window for the eq. 36-38 smoothing: a plug-in bias-variance choice per point and axis.

The smoothing model stays the thesis's (sec. 4.3.3): at every frame t of a track a second-order
polynomial is fitted to the measured points within +-m frames, and position, velocity and
acceleration are its value, slope and twice its curvature. Only m changes: instead of one m for
every track (eq. 36 with C.2's ``smoothstrength = 10``), each frame and axis gets the m in
``[m_min, m_max]`` that minimises an estimate of the mean squared error of the *velocity*:

    MSE(m) = beta^2 B(m)^2 + sigma^2 V(m)

- ``V(m) = [S_m^-1]_11`` is the variance of the fitted slope per unit noise variance, with S_m the
  normal matrix (moments sum d^k, d = frame offset) of the points actually in the window, so
  one-sided windows at track ends and gaps are accounted for exactly;
- ``B(m) = e_1' S_m^-1 [sum d^3, sum d^4, sum d^5]`` is the slope error of the quadratic fit per
  unit third-order Taylor coefficient (beta = x'''/6), the leading bias of a local quadratic's
  slope (exact for a cubic path, for symmetric and one-sided windows alike);
- ``sigma`` is the measurement noise of the axis, estimated robustly from 4th-order differences
  of consecutive measured points (the path contributes x'''' there, negligible against
  sqrt(70) sigma), pooled over all tracks;
- ``beta^2`` comes from pilots: a cubic fit over the largest window +-m_max gives beta at each
  frame; its square minus its noise variance (``sigma^2 [S^-1]_33``, so the estimate of beta^2 is
  unbiased) is averaged over the frames within +-m_max of the track and clipped at 0. Cubic
  pilots over +-5, 8, 13 frames (for m_max = 20), averaged over their own +-p, raise it where
  their estimate exceeds it by two standard errors: a particle that passes a vortex core bends
  hard for a few frames only, which the +-20 average dilutes.

A straight or slowly curving path has beta ~ 0 and gets the largest window (lowest variance); a
particle circling a vortex core at 0.3 rad/frame has a large x''' and gets a short one. The choice
uses only the measured points. A candidate window must hold 2 m_min + 1 measured points.

Assumptions and limits: the noise is one sigma per axis for all tracks (a locator whose z noise
grows strongly with depth would want a per-track or per-depth sigma); the window is chosen for
the velocity, and position and acceleration come from the same polynomial (eq. 36-38), not from
windows of their own; the pilots see x''' over at least +-5 frames, which averages it down on
paths turning by more than ~1 rad within that (particles next to a vortex core), so their
windows come out somewhat too long (measured: about half the true beta at the worst points).
Everything is computed for all tracks at once from moment sums that grow by two samples per step
in m (no per-track loop, no padded windows).
"""
from __future__ import annotations

from math import comb

import numpy as np

from plen_track.polyfit import inverse_normal_matrix

# 4th differences: the smallest order whose path term (x'''' ~ v w^4) stays far below the noise
# even for the fastest curved tracks of the benchmark flows; their variance is C(8, 4) sigma^2
_NOISE_DIFFERENCE_ORDER = 4
_MIN_NOISE_SAMPLES = 8


def noise_sigma_mm(values: np.ndarray, used: np.ndarray, slot_track: np.ndarray) -> np.ndarray:
    """Robust per-axis measurement noise from 4th differences of consecutive measured points.

    Parameters
    ----------
    values : (n, 3) float
        Positions per slot (one slot per track and frame, tracks contiguous, frames consecutive), mm.
    used : (n,) bool
        Slots holding a measured point that may be used.
    slot_track : (n,) int
        Track of each slot.

    Returns
    -------
    (3,) float
        1.4826 x median absolute deviation of the differences / sqrt(70), mm. Where fewer than
        8 differences exist (very short or gappy tracks), the spread of second differences
        (/ sqrt 6) is used instead, and 0 if there are not even those.
    """
    n = len(values)
    for order in (_NOISE_DIFFERENCE_ORDER, 2):
        if n <= order:
            continue
        ok = slot_track[: n - order] == slot_track[order:]
        for k in range(order + 1):
            ok &= used[k: n - order + k]
        if ok.sum() < _MIN_NOISE_SAMPLES:
            continue
        filled = np.where(used[:, None], values, 0.0)
        diff = sum((-1) ** (order - k) * comb(order, k) * filled[k: n - order + k] for k in range(order + 1))[ok]
        mad = np.median(np.abs(diff - np.median(diff, axis=0)), axis=0)
        return 1.4826 * mad / np.sqrt(comb(2 * order, order))
    return np.zeros(values.shape[1])


def _moment_sums(values: np.ndarray, used: np.ndarray, slot_lo: np.ndarray, slot_hi: np.ndarray,
                 slots: np.ndarray, half_window: int, n_moments: int, n_rhs: int):
    """Yield (m, S, T) for m = 1 .. half_window: S (n_moments, k) = sum d^j and T (n_rhs, k, 3) =
    sum d^j y over the used points of each slot's track within +-m frames (slots = the k slots)."""
    n_total = len(values)
    moments = np.zeros((n_moments, len(slots)))
    rhs = np.zeros((n_rhs, len(slots), values.shape[1]))
    centre = used[slots]
    moments[0] += centre
    rhs[0] += np.where(centre[:, None], values[slots], 0.0)
    lo, hi = slot_lo[slots], slot_hi[slots]
    for m in range(1, half_window + 1):
        for d in (-m, m):
            nb = slots + d
            ok = (nb >= lo) & (nb < hi)
            nb = np.clip(nb, 0, n_total - 1)
            ok &= used[nb]
            y = np.where(ok[:, None], values[nb], 0.0)
            power = ok.astype(np.float64)            # d^j on the used neighbours, 0 elsewhere
            for j in range(n_moments):
                moments[j] += power
                if j < n_rhs:
                    rhs[j] += power[:, None] * y
                power = power * d
        yield m, moments, rhs


def _track_box_mean(values: np.ndarray, valid: np.ndarray, slot_lo: np.ndarray, slot_hi: np.ndarray,
                    half: int) -> np.ndarray:
    """Mean of ``values`` (n, d) over the valid slots within +-half slots of each slot's track."""
    n = len(values)
    csum = np.zeros((n + 1, values.shape[1]))
    csum[1:] = np.cumsum(np.where(valid[:, None], values, 0.0), axis=0)
    ccount = np.zeros(n + 1)
    ccount[1:] = np.cumsum(valid)
    s = np.arange(n)
    a = np.maximum(s - half, slot_lo)
    b = np.minimum(s + half + 1, slot_hi)
    count = ccount[b] - ccount[a]
    total = csum[b] - csum[a]
    return np.where(count[:, None] > 0, total / np.maximum(count, 1)[:, None], 0.0)


def pilot_half_windows(max_half_window: int) -> list[int]:
    """Half-windows of the cubic pilots: 5 (11 points) growing by x1.6 up to ``max_half_window``."""
    scales = []
    p = 5
    while p < max_half_window:
        scales.append(p)
        p = round(1.6 * p)
    return scales + [max_half_window]


def _curvature_change_sq(values: np.ndarray, used: np.ndarray, slot_lo: np.ndarray, slot_hi: np.ndarray,
                         max_half_window: int, noise_var: np.ndarray, chunk_slots: int) -> np.ndarray:
    """beta^2 = (third derivative / 6)^2 per slot and axis (mm^2/frame^6) from cubic pilots.

    The pilot over +-max_half_window gives the estimate: its cubic coefficient squared minus its
    noise variance, averaged over +-max_half_window frames of the track, clipped at 0. A path that
    bends only for a few frames (a particle passing a vortex core) is averaged away there, so the
    smaller pilots (`pilot_half_windows`) raise the estimate where their own average (over +-p)
    exceeds it by two standard errors: only where a short pilot sees significantly more curvature
    change, not wherever its larger noise happens to. The standard error counts the pilot values
    within p frames as one sample (their windows overlap).
    """
    n = len(values)
    scales = pilot_half_windows(max_half_window)
    cubic = {p: np.zeros((n, 3)) for p in scales}
    cubic_var = {p: np.zeros(n) for p in scales}
    ok = {p: np.zeros(n, dtype=bool) for p in scales}
    for c0 in range(0, n, chunk_slots):
        slots = np.arange(c0, min(n, c0 + chunk_slots))
        for m, moments, rhs in _moment_sums(values, used, slot_lo, slot_hi, slots, max_half_window, 7, 4):
            if m not in cubic:
                continue
            # in u = d / m the normal matrix is well conditioned; beta = c3(u) / m^3
            scale = float(m)
            inverse, good = inverse_normal_matrix((moments / scale ** np.arange(7)[:, None]).T, 3)
            rhs_u = rhs / scale ** np.arange(4)[:, None, None]
            c3 = sum(inverse[:, 3, j, None] * rhs_u[j] for j in range(4)) / scale ** 3
            cubic[m][slots] = np.where(good[:, None], c3, 0.0)
            cubic_var[m][slots] = np.where(good, inverse[:, 3, 3], 0.0) / scale ** 6
            ok[m][slots] = good
    slot = np.arange(n)
    beta_sq = np.zeros((n, 3))
    for p in reversed(scales):
        noise = cubic_var[p][:, None] * noise_var
        box = max_half_window if p == max_half_window else p
        mean = _track_box_mean(cubic[p] ** 2 - noise, ok[p], slot_lo, slot_hi, box)
        if p == max_half_window:
            beta_sq = np.maximum(mean, 0.0)
            continue
        mean_noise = _track_box_mean(noise, ok[p], slot_lo, slot_hi, box)
        count = np.minimum(slot + box + 1, slot_hi) - np.maximum(slot - box, slot_lo)
        independent = np.maximum(1.0, count / p)
        stderr = np.sqrt((4.0 * np.maximum(mean, 0.0) * mean_noise + 2.0 * mean_noise ** 2) / independent[:, None])
        beta_sq = np.maximum(beta_sq, mean - 2.0 * stderr)
    return beta_sq


def adaptive_quadratic_fits(values: np.ndarray, used: np.ndarray, slot_track: np.ndarray, slot_lo: np.ndarray,
                            slot_hi: np.ndarray, min_half_window: int, max_half_window: int,
                            chunk_slots: int = 200_000):
    """Eq. 36-38 quadratic at every slot with a per-slot, per-axis half-window chosen by the plug-in MSE.

    Parameters
    ----------
    values : (n, 3) float
        Measured positions per slot (anything where not ``used``), mm. Slots are one per track and
        frame, tracks contiguous, frames consecutive (bridged frames are slots without a point).
    used : (n,) bool
        Slots whose point enters the fits.
    slot_track : (n,) int
        Track of each slot.
    slot_lo, slot_hi : (n,) int
        First slot and one past the last slot of each slot's track.
    min_half_window, max_half_window : int
        Candidate half-windows m (frames), 2 <= min <= max; a candidate must hold at least
        2 min + 1 measured points (gaps and track ends make windows longer, not sparser).
    chunk_slots : int
        Slots processed at once (memory ~ 60 floats per slot).

    Returns
    -------
    position_mm, velocity_mm_per_frame, acceleration_mm_per_frame2 : (n, 3) float
        From the chosen window's quadratic; NaN where no candidate window holds 2 min + 1 points.
    half_window_frames : (n, 3) int
        The chosen m per slot and axis (0 where none).
    noise_sigma_mm : (3,) float
        The noise estimate used.
    """
    n = len(values)
    sigma = noise_sigma_mm(values, used, slot_track)
    # a tiny floor: where the noise cannot be estimated (or the data are exact), the variance
    # still breaks ties between windows of equal bias in favour of the longer one
    noise_var = np.maximum(sigma ** 2, 1e-24)
    position = np.full((n, 3), np.nan)
    velocity = np.full((n, 3), np.nan)
    acceleration = np.full((n, 3), np.nan)
    chosen = np.zeros((n, 3), dtype=np.int64)
    if n == 0:
        return position, velocity, acceleration, chosen, sigma

    beta_sq = _curvature_change_sq(values, used, slot_lo, slot_hi, max_half_window, noise_var, chunk_slots)

    for c0 in range(0, n, chunk_slots):
        slots = np.arange(c0, min(n, c0 + chunk_slots))
        best = np.full((len(slots), 3), np.inf)
        for m, moments, rhs in _moment_sums(values, used, slot_lo, slot_hi, slots, max_half_window, 6, 3):
            if m < min_half_window:
                continue
            inverse, ok = inverse_normal_matrix(moments[:5].T, 2)
            # as many points as the shortest full window: a window across a bridged gap that
            # holds just 3 points would interpolate them, noise and all, into the gap's positions
            ok &= moments[0] >= 2 * min_half_window + 1
            slope_var = inverse[:, 1, 1]
            bias_factor = (inverse[:, 1, 0] * moments[3] + inverse[:, 1, 1] * moments[4]
                           + inverse[:, 1, 2] * moments[5])
            mse = beta_sq[slots] * bias_factor[:, None] ** 2 + slope_var[:, None] * noise_var
            better = ok[:, None] & (mse < best)
            if not better.any():
                continue
            rows, axes = np.nonzero(better)
            s = slots[rows]
            coeffs = (inverse[rows, :, 0] * rhs[0, rows, axes, None] + inverse[rows, :, 1] * rhs[1, rows, axes, None]
                      + inverse[rows, :, 2] * rhs[2, rows, axes, None])     # (k, 3 coefficients)
            position[s, axes] = coeffs[:, 0]
            velocity[s, axes] = coeffs[:, 1]
            acceleration[s, axes] = 2.0 * coeffs[:, 2]
            chosen[s, axes] = m
            best[better] = mse[better]
    return position, velocity, acceleration, chosen, sigma
