"""`RefocusLocator`: total-focus image + per-type depth maps -> particle table (thesis 3.2).

1. 2D location on the total-focus image with the ETC engineer's core
   (`plen_locate.etc.detection`: eq. 13 band-pass, local maxima, eq. 15-16 centroids).
2. Depth per particle and lens type from the maps (`association.associate_depths`:
   samples within a radius, iterative 2-sigma rejection about the median, minimum count,
   overlapping circles resolved in favour of the nearer particle).
3. Per lens type, the metric model maps (x_px, y_px, v_t) to object space; the particle is
   the mean of the types' points weighted by their surviving sample counts (thesis
   Appendix B, JH_PhysConvert).

The table is `plen_locate.particles.PARTICLE_TABLE_DTYPE`, the ETC locator's, so the tracker
and the CSV cannot tell the methods apart. Column meanings for this method:

x_px, y_px
    Particle centre on the sensor grid (the total-focus centroid mapped through the output
    scale).
virtual_depth
    Mean of the types' virtual depths weighted by their surviving sample counts (or by the
    weight maps' inverse variances where given).
lens_type
    The one type that gave a depth, or `MERGED_LENS_TYPE` (255) when several did.
n_views
    Depth samples (pixels) that survived, over all maps (clipped to 65535).
residual_px
    Spread of those samples expressed as a disparity between same-type neighbour lenses,
    ``std_v * b / v^2`` px with b the same-type baseline (v = 1 / (1 - d / b)); NaN without a
    micro-lens calibration.
intensity
    Band-passed mass of the particle in the total-focus image (fraction of full scale x px).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from plen_locate.camera import N_LENS_TYPES
from plen_locate.etc.detection import CentroidWindow, bandpass, find_peaks, full_scale_of
from plen_locate.particles import MERGED_LENS_TYPE, empty_particle_table
from plen_locate.refocus.association import DepthAssociation, associate_depths
from plen_locate.refocus.config import RefocusConfig

__all__ = ["RefocusInputError", "RefocusLocator", "output_to_sensor_px", "sensor_to_output_px"]


class RefocusInputError(ValueError):
    """A total-focus image and depth maps that cannot be located together.

    ``kind`` is a stable counter key: 'missing_map', 'size_mismatch', 'focus_format',
    'depth_format', 'scale'.
    """

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


def output_to_sensor_px(u, scale: float):
    """Output-image pixel coordinate -> sensor pixel coordinate (``(u + 0.5) / s - 0.5``)."""
    return (np.asarray(u, dtype=np.float64) + 0.5) / scale - 0.5


def sensor_to_output_px(x_px, scale: float):
    """Sensor pixel coordinate -> output-image pixel coordinate (``(x + 0.5) s - 0.5``)."""
    return (np.asarray(x_px, dtype=np.float64) + 0.5) * scale - 0.5


@dataclass(frozen=True)
class FocusParticles:
    """2D particles of a total-focus image: centroids [x, y] (output px) and band-passed mass."""

    xy_px: np.ndarray
    mass: np.ndarray


class RefocusLocator:
    """The refocus locator of one camera.

    Parameters
    ----------
    calibration : plen_locate.calibration.Calibration
        The sensor size is needed (output scale); with ``metric`` the table carries x_mm, y_mm,
        z_mm; with ``microlens`` residual_px is a disparity spread.
    config : RefocusConfig, optional
    """

    def __init__(self, calibration, config: RefocusConfig | None = None):
        self.calibration = calibration
        self.config = config or RefocusConfig()
        self.sensor_width_px = int(calibration.sensor.width_px)
        self.sensor_height_px = int(calibration.sensor.height_px)
        self.metric = calibration.metric
        microlens = calibration.microlens
        self.baseline_px = float(np.linalg.norm(microlens.same_type_vectors()[0])) if microlens is not None else np.nan
        self.window = CentroidWindow(self.config.centroid_radius_px, self.config.centroid_refine_iterations)
        self.edge_px = max(self.window.reach_px, self.config.peak_half_width_px) + 1
        self.last_timing_ms: dict[str, float] = {}
        self.last_counts: dict[str, int] = {}
        self.last_association: DepthAssociation | None = None
        self.warm_up()

    def warm_up(self) -> None:
        """Load the numba kernel of the 2D centroids (compiled by ./plen setup) now, not on the first set.

        The first numba kernel a process loads also pays numba's own start (its typing and lowering
        registries): ~0.5 s CPU, 2 s on a loaded machine, that the first set would otherwise wait for.
        """
        side = 2 * self.edge_px + 1
        self.window(np.zeros((side, side), np.float32), np.array([[self.edge_px, self.edge_px]], np.int64))

    # ---- inputs ---------------------------------------------------------------------------
    def check_inputs(self, focus, depth_maps) -> tuple[np.ndarray, np.ndarray, float]:
        """Validate a set; returns (focus, maps (3, H, W) float32, output scale).

        ``depth_maps`` is a (3, H, W) array or a sequence of three (H, W) arrays indexed by
        lens type, None marking a missing map.

        Raises
        ------
        RefocusInputError
            A missing map, a map whose size differs from the focus image, a focus image that is
            not one channel of integers, or a size that does not match the sensor at the
            configured (or any uniform) output scale.
            Non-finite pixels of a float focus image count as black.
        """
        focus = np.asarray(focus) if focus is not None else None
        if focus is None:
            raise RefocusInputError("missing_map", "the set has no total-focus image")
        if focus.ndim != 2 or not (focus.dtype in (np.uint8, np.uint16) or np.issubdtype(focus.dtype, np.floating)):
            raise RefocusInputError("focus_format", f"total-focus image must be one channel of uint8/uint16 (or "
                                                    f"float in [0, 1]), got shape {focus.shape} {focus.dtype}")
        if depth_maps is None:
            raise RefocusInputError("missing_map", "the set has no depth maps")
        maps = list(depth_maps)
        if len(maps) != N_LENS_TYPES:
            raise RefocusInputError("missing_map", f"expected {N_LENS_TYPES} depth maps (one per lens type), "
                                                   f"got {len(maps)}")
        missing = [t for t, m in enumerate(maps) if m is None]
        if missing:
            raise RefocusInputError("missing_map", f"depth map of lens type(s) {missing} missing")
        stack = np.empty((N_LENS_TYPES,) + focus.shape, dtype=np.float32)
        for t, m in enumerate(maps):
            m = np.asarray(m)
            if m.ndim != 2 or not np.issubdtype(m.dtype, np.floating):
                raise RefocusInputError("depth_format", f"depth map of lens type {t} must be (H, W) float, "
                                                        f"got shape {m.shape} {m.dtype}")
            if m.shape != focus.shape:
                raise RefocusInputError(
                    "size_mismatch", f"depth map of lens type {t} is {m.shape[1]}x{m.shape[0]} px, its total-focus "
                                     f"image {focus.shape[1]}x{focus.shape[0]} px")
            stack[t] = m
        return focus, stack, self.output_scale(focus.shape)

    def output_scale(self, shape: tuple[int, int]) -> float:
        """Output pixels per sensor pixel of an image of ``shape`` (height, width)."""
        height, width = int(shape[0]), int(shape[1])
        scale = self.config.output_scale
        if scale == 0.0:
            scale = width / self.sensor_width_px
            if round(self.sensor_height_px * scale) != height:
                raise RefocusInputError(
                    "scale", f"total-focus image is {width}x{height} px, not the {self.sensor_width_px}x"
                             f"{self.sensor_height_px} px sensor at one scale; set output_scale")
        elif (round(self.sensor_width_px * scale), round(self.sensor_height_px * scale)) != (width, height):
            raise RefocusInputError(
                "scale", f"total-focus image is {width}x{height} px, the sensor at output_scale {scale} gives "
                         f"{round(self.sensor_width_px * scale)}x{round(self.sensor_height_px * scale)} px")
        return float(scale)

    # ---- stages ---------------------------------------------------------------------------
    def focus_particles(self, focus: np.ndarray) -> FocusParticles:
        """2D particles of a total-focus image (thesis 3.1 on the refocused image)."""
        cfg = self.config
        scale = full_scale_of(focus.dtype, cfg.bit_depth or None)
        image = focus.astype(np.float32) * np.float32(1.0 / scale)
        if not np.issubdtype(focus.dtype, np.integer):
            image[~np.isfinite(image)] = 0.0
        if cfg.noise_filter_px > 0:
            # eq. (14): exp(-r^2 / (4 lambda^2)) is a Gaussian of sigma sqrt(2) lambda
            cv2.GaussianBlur(image, (0, 0), np.sqrt(2.0) * cfg.noise_filter_px, dst=image)
        filtered = bandpass(image, cfg.background_half_width_px, cfg.noise_threshold)
        peaks = find_peaks(filtered, cfg.peak_threshold, cfg.peak_half_width_px, self.edge_px)
        peaks = _drop_plateau_twins(peaks, filtered, cfg.peak_half_width_px)
        centroids = self.window(filtered, peaks)
        keep = centroids.mass > 0
        return FocusParticles(centroids.xy_px[keep], centroids.mass[keep])

    def locate(self, focus, depth_maps, weight_maps=None) -> np.ndarray:
        """Particle table (`plen_locate.particles.PARTICLE_TABLE_DTYPE`) of one set.

        Parameters
        ----------
        focus : (H, W) uint8/uint16, or float in fractions of full scale
            Total-focus image [row, col].
        depth_maps : (3, H, W) float or sequence of three (H, W) float (None = missing)
            Virtual depth per lens type (index = type), 0 = no depth.
        weight_maps : (3, H, W) float, optional
            Relative inverse variance of each depth sample (`RawDepthEstimator` gives them).
            With them the lens types are combined by the mean weight of their surviving
            samples; without (RxLive exports), by the surviving sample counts (thesis).

        Raises
        ------
        RefocusInputError
            See `check_inputs`.
        """
        cfg = self.config
        self.last_timing_ms, self.last_counts = {}, {}
        start = time.perf_counter()
        focus, maps, scale = self.check_inputs(focus, depth_maps)
        if weight_maps is not None and np.shape(weight_maps) != maps.shape:
            raise RefocusInputError("size_mismatch", f"weight maps are {np.shape(weight_maps)}, the depth maps "
                                                     f"{maps.shape}")
        particles = self.focus_particles(focus)
        t2d = time.perf_counter()
        association = associate_depths(particles.xy_px, maps, cfg.depth_radius_px, cfg.min_depth_samples,
                                       cfg.outlier_sigma, cfg.max_rejection_iterations,
                                       (cfg.virtual_depth_min, cfg.virtual_depth_max), weight_maps)
        t3d = time.perf_counter()
        table = self._table(particles, association, scale, weighted=weight_maps is not None)
        self.last_association = association
        self.last_timing_ms = {"2d": 1e3 * (t2d - start), "depth": 1e3 * (t3d - t2d),
                               "metric": 1e3 * (time.perf_counter() - t3d)}
        self.last_counts = {"peaks": int(particles.xy_px.shape[0]), "particles": int(table.shape[0]),
                            "without_depth": int(particles.xy_px.shape[0] - table.shape[0]),
                            "shared_pixels": association.shared_pixels,
                            "invalid_depth_samples": association.invalid_samples}
        return table

    def _table(self, particles: FocusParticles, association: DepthAssociation, scale: float,
               weighted: bool) -> np.ndarray:
        depth, count = association.virtual_depth, association.count.astype(np.float64)
        has = np.isfinite(depth)
        rows = np.flatnonzero(has.any(axis=1))
        depth, count, std, has = depth[rows], count[rows], association.std[rows], has[rows]
        x_px = output_to_sensor_px(particles.xy_px[rows, 0], scale)
        y_px = output_to_sensor_px(particles.xy_px[rows, 1], scale)
        samples = np.where(has, count, 0.0)
        weight = samples
        if weighted:
            weight = np.where(has, association.weight[rows], 0.0)
            # a particle whose depths carry no weight falls back to the thesis's counts
            weight = np.where((weight.sum(axis=1) > 0)[:, None], weight, samples)
        total = weight.sum(axis=1)
        v = np.nansum(np.where(has, depth, 0.0) * weight, axis=1) / total
        table = empty_particle_table(rows.size)
        table["x_px"], table["y_px"], table["virtual_depth"] = x_px, y_px, v
        if self.metric is not None and rows.size:
            xyz = np.zeros((rows.size, 3))
            for t in range(N_LENS_TYPES):
                sel = has[:, t]
                if sel.any():
                    point = self.metric.image_to_object(x_px[sel], y_px[sel], depth[sel, t], t)
                    xyz[sel] += np.column_stack(point) * weight[sel, t, None]
            xyz /= total[:, None]
            table["x_mm"], table["y_mm"], table["z_mm"] = xyz.T
        types = has.sum(axis=1)
        table["lens_type"] = np.where(types == 1, np.argmax(has, axis=1), MERGED_LENS_TYPE)
        table["n_views"] = np.minimum(samples.sum(axis=1), np.iinfo(np.uint16).max).astype(np.uint16)
        with np.errstate(invalid="ignore"):
            spread = np.sqrt(np.nansum(np.where(has, std, 0.0) ** 2 * weight, axis=1) / total)
        table["residual_px"] = spread * self.baseline_px / v**2
        table["intensity"] = particles.mass[rows]
        return table


def _drop_plateau_twins(peaks: np.ndarray, image: np.ndarray, half_width_px: int) -> np.ndarray:
    """Keep one peak of each plateau: maxima of equal value closer than the peak neighbourhood.

    `find_peaks` keeps every pixel equal to its neighbourhood's maximum, so an 8-bit image with
    a flat top reports a particle more than once.
    """
    if peaks.shape[0] < 2:
        return peaks
    pairs = cKDTree(peaks).query_pairs(float(half_width_px) * np.sqrt(2.0) + 1e-6, output_type="ndarray")
    if pairs.size == 0:
        return peaks
    values = image[peaks[:, 1], peaks[:, 0]]
    equal = values[pairs[:, 0]] == values[pairs[:, 1]]
    drop = np.zeros(peaks.shape[0], dtype=bool)
    drop[np.maximum(pairs[equal, 0], pairs[equal, 1])] = True
    return peaks[~drop]
