"""ETC with correlation: particle images matched between neighbour lenses by cross-correlation.

The thesis's chapter 8 proposal. `EtcLocator` links particle images by the distance of their
2D centroids from each other's epipolar lines and triangulates the centroids; a particle image
cut by the micro-image border has a centroid pulled towards the lens centre, and the
triangulation amplifies that into depth errors (thesis 3.3.7, ch. 7). Here:

1. The ETC engineer's 2D stage (`EtcLocator.particle_images`: white correction, band-pass,
   peaks, aperture-symmetric centroids) gives the particle images.
2. Links come from `correlation`: masked cross-correlation of the images with the candidates
   in the same-type neighbour lenses, compared only where both apertures see, mutual best; each
   link carries the sub-pixel displacement of the two images. They enter the ETC engineer's
   triangle criterion and eq. (18) (`etc.grouping.etc_groups`) as its links.
3. Positions: least squares over every linked image at once, with each link's displacement as
   a constraint between its two images and each centroid as a weak anchor (weak for cut
   images): ``sum_links w_l |x_b - x_a - d_l|^2 + sum_images a_i |x_i - centroid_i|^2``. The
   relative positions inside a group are then the correlation's (unbiased by the border); the
   centroids of the uncut images fix where the group lies.
4. The ETC engineer's completion, robust triangulation and per-type merge run unchanged on
   the refined positions.
"""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from plen_locate.etc.config import EtcConfig
from plen_locate.etc.grouping import EpipolarLinks, etc_groups
from plen_locate.etc.lenses import N_DIRECTIONS
from plen_locate.etc.locator import EtcLocator, ParticleImages, TypeEstimates
from plen_locate.refocus.config import CorrelationEtcConfig
from plen_locate.refocus.correlation import (
    CorrelationLinks,
    PatchCorrelator,
    correlate_candidates,
    lens_type_map,
    mutual_best,
)
from plen_locate.refocus.kernels import warm_up

__all__ = ["CorrelationEtcLocator", "refine_positions", "to_epipolar_links"]

#: sharpness of a typical well-focused correlation peak: links this sharp get weight 1 / link_sigma^2
REFERENCE_SHARPNESS = 0.2


def to_epipolar_links(links: CorrelationLinks, n_images: int) -> EpipolarLinks:
    """The accepted correlation links in the ETC engineer's `EpipolarLinks` layout.

    L_e (``distance_px``) is the correlation displacement's distance from the epipolar line and
    the disparity its along-baseline length; direction k of ``first`` is direction k + 3 of
    ``second``.
    """
    partner = np.full((n_images, N_DIRECTIONS), -1, dtype=np.int64)
    distance = np.full((n_images, N_DIRECTIONS), np.nan)
    disparity = np.full((n_images, N_DIRECTIONS), np.nan)
    k = links.direction
    partner[links.first, k] = links.second
    partner[links.second, k + 3] = links.first
    distance[links.first, k] = distance[links.second, k + 3] = np.abs(links.across_px)
    disparity[links.first, k] = disparity[links.second, k + 3] = links.along_px
    return EpipolarLinks(partner, distance, disparity)


