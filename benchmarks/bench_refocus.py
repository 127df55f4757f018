"""Refocus methods against ETC on the same synthetic frames, and the speed of the raw depth estimator.

    eval "$(./plen env 2>/dev/null)"
    python benchmarks/bench_refocus.py [--densities 250 1000] [--frames 2] [--speed-only]

Frames: those of ``bench_etc_accuracy`` (the ``macro_f2.4`` preset camera, 85 mm, Table 6,
lens types focused at the preset's design depths, shot and read noise, 8 bit; particles uniform
in the preset's 60 x 60 x 60 mm volume where they image onto the sensor, v >= 2), at two particle
sizes: the preset's 0.296 mm and twice that diameter (the vortex experiment's particles had
about twice the image radius of the others, thesis 7.1). Every method sees the same frames.

Methods:
* ``etc``: `EtcLocator` with its defaults (the ETC engineer's);
* ``etc-correlation``: the same, linked by cross-correlation (`CorrelationEtcLocator`);
* ``refocus (RxLive)``: `RefocusLocator` on the synthetic camera's RxLive-style outputs of each
  frame (`synth.rxlive.refocus_outputs`: total focus + three depth maps with gaps, noise,
  outliers and ghost depths), thesis 3.2;
* ``refocus-raw``: `RawRefocusLocator`, the refocus locator on plen's own depth maps and total
  focus estimated from the raw frame.
The large particles use larger image-space radii for the refocus methods (`LARGE`, and for
refocus-raw a 7 x 7 correlation template and a lower total-focus peak threshold, since its
renderings of large particles are dimmer); the ETC methods keep their defaults.

Scoring (`plen_locate.evaluation`, as bench_etc_accuracy): one-to-one matching inside 0.5 mm
in-plane and 3 mm in depth; located = matched / true particles in view; "seen" counts only
particles imaged in >= 3 micro-images of one lens type; ghosts = unmatched / located; X/Y/Z95 =
95 % half-widths of the errors of the matched particles. CPU = median process time per frame
(OpenCV on one thread; numpy single-threaded for these element-wise operations).

Over the camera family (each camera's true calibration, white and volume) the same scoring of
``refocus-raw`` and ``etc-correlation`` is in ``bench_etc_accuracy.py --cameras 8 --methods
refocus-raw etc-correlation`` (its `FAMILY_METHODS`; RxLive outputs are not drawn for family
cameras).

Speed: `RawDepthEstimator.estimate` per 2048 x 2048 frame, median CPU time over the frames,
with its stages.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_etc_accuracy import TOLERANCE_XY_MM, TOLERANCE_Z_MM, camera_and_preset, particles_in_view  # noqa: E402
from plen_driver.synth.rxlive import refocus_outputs  # noqa: E402
from plen_driver.synth.truth import Particles  # noqa: E402
from plen_locate.etc import EtcLocator  # noqa: E402
from plen_locate.evaluation import LocationScore, locatable  # noqa: E402
from plen_locate.refocus import RawDepthConfig, RefocusConfig, RefocusLocator  # noqa: E402
from plen_locate.refocus.config import RAW_REFOCUS_CONFIG  # noqa: E402
from plen_locate.refocus.etc_correlation import CorrelationEtcLocator  # noqa: E402
from plen_locate.refocus.raw_depth import RawDepthEstimator, RawRefocusLocator  # noqa: E402

#: radii for particles of twice the diameter (their total-focus images are about twice as wide)
LARGE = dict(background_half_width_px=15, centroid_radius_px=12.0, depth_radius_px=12.0, peak_half_width_px=12,
             noise_filter_px=2.0)
LARGE_RAW = RawDepthConfig(patch_radius_px=3, depth_radius_px=12.0, render_radius_px=8.0)


def render(camera, preset, n, frames, seed, diameter_factor):
    """``frames`` rendered frames of ``n`` particles, their diameters scaled by ``diameter_factor``."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(frames):
        chosen = particles_in_view(camera, preset, n, rng)
        particles = Particles(chosen.ids, chosen.xyz_mm, chosen.diameter_mm * diameter_factor)
        image, truth = camera.render(particles, rng, frame_index=k)
        out.append((image, truth, refocus_outputs(camera, truth, rng)))
    return out


def score(locate, frames):
    """Locate every frame with ``locate``; scores against all and against seen particles, CPU s."""
    all_particles = LocationScore(TOLERANCE_XY_MM, TOLERANCE_Z_MM)
    seen = LocationScore(TOLERANCE_XY_MM, TOLERANCE_Z_MM)
    cpu = []
    for frame in frames:
        start = time.process_time()
        table = locate(frame)
        cpu.append(time.process_time() - start)
        xyz = np.column_stack([table["x_mm"], table["y_mm"], table["z_mm"]])
        truth = frame[1]
        all_particles.add(xyz, truth.xyz_mm)
        seen.add(xyz, truth.xyz_mm, counted=locatable(truth.n_views))
    return all_particles, seen, float(np.median(cpu))


