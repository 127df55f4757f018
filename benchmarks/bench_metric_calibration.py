"""Metric calibration (thesis 3.4) against the synthetic camera's ground truth.

F (the default, #14.3): over the camera family (`plen_driver.synth.family`, ``--cameras 8``),
per camera and background of the target and particle frames that the white lacks (0, 3 and
10 % of the white level): T_L and each B_i error (%), the background each frame's own estimate
found, and end to end the |dZ| and |dXY| 95th percentiles of the particles of a field across
the volume, located with the fitted against the true model (the same particle images, each
estimate mapped through both models and merged: the calibration's own displacement of a
particle, not the locator's noise, which both share). Per-camera rows, then median and worst
per background and over all, against the bars (worst: T_L 0.2 %, B_i 0.5 %, |dZ| 0.3 mm,
|dXY| 0.02 mm). One white per camera (its drawn ``n_whites`` averaged, no background) and its
two locators serve all three backgrounds. ``--quick``: two cameras, 6 poses, backgrounds 0 and 10 %.
The dots are located by `DotTargetLocator` (every estimate seeds all three lens types).

The presets' measurements, each for the f/2.4 (thesis Table 6) and f/26 (Table 9) presets, 8
target poses each (tilts up to 30 degrees, depths over the volume, `plan_target_poses`):

A. exact image-space dots (`MetricModel.object_to_image`) plus Gaussian noise, at two levels:
   "etc" 0.2 px in x, y and 0.5 % of v (what the ETC locator gives on rendered targets for a
   lens type near its focus) and "2x" 0.3 px, 1 %: recovered T_L and B_i, residual 95 %
   intervals, fit time;
B. rendered dot targets (`SyntheticCamera.render_dot_target`) located by the ETC core, the
   whole `calibrate_metric` pipeline (`dot_target_etc_config`: views near the micro-image rim
   left out; white image the mean of `N_WHITE` frames); also the median virtual-depth error
   of the located dots per lens type against the truth;
C. end to end: a particle field rendered and located with the calibration of B and with the
   true parameters; the Z error of each (the calibration must be within 20 % of the truth's);
D. the fixed-field test of thesis chapter 5: a frontal target traversed in 0.5 mm steps in y,
   then in steps towards the camera (0.5 mm, as Table 8 expects, and the traverse's 0.1 mm),
   located with both calibrations; median measured step per direction.

    eval "$(./plen env 2>/dev/null)"; python benchmarks/bench_metric_calibration.py [--cameras 8] [--quick]
    python benchmarks/bench_metric_calibration.py --parts ABCD [--seeds 3] [--quick]

Every number comes from one run; medians over seeds where there are several.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, replace

import numpy as np

from plen_driver.synth.render import SyntheticCamera
from plen_driver.synth.targets import Pose, plan_target_poses, simulate_target_points
from plen_driver.synth.truth import Particles
from plen_locate.calibration import Calibration
from plen_locate.etc import EtcLocator
from plen_locate.metric_calibration.calibrate import calibrate_metric
from plen_locate.metric_calibration.dot_locator import DotTargetLocator
from plen_locate.metric_calibration.fit import FitOptions
from plen_locate.metric_calibration.targets import TargetError, TargetPoints, index_target
from plen_locate.presets import get_preset

SPACING_MM = {"macro_f2.4": 5.927, "micro_f26": 0.677}
THESIS_95_MM = {"macro_f2.4": {"x": (-0.18, 0.18), "y": (-0.17, 0.16), "z": (-0.77, 0.80)},
                "micro_f26": {"x": (-0.040, 0.043), "y": (-0.043, 0.044), "z": (-0.043, 0.038)}}
N_POSES = 8
#: white frames averaged into the white image (one 8-bit frame biases the dots' v by ~0.1 %, B_i by ~0.3 %)
N_WHITE = 16
#: the white's level at an unvignetted lens centre, a fraction of full well (`render_white`'s default)
WHITE_LEVEL = 0.7


def relative_errors_pct(model, truth):
    """Errors of T_L and of B0..B2 relative to the truth, %."""
    t_l = 100.0 * (model.focus_distance_mm / truth.focus_distance_mm - 1.0)
    b = 100.0 * (model.mla_sensor_distance_mm / truth.mla_sensor_distance_mm - 1.0)
    return t_l, b


def interval_text(interval):
    """A residual 95 % interval per axis as '(lo,hi)/(lo,hi)/(lo,hi)'."""
    return "/".join(f"({lo:+.3f},{hi:+.3f})" for lo, hi in (interval[a] for a in "xyz"))


# ---- A: exact dots + noise --------------------------------------------------------------------
NOISE_LEVELS = {"etc": (0.2, 0.005), "2x": (0.3, 0.01)}


def exact_dots(preset_name: str, seed: int, options: FitOptions, noise: str = "etc"):
    """Calibrate from exactly projected dots plus noise of the given level (case A)."""
    preset = get_preset(preset_name)
    rng = np.random.default_rng(seed)
    targets = []
    for k, (rotation, translation) in enumerate(plan_target_poses(preset.volume_mm, N_POSES, 30.0, rng)):
        points, _ = simulate_target_points(preset.metric, rotation, translation, SPACING_MM[preset_name], (13, 13),
                                           rng, *NOISE_LEVELS[noise], (2.0, preset.max_virtual_depth),
                                           source=f"pose{k}")
        targets.append(index_target(points))
    start = time.perf_counter()
    result = calibrate_metric(targets, SPACING_MM[preset_name], preset.metric.focal_length_mm,
                              preset.calibration.sensor, options=options)
    return result, time.perf_counter() - start


# ---- B: rendered targets + ETC ------------------------------------------------------------------
class RenderedSession:
    """One synthetic camera of a preset with its white image and a per-type ETC locator."""

    def __init__(self, preset_name: str, seed: int, background: float = 0.0, remove_background: bool = True):
        self.preset_name = preset_name
        self.preset = get_preset(preset_name)
        self.camera = SyntheticCamera.from_preset(preset_name)
        # light on every pixel of the target frames that the white lacks, a fraction of the white level
        ambient_e = background * WHITE_LEVEL * self.camera.sensor.full_well_e
        self.camera = SyntheticCamera.from_preset(preset_name, replace(self.camera.optics, ambient_e=ambient_e))
        self.rng = np.random.default_rng(seed)
        # the mean of N_WHITE white frames, as a lab averages them (`calibrate_metric --white W1 W2 ...`)
        self.white = np.mean([self.camera.render_white(self.rng, WHITE_LEVEL) for _ in range(N_WHITE)],
                             axis=0).astype(np.float32)
        self.background_found = []
        microlens = self.preset.calibration.microlens
        image_only = Calibration(self.preset.calibration.sensor, microlens)
        self.per_type = DotTargetLocator(image_only, self.white)
        self.remove_background = remove_background
        if not remove_background:  # what the locator did before it measured each frame's background
            self.per_type.frame_pass.background = None

    def calibrate(self, options: FitOptions):
        spacing = SPACING_MM[self.preset_name]
        targets, skipped = [], []
        self.v_error_pct = {t: [] for t in range(3)}
        for k, (rotation, translation) in enumerate(plan_target_poses(self.preset.volume_mm, N_POSES, 30.0,
                                                                      self.rng)):
            target = self.camera.render_dot_target(Pose(rotation, translation), spacing, spacing / 20, self.rng,
                                                   grid_shape=(13, 13))
            table = self.per_type.locate(target.image)
            self.background_found.append(self.per_type.last_background_fraction)
            for t in range(3):
                rows = table[table["lens_type"] == t]
                truth_xy = np.column_stack([target.truth.x_px[:, t], target.truth.y_px[:, t]])
                match = match_to_truth(rows, truth_xy)
                ok = match >= 0
                self.v_error_pct[t].append(100.0 * (rows["virtual_depth"][ok]
                                                     / target.truth.virtual_depth[match[ok], t] - 1.0))
            try:
                targets.append(index_target(TargetPoints.from_particle_table(table, f"pose{k}")))
            except TargetError as error:
                skipped.append(str(error))
        self.v_error_pct = {t: np.concatenate(e) for t, e in self.v_error_pct.items()}
        start = time.perf_counter()
        result = calibrate_metric(targets, spacing, self.preset.metric.focal_length_mm,
                                  self.preset.calibration.sensor, options=options)
        return result, time.perf_counter() - start, skipped

    def locators(self, fitted_model):
        """Default-config ETC locators with the true and with the fitted metric model."""
        cal = self.preset.calibration
        locators = {name: EtcLocator(Calibration(cal.sensor, cal.microlens, model), self.white)
                    for name, model in (("true", cal.metric), ("fitted", fitted_model))}
        for locator in locators.values():
            if not self.remove_background:
                locator.frame_pass.background = None
        return locators


def match_to_truth(table, truth_xy_px, radius_px=2.0):
    """Index of the true particle each located one belongs to (-1: none within radius), nearest first."""
    from scipy.spatial import cKDTree

    ok = np.all(np.isfinite(truth_xy_px), axis=1)
    tree = cKDTree(truth_xy_px[ok])
    distance, index = tree.query(np.column_stack([table["x_px"], table["y_px"]]), distance_upper_bound=radius_px)
    found = np.isfinite(distance)
    out = np.full(len(table), -1)
    out[found] = np.flatnonzero(ok)[index[found]]
    # one located particle per true one: the nearest
    order = np.argsort(np.where(found, distance, np.inf))
    seen = set()
    for row in order:
        if out[row] >= 0:
            if out[row] in seen:
                out[row] = -1
            else:
                seen.add(out[row])
    return out


def end_to_end(session: RenderedSession, fitted_model, n_particles: int = 600, n_frames: int = 3):
    """Z error of located particles with the true and the fitted model, same frames."""
    preset = session.preset
    (x_lo, x_hi), (y_lo, y_hi), (z_lo, z_hi) = preset.volume_mm
    depth = z_hi - z_lo
    locators = session.locators(fitted_model)
    errors = {name: [] for name in locators}
    located = {name: 0 for name in locators}
    total = 0
    for _ in range(n_frames):
        xyz = np.column_stack([session.rng.uniform(0.85 * x_lo, 0.85 * x_hi, n_particles),
                               session.rng.uniform(0.85 * y_lo, 0.85 * y_hi, n_particles),
                               session.rng.uniform(z_lo, z_hi - 0.2 * depth, n_particles)])
        rendered = session.camera.render(Particles(np.arange(n_particles), xyz, preset.particle_diameters_mm[0]),
                                         session.rng)
        truth_xy = np.column_stack([rendered.truth.x_px[:, 1], rendered.truth.y_px[:, 1]])
        total += n_particles
        for name, locator in locators.items():
            table = locator.locate(rendered.image)
            match = match_to_truth(table, truth_xy)
            ok = match >= 0
            located[name] += int(ok.sum())
            errors[name].append(table["z_mm"][ok] - rendered.truth.xyz_mm[match[ok], 2])
    out = {}
    for name in locators:
        e = np.concatenate(errors[name])
        # RMS without the worst 1 % (mismatched ghosts would dominate it)
        core = np.abs(e) <= np.percentile(np.abs(e), 99)
        out[name] = {"median_abs": float(np.median(np.abs(e))), "p95_abs": float(np.percentile(np.abs(e), 95)),
                     "rms99": float(np.sqrt(np.mean(e[core] ** 2))), "bias": float(np.median(e)),
                     "located": located[name] / total}
    return out


def fixed_field(session: RenderedSession, fitted_model, n_y_steps: int, n_z_steps: int):
    """Thesis ch. 5 traverse: median measured steps (mm) per series and calibration."""
    preset, spacing = session.preset, SPACING_MM[session.preset_name]
    z_lo, z_hi = preset.volume_mm[2]
    z0 = z_hi - 0.55 * (z_hi - z_lo)
    series = {
        "y 0.5": [np.array([0.0, -0.25 * n_y_steps + 0.5 * k, z0]) for k in range(n_y_steps + 1)],
        "z 0.5": [np.array([0.0, 0.0, z0 + 0.25 * n_z_steps - 0.5 * k]) for k in range(n_z_steps + 1)],
        "z 0.1": [np.array([0.0, 0.0, z0 + 0.05 * n_z_steps - 0.1 * k]) for k in range(n_z_steps + 1)],
    }
    if session.preset_name == "micro_f26":  # a 5 x 5 x 2 mm view: steps of 0.05 mm
        series = {"y 0.05": [np.array([0.0, -0.025 * n_y_steps + 0.05 * k, z0]) for k in range(n_y_steps + 1)],
                  "z 0.05": [np.array([0.0, 0.0, z0 + 0.025 * n_z_steps - 0.05 * k]) for k in range(n_z_steps + 1)]}
    locators = session.locators(fitted_model)
    out = {}
    for label, positions in series.items():
        axis = 1 if label.startswith("y") else 2
        nominal = float(label.split()[1]) * (1 if axis == 1 else -1)
        steps = {name: [] for name in locators}
        previous = {name: None for name in locators}
        for position in positions:
            target = session.camera.render_dot_target(Pose(np.eye(3), position), spacing, spacing / 20, session.rng,
                                                      grid_shape=(13, 13))
            truth_xy = np.column_stack([target.truth.x_px[:, 1], target.truth.y_px[:, 1]])
            for name, locator in locators.items():
                table = locator.locate(target.image)
                match = match_to_truth(table, truth_xy, radius_px=3.0)
                xyz = np.full((len(truth_xy), 3), np.nan)
                ok = match >= 0
                xyz[match[ok]] = np.column_stack([table["x_mm"], table["y_mm"], table["z_mm"]])[ok]
                if previous[name] is not None:
                    step = xyz[:, axis] - previous[name][:, axis]
                    steps[name].append(step[np.isfinite(step)])
                previous[name] = xyz
        for name in locators:
            s = np.concatenate(steps[name])
            median = float(np.median(s))
            # standard error of the median from the scatter of the steps
            se = 1.2533 * 1.4826 * float(np.median(np.abs(s - median))) / np.sqrt(s.size)
            out[(label, name)] = (median, se, abs(nominal), s.size)
    return out


# ---- F: over the camera family (#14.3) ----------------------------------------------------------
#: backgrounds of the target and particle frames that the white lacks, fractions of the white level
FAMILY_BACKGROUNDS = (0.0, 0.03, 0.10)
#: per camera and background. 12 poses: with 8 (cameras 0-6) max |B_i| reached 0.59 % (camera 2 at 3 %, common
#: to the three types), with 12 every camera but 4 stays <= 0.43 %; camera 4's B_0 (+0.54 / +0.07 / +0.72 % at
#: 0 / 3 / 10 %): type 0, focused at v = 2.09, sees the dots only at v = 3-4.5 (#14.3). With its frames' noise
#: redrawn (--first-seed 4 --cameras 1 --noise-seeds 1 2 3, 9 rows) B_0 is +0.05..+0.68 %, mean +0.38 %; on
#: noise-free frames with the exact background +0.31 %: a bias of ~+0.3 % from the located v (the fit is
#: unbiased: on the located dots' true points with zero-mean 0.5 % v noise, 12 draws, B_0 +0.07 +- 0.06 %,
#: sd 0.21 %) under a scatter of ~0.2 % (type 0's ~56 estimates scatter by 0.45-0.5 % in v). 8 cameras x 3
#: backgrounds took 21-25 min wall under load; the fit's CPU time grows ~1.5 x with 12 poses
#: With the dot images' centroids re-centred (metric_calibration.dot_centroid, #14.3) the default run's worst
#: max |B_i| is 0.393 % (camera 1's B_0 at 0 %; was 0.718 %, camera 4's B_0 at 10 %), median 0.160 %; with the
#: frame's own gap level removed for them (DotTargetLocator.gap_consistent_frame) 0.358 % (camera 3's B_0 at
#: 10 %), median 0.116 %; camera 4's B_0 -0.05/+0.20/+0.25 % at 0/3/10 %, with its noise redrawn (--noise-seeds
#: 1 2) -0.02/+0.22/+0.23 and -0.15/+0.33/+0.49 %: type 0 sees the dots only at v 3-4.5 (~60 estimates over 12
#: poses), where its per-view centroids are unbiased on ground truth (radial -0.001 px) but B_0 scatters by ~0.2 %
FAMILY_POSES, FAMILY_FRAMES, FAMILY_PARTICLES = 12, 1, 600
#: the bars of #14 (worst camera): T_L %, every B_i %, end-to-end |dZ| and |dXY| p95 (mm)
BARS = {"T_L": 0.2, "B_i": 0.5, "dZ": 0.3, "dXY": 0.02}


@dataclass(frozen=True)
class FamilyRow:
    """One camera at one background: calibration errors and end-to-end displacements."""

    camera: int
    noise_seed: int
    background: float
    found: float
    targets: int
    t_l_pct: float
    b_pct: tuple[float, float, float]
    dz_p95_mm: float
    dxy_p95_mm: float
    compared: int
    seconds: float

    def worst(self) -> dict[str, float]:
        """|error| per bar."""
        return {"T_L": abs(self.t_l_pct), "B_i": float(np.max(np.abs(self.b_pct))), "dZ": self.dz_p95_mm,
                "dXY": self.dxy_p95_mm}


def fitted_against_true(locator: EtcLocator, fitted_model, truth, match_xy_mm: float, match_z_mm: float):
    """|dZ|, |dXY| (mm) of the particles of one located frame between the fitted and the true model.

    ``locator`` carries the true model and has just located the frame; its estimates are mapped
    through the fitted model and merged again (what a locator with the fitted model gives, from
    the same particle images). Compared: the particles that the true-model table matches to the
    truth (no ghosts), where both tables chose the same estimate.
    """
    from plen_locate.evaluation import match_to_truth as match_xyz

    estimates = locator.last_estimates
    true_table = locator.merge(estimates)
    xyz = np.column_stack(fitted_model.image_to_object(estimates.xy_px[:, 0], estimates.xy_px[:, 1],
                                                       estimates.virtual_depth, estimates.lens_type))
    fitted_table = locator.merge(estimates.with_metric(xyz))
    true_xyz = np.column_stack([true_table["x_mm"], true_table["y_mm"], true_table["z_mm"]])
    located = match_xyz(true_xyz, truth.xyz_mm, match_xy_mm, match_z_mm).detected
    fitted_row = {(x, y, t): k for k, (x, y, t) in enumerate(zip(fitted_table["x_px"], fitted_table["y_px"],
                                                                fitted_table["lens_type"]))}
    pairs = [(k, fitted_row[key]) for k in located
             if (key := (true_table["x_px"][k], true_table["y_px"][k], true_table["lens_type"][k])) in fitted_row]
    if not pairs:
        return np.zeros(0), np.zeros(0)
    rows, partner = np.array(pairs).T
    d = np.column_stack([fitted_table[a][partner] - true_table[a][rows] for a in ("x_mm", "y_mm", "z_mm")])
    return np.abs(d[:, 2]), np.hypot(d[:, 0], d[:, 1])


def measure_camera(drawn, seed: int, args, options: FitOptions, noise_seed: int | None = None) -> list[FamilyRow]:
    """T_L, B_i and end-to-end errors of one camera at each background.

    One white (the camera's own `n_whites` averaged, no background) and the locators serve every background;
    each background gets its own target images (the same poses) and particle frames (the same
    particles). ``noise_seed``: the target and particle frames' noise comes from its own stream (the white,
    poses and particles stay the camera's), so that runs differ by the frames' noise alone; None: the
    camera's stream throughout (the default run).
    """
    preset = get_preset(args.preset)
    spacing = SPACING_MM[args.preset]
    rng = np.random.default_rng(1000 + seed)  # by the camera's seed: --first-seed 4 --cameras 1 repeats camera 4
    truth = drawn.calibration
    white = np.mean(drawn.render_white(rng), axis=0).astype(np.float32)
    dots = DotTargetLocator(truth, white)
    particles = EtcLocator(truth, white)
    poses = plan_target_poses(drawn.volume_mm, args.poses, 30.0, rng)
    (x_lo, x_hi), (y_lo, y_hi), (z_lo, z_hi) = drawn.volume_mm
    fields = [Particles(np.arange(args.particles),
                        np.column_stack([rng.uniform(0.85 * x_lo, 0.85 * x_hi, args.particles),
                                         rng.uniform(0.85 * y_lo, 0.85 * y_hi, args.particles),
                                         rng.uniform(z_lo, z_hi - 0.2 * (z_hi - z_lo), args.particles)]),
                        preset.particle_diameters_mm[0]) for _ in range(args.frames)]
    match_xy_mm, match_z_mm = 0.01 * (x_hi - x_lo), 0.05 * (z_hi - z_lo)
    if noise_seed is not None:
        rng = np.random.default_rng([1000 + seed, int(noise_seed)])
    rows = []
    for background in args.backgrounds:
        start = time.perf_counter()
        camera = drawn.with_background(background)
        targets, found = [], []
        for k, (rotation, translation) in enumerate(poses):
            target = camera.render_dot_target(Pose(rotation, translation), spacing, spacing / 20, rng,
                                              grid_shape=(13, 13))
            table = dots.locate(target.image)
            found.append(dots.last_background_fraction)
            try:
                targets.append(index_target(TargetPoints.from_particle_table(table, f"pose{k}")))
            except TargetError:
                pass
        result = calibrate_metric(targets, spacing, truth.metric.focal_length_mm, truth.sensor, options=options)
        t_l, b = relative_errors_pct(result.model, truth.metric)
        dz, dxy = [], []
        for field in fields:
            rendered = camera.render(field, rng)
            particles.locate(rendered.image)
            z_error, xy_error = fitted_against_true(particles, result.model, rendered.truth, match_xy_mm, match_z_mm)
            dz.append(z_error)
            dxy.append(xy_error)
        dz, dxy = np.concatenate(dz), np.concatenate(dxy)
        rows.append(FamilyRow(seed, -1 if noise_seed is None else int(noise_seed), background,
                              float(np.median(found)), len(result.targets), t_l,
                              tuple(float(x) for x in b), float(np.percentile(dz, 95)) if dz.size else np.nan,
                              float(np.percentile(dxy, 95)) if dxy.size else np.nan, int(dz.size),
                              time.perf_counter() - start))
    return rows


def family_table(args, options: FitOptions) -> list[FamilyRow]:
    """Measurement F: per camera and background, then median and worst against the bars."""
    from plen_driver.synth.family import draw_camera

    print(f"F. metric calibration over {args.cameras} cameras of the {args.preset} family (seeds {args.first_seed}.."
          f"{args.first_seed + args.cameras - 1}): {args.poses} target poses, {args.frames} x {args.particles} "
          "particles per camera and background; each camera's own white (its n_whites averaged) without the "
          "background; 'found': the background each frame's estimate removed (the frames' dark offset minus the "
          "white's included), % of the white level")
    print(f"{'cam':>4s}{'ns':>3s}{'bg %':>6s}{'found %':>9s}{'used':>5s}{'T_L %':>9s}{'B0 %':>8s}{'B1 %':>8s}"
          f"{'B2 %':>8s}{'|dZ|95 mm':>11s}{'|dXY|95 mm':>12s}{'n':>6s}{'s':>6s}  camera")
    rows = []
    for index in range(args.cameras):
        seed = args.first_seed + index
        drawn = draw_camera(seed, args.preset)
        for row in (row for noise_seed in (args.noise_seeds or [None])
                    for row in measure_camera(drawn, seed, args, options, noise_seed)):
            rows.append(row)
            noise = row.noise_seed if row.noise_seed >= 0 else "-"
            print(f"{row.camera:>4d}{noise:>3}{100 * row.background:>6.0f}{100 * row.found:>9.3f}{row.targets:>5d}"
                  f"{row.t_l_pct:>+9.3f}{row.b_pct[0]:>+8.3f}{row.b_pct[1]:>+8.3f}{row.b_pct[2]:>+8.3f}"
                  f"{row.dz_p95_mm:>11.4f}{row.dxy_p95_mm:>12.5f}{row.compared:>6d}{row.seconds:>6.1f}  "
                  f"{drawn.describe() if row.background == args.backgrounds[0] else ''}", flush=True)
    print(f"\n{'background':>10s}{'':>8s}{'|T_L| %':>9s}{'max|B_i| %':>12s}{'|dZ|95 mm':>11s}{'|dXY|95 mm':>12s}")
    for background in (*args.backgrounds, None):
        chosen = [r.worst() for r in rows if background is None or r.background == background]
        label = "all" if background is None else f"{100 * background:g} %"
        for name, reduce in (("median", np.median), ("worst", np.max)):
            values = [float(reduce([c[k] for c in chosen])) for k in BARS]
            print(f"{label:>10s}{name:>8s}{values[0]:>9.3f}{values[1]:>12.3f}{values[2]:>11.4f}{values[3]:>12.5f}")
    worst = {k: max(r.worst()[k] for r in rows) for k in BARS}
    print("bars (worst): " + ", ".join(f"{k} {worst[k]:.4g} <= {bar:g} {'ok' if worst[k] <= bar else 'MISSED'}"
                                        for k, bar in BARS.items()))
    return rows


def main() -> None:
    """Run the cases and print their tables."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=3, help="independent repetitions of A and B")
    parser.add_argument("--presets", nargs="+", default=list(SPACING_MM))
    parser.add_argument("--loss", default=FitOptions().loss)
    parser.add_argument("--quick", action="store_true", help="fewer frames in C and D")
    parser.add_argument("--background", type=float, default=0.0,
                        help="light on every pixel of the target and particle frames (B, C, D) that the white lacks, "
                             "a fraction of the white level (e.g. 0.03)")
    parser.add_argument("--keep-background", action="store_true",
                        help="do not remove each frame's own background (the locator before #14.3), to compare")
    parser.add_argument("--parts", default="F",
                        help="which measurements to run (default F, the camera family; A-D on the presets)")
    family = parser.add_argument_group("F: over the camera family (#14.3)")
    family.add_argument("--cameras", type=int, default=8, help="cameras of the family (default 8)")
    family.add_argument("--first-seed", type=int, default=0, help="seed of the first camera")
    family.add_argument("--preset", default="macro_f2.4", choices=list(SPACING_MM), help="the family's preset")
    family.add_argument("--poses", type=int, default=FAMILY_POSES, help="target poses per camera and background")
    family.add_argument("--frames", type=int, default=FAMILY_FRAMES, help="particle frames per camera and background")
    family.add_argument("--particles", type=int, default=FAMILY_PARTICLES, help="particles per frame")
    family.add_argument("--backgrounds", type=float, nargs="+", default=list(FAMILY_BACKGROUNDS),
                        help="backgrounds the white lacks, fractions of the white level")
    family.add_argument("--noise-seeds", type=int, nargs="+",
                        help="repeat each camera with the frames' noise from each of these seeds (same white, poses "
                             "and particles; default: one run, the camera's own random stream)")
    args = parser.parse_args()
    options = FitOptions(loss=args.loss)
    n_y, n_z = (10, 20) if args.quick else (20, 40)
    if args.quick:  # a smoke test of F: two cameras, the extreme backgrounds
        args.cameras, args.poses, args.frames, args.backgrounds = min(args.cameras, 2), 6, 1, [0.0, 0.10]

    if "F" in args.parts:
        family_table(args, options)
    if "A" in args.parts:
        exact_dots_table(args, options)
    if any(part in args.parts for part in "BCD"):
        rendered_tables(args, options, n_y, n_z)


def exact_dots_table(args, options) -> None:
    """Measurement A."""
    print(f"A. exact dots + noise ({', '.join(f'{k}: {a} px, {100 * b:g} % v' for k, (a, b) in NOISE_LEVELS.items())})"
          f", {N_POSES} poses, {args.seeds} seeds, loss {args.loss}")
    print(f"{'preset':<11s}{'noise':>6s}{'seed':>5s}{'T_L err %':>11s}{'B0 %':>8s}{'B1 %':>8s}{'B2 %':>8s}"
          f"{'fit s':>7s}  95% residual x / y / z [mm]")
    for preset_name in args.presets:
        for noise in NOISE_LEVELS:
            rows = []
            for seed in range(args.seeds):
                result, seconds = exact_dots(preset_name, seed, options, noise)
                t_l, b = relative_errors_pct(result.model, get_preset(preset_name).metric)
                rows.append([t_l, *b, seconds])
                print(f"{preset_name:<11s}{noise:>6s}{seed:>5d}{t_l:>+11.4f}{b[0]:>+8.3f}{b[1]:>+8.3f}{b[2]:>+8.3f}"
                      f"{seconds:>7.2f}  {interval_text(result.residual_interval95_mm())}")
            worst = np.max(np.abs(rows), axis=0)
            print(f"{preset_name:<11s}{noise:>6s}{'max':>5s}{worst[0]:>11.4f}{worst[1]:>8.3f}{worst[2]:>8.3f}"
                  f"{worst[3]:>8.3f}{np.median(np.array(rows)[:, 4]):>7.2f}  (max |error|, median fit time)")



def rendered_tables(args, options, n_y: int, n_z: int) -> None:
    """Measurements B, C and D (C and D on seed 0 of B)."""
    print(f"\nB. rendered targets + ETC locator, {N_POSES} poses, {args.seeds} seeds, background "
          f"{100 * args.background:g} % of the white level{' (kept)' if args.keep_background else ''}  "
          f"(thesis lab 95%: macro x/y +-0.18, z +-0.8 mm; micro +-0.04 mm)")
    print(f"{'preset':<11s}{'seed':>5s}{'used':>5s}{'T_L err %':>11s}{'B0 %':>8s}{'B1 %':>8s}{'B2 %':>8s}"
          f"{'fit s':>7s}  95% residual x / y / z [mm]")
    sessions = {}
    for preset_name in args.presets:
        for seed in range(args.seeds):
            session = RenderedSession(preset_name, 100 + seed, args.background, not args.keep_background)
            result, seconds, skipped = session.calibrate(options)
            if seed == 0:
                sessions[preset_name] = (session, result)
            t_l, b = relative_errors_pct(result.model, session.preset.metric)
            print(f"{preset_name:<11s}{seed:>5d}{len(result.targets):>5d}{t_l:>+11.4f}{b[0]:>+8.3f}{b[1]:>+8.3f}"
                  f"{b[2]:>+8.3f}{seconds:>7.2f}  {interval_text(result.residual_interval95_mm())}")
            skipped += [w for w in result.warnings if ": left out" in w]
            z_by_type = result.report()["residual_median_z_by_lens_type_mm"]
            print(f"{'':<16s}median z residual by lens type [mm]: "
                  + ", ".join(f"{k} {v:+.4f}" for k, v in z_by_type.items())
                  + (f"; skipped: {'; '.join(skipped)}" if skipped else ""))
            print(f"{'':<16s}background found, % of the white level: median "
                  f"{100 * np.median(session.background_found):.3f}, range {100 * np.min(session.background_found):.3f}"
                  f"..{100 * np.max(session.background_found):.3f}")
            print(f"{'':<16s}located dots' v error vs truth, median [%] (count): "
                  + ", ".join(f"type{t} {np.median(e):+.3f} ({e.size})" if e.size else f"type{t} - (0)"
                              for t, e in session.v_error_pct.items()))

    if "C" in args.parts:
        end_to_end_table(args, sessions)
    if "D" in args.parts:
        fixed_field_table(sessions, n_y, n_z)


def end_to_end_table(args, sessions) -> None:
    """Measurement C."""
    print("\nC. end to end: particle field located with the fitted vs the true metric model (seed 0 of B)")
    print(f"{'preset':<11s}{'model':>8s}{'located':>9s}{'median |dZ|':>13s}{'rms99 dZ':>10s}{'p95 |dZ|':>10s}"
          f"{'median dZ':>11s}  ratio median / rms99 / p95")
    for preset_name, (session, result) in sessions.items():
        errors = end_to_end(session, result.model, n_frames=2 if args.quick else 4)
        for name in ("true", "fitted"):
            e, t = errors[name], errors["true"]
            ratios = " / ".join(f"{e[k] / t[k]:.3f}" for k in ("median_abs", "rms99", "p95_abs"))
            print(f"{preset_name:<11s}{name:>8s}{e['located']:>9.3f}{e['median_abs']:>13.4f}{e['rms99']:>10.4f}"
                  f"{e['p95_abs']:>10.4f}{e['bias']:>+11.4f}  {ratios}")



def fixed_field_table(sessions, n_y: int, n_z: int) -> None:
    """Measurement D."""
    print(f"\nD. fixed-field traverse (thesis ch. 5): {n_y} steps in y, {n_z} towards the camera; median step [mm]"
          " (thesis: 0.464 for 0.5 in y, 0.347 for 0.5 in z)")
    print(f"{'preset':<11s}{'series':>8s}{'model':>8s}{'median':>10s}{'+-se':>8s}{'error %':>9s}{'steps':>7s}")
    for preset_name, (session, result) in sessions.items():
        for (label, name), (median, se, nominal, n) in fixed_field(session, result.model, n_y, n_z).items():
            value = abs(median)
            print(f"{preset_name:<11s}{label:>8s}{name:>8s}{value:>10.4f}{se:>8.4f}"
                  f"{100 * (value / nominal - 1):>+9.2f}{n:>7d}")


if __name__ == "__main__":
    main()
