"""Dot-image centroids against ground truth: the frame pass's window against `dot_centroids` (#14.3).

Micro-images of family camera 4's kind (radius 11.1 px, a quartic vignetting of 49 % at the rim, white
at 0.52 of a 12 719 e- full well, read noise 7.7 e-, mono8 at 57.6 e-/DN, ambient light of 130 e-), one
spot each at a random sub-pixel point between the lens centre and ``radius - rim margin``, of each
spot model of the family (`plen_driver.synth.psf`: gaussian, defocus disc, ring; sigma 0.43 px) and
geometric radius rho. Both centroids see the same frames: white-corrected with the exact background
(frame minus the dark offset and the ambient light, divided by the white), then

* "pass": the dot locator's frame pass (`dot_target_etc_config`): the 13 x 13 band-pass, zeroed at 3
  sigma of the rim noise, the brightest pixel as the start, `CentroidWindow` (3.5 px, one refine pass,
  aperture-symmetric near the rim);
* "new": `dot_centroids` from the pass's centroid, on the white-corrected frame.

Printed per model and rho: the radial error (outwards from the lens centre positive: the sign that
lowers v) as median and mean with its standard error, and the RMS error, px; noise-free rows show the
centroid's own bias.

    python benchmarks/bench_dot_centroid.py [--spots 400] [--seed 1]
"""
from __future__ import annotations

import argparse

import numpy as np

from plen_driver.synth.psf import stamp_profile
from plen_locate.etc.detection import CentroidWindow, bandpass
from plen_locate.metric_calibration.dot_centroid import dot_centroids
from plen_locate.metric_calibration.targets import DOT_CENTROID_RADIUS_PX, DOT_RIM_MARGIN_PX

TILE_PX = 32
RADIUS_PX = 11.1
FALLOFF = 0.49
WHITE_E = 0.52 * 12719.0
READ_E = 7.7
E_PER_DN = 57.6
AMBIENT_E = 130.0
SIGMA_PX = 0.43
#: flux of one view of a dot (e-): a dot's 4e5 e- spread over the cone at v = 3.5
VIEW_FLUX_E = 4.0e4
NOISE_SIGMAS = 3.0


