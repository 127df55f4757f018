"""Micro-lens calibration from white images (thesis 3.3.1): lattice, lens types, usable radius.

Steps, all vectorised over the ~9000 micro-images of an R5 frame:

1. Average the white images; remove the dark level (the darkest percentile: gaps between
   micro-images).
2. Micro-image centres: local maxima of the white smoothed by a Gaussian of a quarter pitch
   (one peak per disc, flat or vignetted), refined by an
   intensity-weighted centroid in a soft-edged circular window of radius half the pitch,
   re-centred on the running estimate (`plen_locate.etc.detection.CentroidWindow`), so the
   whole vignetted disc and its rim take part and no neighbour does. The image is zero-padded
   (the dark level), so lenses up to the sensor edge are found; micro-images whose window the
   edge cuts are then left out of the fit (excluded, not corrected: a cut disc's centroid lies
   off its lens centre, and the lattice needs none of them).
   After a first lattice fit, the white's brightness over the field (main-lens vignetting) is
   fitted to the lenses (`field_brightness`) and, where it is not flat, the white is divided by it
   and steps 2-4 run again: its gradient across a micro-image pulls the centroid towards the
   brighter side (on the family's 640x480 px cameras with 50 % in the corners: p95 0.09 px).
3. Lattice vectors: nearest-neighbour displacements (k-d tree) give the pitch and, through the
   circular mean of six times their angle, the lattice orientation, so any rotation works
   (f/2.4 columns vertical, f/26 columns horizontal). They are refined by least squares on
   all displacements.
4. Integer indices by rounding lattice coordinates about a seed lens at the sensor centre,
   then the linear least-squares fit of (origin, a1, a2) over all lenses, with outliers
   (residual above ``outlier_px``) dropped and indices re-assigned until stable.
5. Lens types: the lenses fall into three classes (i + 2 j) mod 3. Lens types differ in
   their vignetting (thesis 3.3.2: shorter focal length, stronger fall-off towards the rim),
   so by default the class with the strongest fall-off is type 0 (the far-field lenses of
   the metric model, shortest focal length), the weakest type 2; origin and the order of
   (a1, a2) are chosen to give these types. ``type_phase='centre'`` instead assumes type 0 at
   the lens nearest the sensor centre and type 1 at origin + a1 (for images whose classes do
   not differ measurably).
6. Usable radius: where the mean radial profile of the micro-images falls to half its centre
   value (the aperture rim).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter, maximum_filter
from scipy.spatial import cKDTree

from plen_locate.camera import N_LENS_TYPES, MicroLensArray
from plen_locate.etc.consistency import check_white
from plen_locate.etc.detection import CentroidWindow
from plen_locate.lattice_conventions import row_aligned

#: percentile of the white image taken as the dark level
DARK_PERCENTILE = 1.0
#: percentile of the white image taken as its bright level
BRIGHT_PERCENTILE = 99.5
#: the centroid window radius as a fraction of the lattice pitch: half the pitch holds the
#: whole disc (its rim gives the centroid its restoring force) and none of the neighbours'
WINDOW_FRACTION_OF_PITCH = 0.5
#: the radial profile's level, relative to the centre, that marks the aperture rim
RIM_LEVEL = 0.5
#: at most this many centroid passes, each from the last pass's rounded centres
CENTRE_PASSES = 4

TYPE_PHASES = ("auto", "centre")
#: a given pitch may differ from the fitted lattice's by this fraction
PITCH_TOLERANCE = 0.1
#: degree of the 2-D polynomial that models the white's brightness over the field (main-lens vignetting)
FIELD_DEGREE = 6
#: a white whose fitted field varies less than this (max / min - 1 over the lenses) is not flattened
FIELD_FLAT = 0.003
#: the 95th percentile of the centres' lattice residuals may be at most this fraction of the pitch
#: (thesis 5.2: 0.133 px of 23.3 px, 0.6 %; a wrong pitch gives 4-17 %)
MAX_RESIDUAL_P95_FRACTION = 0.05


class MlaCalibrationError(ValueError):
    """White images from which no micro-lens lattice can be fitted (the message says why)."""


@dataclass(frozen=True)
class MlaFit:
    """Result of `calibrate_mla`.

    Attributes
    ----------
    microlens : MicroLensArray
        Fitted lattice (origin at a type-0 lens near the sensor centre) and usable radius.
    centres_px : (N, 2) float64
        Measured micro-image centres [x, y] used in the fit.
    ij : (N, 2) int64
        Their lattice indices in ``microlens``.
    residual_px : (N,) float64
        Distance between each measured centre and its fitted lattice position.
    falloff : (3,) float64
        Rim-to-centre brightness ratio of each lens type (lower: stronger vignetting).
    type_phase : str
        How the types were assigned ('auto' from the fall-off, or 'centre').
    n_rejected : int
        Detected centres left out as outliers.
    n_cut_by_edge : int
        Micro-images left out of the fit because the sensor edge cuts them (their centroids are
        biased towards the sensor; the fitted lattice still covers those lenses).
    """

    microlens: MicroLensArray
    centres_px: np.ndarray
    ij: np.ndarray
    residual_px: np.ndarray
    falloff: np.ndarray
    type_phase: str
    n_rejected: int
    n_cut_by_edge: int = 0

    def residual_percentiles(self, percentiles=(50.0, 95.0, 99.0)) -> dict[float, float]:
        """Percentiles of the fit residuals (px), e.g. {95.0: 0.01}."""
        return {float(p): float(np.percentile(self.residual_px, p)) for p in percentiles}

    def report(self) -> dict:
        """Plain values for the calibration file's extra section and for printing."""
        a1, a2 = self.microlens.a1_px, self.microlens.a2_px
        rows = row_aligned(self.microlens)
        return {
            "lenses_fitted": int(self.centres_px.shape[0]),
            "lenses_rejected": int(self.n_rejected),
            "lenses_cut_by_edge_left_out": int(self.n_cut_by_edge),
            "residual_px_percentiles": {f"p{int(p)}": round(v, 5) for p, v in self.residual_percentiles().items()},
            "same_type_vectors_px": [[round(float(c), 4) for c in row]
                                     for row in thesis_same_type_vectors(self.microlens)],
            "nearest_neighbour_vectors_px": [[round(float(c), 4) for c in a1], [round(float(c), 4) for c in a2]],
            # libpleno/COMPOTE's pitch definition (along a row, row spacing / sin 60), to compare with other tools
            "row_aligned_pitch_px": [round(rows.row_pitch_px, 5), round(rows.across_pitch_px, 5)],
            "type_falloff_rim_to_centre": [round(float(f), 4) for f in self.falloff],
            "type_phase": self.type_phase,
        }


