"""Point-spread models of the synthetic camera's micro-images and vignetting profiles of its lenses.

Every spot model is radially symmetric about the exact image point, so its continuous centroid is
that point; `stamp_profile` returns each sampled spot with its sum over its pixel window, which the
renderer divides by, so a spot carries its flux exactly (before the aperture and vignetting take
their share). The sampled centroid of a narrow spot still shows the pixel-locking of any sampled
spot; the truth records the stamp's own centroid (`MicroImages.centroid_px`).

Spot parameters: ``rho`` (px) is the geometric spot radius (particle image and micro-lens defocus,
see `render`), ``sigma`` (px) the Gaussian width of diffraction, pixel integration and aberration.

Models (`PSF_MODELS`):

``soft_disc`` (default)
    A disc of radius rho with a Gaussian edge of width sigma (`soft_disc`).
``gaussian``
    One Gaussian with the second moment of that soft disc, ``hypot(sigma, rho / 2)``.
``defocus_disc``
    A geometric defocus disc of radius ``hypot(rho, 2 sigma)`` (in focus, a disc of the second
    moment of the Gaussian sigma) whose edge is softened only by the pixel (a box of 1 px: sigma
    1/sqrt(12) px): flat top, sharp rim.
``ring``
    Ring-like diffraction: the soft disc holding 80 % of the flux and a bright ring (Gaussian
    section of width sigma) at ``rho + 2.5 sigma`` holding 20 % (the rings of a defocused,
    diffracting aperture in one term).

Vignetting profiles (`VIGNETTING_PROFILES`) of one micro-image, relative intensity at ``u = r / R``
for a rim fall-off ``s`` (intensity ``1 - s`` at the rim): ``quadratic`` ``1 - s u^2``, ``quartic``
``1 - s u^4`` (flat centre, steep rim), ``cos4`` ``(1 + c u^2)^-2`` with ``c = (1 - s)^-1/2 - 1``
(the natural fall-off of a lens of that field angle).
"""
from __future__ import annotations

import numpy as np
from scipy.special import erf

__all__ = ["PSF_MODELS", "VIGNETTING_PROFILES", "soft_disc", "spot_extent_px", "stamp_profile", "vignetting"]

PSF_MODELS = ("soft_disc", "gaussian", "defocus_disc", "ring")
VIGNETTING_PROFILES = ("quadratic", "quartic", "cos4")

_SQRT2 = np.sqrt(2.0)
#: Gaussian sigma (px) of integration over a 1 px box
PIXEL_SIGMA_PX = float(np.sqrt(1.0 / 12.0))
#: the ring model's share of the flux in its ring, and the ring's radius beyond rho in sigmas
RING_FRACTION = 0.2
RING_OFFSET_SIGMAS = 2.5


def soft_disc(r, rho, sigma):
    """Radially symmetric soft disc: radius rho, Gaussian edge sigma (unnormalised).

    ``erf((rho - r)/(sqrt2 s)) + erf((rho + r)/(sqrt2 s))`` is flat inside a wide disc
    and tends to a Gaussian of sigma s as rho -> 0 (there it is replaced by the limit to
    avoid 0/0 after normalisation). Keeps the dtype of ``r`` (float32 for stamps).
    """
    r = np.asarray(r)
    rho = np.asarray(rho, dtype=r.dtype)
    scale = r.dtype.type(1.0 / (_SQRT2 * sigma))
    with np.errstate(invalid="ignore"):
        out = erf((rho - r) * scale)
        out += erf((rho + r) * scale)
    small = rho < 0.05 * sigma
    if np.any(small):
        gauss = np.exp(r.dtype.type(-0.5 / sigma**2) * r * r)
        out = np.where(small, gauss, out)
    return out


def _check_model(model: str) -> None:
    if model not in PSF_MODELS:
        raise ValueError(f"unknown point-spread model {model!r}; known: {', '.join(PSF_MODELS)}")


def spot_extent_px(model: str, rho, sigma: float):
    """Radius (px) around the image point beyond which a spot of the model has no light.

    Four Gaussian sigmas beyond its outermost feature (for ``soft_disc`` ``rho + 4 sigma``).
    """
    _check_model(model)
    rho = np.asarray(rho, dtype=np.float64)
    if model == "gaussian":
        return 4.0 * np.hypot(sigma, 0.5 * rho)
    if model == "defocus_disc":
        return np.hypot(rho, 2.0 * sigma) + 4.0 * PIXEL_SIGMA_PX
    if model == "ring":
        return rho + (RING_OFFSET_SIGMAS + 4.0) * sigma
    return rho + 4.0 * sigma


def stamp_profile(model: str, r: np.ndarray, rho: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Spot profiles on pixel windows and their sums: ``profile / norm`` carries a flux of 1.

    Parameters
    ----------
    model : str
        One of `PSF_MODELS`.
    r : (M, K) float32
        Distance (px) of each window pixel's centre from its spot's exact image point.
    rho : (M,) float
        Geometric spot radius (px) per spot.
    sigma : float
        Gaussian width (px) of diffraction, pixel and aberration.

    Returns
    -------
    profile : (M, K) float32, unnormalised
    norm : (M,) float64
        Each row's sum (the soft disc's stays unnormalised so that its frames are those of before).
    """
    _check_model(model)
    dtype = r.dtype.type
    rho = np.asarray(rho, dtype=np.float64)[:, None]
    if model == "gaussian":
        width = np.hypot(sigma, 0.5 * rho).astype(r.dtype)
        profile = np.exp(dtype(-0.5) * (r / width) ** 2)
    elif model == "defocus_disc":
        profile = soft_disc(r, np.hypot(rho, 2.0 * sigma).astype(r.dtype), PIXEL_SIGMA_PX)
    else:
        profile = soft_disc(r, rho.astype(r.dtype), sigma)
    if model == "ring":
        ring = np.exp(dtype(-0.5 / sigma**2) * (r - (rho + RING_OFFSET_SIGMAS * sigma).astype(r.dtype)) ** 2)
        profile = (_normalised(profile, dtype(1.0 - RING_FRACTION))
                   + _normalised(ring, dtype(RING_FRACTION)))
    return profile, profile.sum(axis=1, dtype=np.float64)


def _normalised(profile: np.ndarray, total) -> np.ndarray:
    norm = profile.sum(axis=1, dtype=np.float64)
    return profile * (total / norm).astype(profile.dtype)[:, None]


def vignetting(profile, strength, u):
    """Relative intensity of micro-images at normalised radius ``u = r / R`` in [0, 1].

    Parameters
    ----------
    profile : (N,) array of str or str
        One of `VIGNETTING_PROFILES` per pixel (or one for all).
    strength : (N,) float or float
        Rim fall-off s in [0, 1): intensity 1 - s at u = 1.
    u : (N,) float32
    """
    u = np.asarray(u, dtype=np.float32)
    s = np.broadcast_to(np.asarray(strength, dtype=np.float32), u.shape)
    names = np.broadcast_to(np.asarray(profile), u.shape)
    out = np.ones_like(u)
    for name in np.unique(names):
        if name not in VIGNETTING_PROFILES:
            raise ValueError(f"unknown vignetting profile {name!r}; known: {', '.join(VIGNETTING_PROFILES)}")
        here = names == name
        uu, ss = u[here], s[here]
        if name == "quadratic":
            out[here] = 1.0 - ss * uu**2
        elif name == "quartic":
            out[here] = 1.0 - ss * uu**4
        else:
            c = (1.0 - ss) ** -0.5 - 1.0
            out[here] = (1.0 + c * uu**2) ** -2
    return out
