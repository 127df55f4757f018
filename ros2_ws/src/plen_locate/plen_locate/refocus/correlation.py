"""Matching particle images between same-type neighbour micro-images by cross-correlation.

A virtual point p at virtual depth v appears in the lens centred at c at ``x = c + (p - c) / v``,
so its images in two lenses of one type a baseline b apart are displaced by
``d = b (1 - 1/v)``: along the baseline (the epipolar line) by an amount that gives the depth,
``v = 1 / (1 - |d| / |b|)``. This module measures d by normalised cross-correlation of small
patches around particle images (Perwass and Wietzke's approach, thesis reference 27) instead of
differencing 2D centroids (the thesis's chapter 8 proposal):

* Candidates: every particle image (integer peak) in the neighbour lens within a tolerance of
  the epipolar line and inside the depth range.
* Score: the correlation of the (2r+1)^2 template around the first image with the window
  around the candidate at the 3 x 3 integer shifts about their peak displacement, each
  restricted to the pixels that lie inside *both* micro-images' apertures. A particle cut by
  the aperture border is compared only on its visible part, so the best shift is not pulled
  towards the lens centre the way a centroid is.
* Sub-pixel: 2D Gaussian fit (least-squares quadratic in the log) to the 3 x 3 correlation
  values (`peak_of_grid`); a peak nearer another shift moves the grid there once and refits.
* Confidence: the correlation peak value; links keep only mutual best candidates.

The pairs of a frame are scored by a compiled loop (`plen_locate.refocus.kernels`), one pair
at a time in float64; `PatchCorrelator` is the same scoring batched in numpy chunks ((pairs, 9,
P) float32 arrays), kept as its reference (``correlate_candidates(..., compiled=False)``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plen_locate.etc.lenses import LensGraph, LensRuns
from plen_locate.refocus.kernels import candidate_pairs_kernel, correlate_pairs_kernel, mutual_best_kernel

__all__ = ["CorrelationLinks", "PatchCorrelator", "candidate_pairs", "correlate_candidates",
           "lens_type_map", "mutual_best", "virtual_depth_of"]

#: pairs scored per chunk (bounds the temporaries to ~50 MB at r = 3)
_CHUNK_PAIRS = 16384


def virtual_depth_of(along_px, baseline_px):
    """v = 1 / (1 - d / b) from the along-baseline displacement d of a baseline b (px)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return 1.0 / (1.0 - np.asarray(along_px, dtype=np.float64) / np.asarray(baseline_px, dtype=np.float64))


@dataclass(frozen=True)
class CorrelationLinks:
    """Scored pairs of particle images in same-type neighbour lenses.

    Attributes
    ----------
    first, second : (M,) int64
        Image indices; ``second`` lies in the neighbour of ``first``'s lens in ``direction``.
    direction : (M,) int64
        Forward direction 0..2 of `LensGraph` (the pair seen from ``second`` is direction + 3).
    displacement_px : (M, 2) float64
        Sub-pixel ``x_second - x_first`` [x, y] from the correlation peak.
    along_px, across_px : (M,) float64
        Its components along the baseline (the disparity) and across it (epipolar residual).
    baseline_px : (M,) float64
        Length of the baseline.
    correlation : (M,) float64
        Normalised cross-correlation at the peak (confidence, <= 1).
    sharpness : (M,) float64
        How much the correlation falls one pixel away from the peak (the smaller of the drops
        across x and y, each ``c0 - (c- + c+) / 2``): near 0 for flat or blurred patches,
        whose displacement the correlation cannot fix.
    overlap_px : (M,) int64
        Pixels compared (inside both apertures) at the peak.
    """

    first: np.ndarray
    second: np.ndarray
    direction: np.ndarray
    displacement_px: np.ndarray
    along_px: np.ndarray
    across_px: np.ndarray
    baseline_px: np.ndarray
    correlation: np.ndarray
    sharpness: np.ndarray
    overlap_px: np.ndarray

    def __len__(self) -> int:
        return int(self.first.shape[0])

    def subset(self, rows) -> "CorrelationLinks":
        return CorrelationLinks(*(getattr(self, f)[rows] for f in self.__dataclass_fields__))

    @property
    def virtual_depth(self) -> np.ndarray:
        """Depth of each pair, ``1 / (1 - along / baseline)``."""
        return virtual_depth_of(self.along_px, self.baseline_px)


