"""Synthetic outputs of a refocusing package like Raytrix RxLive (thesis 3.2).

RxLive turns a raw frame into one total-focus image and one virtual-depth map per lens
type, by correlating patches along the epipolar lines of same-type lenses. Its outputs,
as the thesis describes them and as they are modelled here from a frame's exact truth:

* depth exists only near particles that enough micro-images of a type see sharply
  (``min_views`` micro-images with the centre inside, at most ``max_defocus_px`` blur,
  at least ``min_visible_fraction`` of the spot inside the aperture); everything else is
  0 (no depth) in the maps and black in the total-focus image;
* the depth error follows the disparity geometry: a disparity error ``s_d`` between two
  same-type lenses a baseline b apart gives ``s_v = s_d v^2 / b`` (1 - 1/v = disparity /
  b), divided by sqrt(number of lens pairs) - so far particles (low v, few micro-images)
  get fewer, noisier depths, near particles more and better ones;
* per-pixel noise and isolated outliers inside the depth patches;
* 'ghost' depths between neighbouring particles: the correlator matches particle A's
  image in one lens with neighbour B's in the next same-type lens, giving a depth from the
  wrong disparity, placed between them (probability falling linearly with distance);
* where patches overlap, the nearer (higher v) surface wins.

Output pixel (u, w) of an image with ``scale`` s covers sensor position
``x_px = (u + 0.5) / s - 0.5`` (s = 1: the sensor grid itself), arrays [row, col].
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from plen_driver.synth.psf import soft_disc
from plen_driver.synth.render import SyntheticCamera
from plen_driver.synth.truth import FrameTruth, Particles
from plen_locate.camera import N_LENS_TYPES

__all__ = ["Ghosts", "RefocusFrame", "RefocusParams", "RefocusTruth", "refocus_outputs", "sensor_to_output_px"]


@dataclass(frozen=True)
class RefocusParams:
    """Behaviour of the synthetic refocusing software.

    Attributes
    ----------
    scale : float
        Output pixels per sensor pixel (RxLive can output reduced resolutions).
    min_views : int
        Sharp micro-images of a type needed for a depth in that type's map.
    max_defocus_px : float
        Micro-images blurred more than this (defocus radius) do not correlate.
    min_visible_fraction : float
        Micro-images cut more than this by the lens border do not count.
    disparity_sigma_px : float
        Correlation error of one lens pair (px).
    pixel_noise_ratio : float
        Per-pixel depth noise inside a patch relative to the particle's depth error.
    outlier_fraction : float
        Fraction of depth pixels replaced by a uniform random depth in ``outlier_range``.
    outlier_range : (float, float)
    ghost_probability : float
        Ghost probability of a neighbour pair at zero distance (falls linearly to 0 at
        ``ghost_radius_px``), per lens type.
    ghost_radius_px : float
        Neighbour distance in the virtual image (sensor px) up to which ghosts occur.
    patch_margin_px : float
        Depth patch radius = particle image radius + this (sensor px).
    reconstruction_sigma_px : float
        Blur of the total-focus image (sensor px).
    peak_fraction : float
        Total-focus peak of a brightness-1 particle as a fraction of full scale.
    image_noise_fraction : float
        Gaussian noise of the total-focus image inside the patches (fraction of full scale).
    bit_depth : {8, 16}
    """

    scale: float = 1.0
    min_views: int = 2
    max_defocus_px: float = 3.0
    min_visible_fraction: float = 0.5
    disparity_sigma_px: float = 0.15
    pixel_noise_ratio: float = 0.5
    outlier_fraction: float = 0.01
    outlier_range: tuple[float, float] = (1.5, 12.0)
    ghost_probability: float = 0.5
    ghost_radius_px: float = 25.0
    patch_margin_px: float = 1.5
    reconstruction_sigma_px: float = 0.8
    peak_fraction: float = 0.6
    image_noise_fraction: float = 0.01
    bit_depth: int = 8

    def __post_init__(self) -> None:
        if not 0 < self.scale <= 4:
            raise ValueError(f"scale must be in (0, 4], got {self.scale}")
        if int(self.min_views) < 1:
            raise ValueError(f"min_views must be >= 1, got {self.min_views}")
        for name in ("outlier_fraction", "ghost_probability", "min_visible_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.bit_depth not in (8, 16):
            raise ValueError(f"bit_depth must be 8 or 16, got {self.bit_depth}")


@dataclass(frozen=True)
class Ghosts:
    """Ghost depths (struct of arrays): position (sensor px), depth, lens type, the pair."""

    x_px: np.ndarray
    y_px: np.ndarray
    virtual_depth: np.ndarray
    lens_type: np.ndarray
    particle_a: np.ndarray
    particle_b: np.ndarray

    def __len__(self) -> int:
        return int(self.x_px.shape[0])


@dataclass(frozen=True)
class RefocusTruth:
    """What the refocus outputs contain, per particle (rows as in the frame truth).

    Attributes
    ----------
    particle_id : (N,) int64
    x_px, y_px : (N,) float64
        Particle position on the sensor grid (type 0's; lateral position is type-free).
    virtual_depth : (N, 3) float64
        True v per type.
    sharp_views : (N, 3) int64
        Micro-images per type usable for correlation.
    has_depth : (N, 3) bool
        The particle has a patch in that type's depth map.
    assigned_depth : (N, 3) float64
        The patch's central depth (true v plus the correlation error), NaN without patch.
    depth_sigma : (N, 3) float64
        Standard deviation of that error.
    ghosts : Ghosts
    """

    particle_id: np.ndarray
    x_px: np.ndarray
    y_px: np.ndarray
    virtual_depth: np.ndarray
    sharp_views: np.ndarray
    has_depth: np.ndarray
    assigned_depth: np.ndarray
    depth_sigma: np.ndarray
    ghosts: Ghosts = field(repr=False)


class RefocusFrame(NamedTuple):
    """Total-focus image (uint8/uint16), depth maps (3, H', W') float32 (0 = no depth), truth."""

    total_focus: np.ndarray
    depth_maps: np.ndarray
    truth: RefocusTruth


def sensor_to_output_px(x_px, scale: float):
    """Sensor coordinate -> output pixel coordinate of an image with the given scale."""
    return (np.asarray(x_px, dtype=np.float64) + 0.5) * scale - 0.5


def refocus_outputs(camera: SyntheticCamera, truth: FrameTruth, rng: np.random.Generator,
                    params: RefocusParams | None = None) -> RefocusFrame:
    """RxLive-style total-focus image and per-type depth maps of a rendered frame.

    Parameters
    ----------
    camera : SyntheticCamera
        The camera that rendered the frame.
    truth : FrameTruth
        The frame's exact truth (micro-images decide where depth exists).
    rng : numpy Generator
    params : RefocusParams, optional

    Returns
    -------
    RefocusFrame
    """
    params = params or RefocusParams()
    n = len(truth)
    scale = float(params.scale)
    height = int(round(camera.height_px * scale))
    width = int(round(camera.width_px * scale))
    points = camera.image_points(Particles(truth.particle_id, truth.xyz_mm, truth.diameter_mm))
    micro = truth.micro_images
    usable = (micro.inside & (micro.visible_fraction >= params.min_visible_fraction)
              & (micro.defocus_radius_px <= params.max_defocus_px))
    sharp = np.zeros((n, N_LENS_TYPES), dtype=np.int64)
    np.add.at(sharp, (micro.particle_index[usable], micro.lens_type[usable].astype(np.int64)), 1)
    v_true = truth.virtual_depth
    has_depth = (sharp >= params.min_views) & np.isfinite(v_true)
    baseline = float(np.linalg.norm(camera.microlens.same_type_vectors()[0]))
    pairs = np.maximum(sharp - 1, 1)
    with np.errstate(invalid="ignore"):
        sigma = params.disparity_sigma_px * v_true**2 / (baseline * np.sqrt(pairs))
    assigned = np.where(has_depth, v_true + sigma * rng.standard_normal((n, N_LENS_TYPES)), np.nan)
    sigma = np.where(has_depth, sigma, np.nan)
    radius = np.nanmax(np.where(np.isfinite(points.radius_px), points.radius_px, np.nan), axis=1) \
        if n else np.zeros(0)
    x = truth.x_px[:, 0] if n else np.zeros(0)
    y = truth.y_px[:, 0] if n else np.zeros(0)
    ghosts = _ghosts(camera, params, rng, x, y, truth.x_px, truth.y_px, assigned, has_depth)

    depth_maps = np.zeros((N_LENS_TYPES, height, width), dtype=np.float32)
    mask = np.zeros(height * width, dtype=bool)
    for t in range(N_LENS_TYPES):
        rows = np.flatnonzero(has_depth[:, t])
        gx = ghosts.x_px[ghosts.lens_type == t]
        gy = ghosts.y_px[ghosts.lens_type == t]
        gv = ghosts.virtual_depth[ghosts.lens_type == t]
        g_radius = np.minimum(radius[ghosts.particle_a[ghosts.lens_type == t]],
                              radius[ghosts.particle_b[ghosts.lens_type == t]])
        centres_x = np.concatenate([x[rows], gx])
        centres_y = np.concatenate([y[rows], gy])
        values = np.concatenate([assigned[rows, t], gv])
        noise = np.concatenate([sigma[rows, t], np.full(gv.size, np.nanmedian(sigma[:, t]) if rows.size else 0.01)])
        radii = np.concatenate([radius[rows], g_radius]) + params.patch_margin_px
        flat, pixel_values = _patches(centres_x, centres_y, radii, values, noise, params, scale, width, height, rng)
        depth_maps[t].reshape(-1)[flat] = pixel_values
        mask[flat] = True

    total = _total_focus(camera, params, rng, x, y, radius, points.flux_e, has_depth, ghosts, scale, width,
                         height, mask)
    refocus_truth = RefocusTruth(truth.particle_id.copy(), x.copy(), y.copy(), v_true.copy(), sharp, has_depth,
                                 assigned, sigma, ghosts)
    return RefocusFrame(total, depth_maps, refocus_truth)


def _ghosts(camera, params, rng, x, y, x_types, y_types, assigned, has_depth) -> Ghosts:
    """Wrong-correspondence depths between neighbouring particles, per lens type."""
    out = {k: [] for k in ("x", "y", "v", "t", "a", "b")}
    vectors = camera.microlens.same_type_vectors()
    vectors = np.vstack([vectors, vectors[0] - vectors[1]])  # the three same-type directions
    v_lo, v_hi = params.outlier_range
    for t in range(N_LENS_TYPES):
        rows = np.flatnonzero(has_depth[:, t])
        if rows.size < 2 or params.ghost_probability == 0.0:
            continue
        p = np.column_stack([x_types[rows, t], y_types[rows, t]])
        pairs = cKDTree(p).query_pairs(params.ghost_radius_px, output_type="ndarray")
        if pairs.size == 0:
            continue
        pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
        a, b = rows[pairs[:, 0]], rows[pairs[:, 1]]
        pa = np.column_stack([x_types[a, t], y_types[a, t]])
        pb = np.column_stack([x_types[b, t], y_types[b, t]])
        separation = pb - pa
        distance = np.linalg.norm(separation, axis=1)
        chance = params.ghost_probability * (1.0 - distance / params.ghost_radius_px)
        hit = rng.random(distance.size) < chance
        sign = np.where(rng.random(distance.size) < 0.5, -1.0, 1.0)
        a, b, pa, pb, separation, sign = a[hit], b[hit], pa[hit], pb[hit], separation[hit], sign[hit]
        if a.size == 0:
            continue
        # the epipolar direction along which the correlator mixed the two particles
        alignment = np.abs(separation @ vectors.T)
        baseline = vectors[np.argmax(alignment, axis=1)] * sign[:, None]
        lens_a = _nearest_lens_of_type(camera, pa, t)
        va, vb = assigned[a, t], assigned[b, t]
        image_a = lens_a + (pa - lens_a) / va[:, None]
        lens_b = lens_a + baseline
        image_b = lens_b + (pb - lens_b) / vb[:, None]
        disparity = np.einsum("ij,ij->i", image_b - image_a, baseline) / np.einsum("ij,ij->i", baseline, baseline)
        with np.errstate(divide="ignore"):
            v_ghost = 1.0 / (1.0 - disparity)
        ok = np.isfinite(v_ghost) & (v_ghost >= v_lo) & (v_ghost <= v_hi)
        middle = 0.5 * (pa + pb)
        out["x"].append(middle[ok, 0])
        out["y"].append(middle[ok, 1])
        out["v"].append(v_ghost[ok])
        out["t"].append(np.full(int(ok.sum()), t, dtype=np.int8))
        out["a"].append(a[ok])
        out["b"].append(b[ok])
    cat = {k: (np.concatenate(v) if v else np.zeros(0, dtype=np.int8 if k == "t" else
                                                    (np.int64 if k in "ab" else np.float64)))
           for k, v in out.items()}
    return Ghosts(cat["x"], cat["y"], cat["v"], cat["t"].astype(np.int8), cat["a"].astype(np.int64),
                  cat["b"].astype(np.int64))


def _nearest_lens_of_type(camera: SyntheticCamera, xy: np.ndarray, lens_type: int) -> np.ndarray:
    """Centre of the lens of the given type nearest to each point (M, 2)."""
    base = np.rint(camera.microlens.lattice_coordinates(xy)).astype(np.int64)
    steps = np.array([(di, dj) for di in range(-2, 3) for dj in range(-2, 3)])
    ij = base[:, None, :] + steps[None, :, :]
    same = np.mod(ij[..., 0] + 2 * ij[..., 1], N_LENS_TYPES) == lens_type
    centres = camera.microlens.centre(ij[..., 0], ij[..., 1])
    distance = np.where(same, np.sum((centres - xy[:, None, :]) ** 2, axis=-1), np.inf)
    return centres[np.arange(xy.shape[0]), np.argmin(distance, axis=1)]


def _patch_pixels(cx, cy, radii, scale, width, height):
    """Output pixels (flat index) inside discs around sensor positions, and their owner."""
    flats, owners = [], []
    ux, uy = sensor_to_output_px(cx, scale), sensor_to_output_px(cy, scale)
    r_out = np.asarray(radii) * scale
    for h in np.unique(np.ceil(r_out).astype(np.int64)):
        members = np.flatnonzero(np.ceil(r_out).astype(np.int64) == h)
        offsets = np.arange(-h, h + 1)
        ox, oy = (g.ravel() for g in np.meshgrid(offsets, offsets))
        px = np.rint(ux[members])[:, None].astype(np.int64) + ox[None, :]
        py = np.rint(uy[members])[:, None].astype(np.int64) + oy[None, :]
        inside = ((px - ux[members, None]) ** 2 + (py - uy[members, None]) ** 2 <= r_out[members, None] ** 2)
        inside &= (px >= 0) & (px < width) & (py >= 0) & (py < height)
        rows, cols = np.nonzero(inside)
        flats.append(py[rows, cols] * width + px[rows, cols])
        owners.append(members[rows])
    if not flats:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(flats), np.concatenate(owners)


def _patches(cx, cy, radii, values, noise, params, scale, width, height, rng):
    """Depth patch pixels with noise and outliers; the highest v wins where patches overlap."""
    flat, owner = _patch_pixels(cx, cy, radii, scale, width, height)
    if flat.size == 0:
        return flat, np.zeros(0, np.float32)
    pixel = values[owner] + params.pixel_noise_ratio * noise[owner] * rng.standard_normal(flat.size)
    outlier = rng.random(flat.size) < params.outlier_fraction
    pixel[outlier] = rng.uniform(*params.outlier_range, int(outlier.sum()))
    order = np.lexsort((values[owner], flat))
    flat, pixel = flat[order], pixel[order]
    last = np.r_[flat[1:] != flat[:-1], True]
    return flat[last], np.maximum(pixel[last], 1e-3).astype(np.float32)


def _total_focus(camera, params, rng, x, y, radius, flux, has_depth, ghosts, scale, width, height, mask):
    """Sharp particle images where depth exists, black elsewhere (RxLive blacks them out)."""
    top = (1 << params.bit_depth) - 1
    image = np.zeros(height * width, dtype=np.float64)
    shown = np.flatnonzero(np.any(has_depth, axis=1))
    brightness = flux[shown] / camera.optics.particle_flux_e
    ghost_brightness = 0.5 * (flux[ghosts.particle_a] + flux[ghosts.particle_b]) / camera.optics.particle_flux_e
    cx = np.concatenate([x[shown], ghosts.x_px])
    cy = np.concatenate([y[shown], ghosts.y_px])
    rho = np.concatenate([radius[shown], np.minimum(radius[ghosts.particle_a], radius[ghosts.particle_b])])
    amplitude = params.peak_fraction * np.concatenate([brightness, 0.5 * ghost_brightness])
    sigma = params.reconstruction_sigma_px
    flat, owner = _patch_pixels(cx, cy, rho + 4.0 * sigma, scale, width, height)
    if flat.size:
        px = (flat % width + 0.5) / scale - 0.5
        py = (flat // width + 0.5) / scale - 0.5
        r = np.hypot(px - cx[owner], py - cy[owner])
        profile = soft_disc(r, rho[owner], sigma)
        peak = soft_disc(np.zeros(rho.size), rho, sigma)
        np.maximum.at(image, flat, amplitude[owner] * profile / peak[owner])
    image += params.image_noise_fraction * rng.standard_normal(image.size)
    image[~mask] = 0.0
    return np.clip(np.rint(image * top), 0, top).astype(np.uint8 if params.bit_depth == 8 else np.uint16).reshape(
        height, width)
