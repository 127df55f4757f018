"""``calibrate_metric``: metric calibration (thesis 3.4) from raw images of a dot target.

    calibrate_metric --calibration camera.yaml --white white.png --spacing-mm 5.927 \\
        --focal-length-mm 85 target_*.png -o camera.yaml

Each target image is located with the ETC core (per lens type, image space, each dot's
virtual depth from its views away from the micro-image rim: `dot_target_etc_config`), its dots are
indexed on the grid and the model is fitted (`plen_locate.metric_calibration`).  The metric
section and a ``metric_report`` key (parameters with standard errors, 95 % residual
intervals per image and overall, warnings, skipped images) are written into the output
calibration file; the microlens section and other keys are kept.  Residual histograms and
detected-vs-model views (thesis Figures 30-31) are written as PNGs next to it.

A target image that cannot be read, is blank or shows too few dots on the grid is skipped
with a message naming the file; the fit runs on the rest (exit status 2 when fewer than
``--min-targets`` remain).
"""
from __future__ import annotations

import argparse
import datetime
import sys
from pathlib import Path

from plen_locate.metric_calibration.calibrate import calibrate_metric
from plen_locate.metric_calibration.fit import INTRINSIC_NAMES, LOSSES, METHODS, RESIDUALS, FitOptions
from plen_locate.metric_calibration.plots import plot_detected_vs_model, plot_residual_histograms
from plen_locate.metric_calibration.targets import (
    DOT_RIM_MARGIN_PX,
    IndexedTarget,
    TargetError,
    TargetPoints,
    dot_target_etc_config,
    index_target,
)

from .calibration import (
    Calibration,
    CalibrationError,
    implausible_f_number,
    load_calibration,
    save_calibration,
    update_calibration,
)


def expand_targets(names: list[str]) -> list[Path]:
    """Target files in the order given; a directory stands for its PNG/TIFF files in natural order."""
    from plen_locate.sources import list_image_files

    paths: list[Path] = []
    for name in names:
        path = Path(name)
        paths += list_image_files(path) if path.is_dir() else [path]
    return paths


def build_parser() -> argparse.ArgumentParser:
    """The command line options of ``calibrate_metric``."""
    parser = argparse.ArgumentParser(
        prog="calibrate_metric",
        description="Metric calibration (thesis 3.4, eq. 19-23) from raw plenoptic images of a planar dot "
                    "target: fits T_L, B_0..B_2, x0, y0, k1, k2, d1, d2, dD and one pose per image.")
    parser.add_argument("targets", nargs="+", metavar="TARGET",
                        help="raw target images (PNG/TIFF, one channel, 8/16 bit) or directories of them; "
                             "12 poses covering the volume are recommended (8: B_i scatter by up to 0.6 %%)")
    parser.add_argument("--calibration", required=True, help="calibration file with the microlens section")
    parser.add_argument("--white", required=True, action="append", metavar="WHITE",
                        help="white (flat-field) image of the same set-up; repeat the option for several, which "
                             "are averaged (recommended: one 8-bit white's noise biases the dots' virtual depths "
                             "by ~0.1 %%)")
    parser.add_argument("--rim-margin-px", type=float,
                        help="views of a dot closer than this to the micro-image rim are not used for its "
                             "virtual depth (default "
                             f"{DOT_RIM_MARGIN_PX} px; see metric_calibration.targets.dot_target_etc_config)")
    parser.add_argument("--spacing-mm", type=float, required=True, help="dot spacing of the target (mm)")
    parser.add_argument("--focal-length-mm", type=float, required=True, help="main lens focal length f_L (mm)")
    parser.add_argument("-o", "--output", required=True,
                        help="calibration file to write (may be --calibration itself: only metric and "
                             "metric_report are replaced)")
    parser.add_argument("--out-of-plane-downweight", type=float, default=3.0,
                        help="divide the z residual by this (thesis 2-4; default 3)")
    parser.add_argument("--loss", choices=LOSSES, default=FitOptions.loss,
                        help="least-squares loss: a robust one (default cauchy; soft_l1, huber, arctan) limits the "
                             "pull of mislocated dots; linear is the thesis's plain least squares")
    parser.add_argument("--robust-scale", type=float, default=FitOptions.robust_scale,
                        help="scale of a robust loss in robust sigmas of the in-plane and the depth residuals "
                             "(default 1)")
    parser.add_argument("--f-scale-mm", type=float,
                        help="scale of a robust loss in mm for all residuals (instead of --robust-scale)")
    parser.add_argument("--method", choices=METHODS, default="lm",
                        help="least-squares method of the linear stages (default lm: Levenberg-Marquardt)")
    parser.add_argument("--fix", default="", help=f"comma-separated parameters to hold at their start values "
                                                  f"({', '.join(INTRINSIC_NAMES)})")
    parser.add_argument("--residual", choices=RESIDUALS, default="image",
                        help="image: image-space errors each scaled to object mm (default); object: their full "
                             "image-to-object mapping, as the thesis's object-space distances")
    parser.add_argument("--no-noise-weighting", action="store_true",
                        help="weight every dot alike (the thesis) instead of by the scatter of its lens type "
                             "and virtual depth")
    parser.add_argument("--start", choices=("targets", "calibration"), default="targets",
                        help="start values: estimated from the targets (default) or the input file's metric section")
    parser.add_argument("--min-dots", type=int, default=12, help="fewest dots on the grid for an image to be used")
    parser.add_argument("--min-targets", type=int, default=3, help="fewest usable images")
    parser.add_argument("--plots", metavar="DIR",
                        help="directory for the residual plots (default: next to the output file)")
    parser.add_argument("--no-plots", action="store_true", help="write no plots")
    return parser