def thesis_same_type_vectors(microlens: MicroLensArray) -> np.ndarray:
    """The two same-type neighbour vectors in the thesis's way of quoting them (5.2, 6.2), (2, 2).

    First the one closest to an image axis, signed so that its larger component is positive
    (f/2.4: (40.28, -0.003); f/26: (0.011, 40.73)); then its neighbour 60 degrees away with
    both components non-negative ((20.14, 34.88); (35.26, 20.35)).
    """
    a1, a2 = np.asarray(microlens.a1_px), np.asarray(microlens.a2_px)
    base = np.array([a1 + a2, 2 * a1 - a2, a1 - 2 * a2])
    six = np.concatenate([base, -base])
    tilt = np.minimum(np.abs(six[:, 0]), np.abs(six[:, 1])) / np.linalg.norm(six, axis=1)
    candidates = six[tilt <= tilt.min() + 1e-12]
    first = candidates[np.argmax(np.max(candidates, axis=1))]
    angle = np.degrees(np.arctan2(six[:, 1], six[:, 0]) - np.arctan2(first[1], first[0]))
    sixty = six[np.abs(np.abs((angle + 180.0) % 360.0 - 180.0) - 60.0) < 1.0]
    second = sixty[np.argmax(np.minimum(sixty[:, 0], sixty[:, 1]))]
    return np.array([first, second])


