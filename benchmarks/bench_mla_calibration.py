"""calibrate_mla on whites unlike the presets (#14.2): centre error against the true lattice.

Each seeded case (`plen_driver.synth.whites.white_case`) shifts the preset's lattice anywhere, so
the outer micro-images are cut by the sensor edge, rotates it within +-0.5 degrees, and draws the
per-type vignetting (none to strong), cos^4 on or off, a dark offset, 8 or 16 bit and 1-3 whites.
Per case: the fitted lattice's centre error at the true lens centres of the inner region (lenses
whose whole micro-image is on the sensor, and those more than two pitches inside), its p95 and
max, the share of lenses whose type is a consistent relabelling of the truth, and the lenses cut
by the edge that the fit left out. Then median and worst over the cases.

    eval "$(./plen env 2>/dev/null)"; python benchmarks/bench_mla_calibration.py [--cases 8] [--size 2048]
"""
from __future__ import annotations

import argparse
import itertools
import time

import numpy as np

from plen_driver.synth.whites import white_case
from plen_locate.mla_calibration import MlaCalibrationError, calibrate_mla


def centre_errors(fitted, true, width: int, height: int, margin_px: float) -> tuple[np.ndarray, float]:
    """Distance (px) from each true lens centre (``margin_px`` inside the sensor) to the fitted
    lattice's nearest centre, and the share of those lenses whose fitted type is the truth's under
    the best of the six relabellings."""
    table = true.lenses(width, height, margin_px=margin_px)
    ij, centres = fitted.nearest_lens(table.centres_px)
    types = np.asarray(fitted.lens_type(ij[:, 0], ij[:, 1]))
    agree = max(float(np.mean(np.asarray(order)[types] == table.types)) for order in itertools.permutations(range(3)))
    return np.hypot(*(centres - table.centres_px).T), agree


def main() -> None:
    """Run the cases and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", type=int, default=8, help="seeded cases (default 8)")
    parser.add_argument("--size", type=int, default=2048, help="square sensor side in px (default 2048, the R5)")
    parser.add_argument("--preset", default="macro_f2.4")
    args = parser.parse_args()
    print(f"{'seed':>4} {'rot deg':>7} {'vignetting':>16} {'cos4':>4} {'bits':>4} {'dark e-':>7} {'whites':>6} "
          f"{'p95 px':>8} {'max px':>8} {'p95 2p':>8} {'types':>6} {'cut':>4} {'s':>5}")
    p95s, maxima, agreements = [], [], []
    for seed in range(args.cases):
        case = white_case(seed, args.preset, (args.size, args.size))
        start = time.perf_counter()
        try:
            fit = calibrate_mla(case.whites)
        except MlaCalibrationError as error:
            print(f"{seed:>4} refused: {error}")
            p95s.append(np.inf)
            maxima.append(np.inf)
            agreements.append(0.0)
            continue
        seconds = time.perf_counter() - start
        radius = case.microlens.radius_px
        error, agree = centre_errors(fit.microlens, case.microlens, args.size, args.size, radius + 1.0)
        inner, _ = centre_errors(fit.microlens, case.microlens, args.size, args.size,
                                 2.0 * float(np.hypot(*case.microlens.a1_px)))
        p95s.append(float(np.percentile(error, 95)))
        maxima.append(float(error.max()))
        agreements.append(agree)
        vignetting = "/".join(f"{v:.2f}" for v in case.vignetting)
        print(f"{seed:>4} {case.rotation_deg:>7.3f} {vignetting:>16} {case.cos4!s:>4} {case.bit_depth:>4} "
              f"{case.dark_offset_e:>7.0f} {len(case.whites):>6} {p95s[-1]:>8.5f} {maxima[-1]:>8.5f} "
              f"{np.percentile(inner, 95):>8.5f} {agree:>6.4f} {fit.n_cut_by_edge:>4} {seconds:>5.1f}")
    print(f"centre error p95 over whole micro-images (px): median {np.median(p95s):.5f}, worst {np.max(p95s):.5f} "
          f"(bar < 0.05); max: median {np.median(maxima):.5f}, worst {np.max(maxima):.5f}; "
          f"types a consistent relabelling: worst {min(agreements):.4f}")


if __name__ == "__main__":
    main()
