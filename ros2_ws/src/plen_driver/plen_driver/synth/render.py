"""Synthetic raw frames of a Raytrix R5 multi-focus plenoptic camera, with exact ground truth.

Image formation (numpy/scipy only; every accuracy figure of plen is measured against it):

1. Object point (mm, camera optical frame) -> per lens type t a virtual point
   (x_px, y_px, v_t) through `MetricModel.object_to_image`.
2. The main-lens light cone of that virtual point covers, on the micro-lens plane, a disc
   of radius ``v * R`` (R = micro-image radius, aperture matched to the lenses): every lens
   c of type t with ``|p - c| <= v R`` images the point at ``x = c + (p - c) / v``, i.e.
   inside its micro-image, and receives the share ``A_cell / (pi v^2 R^2)`` of the light.
3. Each such micro-image shows the particle as a radially symmetric spot centred exactly
   on x (`OpticsParams.psf` picks the model of `psf.PSF_MODELS`; by default): a disc of
   radius ``rho = hypot(r_particle / v, r_defocus)`` with a Gaussian edge of width ``sigma``,
   where
   * ``r_particle`` is the particle's virtual-image radius (diameter times the local
     lateral magnification of the model, px),
   * ``r_defocus = D / 2 * |1/v - 1/v_best,t|`` is the micro-lens defocus blur
     (D = lens pitch; each type is sharpest at its own best virtual depth),
   * ``sigma`` adds diffraction (0.42 lambda N), pixel integration (1/sqrt 12 px) and a
     residual aberration term in quadrature.
4. The micro-image aperture is a hard disc of radius R around each lens centre: the part
   of a spot outside it is lost (particles cut at the lens border, flagged in the truth),
   and light never crosses into a neighbouring micro-image.
5. Per-type vignetting inside each micro-image (brighter centre, stronger for shorter
   focal length; profile shapes in `psf.VIGNETTING_PROFILES`), cos^4 fall-off of the main
   lens, a uniform scene background (vignetted like the white) and optionally ambient light
   that the white lacks (on every pixel), then the sensor: Poisson shot noise, a dark offset,
   Gaussian read noise, full-well saturation and quantisation to mono8/mono16.

Stamps are evaluated only on the pixels they touch, vectorised over all (particle, lens)
pairs and accumulated with one `np.bincount`; no full-frame convolution.

Particles and the truth of a frame are in `truth`, target poses and dot grids in `targets`.

Conventions: image space x_px (right, columns), y_px (down, rows), pixel centres at
integer coordinates, arrays indexed [row=y, col=x]; electrons (e-) inside, DN outside.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import numpy as np

from plen_driver.synth.psf import PSF_MODELS, VIGNETTING_PROFILES, spot_extent_px, stamp_profile, vignetting
from plen_driver.synth.targets import DotTarget, Pose, dot_grid
from plen_driver.synth.truth import FrameTruth, ImagePoints, MicroImages, Particles, Rendered, _empty_micro_images
from plen_locate.camera import N_LENS_TYPES, MetricModel, MicroLensArray
from plen_locate.presets import F24_MAX_VIRTUAL_DEPTH as DEFAULT_MAX_VIRTUAL_DEPTH
from plen_locate.presets import equal_blur_focus_depths

__all__ = [
    "OpticsParams",
    "SensorParams",
    "SyntheticCamera",
]

# Pixel elements per vectorised stamp batch: bounds the temporary arrays to ~100 MB.
_BATCH_ELEMENTS = 1_500_000


# --------------------------------------------------------------------------------------------
# parameters
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class OpticsParams:
    """Optical parameters of the synthetic camera beyond the calibration.

    Attributes
    ----------
    best_virtual_depth : (3,) float or None
        Virtual depth at which lenses of type 0, 1, 2 image sharply (type 0 = far-field
        lenses, smallest v, as in `MetricModel`). None: the preset's
        (`SyntheticCamera.from_preset`), else `presets.equal_blur_focus_depths(9.35)`.
    lens_vignetting : (3,) float
        Relative intensity drop s at the micro-image rim per type; the shortest focal length
        (type 0) vignettes most (thesis 3.3.2).
    lens_vignetting_profile : (3,) str
        Shape of each type's fall-off from centre to rim, one of `psf.VIGNETTING_PROFILES`
        (default ``quadratic``, ``1 - s (r/R)^2``).
    psf : str
        Point-spread model of the micro-image spots, one of `psf.PSF_MODELS` (default
        ``soft_disc``: a disc of the geometric spot radius with a Gaussian edge).
    main_lens_cos4 : bool
        Apply the cos^4 fall-off of the main lens over the field (angle from B_L).
    wavelength_mm : float
        Illumination wavelength for the diffraction spot (0.55 um: green LED/laser).
    f_number : float or None
        Working f-number of the micro-lenses; None: max(B_i) / lens pitch.
    aberration_sigma_px : float
        Residual micro-lens aberration / pixel cross-talk, Gaussian sigma (px).
    particle_flux_e : float
        Electrons collected from one particle of brightness 1 over all micro-images.
    background_e : float
        Uniform scene background behind the lenses (e-/px before vignetting); makes the
        micro-lens structure visible in the background as in thesis Fig. 10a.
    cut_threshold : float
        A micro-image is flagged ``cut`` when less than this fraction of its spot lies
        inside the lens aperture and on the sensor.
    ambient_e : float
        Uniform light on every pixel of the particle and target frames, not vignetted and also
        between the micro-images (e-/px): ambient or scattered light, or another dark offset,
        that the white image (`SyntheticCamera.render_white`) lacks (#14.3).
    """

    best_virtual_depth: tuple[float, float, float] | None = None
    lens_vignetting: tuple[float, float, float] = (0.30, 0.20, 0.12)
    lens_vignetting_profile: tuple[str, str, str] = ("quadratic", "quadratic", "quadratic")
    psf: str = "soft_disc"
    main_lens_cos4: bool = True
    wavelength_mm: float = 550e-6
    f_number: float | None = None
    aberration_sigma_px: float = 0.30
    particle_flux_e: float = 4.0e5
    background_e: float = 20.0
    cut_threshold: float = 0.98
    ambient_e: float = 0.0

    def __post_init__(self) -> None:
        if self.best_virtual_depth is not None:
            depths = tuple(float(v) for v in self.best_virtual_depth)
            if len(depths) != N_LENS_TYPES or not all(np.isfinite(v) and v > 1.0 for v in depths):
                raise ValueError(f"best_virtual_depth must be 3 finite values > 1, got {self.best_virtual_depth}")
            object.__setattr__(self, "best_virtual_depth", depths)
        vignetting = tuple(float(s) for s in self.lens_vignetting)
        if len(vignetting) != N_LENS_TYPES or not all(0.0 <= s < 1.0 for s in vignetting):
            raise ValueError(f"lens_vignetting must be 3 values in [0, 1), got {self.lens_vignetting}")
        object.__setattr__(self, "lens_vignetting", vignetting)
        profiles = tuple(str(p) for p in self.lens_vignetting_profile)
        if len(profiles) != N_LENS_TYPES or not all(p in VIGNETTING_PROFILES for p in profiles):
            raise ValueError(f"lens_vignetting_profile must be 3 of {VIGNETTING_PROFILES}, "
                             f"got {self.lens_vignetting_profile}")
        object.__setattr__(self, "lens_vignetting_profile", profiles)
        if self.psf not in PSF_MODELS:
            raise ValueError(f"psf must be one of {PSF_MODELS}, got {self.psf!r}")
        for name in ("wavelength_mm", "particle_flux_e"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("aberration_sigma_px", "background_e", "ambient_e"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.f_number is not None and not self.f_number > 0:
            raise ValueError(f"f_number must be positive, got {self.f_number}")
        if not 0.0 < self.cut_threshold <= 1.0:
            raise ValueError(f"cut_threshold must be in (0, 1], got {self.cut_threshold}")


@dataclass(frozen=True)
class SensorParams:
    """Sensor model, electrons in, DN out.

    Defaults are those of a CMOSIS CMV4000-class sensor (2048 x 2048, 5.5 um, 180 fps, the
    R5's format): 13 500 e- full well, 13 e- read noise. The full range ``full_well_e +
    dark_offset_e`` maps to the full 8- or 16-bit range unless ``full_scale_e`` says otherwise.

    Attributes
    ----------
    full_well_e : float
        Saturation of the photo-signal (e-).
    read_noise_e : float
        Gaussian read noise sigma (e-).
    dark_offset_e : float
        Dark level (black offset) added before quantisation (e-).
    shot_noise : bool
        Poisson photon noise on the signal.
    full_scale_e : float or None
        Electrons (dark offset included) that give the top DN, i.e. the gain; None: ``full_well_e +
        dark_offset_e``. Set it to keep the gain when the dark offset changes (a white taken at
        another black level, `SyntheticCamera.render_white`).
    """

    full_well_e: float = 13500.0
    read_noise_e: float = 13.0
    dark_offset_e: float = 250.0
    shot_noise: bool = True
    full_scale_e: float | None = None

    def __post_init__(self) -> None:
        if not self.full_well_e > 0:
            raise ValueError(f"full_well_e must be positive, got {self.full_well_e}")
        for name in ("read_noise_e", "dark_offset_e"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.full_scale_e is not None and not (np.isfinite(self.full_scale_e) and self.full_scale_e > 0):
            raise ValueError(f"full_scale_e must be positive, got {self.full_scale_e}")

    def gain_dn_per_e(self, bit_depth: int) -> float:
        """DN per electron at the output bit depth (8 or 16)."""
        full_scale = self.full_well_e + self.dark_offset_e if self.full_scale_e is None else self.full_scale_e
        return _max_dn(bit_depth) / full_scale


def _max_dn(bit_depth: int) -> int:
    if bit_depth not in (8, 16):
        raise ValueError(f"bit_depth must be 8 or 16, got {bit_depth}")
    return (1 << bit_depth) - 1


# --------------------------------------------------------------------------------------------
# the camera
# --------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=4)
def _lens_maps_cached(key, centres_bytes: bytes, types_bytes: bytes):
    centres = np.frombuffer(centres_bytes, dtype=np.float64).reshape(-1, 2)
    types = np.frombuffer(types_bytes, dtype=np.int8)
    (_, _, _, radius, width, height, vignetting_strength, vignetting_profile, cos4, image_distance_mm,
     principal_point, pixel_size_mm) = key
    # Stamp every lens's disc (plus the anti-aliased rim) on its pixel window; where two
    # windows meet (radius close to pitch / 2) the nearer centre owns the pixel.
    half = int(np.ceil(radius)) + 1
    offsets = np.arange(-half, half + 1)
    ox, oy = (g.ravel() for g in np.meshgrid(offsets, offsets))
    base = np.rint(centres).astype(np.int64)
    px = base[:, 0, None] + ox[None, :]
    py = base[:, 1, None] + oy[None, :]
    dx = (base[:, 0] - centres[:, 0])[:, None] + ox[None, :]
    dy = (base[:, 1] - centres[:, 1])[:, None] + oy[None, :]
    distance = np.sqrt(dx * dx + dy * dy)
    keep = (px >= 0) & (px < width) & (py >= 0) & (py < height) & (distance < radius + 0.5)
    lens_of = np.broadcast_to(np.arange(centres.shape[0])[:, None], px.shape)[keep]
    flat = (py * width + px)[keep]
    distance = distance[keep]
    nearest = np.full(height * width, np.inf)
    np.minimum.at(nearest, flat, distance)
    win = distance <= nearest[flat]
    owner = np.full(height * width, -1, dtype=np.int32)
    owner[flat[win]] = lens_of[win]
    aperture = np.zeros(height * width, dtype=np.float32)
    aperture[flat[win]] = np.clip(radius - distance[win] + 0.5, 0.0, 1.0)
    radial = np.zeros(height * width, dtype=np.float32)
    radial[flat[win]] = np.minimum(distance[win] / radius, 1.0)
    lens_type = np.where(owner >= 0, types[np.maximum(owner, 0)], 0)
    strength = np.asarray(vignetting_strength, dtype=np.float32)[lens_type]
    falloff = vignetting(np.asarray(vignetting_profile)[lens_type], strength, radial).astype(np.float32)
    if cos4:
        gx, gy = np.meshgrid(np.arange(width) - principal_point[0], np.arange(height) - principal_point[1])
        tan2 = (np.hypot(gx, gy).ravel() * pixel_size_mm / image_distance_mm) ** 2
        falloff *= (1.0 / (1.0 + tan2) ** 2).astype(np.float32)
    transmission = (aperture * falloff).astype(np.float32)
    for array in (owner, aperture, transmission):
        array.flags.writeable = False
    return owner, aperture, transmission


def _lens_maps(key, centres: np.ndarray, types: np.ndarray):
    """Per-pixel owner / aperture / transmission maps, cached per lattice and sensor (read-only)."""
    return _lens_maps_cached(key, np.ascontiguousarray(centres, dtype=np.float64).tobytes(),
                             np.ascontiguousarray(types, dtype=np.int8).tobytes())


class SyntheticCamera:
    """A synthetic R5: renders raw frames and white images with exact ground truth.

    Parameters
    ----------
    microlens : MicroLensArray
        Lattice and micro-image radius (the hard aperture mask).
    metric : MetricModel
        Object <-> image model (sensor size and pixel size come from it).
    optics : OpticsParams, optional
    sensor : SensorParams, optional

    Notes
    -----
    Construction precomputes, for every pixel, the lens that owns it, the aperture
    coverage (anti-aliased disc edge) and the vignetting (about 1 s, 50 MB for 2048^2;
    cached for the last four lattices, read-only).
    Requires ``radius_px <= pitch / 2`` (non-overlapping micro-images, thesis Fig. 2).
    """

    def __init__(self, microlens: MicroLensArray, metric: MetricModel, optics: OpticsParams | None = None,
                 sensor: SensorParams | None = None):
        self.microlens = microlens
        self.metric = metric
        self.optics = optics or OpticsParams()
        self.sensor = sensor or SensorParams()
        self.width_px = int(metric.sensor_width_px)
        self.height_px = int(metric.sensor_height_px)
        self.radius_px = float(microlens.radius_px)
        self.pitch_px = float(min(np.linalg.norm(microlens.a1_px), np.linalg.norm(microlens.a2_px),
                                  np.linalg.norm(microlens.a1_px - microlens.a2_px)))
        if self.radius_px > 0.5 * self.pitch_px + 1e-9:
            raise ValueError(f"micro-image radius {self.radius_px} px exceeds half the lens pitch "
                             f"{0.5 * self.pitch_px:.3f} px: micro-images would overlap")
        self.cell_area_px2 = abs(float(np.linalg.det(microlens.basis)))
        if self.optics.best_virtual_depth is None:
            self.optics = replace(self.optics, best_virtual_depth=equal_blur_focus_depths(DEFAULT_MAX_VIRTUAL_DEPTH))
        self.best_virtual_depth = np.asarray(self.optics.best_virtual_depth, dtype=np.float64)
        f_number = self.optics.f_number
        if f_number is None:
            f_number = float(np.max(metric.mla_sensor_distance_mm)) / (self.pitch_px * metric.pixel_size_mm)
        self.f_number = float(f_number)
        diffraction_px = 0.42 * self.optics.wavelength_mm * self.f_number / metric.pixel_size_mm
        self.spot_sigma_px = float(np.sqrt(diffraction_px**2 + 1.0 / 12.0 + self.optics.aberration_sigma_px**2))
        self._build_lens_maps()

    @classmethod
    def from_calibration(cls, calibration, optics: OpticsParams | None = None,
                         sensor: SensorParams | None = None) -> "SyntheticCamera":
        """Camera from a `plen_locate.calibration.Calibration` (needs microlens and metric)."""
        if calibration.microlens is None or calibration.metric is None:
            raise ValueError("the synthetic camera needs a calibration with both microlens and metric sections")
        return cls(calibration.microlens, calibration.metric, optics, sensor)

    @classmethod
    def from_preset(cls, name: str, optics: OpticsParams | None = None,
                    sensor: SensorParams | None = None) -> "SyntheticCamera":
        """Camera of a named preset (`plen_locate.presets`): its calibration and f-number.

        Unless ``optics`` sets them, the f-number and the three best-focus virtual depths
        are the preset's.
        """
        from plen_locate.presets import get_preset

        preset = get_preset(name)
        optics = optics or OpticsParams()
        calibration = preset.calibration
        if optics.f_number is None and getattr(preset, "f_number", None):
            optics = replace(optics, f_number=float(preset.f_number))
        if optics.best_virtual_depth is None:
            optics = replace(optics, best_virtual_depth=tuple(preset.best_focus_virtual_depth))
        return cls(calibration.microlens, calibration.metric, optics, sensor)

    # ---- precomputed per-pixel maps -----------------------------------------------------
    def _build_lens_maps(self) -> None:
        table = self.microlens.lenses(self.width_px, self.height_px, margin_px=-(self.radius_px + 1.0))
        self.lens_ij = table.ij
        self.lens_centres_px = table.centres_px
        self.lens_types = table.types
        self._ij_lo = table.ij.min(axis=0) - 1
        span = table.ij.max(axis=0) - self._ij_lo + 2
        self._lens_index = np.full((int(span[0]), int(span[1])), -1, dtype=np.int64)
        local = table.ij - self._ij_lo
        self._lens_index[local[:, 0], local[:, 1]] = np.arange(len(table))
        key = (tuple(self.microlens.origin_px), tuple(self.microlens.a1_px), tuple(self.microlens.a2_px),
               self.radius_px, self.width_px, self.height_px, self.optics.lens_vignetting,
               self.optics.lens_vignetting_profile, self.optics.main_lens_cos4,
               float(self.metric.main_lens_image_distance_mm), tuple(self.metric.principal_point_px),
               float(self.metric.pixel_size_mm))
        # flat (H*W,) maps: owning lens (-1 in the gaps), aperture coverage, white-field response
        self.owner, self.aperture, self.transmission = _lens_maps(key, table.centres_px, table.types)

    def _lookup_lens(self, ij) -> np.ndarray:
        local = np.asarray(ij, dtype=np.int64) - self._ij_lo
        ok = ((local[..., 0] >= 0) & (local[..., 0] < self._lens_index.shape[0])
              & (local[..., 1] >= 0) & (local[..., 1] < self._lens_index.shape[1]))
        local = np.where(ok[..., None], local, 0)
        return np.where(ok, self._lens_index[local[..., 0], local[..., 1]], -1)

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of the frames."""
        return self.height_px, self.width_px

    def white_transmission(self) -> np.ndarray:
        """(H, W) float32 relative response to a uniform white field (aperture x vignetting)."""
        return self.transmission.reshape(self.shape).copy()

    # ---- object -> image ------------------------------------------------------------------
    def image_points(self, particles: Particles) -> ImagePoints:
        """Per-type image-space points, image radii and fluxes of particles (exact model)."""
        n = len(particles)
        x_mm, y_mm, z_mm = (particles.xyz_mm[:, k, None] for k in range(3))
        types = np.arange(N_LENS_TYPES)[None, :]
        with np.errstate(all="ignore"):
            x_px, y_px, v = self.metric.object_to_image(x_mm, y_mm, z_mm, types)
            # local lateral magnification (px per mm) by central differences of the model
            step = 1e-3 * np.maximum(1.0, np.abs(z_mm) * 1e-3)
            xa, ya, _ = self.metric.object_to_image(x_mm + step, y_mm, z_mm, types)
            xb, yb, _ = self.metric.object_to_image(x_mm - step, y_mm, z_mm, types)
            xc, yc, _ = self.metric.object_to_image(x_mm, y_mm + step, z_mm, types)
            xd, yd, _ = self.metric.object_to_image(x_mm, y_mm - step, z_mm, types)
            det = ((xa - xb) * (yc - yd) - (ya - yb) * (xc - xd)) / (2.0 * step) ** 2
            magnification = np.sqrt(np.abs(det))
        radius = 0.5 * particles.diameter_mm[:, None] * magnification
        bad = ~(np.isfinite(x_px) & np.isfinite(y_px) & np.isfinite(v) & np.isfinite(radius)) | (v <= 1.0)
        for array in (x_px, y_px, v, radius):
            array[bad] = np.nan
        return ImagePoints(x_px.reshape(n, 3), y_px.reshape(n, 3), v.reshape(n, 3), radius.reshape(n, 3),
                           self.optics.particle_flux_e * particles.brightness)

    # ---- image -> expected electrons ------------------------------------------------------
    def signal_e(self, points: ImagePoints, particle_ids=None) -> tuple[np.ndarray, MicroImages]:
        """Noise-free photo-electrons of particles given in image space.

        Parameters
        ----------
        points : ImagePoints
        particle_ids : (N,) int, optional
            Ids stored in the micro-image truth (default 0..N-1).

        Returns
        -------
        signal : (H, W) float64
            Expected electrons per pixel from the particles (no background, no offset).
        micro_images : MicroImages
        """
        n = len(points)
        ids = np.arange(n, dtype=np.int64) if particle_ids is None else np.asarray(particle_ids, np.int64)
        pairs = self._enumerate_pairs(points)
        image = np.zeros(self.width_px * self.height_px, dtype=np.float64)
        if pairs is None:
            return image.reshape(self.shape), _empty_micro_images()
        particle, lens, x, rho, defocus, flux = pairs
        sigma = self.spot_sigma_px
        half = np.ceil(spot_extent_px(self.optics.psf, rho, sigma)).astype(np.int64)
        visible = np.zeros(particle.shape[0])
        centroid = np.zeros((particle.shape[0], 2))
        lit_pixels, lit_values = [], []
        for h in np.unique(half):
            rows = np.flatnonzero(half == h)
            offsets = np.arange(-h, h + 1)
            ox, oy = (grid.ravel() for grid in np.meshgrid(offsets, offsets))
            per_batch = max(1, _BATCH_ELEMENTS // ox.size)
            for start in range(0, rows.size, per_batch):
                sel = rows[start:start + per_batch]
                pixels, values = self._stamp(sel, lens, x, rho, flux, ox, oy, visible, centroid)
                lit_pixels.append(pixels)
                lit_values.append(values)
        image += np.bincount(np.concatenate(lit_pixels), weights=np.concatenate(lit_values), minlength=image.size)
        lens_centres = self.lens_centres_px[lens]
        offset = x - lens_centres
        inside = np.einsum("ij,ij->i", offset, offset) <= self.radius_px**2
        micro = MicroImages(
            particle_index=particle, particle_id=ids[particle], lens_ij=self.lens_ij[lens],
            lens_type=self.lens_types[lens], lens_centre_px=lens_centres, x_px=x[:, 0], y_px=x[:, 1],
            inside=inside, cut=visible < self.optics.cut_threshold, visible_fraction=visible,
            centroid_px=centroid, flux_e=flux * visible, spot_radius_px=rho,
            spot_sigma_px=np.full(particle.shape[0], sigma), defocus_radius_px=defocus)
        keep = visible > 0.0
        return image.reshape(self.shape), micro.select(keep)

    def _enumerate_pairs(self, points: ImagePoints):
        """All (particle, lens) pairs whose spot reaches the lens aperture."""
        sigma = self.spot_sigma_px
        radius = self.radius_px
        lattice_step = self.pitch_px * np.sqrt(3.0) / 2.0  # distance between lattice rows
        out = []
        for t in range(N_LENS_TYPES):
            v = points.virtual_depth[:, t]
            ok = np.flatnonzero(np.isfinite(v) & (points.flux_e > 0))
            if ok.size == 0:
                continue
            v = v[ok]
            p = np.column_stack([points.x_px[ok, t], points.y_px[ok, t]])
            defocus = 0.5 * self.pitch_px * np.abs(1.0 / v - 1.0 / self.best_virtual_depth[t])
            rho = np.hypot(points.radius_px[ok, t] / v, defocus)
            # |p - c| beyond which no light enters lens c (half a sigma of the stamp's margin spare)
            reach = v * (radius + spot_extent_px(self.optics.psf, rho, sigma) - 0.5 * sigma)
            centre_ij = np.rint(self.microlens.lattice_coordinates(p)).astype(np.int64)
            box = np.ceil(reach / lattice_step).astype(np.int64) + 1
            for b in np.unique(box):
                members = np.flatnonzero(box == b)
                steps = np.arange(-b, b + 1)
                di, dj = (g.ravel() for g in np.meshgrid(steps, steps))
                cand_i = centre_ij[members, 0, None] + di[None, :]
                cand_j = centre_ij[members, 1, None] + dj[None, :]
                same_type = np.mod(cand_i + 2 * cand_j, N_LENS_TYPES) == t
                m_idx, c_idx = np.nonzero(same_type)
                ij = np.column_stack([cand_i[m_idx, c_idx], cand_j[m_idx, c_idx]])
                lens = self._lookup_lens(ij)
                member = members[m_idx]
                valid = lens >= 0
                member, lens = member[valid], lens[valid]
                centres = self.lens_centres_px[lens]
                distance = np.hypot(p[member, 0] - centres[:, 0], p[member, 1] - centres[:, 1])
                reached = distance <= reach[member]
                member, lens, centres = member[reached], lens[reached], centres[reached]
                x = centres + (p[member] - centres) / v[member, None]
                share = self.cell_area_px2 / (np.pi * (v[member] * radius) ** 2)
                out.append((ok[member], lens, x, rho[member], defocus[member],
                            points.flux_e[ok[member]] * share))
        if not out:
            return None
        particle, lens, x, rho, defocus, flux = (np.concatenate(parts) for parts in zip(*out))
        order = np.lexsort((lens, particle))
        return particle[order], lens[order], x[order], rho[order], defocus[order], flux[order]

    def _stamp(self, sel, lens, x, rho, flux, ox, oy, visible, centroid):
        """Spots of the pairs ``sel`` on their pixel windows; returns (flat pixel index, e-) of lit pixels."""
        width, height = self.width_px, self.height_px
        xs = x[sel]
        base = np.rint(xs).astype(np.int64)
        # float32 offsets from the exact image position: half the memory traffic, ~1e-5 px resolution
        dx = (base[:, 0] - xs[:, 0]).astype(np.float32)[:, None] + ox.astype(np.float32)[None, :]
        dy = (base[:, 1] - xs[:, 1]).astype(np.float32)[:, None] + oy.astype(np.float32)[None, :]
        r = np.sqrt(dx * dx + dy * dy)
        profile, norm = stamp_profile(self.optics.psf, r, rho[sel], np.float32(self.spot_sigma_px))
        px = base[:, 0, None] + ox[None, :]
        py = base[:, 1, None] + oy[None, :]
        on_sensor = (px >= 0) & (px < width) & (py >= 0) & (py < height)
        flat = np.where(on_sensor, py * width + px, 0)
        own = on_sensor & (self.owner[flat] == lens[sel, None])
        visible[sel] = np.sum(profile * np.where(own, self.aperture[flat], np.float32(0)), axis=1,
                              dtype=np.float64) / norm
        weight = profile * np.where(own, self.transmission[flat], np.float32(0))
        weight *= (flux[sel] / norm).astype(np.float32)[:, None]
        total = weight.sum(axis=1, dtype=np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            centroid[sel, 0] = xs[:, 0] + np.sum(weight * dx, axis=1, dtype=np.float64) / total
            centroid[sel, 1] = xs[:, 1] + np.sum(weight * dy, axis=1, dtype=np.float64) / total
        hit = weight > 0.0
        return flat[hit], weight[hit]

    # ---- sensor ---------------------------------------------------------------------------
    def background_e(self) -> np.ndarray:
        """(H, W) expected electrons of the uniform scene background (vignetted)."""
        return (self.optics.background_e * self.transmission).reshape(self.shape)

    def expose(self, signal_e: np.ndarray, rng: np.random.Generator, dark_offset_e: float | None = None) -> np.ndarray:
        """Sensor response in electrons: shot noise, saturation, dark offset, read noise.

        Parameters
        ----------
        signal_e : (H, W) array
            Expected photo-electrons per pixel.
        rng : numpy Generator
        dark_offset_e : float, optional
            Dark offset of this exposure (default the sensor's).

        Returns
        -------
        (H, W) float32 electrons including the dark offset (before quantisation).
        """
        signal = np.asarray(signal_e, dtype=np.float64)
        if self.sensor.shot_noise:
            signal = rng.poisson(np.maximum(signal, 0.0)).astype(np.float32)
        else:
            signal = signal.astype(np.float32)
        np.minimum(signal, np.float32(self.sensor.full_well_e), out=signal)
        noise = rng.standard_normal(signal.shape, dtype=np.float32)
        noise *= np.float32(self.sensor.read_noise_e)
        signal += noise
        signal += np.float32(self.sensor.dark_offset_e if dark_offset_e is None else dark_offset_e)
        return signal

    def digitize(self, electrons: np.ndarray, bit_depth: int = 8) -> np.ndarray:
        """Quantise electrons (incl. dark offset) to mono8 (uint8) or mono16 (uint16) DN."""
        top = _max_dn(bit_depth)
        dn = np.asarray(electrons, dtype=np.float32) * np.float32(self.sensor.gain_dn_per_e(bit_depth))
        np.rint(dn, out=dn)
        np.clip(dn, 0, top, out=dn)
        return dn.astype(np.uint8 if bit_depth == 8 else np.uint16)

    # ---- whole frames ---------------------------------------------------------------------
    def render(self, particles: Particles, rng: np.random.Generator, bit_depth: int = 8, frame_index: int = 0,
               stamp_ns: int = 0) -> Rendered:
        """Render a raw frame of particles in object space.

        Parameters
        ----------
        particles : Particles
            Centres (mm), diameters (mm), relative brightness.
        rng : numpy Generator
            Noise source (seed it: same seed, same pixels).
        bit_depth : {8, 16}
        frame_index, stamp_ns : int
            Stored in the truth.

        Returns
        -------
        Rendered
            ``image`` (H, W) uint8/uint16 [row=y, col=x] and ``truth`` (FrameTruth).
        """
        points = self.image_points(particles)
        signal, micro = self.signal_e(points, particles.ids)
        signal += self.background_e()
        signal += self.optics.ambient_e
        image = self.digitize(self.expose(signal, rng), bit_depth)
        return Rendered(image, self._truth(particles, points, micro, frame_index, stamp_ns))

    def _truth(self, particles: Particles, points: ImagePoints, micro: MicroImages, frame_index: int,
               stamp_ns: int) -> FrameTruth:
        n = len(particles)
        n_views = np.zeros((n, N_LENS_TYPES), dtype=np.int64)
        seen = micro.inside
        np.add.at(n_views, (micro.particle_index[seen], micro.lens_type[seen].astype(np.int64)), 1)
        return FrameTruth(int(frame_index), int(stamp_ns), particles.ids.copy(), particles.xyz_mm.copy(),
                          particles.diameter_mm.copy(), points.x_px, points.y_px, points.virtual_depth, n_views,
                          micro)

    def render_white(self, rng: np.random.Generator, level: float = 0.7, bit_depth: int = 8,
                     dark_offset_e: float | None = None) -> np.ndarray:
        """A white (flat-field) image of the micro-lens array: what calibrate_mla averages.

        Bright vignetted discs of radius ``radius_px`` around the lens centres, dark gaps at
        the dark level, with shot and read noise.

        Parameters
        ----------
        rng : numpy Generator
        level : float
            Signal at the centre of an unvignetted lens as a fraction of full well.
        bit_depth : {8, 16}
        dark_offset_e : float, optional
            The white's dark offset, where it differs from the frames' (another black level or
            exposure); set `SensorParams.full_scale_e` to keep the gain.
        """
        if not 0.0 <= level <= 1.0:
            raise ValueError(f"white level must be a fraction of full well in [0, 1], got {level}")
        signal = (level * self.sensor.full_well_e) * self.transmission.reshape(self.shape).astype(np.float64)
        return self.digitize(self.expose(signal, rng, dark_offset_e), bit_depth)

    def render_dot_target(self, pose: Pose, spacing_mm: float, dot_diameter_mm: float, rng: np.random.Generator,
                          grid_shape: tuple[int, int] = (11, 11), bit_depth: int = 8,
                          brightness: float = 1.0, frame_index: int = 0, stamp_ns: int = 0) -> DotTarget:
        """A planar dot calibration target at a 6-DoF pose, through the same model.

        Dots are bright discs of ``dot_diameter_mm`` on a dark plane (the thesis's targets:
        white dots, diameter/spacing 1/20), each rendered as a particle of that diameter
        (foreshortening of tilted dots is ignored: they render round).

        Parameters
        ----------
        pose : Pose
            Target frame -> camera optical frame.
        spacing_mm, dot_diameter_mm : float
        rng : numpy Generator
        grid_shape : (rows, cols)
        bit_depth : {8, 16}
        brightness : float
            Relative dot brightness (1 = `OpticsParams.particle_flux_e` per dot).

        Returns
        -------
        DotTarget
            Truth particle ids are dot indices into ``grid_ij`` / ``target_mm``.
        """
        grid_ij, target_mm = dot_grid(spacing_mm, grid_shape)
        xyz = pose.apply(target_mm)
        particles = Particles(np.arange(grid_ij.shape[0]), xyz, np.full(grid_ij.shape[0], dot_diameter_mm),
                              np.full(grid_ij.shape[0], brightness))
        image, truth = self.render(particles, rng, bit_depth, frame_index, stamp_ns)
        return DotTarget(image, truth, grid_ij, target_mm, pose)
