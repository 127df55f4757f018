"""`dot_centroids` (#14.3): unbiased centroids of big, dim, blurred dot images, on ground truth."""
from __future__ import annotations

import numpy as np
import pytest

from plen_driver.synth.psf import stamp_profile
from plen_locate.etc.detection import CentroidWindow, bandpass
from plen_locate.metric_calibration.dot_centroid import dot_centroids

TILE_PX = 32
RADIUS_PX = 11.1  # family camera 4's micro-image radius


def _spots(model: str, rho: float, n: int, rng: np.random.Generator, noise: float = 0.0, falloff: float = 0.49,
           max_offset_px: float = 7.6):
    """White-corrected micro-images (one spot of ``model`` each), true points, lens centres, sampled centroids.

    ``noise``: Gaussian noise of the raw frame (fraction of a spot pixel's peak), divided by a quartic
    vignetting of ``falloff`` at the rim like the white correction does (more noise towards the rim).
    The sampled centroid is that of the spot's pixels (a spot sharper than a pixel is not sampled
    symmetrically about its point: pixel-locking, zero on average over sub-pixel positions).
    """
    side = int(np.ceil(np.sqrt(n)))
    yy, xx = np.mgrid[:side * TILE_PX, :side * TILE_PX].astype(np.float64)
    tiles = np.arange(n)
    centres = np.column_stack([(tiles % side + 0.5) * TILE_PX, (tiles // side + 0.5) * TILE_PX]) \
        + rng.uniform(-0.5, 0.5, (n, 2))
    angle = rng.uniform(0.0, 2 * np.pi, n)
    truth = centres + (max_offset_px * np.sqrt(rng.uniform(0, 1, n)))[:, None] * np.column_stack(
        [np.cos(angle), np.sin(angle)])
    tile = np.minimum(yy // TILE_PX, side - 1) * side + np.minimum(xx // TILE_PX, side - 1)
    tile = np.where(tile < n, tile, 0).astype(np.int64)
    r_lens = np.hypot(xx - centres[tile, 0], yy - centres[tile, 1])
    aperture = np.clip(RADIUS_PX + 0.5 - r_lens, 0.0, 1.0)
    white = aperture * (1.0 - falloff * np.minimum(r_lens / RADIUS_PX, 1.0) ** 4)
    r = np.hypot(xx - truth[tile, 0], yy - truth[tile, 1]).astype(np.float32)
    profile, _ = stamp_profile(model, r.reshape(1, -1), np.array([rho]), np.float32(0.43))
    profile = profile.reshape(r.shape).astype(np.float64)
    raw = profile / profile.max() * white + noise * rng.standard_normal(r.shape)
    corrected = np.where(white > 0.2, raw / np.maximum(white, 1e-9), 0.0).astype(np.float32)
    mass = np.bincount(tile.ravel(), profile.ravel(), n)
    sampled = np.column_stack([np.bincount(tile.ravel(), (profile * xx).ravel(), n),
                               np.bincount(tile.ravel(), (profile * yy).ravel(), n)]) / mass[:, None]
    return corrected, truth, centres, sampled


def _radial(xy, truth, centres):
    """Error along the direction from the lens centre to the true point (outwards positive), px."""
    outward = truth - centres
    unit = outward / np.maximum(np.hypot(*outward.T), 1e-9)[:, None]
    return np.einsum("ij,ij->i", xy - truth, unit)


@pytest.mark.parametrize("model", ["gaussian", "defocus_disc", "ring"])
def test_big_blurred_spots_started_off_centre_converge_on_their_centre(model):
    # family camera 4's type-0 discs at v 3.4-4.2: 2.8-3.4 px; the frame pass's 3.5 px window started on the peak
    # pixel kept part of its offset (a 3.3 px disc 1 px off: 0.26 px median error)
    rng = np.random.default_rng(3)
    # (spots wholly inside their micro-image, against their sampled centroid: the sharp-edged disc's pixel-locking
    # is 0.02 px)
    corrected, truth, centres, sampled = _spots(model, 3.4, 64, rng, max_offset_px=5.0)
    start = truth + rng.choice([-1.0, 1.0], (64, 2))
    found = dot_centroids(corrected, start, centres, RADIUS_PX)
    assert found.valid.all()
    error = np.hypot(*(found.xy_px - sampled).T)
    assert np.median(error) < 0.003 and error.max() < 0.01, (np.median(error), error.max())
    old = CentroidWindow(3.5, 1)(bandpass(corrected, 6, 0.0), np.rint(start).astype(np.int64), centres, RADIUS_PX)
    assert np.median(np.hypot(*(old.xy_px - sampled).T)) > 10 * np.median(error)


def test_no_outward_pull_from_noise_amplified_towards_the_rim():
    # the white correction raises the noise towards each rim; the band-pass's threshold keeps its positive half on
    # the spots' dim edges, a pull outwards (v low, B_i high). Signed, unthresholded values in a symmetric window
    # do not: over 900 defocus discs of 3.4 px the mean radial error stays within 0.003 px of 0 (its standard
    # error ~0.001 px; the thresholded pass: about +0.07 px and a few wild ones)
    rng = np.random.default_rng(5)
    corrected, truth, centres, _ = _spots("defocus_disc", 3.4, 900, rng, noise=0.05)
    start = truth + rng.uniform(-0.7, 0.7, truth.shape)
    found = dot_centroids(corrected, start, centres, RADIUS_PX)
    radial = _radial(found.xy_px[found.valid], truth[found.valid], centres[found.valid])
    assert found.valid.mean() > 0.99
    assert abs(radial.mean()) < 0.003, radial.mean()
    assert np.sqrt(np.mean(radial ** 2)) < 0.05


def test_spots_near_the_rim_keep_the_aperture_symmetric_weights():
    # spots whose window reaches the micro-image rim: the pixels whose mirror through the estimate lies outside
    # the aperture are left out, and the white correction's zeroed rim pixels with them (RIM_INSET_PX)
    rng = np.random.default_rng(7)
    corrected, truth, centres, _ = _spots("gaussian", 2.0, 144, rng, max_offset_px=8.0)
    near = np.hypot(*(truth - centres).T) > 7.3  # its ~3.8 px window reaches the rim inset
    found = dot_centroids(corrected, truth + 0.5, centres, RADIUS_PX)
    assert near.sum() > 10 and (found.kept_fraction[near] < 1.0).all()
    assert np.abs(_radial(found.xy_px, truth, centres)[near]).max() < 0.01
