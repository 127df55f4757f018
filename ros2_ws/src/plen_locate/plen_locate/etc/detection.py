"""2D particle-image location in a raw plenoptic frame (thesis 3.1 and 3.3.2-3.3.3).

The steps, each vectorised over the whole frame or over all peaks at once:

1. `WhiteCorrection`: divide the raw frame by the white image, so that intensities are fractions
   of the white level at each pixel (removes the micro-lens vignetting that pulls centroids
   towards the micro-image centre, 3.3.2); pixels where the white image is darker than
   ``white_floor`` of its bright level (gaps between micro-images) are set to 0.
2. `bandpass`: subtract the boxcar mean of eq. (13) (half width ``w``), clip at 0, and zero
   everything at or below ``noise_threshold`` (the `bpass` step of the thesis without its
   Gaussian, which it did not use either).
3. `find_peaks`: local maxima above ``peak_threshold``, each the brightest pixel in its
   (2h+1) x (2h+1) neighbourhood (a `cv2.dilate` comparison), away from the frame edge.
4. `centroids`: intensity-weighted centroid, eq. (15)-(16), of the band-passed image in a
   circular window of radius ``r'`` around each peak; optionally repeated with a soft-edged
   window centred on the previous estimate (reduces the pull towards the peak pixel).

Image coordinates follow plen's convention: x_px is the column, y_px the row, pixel centres at
integer coordinates; arrays are indexed [row, col]. Intensities are fractions of the sensor's
full scale divided by the normalised white image ("fraction of the white level").
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

#: percentile of the white image that defines its bright level (robust to hot pixels)
WHITE_REFERENCE_PERCENTILE = 99.5


def full_scale_of(dtype: np.dtype, bit_depth: int | None = None) -> float:
    """Largest pixel value of a frame: ``2**bit_depth - 1``, else the integer dtype's maximum.

    Float frames are taken as already scaled to [0, 1] (full scale 1).
    """
    if bit_depth:
        return float(2 ** int(bit_depth) - 1)
    dtype = np.dtype(dtype)
    if np.issubdtype(dtype, np.integer):
        return float(np.iinfo(dtype).max)
    return 1.0


#: the gain is stored as 16-bit codes times one step (`WhiteCorrection.gain_code`): the frame
#: pass reads half the bytes per pixel (its white correction was bound by reading the gain);
#: the codes' rounding changes a gain by at most 1 part in 1e4 of the largest
GAIN_CODE_MAX = 65535

#: percentile of the white image below which its pixels lie between micro-images (dark)
WHITE_DARK_PERCENTILE = 1.0
#: the dark level is the mean of the white image's pixels up to this fraction of its bright level
#: above the `WHITE_DARK_PERCENTILE` percentile (the gaps between micro-images, with their noise).
#: The percentile alone is biased low by the read noise, and in integer images by the rounding
#: (synthetic R5, mono8: 4.0 DN for a 4.7 DN dark level); the rest of the dark level then
#: stays in the frame, divided by the white it becomes a ramp rising towards every micro-image
#: rim, which pulls centroids outwards (dot targets: v -0.1 %, B_i +0.3..0.7 %).
WHITE_DARK_BAND = 0.02


def _dark_level(white: np.ndarray) -> float:
    """Mean of the dark pixels of a white image (see `WHITE_DARK_BAND`)."""
    low, high = np.percentile(white, [WHITE_DARK_PERCENTILE, WHITE_REFERENCE_PERCENTILE])
    dark = white[white <= low + WHITE_DARK_BAND * max(float(high - low), 0.0)]
    return float(dark.mean()) if dark.size else float(low)


class WhiteCorrection:
    """Per-pixel gain and offset that turn a raw frame into fractions of the white level.

    ``corrected = (raw - dark) / (white - dark) * (white_ref - dark) / full_scale``: the dark
    (black) level is removed from frame and white image alike before dividing; without that,
    the dark offset divided by the dim rim of each micro-image becomes a bright ring of false
    peaks.

    Parameters
    ----------
    white : (H, W) array
        Averaged white image (any dtype), [row=y, col=x].
    white_floor : float
        Pixels whose white signal (above dark) is below this fraction of the white image's
        bright level get gain 0 (they lie between micro-images, or in their dark rim).
    full_scale : float
        Pixel value of a saturated frame pixel (255 for mono8, 65535 for mono16, 4095 for 12 bit).
    usable_mask : (H, W) bool array, optional
        Further pixels to ignore (False), e.g. those outside each lens's usable radius.
    dark_level : float, optional
        Dark level in the frame's pixel values; by default the mean of the white image's
        darkest pixels (its gaps between micro-images, `WHITE_DARK_BAND`), which assumes frame
        and white image share the sensor's black level (same gain and black-level settings).

    Attributes
    ----------
    gain : (H, W) float32
        ``gain_code * gain_step``, exactly (float32 product): the gain used. Made on first use
        (as ``offset``): the compiled frame pass reads the codes, and the first frame of each
        pixel type spent 19 ms making both (#17: the first frames' latency).
    gain_code : (H, W) uint16, gain_step : float32
        The gain as 16-bit codes (`GAIN_CODE_MAX` for the largest) and their step.
    offset : (H, W) float32
        ``gain * dark_level``.
    """

    def __init__(self, white: np.ndarray, white_floor: float, full_scale: float,
                 usable_mask: np.ndarray | None = None, dark_level: float | None = None):
        white = np.asarray(white, dtype=np.float64)
        if white.ndim != 2:
            raise ValueError(f"white image must be 2-D, got shape {white.shape}")
        if not np.all(np.isfinite(white)):
            raise ValueError("white image holds non-finite values")
        dark = _dark_level(white) if dark_level is None else float(dark_level)
        signal = white - dark
        reference = float(np.percentile(signal, WHITE_REFERENCE_PERCENTILE))
        if reference <= 0:
            raise ValueError("white image is black (its bright level does not exceed its dark level)")
        normalised = signal / reference
        valid = normalised >= max(white_floor, 1e-6)
        if usable_mask is not None:
            valid &= usable_mask
        gain = np.zeros(white.shape, dtype=np.float64)
        gain[valid] = 1.0 / (normalised[valid] * full_scale)
        largest = float(gain.max())
        step = largest / GAIN_CODE_MAX if largest > 0 else 1.0
        self.gain_code = np.rint(gain / step).astype(np.uint16)
        self.dark_level = dark
        self.white_reference = reference
        self.shape = white.shape
        self._set_step(np.float32(step))

    def _set_step(self, step: np.float32) -> None:
        self.gain_step = np.float32(step)
        self._gain: np.ndarray | None = None
        self._offset: np.ndarray | None = None

    @property
    def gain(self) -> np.ndarray:
        if self._gain is None:
            self._gain = self.gain_code.astype(np.float32) * self.gain_step
        return self._gain

    @property
    def offset(self) -> np.ndarray:
        if self._offset is None:
            self._offset = (self.gain.astype(np.float64) * self.dark_level).astype(np.float32)
        return self._offset

    def scaled(self, factor: float) -> "WhiteCorrection":
        """The same correction with gain and offset divided by ``factor`` (another full scale)."""
        other = object.__new__(WhiteCorrection)
        other.gain_code = self.gain_code
        other.dark_level = self.dark_level
        other.white_reference = self.white_reference
        other.shape = self.shape
        other._set_step(np.float32(self.gain_step / np.float32(factor)))
        return other

    def __call__(self, raw: np.ndarray, out: np.ndarray | None = None, background: float = 0.0) -> np.ndarray:
        """The white-corrected frame as float32 (H, W), into ``out`` when given (reused buffer).

        ``background``: the frame's own uniform background above the white's dark level, in its
        pixel values (`background.GapBackground`), removed with the dark level.
        """
        if raw.shape != self.shape:
            raise ValueError(f"frame is {raw.shape[1]}x{raw.shape[0]} px, "
                             f"white image {self.shape[1]}x{self.shape[0]} px")
        if raw.dtype not in (np.uint8, np.uint16, np.float32):
            raw = raw.astype(np.float32)
        if out is None or out.shape != self.shape or out.dtype != np.float32:
            out = np.empty(self.shape, dtype=np.float32)
        cv2.multiply(raw, self.gain, dst=out, dtype=cv2.CV_32F)
        offset = self.offset if not background else (self.gain.astype(np.float64) * (self.dark_level + background)
                                                     ).astype(np.float32)
        return cv2.subtract(out, offset, dst=out)


def bandpass(image: np.ndarray, half_width_px: int, noise_threshold: float,
             out: np.ndarray | None = None) -> np.ndarray:
    """Eq. (13) background removal: ``max(A - A_w, 0)``, zeroed where not above ``noise_threshold``.

    Parameters
    ----------
    image : (H, W) float32
    half_width_px : int
        w of eq. (13); the boxcar is (2w+1) x (2w+1) px, larger than a particle image
        (reflected at the image border).
    noise_threshold : float
        Values at or below it (same units as ``image``) become 0.
    out : (H, W) float32, optional
        Buffer for the result (reused between frames), same shape and dtype as ``image``.
    """
    threshold = max(float(noise_threshold), 0.0)
    if out is None or out.shape != image.shape or out.dtype != image.dtype or out is image:
        out = np.empty_like(image)
    size = 2 * int(half_width_px) + 1
    cv2.boxFilter(image, -1, (size, size), dst=out, borderType=cv2.BORDER_REFLECT)
    cv2.subtract(image, out, dst=out)
    cv2.threshold(out, threshold, 0.0, cv2.THRESH_TOZERO, dst=out)
    return out


def find_peaks(image: np.ndarray, peak_threshold: float, half_width_px: int, edge_px: int) -> np.ndarray:
    """Pixel-accurate local maxima (thesis 3.1.2).

    A peak is a pixel above ``peak_threshold`` that equals the maximum of its
    (2h+1) x (2h+1) neighbourhood; peaks within ``edge_px`` of the frame edge are dropped.

    Returns
    -------
    (K, 2) int64 [x, y], sorted by row then column.
    """
    size = 2 * int(half_width_px) + 1
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (size, size))
    dilated = cv2.dilate(image, kernel)
    mask = cv2.compare(image, dilated, cv2.CMP_EQ)
    strong = cv2.compare(image, float(peak_threshold), cv2.CMP_GT)
    cv2.bitwise_and(mask, strong, dst=mask)
    e = int(edge_px)
    if e > 0:
        mask[:e] = 0
        mask[-e:] = 0
        mask[:, :e] = 0
        mask[:, -e:] = 0
    points = cv2.findNonZero(mask)
    if points is None:
        return np.zeros((0, 2), dtype=np.int64)
    return points.reshape(-1, 2).astype(np.int64)


@dataclass(frozen=True)
class Centroids:
    """Sub-pixel particle-image centroids.

    Attributes
    ----------
    xy_px : (K, 2) float64 [x, y]
    mass : (K,) float64
        Sum of the band-passed intensity in the (final) window (fraction of white level x px).
    size_px : (K,) float64
        RMS radius of the intensity in the window about the centroid, px.
    cut : (K,) bool
        The window reached the micro-image aperture (only with aperture information).
    kept_fraction : (K,) float64
        Mass inside the aperture-symmetric window over the mass of the full window (1 for
        images clear of the aperture border).
    """

    xy_px: np.ndarray
    mass: np.ndarray
    size_px: np.ndarray
    cut: np.ndarray
    kept_fraction: np.ndarray

    def __len__(self) -> int:
        return int(self.xy_px.shape[0])

    def subset(self, keep: np.ndarray) -> "Centroids":
        """The centroids selected by a boolean mask or index array."""
        return Centroids(self.xy_px[keep], self.mass[keep], self.size_px[keep], self.cut[keep],
                         self.kept_fraction[keep])

    def replace_rows(self, rows: np.ndarray, other: "Centroids") -> "Centroids":
        """These centroids with the rows selected by ``rows`` (bool mask) taken from ``other``."""
        pick = np.asarray(rows, dtype=bool)
        return Centroids(np.where(pick[:, None], other.xy_px, self.xy_px), np.where(pick, other.mass, self.mass),
                         np.where(pick, other.size_px, self.size_px), np.where(pick, other.cut, self.cut),
                         np.where(pick, other.kept_fraction, self.kept_fraction))


class CentroidWindow:
    """Intensity-weighted centroids (eq. 15-16) in a circular window, vectorised over all peaks.

    Parameters
    ----------
    radius_px : float
        r' of thesis 3.1.3: slightly larger than the particle image radius.
    refine_iterations : int
        Extra passes with a soft-edged window (weight falls linearly from 1 to 0 over the pixel
        at the window edge) centred on the previous sub-pixel estimate; 0 is the thesis's
        single pass centred on the peak pixel.

    Notes
    -----
    Images cut by the micro-image border (the thesis's main error, 3.3.2): when lens centres
    and the aperture radius are given, each pixel near the border is weighted by the smaller
    of two fractions: of its own area inside the aperture and of its mirror image (through the
    current centroid estimate) inside the aperture. The weighted region is then centrally
    symmetric about the estimate, also at sub-pixel level, so the centroid of a symmetric spot
    converges to its true centre instead of being pulled towards the lens centre; the cost is
    the noise of the fewer pixels used (``kept_fraction``). The frame must keep the partly
    covered rim pixels (aperture radius + 0.5 px). This needs refine iterations.
    """

    def __init__(self, radius_px: float, refine_iterations: int = 1):
        self.radius_px = float(radius_px)
        self.refine_iterations = int(refine_iterations)
        # the soft window reaches half a pixel beyond the hard one, around an estimate that is
        # at most half a pixel from the peak pixel: offsets up to radius + 1 are all it needs
        extent = self.radius_px + (1.0 if self.refine_iterations else 0.0)
        reach = int(np.ceil(extent))
        dy, dx = np.mgrid[-reach:reach + 1, -reach:reach + 1]
        keep = (dx ** 2 + dy ** 2) <= extent ** 2 + 1e-6
        self.reach_px = reach
        self.dx = dx[keep].astype(np.float32)
        self.dy = dy[keep].astype(np.float32)
        self.hard = ((self.dx ** 2 + self.dy ** 2) <= self.radius_px ** 2 + 1e-6).astype(np.float32)
        self._dx = self.dx.astype(np.float64)
        self._dy = self.dy.astype(np.float64)

    def __call__(self, image: np.ndarray, peaks_xy: np.ndarray, lens_centres_px: np.ndarray | None = None,
                 aperture_radius_px: float | None = None) -> Centroids:
        """Centroids of ``peaks_xy`` ((K, 2) int [x, y], at least ``reach_px`` from the edge).

        Parameters
        ----------
        image : (H, W) float32
            Band-passed frame.
        peaks_xy : (K, 2) int
        lens_centres_px : (K, 2) float, optional
            Centre of the micro-lens of each peak.
        aperture_radius_px : float, optional
            Radius of the usable micro-image; with ``lens_centres_px`` enables the
            aperture-symmetric window for peaks near the border.
        """
        return centroids_in_windows((self,), image, peaks_xy, lens_centres_px, aperture_radius_px)[0]


@dataclass(frozen=True)
class WindowSet:
    """Several `CentroidWindow` s that share one gather of pixels (the kernels' window arguments).

    Attributes
    ----------
    windows : tuple of CentroidWindow
    dx, dy : (P,) float64
        Pixel offsets of the largest window, px.
    table : (W, 2, P) float64
        Per window: its hard weights and its own-offset mask over the largest window's offsets.
    radius_px : (W,) float64
    refine_iterations : int
    reach_px : int
    """

    windows: tuple
    dx: np.ndarray
    dy: np.ndarray
    table: np.ndarray
    radius_px: np.ndarray
    refine_iterations: int
    reach_px: int

    @classmethod
    def of(cls, windows) -> "WindowSet":
        """The set of ``windows`` (they must share ``refine_iterations``)."""
        windows = tuple(windows)
        if len({w.refine_iterations for w in windows}) != 1:
            raise ValueError("centroids_in_windows: the windows must share refine_iterations")
        largest = max(windows, key=lambda w: w.reach_px)
        # sorted by radius, so that each window's own offsets lead (the kernels visit only
        # those), and padded with zero-weight offsets (0, 0) to a multiple of 8, so that their
        # loops run in whole 8-wide vector steps, without a scalar remainder
        by_radius = np.argsort(largest._dx ** 2 + largest._dy ** 2, kind="stable")
        padding = -largest._dx.size % 8
        dx = np.concatenate([largest._dx[by_radius], np.zeros(padding)])
        dy = np.concatenate([largest._dy[by_radius], np.zeros(padding)])
        table = np.zeros((len(windows), 2, dx.size))
        for row, window in enumerate(windows):
            own = np.isin(dx * 1000 + dy, window._dx * 1000 + window._dy)
            own[largest._dx.size:] = False
            table[row, 1] = own
            table[row, 0] = own & ((dx ** 2 + dy ** 2) <= window.radius_px ** 2 + 1e-6)
        return cls(windows, dx, dy, table, np.array([w.radius_px for w in windows]), largest.refine_iterations,
                   largest.reach_px)

    def centroids(self, values: np.ndarray, cut: np.ndarray) -> list["Centroids"]:
        """One `Centroids` per window from the kernels' outputs: ``values`` (5, W, K) (the
        `CENTROID_VALUES`: x, y, mass, size, kept fraction) and ``cut`` (W, K)."""
        x, y, mass, size, kept = values
        return [Centroids(np.column_stack([x[w], y[w]]), mass[w], size[w], cut[w], kept[w])
                for w in range(len(self.windows))]


def centroids_in_windows(windows, image: np.ndarray, peaks_xy: np.ndarray, lens_centres_px: np.ndarray | None = None,
                         aperture_radius_px: float | None = None, *, compiled: bool = True) -> list[Centroids]:
    """`CentroidWindow` centroids of the same peaks in several windows, from one gather of pixels.

    Parameters
    ----------
    windows : sequence of CentroidWindow, or a WindowSet
        With equal ``refine_iterations`` (each window's pixels are a subset of the largest's).
    image, peaks_xy, lens_centres_px, aperture_radius_px
        As for `CentroidWindow.__call__`.
    compiled : bool
        False: `centroids_reference` of each window (float64 numpy), the readable formulation
        the tests compare `centroid_kernel` (float32, shared gather) with.

    Returns
    -------
    One `Centroids` per window, in the order given.
    """
    shared = windows if isinstance(windows, WindowSet) else WindowSet.of(windows)
    height, width = image.shape
    peaks_xy = np.asarray(peaks_xy, dtype=np.int64).reshape(-1, 2)
    n = peaks_xy.shape[0]
    n_windows = len(shared.windows)
    if n == 0:
        z = np.zeros(0)
        return [Centroids(np.zeros((0, 2)), z, z, np.zeros(0, bool), z) for _ in range(n_windows)]
    reach = shared.reach_px
    if (peaks_xy.min(axis=0) < reach).any() or peaks_xy[:, 0].max() >= width - reach \
            or peaks_xy[:, 1].max() >= height - reach:
        raise ValueError(f"CentroidWindow: peaks must lie at least {reach} px inside the "
                         f"{width}x{height} px image")
    if image.dtype not in (np.float32, np.float64):
        image = image.astype(np.float32)
    aperture = lens_centres_px is not None and aperture_radius_px is not None
    if aperture:
        centres = np.asarray(lens_centres_px, dtype=np.float64)
        rel_x = np.ascontiguousarray(peaks_xy[:, 0] - centres[:, 0])
        rel_y = np.ascontiguousarray(peaks_xy[:, 1] - centres[:, 1])
    else:
        rel_x = rel_y = np.zeros(n)
    if not compiled:
        rel_xy = np.column_stack([rel_x, rel_y])
        return [centroids_reference(window, image, peaks_xy, rel_xy, float(aperture_radius_px) if aperture else None)
                for window in shared.windows]
    values = np.empty((5, n_windows, n))
    cut = np.empty((n_windows, n), dtype=bool)
    centroid_kernel(np.ascontiguousarray(image).reshape(-1), width, np.ascontiguousarray(peaks_xy[:, 0]),
                    np.ascontiguousarray(peaks_xy[:, 1]), rel_x, rel_y, shared.dx, shared.dy, shared.table,
                    shared.radius_px, shared.refine_iterations, aperture,
                    float(aperture_radius_px) if aperture else 0.0, values, cut)
    return shared.centroids(values, cut)


def centroids_reference(window: CentroidWindow, image: np.ndarray, peaks_xy: np.ndarray, rel_xy: np.ndarray,
                        aperture_radius_px: float | None) -> Centroids:
    """The readable reference of `centroid_kernel` for one window: the same method, float64, all peaks at once.

    Parameters
    ----------
    window : CentroidWindow
        Its own offsets (``dx, dy``, radius + 1 px with refinement) and hard weights.
    image : (H, W) float
        Band-passed frame, [row=y, col=x].
    peaks_xy : (K, 2) int [x, y]
        Peak pixels, at least ``window.reach_px`` inside the image.
    rel_xy : (K, 2) float [x, y]
        Peak pixel minus its lens centre, px (read only with an aperture).
    aperture_radius_px : float or None
        Usable micro-image radius of the aperture-symmetric weights; None: no aperture.

    Returns
    -------
    Centroids
        As `centroid_kernel` writes them: pass 0 is the hard window's intensity-weighted mean
        about the peak pixel; each refine pass weighs the pixels by a soft edge (1 inside
        ``radius``, falling to 0 over the next half pixel from the current estimate) and, for a
        peak whose window may reach the aperture (lens distance + radius + 1.5 px beyond it;
        then at least two passes), by the smaller of the pixel's own area inside the aperture
        (radius + 0.5 px) and its mirror's through the estimate. ``size_px`` is the RMS radius
        about the centroid in the last pass's weights; ``kept_fraction`` that pass's weighted
        mass over its mass without the aperture weights.
    """
    peaks_xy = np.asarray(peaks_xy, dtype=np.int64).reshape(-1, 2)
    dx, dy = window._dx[None, :], window._dy[None, :]  # (1, P): offsets of the window's pixels, px
    rows, cols = peaks_xy[:, 1:2] + dy.astype(np.int64), peaks_xy[:, 0:1] + dx.astype(np.int64)
    values = np.asarray(image, np.float64)[rows, cols]  # (K, P)
    r2 = dx ** 2 + dy ** 2

    def mean_offset(weights):
        total = weights.sum(axis=1)
        safe = np.where(total > 0, total, 1.0)
        return total, (weights * dx).sum(axis=1) / safe, (weights * dy).sum(axis=1) / safe

    hard = values * window.hard[None, :]
    mass, ox, oy = mean_offset(hard)
    second = (hard * r2).sum(axis=1)
    kept = np.ones(len(values))
    aperture = aperture_radius_px is not None
    aperture_px = float(aperture_radius_px) if aperture else 0.0
    rel_x, rel_y = (np.asarray(rel_xy, np.float64).T if aperture else np.zeros((2, len(values))))
    distance = np.hypot(rel_x, rel_y) if aperture else np.zeros(len(values))
    near = aperture & (distance + window.radius_px + 1.5 > aperture_px)
    iterations = np.where(near, max(window.refine_iterations, 2), window.refine_iterations)
    rim = aperture_px + 0.5
    inside = np.clip(rim - np.hypot(rel_x[:, None] + dx, rel_y[:, None] + dy), 0.0, 1.0)  # own area in the aperture
    for step in range(int(iterations.max(initial=0))):
        soft = np.clip(window.radius_px + 0.5 - np.hypot(dx - ox[:, None], dy - oy[:, None]), 0.0, 1.0) * values
        mirror = np.clip(rim - np.hypot(rel_x[:, None] + 2 * ox[:, None] - dx, rel_y[:, None] + 2 * oy[:, None] - dy),
                         0.0, 1.0)
        weights = np.where(near[:, None], soft * np.minimum(mirror, inside), soft)
        total, new_x, new_y = mean_offset(weights)
        now = step < iterations  # the peaks still refining
        full = soft.sum(axis=1)
        kept = np.where(now & near, total / np.where(full > 0, full, 1.0), kept)
        mass, ox, oy = np.where(now, total, mass), np.where(now, new_x, ox), np.where(now, new_y, oy)
        second = np.where(now, (weights * r2).sum(axis=1), second)
    spread = second / np.where(mass > 0, mass, 1.0) - (ox ** 2 + oy ** 2)
    xy = np.column_stack([peaks_xy[:, 0] + ox, peaks_xy[:, 1] + oy])
    cut = aperture & (distance + window.radius_px > aperture_px)
    return Centroids(xy, mass, np.sqrt(np.maximum(spread, 0.0)), cut, kept)


# ---- compiled centroids (also run inside `frame_pass.frame_kernel`) ------------------------------
@njit(cache=True, nogil=True)
def own_counts(windows):
    """Per window row of ``windows`` (W, 2, P): how many leading offsets hold all its own ones.

    Rounded up to whole 8-wide vector steps (at most P); with offsets sorted by radius (as
    `detection.WindowSet` makes them) a small window visits only its part of a larger one.
    """
    n_windows, _, p = windows.shape
    counts = np.zeros(n_windows, np.int64)
    for w in range(n_windows):
        last = 0
        for j in range(p):
            if windows[w, 1, j] > 0:
                last = j + 1
        counts[w] = min(p, (last + 7) // 8 * 8)
    return counts


@njit(cache=True, nogil=True)
def window_geometry(dx, dy, width):
    """Flat-index steps, squared radii (float32) and reach (px) of window offsets ``dx, dy`` in a ``width`` px image."""
    p = dx.size
    step = np.empty(p, np.int64)
    r2 = np.empty(p, np.float32)
    reach = 0
    for j in range(p):
        step[j] = int(dy[j]) * width + int(dx[j])
        r2[j] = dx[j] * dx[j] + dy[j] * dy[j]
        reach = max(reach, abs(int(dx[j])), abs(int(dy[j])))
    return step, r2, reach


@njit(cache=True, nogil=True)
def _centroid_setup(dx, dy, windows, width):
    """What `_peak_centroids` needs besides the peak: `window_geometry`, `own_counts`, float32
    copies of the offsets and window weights, and the three per-offset scratch arrays (values,
    weights, coverage)."""
    step, r2, reach = window_geometry(dx, dy, width)
    p = dx.size
    return (step, r2, reach, own_counts(windows), dx.astype(np.float32), dy.astype(np.float32),
            windows.astype(np.float32), np.empty(p, np.float32), np.empty(p, np.float32), np.empty(p, np.float32))


#: rows of the centroid kernels' value output (``out_values``, (5, W, K) float64)
CENTROID_VALUES = ("x_px", "y_px", "mass", "size_px", "kept_fraction")


# The per-peak function is not inlined, takes every array as an argument of its own (no views,
# tuples or helper calls with array arguments inside) and is compiled without numba's
# reference counting (``_nrt=False``, numba's own switch for functions that allocate nothing):
# with it, every array argument costs two atomic operations per peak, more than the centroid
# arithmetic itself.
# The arithmetic is float32 (the band-passed image's type): twice as many values per vector step
# and per square root, the part of a centroid that costs; its rounding (1e-6 px) is far below
# the centroids' noise. Constants are float32 too: a float64 one would promote it all.
# fastmath: lets the per-pixel min/max/sqrt loops vectorise (all values are finite).
@njit(cache=True, nogil=True, fastmath=True, _nrt=False)
def _peak_centroids(flat, base, k, x0, y0, rel_x, rel_y, step, r2, counts, dx, dy, windows, values, weights, coverage,
                    radius_px, refine_iterations, use_aperture, aperture_radius_px, crowded_tolerance_px, out_values,
                    out_cut, out_crowded):
    """Column ``k`` of the `centroid_kernel` outputs: the centroids of the peak at pixel (x0, y0).

    ``base``: the flat index of that pixel in ``flat`` (``step`` holds the window's flat steps
    from it). ``dx, dy``, ``r2``, ``windows`` and the scratch arrays ``values, weights,
    coverage`` are float32 (`_centroid_setup`). Per window w (row of ``windows``: hard weights,
    own-offset mask) only the first ``counts[w]`` offsets are visited: they hold the window's
    own (the offsets are sorted by radius, see `own_counts`). With two windows and
    ``crowded_tolerance_px`` > 0, a peak whose second (smaller) window's centroid lies farther
    than that from the first's is crowded (``out_crowded[k]``, else not written): a
    neighbouring image pulls the large window, so window 0 then holds the small one's results.
    """
    p = dx.size
    zero = np.float32(0.0)
    one = np.float32(1.0)
    aperture = np.float32(aperture_radius_px)
    rim = aperture + np.float32(0.5)
    rx = np.float32(rel_x)
    ry = np.float32(rel_y)
    for j in range(p):
        values[j] = flat[base + step[j]]
    distance = np.sqrt(rx * rx + ry * ry) if use_aperture else zero
    near_any = False
    for w in range(windows.shape[0]):
        if use_aperture and distance + np.float32(radius_px[w] + 1.5) > aperture:
            near_any = True
    if near_any:
        for j in range(p):
            ex = rx + dx[j]
            ey = ry + dy[j]
            coverage[j] = min(max(rim - np.sqrt(ex * ex + ey * ey), zero), one)
    for w in range(windows.shape[0]):
        radius = np.float32(radius_px[w])
        near = use_aperture and distance + radius + np.float32(1.5) > aperture
        n = counts[w]
        s = zero
        sx = zero
        sy = zero
        for j in range(n):
            weight = values[j] * windows[w, 0, j]
            weights[j] = weight
            s += weight
            sx += weight * dx[j]
            sy += weight * dy[j]
        safe = s if s > zero else one
        ox = sx / safe
        oy = sy / safe
        mass = s
        iterations = refine_iterations
        if near and iterations < 2:
            # the symmetric window needs two passes to settle
            iterations = 2
        soft_edge = radius + np.float32(0.5)
        kept = one
        second = zero
        if iterations == 0:
            for j in range(n):
                second += weights[j] * r2[j]
        for _ in range(iterations):
            # one loop per pass: the soft window's weights, their aperture-symmetric part, the sums
            full = zero
            s = zero
            sx = zero
            sy = zero
            second = zero
            # mirror of each pixel through the current estimate, relative to the lens centre
            mx = rx + np.float32(2.0) * ox
            my = ry + np.float32(2.0) * oy
            for j in range(n):
                ex = dx[j] - ox
                ey = dy[j] - oy
                weight = min(max(soft_edge - np.sqrt(ex * ex + ey * ey), zero), one) * values[j] * windows[w, 1, j]
                if near:
                    full += weight
                    ex = mx - dx[j]
                    ey = my - dy[j]
                    weight *= min(min(max(rim - np.sqrt(ex * ex + ey * ey), zero), one), coverage[j])
                s += weight
                sx += weight * dx[j]
                sy += weight * dy[j]
                second += weight * r2[j]
            if near:
                kept = s / (full if full > zero else one)
            safe = s if s > zero else one
            ox = sx / safe
            oy = sy / safe
            mass = s
        safe = mass if mass > zero else one
        spread = second / safe - (ox * ox + oy * oy)
        out_values[0, w, k] = x0 + np.float64(ox)
        out_values[1, w, k] = y0 + np.float64(oy)
        out_values[2, w, k] = mass
        out_values[3, w, k] = np.sqrt(spread) if spread > zero else zero
        out_values[4, w, k] = kept
        out_cut[w, k] = use_aperture and distance + radius > aperture
    if windows.shape[0] > 1 and crowded_tolerance_px > 0:
        ex = out_values[0, 1, k] - out_values[0, 0, k]
        ey = out_values[1, 1, k] - out_values[1, 0, k]
        crowded = ex * ex + ey * ey > crowded_tolerance_px * crowded_tolerance_px
        out_crowded[k] = crowded
        if crowded:
            for field in range(out_values.shape[0]):
                out_values[field, 0, k] = out_values[field, 1, k]
            out_cut[0, k] = out_cut[1, k]


@njit(cache=True, nogil=True, fastmath=True)
def centroid_kernel(flat, width, peaks_x, peaks_y, rel_x, rel_y, dx, dy, windows, radius_px, refine_iterations,
                    use_aperture, aperture_radius_px, out_values, out_cut):
    """Eq. (15)-(16) centroids with the soft refine window and the aperture-symmetric weights.

    ``flat``: the band-passed image, raveled (row-major), ``width`` px wide; ``dx, dy``: the
    pixel offsets of the largest window. Several windows share one gather: row ``w`` of
    ``windows`` (W, 2, P) holds window w's hard weights and its own-offset mask, ``radius_px``
    (W,) its radius. See `plen_locate.etc.detection.CentroidWindow` for the method.
    ``rel_x/rel_y``: peak pixel minus its lens centre (used only with ``use_aperture``).
    Outputs are written in place: ``out_values`` (5, W, K) float64, the `CENTROID_VALUES`
    (centroid x, y px, mass, RMS size px, kept fraction), ``out_cut`` (W, K) the cut flag.
    """
    step, r2, _, counts, dx, dy, windows, values, weights, coverage = _centroid_setup(dx, dy, windows, width)
    no_choice = np.zeros(0, np.bool_)
    for k in range(peaks_x.size):
        _peak_centroids(flat, peaks_y[k] * width + peaks_x[k], k, peaks_x[k], peaks_y[k], rel_x[k], rel_y[k], step,
                        r2, counts, dx, dy, windows, values, weights, coverage, radius_px, refine_iterations,
                        use_aperture, aperture_radius_px, 0.0, out_values, out_cut, no_choice)
