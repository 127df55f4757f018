"""Optics design calculator for a focused plenoptic camera (thesis section 2.1, eq. 1-12, Appendix A).

Given a main lens focal length f, the sensor size S, the micro-lens-to-sensor
distance B (the largest B_i), the largest usable virtual depth v and the field of
view wanted at the far end of the volume, it positions the main lens (T_L, B_L)
and predicts the imaged volume: depth of field D, the near-end field of view
F_MIN and the aperture diameter D_A that makes the micro-images just touch.

Geometry (all distances along the optical axis, mm):

* main lens -> TCP (v = 2): B_L;  -> sensor (v = 1): B_L - B;  -> MLA (v = 0): B_L - 2B
* far object plane (conjugate of the TCP): G = T_L - B_L, where T_L = B_L + G
* near object plane (conjugate of v = v_max): B_v = B_L + (v - 2) B, G_v = T_v - B_v

Two variants, as in the thesis:

``model="thesis"``
    Eq. 4-12 as printed: the sensor is taken to lie at the TCP (v = 2) when the
    far field of view is matched (Table 1), which under-predicts it slightly.
``model="exact"``
    The system the thesis solves symbolically in Appendix A (and plots in
    Figures 7-9): the sensor at its true place, B_L - B from the lens.

Eq. 8 is printed as D_F = T_L - T_v - (v - 2) B; the object-distance difference it
describes (and Appendix A's ``(Tl-Bl)-(Tv-Bv) == D``, and eq. 10) is
T_L - T_v + (v - 2) B = G - G_v.  The sign typo is corrected here.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass

import numpy as np

from .calibration import SensorSpec
from .camera import MetricModel

__all__ = [
    "DesignResult",
    "R5_SENSOR_SIZE_MM",
    "design_camera",
    "design_for_image_distance",
    "focal_length_for_depth_of_field",
    "image_distance_for_field_of_view",
    "main",
    "plot_design_curves",
]

R5_SENSOR_SIZE_MM = 2048 * 0.0055
MODELS = ("thesis", "exact")


@dataclass(frozen=True)
class DesignResult:
    """A positioned main lens and the volume it images (all lengths mm).

    Attributes
    ----------
    model : {"thesis", "exact"}
    focal_length_mm, sensor_size_mm, mla_sensor_distance_mm, max_virtual_depth
        The inputs (B is the largest B_i, v the largest usable virtual depth).
    main_lens_image_distance_mm : float
        B_L, main lens to the total covering plane (v = 2).
    focus_distance_mm : float
        T_L = B_L + G, TCP to its object-side conjugate (the lens focus distance).
    far_object_distance_mm : float
        G = T_L - B_L: far end of the volume (v = 2).
    near_image_distance_mm : float
        B_v = B_L + (v - 2) B.
    near_focus_distance_mm : float
        T_v, eq. 7.
    near_object_distance_mm : float
        G_v = T_v - B_v: near end of the volume (v = v_max).
    depth_of_field_mm : float
        D = G - G_v (eq. 8 with its sign corrected).
    field_of_view_max_mm : float
        F_MAX, width imaged at the far end.
    field_of_view_min_mm : float
        F_MIN, width imaged at the near end (eq. 9).
    mla_f_number : float or None
        Working f-number N of the micro-lens array.
    aperture_diameter_mm : float or None
        D_A = (B_L - 2B) / N (eq. 12); None without N.
    """

    model: str
    focal_length_mm: float
    sensor_size_mm: float
    mla_sensor_distance_mm: float
    max_virtual_depth: float
    main_lens_image_distance_mm: float
    focus_distance_mm: float
    far_object_distance_mm: float
    near_image_distance_mm: float
    near_focus_distance_mm: float
    near_object_distance_mm: float
    depth_of_field_mm: float
    field_of_view_max_mm: float
    field_of_view_min_mm: float
    mla_f_number: float | None = None
    aperture_diameter_mm: float | None = None

    @property
    def magnifying(self) -> bool:
        """True when the main lens magnifies (B_L > T_L / 2): the other root of eq. 19."""
        return self.main_lens_image_distance_mm > 0.5 * self.focus_distance_mm

    @property
    def main_lens_f_number(self) -> float | None:
        """f / D_A: the f-number to set on the main lens, when N is known."""
        if self.aperture_diameter_mm is None:
            return None
        return self.focal_length_mm / self.aperture_diameter_mm

    def metric_model(self, sensor: SensorSpec, mla_sensor_distance_mm=None) -> MetricModel:
        """Start values for the metric calibration: this design, no distortion.

        ``mla_sensor_distance_mm`` gives [B0, B1, B2] (default: the design's B for all three).
        """
        distances = (
            [self.mla_sensor_distance_mm] * 3 if mla_sensor_distance_mm is None else list(mla_sensor_distance_mm)
        )
        return MetricModel(
            focal_length_mm=self.focal_length_mm, focus_distance_mm=self.focus_distance_mm,
            mla_sensor_distance_mm=np.array(distances, dtype=float), x0_mm=0.0, y0_mm=0.0,
            k1=0.0, k2=0.0, d1=0.0, d2=0.0, dD=0.0, pixel_size_mm=sensor.pixel_size_mm,
            sensor_width_px=sensor.width_px, sensor_height_px=sensor.height_px,
            magnifying_conjugate=self.magnifying,
        )


def _check_model(model: str) -> None:
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")


def _check_positive(**values) -> None:
    for name, value in values.items():
        if not (np.all(np.isfinite(value)) and np.all(np.asarray(value) > 0)):
            raise ValueError(f"{name} must be positive and finite, got {value!r}")


def _volume(f, b_l, b, v, s, model):
    """Eq. 6-9 (and the far field of view) for arrays of B_L; returns a dict of arrays."""
    b_l = np.asarray(b_l, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        far = b_l * f / (b_l - f)  # eq. 1
        b_v = b_l + (v - 2.0) * b  # eq. 6
        t_v = b_v**2 / (b_v - f)  # eq. 7
        near = t_v - b_v
        sensor_distance = b_l if model == "thesis" else b_l - b
        return {
            "main_lens_image_distance_mm": b_l,
            "focus_distance_mm": b_l + far,
            "far_object_distance_mm": far,
            "near_image_distance_mm": b_v,
            "near_focus_distance_mm": t_v,
            "near_object_distance_mm": near,
            "depth_of_field_mm": far - near,  # eq. 8, sign corrected
            "field_of_view_max_mm": s * far / sensor_distance,  # eq. 2 with Table 1
            "field_of_view_min_mm": s * near / (b_l - b),  # eq. 9
        }


def design_for_image_distance(
    focal_length_mm: float,
    main_lens_image_distance_mm: float,
    mla_sensor_distance_mm: float,
    max_virtual_depth: float,
    sensor_size_mm: float = R5_SENSOR_SIZE_MM,
    mla_f_number: float | None = None,
    model: str = "thesis",
) -> DesignResult:
    """The imaged volume for a main lens placed B_L from the TCP (eq. 6-9, 12).

    Parameters
    ----------
    focal_length_mm : float
    main_lens_image_distance_mm : float
        B_L; must exceed f (the main image must be real and behind the lens).
    mla_sensor_distance_mm : float
        B, the largest of the B_i (thesis: to avoid missing volume near v = 2).
    max_virtual_depth : float
        Largest usable virtual depth (> 2).
    sensor_size_mm : float
        S, sensor width (R5: 2048 x 0.0055 mm).
    mla_f_number : float, optional
        N of the micro-lens array, for the aperture diameter (eq. 12).
    model : {"thesis", "exact"}
    """
    _check_model(model)
    _check_positive(focal_length_mm=focal_length_mm, main_lens_image_distance_mm=main_lens_image_distance_mm,
                    mla_sensor_distance_mm=mla_sensor_distance_mm, sensor_size_mm=sensor_size_mm)
    if not max_virtual_depth > 2.0:
        raise ValueError(f"max_virtual_depth must exceed 2 (the TCP), got {max_virtual_depth}")
    if not main_lens_image_distance_mm > focal_length_mm:
        raise ValueError(
            f"B_L = {main_lens_image_distance_mm} mm must exceed the focal length {focal_length_mm} mm"
        )
    if not main_lens_image_distance_mm > 2.0 * mla_sensor_distance_mm:
        raise ValueError(f"B_L = {main_lens_image_distance_mm} mm must exceed 2 B = {2 * mla_sensor_distance_mm} mm")
    values = {k: float(x) for k, x in _volume(focal_length_mm, main_lens_image_distance_mm, mla_sensor_distance_mm,
                                               max_virtual_depth, sensor_size_mm, model).items()}
    aperture = None
    if mla_f_number is not None:
        _check_positive(mla_f_number=mla_f_number)
        aperture = (main_lens_image_distance_mm - 2.0 * mla_sensor_distance_mm) / mla_f_number  # eq. 12
    return DesignResult(
        model=model, focal_length_mm=float(focal_length_mm), sensor_size_mm=float(sensor_size_mm),
        mla_sensor_distance_mm=float(mla_sensor_distance_mm), max_virtual_depth=float(max_virtual_depth),
        mla_f_number=None if mla_f_number is None else float(mla_f_number), aperture_diameter_mm=aperture, **values,
    )


def image_distance_for_field_of_view(
    focal_length_mm: float,
    field_of_view_mm: float,
    mla_sensor_distance_mm: float,
    sensor_size_mm: float = R5_SENSOR_SIZE_MM,
    model: str = "thesis",
) -> float:
    """B_L that images a width F_MAX at the far end (v = 2) of the volume.

    ``"thesis"``: eq. 5, B_L = f (F + S) / F.  ``"exact"``: the root above f of
    F (B_L - B)(B_L - f) = S f B_L (Appendix A's e1 and e6), which reduces to eq. 5 for B = 0.
    """
    _check_model(model)
    _check_positive(focal_length_mm=focal_length_mm, field_of_view_mm=field_of_view_mm,
                    sensor_size_mm=sensor_size_mm)
    f, fov, s, b = focal_length_mm, field_of_view_mm, sensor_size_mm, mla_sensor_distance_mm
    if model == "thesis":
        return f * (fov + s) / fov
    linear = fov * (b + f) + s * f
    return (linear + math.sqrt(linear**2 - 4.0 * fov * fov * b * f)) / (2.0 * fov)


def design_camera(
    focal_length_mm: float,
    field_of_view_mm: float,
    mla_sensor_distance_mm: float,
    max_virtual_depth: float,
    sensor_size_mm: float = R5_SENSOR_SIZE_MM,
    mla_f_number: float | None = None,
    model: str = "thesis",
) -> DesignResult:
    """Position a main lens for a wanted far-end field of view and predict the volume.

    Thesis eq. 4-9 and 12 (``model="thesis"``) or the exact Appendix A system
    (``model="exact"``).  See :class:`DesignResult` for the outputs; T_L of eq. 4,
    f (F + S)^2 / (F S), equals the returned ``focus_distance_mm`` in the thesis model.
    """
    b_l = image_distance_for_field_of_view(focal_length_mm, field_of_view_mm, mla_sensor_distance_mm,
                                           sensor_size_mm, model)
    return design_for_image_distance(focal_length_mm, b_l, mla_sensor_distance_mm, max_virtual_depth,
                                     sensor_size_mm, mla_f_number, model)


def focal_length_for_depth_of_field(
    field_of_view_mm: float,
    depth_of_field_mm: float,
    mla_sensor_distance_mm: float,
    max_virtual_depth: float,
    sensor_size_mm: float = R5_SENSOR_SIZE_MM,
    model: str = "thesis",
) -> float:
    """Focal length that gives a wanted depth of field with a wanted far field of view (eq. 10-11).

    ``"thesis"``: eq. 4-6, 10 and 11 solved in closed form.  Substituting
    B_L = a f, T_L = b f (a = (F + S) / F, b = a (F + S) / S) and c = (v - 2) B into
    eq. 11 cancels the f^2 terms and leaves f = c D / (c F / S - D S / F).
    ``"exact"``: the Appendix A system, solved numerically.

    The answer is ill-conditioned: to first order D ~ c (F / S)^2 does not depend on f
    at all, so only the curvature of the thin-lens mapping selects f (the thesis calls the
    result "a general idea" of the lens to choose).

    Raises
    ------
    ValueError
        When no focal length gives that depth of field.
    """
    _check_model(model)
    _check_positive(field_of_view_mm=field_of_view_mm, depth_of_field_mm=depth_of_field_mm,
                    mla_sensor_distance_mm=mla_sensor_distance_mm, sensor_size_mm=sensor_size_mm)
    fov, depth, s = field_of_view_mm, depth_of_field_mm, sensor_size_mm
    c = (max_virtual_depth - 2.0) * mla_sensor_distance_mm
    if model == "thesis":
        denominator = c * fov / s - depth * s / fov
        if not denominator > 0.0:
            raise ValueError(
                f"no focal length gives D = {depth} mm with F_MAX = {fov} mm: D must stay below "
                f"(v - 2) B (F/S)^2 = {c * (fov / s) ** 2:.4g} mm"
            )
        return c * depth / denominator
    from scipy.optimize import brentq

    def excess(f: float) -> float:
        design = design_camera(f, fov, mla_sensor_distance_mm, max_virtual_depth, s, model=model)
        return design.depth_of_field_mm - depth

    grid = np.geomspace(1.0, 5000.0, 200)
    values = np.array([excess(f) for f in grid])
    crossings = np.flatnonzero(np.sign(values[:-1]) != np.sign(values[1:]))
    if crossings.size == 0:
        raise ValueError(f"no focal length in 1..5000 mm gives D = {depth} mm with F_MAX = {fov} mm")
    k = crossings[0]
    return float(brentq(excess, grid[k], grid[k + 1], xtol=1e-12, rtol=1e-14))


# ---------------------------------------------------------------------------------------------
def _crossing(x: np.ndarray, a: np.ndarray, b: np.ndarray) -> float | None:
    diff = a - b
    ok = np.isfinite(diff)
    idx = np.flatnonzero(ok[:-1] & ok[1:] & (np.sign(diff[:-1]) != np.sign(diff[1:])))
    if idx.size == 0:
        return None
    k = idx[0]
    return float(x[k] - diff[k] * (x[k + 1] - x[k]) / (diff[k + 1] - diff[k]))


def plot_design_curves(
    path,
    mla_sensor_distance_mm: float,
    max_virtual_depth: float,
    focal_lengths_mm=(35.0, 50.0, 85.0),
    sensor_size_mm: float = R5_SENSOR_SIZE_MM,
    image_distance_max_mm: float = 180.0,
    design: DesignResult | None = None,
    model: str = "exact",
) -> None:
    """Field of view and depth of field against B_L, as thesis Figures 7-9 (PNG).

    Panel (a): F_MAX, F_MIN and D for every focal length over B_L in (f, max]
    (Figures 7/8); then one zoomed panel per focal length around the B_L where D
    meets F_MIN and F_MAX (Figure 9).  ``design`` marks a chosen design point.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    styles = ["-", "--", "-.", ":"]
    n = len(focal_lengths_mm)
    fig, axes = plt.subplots(1, n + 1, figsize=(5.0 * (n + 1), 4.5), squeeze=False)
    axes = axes[0]
    for index, f in enumerate(focal_lengths_mm):
        style = styles[index % len(styles)]
        b_l = np.linspace(1.05 * f + 2.0 * mla_sensor_distance_mm, max(image_distance_max_mm, 1.5 * f), 2000)
        curves = _volume(f, b_l, mla_sensor_distance_mm, max_virtual_depth, sensor_size_mm, model)
        fmax, fmin, depth = (curves[k] for k in ("field_of_view_max_mm", "field_of_view_min_mm", "depth_of_field_mm"))
        for ax, label in ((axes[0], f" f={f:g} mm"), (axes[index + 1], "")):
            ax.plot(b_l, fmax, "r" + style, label=r"$F_{MAX}$" + label)
            ax.plot(b_l, fmin, "b" + style, label=r"$F_{MIN}$" + label)
            ax.plot(b_l, depth, "k" + style, label=r"$D$" + label)
        marks = [x for x in (_crossing(b_l, depth, fmax), _crossing(b_l, depth, fmin)) if x is not None]
        zoom = axes[index + 1]
        if marks:
            lo, hi = min(marks) - 10.0, max(marks) + 10.0
            zoom.set_xlim(lo, hi)
            inside = (b_l >= lo) & (b_l <= hi)
            top = np.nanmax(np.concatenate([fmax[inside], depth[inside]]))
            zoom.set_ylim(0.0, 1.1 * top)
            for x in marks:
                zoom.axvline(x, color="0.7", lw=0.8)
        zoom.set_title(f"f = {f:g} mm (zoom)")
    axes[0].set_ylim(0.0, 150.0)
    axes[0].set_title(f"B = {mla_sensor_distance_mm:g} mm, v_max = {max_virtual_depth:g} ({model})")
    if design is not None:
        for ax in axes:
            ax.axvline(design.main_lens_image_distance_mm, color="g", lw=1.0, label="design" if ax is axes[0] else None)
    for ax in axes:
        ax.set_xlabel(r"main lens to TCP distance $B_L$ [mm]")
        ax.set_ylabel("distance [mm]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------
_ROWS = [
    ("focus_distance_mm", "T_L  lens focus distance (TCP to far object plane)", "mm"),
    ("main_lens_image_distance_mm", "B_L  main lens to TCP (v = 2)", "mm"),
    ("far_object_distance_mm", "G    far object plane (v = 2) from the lens", "mm"),
    ("near_object_distance_mm", "G_v  near object plane (v = v_max) from the lens", "mm"),
    ("depth_of_field_mm", "D    depth of field", "mm"),
    ("field_of_view_max_mm", "F_MAX field of view at the far plane", "mm"),
    ("field_of_view_min_mm", "F_MIN field of view at the near plane", "mm"),
    ("aperture_diameter_mm", "D_A  main lens aperture diameter (eq. 12)", "mm"),
    ("main_lens_f_number", "f/D_A main lens f-number to set", ""),
]


def format_results(results: list[DesignResult]) -> str:
    """A table with one column per design."""
    header = f"{'':52s}" + "".join(f"{r.model:>12s}" for r in results)
    lines = [header]
    for key, label, unit in _ROWS:
        cells = []
        for r in results:
            value = getattr(r, key)
            cells.append(f"{'-':>12s}" if value is None else f"{value:12.3f}")
        lines.append(f"{label + (' [' + unit + ']' if unit else ''):52s}" + "".join(cells))
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="design",
        description="Plenoptic optics design (thesis eq. 4-12, Appendix A): place the main lens for a wanted "
                    "field of view and print the imaged volume.",
    )
    parser.add_argument("--preset", help="take f, B (largest B_i), v_max and N from a camera preset")
    parser.add_argument("--focal-length-mm", type=float, help="main lens focal length f")
    parser.add_argument("--field-of-view-mm", type=float, required=True, help="wanted F_MAX at the far plane")
    parser.add_argument("--mla-sensor-distance-mm", type=float, help="B, the largest micro-lens-sensor distance")
    parser.add_argument("--max-virtual-depth", type=float, help="largest usable virtual depth (> 2)")
    parser.add_argument("--sensor-size-mm", type=float, default=R5_SENSOR_SIZE_MM,
                        help=f"sensor width S (default R5: {R5_SENSOR_SIZE_MM:g})")
    parser.add_argument("--mla-f-number", type=float, help="working f-number N of the micro-lens array")
    parser.add_argument("--model", choices=MODELS + ("both",), default="both",
                        help="thesis eq. 4-9 (sensor taken at v = 2), exact Appendix A system, or both (default)")
    parser.add_argument("--depth-of-field-mm", type=float,
                        help="also print the focal length that gives this depth of field (eq. 10-11)")
    parser.add_argument("--plot", metavar="PNG", help="write the field-of-view / depth-of-field plot (Figures 7-9)")
    parser.add_argument("--plot-focal-lengths-mm", type=float, nargs="+",
                        help="focal lengths in the plot (default: 35 50 85 and f)")
    return parser


def main(argv=None) -> int:
    """Run ``design`` with the command line ``argv`` (default: sys.argv); returns the exit status."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.preset:
        from .presets import get_preset

        try:
            preset = get_preset(args.preset)
        except KeyError as error:
            parser.error(str(error.args[0]))
        metric = preset.metric
        args.focal_length_mm = args.focal_length_mm or metric.focal_length_mm
        args.mla_sensor_distance_mm = args.mla_sensor_distance_mm or float(np.max(metric.mla_sensor_distance_mm))
        args.max_virtual_depth = args.max_virtual_depth or preset.max_virtual_depth
        args.mla_f_number = args.mla_f_number or preset.f_number
    missing = [name for name in ("focal_length_mm", "mla_sensor_distance_mm", "max_virtual_depth")
               if getattr(args, name) is None]
    if missing:
        parser.error("missing " + ", ".join("--" + m.replace("_", "-") for m in missing) + " (or give --preset)")
    models = MODELS if args.model == "both" else (args.model,)
    try:
        results = [design_camera(args.focal_length_mm, args.field_of_view_mm, args.mla_sensor_distance_mm,
                                 args.max_virtual_depth, args.sensor_size_mm, args.mla_f_number, model)
                   for model in models]
    except ValueError as error:
        print(f"design: {error}", file=sys.stderr)
        return 2
    print(f"f = {args.focal_length_mm:g} mm, F_MAX = {args.field_of_view_mm:g} mm, B = "
          f"{args.mla_sensor_distance_mm:g} mm, v_max = {args.max_virtual_depth:g}, S = {args.sensor_size_mm:g} mm"
          + (f", N = {args.mla_f_number:g}" if args.mla_f_number else ""))
    print(format_results(results))
    if any(r.magnifying for r in results):
        print("note: B_L > T_L/2 (the main lens magnifies): calibration files need metric.magnifying_conjugate: true")
    if args.depth_of_field_mm is not None:
        for model in models:
            try:
                f = focal_length_for_depth_of_field(args.field_of_view_mm, args.depth_of_field_mm,
                                                    args.mla_sensor_distance_mm, args.max_virtual_depth,
                                                    args.sensor_size_mm, model)
                print(f"focal length for D = {args.depth_of_field_mm:g} mm ({model}): {f:.2f} mm")
            except ValueError as error:
                print(f"focal length for D = {args.depth_of_field_mm:g} mm ({model}): {error}")
    if args.plot:
        focal_lengths = args.plot_focal_lengths_mm or sorted({35.0, 50.0, 85.0, args.focal_length_mm})
        plot_design_curves(args.plot, args.mla_sensor_distance_mm, args.max_virtual_depth, focal_lengths,
                           args.sensor_size_mm, design=results[-1],
                           image_distance_max_mm=max(180.0, 1.3 * results[-1].main_lens_image_distance_mm))
        print(f"plot written to {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