def _fail(message: str) -> int:
    print(f"calibrate_metric: {message}", file=sys.stderr)
    return 2


def locate_targets(locator, paths: list[Path], min_dots: int,
                   backgrounds: dict | None = None) -> tuple[list[IndexedTarget], list[dict]]:
    """Locate and index every target image; the unusable ones are reported, not raised.

    ``backgrounds`` receives each located image's own background (light the white lacks, removed
    before centroiding: `plen_locate.etc.background.GapBackground`) as a fraction of the white level.
    """
    from plen_locate.sources import read_image_file

    used, skipped = [], []
    for path in paths:
        try:
            frame = read_image_file(path)
            try:
                table = locator.locate(frame)
            except ValueError as error:
                raise ValueError(f"{path}: {error}") from None
            background = locator.last_background_fraction
            if backgrounds is not None:
                backgrounds[str(path)] = round(background, 5)
            used.append(index_target(TargetPoints.from_particle_table(table, str(path)), min_dots=min_dots))
            target = used[-1]
            print(f"{path}: {target.n_dots} dots on the grid, {len(target)} detections used, "
                  f"{target.n_ignored} ignored, background {100 * background:.2f} % of the white level removed",
                  file=sys.stderr)
        except (ValueError, TargetError, OSError) as error:
            reason = str(error)
            print(f"calibrate_metric: skipping {reason}", file=sys.stderr)
            skipped.append({"source": str(path), "reason": reason})
    return used, skipped