def refine_positions(xy_px: np.ndarray, anchor_weight: np.ndarray, links: CorrelationLinks,
                     link_weight: np.ndarray) -> np.ndarray:
    """Least-squares image positions from link displacements and weak centroid anchors.

    Minimises ``sum_l w_l |x_b - x_a - d_l|^2 + sum_i a_i |x_i - xy_i|^2`` over all x at once
    (a sparse, symmetric positive definite system: a weighted graph Laplacian plus the
    anchors' diagonal); images without links keep their centroid.

    Parameters
    ----------
    xy_px : (K, 2) float
        Centroids.
    anchor_weight : (K,) float, > 0
        1 / sigma^2 of each centroid.
    links : CorrelationLinks
        Accepted links (``displacement_px`` = x_second - x_first).
    link_weight : (M,) float
        1 / sigma^2 of each link's displacement.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.linalg import spsolve

    xy = np.asarray(xy_px, dtype=np.float64)
    if len(links) == 0:
        return xy.copy()
    a, b, w = links.first, links.second, np.asarray(link_weight, dtype=np.float64)
    n = xy.shape[0]
    rows = np.concatenate([a, b, a, b, np.arange(n)])
    cols = np.concatenate([a, b, b, a, np.arange(n)])
    data = np.concatenate([w, w, -w, -w, anchor_weight])
    matrix = coo_matrix((data, (rows, cols)), shape=(n, n)).tocsc()
    out = np.empty_like(xy)
    for axis in range(2):
        d = links.displacement_px[:, axis]
        rhs = anchor_weight * xy[:, axis]
        rhs += np.bincount(b, w * d, minlength=n) - np.bincount(a, w * d, minlength=n)
        out[:, axis] = spsolve(matrix, rhs)
    return out


class CorrelationEtcLocator(EtcLocator):
    """`EtcLocator` whose links and relative image positions come from cross-correlation.

    Parameters
    ----------
    calibration, white, config
        As for `EtcLocator` (its `EtcConfig` governs every stage but the linking).
    correlation : CorrelationEtcConfig, optional
    """

    def __init__(self, calibration, white: np.ndarray, config: EtcConfig | None = None,
                 correlation: CorrelationEtcConfig | None = None):
        super().__init__(calibration, white, config, keep_corrected=True)
        self.correlation = correlation or CorrelationEtcConfig()
        owner = self.graph.pixel_owner(self.width_px, self.height_px, self.usable_radius_px)
        self.type_map = lens_type_map(owner, self.graph.types)
        self._packed = PatchCorrelator.packed_types(self.type_map)
        # compile (or load the cached) correlation kernels now, not on the first frame
        warm_up()
        self.last_links: CorrelationLinks | None = None

    def type_estimates(self, images: ParticleImages) -> TypeEstimates:
        """Correlation links -> ETC triangles and eq. (18) -> refined positions -> triangulation."""
        cfg, corr = self.config, self.correlation
        start = time.perf_counter()
        links = self.correlate(images)
        epipolar = to_epipolar_links(links, images.xy_px.shape[0])
        groups = etc_groups(epipolar, cfg.disparity_tolerance_px, cfg.error_filter_epsilon,
                            cfg.error_filter_floor_px, cfg.min_views)
        anchor = np.where(images.cut, corr.cut_centroid_sigma_px, corr.centroid_sigma_px) ** -2.0
        link_weight = (np.maximum(links.sharpness, 1e-3) / REFERENCE_SHARPNESS) ** 2 / corr.link_sigma_px**2
        refined = replace(images, xy_px=refine_positions(images.xy_px, anchor, links, link_weight))
        self.last_timing_ms["grouping"] = 1e3 * (time.perf_counter() - start)
        start = time.perf_counter()
        estimates = self._triangulate(refined, groups)
        self.last_timing_ms["triangulation"] = 1e3 * (time.perf_counter() - start)
        self.last_counts.update(links=len(links), triangles=groups.n_triangles, groups=groups.n_groups,
                                estimates=len(estimates))
        self.last_links = links
        return estimates

    def correlate(self, images: ParticleImages) -> CorrelationLinks:
        """Accepted correlation links between the frame's particle images."""
        cfg, corr = self.config, self.correlation
        peaks = np.rint(images.xy_px).astype(np.int64)
        margin = int(corr.patch_radius_px) + 5
        inside = np.flatnonzero((peaks[:, 0] >= margin) & (peaks[:, 0] < self.width_px - margin)
                                & (peaks[:, 1] >= margin) & (peaks[:, 1] < self.height_px - margin))
        # the white-corrected frame of the last particle_images call, kept by the frame pass
        links = correlate_candidates(self.frame_pass.corrected, self.type_map, peaks[inside], images.lens[inside],
                                     self.graph, corr.patch_radius_px, corr.epipolar_tolerance_px,
                                     cfg.virtual_depth_min, cfg.virtual_depth_max, packed=self._packed,
                                     guide_xy_px=images.xy_px[inside], min_correlation=corr.min_correlation)
        links = mutual_best(links, inside.size, corr.min_correlation, corr.match_tolerance_px, corr.min_overlap_px,
                            cfg.virtual_depth_min, cfg.virtual_depth_max, corr.min_sharpness)
        return replace(links, first=inside[links.first], second=inside[links.second])
