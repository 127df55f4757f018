"""plen's own refocusing: virtual-depth maps and a total-focus image from one raw frame.

What RxLive does for the thesis's refocus method (3.2), after Perwass and Wietzke (thesis
reference 27), restricted to what a particle field has: signal only at particle images.

1. White correction (`plen_locate.etc.detection.WhiteCorrection`), band-pass, local maxima and
   centroids in the ETC's compiled pass (`plen_locate.etc.frame_pass.FramePass`): the particle
   images of the frame, each in its micro-image. The frame's own background (light the white
   lacks) is measured between the micro-images and removed first, as in the ETC
   (`background.GapBackground`); the white-corrected frame that the correlation and the
   rendering read is then free of it too.
2. Depth by correlation (`correlation`): every particle image against the particle images of
   its six same-type neighbour lenses near its epipolar lines; masked normalised
   cross-correlation, sub-pixel peak, mutual best links; a link of displacement d over
   baseline b gives ``v = 1 / (1 - d / b)``. Each particle image's depth is the mean of its
   links that agree with their median (a confidence-weighted vote).
3. Depth maps, one per lens type: each particle image with a depth writes it into a disc
   around its virtual point ``p = c + v (x - c)``; a pixel holds the weighted mean of the
   depths written there, 0 where none was (RxLive's "no depth").
4. Total focus: each such disc is rendered by projecting the micro-image back to the depth the
   map holds there: output pixel u samples the white-corrected frame at ``c + (u - c) / v``
   (bilinear, inside the aperture). Pixels average their samples, divided by
   ``max(views, min_render_weight)`` so that a lone wrong match renders dim; black elsewhere.

The outputs are on the sensor grid (output scale 1) and feed `RefocusLocator` unchanged.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from plen_locate.camera import N_LENS_TYPES
from plen_locate.etc.background import GapBackground
from plen_locate.etc.consistency import check_calibration_white
from plen_locate.etc.detection import CentroidWindow, WhiteCorrection, WindowSet
from plen_locate.etc.frame_pass import FramePass
from plen_locate.etc.lenses import LensGraph
from plen_locate.refocus.association import disc_offsets
from plen_locate.refocus.config import RAW_REFOCUS_CONFIG, RawDepthConfig, RefocusConfig
from plen_locate.refocus.correlation import (
    CorrelationLinks,
    PatchCorrelator,
    correlate_candidates,
    lens_type_map,
    mutual_best,
)
from plen_locate.refocus.kernels import (
    depth_discs_kernel,
    image_depths_kernel,
    link_components_kernel,
    render_kernel,
    warm_up,
)

__all__ = ["ImageDepths", "LinkGroups", "RawDepthEstimator", "RawRefocusLocator", "RefocusInputs", "image_depths",
           "link_groups"]


@dataclass(frozen=True)
class RefocusInputs:
    """What a refocusing package gives the refocus locator, made here from a raw frame.

    Attributes
    ----------
    total_focus : (H, W) float32
        Total-focus image in fractions of the white level, 0 where nothing was rendered.
    depth_maps : (3, H, W) float32
        Virtual depth per lens type, 0 = no depth.
    weight_maps : (3, H, W) float32
        Relative inverse variance of each depth (0 = none): what `RefocusLocator` weights the
        lens types by instead of their sample counts.
    """

    total_focus: np.ndarray
    depth_maps: np.ndarray
    weight_maps: np.ndarray


@dataclass(frozen=True)
class ImageDepths:
    """Depth of each particle image from its accepted links.

    Attributes
    ----------
    virtual_depth : (K,) float64
        NaN where fewer than ``min_links`` links agree.
    n_links : (K,) int64
        Links used.
    confidence : (K,) float64
        Mean correlation of those links (0 without).
    """

    virtual_depth: np.ndarray
    n_links: np.ndarray
    confidence: np.ndarray


def image_depths(links: CorrelationLinks, n_images: int, agreement: float, min_links: int,
                 compiled: bool = True) -> ImageDepths:
    """Per-image depth: mean of the image's links within ``agreement`` (relative) of their median.

    ``compiled``: one pass of `plen_locate.refocus.kernels.image_depths_kernel`; False: the
    numpy formulation (sorts and bincounts), its reference.
    """
    if compiled:
        depth = np.empty(n_images)
        n_links = np.empty(n_images, dtype=np.int64)
        confidence = np.empty(n_images)
        image_depths_kernel(links.first, links.second, links.virtual_depth, links.correlation, int(n_images),
                            float(agreement), int(min_links), depth, n_links, confidence)
        return ImageDepths(depth, n_links, confidence)
    v_link = links.virtual_depth
    image = np.concatenate([links.first, links.second])
    v = np.concatenate([v_link, v_link])
    score = np.concatenate([links.correlation, links.correlation])
    depth = np.full(n_images, np.nan)
    n_links = np.zeros(n_images, dtype=np.int64)
    confidence = np.zeros(n_images)
    if image.size == 0:
        return ImageDepths(depth, n_links, confidence)
    order = np.lexsort((v, image))
    image, v, score = image[order], v[order], score[order]
    count = np.bincount(image, minlength=n_images)
    start = np.cumsum(count) - count
    lo = start + (count - 1) // 2
    hi = start + count // 2
    has = count > 0
    median = np.full(n_images, np.nan)
    median[has] = 0.5 * (v[lo[has]] + v[hi[has]])
    agree = np.abs(v - median[image]) <= agreement * median[image]
    n_links = np.bincount(image[agree], minlength=n_images)
    total = np.bincount(image[agree], v[agree], minlength=n_images)
    confidence_sum = np.bincount(image[agree], score[agree], minlength=n_images)
    good = n_links >= max(1, int(min_links))
    depth[good] = total[good] / n_links[good]
    confidence[good] = confidence_sum[good] / n_links[good]
    n_links[~good] = 0
    return ImageDepths(depth, n_links.astype(np.int64), confidence)


class RawDepthEstimator:
    """Depth maps and total focus of raw frames of one camera.

    Parameters
    ----------
    calibration : plen_locate.calibration.Calibration
        Needs the ``microlens`` section.
    white : (H, W) array
        Averaged white image of the same set-up.
    config : RawDepthConfig, optional
    reuse_outputs : bool
        Write every frame's outputs into the same arrays, clearing only what the previous frame
        wrote (saves the page faults of ~100 MB of fresh memory per frame); the returned
        `RefocusInputs` are then valid only until the next `estimate` call.
    compiled : bool
        Correlate, vote the images' depths, write the depth discs and render with the compiled loops of
        `plen_locate.refocus.kernels` (compiled, or loaded from their cache, here); False: the
        numpy formulations, the references the tests compare the kernels with.

    Raises
    ------
    ValueError
        No micro-lens calibration, or a white image whose size differs from the sensor's.
    """

    def __init__(self, calibration, white: np.ndarray, config: RawDepthConfig | None = None,
                 reuse_outputs: bool = False, compiled: bool = True):
        white = check_calibration_white(calibration, white)
        self.config = cfg = config or RawDepthConfig()
        self.microlens = calibration.microlens
        self.width_px = int(calibration.sensor.width_px)
        self.height_px = int(calibration.sensor.height_px)
        self.graph = LensGraph(self.microlens, self.width_px, self.height_px)
        self.usable_radius_px = float(cfg.usable_radius_px or self.microlens.radius_px)
        self.owner = self.graph.pixel_owner(self.width_px, self.height_px, self.usable_radius_px)
        self.type_map = lens_type_map(self.owner, self.graph.types)
        self._packed = PatchCorrelator.packed_types(self.type_map)
        self.centroid = CentroidWindow(1.5, 0)
        self.edge_px = max(int(cfg.patch_radius_px) + 5, cfg.peak_half_width_px + 1, self.centroid.reach_px + 1)
        # the ETC's 2D pass: band-pass (noise threshold 0), peaks, lens, one plain centroid window
        self.frame_pass = FramePass(WhiteCorrection(white, cfg.white_floor, 1.0, usable_mask=self.owner >= 0),
                                    self.owner, self.graph.centres_px, WindowSet.of((self.centroid,)),
                                    cfg.background_half_width_px, 0.0, cfg.peak_threshold, cfg.peak_half_width_px,
                                    self.edge_px, bit_depth=cfg.bit_depth, keep_corrected=True,
                                    background=GapBackground.between_lenses(white, self.graph,
                                                                            self.microlens.radius_px))
        self._render_dx, self._render_dy = disc_offsets(cfg.render_radius_px)
        self._depth_dx, self._depth_dy = disc_offsets(cfg.depth_radius_px)
        self.reuse_outputs = bool(reuse_outputs)
        self.compiled = bool(compiled)
        if self.compiled:
            warm_up()
        self._outputs: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
        self._written = np.empty(1 << 16, dtype=np.int64)
        self.last_timing_ms: dict[str, float] = {}
        self.last_counts: dict[str, int] = {}
        self.last_links: CorrelationLinks | None = None
        self.last_groups: LinkGroups | None = None
        self.last_group_xy_px: np.ndarray | None = None

    @property
    def last_background_fraction(self) -> float:
        """The last frame's own background, removed before centroiding, a fraction of the white level."""
        return self.frame_pass.last_background_fraction

    def particle_images(self, frame: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Step 1 of the module docstring on one raw frame (of the sensor's size, [row=y, col=x]).

        Returns
        -------
        corrected : (H, W) float32
            The white-corrected frame (fractions of the white level; the frame pass's buffer,
            valid until the next call).
        peaks : (K, 2) int64 [x, y]
            Peak pixels of the particle images that lie in a micro-image.
        lens : (K,) int64
            Lens (`LensGraph` index) of each.
        xy_px : (K, 2) float64 [x, y]
            Their centroids.
        """
        found = self.frame_pass(frame)
        inside = found.lens >= 0
        peaks, lens = found.peaks_xy[inside], found.lens[inside]
        return found.corrected, peaks, lens, np.column_stack([found.x_px[inside], found.y_px[inside]])

    def estimate(self, frame: np.ndarray) -> RefocusInputs:
        """Depth maps and total focus of one raw frame.

        Parameters
        ----------
        frame : (H, W) uint8/uint16, [row=y, col=x]

        Raises
        ------
        ValueError
            A frame whose size differs from the calibration's sensor.
        """
        cfg = self.config
        frame = np.asarray(frame)
        if frame.shape != (self.height_px, self.width_px):
            raise ValueError(f"frame is {frame.shape[1]}x{frame.shape[0]} px, the calibration expects "
                             f"{self.width_px}x{self.height_px} px")
        timing: dict[str, float] = {}
        clock = time.perf_counter()

        def lap(stage: str) -> None:
            nonlocal clock
            now = time.perf_counter()
            timing[stage] = 1e3 * (now - clock)
            clock = now

        corrected, peaks, lens, xy = self.particle_images(frame)
        lap("images")
        links = correlate_candidates(corrected, self.type_map, peaks, lens, self.graph, cfg.patch_radius_px,
                                     cfg.epipolar_tolerance_px, cfg.virtual_depth_min, cfg.virtual_depth_max,
                                     packed=self._packed, guide_xy_px=xy, min_correlation=cfg.min_correlation,
                                     compiled=self.compiled)
        links = mutual_best(links, peaks.shape[0], cfg.min_correlation, cfg.match_tolerance_px, cfg.min_overlap_px,
                            cfg.virtual_depth_min, cfg.virtual_depth_max, cfg.min_sharpness, self.compiled)
        lap("correlation")
        centres = self.graph.centres_px[lens]
        groups = link_groups(links, xy, centres, cfg.link_agreement, cfg.position_tolerance_px, cfg.min_views,
                             self.compiled)
        group_xy = _group_virtual_points(groups, xy, centres)
        lap("groups")
        group_types = self.graph.types[lens[groups.first_image]]
        depth_maps, weight_maps = self._depth_maps(group_xy, groups.virtual_depth, groups.confidence, group_types)
        lap("depth_maps")
        total_focus = self._render(corrected, groups, group_xy, centres)
        lap("render")
        self.last_timing_ms = timing
        self.last_counts = {"images": int(peaks.shape[0]), "links": len(links), "groups": groups.n_groups,
                            "grouped_images": int(groups.image.size)}
        self.last_links = links
        self.last_groups = groups
        self.last_group_xy_px = group_xy
        return RefocusInputs(total_focus, depth_maps, weight_maps)

    # ---- outputs --------------------------------------------------------------------------
    def _output(self, name: str, size: int, written: np.ndarray | None = None) -> np.ndarray:
        """A zeroed flat float32 output of ``size``; reused outputs clear only their last writes.

        ``written``: the flat indices this frame writes, or None when the caller reports them
        after writing (`_wrote`).
        """
        if not self.reuse_outputs:
            return np.zeros(size, dtype=np.float32)
        array, previous = self._outputs.get(name, (None, None))
        if array is None or array.size != size:
            array = np.zeros(size, dtype=np.float32)
        elif previous is not None:
            array[previous] = 0.0
        self._outputs[name] = (array, written)
        return array

    def _wrote(self, name: str, written: np.ndarray) -> None:
        """Remember the flat indices an output got this frame (cleared on the next `_output`)."""
        if self.reuse_outputs:
            self._outputs[name] = (self._outputs[name][0], written)

    def _scratch(self, size: int) -> np.ndarray:
        """An int64 buffer of at least ``size`` for the flat indices a kernel writes."""
        if self._written.size < size:
            self._written = np.empty(max(size, 1), dtype=np.int64)
        return self._written

    def _discs(self, virtual_xy: np.ndarray, dx: np.ndarray, dy: np.ndarray):
        """Flat output pixels (V, P) of a disc around each point, and whether they are on the sensor."""
        base = np.rint(virtual_xy).astype(np.int64)
        px = base[:, :1] + dx[None, :]
        py = base[:, 1:] + dy[None, :]
        on = (px >= 0) & (px < self.width_px) & (py >= 0) & (py < self.height_px)
        return px, py, on

    def _depth_maps(self, group_xy, v, confidence, types):
        """One disc of each group's depth in its type's map; where discs overlap the nearer wins.

        Returns the depth maps and weight maps holding the winning group's confidence.
        """
        n_pixels = self.width_px * self.height_px
        shape = (N_LENS_TYPES, self.height_px, self.width_px)
        if self.compiled:
            depth = self._output("depth", N_LENS_TYPES * n_pixels)
            weight = self._output("weight", N_LENS_TYPES * n_pixels)
            base = np.rint(group_xy).astype(np.int64).reshape(-1, 2)
            written = self._scratch(base.shape[0] * self._depth_dx.size)
            count = depth_discs_kernel(np.ascontiguousarray(base[:, 0]), np.ascontiguousarray(base[:, 1]),
                                       v.astype(np.float32), confidence.astype(np.float32), types.astype(np.int8),
                                       self._depth_dx, self._depth_dy, self.width_px, self.height_px, depth, weight,
                                       written)
            flat = written[:count].copy()
            self._wrote("depth", flat)
            self._wrote("weight", flat)
            return depth.reshape(shape), weight.reshape(shape)
        px, py, on = self._discs(group_xy, self._depth_dx, self._depth_dy)
        flat = (types.astype(np.int64)[:, None] * n_pixels + py * self.width_px + px)[on]
        value = np.broadcast_to(v.astype(np.float32)[:, None], on.shape)[on]
        depth = self._output("depth", N_LENS_TYPES * n_pixels, flat)
        np.maximum.at(depth, flat, value)
        weight = self._output("weight", N_LENS_TYPES * n_pixels, flat)
        wins = value == depth[flat]
        weight[flat[wins]] = np.broadcast_to(confidence.astype(np.float32)[:, None], on.shape)[on][wins]
        return depth.reshape(shape), weight.reshape(shape)

    def _render(self, corrected, groups: "LinkGroups", group_xy, centres):
        """Project every grouped micro-image to its group's depth; groups' discs overlap by maximum.

        Each group's micro-images are sampled at ``c + (u - c) / v`` for the output pixels u of
        its disc and averaged (divided by ``max(views, min_render_weight)``); where discs of
        different groups overlap the brighter rendering is kept.
        """
        n_pixels = self.width_px * self.height_px
        if groups.image.size == 0:
            return self._output("focus", n_pixels, np.zeros(0, np.int64)).reshape(self.height_px, self.width_px)
        order = np.argsort(groups.group, kind="stable")
        image, group = groups.image[order], groups.group[order]
        c = centres[image].astype(np.float32)
        if self.compiled:
            focus = self._output("focus", n_pixels)
            base = np.rint(group_xy).astype(np.int64)
            starts = np.searchsorted(group, np.arange(groups.n_groups + 1))
            written = self._scratch(groups.n_groups * self._render_dx.size)
            count = render_kernel(np.ascontiguousarray(corrected, dtype=np.float32), self.width_px, self.height_px,
                                  starts, np.ascontiguousarray(c[:, 0]), np.ascontiguousarray(c[:, 1]),
                                  np.ascontiguousarray(base[:, 0]), np.ascontiguousarray(base[:, 1]),
                                  (1.0 / groups.virtual_depth).astype(np.float32), self._render_dx, self._render_dy,
                                  float(self.usable_radius_px - 0.5), float(max(self.config.min_render_weight, 1.0)),
                                  focus, written)
            self._wrote("focus", written[:count].copy())
            return focus.reshape(self.height_px, self.width_px)
        inverse = (1.0 / groups.virtual_depth[group]).astype(np.float32)[:, None]
        base = np.rint(group_xy).astype(np.int32)
        # sample position relative to the lens centre: (u - c) / v, u = base + offset
        relative = base[group].astype(np.float32) - c
        rx = (relative[:, :1] + self._render_dx.astype(np.float32)[None, :]) * inverse
        ry = (relative[:, 1:] + self._render_dy.astype(np.float32)[None, :]) * inverse
        limit = np.float32(self.usable_radius_px - 0.5)  # bilinear samples stay inside the aperture
        inside = (rx * rx + ry * ry <= limit * limit).astype(np.float32)
        rx += c[:, :1]
        ry += c[:, 1:]
        samples = cv2.remap(corrected, rx, ry, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        samples *= inside
        starts = np.flatnonzero(np.r_[True, group[1:] != group[:-1]])
        total = np.add.reduceat(samples, starts, axis=0)
        views = np.add.reduceat(inside, starts, axis=0)
        value = total / np.maximum(views, np.float32(max(self.config.min_render_weight, 1.0)))
        rendered = group[starts]
        px = base[rendered, :1] + self._render_dx.astype(np.int32)[None, :]
        py = base[rendered, 1:] + self._render_dy.astype(np.int32)[None, :]
        on = (px >= 0) & (px < self.width_px) & (py >= 0) & (py < self.height_px) & (views > 0)
        flat = (py * np.int32(self.width_px) + px)[on]
        focus = self._output("focus", n_pixels, flat)
        np.maximum.at(focus, flat, value[on])
        return focus.reshape(self.height_px, self.width_px)


@dataclass(frozen=True)
class LinkGroups:
    """Particle images joined by consistent links: one group per (particle, lens type).

    Attributes
    ----------
    image : (M,) int64
        Member images (index into the frame's particle images).
    group : (M,) int64
        Group of each member, 0..n_groups-1.
    virtual_depth : (G,) float64
        Depth of the group: the mean of its consistent links' 1/v, each weighted by its
        correlation peak's squared sharpness (a peak's position error scales with 1 / sharpness).
    confidence : (G,) float64
        Inverse variance of that depth up to a common factor: sum of the weights / v^4
        (``sigma_v = v^2 sigma_d / b``).
    n_views : (G,) int64
        Members of each group.
    n_links : (G,) int64
    first_image : (G,) int64
        One member of each group (its lens gives the group's type).
    n_groups : int
    """

    image: np.ndarray
    group: np.ndarray
    virtual_depth: np.ndarray
    confidence: np.ndarray
    n_views: np.ndarray
    n_links: np.ndarray
    first_image: np.ndarray
    n_groups: int


def link_groups(links: CorrelationLinks, xy_px: np.ndarray, centres_px: np.ndarray, agreement: float,
                position_tolerance_px: float, min_views: int, compiled: bool = True) -> LinkGroups:
    """Join particle images through the links that agree with both of their images.

    Each image's depth v_i is first voted by its own links (`image_depths`) and gives the image's
    virtual point ``p_i = c_i + v_i (x_i - c_i)``. A link is consistent when its depth lies
    within ``agreement`` (relative) of both images' depths and the two virtual points lie within
    ``v * position_tolerance_px`` of each other (the tolerance of a micro-image position, scaled
    to the virtual image): a link that paired images of two different particles fails one of
    the two. Connected components of the consistent links with at least ``min_views`` images are
    the groups.

    Parameters
    ----------
    links : CorrelationLinks
    xy_px : (K, 2) float
        Sub-pixel positions of all particle images.
    centres_px : (K, 2) float
        Centre of each image's micro-lens.
    agreement, position_tolerance_px : float
    min_views : int
    compiled : bool
        Vote the images' depths and find the components with the compiled loops
        (`image_depths`, `plen_locate.refocus.kernels.link_components_kernel`, union-find);
        False: numpy and scipy's connected_components, their references.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n_images = xy_px.shape[0]
    empty = LinkGroups(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0), np.zeros(0, np.int64),
                       np.zeros(0, np.int64), np.zeros(0, np.int64), 0)
    if len(links) == 0:
        return empty
    depths = image_depths(links, n_images, agreement, 1, compiled)
    v_image = depths.virtual_depth
    with np.errstate(invalid="ignore"):
        points = centres_px + v_image[:, None] * (xy_px - centres_px)
        v = links.virtual_depth
        apart = np.hypot(*(points[links.first] - points[links.second]).T)
        consistent = ((np.abs(v - v_image[links.first]) <= agreement * v)
                      & (np.abs(v - v_image[links.second]) <= agreement * v)
                      & (apart <= v * position_tolerance_px))
    a, b, v = links.first[consistent], links.second[consistent], v[consistent]
    # a correlation peak's position error scales with 1 / its curvature: weights 1 / sigma_d^2
    score = np.maximum(links.sharpness[consistent], 1e-3) ** 2
    if a.size == 0:
        return empty
    if compiled:
        group_of_image = np.empty(n_images, dtype=np.int64)
        n_groups = link_components_kernel(a, b, int(min_views), group_of_image)
        if n_groups == 0:
            return empty
        member = np.flatnonzero(group_of_image >= 0)
        group = group_of_image[member]
        link_group = group_of_image[a]
    else:
        graph = coo_matrix((np.ones(a.size), (a, b)), shape=(n_images, n_images))
        _, label = connected_components(graph, directed=False)
        member = np.unique(np.concatenate([a, b]))
        size = np.bincount(label[member], minlength=n_images)
        member = member[size[label[member]] >= min_views]
        if member.size == 0:
            return empty
        kept_labels, group = np.unique(label[member], return_inverse=True)
        n_groups = kept_labels.size
        remap = np.full(n_images, -1, dtype=np.int64)
        remap[kept_labels] = np.arange(n_groups)
        link_group = remap[label[a]]
    keep = link_group >= 0
    link_group, v, score = link_group[keep], v[keep], score[keep]
    # weighted mean of the links' u = 1/v (the disparity is linear in u: d = b (1 - u))
    weight_sum = np.bincount(link_group, score, minlength=n_groups)
    depth = weight_sum / np.bincount(link_group, score / v, minlength=n_groups)
    n_links = np.bincount(link_group, minlength=n_groups)
    # inverse variance of v: sigma_v = v^2 sigma_d / b, sigma_d^2 ~ 1 / sum of weights
    confidence = weight_sum / depth**4
    n_views = np.bincount(group, minlength=n_groups)
    first_image = np.full(n_groups, -1, dtype=np.int64)
    first_image[group[::-1]] = member[::-1]
    return LinkGroups(member, group.astype(np.int64), depth, confidence, n_views.astype(np.int64),
                      n_links.astype(np.int64), first_image, int(n_groups))


def _group_virtual_points(groups: LinkGroups, xy: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Mean virtual point ``c + v (x - c)`` of each group's images at the group's depth."""
    if groups.n_groups == 0:
        return np.zeros((0, 2))
    v = groups.virtual_depth[groups.group]
    c = centres[groups.image]
    points = c + v[:, None] * (xy[groups.image] - c)
    count = np.maximum(groups.n_views, 1)
    return np.column_stack([np.bincount(groups.group, points[:, k], minlength=groups.n_groups) / count
                            for k in range(2)])


class RawRefocusLocator:
    """Raw frame -> particle table: `RawDepthEstimator` then `RefocusLocator` (``locate --method refocus-raw``).

    Parameters
    ----------
    calibration, white
        As for `RawDepthEstimator`.
    raw : RawDepthConfig, optional
    refocus : RefocusConfig, optional
        Settings of the locator on the estimated total focus (output scale 1, sensor pixels);
        default `RAW_REFOCUS_CONFIG`.
    """

    def __init__(self, calibration, white: np.ndarray, raw: RawDepthConfig | None = None,
                 refocus: RefocusConfig | None = None):
        from plen_locate.refocus.locator import RefocusLocator

        self.estimator = RawDepthEstimator(calibration, white, raw, reuse_outputs=True)
        self.locator = RefocusLocator(calibration, refocus or RAW_REFOCUS_CONFIG)
        self.last_inputs: RefocusInputs | None = None  # valid until the next frame
        self.last_timing_ms: dict[str, float] = {}

    @property
    def last_background_fraction(self) -> float:
        """The last frame's own background (`RawDepthEstimator.last_background_fraction`)."""
        return self.estimator.last_background_fraction

    def locate(self, frame: np.ndarray) -> np.ndarray:
        """Particle table of one raw frame (ValueError for a frame of the wrong size)."""
        inputs = self.estimator.estimate(frame)
        table = self.locator.locate(inputs.total_focus, inputs.depth_maps, inputs.weight_maps)
        self.last_inputs = inputs
        self.last_timing_ms = {**{f"depth.{k}": v for k, v in self.estimator.last_timing_ms.items()},
                               **{f"locate.{k}": v for k, v in self.locator.last_timing_ms.items()}}
        return table