def render(model: str, rho: float, n: int, rng: np.random.Generator, noisy: bool):
    """Mosaic of ``n`` micro-images (one spot each): corrected frame, white, true points, lens centres."""
    side = int(np.ceil(np.sqrt(n)))
    shape = (side * TILE_PX, side * TILE_PX)
    yy, xx = np.mgrid[:shape[0], :shape[1]].astype(np.float64)
    tiles = np.arange(n)
    centres = np.column_stack([(tiles % side) * TILE_PX + TILE_PX / 2 + rng.uniform(-0.5, 0.5, n),
                               (tiles // side) * TILE_PX + TILE_PX / 2 + rng.uniform(-0.5, 0.5, n)])
    radial = (RADIUS_PX - DOT_RIM_MARGIN_PX) * np.sqrt(rng.uniform(0, 1, n))
    angle = rng.uniform(0, 2 * np.pi, n)
    truth = centres + radial[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
    tile_of = (np.clip(yy // TILE_PX, 0, side - 1) * side + np.clip(xx // TILE_PX, 0, side - 1)).astype(np.int64)
    tile_of[tile_of >= n] = 0
    lens = centres[tile_of]
    r_lens = np.hypot(xx - lens[..., 0], yy - lens[..., 1])
    aperture = np.clip(RADIUS_PX + 0.5 - r_lens, 0, 1)
    vignet = 1.0 - FALLOFF * np.clip(r_lens / RADIUS_PX, 0, 1) ** 4
    transmission = aperture * vignet
    point = truth[tile_of]
    r = np.hypot(xx - point[..., 0], yy - point[..., 1]).astype(np.float32)
    profile, _ = stamp_profile(model, r.reshape(1, -1), np.array([rho]), np.float32(SIGMA_PX))
    profile = profile.reshape(shape)
    norm = np.bincount(tile_of.ravel(), weights=profile.ravel().astype(np.float64), minlength=n)
    signal = VIEW_FLUX_E * profile / norm[tile_of] * transmission
    white = WHITE_E * transmission
    dark = 900.0
    electrons = signal + AMBIENT_E + dark
    if noisy:
        electrons = electrons + rng.normal(0, 1, shape) * np.sqrt(signal + AMBIENT_E + READ_E ** 2)
        electrons = np.rint(electrons / E_PER_DN) * E_PER_DN  # mono8
    gain = np.where(white > 0.2 * WHITE_E, 1.0 / np.maximum(white, 1e-9), 0.0)
    corrected = ((electrons - dark - AMBIENT_E) * gain).astype(np.float32)
    rim_noise = np.sqrt(AMBIENT_E + READ_E ** 2 + E_PER_DN ** 2 / 12) / (WHITE_E * (1 - FALLOFF))
    return corrected, truth, centres, rim_noise


def frame_pass_centroids(corrected, truth, centres, rim_noise, noisy: bool):
    """The dot locator's pass: band-pass with threshold, brightest pixel near the truth, CentroidWindow."""
    filtered = bandpass(corrected, 6, NOISE_SIGMAS * rim_noise if noisy else 0.0)
    n = truth.shape[0]
    base = np.rint(truth).astype(np.int64)
    h = 3
    oy, ox = np.mgrid[-h:h + 1, -h:h + 1]
    patch = filtered[base[:, 1, None] + oy.ravel(), base[:, 0, None] + ox.ravel()]
    best = patch.argmax(axis=1)
    peaks = np.column_stack([base[:, 0] + ox.ravel()[best], base[:, 1] + oy.ravel()[best]])
    window = CentroidWindow(DOT_CENTROID_RADIUS_PX, 1)
    found = window(filtered, peaks, centres, RADIUS_PX)
    return found.xy_px, np.ones(n, bool)


def radial_error(xy, truth, centres):
    """Error along the lens centre -> true point direction (outwards positive) and its length, px."""
    outward = truth - centres
    length = np.hypot(*outward.T)
    unit = np.where(length[:, None] > 1e-6, outward / np.maximum(length, 1e-6)[:, None], 0.0)
    d = xy - truth
    return np.einsum("ij,ij->i", d, unit), np.hypot(*d.T)


def main() -> None:
    """Print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--spots", type=int, default=400)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--models", nargs="+", default=["gaussian", "defocus_disc", "ring"])
    parser.add_argument("--rho", type=float, nargs="+", default=[1.0, 2.0, 2.8, 3.4])
    args = parser.parse_args()
    print(f"{'model':>13s}{'rho':>5s}{'noise':>6s}{'method':>7s}{'radial med':>11s}{'mean':>9s}{'+-':>7s}"
          f"{'rms':>7s}{'n':>5s}")
    for model in args.models:
        for rho in args.rho:
            for noisy in (False, True):
                rng = np.random.default_rng([args.seed, int(10 * rho), len(model), noisy])
                corrected, truth, centres, rim_noise = render(model, rho, args.spots, rng, noisy)
                start, ok = frame_pass_centroids(corrected, truth, centres, rim_noise, noisy)
                new = dot_centroids(corrected, start, centres, RADIUS_PX)
                for name, xy, valid in (("pass", start, ok), ("new", new.xy_px, new.valid)):
                    radial, total = radial_error(xy[valid], truth[valid], centres[valid])
                    print(f"{model:>13s}{rho:>5.1f}{'yes' if noisy else 'no':>6s}{name:>7s}{np.median(radial):>+11.4f}"
                          f"{radial.mean():>+9.4f}{radial.std() / np.sqrt(radial.size):>7.4f}"
                          f"{np.sqrt(np.mean(total ** 2)):>7.3f}{radial.size:>5d}", flush=True)


if __name__ == "__main__":
    main()
