"""calibrate_mla over the camera family (#14.1, #14.2): centre error against the true lattice.

Each camera of `plen_driver.synth.family` (a row with its `describe()`) has its own lattice
(pitch +-1 %, rotation +-0.5 degrees, origin anywhere, so the outer micro-images are cut by the
sensor edge), lens-type arrangement, per-type vignetting of several shapes, cos^4 on or off, white
dark offset, gain, read noise, 8 or 16 bit, sensor size and 1-3 whites. Per camera: the fitted
lattice's centre error at the true lens centres (p95 and max) over the lenses whose whole
micro-image is on the sensor, and its p95 over the inner region (lenses more than two pitches
inside), the share of lenses whose type is a consistent relabelling of the truth, the micro-images
cut by the edge that the fit left out, and the time. Then median and worst over the family.

    eval "$(./plen env 2>/dev/null)"; python benchmarks/bench_mla_calibration.py [--cameras 8] [--first-seed 0]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from plen_driver.synth.family import DrawnCamera, draw_camera
from plen_locate.mla_calibration import MlaCalibrationError, calibrate_mla

#: the bar on the worst camera's centre error p95 (px, issue #14)
BAR_P95_PX = 0.05
#: the bar on the share of lenses whose type is a consistent relabelling of the truth
BAR_TYPES = 0.99


def centre_errors(fitted, camera: DrawnCamera, margin_px: float) -> np.ndarray:
    """Distance (px) from each true lens centre ``margin_px`` inside the sensor to the fitted lattice's nearest."""
    width, height = camera.size_px
    table = camera.microlens.lenses(width, height, margin_px=margin_px)
    _, centres = fitted.nearest_lens(table.centres_px)
    return np.hypot(*(centres - table.centres_px).T)


def main() -> None:
    """Run the family and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cameras", type=int, default=8, help="cameras of the family (default 8)")
    parser.add_argument("--first-seed", type=int, default=0, help="seed of the first camera (default 0)")
    parser.add_argument("--preset", default="macro_f2.4")
    args = parser.parse_args()
    print(f"{'p95 px':>8} {'max px':>8} {'p95 in':>8} {'types':>6} {'cut':>4} {'s':>5}  camera")
    rows = []
    for seed in range(args.first_seed, args.first_seed + args.cameras):
        camera = draw_camera(seed, args.preset)
        whites = camera.render_white(np.random.default_rng([seed, 1]))
        start = time.perf_counter()
        try:
            fit = calibrate_mla(whites)
        except MlaCalibrationError as error:
            print(f"refused: {error}  {camera.describe()}")
            rows.append((np.inf, np.inf, np.inf, 0.0))
            continue
        seconds = time.perf_counter() - start
        whole = centre_errors(fit.microlens, camera, camera.microlens.radius_px + 1.0)
        inner = centre_errors(fit.microlens, camera, 2.0 * float(np.hypot(*camera.microlens.a1_px)))
        _, share = camera.type_relabelling(fit.microlens)
        rows.append((float(np.percentile(whole, 95)), float(whole.max()), float(np.percentile(inner, 95)), share))
        print(f"{rows[-1][0]:>8.5f} {rows[-1][1]:>8.5f} {rows[-1][2]:>8.5f} {share:>6.4f} {fit.n_cut_by_edge:>4} "
              f"{seconds:>5.1f}  {camera.describe()}", flush=True)
    p95, maxima, inner, shares = (np.array(column) for column in zip(*rows))
    print(f"centre error p95, whole micro-images (px): median {np.median(p95):.5f}, worst {p95.max():.5f}; "
          f"inner region: median {np.median(inner):.5f}, worst {inner.max():.5f} (bar < {BAR_P95_PX}); "
          f"max: median {np.median(maxima):.5f}, worst {maxima.max():.5f}")
    print(f"types a consistent relabelling of the truth: median {np.median(shares):.4f}, worst {shares.min():.4f} "
          f"(bar >= {BAR_TYPES}); refused: {int(np.sum(~np.isfinite(p95)))} of {len(rows)}")


if __name__ == "__main__":
    main()
