"""calibrate_mla: fit the micro-lens lattice to white images and write the microlens section.

    calibrate_mla WHITE [WHITE ...] -o camera.yaml [--overlay overlay.png]
    calibrate_mla --from-raytrix FILE.xml -o camera.yaml [--sensor-size W H]

The white images (PNG/TIFF, 8 or 16 bit, one channel) are averaged; the fit is
`plen_locate.mla_calibration.calibrate_mla`. An existing calibration file keeps its other
sections (sensor, metric, extra keys); a new one gets the sensor of the images' size and
``--pixel-size-mm``. Prints the residual percentiles (thesis 5.2: 95 % under 0.133 px) and the
lattice vectors. Exit status 0 on success, 2 for unusable input (one message naming it).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

from plen_locate.calibration import CalibrationError, SensorSpec, load_calibration, update_calibration
from plen_locate.mla_calibration import (
    TYPE_PHASES,
    MlaCalibrationError,
    average_white,
    calibrate_mla,
    overlay_image,
    thesis_same_type_vectors,
)


def build_parser() -> argparse.ArgumentParser:
    """The command line options of ``calibrate_mla``."""
    parser = argparse.ArgumentParser(prog="calibrate_mla", description=__doc__.split("\n\n")[0])
    parser.add_argument("white", nargs="*", type=Path, help="white (flat-field) images, averaged")
    parser.add_argument("--from-raytrix", type=Path, metavar="FILE.xml",
                        help="import an RxLive RayCalibData file instead of fitting whites (docs/raytrix.md)")
    parser.add_argument("--sensor-size", type=int, nargs=2, metavar=("W", "H"),
                        help="sensor size in px for --from-raytrix (default: the existing file's sensor)")
    parser.add_argument("-o", "--output", type=Path, required=True, help="calibration YAML to write or update")
    parser.add_argument("--overlay", type=Path,
                        help="write a PNG of the white image with lens centres coloured by type")
    parser.add_argument("--radius", type=float, help="usable micro-image radius in px (default: measured)")
    parser.add_argument("--pitch", type=float,
                        help="nearest-neighbour lens distance in px, if known (default: measured)")
    parser.add_argument("--type-phase", choices=TYPE_PHASES, default="auto",
                        help="auto: type 0 = strongest vignetting fall-off (shortest focal length); "
                             "centre: type 0 at the lens nearest the sensor centre, type 1 at origin + a1")
    parser.add_argument("--pixel-size-mm", type=float, default=0.0055,
                        help="pixel pitch for a new calibration file (default 0.0055, the R5)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run calibrate_mla on ``argv``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.from_raytrix is not None:
        return _from_raytrix(args)
    if not args.white:
        parser.error("give white images or --from-raytrix FILE.xml")
    from plen_locate.sources import read_image_file

    problem = _overlay_problem(args.overlay) if args.overlay else None
    if problem:  # before the fit: nothing is written when the overlay cannot be
        print(f"calibrate_mla: --overlay {args.overlay}: {problem}", file=sys.stderr)
        return 2

    try:
        images = [read_image_file(path) for path in args.white]
        _check_each_white(args.white, images)
    except (ValueError, OSError) as error:
        print(f"calibrate_mla: {error}", file=sys.stderr)
        return 2
    try:
        if args.output.exists():
            load_calibration(args.output)  # a broken file is reported before any work
        try:
            fit = calibrate_mla(images, radius_px=args.radius, type_phase=args.type_phase, pitch_px=args.pitch)
        except MlaCalibrationError as error:  # about the whites together: name them
            raise MlaCalibrationError(f"{', '.join(map(str, args.white))}: {error}") from None
        height, width = images[0].shape
        sensor = None if args.output.exists() else SensorSpec(width, height, args.pixel_size_mm)
        if sensor is None:
            existing = load_calibration(args.output).sensor
            if (existing.width_px, existing.height_px) != (width, height):
                raise CalibrationError(f"{args.output}: sensor is {existing.width_px}x{existing.height_px} px, "
                                       f"the white images {width}x{height} px")
        report = fit.report()
        report["white_images"] = [str(p) for p in args.white]
        update_calibration(args.output, sensor=sensor, microlens=fit.microlens, extra={"microlens_fit": report})
    except (MlaCalibrationError, CalibrationError, ValueError) as error:
        print(f"calibrate_mla: {error}", file=sys.stderr)
        return 2
    m = fit.microlens
    p = fit.residual_percentiles()
    print(f"calibrate_mla: {report['lenses_fitted']} lenses fitted ({report['lenses_rejected']} rejected), "
          f"residual p50 {p[50.0]:.4f} px, p95 {p[95.0]:.4f} px, p99 {p[99.0]:.4f} px")
    print(f"  origin (type 0) {np.round(m.origin_px, 4).tolist()} px, a1 {np.round(m.a1_px, 4).tolist()} px, "
          f"a2 {np.round(m.a2_px, 4).tolist()} px, usable radius {m.radius_px:.3f} px")
    s1, s2 = thesis_same_type_vectors(m)
    print(f"  same-type neighbour vectors {np.round(s1, 3).tolist()} and {np.round(s2, 3).tolist()} px "
          "(thesis R5 f/2.4: (40.28, -0.003) and (20.14, 34.88))")
    print(f"  rim/centre brightness by type {report['type_falloff_rim_to_centre']} ({fit.type_phase})")
    print(f"  wrote {args.output}")
    if args.overlay:
        import cv2

        args.overlay.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(args.overlay), overlay_image(average_white(images), m)):
            print(f"calibrate_mla: cannot write {args.overlay}", file=sys.stderr)
            return 2
        print(f"  wrote {args.overlay}")
    return 0


def _check_each_white(paths: list[Path], images: list[np.ndarray]) -> None:
    """Raise ValueError naming the file of the first white that is of another size than the first
    white, blank, saturated, no white (`plen_locate.etc.consistency.check_white`) or without a
    micro-lens lattice (`plen_locate.mla_calibration.check_lattice_visible`)."""
    from plen_locate.etc.consistency import check_white
    from plen_locate.mla_calibration import check_lattice_visible

    height, width = images[0].shape
    for path, image in zip(paths, images):
        if image.shape != (height, width):
            raise ValueError(f"{path}: is {image.shape[1]}x{image.shape[0]} px, {paths[0]} {width}x{height} px "
                             "(the whites of one set-up have one size)")
        try:
            check_white(image)
            check_lattice_visible(image)
        except ValueError as error:
            raise ValueError(f"{path}: {error}") from None


def _overlay_problem(path: Path) -> str | None:
    """Why the overlay image cannot be written at ``path`` (None: it can)."""
    import cv2

    if path.is_dir():
        return "is a directory"
    if not cv2.haveImageWriter(str(path)):
        return "not an image file name OpenCV can write (use .png)"
    parent = path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK):
        return f"cannot write into {parent}"
    return None


def _from_raytrix(args: argparse.Namespace) -> int:
    from plen_locate.raytrix_calibration import RaytrixCalibrationError, import_raytrix_calibration

    try:
        raytrix, written = import_raytrix_calibration(args.from_raytrix, args.output, args.sensor_size,
                                                      args.pixel_size_mm)
    except (RaytrixCalibrationError, CalibrationError) as error:
        print(f"calibrate_mla: {error}", file=sys.stderr)
        return 2
    m = written.microlens
    print(f"calibrate_mla: imported {args.from_raytrix}: pitch {raytrix.diameter_px:.4f} px, rotation "
          f"{raytrix.rotation_rad:.6g} rad; origin (type 0) {np.round(m.origin_px, 4).tolist()} px, "
          f"a1 {np.round(m.a1_px, 4).tolist()} px, a2 {np.round(m.a2_px, 4).tolist()} px, "
          f"usable radius {m.radius_px:.3f} px")
    print(f"  wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