def main(argv: list[str] | None = None) -> int:
    """Run ``calibrate_metric`` with the command line ``argv`` (default: sys.argv); returns the exit status."""
    args = build_parser().parse_args(argv)
    from .etc.method import load_white
    from .metric_calibration.dot_locator import DotTargetLocator

    try:
        calibration = load_calibration(args.calibration)
    except CalibrationError as error:
        return _fail(str(error))
    if calibration.microlens is None:
        return _fail(f"{args.calibration}: no microlens section (run calibrate_mla first)")
    fixed = tuple(name.strip() for name in args.fix.split(",") if name.strip())
    try:
        options = FitOptions(out_of_plane_downweight=args.out_of_plane_downweight, loss=args.loss,
                             f_scale_mm=args.f_scale_mm, robust_scale=args.robust_scale, method=args.method,
                             fixed=fixed, noise_weighting=not args.no_noise_weighting, residual=args.residual,
                             min_targets=args.min_targets)
    except ValueError as error:
        return _fail(str(error))
    if not (args.spacing_mm > 0 and args.focal_length_mm > 0):
        return _fail("--spacing-mm and --focal-length-mm must be positive")
    start = None
    if args.start == "calibration":
        if calibration.metric is None:
            return _fail(f"{args.calibration}: --start calibration needs a metric section")
        start = calibration.metric
    try:
        white = load_white(args.white)
    except (ValueError, OSError) as error:
        return _fail(str(error))
    try:
        config = dot_target_etc_config(calibration.microlens.radius_px, args.rim_margin_px)
    except ValueError as error:
        return _fail(f"--rim-margin-px: {error}")
    try:
        # per-type estimates, unmerged: each lens type measures its own virtual depth
        locator = DotTargetLocator(calibration, white, config)
    except ValueError as error:
        return _fail(f"{', '.join(args.white)}: {error}")

    try:
        paths = expand_targets(args.targets)
    except FileNotFoundError as error:
        return _fail(str(error))
    backgrounds: dict[str, float] = {}
    targets, skipped = locate_targets(locator, paths, args.min_dots, backgrounds)
    if skipped:
        print(f"calibrate_metric: skipped {len(skipped)} of {len(paths)} target image(s)", file=sys.stderr)
    if backgrounds:
        levels = sorted(backgrounds.values())
        print(f"calibrate_metric: background removed (light the white lacks), % of the white level: median "
              f"{100 * levels[len(levels) // 2]:.2f}, range {100 * levels[0]:.2f}..{100 * levels[-1]:.2f} over "
              f"{len(levels)} image(s)", file=sys.stderr)
    if len(targets) < options.min_targets:
        return _fail(f"only {len(targets)} usable target image(s) of {len(paths)}, need at least "
                     f"{options.min_targets}")
    try:
        result = calibrate_metric(targets, args.spacing_mm, args.focal_length_mm, calibration.sensor,
                                  start=start, options=options)
    except ValueError as error:
        return _fail(str(error))
    implausible = implausible_f_number(calibration.microlens, result.model, calibration.sensor.pixel_size_mm)
    if implausible:
        return _fail(f"not written, the fit is implausible: {implausible} "
                     f"(focus_distance_mm {result.model.focus_distance_mm:.6g})")

    output = Path(args.output)
    plots = []
    if not args.no_plots:
        plot_dir = Path(args.plots) if args.plots else output.parent
        plot_dir.mkdir(parents=True, exist_ok=True)
        histogram = plot_dir / f"{output.stem}_metric_residuals.png"
        views = plot_dir / f"{output.stem}_metric_points.png"
        plot_residual_histograms(result, histogram)
        plot_detected_vs_model(result, views)
        plots = [str(histogram), str(views)]
    report = result.report()
    report.update(skipped=skipped, plots=plots, background_fraction_of_white=backgrounds,
                  created_utc=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                  white=args.white[0] if len(args.white) == 1 else list(args.white),
                  rim_margin_px=float(locator.usable_radius_px - locator.config.completion_radius_px))
    try:
        if output.exists() and output.resolve() == Path(args.calibration).resolve():
            update_calibration(output, metric=result.model, extra={"metric_report": report})
        else:
            extra = {**calibration.extra, "metric_report": report}
            save_calibration(Calibration(calibration.sensor, calibration.microlens, result.model, extra), output)
    except (CalibrationError, OSError, ValueError) as error:
        return _fail(f"cannot write {output}: {error}")

    print(result.format_report())
    if not result.success:
        print(f"calibrate_metric: warning: the fit did not converge ({result.message})", file=sys.stderr)
    for warning in result.warnings:
        print(f"calibrate_metric: warning: {warning}", file=sys.stderr)
    print(f"calibrate_metric: wrote {output}" + (f" and {', '.join(plots)}" if plots else ""), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
