"""The ETC frame pass's compiled kernels against their readable references (`compiled=False`).

`detection.centroid_kernel` (float32, one gather shared by the windows) against
`detection.centroids_reference` (float64 numpy, each window on its own), and the whole
`frame_pass.frame_kernel` (white correction, band-pass, peaks, lens, centroids, crowded choice)
against `FramePass`'s reference pass, on a small rendered frame.
"""
from __future__ import annotations

import numpy as np
import pytest

from etc_synthetic import particles_in_view
from plen_locate.etc import EtcConfig, EtcLocator
from plen_locate.etc.detection import CentroidWindow, centroids_in_windows


def _spots(rng, shape, n, sigma_px=1.0):
    """Gaussian spots of random brightness on a noisy floor, clipped at 0 like a band-passed frame."""
    yy, xx = np.mgrid[:shape[0], :shape[1]]
    image = np.zeros(shape)
    for cx, cy, a in zip(rng.uniform(6, shape[1] - 6, n), rng.uniform(6, shape[0] - 6, n), rng.uniform(0.1, 1, n)):
        image += a * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * sigma_px ** 2))
    return np.maximum(image + rng.normal(0, 0.02, shape), 0).astype(np.float32)


@pytest.mark.parametrize("refine_iterations", [0, 1, 2])
@pytest.mark.parametrize("aperture", [False, True])
def test_centroid_kernel_equals_its_reference(refine_iterations, aperture):
    rng = np.random.default_rng(40 + refine_iterations)
    image = _spots(rng, (96, 128), 60)
    peaks = rng.integers(8, [120, 88], (300, 2))
    # lens centres 5-11 px away: most windows reach the 10 px aperture, some are cut, some clear of it
    angle, distance = rng.uniform(0, 2 * np.pi, 300), rng.uniform(0, 11, 300)
    centres = peaks + distance[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
    windows = (CentroidWindow(2.5, refine_iterations), CentroidWindow(1.8, refine_iterations))
    args = (centres, 10.0) if aperture else (None, None)
    compiled = centroids_in_windows(windows, image, peaks, *args)
    reference = centroids_in_windows(windows, image, peaks, *args, compiled=False)
    for got, want in zip(compiled, reference):
        # float32 kernel against float64: equal to the kernel's rounding
        np.testing.assert_allclose(got.xy_px, want.xy_px, atol=2e-5)
        np.testing.assert_allclose(got.mass, want.mass, rtol=1e-5, atol=1e-6)
        # the square root of a float32 variance that cancels to ~0 is ~5e-4: compare the variances
        np.testing.assert_allclose(got.size_px ** 2, want.size_px ** 2, atol=2e-5)
        np.testing.assert_allclose(got.kept_fraction, want.kept_fraction, atol=1e-5)
        np.testing.assert_array_equal(got.cut, want.cut)
        assert np.abs(want.xy_px - peaks).max() > 0.3  # sub-pixel offsets taken, not the peak pixels
    if aperture:
        kept = reference[0].kept_fraction
        assert (kept < 0.99).sum() > 20 and reference[0].cut.sum() > 20  # the aperture weights were exercised


def test_frame_pass_equals_its_reference_pass(setup):
    rng = np.random.default_rng(17)
    white = setup.camera.render_white(rng)
    image, _ = setup.camera.render(particles_in_view(setup, 60, rng), rng)
    locator = EtcLocator(setup.calibration, white, EtcConfig())
    frame_pass = locator.frame_pass
    filtered = np.empty(image.shape, np.float32)
    got = {k: np.array(v) for k, v in vars(frame_pass(image, filtered_out=filtered)).items() if k != "filtered"}
    want_filtered = np.empty(image.shape, np.float32)
    want = vars(frame_pass(image, filtered_out=want_filtered, compiled=False))
    np.testing.assert_allclose(filtered, want_filtered, atol=2e-6)
    for name in ("peaks_xy", "lens", "crowded", "cut"):
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)
    owned = got["lens"] >= 0
    assert owned.sum() > 100 and got["crowded"].sum() > 0 and got["cut"].sum() > 0
    for name, atol in (("x_px", 2e-5), ("y_px", 2e-5), ("mass", 1e-5), ("kept_fraction", 1e-5)):
        np.testing.assert_allclose(got[name][owned], want[name][owned], atol=atol, err_msg=name)
    np.testing.assert_allclose(got["size_px"][owned] ** 2, want["size_px"][owned] ** 2, atol=2e-5)