def average_white(images) -> np.ndarray:
    """Mean of equally sized 2-D white images as float64 [row=y, col=x]."""
    images = list(images)
    if not images:
        raise MlaCalibrationError("no white images given")
    shape = np.shape(images[0])
    total = np.zeros(shape, dtype=np.float64)
    for k, image in enumerate(images):
        image = np.asarray(image)
        if image.ndim != 2:
            raise MlaCalibrationError(f"white image {k} is not a single-channel image (shape {image.shape})")
        if image.shape != shape:
            raise MlaCalibrationError(f"white image {k} is {image.shape[1]}x{image.shape[0]} px, "
                                      f"the first {shape[1]}x{shape[0]} px")
        total += image
    return total / len(images)


def _estimate_pitch(signal: np.ndarray) -> float:
    """Lattice pitch (px) from the autocorrelation of the white image's central part."""
    h, w = signal.shape
    size = min(512, h, w)
    y0, x0 = (h - size) // 2, (w - size) // 2
    patch = signal[y0:y0 + size, x0:x0 + size]
    patch = patch - patch.mean()
    spectrum = np.fft.rfft2(patch)
    correlation = np.fft.irfft2(np.abs(spectrum) ** 2, s=patch.shape)
    correlation = np.fft.fftshift(correlation)
    cy, cx = size // 2, size // 2
    yy, xx = np.mgrid[:size, :size]
    radius = np.hypot(xx - cx, yy - cy)
    # the first ring of neighbours: the highest correlation beyond the central peak's fall-off
    central = correlation[cy, cx]
    profile_r = np.arange(2, size // 4)
    ring = np.array([correlation[(radius >= r - 0.5) & (radius < r + 0.5)].max() for r in profile_r])
    # skip the central lobe (until the ring maximum drops below half the centre), then take the
    # first local maximum of the ring profile: the nearest neighbours
    start = int(np.argmax(ring < 0.5 * central))
    peak_r = 0
    for k in range(max(start, 1), ring.size - 1):
        if ring[k] >= ring[k - 1] and ring[k] >= ring[k + 1] and ring[k] > 0.3 * central:
            peak_r = int(profile_r[k])
            break
    if peak_r < 3:
        raise MlaCalibrationError("no periodic micro-lens structure found in the white image")
    return float(peak_r)


def check_lattice_visible(white: np.ndarray) -> float:
    """Raise `MlaCalibrationError` when a white shows no periodic micro-lens structure; else its pitch (px).

    One FFT of the image's central 512 px (`_estimate_pitch`), so each of several whites can be
    checked, and named, before they are averaged.
    """
    white = np.asarray(white, dtype=np.float64)
    return _estimate_pitch(white - float(np.percentile(white, DARK_PERCENTILE)))


def micro_image_centres(white: np.ndarray, pitch_px: float | None = None) -> tuple[np.ndarray, float, int]:
    """Sub-pixel centres of the whole micro-images of a (dark-subtracted) white image.

    Micro-images cut by the sensor edge are found too, but left out: the centroid of a cut disc
    lies inside the sensor, off its lens centre (by up to a third of the pitch), and the lattice fit
    needs none of them (the lattice extrapolates to the edge lenses).

    Parameters
    ----------
    white : (H, W) float64
        White image with the dark level removed, [row=y, col=x].
    pitch_px : float, optional
        Lattice pitch (nearest-neighbour distance); estimated from the autocorrelation if
        not given.

    Returns
    -------
    centres : (N, 2) float64 [x, y] px
    pitch_px : float
    n_cut : int
        Micro-images left out because their centroid window reaches beyond the sensor edge.
    """
    if pitch_px is None:
        pitch_px = _estimate_pitch(white)
    h, w = white.shape
    # a Gaussian of a quarter pitch turns every disc, flat or vignetted, into one smooth peak at
    # its centre (a box filter left plateaus on flat discs: several maxima, off-centre starts)
    smooth = gaussian_filter(white, sigma=0.25 * pitch_px, mode="constant")
    neighbourhood = max(3, int(round(0.6 * pitch_px)) | 1)
    bright = float(np.percentile(smooth, BRIGHT_PERCENTILE))
    peaks = (smooth == maximum_filter(smooth, size=neighbourhood, mode="constant")) & (smooth > 0.3 * bright)
    window = CentroidWindow(WINDOW_FRACTION_OF_PITCH * pitch_px, refine_iterations=6)
    pad = window.reach_px + 1
    # zero padding is the dark level: windows of edge lenses reach off the sensor without error
    image = np.pad(np.clip(white, 0.0, None).astype(np.float32), pad)
    ys, xs = np.nonzero(peaks)
    xy = np.column_stack([xs, ys]).astype(np.float64)
    if xy.shape[0] < 10:
        raise MlaCalibrationError(f"found only {xy.shape[0]} micro-images in the white image")
    start = np.clip(np.rint(xy), 0, [w - 1, h - 1]).astype(np.int64)
    for _ in range(CENTRE_PASSES):  # each pass re-centres the window on the last pass's rounded centre
        result = window(image, start + pad)
        xy = np.where(np.isfinite(result.xy_px), result.xy_px - pad, xy)
        rounded = np.clip(np.rint(xy), 0, [w - 1, h - 1]).astype(np.int64)
        if np.array_equal(rounded, start):
            break
        start = rounded
    keep = result.mass > 0
    reach = window.radius_px + 1.0
    whole = (xy[:, 0] >= reach) & (xy[:, 0] <= w - 1 - reach) & (xy[:, 1] >= reach) & (xy[:, 1] <= h - 1 - reach)
    # a plateau or noise can give two maxima for one lens: they converge to one centre, keep one
    centres = xy[keep]
    inner = whole[keep]
    tree = cKDTree(centres)
    pairs = tree.query_pairs(0.3 * pitch_px, output_type="ndarray")
    unique = np.ones(centres.shape[0], dtype=bool)
    unique[pairs[:, 1]] = False
    n_cut = int(np.sum(unique & ~inner))
    return centres[unique & inner], float(pitch_px), n_cut


def lattice_vectors(centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour lattice vectors (a1, a2), 60 degrees apart, from the centres alone.

    The six nearest neighbours of every centre vote for the orientation (circular mean of
    six times their angle); the vectors are then refined by least squares over all
    neighbour displacements, each assigned to its integer lattice step.
    """
    tree = cKDTree(centres)
    distance, index = tree.query(centres, k=7)
    displacement = centres[index[:, 1:]] - centres[:, None, :]          # (N, 6, 2)
    pitch = float(np.median(distance[:, 1:]))
    near = np.abs(distance[:, 1:] - pitch) < 0.2 * pitch
    d = displacement[near]
    angle = np.arctan2(d[:, 1], d[:, 0])
    theta = np.angle(np.mean(np.exp(6j * angle))) / 6.0
    a1 = pitch * np.array([np.cos(theta), np.sin(theta)])
    a2 = pitch * np.array([np.cos(theta + np.pi / 3), np.sin(theta + np.pi / 3)])
    for _ in range(3):
        basis = np.column_stack([a1, a2])
        steps = np.rint(np.linalg.solve(basis, d.T).T)
        good = np.abs(steps).sum(axis=1) > 0
        solution, *_ = np.linalg.lstsq(steps[good], d[good], rcond=None)
        a1, a2 = solution[0], solution[1]
    return a1, a2


def fit_lattice(centres: np.ndarray, origin: np.ndarray, a1: np.ndarray, a2: np.ndarray, outlier_px: float,
                rounds: int = 5) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Assign integer indices and fit (origin, a1, a2) by linear least squares, robustly.

    Returns
    -------
    origin, a1, a2 : (2,) float64
    ij : (N, 2) int64 indices of all centres (about the given origin)
    used : (N,) bool
        Centres inside the outlier limit (and unique per index) that the fit used.
    """
    used = np.ones(centres.shape[0], dtype=bool)
    ij = np.zeros((centres.shape[0], 2), dtype=np.int64)
    for _ in range(rounds):
        basis = np.column_stack([a1, a2])
        ij = np.rint(np.linalg.solve(basis, (centres - origin).T).T).astype(np.int64)
        predicted = origin + ij @ basis.T
        residual = np.hypot(*(centres - predicted).T)
        used = residual <= outlier_px
        # two centres on one index: keep the nearer
        key = ij[:, 0] * 1_000_003 + ij[:, 1]
        order = np.lexsort((residual, key))
        first = np.ones(order.size, dtype=bool)
        first[1:] = key[order][1:] != key[order][:-1]
        unique = np.zeros(order.size, dtype=bool)
        unique[order[first]] = True
        used &= unique
        if used.sum() < 3:
            raise MlaCalibrationError("the lattice fit kept fewer than 3 micro-lenses")
        design = np.column_stack([np.ones(used.sum()), ij[used].astype(np.float64)])
        solution, *_ = np.linalg.lstsq(design, centres[used], rcond=None)
        new_origin, new_a1, new_a2 = solution
        converged = np.allclose([new_origin, new_a1, new_a2], [origin, a1, a2], atol=1e-9, rtol=0)
        origin, a1, a2 = new_origin, new_a1, new_a2
        if converged:
            break
    return origin, a1, a2, ij, used


def field_brightness(white: np.ndarray, centres: np.ndarray, classes: np.ndarray,
                     pitch_px: float) -> np.ndarray | None:
    """The white's brightness over the field (H, W), relative, or None where it is flat within `FIELD_FLAT`.

    Main-lens vignetting (cos^4, mechanical) dims the micro-images towards the corners; its gradient
    across a micro-image pulls that image's intensity-weighted centroid towards the brighter side (by
    about the disc's variance times the gradient of the log brightness: 0.03 px at a 50 % corner
    fall-off), and not by an amount the lattice can absorb. Each lens's brightness (mean within a
    quarter pitch of its centre) is fitted by ``s_c P(x, y)``: one 2-D polynomial of `FIELD_DEGREE` in
    the field for all lenses and a scale ``s_c`` per lens class (the types vignette differently).

    Parameters
    ----------
    white : (H, W) float64
        Dark-subtracted white, [row=y, col=x].
    centres : (N, 2) float64
        Centres [x, y] px of whole micro-images.
    classes : (N,) int
        Each lens's class (i + 2 j) mod 3.
    pitch_px : float
    """
    h, w = white.shape
    reach = int(np.ceil(0.25 * pitch_px))
    dy, dx = np.mgrid[-reach:reach + 1, -reach:reach + 1]
    near = np.hypot(dx, dy).ravel() <= 0.25 * pitch_px
    base = np.rint(centres).astype(np.int64)
    px = np.clip(base[:, :1] + dx.ravel()[near][None, :], 0, w - 1)
    py = np.clip(base[:, 1:] + dy.ravel()[near][None, :], 0, h - 1)
    brightness = white[py, px].mean(axis=1)
    u = (centres[:, 0] - (w - 1) / 2.0) / (w / 2.0)
    v = (centres[:, 1] - (h - 1) / 2.0) / (h / 2.0)
    powers = [(i, j) for i in range(FIELD_DEGREE + 1) for j in range(FIELD_DEGREE + 1 - i)]
    terms = np.column_stack([u**i * v**j for i, j in powers])
    coefficients = []
    for k in range(N_LENS_TYPES):  # P per class, scaled to 1 at the centre, then averaged
        mine = (classes == k) & (brightness > 0)
        if mine.sum() < 3 * len(powers):
            return None
        c, *_ = np.linalg.lstsq(terms[mine], brightness[mine], rcond=None)
        if not c[0] > 0:
            return None
        coefficients.append(c / c[0])
    c = np.mean(coefficients, axis=0)
    at_lenses = terms @ c
    if not np.all(at_lenses > 0) or at_lenses.max() / at_lenses.min() - 1.0 < FIELD_FLAT:
        return None
    grid = np.zeros((FIELD_DEGREE + 1, FIELD_DEGREE + 1))
    for (i, j), value in zip(powers, c):
        grid[j, i] = value  # rows: powers of v (y), columns: powers of u (x)
    field = np.polynomial.polynomial.polygrid2d((np.arange(h) - (h - 1) / 2.0) / (h / 2.0),
                                                (np.arange(w) - (w - 1) / 2.0) / (w / 2.0), grid)
    return np.maximum(field, 0.5 * at_lenses.min())


def radial_profile(white: np.ndarray, centres: np.ndarray, max_radius_px: float, bin_px: float = 0.25):
    """Mean white level against distance from the nearest given centre.

    Returns
    -------
    radius_px : (B,) bin centres; level : (B,) mean white value; per_lens : callable
    """
    reach = int(np.ceil(max_radius_px))
    dy, dx = np.mgrid[-reach:reach + 1, -reach:reach + 1]
    dx, dy = dx.ravel(), dy.ravel()
    base = np.rint(centres).astype(np.int64)
    px = base[:, :1] + dx[None, :]
    py = base[:, 1:] + dy[None, :]
    h, w = white.shape
    on = (px >= 0) & (px < w) & (py >= 0) & (py < h)
    r = np.hypot(px - centres[:, :1], py - centres[:, 1:])
    values = white[np.clip(py, 0, h - 1), np.clip(px, 0, w - 1)]
    keep = on & (r <= max_radius_px)
    bins = np.floor(r[keep] / bin_px).astype(np.int64)
    total = np.bincount(bins, values[keep])
    count = np.bincount(bins)
    radius = (np.arange(total.size) + 0.5) * bin_px
    with np.errstate(invalid="ignore", divide="ignore"):
        level = total / count
    return radius[count > 0], level[count > 0], (r, values, on)


def usable_radius(white: np.ndarray, centres: np.ndarray, pitch_px: float) -> float:
    """Radius (px) at which the mean micro-image profile falls to `RIM_LEVEL` of its centre."""
    radius, level, _ = radial_profile(white, centres, 0.5 * pitch_px + 2.0)
    centre_level = float(np.mean(level[radius < 0.2 * pitch_px]))
    below = np.flatnonzero((level < RIM_LEVEL * centre_level) & (radius > 0.25 * pitch_px))
    if below.size == 0:
        return float(0.5 * pitch_px)
    k = int(below[0])
    if k == 0:
        return float(radius[0])
    # linear interpolation between the last bin above and the first below
    r0, r1, l0, l1 = radius[k - 1], radius[k], level[k - 1], level[k]
    target = RIM_LEVEL * centre_level
    return float(r0 + (l0 - target) * (r1 - r0) / (l0 - l1))


def lens_falloff(white: np.ndarray, centres: np.ndarray, radius_px: float) -> np.ndarray:
    """Rim-to-centre brightness ratio of each lens (N,) (lower: stronger vignetting).

    The rim is the annulus 0.55-0.8 of the usable radius, the centre the disc within 0.3 of it.
    """
    _, _, (r, values, on) = radial_profile(white, centres, radius_px)
    centre = on & (r <= 0.3 * radius_px)
    rim = on & (r >= 0.55 * radius_px) & (r <= 0.8 * radius_px)
    centre_mean = (values * centre).sum(axis=1) / np.maximum(centre.sum(axis=1), 1)
    rim_mean = (values * rim).sum(axis=1) / np.maximum(rim.sum(axis=1), 1)
    return rim_mean / np.where(centre_mean > 0, centre_mean, np.nan)


def calibrate_mla(white_images, radius_px: float | None = None, type_phase: str = "auto",
                  pitch_px: float | None = None, dark_level: float | None = None,
                  outlier_px: float | None = None) -> MlaFit:
    """Fit the micro-lens lattice, lens types and usable radius to white images.

    Parameters
    ----------
    white_images : iterable of (H, W) arrays
        White (flat-field) images of one set-up; they are averaged.
    radius_px : float, optional
        Usable micro-image radius to store; measured from the profile when not given.
    type_phase : {'auto', 'centre'}
        'auto': type 0 is the class with the strongest vignetting fall-off, type 2 the weakest
        (thesis 3.3.2); 'centre': type 0 at the lens nearest the sensor centre, type 1 at
        origin + a1 (an assumption, for images whose lens classes look alike).
    pitch_px : float, optional
        Nearest-neighbour lens distance, if known (else from the autocorrelation).
    dark_level : float, optional
        Dark level of the white images (else their `DARK_PERCENTILE` percentile).
    outlier_px : float, optional
        Centres farther than this from the fitted lattice are left out (default 0.1 pitch).

    Raises
    ------
    MlaCalibrationError
        No lattice can be found, an unknown ``type_phase``, a radius or pitch that is not positive,
        a radius beyond the pitch, a pitch other than the lattice's (`PITCH_TOLERANCE`), or lattice
        residuals beyond `MAX_RESIDUAL_P95_FRACTION` of the pitch.
    """
    if type_phase not in TYPE_PHASES:
        raise MlaCalibrationError(f"type_phase '{type_phase}' is not one of {list(TYPE_PHASES)}")
    for name, value in (("radius_px", radius_px), ("pitch_px", pitch_px)):
        if value is not None and not (np.isfinite(value) and value > 0):
            raise MlaCalibrationError(f"{name} must be a positive number of pixels, got {value}")
    if radius_px is not None and pitch_px is not None and radius_px > pitch_px:
        raise MlaCalibrationError(f"radius_px {radius_px:g} exceeds the lens pitch {pitch_px:g} px (a micro-image's "
                                  "usable radius is at most half the pitch, plus its rim)")
    white = average_white(white_images)
    try:
        check_white(white)  # saturated, black, or a particle frame: named
    except ValueError as error:
        raise MlaCalibrationError(str(error)) from None
    dark = float(np.percentile(white, DARK_PERCENTILE)) if dark_level is None else float(dark_level)
    signal = white - dark
    if float(np.percentile(signal, BRIGHT_PERCENTILE)) <= 0:
        raise MlaCalibrationError("the white image is black: nothing brighter than its dark level")
    # the pitch first (one FFT of a 512 px patch): a radius beyond it is refused before any other work
    pitch = float(pitch_px) if pitch_px is not None else _estimate_pitch(signal)
    if radius_px is not None and radius_px > pitch:  # the per-lens windows of that radius took GBs
        raise MlaCalibrationError(f"radius_px {radius_px:g} exceeds the lens pitch, {pitch:.4g} px in the white "
                                  "image (a micro-image's usable radius is at most half the pitch, plus its rim)")
    h, w = signal.shape
    sensor_centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])

    def lattice_of(image: np.ndarray, pitch: float):
        centres, pitch, n_cut = micro_image_centres(image, pitch)
        a1, a2 = lattice_vectors(centres)
        seed = centres[int(np.argmin(np.hypot(*(centres - sensor_centre).T)))]
        limit = float(outlier_px) if outlier_px is not None else 0.1 * pitch
        return (centres, pitch, n_cut, *fit_lattice(centres, seed, a1, a2, limit))

    centres, pitch, n_cut, origin, a1, a2, ij, used = lattice_of(signal, pitch)
    field = field_brightness(signal, centres[used], np.mod(ij[used, 0] + 2 * ij[used, 1], N_LENS_TYPES), pitch)
    if field is not None:  # its gradient pulls every centroid towards the brighter side: flatten, centre again
        centres, pitch, n_cut, origin, a1, a2, ij, used = lattice_of(signal / field, pitch)
    fitted_pitch = 0.5 * (float(np.hypot(*a1)) + float(np.hypot(*a2)))
    if pitch_px is not None and abs(fitted_pitch / pitch_px - 1.0) > PITCH_TOLERANCE:
        raise MlaCalibrationError(f"pitch_px {pitch_px:g} disagrees with the fitted lattice's {fitted_pitch:.4g} px "
                                  f"(by {100 * abs(fitted_pitch / pitch_px - 1):.0f} %): give the nearest-neighbour "
                                  "lens distance, or leave it out to measure it")
    centres_used = centres[used]
    ij_used = ij[used]
    if radius_px is not None:
        radius = float(radius_px)
    else:
        radius = usable_radius(signal, origin + ij_used @ np.column_stack([a1, a2]).T, pitch)

    classes = np.mod(ij_used[:, 0] + 2 * ij_used[:, 1], N_LENS_TYPES)
    fitted = origin + ij_used @ np.column_stack([a1, a2]).T
    per_lens = lens_falloff(signal, fitted, radius)
    falloff = np.array([np.nanmedian(per_lens[classes == k]) for k in range(N_LENS_TYPES)])
    if type_phase == "auto":
        order = np.argsort(falloff)            # strongest fall-off (lowest rim/centre) first
        class_of_type0, class_of_type1 = int(order[0]), int(order[1])
    else:
        class_of_type0, class_of_type1 = 0, 1
    # move the origin onto a lens of the type-0 class, then order (a1, a2) for type 1 at origin + a1
    shift = np.array([class_of_type0, 0])
    origin = origin + shift @ np.column_stack([a1, a2]).T
    ij_used = ij_used - shift
    if np.mod(class_of_type1 - class_of_type0, N_LENS_TYPES) == 2:
        a1, a2 = a2, a1
        ij_used = ij_used[:, ::-1]
    origin, a1, a2, ij_used = _canonical(origin, a1, a2, ij_used, sensor_centre)
    types = np.mod(ij_used[:, 0] + 2 * ij_used[:, 1], N_LENS_TYPES)
    falloff_by_type = np.array([np.nanmedian(per_lens[types == t]) for t in range(N_LENS_TYPES)])
    microlens = MicroLensArray(origin, a1, a2, radius)
    predicted = origin + ij_used @ np.column_stack([a1, a2]).T
    residual = np.hypot(*(centres_used - predicted).T)
    p95 = float(np.percentile(residual, 95.0))
    if p95 > MAX_RESIDUAL_P95_FRACTION * fitted_pitch:
        raise MlaCalibrationError(f"the lattice does not fit the micro-images: residual p95 {p95:.3g} px is over "
                                  f"{100 * MAX_RESIDUAL_P95_FRACTION:.0f} % of the pitch {fitted_pitch:.4g} px "
                                  "(thesis: 0.133 px)")
    return MlaFit(microlens, centres_used, ij_used, residual, falloff_by_type, type_phase,
                  int(centres.shape[0] - centres_used.shape[0]), n_cut)