HEADER = (f"{'method':<18} {'n':>5} {'size':>5} {'truth':>6} {'found':>6} {'located':>8} {'loc.seen':>8} "
          f"{'ghosts':>7} {'X95 mm':>7} {'Y95 mm':>7} {'Z95 mm':>7} {'cpu s':>6}")


def line(method, n, size, all_particles, seen, cpu):
    """One row of the accuracy table."""
    r = all_particles.row()
    return (f"{method:<18} {n:>5d} {size:>5} {r['truth']:>6d} {r['detected']:>6d} {r['located']:>8.3f} "
            f"{seen.located_fraction:>8.3f} {r['ghosts']:>7.3f} {r['x95_mm']:>7.3f} {r['y95_mm']:>7.3f} "
            f"{r['z95_mm']:>7.3f} {cpu:>6.2f}")


def main(argv=None):
    """Run the benchmark and print its tables."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--densities", type=int, nargs="+", default=[250, 1000])
    parser.add_argument("--frames", type=int, default=2, help="frames per density and size")
    parser.add_argument("--seed", type=int, default=2024)
    parser.add_argument("--speed-only", action="store_true",
                        help="only the RawDepthEstimator speed table (1x particles), no accuracy table")
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    camera, preset = camera_and_preset()
    white = camera.render_white(np.random.default_rng(args.seed), level=0.7)
    calibration = preset.calibration
    etc = EtcLocator(calibration, white)
    etc_correlation = CorrelationEtcLocator(calibration, white)
    rxlive = {False: RefocusLocator(calibration, RefocusConfig()),
              True: RefocusLocator(calibration, RefocusConfig(**LARGE))}
    raw = {False: RawRefocusLocator(calibration, white),
           True: RawRefocusLocator(calibration, white, LARGE_RAW, RAW_REFOCUS_CONFIG.with_updates(
               **LARGE, min_depth_samples=270, peak_threshold=0.02))}

    def methods(large: bool):
        """Name -> locate(frame) of every method; a frame is (raw image, truth, RxLive-style outputs)."""
        return {
            "etc": lambda f: etc.locate(f[0]),
            "etc-correlation": lambda f: etc_correlation.locate(f[0]),
            "refocus (RxLive)": lambda f: rxlive[large].locate(f[2].total_focus, f[2].depth_maps),
            "refocus-raw": lambda f: raw[large].locate(f[0]),
        }

    print(f"bench_refocus: macro_f2.4, {args.frames} frame(s) per density and size, tolerance "
          f"{TOLERANCE_XY_MM} mm / {TOLERANCE_Z_MM} mm, "
          f"particle diameters {preset.particle_diameters_mm[0]:.3f} mm (1x)"
          f" and {2 * preset.particle_diameters_mm[0]:.3f} mm (2x)")
    if not args.speed_only:
        print(HEADER)
    frames_by_case = {}
    for factor, size in ((1.0, "1x"), (2.0, "2x")):
        for n in args.densities:
            if args.speed_only and factor > 1:
                continue
            frames = render(camera, preset, n, args.frames, args.seed + n + int(100 * factor), factor)
            frames_by_case[(n, size)] = frames
            if args.speed_only:
                continue
            for name, locate in methods(factor > 1).items():
                all_particles, seen, cpu = score(locate, frames)
                print(line(name, n, size, all_particles, seen, cpu))
    print("\nRawDepthEstimator.estimate per 2048 x 2048 frame (1x particles), CPU ms, median over frames "
          "(after one warm-up frame):")
    estimator = RawDepthEstimator(calibration, white, reuse_outputs=True)
    for n in args.densities:
        frames = frames_by_case[(n, "1x")]
        estimator.estimate(frames[0][0])
        totals, stages = [], []
        for _ in range(3):
            for image, _, _ in frames:
                start = time.process_time()
                estimator.estimate(image)
                totals.append(1e3 * (time.process_time() - start))
                stages.append(estimator.last_timing_ms)
        median = {k: float(np.median([s[k] for s in stages])) for k in stages[0]}
        parts = ", ".join(f"{k} {v:.0f}" for k, v in median.items())
        print(f"  {n:>5d} particles: {np.median(totals):6.0f} ms  ({parts}; wall-clock ms per stage)  "
              f"{estimator.last_counts}")


if __name__ == "__main__":
    main()
