"""Isolated micro-images of each spot model through the ETC 2D stage (issue #15's family loss).

    eval "$(./plen env 2>/dev/null)"; python benchmarks/bench_etc_spot_models.py [--flux-e 9000] [--trials 200]

One spot of each `plen_driver.synth.psf` model (``soft_disc``, the preset's; ``gaussian``;
``defocus_disc``; ``ring``) at geometric radius rho, its flux that of a defocused view of a family
camera at 1000 particles (~9000 e-; white 8300 e-, noise 30 e- per pixel), through the reference
2D stage at the locator's defaults (`detection.bandpass` w = 3, `find_peaks` at 0.05 of the white
level, `CentroidWindow` r' = 2.5 px, one refinement). Columns: the band-passed value at the spot
centre and its maximum (noise-free) and how far from the centre that maximum lies (px); over
noisy trials the mean number of peaks and the share with a centroid within 0.5 px of the truth.
A flat-topped spot (disc, ring) is hollowed by the 7x7 boxcar: its band-passed maximum moves to
the inner rim and falls below the fixed threshold at rho ~2-2.5 px, where the Gaussian of the same
second moment (twice the central value) is still found. The last column: the same share after the
frame pass's large-spot step (`plen_locate.etc.large_spots`, ``large_spot_ratio``), which moves a
rim peak to the centre of a coarse detector and centroids it there.
"""
from __future__ import annotations

import argparse

import numpy as np

from plen_driver.synth.psf import PSF_MODELS, stamp_profile
from plen_locate.etc import EtcConfig, large_spots
from plen_locate.etc.detection import CentroidWindow, WindowSet, bandpass, find_peaks

SIZE_PX = 41
SIGMA_PX = 0.6
RADII_PX = (1.0, 2.0, 2.5, 3.0, 3.5, 4.0)


def spot(model: str, rho_px: float, centre_xy: tuple[float, float], flux: float) -> np.ndarray:
    """A (SIZE_PX, SIZE_PX) float32 spot carrying ``flux`` (white level x px), [row=y, col=x]."""
    yy, xx = np.mgrid[0:SIZE_PX, 0:SIZE_PX].astype(np.float32)
    r = np.hypot(xx - centre_xy[0], yy - centre_xy[1]).reshape(1, -1)
    profile, norm = stamp_profile(model, r, np.array([rho_px]), SIGMA_PX)
    return (profile / norm[:, None]).reshape(SIZE_PX, SIZE_PX).astype(np.float32) * np.float32(flux)


def main(argv=None):
    """Print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--flux-e", type=float, default=9000.0, help="electrons in the micro-image")
    parser.add_argument("--white-e", type=float, default=8300.0, help="the white level, electrons")
    parser.add_argument("--noise-e", type=float, default=30.0, help="noise per pixel, electrons")
    parser.add_argument("--trials", type=int, default=200)
    args = parser.parse_args(argv)
    cfg = EtcConfig()
    rng = np.random.default_rng(1)
    window = CentroidWindow(cfg.centroid_radius_px, cfg.centroid_refine_iterations)
    windows = WindowSet.of((window,))
    gain, owner = np.ones((SIZE_PX, SIZE_PX), np.uint16), np.zeros((SIZE_PX, SIZE_PX), np.int32)
    flux, noise = args.flux_e / args.white_e, args.noise_e / args.white_e
    centre = (20.3, 20.6)
    print(f"flux {args.flux_e:.0f} e-, white {args.white_e:.0f} e-, noise {args.noise_e:.0f} e-/px; "
          f"w {cfg.background_half_width_px}, threshold {cfg.peak_threshold}, r' {cfg.centroid_radius_px} px")
    print(f"{'model':<13}{'rho px':>7}{'bp centre':>10}{'bp max':>8}{'max at px':>10}{'peaks':>7}{'found 0.5px':>12}"
          f"{'large-spot':>11}")
    for model in PSF_MODELS:
        for rho in RADII_PX:
            clean = spot(model, rho, centre, flux)
            filtered = bandpass(clean, cfg.background_half_width_px, 0.0)
            iy, ix = np.unravel_index(np.argmax(filtered), filtered.shape)
            peaks, found, recentred = [], 0, 0
            for _ in range(args.trials):
                noisy = clean + rng.normal(0.0, noise, clean.shape).astype(np.float32)
                band = bandpass(noisy, cfg.background_half_width_px, 0.0)
                at = find_peaks(band, cfg.peak_threshold, cfg.peak_half_width_px, 6)
                peaks.append(len(at))
                if len(at):
                    xy = window(band, at).xy_px
                    found += np.hypot(xy[:, 0] - centre[0], xy[:, 1] - centre[1]).min() < 0.5
                    values = np.zeros((5, 1, len(at)))
                    values[0, 0], values[1, 0] = xy[:, 0], xy[:, 1]
                    large_spots.recentre(noisy, gain, owner, at, np.zeros(len(at), np.int64),
                                         cfg.background_half_width_px, 0.0, cfg.large_spot_ratio,
                                         np.array([[SIZE_PX / 2, SIZE_PX / 2]]), windows, 0.0, values,
                                         np.zeros((1, len(at)), bool), np.zeros(len(at), bool))
                    recentred += np.hypot(values[0, 0] - centre[0], values[1, 0] - centre[1]).min() < 0.5
            print(f"{model:<13}{rho:>7.1f}{filtered[20:22, 20:22].max():>10.3f}{filtered.max():>8.3f}"
                  f"{np.hypot(ix - centre[0], iy - centre[1]):>10.2f}{np.mean(peaks):>7.2f}"
                  f"{found / args.trials:>12.2f}{recentred / args.trials:>11.2f}")


if __name__ == "__main__":
    main()