def _canonical(origin, a1, a2, ij, sensor_centre):
    """Among the three type-preserving choices of (a1, a2) (rotations by 120 degrees), the one
    whose a1 points closest to +x; the origin moved to the type-0 lens nearest the sensor centre."""
    best = None
    for _ in range(3):
        angle = abs(np.arctan2(a1[1], a1[0]))
        if best is None or angle < best[0] - 1e-9:
            best = (angle, a1.copy(), a2.copy(), ij.copy())
        # rotate by 120 degrees: a1' = a2 - a1, a2' = -a1; index (i, j) -> (i', j') = (j, -i - j)
        a1, a2 = a2 - a1, -a1
        ij = np.column_stack([ij[:, 1], -ij[:, 0] - ij[:, 1]])
    _, a1, a2, ij = best
    basis = np.column_stack([a1, a2])
    # type-0 lens nearest the sensor centre: lattice coordinates rounded to the type-0 sublattice
    target = np.linalg.solve(basis, sensor_centre - origin)
    base = np.floor(target).astype(np.int64)
    candidates = np.array([(base[0] + di, base[1] + dj) for di in range(-3, 5) for dj in range(-3, 5)])
    candidates = candidates[np.mod(candidates[:, 0] + 2 * candidates[:, 1], N_LENS_TYPES) == 0]
    positions = origin + candidates @ basis.T
    step = candidates[int(np.argmin(np.hypot(*(positions - sensor_centre).T)))]
    return origin + step @ basis.T, a1, a2, ij - step


def overlay_image(white: np.ndarray, microlens: MicroLensArray) -> np.ndarray:
    """BGR uint8 picture of the white image with the fitted lens centres coloured by type.

    Type 0 red, type 1 green, type 2 blue (as in thesis Fig. 16b).
    """
    import cv2

    h, w = white.shape
    low, high = np.percentile(white, [1.0, 99.5])
    grey = np.clip((white - low) / max(high - low, 1e-12) * 255.0, 0, 255).astype(np.uint8)
    picture = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    table = microlens.lenses(w, h)
    colours = {0: (0, 0, 255), 1: (0, 200, 0), 2: (255, 64, 0)}
    for (x, y), t in zip(table.centres_px, table.types):
        cv2.drawMarker(picture, (int(round(x)), int(round(y))), colours[int(t)], cv2.MARKER_CROSS, 5, 1)
    return picture
