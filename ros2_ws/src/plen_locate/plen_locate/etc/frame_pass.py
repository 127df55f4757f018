"""`FramePass`: the one compiled pass over a raw frame that every raw-frame locator starts with.

White correction, eq. (13) band-pass, peaks, the lens of each peak and its centroids in one or
two windows (`kernels.frame_kernel`), with the buffers it writes into kept between frames.
Used by `plen_locate.etc.EtcLocator` and the refocus package's raw depth estimator.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plen_locate.etc.detection import WhiteCorrection, WindowSet, full_scale_of
from plen_locate.etc.kernels import frame_kernel, warm_up


@dataclass(frozen=True)
class LensRowRuns:
    """A lens map ((H, W), lens of each pixel, -1 for none) as runs of equal values along each row.

    Run i covers columns ``start_px[i]`` up to the next run's start (or the row's end) of its
    row, with value ``lens[i]``; row y's runs are ``row_first_run[y] .. row_first_run[y + 1] - 1``.
    `kernels.frame_kernel` walks a row's runs alongside its peaks, reading them in order.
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
        Peak pixels, by rows then columns.
    lens : (K,) int64
        Lens (`LensGraph` index) owning each peak pixel, -1 for none (no centroid then).
    crowded : (K,) bool
        The second (smaller) window's centroid was taken (see `kernels.frame_kernel`).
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
    """

    def __init__(self, white_unit: WhiteCorrection, pixel_lens: np.ndarray, centres_px: np.ndarray,
                 windows: WindowSet, background_half_width_px: int, noise_threshold: float, peak_threshold: float,
                 peak_half_width_px: int, edge_px: int, aperture_radius_px: float = 0.0,
                 crowded_tolerance_px: float = 0.0, bit_depth: int = 0, keep_corrected: bool = False):
        self.white_unit = white_unit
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
        self._not_kept = np.zeros((0, 0), dtype=np.float32)
        self.corrected = np.zeros(self.shape if keep_corrected else (0, 0), dtype=np.float32)
        self._allocate(1 << 16)

    def _allocate(self, capacity: int) -> None:
        n_windows = len(self.windows.windows)
        self._peaks = np.empty((capacity, 2), dtype=np.int64)
        self._lens = np.empty(capacity, dtype=np.int64)
        self._crowded = np.empty(capacity, dtype=bool)
        self._centroids = np.empty((5, n_windows, capacity))  # kernels.CENTROID_VALUES
        self._cut = np.empty((n_windows, capacity), dtype=bool)

    def correction(self, dtype: np.dtype) -> WhiteCorrection:
        """The white correction of frames of ``dtype`` (cached per full scale)."""
        full_scale = full_scale_of(dtype, self.bit_depth or None)
        correction = self._corrections.get(full_scale)
        if correction is None:
            correction = self._corrections[full_scale] = self.white_unit.scaled(full_scale)
        return correction

    def __call__(self, frame: np.ndarray, filtered_out: np.ndarray | None = None) -> FramePeaks:
        """Peaks and centroids of one frame ((H, W) uint8 / uint16 / float32 in [0, 1], [row=y, col=x]).

        ``filtered_out``: an (H, W) C-contiguous float32 array to receive the band-passed frame
        (the pass itself keeps only a few rows of it at a time).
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
        windows = self.windows
        while True:
            x, y, mass, size, kept = self._centroids
            n = frame_kernel(np.ascontiguousarray(frame), correction.gain_code, float(correction.gain_step),
                             correction.dark_level,
                             self.background_half_width_px, self.noise_threshold, self.peak_threshold,
                             self.peak_half_width_px, self.edge_px, filtered_out, self.corrected, self._peaks,
                             self.lens_runs.start_px, self.lens_runs.lens, self.lens_runs.row_first_run,
                             self.centres_x, self.centres_y, windows.dx, windows.dy, windows.table,
                             windows.radius_px, windows.refine_iterations, self.aperture_radius_px > 0,
                             self.aperture_radius_px, self.crowded_tolerance_px, self._lens, self._crowded,
                             self._centroids, self._cut)
            if n <= self._peaks.shape[0]:
                break
            self._allocate(2 * n)
        # row 0 holds the chosen window's centroid (the small one where the peak is crowded)
        return FramePeaks(self._peaks[:n], self._lens[:n], self._crowded[:n], x[0, :n], y[0, :n], mass[0, :n],
                          size[0, :n], self._cut[0, :n], kept[0, :n],
                          filtered_out if filtered_out.size else None,
                          self.corrected if self.corrected.size else None)
