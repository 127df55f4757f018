"""Inputs and exact ground truth of the synthetic camera: particles, image points, micro-images, frame truth.

Conventions as in `render`: object space mm in the camera optical frame, image space x_px right,
y_px down (pixel centres at integers), one column per lens type.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

__all__ = ["FrameTruth", "ImagePoints", "MicroImages", "Particles", "Rendered"]


# --------------------------------------------------------------------------------------------
# inputs and ground truth
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Particles:
    """Particles in object space.

    Attributes
    ----------
    ids : (N,) int64
        Particle identities (never reused by the flows).
    xyz_mm : (N, 3) float64
        Centres in the camera optical frame (mm; z forward from the main lens).
    diameter_mm : (N,) float64
        Physical diameters (mm).
    brightness : (N,) float64
        Relative scattered light (1 = `OpticsParams.particle_flux_e`).
    """

    ids: np.ndarray
    xyz_mm: np.ndarray
    diameter_mm: np.ndarray
    brightness: np.ndarray | None = None

    def __post_init__(self) -> None:
        ids = np.asarray(self.ids, dtype=np.int64).reshape(-1)
        n = ids.shape[0]
        xyz = np.asarray(self.xyz_mm, dtype=np.float64).reshape(n, 3) if n else np.zeros((0, 3))
        diameter = np.broadcast_to(np.asarray(self.diameter_mm, dtype=np.float64), (n,)).copy()
        brightness = (np.ones(n) if self.brightness is None
                      else np.broadcast_to(np.asarray(self.brightness, dtype=np.float64), (n,)).copy())
        if not np.all(np.isfinite(xyz)):
            raise ValueError("particle positions xyz_mm must be finite")
        if np.any(~np.isfinite(diameter) | (diameter < 0)):
            raise ValueError("particle diameters must be finite and >= 0")
        if np.any(~np.isfinite(brightness) | (brightness < 0)):
            raise ValueError("particle brightness must be finite and >= 0")
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "xyz_mm", xyz)
        object.__setattr__(self, "diameter_mm", diameter)
        object.__setattr__(self, "brightness", brightness)

    def __len__(self) -> int:
        return int(self.ids.shape[0])


@dataclass(frozen=True)
class ImagePoints:
    """Particles in image space, one row per particle, one column per lens type.

    Attributes
    ----------
    x_px, y_px : (N, 3) float64
        Virtual point position on the sensor grid for lens type 0, 1, 2.
    virtual_depth : (N, 3) float64
        Virtual depth v for each type (NaN where the model has no image).
    radius_px : (N, 3) float64
        Radius of the particle's (virtual) main-lens image, px; a micro-image shows it
        divided by v.
    flux_e : (N,) float64
        Electrons from the particle over all micro-images.
    """

    x_px: np.ndarray
    y_px: np.ndarray
    virtual_depth: np.ndarray
    radius_px: np.ndarray
    flux_e: np.ndarray

    def __len__(self) -> int:
        return int(self.flux_e.shape[0])


@dataclass(frozen=True)
class MicroImages:
    """Micro-images that receive light, one row per (particle, lens) pair (struct of arrays).

    Attributes
    ----------
    particle_index : (M,) int64
        Row of the particle in the frame's truth arrays.
    particle_id : (M,) int64
    lens_ij : (M, 2) int64
        Lattice index (i, j) of the lens.
    lens_type : (M,) int8
    lens_centre_px : (M, 2) float64
        Micro-image centre [x_px, y_px].
    x_px, y_px : (M,) float64
        Exact image of the particle centre, ``c + (p - c) / v``.
    inside : (M,) bool
        The particle centre's image lies inside the micro-image (``|x - c| <= R``): the
        lenses that see the point. Rows with ``inside`` False are slivers of particles
        centred just outside the aperture.
    cut : (M,) bool
        Less than `OpticsParams.cut_threshold` of the spot lies inside the aperture and on
        the sensor: the centroid of what is visible is biased towards the lens centre.
    visible_fraction : (M,) float64
        Fraction of the spot's light inside the aperture and on the sensor.
    centroid_px : (M, 2) float64
        Intensity centroid of the noise-free rendered (masked, vignetted) spot.
    flux_e : (M,) float64
        Electrons arriving in this micro-image (after aperture, before vignetting).
    spot_radius_px : (M,) float64
        Disc radius rho of the spot (particle image and defocus), px.
    spot_sigma_px : (M,) float64
        Gaussian edge sigma (diffraction, pixel, aberration), px.
    defocus_radius_px : (M,) float64
        Defocus blur radius of the lens type at this depth, px.
    """

    particle_index: np.ndarray
    particle_id: np.ndarray
    lens_ij: np.ndarray
    lens_type: np.ndarray
    lens_centre_px: np.ndarray
    x_px: np.ndarray
    y_px: np.ndarray
    inside: np.ndarray
    cut: np.ndarray
    visible_fraction: np.ndarray
    centroid_px: np.ndarray
    flux_e: np.ndarray
    spot_radius_px: np.ndarray
    spot_sigma_px: np.ndarray
    defocus_radius_px: np.ndarray

    def __len__(self) -> int:
        return int(self.particle_index.shape[0])

    def select(self, mask) -> "MicroImages":
        """The rows where ``mask`` (bool (M,) or index array) holds."""
        return MicroImages(**{name: getattr(self, name)[mask] for name in self.__dataclass_fields__})

    @staticmethod
    def concatenate(parts: list["MicroImages"]) -> "MicroImages":
        """Rows of several tables in order."""
        if not parts:
            return _empty_micro_images()
        return MicroImages(**{name: np.concatenate([getattr(p, name) for p in parts])
                              for name in MicroImages.__dataclass_fields__})


def _empty_micro_images() -> MicroImages:
    f = np.zeros(0)
    return MicroImages(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2), np.int64),
                       np.zeros(0, np.int8), np.zeros((0, 2)), f, f, np.zeros(0, bool), np.zeros(0, bool),
                       f, np.zeros((0, 2)), f, f, f, f)


@dataclass(frozen=True)
class FrameTruth:
    """Exact ground truth of one rendered frame.

    Attributes
    ----------
    frame_index : int
    stamp_ns : int
        Acquisition time (integer ns).
    particle_id : (N,) int64
    xyz_mm : (N, 3) float64
        Object-space centres (mm, camera optical frame).
    diameter_mm : (N,) float64
    x_px, y_px, virtual_depth : (N, 3) float64
        Per-type image-space point (columns: lens type 0, 1, 2).
    n_views : (N, 3) int64
        Number of micro-images per type that see the particle centre (``inside``).
    micro_images : MicroImages
        Every micro-image of every particle.
    """

    frame_index: int
    stamp_ns: int
    particle_id: np.ndarray
    xyz_mm: np.ndarray
    diameter_mm: np.ndarray
    x_px: np.ndarray
    y_px: np.ndarray
    virtual_depth: np.ndarray
    n_views: np.ndarray
    micro_images: MicroImages = field(repr=False)

    def __len__(self) -> int:
        return int(self.particle_id.shape[0])

    def micro_images_of(self, particle_id: int) -> MicroImages:
        """The micro-images of one particle (by id)."""
        return self.micro_images.select(self.micro_images.particle_id == int(particle_id))


class Rendered(NamedTuple):
    """A rendered frame: pixels (uint8/uint16 [row=y, col=x]) and its ground truth."""

    image: np.ndarray
    truth: FrameTruth
