"""`FramePass`: the one compiled pass over a raw frame that every raw-frame locator starts with.

White correction, eq. (13) band-pass, peaks, the lens of each peak and its centroids in one or
two windows (`frame_kernel`), with the buffers it writes into kept between frames.
Used by `plen_locate.etc.EtcLocator` (and so the ETC-with-correlation locator and the dot
locator of calibrate_metric) and the refocus package's raw depth estimator. Each frame's own
background, light that the white lacks, is measured between the micro-images and removed with
the dark level (`GapBackground.between_lenses`: the one estimate every raw-frame locator uses).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from plen_locate.etc import large_spots
from plen_locate.etc.background import GapBackground
from plen_locate.etc.detection import (
    WhiteCorrection,
    WindowSet,
    _centroid_setup,
    _peak_centroids,
    bandpass,
    centroid_kernel,
    centroids_reference,
    find_peaks,
    full_scale_of,
)

#: the usable pixels' gain percentile that stands for the micro-image rim (the largest gains: dimmest white)
RIM_GAIN_PERCENTILE = 95.0


@dataclass(frozen=True)
class LensRowRuns:
    """A lens map ((H, W), lens of each pixel, -1 for none) as runs of equal values along each row.

    Run i covers columns ``start_px[i]`` up to the next run's start (or the row's end) of its
    row, with value ``lens[i]``; row y's runs are ``row_first_run[y] .. row_first_run[y + 1] - 1``.
    `frame_kernel` walks a row's runs alongside its peaks, reading them in order.
    """

    start_px: np.ndarray
    lens: np.ndarray
    row_first_run: np.ndarray

    @classmethod
    def of(cls, pixel_lens: np.ndarray) -> "LensRowRuns":
        """The runs of ``pixel_lens`` (H, W)."""
        pixel_lens = np.asarray(pixel_lens)
        height = pixel_lens.shape[0]
        change = np.ones(pixel_lens.shape, dtype=bool)
        change[:, 1:] = pixel_lens[:, 1:] != pixel_lens[:, :-1]
        rows, cols = np.nonzero(change)
        row_first_run = np.zeros(height + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows, minlength=height), out=row_first_run[1:])
        return cls(cols.astype(np.int64), pixel_lens[rows, cols].astype(np.int64), row_first_run)

    def to_map(self, width_px: int) -> np.ndarray:
        """The (H, W) map the runs describe."""
        end = np.append(self.start_px[1:], width_px)
        end[self.row_first_run[1:] - 1] = width_px  # each row's last run reaches its end
        return np.repeat(self.lens, end - self.start_px).reshape(-1, width_px)


@dataclass(frozen=True)
class FramePeaks:
    """The peaks of one frame and their centroids; views into `FramePass` buffers.

    Valid until the pass is called again (copy what must outlive it).

    Attributes
    ----------
    peaks_xy : (K, 2) int64 [x, y]
        Peak pixels, by rows then columns (a large spot's, moved to its centre, keeps its place).
    lens : (K,) int64
        Lens (`LensGraph` index) owning each peak pixel, -1 for none (no centroid then) and for
        a large spot's peak moved onto another's.
    crowded : (K,) bool
        The second (smaller) window's centroid was taken (see `frame_kernel`).
    x_px, y_px, mass, size_px, kept_fraction : (K,) float64
        Centroid (of the chosen window), as in `detection.Centroids`.
    cut : (K,) bool
        The window reached the micro-image aperture (only with an aperture radius).
    filtered : (H, W) float32 or None
        The band-passed frame, where the call asked for it (``filtered_out``).
    corrected : (H, W) float32 or None
        The white-corrected frame (with ``keep_corrected``).
    """

    peaks_xy: np.ndarray
    lens: np.ndarray
    crowded: np.ndarray
    x_px: np.ndarray
    y_px: np.ndarray
    mass: np.ndarray
    size_px: np.ndarray
    cut: np.ndarray
    kept_fraction: np.ndarray
    filtered: np.ndarray | None
    corrected: np.ndarray | None


class FramePass:
    """White correction, band-pass, peaks and centroids of raw frames of one camera.

    Parameters
    ----------
    white_unit : WhiteCorrection
        The white correction for full scale 1 (rescaled here to each frame's dtype).
    pixel_lens : (H, W) int32
        Lens owning each pixel, -1 for none (`LensGraph.pixel_owner`).
    centres_px : (L, 2) float64 [x, y]
        Lens centres (`LensGraph.centres_px`).
    windows : WindowSet
        One centroid window, or two (the second for crowded peaks).
    background_half_width_px, noise_threshold, peak_threshold, peak_half_width_px
        As in `plen_locate.etc.config.EtcConfig` (fractions of the white level).
    edge_px : int
        Peaks closer than this to the frame edge are not taken (at least the windows' reach + 1).
    aperture_radius_px : float
        Usable micro-image radius for the aperture-symmetric centroid window; 0: none.
    crowded_tolerance_px : float
        With two windows: take the second where the centroids differ by more (0: never).
    bit_depth : int
        Bits per pixel of integer frames (0: the dtype's).
    keep_corrected : bool
        Also keep the white-corrected frame (`FramePeaks.corrected`), written by the same pass.
    background : GapBackground, optional
        Estimates each frame's own background, removed with the dark level (`last_background`,
        in the frame's pixel values); None: none removed.
    large_spot_ratio : float
        Peaks of spots too large for the band-pass (flat-topped, hollowed by it) move to the
        centre of a coarser detector where their band-passed value is below this times its
        response, and are centroided there (`plen_locate.etc.large_spots`; it needs the
        white-corrected frame, kept for it); 0: off.
    noise_threshold_sigmas : float
        With ``background``: band-passed values are also zeroed at or below this many times the
        frame's noise floor (the gap pixels' spread, `GapBackground`) as the white correction
        scales it at the micro-image rim (`RIM_GAIN_PERCENTILE` of the gains): the frame's
        threshold is the larger of the two (`last_noise_threshold`). 0: ``noise_threshold``
        alone. Why: zeroing at a threshold near 0 keeps the positive half of the noise, a
        pedestal of ~0.4 sigma; the white correction scales sigma by 1 / white, so that the
        pedestal rises towards each rim and pulls centroids outwards (see
        `plen_locate.metric_calibration.targets.dot_target_etc_config`).
    """

    def __init__(self, white_unit: WhiteCorrection, pixel_lens: np.ndarray, centres_px: np.ndarray,
                 windows: WindowSet, background_half_width_px: int, noise_threshold: float, peak_threshold: float,
                 peak_half_width_px: int, edge_px: int, aperture_radius_px: float = 0.0,
                 crowded_tolerance_px: float = 0.0, bit_depth: int = 0, keep_corrected: bool = False,
                 background: GapBackground | None = None, noise_threshold_sigmas: float = 0.0,
                 large_spot_ratio: float = 0.0):
        self.white_unit = white_unit
        self.large_spot_ratio = max(float(large_spot_ratio), 0.0)
        self.pixel_lens = pixel_lens
        #: peaks the last frame moved to a large spot's centre (`large_spots`), and duplicates so dropped
        self.last_large_spots = 0
        self.last_large_duplicates = 0
        self.background = background
        self.last_background = 0.0
        self.noise_threshold_sigmas = max(float(noise_threshold_sigmas), 0.0)
        self.last_noise_threshold = 0.0
        usable_gains = white_unit.gain[white_unit.gain > 0]
        #: the gain at the micro-image rims, for full scale 1 (`rim_gain`)
        self._rim_gain_unit = float(np.percentile(usable_gains, RIM_GAIN_PERCENTILE)) if usable_gains.size else 0.0
        self.shape = tuple(white_unit.shape)
        if pixel_lens.shape != self.shape:
            raise ValueError(f"FramePass: pixel_lens is {pixel_lens.shape}, the white image {self.shape}")
        if edge_px <= windows.reach_px:
            raise ValueError(f"FramePass: edge_px {edge_px} must exceed the windows' reach {windows.reach_px} px")
        self.lens_runs = LensRowRuns.of(pixel_lens)
        self.centres_x = np.ascontiguousarray(centres_px[:, 0], dtype=np.float64)
        self.centres_y = np.ascontiguousarray(centres_px[:, 1], dtype=np.float64)
        self.windows = windows
        self.background_half_width_px = int(background_half_width_px)
        self.noise_threshold = max(float(noise_threshold), 0.0)
        self.peak_threshold = float(peak_threshold)
        self.peak_half_width_px = int(peak_half_width_px)
        self.edge_px = int(edge_px)
        self.aperture_radius_px = float(aperture_radius_px)
        self.crowded_tolerance_px = float(crowded_tolerance_px) if len(windows.windows) > 1 else 0.0
        self.bit_depth = int(bit_depth)
        self._corrections: dict[float, WhiteCorrection] = {}
        # compile (or load the cached) kernels now, not on the first frame
        warm_up()
        if self.large_spot_ratio > 0:  # fixed for the pass's life: off, its kernel is never called
            large_spots.warm_up()
        self._not_kept = np.zeros((0, 0), dtype=np.float32)
        keep = keep_corrected or self.large_spot_ratio > 0
        self.corrected = np.zeros(self.shape if keep else (0, 0), dtype=np.float32)
        self._allocate(1 << 16)

    @property
    def last_background_fraction(self) -> float:
        """The last frame's own background (`GapBackground`), removed before centroiding, as a fraction of
        the white's bright level above its dark level (0 without a background estimate)."""
        return self.last_background / self.white_unit.white_reference

    def _allocate(self, capacity: int) -> None:
        n_windows = len(self.windows.windows)
        self._peaks = np.empty((capacity, 2), dtype=np.int64)
        self._lens = np.empty(capacity, dtype=np.int64)
        self._crowded = np.empty(capacity, dtype=bool)
        self._centroids = np.empty((5, n_windows, capacity))  # detection.CENTROID_VALUES
        self._cut = np.empty((n_windows, capacity), dtype=bool)

    def rim_gain(self, dtype: np.dtype) -> float:
        """The white correction's gain at the micro-image rims for frames of ``dtype`` (per pixel value)."""
        return self._rim_gain_unit / full_scale_of(dtype, self.bit_depth or None)

    def frame_noise_threshold(self, frame: np.ndarray) -> float:
        """The band-pass threshold of ``frame``, after its background was estimated (see the class doc)."""
        if self.background is None or self.noise_threshold_sigmas == 0.0:
            return self.noise_threshold
        noise = self.noise_threshold_sigmas * self.background.last_noise * self.rim_gain(frame.dtype)
        return max(self.noise_threshold, noise)

    def correction(self, dtype: np.dtype) -> WhiteCorrection:
        """The white correction of frames of ``dtype`` (cached per full scale)."""
        full_scale = full_scale_of(dtype, self.bit_depth or None)
        correction = self._corrections.get(full_scale)
        if correction is None:
            correction = self._corrections[full_scale] = self.white_unit.scaled(full_scale)
        return correction

    def __call__(self, frame: np.ndarray, filtered_out: np.ndarray | None = None, *,
                 compiled: bool = True) -> FramePeaks:
        """Peaks and centroids of one frame ((H, W) uint8 / uint16 / float32 in [0, 1], [row=y, col=x]).

        ``filtered_out``: an (H, W) C-contiguous float32 array to receive the band-passed frame
        (the pass itself keeps only a few rows of it at a time). ``compiled=False``: the
        readable reference of `frame_kernel` (`_reference_pass`), the tests' comparison.
        """
        frame = np.asarray(frame)
        if frame.shape != self.shape:
            raise ValueError(f"frame is {frame.shape[1]}x{frame.shape[0]} px, the calibration expects "
                             f"{self.shape[1]}x{self.shape[0]} px")
        if filtered_out is None:
            filtered_out = self._not_kept
        elif filtered_out.shape != self.shape or filtered_out.dtype != np.float32 \
                or not filtered_out.flags.c_contiguous:
            raise ValueError(f"filtered_out must be a C-contiguous float32 array of {self.shape}, "
                             f"got {filtered_out.dtype} {filtered_out.shape}")
        if frame.dtype not in (np.uint8, np.uint16, np.float32):
            frame = frame.astype(np.float32)
        correction = self.correction(frame.dtype)
        self.last_background = self.background(frame) if self.background is not None else 0.0
        self.last_noise_threshold = noise_threshold = self.frame_noise_threshold(frame)
        windows = self.windows
        # always a read-only view (no copy): etc_node's frames are read-only views on the received message,
        # which numba types apart from writable arrays; one signature per dtype then serves both (#17.7)
        pixels = np.ascontiguousarray(frame).view()
        pixels.flags.writeable = False
        while not compiled:
            n = self._reference_pass(pixels, correction, noise_threshold, filtered_out)
            if n <= self._peaks.shape[0]:
                break
            self._allocate(n)
        while compiled:
            n = frame_kernel(pixels, correction.gain_code, float(correction.gain_step),
                             correction.dark_level + self.last_background,
                             self.background_half_width_px, noise_threshold, self.peak_threshold,
                             self.peak_half_width_px, self.edge_px, filtered_out, self.corrected, self._peaks,
                             self.lens_runs.start_px, self.lens_runs.lens, self.lens_runs.row_first_run,
                             self.centres_x, self.centres_y, windows.dx, windows.dy, windows.table,
                             windows.radius_px, windows.refine_iterations, self.aperture_radius_px > 0,
                             self.aperture_radius_px, self.crowded_tolerance_px, self._lens, self._crowded,
                             self._centroids, self._cut)
            if n <= self._peaks.shape[0]:
                break
            self._allocate(2 * n)
        x, y, mass, size, kept = self._centroids
        self._large_spots(correction, n, noise_threshold)
        # row 0 holds the chosen window's centroid (the small one where the peak is crowded)
        return FramePeaks(self._peaks[:n], self._lens[:n], self._crowded[:n], x[0, :n], y[0, :n], mass[0, :n],
                          size[0, :n], self._cut[0, :n], kept[0, :n],
                          filtered_out if filtered_out.size else None,
                          self.corrected if self.corrected.size else None)

    def _reference_pass(self, frame: np.ndarray, correction: WhiteCorrection, noise_threshold: float,
                        filtered_out: np.ndarray) -> int:
        """`frame_kernel`'s work in its readable formulation: the OpenCV white correction, band-pass and
        peaks (`detection`), the lens map, `detection.centroids_reference` and the crowded choice.

        Writes the same buffers as the kernel while they have room; returns the number of peaks.
        """
        corrected = correction(frame, background=self.last_background)
        filtered = bandpass(corrected, self.background_half_width_px, noise_threshold)
        peaks = find_peaks(filtered, self.peak_threshold, self.peak_half_width_px,
                           max(self.edge_px, self.peak_half_width_px))
        n = len(peaks)
        if n > self._peaks.shape[0]:
            return n
        if self.corrected.size:
            self.corrected[...] = corrected
        if filtered_out.size:
            filtered_out[...] = filtered
        lens = self.pixel_lens[peaks[:, 1], peaks[:, 0]].astype(np.int64)
        self._peaks[:n], self._lens[:n], self._crowded[:n] = peaks, lens, False
        owned = lens >= 0
        rel_xy = peaks[owned] - np.column_stack([self.centres_x, self.centres_y])[lens[owned]]
        aperture = self.aperture_radius_px if self.aperture_radius_px > 0 else None
        found = [centroids_reference(window, filtered, peaks[owned], rel_xy, aperture)
                 for window in self.windows.windows]
        if self.crowded_tolerance_px > 0:  # the small window's centroid where it lies far from the large one's
            crowded = np.hypot(*(found[1].xy_px - found[0].xy_px).T) > self.crowded_tolerance_px
            self._crowded[np.flatnonzero(owned)] = crowded
            found[0] = found[0].replace_rows(crowded, found[1])
        for w, centroids in enumerate(found):
            self._centroids[:, w, np.flatnonzero(owned)] = [*centroids.xy_px.T, centroids.mass, centroids.size_px,
                                                            centroids.kept_fraction]
            self._cut[w, np.flatnonzero(owned)] = centroids.cut
        return n

    def _large_spots(self, correction: WhiteCorrection, n: int, noise_threshold: float) -> None:
        """`large_spots.recentre` of the frame's ``n`` peaks; peaks that land on one pixel: the first stays."""
        self.last_large_spots = self.last_large_duplicates = 0
        if self.large_spot_ratio <= 0 or n == 0:
            return
        peaks, lens = self._peaks[:n], self._lens[:n]
        self.last_large_spots = moved = large_spots.recentre(
            self.corrected, correction.gain_code, self.pixel_lens, peaks, lens, self.background_half_width_px,
            noise_threshold, self.large_spot_ratio,
            np.column_stack([self.centres_x, self.centres_y]), self.windows,
            self.aperture_radius_px, self._centroids, self._cut, self._crowded)
        if moved:
            key = peaks[:, 1] * self.shape[1] + peaks[:, 0]
            _, first = np.unique(key, return_index=True)
            duplicate = np.ones(n, bool)
            duplicate[first] = False
            duplicate &= lens >= 0
            lens[duplicate] = -1  # no centroid: left out of the particle images
            self.last_large_duplicates = int(duplicate.sum())


# ---- the compiled frame pass: one plain loop over the rows, no full-frame temporaries ------------
@njit(cache=True, inline="always")
def _reflect(index, n):
    """OpenCV's BORDER_REFLECT index (``fedcba|abcdef``)."""
    if index < 0:
        return -index - 1
    if index >= n:
        return 2 * n - index - 1
    return index


#: extra float32 columns (one cache line) of full-width row buffers: rows a power-of-two number
#: of bytes apart (2048 px x 4 B) share cache sets, so the rows of a centroid window, or of the
#: frame kernel's ring, evicted each other
ROW_PADDING = 16


@njit(cache=True)
def band_ring_rows(reach_px, peak_half_width_px):
    """Rows of `frame_kernel`'s ring of filtered rows: (ring, extension).

    The ring (a power of two) holds more rows than a centroid window (2 reach + 1) or a peak
    neighbourhood (2h + 1) spans, with room for the rows read while the next are written; the
    ``extension`` rows after it repeat its first ones, so that a window's rows are consecutive.
    """
    span = 2 * max(reach_px, peak_half_width_px) + 2
    ring = 16
    while ring < span:
        ring *= 2
    return ring, 2 * reach_px + 1


@njit(cache=True, inline="always", fastmath=True)
def _copy_row(source, target, n):
    for x in range(n):
        target[x] = source[x]


@njit(cache=True, inline="always", fastmath=True)
def _pairs(source, target, half, n):
    """``target[x] = source[x] + source[x + half]`` for x < n (separate arrays: it vectorises)."""
    shifted = source[half:half + n]  # see `_bandpass_row`: no ``x + half`` index in the loop
    for x in range(n):
        target[x] = source[x] + shifted[x]


@njit(cache=True, fastmath=True)
def _doubling_sums(p1, p2, p4, p8, p16, size):
    """Sums of 2, 4, 8, 16 consecutive values of ``p1``, those a run of ``size`` <= 31 takes from
    arrays: none below 8 (`_bandpass_row` adds its runs of 2 and 4 from ``p1`` itself)."""
    if size < 8:
        return
    width = p1.size
    _pairs(p1, p2, 1, width - 1)
    _pairs(p2, p4, 2, width - 3)
    _pairs(p4, p8, 4, width - 7)
    if size >= 16:
        _pairs(p8, p16, 8, width - 15)


@njit(cache=True, inline="always", fastmath=True)
def _bandpass_row(corrected, vertical, p8, p16, size, w, scale, noise, target):
    """``target[x] = corrected[x] - box mean`` (0 where not above ``noise``) for w <= x < width - w.

    The box sum of ``size`` columns is that of at most five runs of 1, 2, 4, 8, 16 columns (the
    bits of ``size``); each run's term enters with weight 1 or 0, so that one loop of fixed
    shape does it whatever the size (a loop per run re-read and re-wrote the row five times).
    The runs of 1, 2 and 4 are summed here from ``vertical`` (the column sums), as pairs of
    pairs (two passes over the row fewer than summing them into arrays first; fastmath may add
    them in another order: the band-passed values can differ from the arrays' by 1 ulp); those
    of 8 and 16 come from ``p8``, ``p16``.
    """
    inner = vertical.size - 2 * w
    o1 = 0
    o2 = o1 + (size & 1)
    o4 = o2 + (size & 2)
    o8 = o4 + (size & 4)
    o16 = o8 + (size & 8)
    m1 = np.float32(size & 1)
    m2 = np.float32((size >> 1) & 1)
    m4 = np.float32((size >> 2) & 1)
    m8 = np.float32((size >> 3) & 1)
    m16 = np.float32((size >> 4) & 1)
    # an unused run may reach past its array's end: read it at 0, all its columns there (weight 0 anyway)
    o2 = o2 if m2 > 0 else 0
    o4 = o4 if m4 > 0 else 0
    o8 = o8 if m8 > 0 else 0
    o16 = o16 if m16 > 0 else 0
    step2 = 1 if m2 > 0 else 0
    step4 = 1 if m4 > 0 else 0
    zero = np.float32(0.0)
    # views indexed by the loop variable alone: an index ``x + offset`` may be negative for all
    # numba knows, and its wrap-around test keeps LLVM from vectorising the loop
    run1 = vertical[o1:o1 + inner]
    run2a = vertical[o2:o2 + inner]
    run2b = vertical[o2 + step2:o2 + step2 + inner]
    run4a = vertical[o4:o4 + inner]
    run4b = vertical[o4 + step4:o4 + step4 + inner]
    run4c = vertical[o4 + 2 * step4:o4 + 2 * step4 + inner]
    run4d = vertical[o4 + 3 * step4:o4 + 3 * step4 + inner]
    run8 = p8[o8:o8 + inner]
    run16 = p16[o16:o16 + inner]
    centre = corrected[w:w + inner]
    result = target[w:w + inner]
    for x in range(inner):
        run2 = run2a[x] + run2b[x]
        run4 = (run4a[x] + run4b[x]) + (run4c[x] + run4d[x])
        value = centre[x] - (m1 * run1[x] + m2 * run2 + m4 * run4 + m8 * run8[x] + m16 * run16[x]) * scale
        result[x] = value if value > noise else zero


@njit(cache=True, nogil=True, fastmath=True)
def frame_kernel(raw, gain, gain_step, dark_level, half_width_px, noise_threshold, peak_threshold,
                 peak_half_width_px, edge_px, filtered_out, corrected_out, peaks, run_start_px, run_lens,
                 row_first_run, centres_x, centres_y, dx, dy, windows, radius_px, refine_iterations, use_aperture,
                 aperture_radius_px, crowded_tolerance_px, out_lens, out_crowded, out_values, out_cut):
    """White correction, eq. (13) band-pass and peak detection in one pass over the frame.

    ``corrected = (raw - dark_level) * (gain * gain_step)`` (`detection.WhiteCorrection`: its
    16-bit ``gain_code``; a float32 gain with step 1 works too), ``filtered =
    corrected - boxcar mean`` over (2w+1)^2 px (reflected at the border like OpenCV's
    BORDER_REFLECT), zeroed where not above ``noise_threshold`` (`detection.bandpass`); peaks:
    pixels of ``filtered`` above ``peak_threshold`` equal to the maximum of their (2h+1)^2
    neighbourhood, at least ``max(edge_px, h)`` from the border (`detection.find_peaks`).

    The frame is read once; corrected rows live in a ring of 2w+2 rows, filtered rows in a ring
    of `band_ring_rows` rows (so that the peaks' and centroids' reads stay in the CPU cache and
    TLB instead of going to a full frame). The boxcar's column sums slide down the frame
    (one row added, one dropped; summed afresh every 64 rows and near the top and bottom, so
    float32 rounding cannot accumulate) and its row sums are built from runs of 1, 2, 4, 8,
    16 px (log2 passes, not 2w+1), added in the loop that writes the filtered row. Peaks are
    flagged per row by comparison with the per-column maxima of the rows around it
    (`_row_peaks`, vectorised).
    Writes [x, y] of the peaks (rows, then columns) into ``peaks`` while it has room and
    returns their number (call again with larger outputs when it exceeds the length of ``peaks``).
    ``filtered_out`` (H, W) float32 receives the band-passed frame, ``corrected_out`` (H, W)
    float32 the white-corrected one (locators that correlate micro-images need it); (0, 0):
    not kept.

    Centroids (`centroid_kernel`, same window arguments) of each peak are taken as soon as the
    rows its window covers are done, while they are still in the CPU cache (gathering them
    from the finished frame later missed the cache for most peaks): ``out_lens[k]`` is the lens
    owning the peak pixel (-1: none, no centroid) in the lens map given as runs of equal values
    along each row (`frame_pass.LensRowRuns`: ``run_start_px``, ``run_lens``, ``row_first_run``);
    ``out_values`` (5, W, capacity), ``out_cut`` (W, capacity) and ``out_crowded`` are as in
    `_peak_centroids`, with ``rel`` = peak pixel minus that lens's centre (``centres_x``,
    ``centres_y``). ``windows`` with no rows: peaks only.
    """
    height, width = raw.shape
    w = half_width_px
    size = 2 * w + 1
    ring = size + 1
    scale = np.float32(1.0 / (size * size))
    noise = np.float32(noise_threshold)
    zero = np.float32(0.0)
    dark = np.float32(dark_level)
    step_of_gain = np.float32(gain_step)
    keep_corrected = corrected_out.shape[0] > 0
    corrected = np.zeros((ring, width + ROW_PADDING), np.float32)
    vertical = np.zeros(width, np.float32)
    p2 = np.zeros(width, np.float32)
    p4 = np.zeros(width, np.float32)
    p8 = np.zeros(width, np.float32)
    p16 = np.zeros(width, np.float32)
    h = peak_half_width_px
    e = max(edge_px, h)
    span = width - 2 * e
    words = (span + 7) // 8
    flags = np.zeros(words * 8, np.uint8)
    flag_words = flags.view(np.uint64)
    column_max = np.empty(width, np.float32)
    around_max = np.empty(width, np.float32)
    spare = np.empty(width, np.float32)
    threshold = np.float32(peak_threshold)
    capacity = peaks.shape[0]
    n_peaks = 0
    row_stride = width + ROW_PADDING
    step, r2, reach, counts, dx, dy, windows, values, weights, coverage = _centroid_setup(dx, dy, windows, row_stride)
    ring_rows, extension = band_ring_rows(reach, h)
    # row y at slot y % ring_rows; slots below `extension` also after the ring, so that the rows
    # of any centroid window are consecutive slots
    band = np.zeros((ring_rows + extension, row_stride), np.float32)
    flat = band.reshape(-1)
    keep_filtered = filtered_out.shape[0] > 0
    centroided = 0 if windows.shape[0] > 0 else capacity
    for y in range(-w, height):
        ahead = y + w
        # column sums of row y: those of row y - 1 plus the row corrected now (row y + w) minus
        # row y - w - 1, in the loop that corrects it; summed afresh where that is not possible
        sliding = not (y - w - 1 < 0 or y + w >= height or y % 64 == 0)
        if ahead < height:
            c = corrected[ahead % ring]
            source = raw[ahead]
            g = gain[ahead]
            if sliding:
                old = corrected[(y - w - 1) % ring]
                for x in range(width):
                    value = (np.float32(source[x]) - dark) * (np.float32(g[x]) * step_of_gain)
                    c[x] = value
                    vertical[x] += value - old[x]
            else:
                for x in range(width):
                    c[x] = (np.float32(source[x]) - dark) * (np.float32(g[x]) * step_of_gain)
            if keep_corrected:
                kept_row = corrected_out[ahead]
                for x in range(width):
                    kept_row[x] = c[x]
        if y < 0:
            continue
        if not sliding:
            first = corrected[_reflect(y - w, height) % ring]
            for x in range(width):
                vertical[x] = first[x]
            for i in range(-w + 1, w + 1):
                other = corrected[_reflect(y + i, height) % ring]
                for x in range(width):
                    vertical[x] += other[x]
        _doubling_sums(vertical, p2, p4, p8, p16, size)
        c = corrected[y % ring]
        slot = y % ring_rows
        target = band[slot]
        _bandpass_row(c, vertical, p8, p16, size, w, scale, noise, target)
        for k in range(2 * w):
            x = k if k < w else width - 2 * w + k
            total = zero
            for i in range(-w, w + 1):
                total += vertical[_reflect(x + i, width)]
            value = c[x] - total * scale
            target[x] = value if value > noise else zero
        if slot < extension:
            _copy_row(target, band[ring_rows + slot], width)
        if keep_filtered:
            _copy_row(target, filtered_out[y], width)
        yp = y - h
        if e <= yp < height - e:
            n_peaks = _row_peaks(band, ring_rows, width, yp, h, e, threshold, column_max, around_max, spare, flags,
                                 flag_words, peaks, run_start_px, run_lens, row_first_run, out_lens, n_peaks)
        # rows up to y are final (all of them after the last): the peaks whose window they cover
        done_row = y if y < height - 1 else height + reach
        while centroided < min(n_peaks, capacity) and peaks[centroided, 1] + reach <= done_row:
            k = centroided
            centroided += 1
            lens = out_lens[k]  # (`_row_peaks` looked it up)
            out_crowded[k] = False
            if lens < 0:
                continue
            x0 = peaks[k, 0]
            y0 = peaks[k, 1]
            # the window's top row is at slot (y0 - reach) % ring_rows, its other rows follow it
            base = ((y0 - reach) % ring_rows + reach) * row_stride + x0
            _peak_centroids(flat, base, k, x0, y0, x0 - centres_x[lens], y0 - centres_y[lens], step, r2, counts, dx,
                            dy, windows, values, weights, coverage, radius_px, refine_iterations, use_aperture,
                            aperture_radius_px, crowded_tolerance_px, out_values, out_cut, out_crowded)
    return n_peaks


@njit(cache=True, inline="always", fastmath=True)
def _max3(a, b, c, out, n):
    """``out[x] = max(a[x], b[x], c[x])`` for x < n (``out`` apart from the inputs: it vectorises)."""
    for x in range(n):
        out[x] = max(max(a[x], b[x]), c[x])


@njit(cache=True, nogil=True, fastmath=True, inline="always")
def _row_peaks(band, ring_rows, width, yp, h, e, threshold, column_max, around_max, spare, flags, flag_words, peaks,
               run_start_px, run_lens, row_first_run, out_lens, n_peaks):
    """`frame_kernel`'s peaks of row ``yp`` (rows ``yp - h .. yp + h`` of the ring ``band`` done): new count.

    A peak is above ``threshold`` and at least every pixel of its (2h+1)^2 neighbourhood: the
    maximum over the rows first (per column), then over the columns, all without branches;
    only the few flagged pixels are visited one by one. Each peak's lens goes to ``out_lens``,
    from the row's runs of the lens map walked left to right with the peaks (sequential reads,
    not a lookup per peak in the (H, W) map). The maxima fold three terms a pass, each pass
    into a buffer apart from its inputs (``column_max``, ``around_max``, ``spare``): a loop that
    updated its own buffer in place (``m[x] = max(m[x], row[x])``) did not vectorise and was
    most of the pass's time; the last three columns are folded in the loop that flags.
    """
    span = width - 2 * e
    capacity = peaks.shape[0]
    low = e - h
    n = span + 2 * h
    rows = 2 * h + 1  # odd, at least 3
    # column maxima over rows yp - h .. yp + h: views indexed by the loop variable alone (see `_bandpass_row`)
    _max3(band[(yp - h) % ring_rows][low:low + n], band[(yp - h + 1) % ring_rows][low:low + n],
          band[(yp - h + 2) % ring_rows][low:low + n], column_max, n)
    current = column_max
    other = spare
    done = 3
    while done < rows:
        _max3(current, band[(yp - h + done) % ring_rows][low:low + n],
              band[(yp - h + done + 1) % ring_rows][low:low + n], other, n)
        current, other = other, current
        done += 2
    # ... then over columns x .. x + 2h of those: all but the last two into `acc`
    acc = current[0:span]
    done = 1
    if rows > 3:
        _max3(current[0:span], current[1:1 + span], current[2:2 + span], around_max, span)
        acc = around_max[0:span]
        free = other[0:span]  # (the column maxima's spare buffer)
        done = 3
        while done < rows - 2:
            _max3(acc, current[done:done + span], current[done + 1:done + 1 + span], free, span)
            acc, free = free, acc
            done += 2
    last = current[rows - 2:rows - 2 + span]
    final = current[rows - 1:rows - 1 + span]
    centre = band[yp % ring_rows][e:e + span]
    for x in range(span):
        value = centre[x]
        flags[x] = (value > threshold) & (value >= max(max(acc[x], last[x]), final[x]))
    run = row_first_run[yp]
    last_run = row_first_run[yp + 1] - 1
    for word in range(flag_words.size):
        if flag_words[word] == 0:
            continue
        for x in range(word * 8, min(word * 8 + 8, span)):
            if flags[x]:
                if n_peaks < capacity:
                    peaks[n_peaks, 0] = x + e
                    peaks[n_peaks, 1] = yp
                    while run < last_run and run_start_px[run + 1] <= x + e:
                        run += 1
                    out_lens[n_peaks] = run_lens[run]
                n_peaks += 1
    return n_peaks


def warm_up() -> None:
    """Compile (or load from the cache) the frame pass's kernels for the argument types it uses."""
    one_i = np.array([8], np.int64)
    one_f = np.zeros(1)
    dx = np.array([0.0, 1.0])
    for image_dtype in (np.float32, np.float64):
        centroid_kernel(np.zeros(256, image_dtype), 16, one_i, one_i, one_f, one_f, dx, dx, np.ones((1, 2, 2)),
                        np.ones(1), 1, True, 5.0, np.zeros((5, 1, 1)), np.zeros((1, 1), np.bool_))
    for dtype in (np.uint8, np.uint16, np.float32):  # `FramePass` passes every frame as a read-only view
        raw = np.zeros((16, 16), dtype)
        raw.setflags(write=False)
        plane = np.zeros((16, 16), np.float32)
        frame_kernel(raw, np.zeros((16, 16), np.uint16), 1.0, 0.0, 3, 0.0, 0.05, 1, 4, np.empty_like(plane), plane,
                     np.empty((4, 2), np.int64), np.zeros(16, np.int64), np.full(16, -1, np.int64),
                     np.arange(17, dtype=np.int64), one_f, one_f, dx, dx, np.ones((1, 2, 2)), np.ones(1), 1, True,
                     5.0, 0.2, np.empty(4, np.int64), np.empty(4, np.bool_), np.empty((5, 1, 4)),
                     np.empty((1, 4), np.bool_))
