"""Large flat-topped spots (`plen_locate.etc.large_spots`): peaks moved to the spot centre; compiled = reference."""
from __future__ import annotations

import numpy as np

from plen_driver.synth.psf import stamp_profile
from plen_locate.etc import large_spots
from plen_locate.etc.detection import CentroidWindow, WindowSet, bandpass, find_peaks

SIZE = 96


def frame_of(spots, noise=0.0, seed=0):
    """(SIZE, SIZE) float32 frame of (model, rho px, x, y, flux) spots (white-level units), one 'lens' over it all."""
    yy, xx = np.mgrid[0:SIZE, 0:SIZE].astype(np.float32)
    image = np.zeros((SIZE, SIZE), np.float32)
    for model, rho, x, y, flux in spots:
        r = np.hypot(xx - x, yy - y).reshape(1, -1)
        profile, norm = stamp_profile(model, r, np.array([rho]), 0.6)
        image += (profile / norm[:, None]).reshape(SIZE, SIZE).astype(np.float32) * np.float32(flux)
    return image + np.random.default_rng(seed).normal(0, noise, image.shape).astype(np.float32)


def pass_outputs(image, ratio=2.0, compiled=True):
    """Band-pass peaks of ``image`` recentred by `large_spots.recentre`: (peaks before, peaks after, values, moved)."""
    windows = WindowSet.of((CentroidWindow(2.5, 1), CentroidWindow(1.8, 1)))
    peaks = find_peaks(bandpass(image, 3, 0.0), 0.05, 1, 14)
    before = peaks.copy()
    n = len(peaks)
    lens = np.zeros(n, np.int64)
    values, cut, crowded = np.full((5, 2, n), np.nan), np.zeros((2, n), bool), np.ones(n, bool)
    gain = np.ones((SIZE, SIZE), np.uint16)
    owner = np.zeros((SIZE, SIZE), np.int32)
    moved = large_spots.recentre(image, gain, owner, peaks, lens, 3, 0.0, ratio, np.array([[SIZE / 2, SIZE / 2]]),
                                 windows, 0.0, values, cut, crowded, compiled=compiled)
    return before, peaks, values, moved, crowded


def test_a_hollowed_disc_peak_moves_to_its_centre_and_a_sharp_spot_stays():
    centre = (30.3, 40.6)
    sharp = (66.2, 50.4)
    image = frame_of([("defocus_disc", 2.5, *centre, 6.0), ("gaussian", 0.5, *sharp, 1.0)])
    before, after, values, moved, crowded = pass_outputs(image)
    near_disc = np.hypot(before[:, 0] - centre[0], before[:, 1] - centre[1]) < 4
    assert near_disc.any() and np.hypot(before[near_disc, 0] - centre[0], before[near_disc, 1] - centre[1]).min() > 1.0
    assert moved >= 1
    # every peak of the disc now lies on its centre pixel, and its centroid is the centre
    assert np.all(np.hypot(after[near_disc, 0] - centre[0], after[near_disc, 1] - centre[1]) < 0.75)
    hit = near_disc & np.isfinite(values[0, 0])
    error = np.hypot(values[0, 0, hit] - centre[0], values[1, 0, hit] - centre[1])
    # the rim peaks' own centroids (the band-pass's, in the same window) lie farther off
    window = CentroidWindow(2.5, 1)
    rim = window(bandpass(image, 3, 0.0), before[near_disc]).xy_px
    rim_error = np.hypot(rim[:, 0] - centre[0], rim[:, 1] - centre[1])
    assert hit.any() and error.max() < 0.3 and error.max() < 0.5 * rim_error.min(), (error, rim_error)
    assert not crowded[hit].any()
    at_sharp = np.hypot(before[:, 0] - sharp[0], before[:, 1] - sharp[1]) < 2
    assert at_sharp.sum() == 1 and np.array_equal(after[at_sharp], before[at_sharp])
    assert large_spots.recentre(image, np.ones((SIZE, SIZE), np.uint16), np.zeros((SIZE, SIZE), np.int32),
                                before.copy(), np.zeros(len(before), np.int64), 3, 0.0, 0.0, np.zeros((1, 2)),
                                WindowSet.of((CentroidWindow(2.5, 1),)), 0.0, np.zeros((5, 1, len(before))),
                                np.zeros((1, len(before)), bool), np.zeros(len(before), bool)) == 0  # ratio 0: off


def test_recentre_kernel_equals_its_reference():
    rng = np.random.default_rng(3)
    spots = [(model, rho, x, y, flux) for model, rho, x, y, flux in zip(
        rng.choice(["defocus_disc", "ring", "gaussian", "soft_disc"], 24), rng.uniform(0.3, 3.5, 24),
        rng.uniform(16, SIZE - 16, 24), rng.uniform(16, SIZE - 16, 24), rng.uniform(0.8, 8.0, 24))]
    image = frame_of(spots, noise=0.004, seed=4)
    compiled = pass_outputs(image)
    reference = pass_outputs(image, compiled=False)
    assert compiled[3] == reference[3] > 0
    np.testing.assert_array_equal(compiled[1], reference[1])
    np.testing.assert_array_equal(compiled[4], reference[4])
    np.testing.assert_allclose(compiled[2], reference[2], rtol=0, atol=1e-4, equal_nan=True)