def candidate_pairs(xy_px: np.ndarray, lens: np.ndarray, graph: LensGraph, tolerance_px: float,
                    virtual_depth_min: float, virtual_depth_max: float, compiled: bool = True):
    """Pairs (first, second, direction) of images near each other's epipolar line.

    ``second`` lies in the forward neighbour (direction 0..2) of ``first``'s lens, within
    ``tolerance_px`` of the epipolar line through ``first`` and with an along-baseline
    displacement that gives a depth in the range (widened by the tolerance). Ordered by
    direction, then first, then second. ``compiled``: one pass of
    `plen_locate.refocus.kernels.candidate_pairs_kernel`; False: the numpy formulation, its
    reference.
    """
    k_images = xy_px.shape[0]
    empty = (np.zeros(0, np.int64),) * 3
    if k_images == 0:
        return empty
    runs = LensRuns.of(lens, graph.n_lenses)
    order, start, count = runs.order, runs.start, runs.count
    xy = np.asarray(xy_px, dtype=np.float64)
    if compiled:
        vectors = graph.direction_vectors_px[:3]
        length = np.array([float(np.hypot(*vector)) for vector in vectors])
        unit = vectors / length[:, None]
        along_min = (1.0 - 1.0 / virtual_depth_min) * length - tolerance_px
        along_max = (1.0 - 1.0 / virtual_depth_max) * length + tolerance_px
        lens = np.asarray(lens, dtype=np.int64)
        arguments = (np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1]), lens, graph.neighbours, order,
                     start, count, np.ascontiguousarray(unit[:, 0]), np.ascontiguousarray(unit[:, 1]), along_min,
                     along_max, float(tolerance_px))
        forward = graph.neighbours[lens, :3]
        capacity = int(np.where(forward >= 0, count[np.maximum(forward, 0)], 0).sum()) + 1
        pairs = tuple(np.empty(capacity, np.int64) for _ in range(3))
        m = candidate_pairs_kernel(*arguments, *pairs)
        return tuple(pair[:m].copy() for pair in pairs)
    firsts, seconds, directions = [], [], []
    for k in range(3):
        vector = graph.direction_vectors_px[k]
        length = float(np.hypot(*vector))
        ex, ey = vector / length
        neighbour = graph.neighbours[lens, k]
        has = np.flatnonzero(neighbour >= 0)
        n = count[neighbour[has]]
        total = int(n.sum())
        if total == 0:
            continue
        first = np.repeat(has, n)
        begin = np.cumsum(n) - n
        second = order[np.repeat(start[neighbour[has]] - begin, n) + np.arange(total)]
        dx = xy[second, 0] - xy[first, 0]
        dy = xy[second, 1] - xy[first, 1]
        along = dx * ex + dy * ey
        across = dx * ey - dy * ex
        ok = ((np.abs(across) <= tolerance_px)
              & (along >= (1.0 - 1.0 / virtual_depth_min) * length - tolerance_px)
              & (along <= (1.0 - 1.0 / virtual_depth_max) * length + tolerance_px))
        firsts.append(first[ok])
        seconds.append(second[ok])
        directions.append(np.full(int(ok.sum()), k, dtype=np.int64))
    if not firsts:
        return empty
    return np.concatenate(firsts), np.concatenate(seconds), np.concatenate(directions)


#: the shifts scored around a window centre, (dx, dy) row by row
GRID_SHIFTS = np.array([(dx, dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1)], dtype=np.int64)
#: index of the zero shift and of its four neighbours in `GRID_SHIFTS`
_CENTRE, _LEFT, _RIGHT, _UP, _DOWN = 4, 3, 5, 1, 7
# least-squares fit of z = a + b x + c y + d x^2 + e x y + f y^2 to the nine grid values
_QUADRATIC_FIT = np.linalg.pinv(np.column_stack([np.ones(9), GRID_SHIFTS[:, 0], GRID_SHIFTS[:, 1],
                                                 GRID_SHIFTS[:, 0] ** 2, GRID_SHIFTS[:, 0] * GRID_SHIFTS[:, 1],
                                                 GRID_SHIFTS[:, 1] ** 2]).astype(np.float64))


def peak_of_grid(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel peak of correlation values on the 3 x 3 grid of shifts, by a 2D Gaussian fit.

    ``values`` (M, 9) in `GRID_SHIFTS` order. The logarithm of the values (a Gaussian peak is
    a quadratic in it) is fitted by least squares with a full quadratic, whose stationary
    point is the peak; where a value is not positive the values themselves are fitted. Returns
    the offsets (M, 2) [dx, dy] from the grid centre and whether the fit has a maximum (M,).
    """
    positive = np.all(values > 1e-3, axis=1)
    z = np.where(positive[:, None], np.log(np.maximum(values, 1e-3)), values)
    _, b, c, d, e, f = (_QUADRATIC_FIT @ z.T)
    det = 4.0 * d * f - e * e
    with np.errstate(divide="ignore", invalid="ignore"):
        dx = (e * c - 2.0 * f * b) / det
        dy = (e * b - 2.0 * d * c) / det
    maximum = (d < 0) & (det > 0) & np.isfinite(dx) & np.isfinite(dy)
    return np.column_stack([np.where(maximum, dx, 0.0), np.where(maximum, dy, 0.0)]), maximum


def lens_type_map(owner: np.ndarray, lens_types: np.ndarray) -> np.ndarray:
    """(H, W) int8: lens type of the usable aperture holding each pixel, -1 outside all apertures."""
    owner = np.asarray(owner)
    types = np.where(owner >= 0, np.asarray(lens_types, dtype=np.int8)[np.maximum(owner, 0)], -1)
    return types.astype(np.int8)


class PatchCorrelator:
    """Masked normalised cross-correlation of patches of one image, batched over pairs.

    Parameters
    ----------
    image : (H, W) float32
        White-corrected frame.
    type_map : (H, W) int8
        `lens_type_map`: the lens type of the aperture each pixel lies in, -1 outside.
    patch_radius_px : int
        The template is (2r+1)^2 pixels.

    Notes
    -----
    A patch around a particle image in a lens of type t is masked to the pixels of type-t
    apertures: a patch reaches at most into the adjacent micro-images, which are always of
    another type (same-type lenses are sqrt(3) pitches apart), so this is the lens's own
    aperture. Value and type travel packed in one complex64 per pixel (one gather per patch).
    Each pair is scored at the nine shifts of `GRID_SHIFTS` (what the 2D sub-pixel fit
    needs); the (2r+3)^2 window is gathered once and the shifted sub-windows are taken from it
    with one precomputed index table, so every product is over contiguous memory.
    """

    def __init__(self, image: np.ndarray, type_map: np.ndarray, patch_radius_px: int,
                 packed: np.ndarray | None = None):
        self.height, self.width = image.shape
        if packed is None or packed.size != image.size:
            packed = np.empty(image.size, dtype=np.complex64)
            packed.imag = np.asarray(type_map, dtype=np.float32).reshape(-1) + 1.0
        packed.real = np.asarray(image, dtype=np.float32).reshape(-1)
        self.packed = packed
        r = int(patch_radius_px)
        self.r = r
        side, big = 2 * r + 1, 2 * r + 3
        dy, dx = np.mgrid[-r:r + 1, -r:r + 1]
        self.template_offsets = (dy * self.width + dx).ravel()
        ey, ex = np.mgrid[-r - 1:r + 2, -r - 1:r + 2]
        self.window_offsets = (ey * self.width + ex).ravel()
        yy, xx = np.mgrid[0:side, 0:side]
        self.shift_index = np.concatenate([((yy + 1 + sy) * big + (xx + 1 + sx)).ravel()
                                           for sx, sy in GRID_SHIFTS])
        self.n_pixels = side * side
        self.margin = r + 4  # windows (rounded guide, moved once) stay on the sensor this far from the edge

    @staticmethod
    def packed_types(type_map: np.ndarray) -> np.ndarray:
        """A reusable packed buffer with the type map already in place (pass as ``packed``)."""
        packed = np.zeros(np.size(type_map), dtype=np.complex64)
        packed.imag = np.asarray(type_map, dtype=np.float32).reshape(-1) + 1.0
        return packed

    def _gather(self, base: np.ndarray, offsets: np.ndarray, lens_type: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pixels = self.packed[base[:, None] + offsets[None, :]]
        mask = (pixels.imag == (lens_type[:, None] + 1).astype(np.float32)).astype(np.float32)
        return pixels.real * mask, mask

    def templates(self, peaks_xy: np.ndarray, lens_type: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Masked template values (K, P) and masks (K, P) float32 of every image."""
        base = peaks_xy[:, 1].astype(np.int64) * self.width + peaks_xy[:, 0]
        return self._gather(base, self.template_offsets, lens_type)

    def score(self, template: np.ndarray, template_mask: np.ndarray, centre_xy: np.ndarray,
              lens_type: np.ndarray, template_energy: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Correlation (M, 9) at `GRID_SHIFTS` and overlap (M,) at the centre of templates with windows.

        ``centre_xy`` (M, 2) int is the window centre (the candidate's position for shift 0);
        ``template_energy`` the squared template values (computed when not given).
        """
        m = centre_xy.shape[0]
        base = centre_xy[:, 1].astype(np.int64) * self.width + centre_xy[:, 0]
        window, window_mask = self._gather(base, self.window_offsets, lens_type)
        shape = (m, GRID_SHIFTS.shape[0], self.n_pixels)
        shifted = np.take(window, self.shift_index, axis=1).reshape(shape)
        shifted_mask = np.take(window_mask, self.shift_index, axis=1).reshape(shape)
        squared = template * template if template_energy is None else template_energy
        numerator = np.einsum("mp,msp->ms", template, shifted)
        template_part = np.einsum("mp,msp->ms", squared, shifted_mask)
        np.square(shifted, out=shifted)
        window_part = np.einsum("mp,msp->ms", template_mask, shifted)
        overlap = np.einsum("mp,mp->m", template_mask, shifted_mask[:, _CENTRE])
        with np.errstate(invalid="ignore", divide="ignore"):
            correlation = numerator / np.sqrt(template_part * window_part)
        return np.where(np.isfinite(correlation), correlation, -1.0), overlap


def correlate_candidates(image: np.ndarray, type_map: np.ndarray, peaks_xy: np.ndarray, lens: np.ndarray,
                         graph: LensGraph, patch_radius_px: int, tolerance_px: float, virtual_depth_min: float,
                         virtual_depth_max: float, packed: np.ndarray | None = None,
                         guide_xy_px: np.ndarray | None = None, min_correlation: float = -1.0,
                         compiled: bool = True) -> CorrelationLinks:
    """Score every candidate pair of particle images by masked cross-correlation.

    Parameters
    ----------
    image : (H, W) float32
        White-corrected frame.
    type_map : (H, W) int8
        `lens_type_map` of the usable apertures.
    peaks_xy : (K, 2) int
        Integer particle-image positions [x, y] (template centres), at least
        ``patch_radius_px + 5`` from the edge.
    lens : (K,) int64
        Their lenses (index into ``graph``, all >= 0).
    graph : LensGraph
    patch_radius_px : int
    tolerance_px : float
        Candidates' largest distance from the epipolar line (integer positions).
    virtual_depth_min, virtual_depth_max : float
    packed : complex64 buffer, optional
        `PatchCorrelator.packed_types` of ``type_map``, reused between frames (numpy path only).
    guide_xy_px : (K, 2) float, optional
        Sub-pixel positions (e.g. small-window centroids) of the images: candidates are chosen
        with them and the first window sits at their rounded displacement, which spares most
        pairs a second scoring pass.
    min_correlation : float
        Pairs whose best correlation is below it are not re-scored around a better shift
        (they are rejected by `mutual_best` anyway).
    compiled : bool
        Score with the compiled per-pair loop (`plen_locate.refocus.kernels`, float64 sums);
        False: the batched numpy formulation (`PatchCorrelator`, float32), the reference the
        tests compare the kernel with.

    Returns
    -------
    CorrelationLinks
        Every candidate with its sub-pixel displacement and score (unfiltered; see `mutual_best`).
    """
    peaks_xy = np.asarray(peaks_xy, dtype=np.int64).reshape(-1, 2)
    lens = np.asarray(lens, dtype=np.int64)
    guide = peaks_xy.astype(np.float64) if guide_xy_px is None else np.asarray(guide_xy_px, dtype=np.float64)
    first, second, direction = candidate_pairs(guide, lens, graph, tolerance_px, virtual_depth_min,
                                               virtual_depth_max, compiled)
    m = first.size
    image_type = graph.types[lens]
    shift = np.zeros((m, 2), dtype=np.int64)
    correlation = np.full(m, -1.0)
    sharpness = np.zeros(m)
    overlap = np.zeros(m, dtype=np.int64)
    offset = np.zeros((m, 2))
    centre = peaks_xy[first] + np.rint(guide[second] - guide[first]).astype(np.int64)
    if compiled:
        height, width = image.shape
        correlate_pairs_kernel(np.ascontiguousarray(image, dtype=np.float32).reshape(-1),
                               np.ascontiguousarray(type_map, dtype=np.int8).reshape(-1), width, height,
                               int(patch_radius_px), np.ascontiguousarray(peaks_xy[:, 0]),
                               np.ascontiguousarray(peaks_xy[:, 1]), image_type.astype(np.int8), first, second,
                               np.ascontiguousarray(centre[:, 0]), np.ascontiguousarray(centre[:, 1]),
                               np.argsort(first, kind="stable"), _QUADRATIC_FIT, float(min_correlation), shift,
                               correlation, sharpness, overlap, offset)
    else:
        _score_pairs_numpy(PatchCorrelator(image, type_map, patch_radius_px, packed), peaks_xy, image_type, first,
                           second, centre, min_correlation, shift, correlation, sharpness, overlap, offset)
    displacement = (centre + shift - peaks_xy[first]).astype(np.float64) + offset
    vectors = graph.direction_vectors_px[direction]
    length = np.hypot(vectors[:, 0], vectors[:, 1])
    ex, ey = vectors[:, 0] / np.maximum(length, 1e-12), vectors[:, 1] / np.maximum(length, 1e-12)
    along = displacement[:, 0] * ex + displacement[:, 1] * ey
    across = displacement[:, 0] * ey - displacement[:, 1] * ex
    return CorrelationLinks(first, second, direction, displacement, along, across, length, correlation, sharpness,
                            overlap)


def _score_pairs_numpy(correlator: PatchCorrelator, peaks_xy, image_type, first, second, centre, min_correlation,
                       shift, correlation, sharpness, overlap, offset) -> None:
    """`correlate_candidates`'s scoring, batched in numpy chunks; fills the outputs in place.

    The reference formulation of `plen_locate.refocus.kernels.correlate_pairs_kernel`.
    """
    templates, template_masks = correlator.templates(peaks_xy, image_type)
    energies = templates * templates
    pending = np.arange(first.size)
    for attempt in range(2):
        moved = []
        for chunk in np.array_split(pending, max(1, int(np.ceil(pending.size / _CHUNK_PAIRS)))):
            if chunk.size == 0:
                continue
            rows = first[chunk]
            c, o = correlator.score(templates[rows], template_masks[rows], centre[chunk] + shift[chunk],
                                    image_type[second[chunk]], energies[rows])
            peak, has_peak = peak_of_grid(c)
            correlation[chunk] = c[:, _CENTRE]
            overlap[chunk] = o.astype(np.int64)
            offset[chunk] = peak
            sharpness[chunk] = np.minimum(c[:, _CENTRE] - 0.5 * (c[:, _LEFT] + c[:, _RIGHT]),
                                          c[:, _CENTRE] - 0.5 * (c[:, _UP] + c[:, _DOWN]))
            far = ~has_peak | (np.abs(peak).max(axis=1) > 0.6)
            if attempt == 0:
                # the peak lies nearer another shift: centre the grid there and fit again
                # (pairs that correlate poorly everywhere are not followed further)
                moving = far & (c.max(axis=1) >= min_correlation)
                step = np.where(has_peak[:, None], np.clip(np.rint(peak), -1, 1),
                                GRID_SHIFTS[np.argmax(c, axis=1)]).astype(np.int64)
                shift[chunk[moving]] += step[moving]
                moved.append(chunk[moving])
            else:
                # still no peak near the grid centre: none within reach
                correlation[chunk[~has_peak | (np.abs(peak).max(axis=1) > 1.0)]] = -1.0
        pending = np.concatenate(moved) if moved else pending[:0]
        if pending.size == 0:
            return


def mutual_best(links: CorrelationLinks, n_images: int, min_correlation: float, tolerance_px: float,
                min_overlap_px: int, virtual_depth_min: float, virtual_depth_max: float,
                min_sharpness: float = 0.0, compiled: bool = True) -> CorrelationLinks:
    """Accepted links: good enough, and each image's best partner in that direction both ways.

    A link is accepted when its correlation is at least ``min_correlation`` and its peak at
    least ``min_sharpness`` sharp, it compared at least ``min_overlap_px`` pixels, its sub-pixel
    displacement lies within ``tolerance_px`` of the epipolar line and gives a depth in range,
    and no other accepted candidate of either image in the same direction correlates better.
    ``compiled``: one pass of `plen_locate.refocus.kernels.mutual_best_kernel`; False: the
    numpy formulation, its reference.
    """
    v = links.virtual_depth
    if compiled:
        keep = np.empty(len(links), np.int64)
        n = mutual_best_kernel(links.first, links.second, links.direction, links.correlation, links.sharpness,
                               links.overlap_px, links.across_px, v, int(n_images), float(min_correlation),
                               float(min_sharpness), int(min_overlap_px), float(tolerance_px),
                               float(virtual_depth_min), float(virtual_depth_max), keep)
        return links.subset(keep[:n])
    ok = ((links.correlation >= min_correlation) & (links.sharpness >= min_sharpness)
          & (links.overlap_px >= min_overlap_px)
          & (np.abs(links.across_px) <= tolerance_px) & np.isfinite(v)
          & (v >= virtual_depth_min) & (v <= virtual_depth_max))
    good = links.subset(np.flatnonzero(ok))
    if len(good) == 0:
        return good
    score = good.correlation
    key_first = good.first * 3 + good.direction
    key_second = good.second * 3 + good.direction
    best_first = np.full(n_images * 3, -np.inf)
    np.maximum.at(best_first, key_first, score)
    best_second = np.full(n_images * 3, -np.inf)
    np.maximum.at(best_second, key_second, score)
    keep = (score == best_first[key_first]) & (score == best_second[key_second])
    good = good.subset(np.flatnonzero(keep))
    # exact ties would give an image two partners in one direction: keep the first
    _, unique = np.unique(good.first * 3 + good.direction, return_index=True)
    good = good.subset(np.sort(unique))
    _, unique = np.unique(good.second * 3 + good.direction, return_index=True)
    return good.subset(np.sort(unique))
