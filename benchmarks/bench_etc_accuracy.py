"""ETC locator accuracy against the synthetic R5 (f/2.4 preset, thesis Table 6 optics).

    eval "$(./plen env 2>/dev/null)"; python benchmarks/bench_etc_accuracy.py [--densities 250 1000 4000] [--frames 2]
    python benchmarks/bench_etc_accuracy.py --cameras 8 [--densities 1000 4000] [--frames 2]

Frames: the `macro_f2.4` preset camera (85 mm, T_L 624.82 mm, B_i of Table 6), its lens types
focused at the preset's design depths (`CameraPreset.best_focus_virtual_depth`, equal-blur
bands over v = 2..9.35), shot and read noise, 8-bit output. Particles (0.296 mm, the preset's
dots) uniformly in the preset's 60 x 60 x 60 mm volume, kept where they image onto the sensor
(type-0 virtual point at least 20 px inside, v >= 2).

Scoring (`plen_locate.evaluation`): one-to-one matching of located and true particles inside an
ellipsoid of 0.5 mm in-plane and 3 mm in depth (Hungarian per candidate component); located =
matched / true particles, ghosts = unmatched / located particles, errors = 95 % half-widths of
|located - true| per axis over the matched pairs. "locatable" counts only particles seen in at
least 3 micro-images of one lens type (the fewest an ETC triangle needs).

Tables: per density with the default configuration; at 1000 particles per frame the border
handling modes (the thesis's main error), the best-estimate rules and the lens-type fits
(`TypeFit`: per-type estimates and merge, or one joint fit); at 1000 the located fraction and
errors by virtual depth.

``--cameras N`` (N > 0): the same scoring over the first N cameras of the family
(`plen_driver.synth.family`, each with its true calibration, white and volume) for every method
of ``--methods`` (`FAMILY_METHODS`: the ETC fits ``per_type`` / ``joint``, ``joint-ls2`` =
joint with ``large_spot_ratio`` 2, ``etc-correlation``, ``refocus-raw``): a row per camera, then
the median and the worst over the cameras, and per density and method the located fraction and
95 % half-widths by virtual depth (median and worst over the cameras, per bin); "ms" is the
median CPU time of ``locate``. ``--stages`` adds, for the ETC methods, where the particles are
lost against ground truth (detection, grouping, depth, merge: `stage_losses`), per camera, and
for the others the split into in-plane and depth losses from the final table (`plane_losses`);
the centroid scatter is split into isolated and overlapped views (`isolated_views`), and
``--noise-free`` measures it again on the same particles rendered without noise
(`noise_free_scatter`: what is left is the window's and the neighbours' share). ``--ceiling``
scores each ETC method again with every detected particle image moved onto its true spot's
noise-free centroid (`CentroidCeiling`, rows ``+ceil``): what a perfect centroid of the same
detections would give; and moved onto the exact image of the particle centre (rows ``+exact``,
with their own table by depth): what detection, grouping and the merge lose when every
detected image's position is perfect; and from every true particle image at its exact position
(`DetectionOracle`, rows ``+oracle``): the 3D stages' own ceiling.
``--psf MODEL`` draws every camera with that spot model (all else as drawn).
``--depth-uncertainty`` tests, for the joint methods, whether each estimate's own depth
uncertainty (`joint.depth_sigma_mm`) predicts its true depth error and the merge's decisions
(`depth_uncertainty`); ``joint-ls2-zs1`` / ``-zs2`` size the merge's depth axis from it
(`EtcConfig.merge_z_sigmas` 1 / 2).
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from plen_driver.synth.psf import PSF_MODELS
from plen_driver.synth.render import OpticsParams, SyntheticCamera
from plen_driver.synth.truth import Particles
from plen_locate.etc import BestEstimate, BorderMode, EtcConfig, EtcLocator, TypeFit
from plen_locate.evaluation import LocationScore, locatable, match_to_truth
from plen_locate.presets import get_preset

TOLERANCE_XY_MM = 0.5
TOLERANCE_Z_MM = 3.0
DEPTH_BINS = ((2.0, 3.0), (3.0, 4.0), (4.0, 5.0), (5.0, 6.0), (6.0, 7.0), (7.0, 8.0), (8.0, 10.0))


def camera_and_preset():
    """The f/2.4 macro preset and its synthetic camera, sharpest at the preset's best-focus virtual depth."""
    preset = get_preset("macro_f2.4")
    camera = SyntheticCamera.from_preset("macro_f2.4",
                                         optics=OpticsParams(best_virtual_depth=preset.best_focus_virtual_depth))
    return camera, preset


def particles_in_view(camera, preset, n, rng, margin_px=20.0, volume_mm=None):
    """``n`` random particles of the volume (default the preset's) imaged at least ``margin_px`` inside the sensor.

    The sensor is ``camera.metric``'s, width and height apart: a family camera of 2048x1536 or
    1936x1216 px must not count particles imaged beside its short side (up to 32 % of them when
    the height was taken for the width: issue #15's "54-70 % located on family cameras").
    """
    volume = np.asarray(preset.volume_mm if volume_mm is None else volume_mm, dtype=np.float64)
    chosen = []
    while sum(len(c) for c in chosen) < n:
        xyz = rng.uniform(volume[:, 0], volume[:, 1], (4 * n, 3))
        x, y, v = camera.metric.object_to_image(xyz[:, 0], xyz[:, 1], xyz[:, 2], 0)
        width, height = camera.metric.sensor_width_px, camera.metric.sensor_height_px
        ok = ((x >= margin_px) & (x <= width - 1 - margin_px) & (y >= margin_px) & (y <= height - 1 - margin_px)
              & (v >= 2))
        chosen.append(xyz[ok])
    xyz = np.concatenate(chosen)[:n]
    return Particles(np.arange(n), xyz, np.full(n, preset.particle_diameters_mm[0]))


def render_frames(camera, preset, n_particles, n_frames, seed):
    """``n_frames`` rendered (image, truth) pairs of ``n_particles`` new particles each, from ``seed``."""
    rng = np.random.default_rng(seed)
    frames = []
    for k in range(n_frames):
        frames.append(camera.render(particles_in_view(camera, preset, n_particles, rng), rng, frame_index=k))
    return frames


# settings swept at 1000 particles/frame, every choice once: (table title, EtcConfig field, row label, choices)
CHOICE_SWEEPS = (("border handling (cut particle images)", "border_mode", "border", BorderMode),
                 ("best-estimate rule (thesis 3.5)", "best_estimate", "best", BestEstimate),
                 ("lens-type fit (#15.1)", "type_fit", "fit", TypeFit))


def score(locator, frames):
    """Locate every frame; scores against all true particles and against those seen, matchings, CPU s."""
    all_particles = LocationScore(TOLERANCE_XY_MM, TOLERANCE_Z_MM)
    seen = LocationScore(TOLERANCE_XY_MM, TOLERANCE_Z_MM)
    matchings = []
    cpu = []
    for image, truth in frames:
        start = time.process_time()
        table = locator.locate(image)
        cpu.append(time.process_time() - start)
        xyz = np.column_stack([table["x_mm"], table["y_mm"], table["z_mm"]])
        matchings.append((all_particles.add(xyz, truth.xyz_mm), xyz, truth))
        seen.add(xyz, truth.xyz_mm, counted=locatable(truth.n_views))
    return all_particles, seen, matchings, float(np.median(cpu))


def header():
    """The column titles of the accuracy table."""
    return (f"{'config':<28} {'truth':>6} {'found':>6} {'located':>8} {'loc.(seen)':>10} {'ghosts':>7} "
            f"{'X95 mm':>7} {'Y95 mm':>7} {'Z95 mm':>7} {'cpu s':>6}")


def line(label, all_particles, seen, cpu_s):
    """One row of the accuracy table."""
    r = all_particles.row()
    return (f"{label:<28} {r['truth']:>6d} {r['detected']:>6d} {r['located']:>8.3f} {seen.located_fraction:>10.3f} "
            f"{r['ghosts']:>7.3f} {r['x95_mm']:>7.3f} {r['y95_mm']:>7.3f} {r['z95_mm']:>7.3f} {cpu_s:>6.2f}")


def by_depth(matchings):
    """Print located fraction and 95 % errors per bin of true virtual depth."""
    print(f"\n{'v (truth, type mean)':<22} {'truth':>6} {'located':>8} {'X95 mm':>7} {'Y95 mm':>7} {'Z95 mm':>7}")
    for (low, high), (n_truth, located, *hw) in zip(DEPTH_BINS, depth_rows(matchings)):
        print(f"{f'{low:.0f}-{high:.0f}':<22} {n_truth:>6d} {located:>8.3f} {hw[0]:>7.3f} {hw[1]:>7.3f} {hw[2]:>7.3f}")


FAMILY_COLUMNS = ("located", "ghosts", "x95_mm", "y95_mm", "z95_mm", "ms")


def _etc(**updates):
    """Factory of an `EtcLocator` with ``updates`` to the default `EtcConfig`."""
    return lambda calibration, white: EtcLocator(calibration, white, EtcConfig().with_updates(**updates))


def _correlation(calibration, white):
    """`CorrelationEtcLocator` with its defaults (the ETC detection, linked by cross-correlation)."""
    from plen_locate.refocus.etc_correlation import CorrelationEtcLocator
    return CorrelationEtcLocator(calibration, white)


def _refocus_raw(calibration, white):
    """`RawRefocusLocator` with its defaults (plen's own depth maps and total focus from the raw frame)."""
    from plen_locate.refocus.raw_depth import RawRefocusLocator
    return RawRefocusLocator(calibration, white)


#: method name -> factory(calibration, white) of a locator with ``locate(image) -> table``
FAMILY_METHODS = {
    "per_type": _etc(type_fit=TypeFit.PER_TYPE),
    "joint": _etc(type_fit=TypeFit.JOINT),
    "joint-ls2": _etc(type_fit=TypeFit.JOINT, large_spot_ratio=2.0),
    "joint-ls2-db": _etc(type_fit=TypeFit.JOINT, large_spot_ratio=2.0, deblend=True),
    "joint-ls2-zs1": _etc(type_fit=TypeFit.JOINT, large_spot_ratio=2.0, merge_z_sigmas=1.0),
    "joint-ls2-zs2": _etc(type_fit=TypeFit.JOINT, large_spot_ratio=2.0, merge_z_sigmas=2.0),
    "per_type-ls2": _etc(type_fit=TypeFit.PER_TYPE, large_spot_ratio=2.0),
    "etc-correlation": _correlation,
    "refocus-raw": _refocus_raw,
}


def family_frames(drawn, n_particles, n_frames, seed):
    """``n_frames`` (image, truth) pairs of one family camera, its particles in its own volume."""
    rng = np.random.default_rng(seed)
    preset = get_preset(drawn.preset)
    return [drawn.render(particles_in_view(drawn.camera, preset, n_particles, rng, volume_mm=drawn.volume_mm), rng,
                         frame_index=k) for k in range(n_frames)]


def depth_rows(matchings):
    """Per `DEPTH_BINS` bin of true (type-mean) virtual depth: (n truth, located fraction, X/Y/Z 95 % half-widths)."""
    out = []
    for low, high in DEPTH_BINS:
        n_truth = n_found = 0
        errors = [np.zeros((0, 3))]
        for matching, xyz, truth in matchings:
            v = np.nanmean(truth.virtual_depth, axis=1)
            in_bin = (v >= low) & (v < high)
            n_truth += int(in_bin.sum())
            found = in_bin[matching.truth]
            n_found += int(found.sum())
            errors.append(xyz[matching.detected[found]] - truth.xyz_mm[matching.truth[found]])
        errors = np.concatenate(errors)
        hw = np.percentile(np.abs(errors), 95, axis=0) if len(errors) else np.full(3, np.nan)
        out.append((n_truth, n_found / n_truth if n_truth else np.nan, *hw))
    return out


def print_depth_over_cameras(per_camera):
    """Median and worst over cameras, per depth bin, of the located fraction and the 95 % half-widths.

    ``per_camera``: one `depth_rows` list per camera. "worst" is taken per bin and column (lowest
    located, largest error), so one row may mix cameras; "n" is the truth count summed over cameras.
    """
    table = np.array(per_camera, dtype=float)  # (camera, bin, column)
    print(f"{'v (truth)':<10} {'n':>6} {'located med':>11} {'worst':>6} {'X95 med':>8} {'worst':>6} "
          f"{'Y95 med':>8} {'worst':>6} {'Z95 med':>8} {'worst':>6}")
    with np.errstate(all="ignore"):
        for b, (low, high) in enumerate(DEPTH_BINS):
            col = table[:, b, :]
            med = np.nanmedian(col, axis=0)
            located_worst = np.nanmin(col[:, 1])
            err_worst = np.nanmax(col[:, 2:], axis=0)
            label = f"{low:.0f}-{high:.0f}"
            print(f"{label:<10} {int(np.nansum(col[:, 0])):>6d} {med[1]:>11.3f} {located_worst:>6.3f} "
                  f"{med[2]:>8.3f} {err_worst[0]:>6.3f} {med[3]:>8.3f} {err_worst[1]:>6.3f} "
                  f"{med[4]:>8.3f} {err_worst[2]:>6.3f}")


#: depth half-axis, mm, of the loose match that asks "found in-plane, at whatever depth" (stage_losses)
LOOSE_Z_MM = 20.0
#: the stages of `stage_losses` also counted per bin of true virtual depth (its ``by_depth``)
BIN_STAGES = ("seen", "det_type", "det_any", "det_fine", "est_xy", "est_ok", "located")
STAGE_COLUMNS = ("seen", "det_type", "det_any", "det_fine", "est_xy", "est_ok", "m_depth", "m_drop", "m_close",
                 "located", "ghosts", "ghost_xy", "ghost_dup", "bias50", "bias95", "meas50", "meas95", "iso", "iso95",
                 "ovl95", "nf50", "nf95")
#: a view is isolated when the nearest other lit spot of its micro-image is this far (px) beyond both spots' edges
#: (edge: disc radius + 2 sigma; `isolated_views`)
ISOLATED_GAP_PX = 1.0


def stage_losses(locator, frames, matchings, spot_px=1.0, fine_px=0.3):
    """Where an ETC locator loses the true particles of ``frames`` (its last frame's internals, so one call per frame).

    Fractions of ALL true particles: ``seen`` >= 3 micro-images of one lens type see the centre
    (truth ``n_views``); ``det_type`` >= 3 of one type have a detected particle image within
    ``spot_px`` of the noise-free spot centroid; ``det_any`` >= 3 such images over all types;
    ``det_fine`` >= 3 images over all types detected within ``fine_px`` of the exact image of the
    particle centre (truth ``x_px``, ``y_px``: what grouping and triangulation need, their
    tolerances being 0.3-0.5 px);
    ``est_xy`` matched one to one by a pre-merge estimate (`EtcLocator.last_estimates`) within
    the in-plane tolerance and `LOOSE_Z_MM` in depth; ``est_ok`` the same inside the scoring
    ellipsoid (what a perfect merge could locate); ``located`` the final one-to-one match.
    ``m_depth`` / ``m_drop``: particles of ``est_ok`` not located, with / without a ghost matched
    to them in-plane (the merge kept a wrong depth / dropped or absorbed the estimate);
    ``m_close`` those of ``m_drop`` with another true particle inside the merge's same-particle
    ellipsoid (``merge_xy_mm``, ``merge_z_mm``): two particles the merge cannot tell apart.
    ``ghosts``: unmatched / located particles; ``ghost_xy``: the share of those ghosts matched
    one to one to a true particle in-plane within `LOOSE_Z_MM` (a depth error or a second
    estimate, not a phantom). Re-locates every frame (the
    locator keeps only its last frame's internals). Over the detected views (``det_any``'s) not
    cut by the aperture (truth ``cut``), px, median and 95th percentile: ``bias50/95``
    |noise-free centroid - exact image point| (the spot model's and vignetting's bias),
    ``meas50/95`` |detected - noise-free centroid| (noise, window, neighbours); ``iso`` the share of
    those views that are isolated (`isolated_views`), ``iso95`` and ``ovl95`` the 95th percentile of
    |detected - noise-free centroid| over the isolated and the overlapped ones; ``nf50/95`` are
    left NaN here (`noise_free_scatter` fills them). ``by_depth``:
    (bins, 1 + len(BIN_STAGES)) array per `DEPTH_BINS` bin, the number of true particles then
    the `BIN_STAGES` fractions.
    """
    from scipy.spatial import cKDTree
    sums = dict.fromkeys(STAGE_COLUMNS, 0.0)
    n_truth = n_ghosts = 0
    binned = np.zeros((len(DEPTH_BINS), 1 + len(BIN_STAGES)))
    offsets = [np.zeros((0, 3))]
    for (image, truth), (matching, _, _) in zip(frames, matchings):
        table = locator.locate(image)
        xyz = np.column_stack([table["x_mm"], table["y_mm"], table["z_mm"]])
        n = len(truth)
        n_truth += n
        mi = truth.micro_images.select(truth.micro_images.inside)
        spots = locator.last_images.xy_px
        hit = fine = np.zeros(len(mi), bool)
        if len(spots) and len(mi):
            tree = cKDTree(spots)
            distance, nearest = tree.query(mi.centroid_px, distance_upper_bound=spot_px)
            hit = np.isfinite(distance)
            exact = np.column_stack([mi.x_px, mi.y_px])
            whole = hit & ~mi.cut
            alone = isolated_views(truth.micro_images)[truth.micro_images.inside][whole]
            offsets.append(np.column_stack([np.hypot(*(mi.centroid_px[whole] - exact[whole]).T), distance[whole],
                                            alone]))
            fine = np.isfinite(tree.query(exact, distance_upper_bound=fine_px)[0])
        per_type = np.zeros((n, 3), np.int64)
        np.add.at(per_type, (mi.particle_index[hit], mi.lens_type[hit].astype(np.int64)), 1)
        n_fine = np.bincount(mi.particle_index[fine], minlength=n)
        sums["det_fine"] += int((n_fine >= 3).sum())
        sums["seen"] += int(locatable(truth.n_views).sum())
        sums["det_type"] += int((per_type >= 3).any(1).sum())
        sums["det_any"] += int((per_type.sum(1) >= 3).sum())
        estimates = locator.last_estimates.xyz_mm
        est_xy = _matched(estimates, truth.xyz_mm, LOOSE_Z_MM)
        est_ok = _matched(estimates, truth.xyz_mm, TOLERANCE_Z_MM)
        matched = np.zeros(n, bool)
        matched[matching.truth] = True
        ghost = np.setdiff1d(np.arange(len(xyz)), matching.detected)
        loose = match_to_truth(xyz[ghost], truth.xyz_mm, TOLERANCE_XY_MM, LOOSE_Z_MM)
        ghost_near = np.zeros(n, bool)
        ghost_near[loose.truth] = True
        sums["ghost_dup"] += int(matched[loose.truth].sum())
        sums["est_xy"] += int(est_xy.sum())
        sums["est_ok"] += int(est_ok.sum())
        sums["m_depth"] += int((est_ok & ~matched & ghost_near).sum())
        dropped = est_ok & ~matched & ~ghost_near
        sums["m_drop"] += int(dropped.sum())
        sums["m_close"] += int((dropped & _has_close_neighbour(truth.xyz_mm, locator.config)).sum())
        sums["ghost_xy"] += int(ghost_near.sum())
        sums["located"] += len(matching.truth)
        n_ghosts += len(ghost)
        flags = (locatable(truth.n_views), (per_type >= 3).any(1), per_type.sum(1) >= 3, n_fine >= 3, est_xy, est_ok,
                 matched)
        v = np.nanmean(truth.virtual_depth, axis=1)
        for b, (low, high) in enumerate(DEPTH_BINS):
            in_bin = (v >= low) & (v < high)
            binned[b] += [in_bin.sum()] + [(f & in_bin).sum() for f in flags]
    located = sums["located"]
    out = {c: sums[c] / n_truth for c in STAGE_COLUMNS[:10]}
    out["ghosts"] = n_ghosts / max(n_ghosts + located, 1)
    out["ghost_xy"] = sums["ghost_xy"] / n_ghosts if n_ghosts else float("nan")
    out["ghost_dup"] = sums["ghost_dup"] / n_ghosts if n_ghosts else float("nan")
    offsets = np.concatenate(offsets)
    quantiles = np.percentile(offsets, [50, 95], axis=0) if len(offsets) else np.full((2, 2), np.nan)
    out.update(bias50=quantiles[0, 0], bias95=quantiles[1, 0], meas50=quantiles[0, 1], meas95=quantiles[1, 1])
    alone = offsets[:, 2] > 0
    out["iso"] = float(alone.mean()) if len(offsets) else float("nan")
    for column, views in (("iso95", alone), ("ovl95", ~alone)):
        out[column] = float(np.percentile(offsets[views, 1], 95)) if views.any() else float("nan")
    out["nf50"] = out["nf95"] = float("nan")
    with np.errstate(all="ignore"):
        out["by_depth"] = np.column_stack([binned[:, 0], binned[:, 1:] / binned[:, :1]])
    return out


def isolated_views(micro_images):
    """Per row of ``micro_images`` (`MicroImages`): no other lit spot of the same micro-image (lens) comes within
    `ISOLATED_GAP_PX` of its edge (centre distance above both disc radii + 2 sigma + the gap)."""
    from scipy.spatial import cKDTree
    mi = micro_images
    extent = mi.spot_radius_px + 2.0 * mi.spot_sigma_px
    lit = np.isfinite(mi.centroid_px).all(axis=1) & (mi.flux_e > 0)
    alone = np.ones(len(mi), bool)
    rows = np.nonzero(lit)[0]
    if rows.size < 2:
        return alone
    reach = 2.0 * float(extent[rows].max()) + ISOLATED_GAP_PX
    pairs = cKDTree(mi.centroid_px[rows]).query_pairs(reach, output_type="ndarray")
    i, j = rows[pairs[:, 0]], rows[pairs[:, 1]]
    close = ((mi.lens_ij[i] == mi.lens_ij[j]).all(axis=1)
             & (np.hypot(*(mi.centroid_px[i] - mi.centroid_px[j]).T) <= extent[i] + extent[j] + ISOLATED_GAP_PX))
    alone[i[close]] = False
    alone[j[close]] = False
    return alone


def noise_free_frames(drawn, frames):
    """The particles of ``frames`` rendered again by ``drawn`` (a family camera) without shot or read noise."""
    import dataclasses
    quiet = dataclasses.replace(drawn, sensor=dataclasses.replace(drawn.sensor, shot_noise=False, read_noise_e=0.0))
    return [quiet.render(Particles(truth.particle_id, truth.xyz_mm, truth.diameter_mm), np.random.default_rng(0),
                         frame_index=truth.frame_index) for _, truth in frames]


def noise_free_scatter(locator, drawn, frames, stages):
    """``stages`` (`stage_losses`) with ``nf50/95``: |detected - noise-free centroid| of the same particles rendered
    without noise (`noise_free_frames`): what remains is the window's and the neighbours' share, not noise's."""
    quiet = noise_free_frames(drawn, frames)
    _, _, matchings, _ = score(locator, quiet)
    again = stage_losses(locator, quiet, matchings)
    return dict(stages, nf50=again["meas50"], nf95=again["meas95"])


class TruthFedLocator:
    """An `EtcLocator` whose particle images come from the truth of the frame being located (``--ceiling``).

    ``frames``: the (image, truth) pairs it will be asked to locate (looked up by the image object);
    subclasses give `images`, the particle images of a frame from its locator's measured ones and its truth.
    """

    def __init__(self, locator, frames):
        self.locator = locator
        self.config = locator.config
        self._truth = {id(image): truth for image, truth in frames}
        self._current = None
        measured = locator.particle_images
        locator.particle_images = lambda frame: self.images(measured, frame, self._current)

    def images(self, measured, frame, truth):
        raise NotImplementedError

    def locate(self, image):
        """The locator's table of ``image`` (one of ``frames``) from the particle images `images` gives."""
        self._current = self._truth[id(image)]
        return self.locator.locate(image)


class CentroidCeiling(TruthFedLocator):
    """Particle images moved onto the true spot nearest each (within 1 px of its noise-free centroid; the others
    stay): what a perfect centroid of the same detections would give.

    ``target``: ``"centroid"``, the spot's noise-free intensity centroid (rows ``+ceil``: it keeps the
    bias of the spot model, vignetting and the aperture cut), or ``"exact"``, the exact image of the
    particle centre (truth ``x_px``, ``y_px``; rows ``+exact``: what is left is detection, grouping
    and the merge, the 2D positions being perfect).
    """

    TARGETS = ("centroid", "exact")

    def __init__(self, locator, frames, target: str = "centroid"):
        if target not in self.TARGETS:
            raise ValueError(f"CentroidCeiling: target {target!r}, not one of {self.TARGETS}")
        self.target = target
        super().__init__(locator, frames)

    def images(self, measured, frame, truth):
        from scipy.spatial import cKDTree

        from plen_locate.etc.locator import ParticleImages
        images = measured(frame)
        mi = truth.micro_images
        lit = np.isfinite(mi.centroid_px).all(axis=1)
        spots = mi.centroid_px[lit]
        targets = spots if self.target == "centroid" else np.column_stack([mi.x_px, mi.y_px])[lit]
        xy = images.xy_px.copy()
        if len(xy) and len(spots):
            distance, nearest = cKDTree(spots).query(xy, distance_upper_bound=1.0)
            near = np.isfinite(distance)
            xy[near] = targets[nearest[near]]
        return ParticleImages(xy, images.mass, images.lens, images.cut)


class DetectionOracle(TruthFedLocator):
    """Particle images that are the true ones, at the exact images of the particle centres: every micro-image whose
    usable part holds the centre's image and at least ``min_visible`` of the spot's light (rows ``+oracle``): the
    3D stages' own ceiling, perfect detection and centroids.

    The images' mass is the spot's flux over 1e4 e (only its order matters to the 3D stages), their ``cut`` the
    truth's.
    """

    def __init__(self, locator, frames, min_visible: float = 0.5):
        self.min_visible = float(min_visible)
        super().__init__(locator, frames)

    def images(self, measured, frame, truth):
        from plen_locate.etc.locator import ParticleImages
        locator = self.locator
        graph = locator.graph
        mi = truth.micro_images
        lens = graph.index_of(mi.lens_ij)
        exact = np.column_stack([mi.x_px, mi.y_px])
        from_centre = np.hypot(*(exact - graph.centres_px[np.maximum(lens, 0)]).T)
        keep = (mi.inside & (lens >= 0) & (mi.visible_fraction >= self.min_visible)
                & (from_centre <= locator.usable_radius_px))
        locator.last_counts["peaks"] = int(keep.sum())  # what `locate`'s density check reads
        return ParticleImages(exact[keep], mi.flux_e[keep] / 1e4, lens[keep], mi.cut[keep])


#: the ``--ceiling`` rows: (`CentroidCeiling` target, method suffix, what the row is)
CEILINGS = (("centroid", "+ceil", "images on their noise-free spot centroids"),
            ("exact", "+exact", "images on the exact images of the particle centres"),
            ("oracle", "+oracle", "every true image, exact: the 3D stages' ceiling"))


def plane_losses(matchings):
    """For any method, from its final table only: found in-plane at any depth, and located, as fractions of all.

    ``found_xy``: true particles matched one to one within the in-plane tolerance and `LOOSE_Z_MM`
    in depth (2D detection and association worked); ``located`` the scoring match (the depth too).
    ``by_depth``: per `DEPTH_BINS` bin, [n true, found_xy, located].
    """
    n_truth = n_xy = n_located = 0
    binned = np.zeros((len(DEPTH_BINS), 3))
    for matching, xyz, truth in matchings:
        found_xy = _matched(xyz, truth.xyz_mm, LOOSE_Z_MM)
        located = np.zeros(len(truth), bool)
        located[matching.truth] = True
        n_truth += len(truth)
        n_xy += int(found_xy.sum())
        n_located += int(located.sum())
        v = np.nanmean(truth.virtual_depth, axis=1)
        for b, (low, high) in enumerate(DEPTH_BINS):
            in_bin = (v >= low) & (v < high)
            binned[b] += [in_bin.sum(), (found_xy & in_bin).sum(), (located & in_bin).sum()]
    with np.errstate(all="ignore"):
        by_depth = np.column_stack([binned[:, 0], binned[:, 1:] / binned[:, :1]])
    return {"found_xy": n_xy / n_truth, "located": n_located / n_truth, "by_depth": by_depth}


#: `depth_uncertainty` columns: Spearman rank correlations with each pre-merge estimate's true |dz|, and AUCs
DEPTH_SIGMA_COLUMNS = ("n_est", "rho_sig", "rho_res", "rho_nv", "rho_sup", "bad", "auc_bad", "drop5_bad", "pairs",
                       "same", "auc_dz", "auc_dzs", "keep_sup", "keep_sig")


def depth_uncertainty(locator, frames):
    """Does each joint estimate's own depth uncertainty (`joint.depth_sigma_mm`) predict its true depth error?

    Per pre-merge estimate (`EtcLocator.last_estimates`, `EtcLocator.depth_sigma_mm`) the nearest
    true particle in-plane is its particle; ``rho_*``: Spearman correlation of |z - z_true| with the
    uncertainty, the RMS residual, 1 / sqrt(views) and 1 - support; ``bad``: the share of estimates
    outside the scoring depth (`TOLERANCE_Z_MM`), ``auc_bad`` how well the uncertainty ranks them
    above the rest, ``drop5_bad`` the share of bad ones among the 5 % most uncertain (what a
    cut there would drop: a ghost filter). Pairs of estimates within
    ``merge_xy_mm`` in-plane and `LOOSE_Z_MM` in depth (``pairs``; ``same``: the share of one
    particle): ``auc_dz`` / ``auc_dzs``, how well |dz| / (|dz| over the pair's combined
    uncertainty) tells pairs of two particles (larger) from pairs of one: what the merge ellipsoid
    decides. Pairs of one particle inside the merge ellipsoid, one within the scoring depth and the
    other not: ``keep_sup`` / ``keep_sig``, the share where the higher support (the merge's rule) /
    the lower uncertainty picks the right one. Re-locates every frame.
    """
    from scipy.spatial import cKDTree
    from scipy.stats import mannwhitneyu, spearmanr

    cfg = locator.config
    per_estimate, pairs, decisive = [], [], []
    for image, truth in frames:
        locator.locate(image)
        e = locator.last_estimates
        sigma = locator.depth_sigma_mm(e)
        if len(e) < 2:
            continue
        _, particle = cKDTree(truth.xyz_mm[:, :2]).query(e.xyz_mm[:, :2])
        error = np.abs(e.xyz_mm[:, 2] - truth.xyz_mm[particle, 2])
        per_estimate.append(np.column_stack([error, sigma, e.residual_px, 1 / np.sqrt(e.n_views), 1 - e.support]))
        ij = cKDTree(e.xyz_mm / np.array([cfg.merge_xy_mm, cfg.merge_xy_mm, LOOSE_Z_MM])).query_pairs(
            1.0, output_type="ndarray")
        i, j = ij[:, 0], ij[:, 1]
        dz = np.abs(e.xyz_mm[i, 2] - e.xyz_mm[j, 2])
        same = particle[i] == particle[j]
        pairs.append(np.column_stack([dz, dz / np.hypot(sigma[i], sigma[j]), same]))
        one = same & (dz < cfg.merge_z_mm) & ((error[i] < TOLERANCE_Z_MM) != (error[j] < TOLERANCE_Z_MM))
        i_right = error[i[one]] < error[j[one]]
        by_support = np.lexsort((e.n_views, e.support))  # the merge's priority, ascending
        rank = np.empty(len(e), np.int64)
        rank[by_support] = np.arange(len(e))
        decisive.append(np.column_stack([(rank[i[one]] > rank[j[one]]) == i_right,
                                         (sigma[i[one]] < sigma[j[one]]) == i_right]))
    est, pair, pick = np.concatenate(per_estimate), np.concatenate(pairs), np.concatenate(decisive)
    out = {"n_est": len(est), "pairs": len(pair), "same": float(pair[:, 2].mean()) if len(pair) else np.nan}
    for column, k in (("rho_sig", 1), ("rho_res", 2), ("rho_nv", 3), ("rho_sup", 4)):
        out[column] = float(spearmanr(est[:, k], est[:, 0]).correlation)
    two = pair[:, 2] == 0
    for column, k in (("auc_dz", 0), ("auc_dzs", 1)):
        auc = mannwhitneyu(pair[two, k], pair[~two, k]).statistic / max(two.sum() * (~two).sum(), 1)
        out[column] = float(auc) if two.any() and (~two).any() else np.nan
    bad = est[:, 0] > TOLERANCE_Z_MM
    out["bad"] = float(bad.mean())
    out["auc_bad"] = (float(mannwhitneyu(est[bad, 1], est[~bad, 1]).statistic / (bad.sum() * (~bad).sum()))
                      if bad.any() and (~bad).any() else np.nan)
    out["drop5_bad"] = float(bad[est[:, 1] > np.quantile(est[:, 1], 0.95)].mean())
    out["keep_sup"], out["keep_sig"] = (pick.mean(0) if len(pick) else (np.nan, np.nan))
    return out


def _has_close_neighbour(truth_xyz_mm, config):
    """Per true particle: another one inside the merge's same-particle ellipsoid (``merge_xy_mm``, ``merge_z_mm``)."""
    from scipy.spatial import cKDTree
    scaled = truth_xyz_mm / np.array([config.merge_xy_mm, config.merge_xy_mm, config.merge_z_mm])
    counts = np.array([len(k) for k in cKDTree(scaled).query_ball_point(scaled, 1.0)])
    return counts > 1


def _matched(xyz_mm, truth_xyz_mm, tolerance_z_mm):
    """Per true particle: matched one to one by a row of ``xyz_mm`` (in-plane tolerance, ``tolerance_z_mm`` deep)."""
    out = np.zeros(len(truth_xyz_mm), bool)
    out[match_to_truth(xyz_mm, truth_xyz_mm, TOLERANCE_XY_MM, tolerance_z_mm).truth] = True
    return out


def score_row(rows, depth, seed, n, label, locator, frames, note):
    """Score ``locator`` on one camera's ``frames`` as method ``label``: its row (and its `depth_rows`) into
    ``rows`` and ``depth`` under (``n``, ``label``), printed with ``note``; the matchings."""
    all_particles, _, matchings, cpu = score(locator, frames)
    r = dict(all_particles.row(), ms=1e3 * cpu)
    rows.setdefault((n, label), []).append(r)
    depth.setdefault((n, label), []).append(depth_rows(matchings))
    print(f"{seed:<8d} {n:>7d} {label:<15} {r['truth']:>6d} {r['detected']:>6d} {r['located']:>8.3f} "
          f"{r['ghosts']:>7.3f} {r['x95_mm']:>7.3f} {r['y95_mm']:>7.3f} {r['z95_mm']:>7.3f} {r['ms']:>6.0f}  {note}",
          flush=True)
    return matchings


def family_main(args):
    """The chosen methods over the first ``args.cameras`` cameras of the family: per camera, median, worst."""
    from plen_driver.synth.family import camera_family, draw_camera
    from plen_locate.mla_calibration import average_white

    methods = tuple(args.methods)
    rows = {}  # (density, method) -> list of row dicts, one per camera
    depth = {}  # (density, method) -> list of depth_rows, one per camera
    stages = {}  # (density, method) -> list of (camera seed, stage_losses)
    planes = {}  # (density, method) -> list of (camera seed, plane_losses), methods without ETC internals
    sigmas = {}  # (density, method) -> list of (camera seed, depth_uncertainty), joint ETC methods
    print(f"bench_etc_accuracy over the family: {args.cameras} camera(s) from seed {args.first_camera}, "
          f"{args.frames} frame(s) per density, tolerance {TOLERANCE_XY_MM} mm / {TOLERANCE_Z_MM} mm")
    print(f"{'camera':<8} {'density':>7} {'method':<15} {'truth':>6} {'found':>6} {'located':>8} {'ghosts':>7} "
          f"{'X95 mm':>7} {'Y95 mm':>7} {'Z95 mm':>7} {'ms':>6}  camera")
    cameras = camera_family(args.cameras, first_seed=args.first_camera)
    if args.psf:  # one drawn property changed on every camera (the spot model; issue #15's probe)
        cameras = [draw_camera(drawn.seed, drawn.preset, psf=args.psf) for drawn in cameras]
    for drawn in cameras:
        white = average_white(drawn.render_white(np.random.default_rng([drawn.seed, 1])))
        locators = {m: FAMILY_METHODS[m](drawn.calibration, white) for m in methods}
        for n in args.densities:
            frames = family_frames(drawn, n, args.frames, args.seed + n + 7919 * drawn.seed)
            for m in methods:
                matchings = score_row(rows, depth, drawn.seed, n, m, locators[m], frames, drawn.describe())
                if args.stages and isinstance(locators[m], EtcLocator):
                    losses = stage_losses(locators[m], frames, matchings)
                    if args.noise_free:
                        losses = noise_free_scatter(locators[m], drawn, frames, losses)
                    stages.setdefault((n, m), []).append((drawn.seed, losses))
                elif args.stages:
                    planes.setdefault((n, m), []).append((drawn.seed, plane_losses(matchings)))
                if args.depth_uncertainty and getattr(locators[m], "joint_optics", None) is not None:
                    sigmas.setdefault((n, m), []).append((drawn.seed, depth_uncertainty(locators[m], frames)))
                if args.ceiling and isinstance(locators[m], EtcLocator):
                    for target, suffix, what in CEILINGS:
                        fresh = FAMILY_METHODS[m](drawn.calibration, white)
                        ceiling = (DetectionOracle(fresh, frames) if target == "oracle"
                                   else CentroidCeiling(fresh, frames, target))
                        score_row(rows, depth, drawn.seed, n, m + suffix, ceiling, frames, f"({what})")
    print(f"\n{'density':>7} {'method':<15} {'over':<7} " + " ".join(f"{c:>8}" for c in FAMILY_COLUMNS))
    for (n, m), values in rows.items():
        table = {c: np.array([float(v[c]) for v in values]) for c in FAMILY_COLUMNS}
        worst = {c: (table[c].min() if c == "located" else table[c].max()) for c in FAMILY_COLUMNS}
        for label, row in (("median", {c: np.median(table[c]) for c in FAMILY_COLUMNS}), ("worst", worst)):
            print(f"{n:>7d} {m:<15} {label:<7} " + " ".join(f"{row[c]:>8.3f}" for c in FAMILY_COLUMNS))
    for (n, m), per_camera in depth.items():
        print(f"\n{n} particles/frame, {m}, by true virtual depth, over {len(per_camera)} camera(s):")
        print_depth_over_cameras(per_camera)
    for (n, m), per_camera in stages.items():
        print(f"\n{n} particles/frame, {m}: stage losses against ground truth, fractions of all particles "
              f"(see stage_losses):")
        print(f"{'camera':<8} " + " ".join(f"{c:>8}" for c in STAGE_COLUMNS))
        for seed, s in per_camera:
            print(f"{seed:<8d} " + " ".join(f"{s[c]:>8.3f}" for c in STAGE_COLUMNS))
        print_worst_by_depth(per_camera, BIN_STAGES)
    for (n, m), per_camera in sigmas.items():
        print(f"\n{n} particles/frame, {m}: the estimates' own depth uncertainty against ground truth "
              f"(see depth_uncertainty):")
        print(f"{'camera':<8} " + " ".join(f"{c:>8}" for c in DEPTH_SIGMA_COLUMNS))
        for seed, s in per_camera:
            print(f"{seed:<8d} " + " ".join(f"{s[c]:>8.3f}" if isinstance(s[c], float) else f"{s[c]:>8d}"
                                           for c in DEPTH_SIGMA_COLUMNS))
    for (n, m), per_camera in planes.items():
        print(f"\n{n} particles/frame, {m}: found in-plane (any depth within {LOOSE_Z_MM:.0f} mm) and located, "
              f"fractions of all particles (see plane_losses):")
        print(f"{'camera':<8} {'found_xy':>8} {'located':>8}")
        for seed, s in per_camera:
            print(f"{seed:<8d} {s['found_xy']:>8.3f} {s['located']:>8.3f}")
        print_worst_by_depth(per_camera, ("found_xy", "located"))


def print_worst_by_depth(per_camera, columns):
    """The ``by_depth`` table of the camera with the lowest located fraction: n, then ``columns``."""
    seed, worst = min(per_camera, key=lambda item: item[1]["located"])
    print(f"worst camera ({seed}) by true virtual depth:")
    print(f"{'v (truth)':<10} {'n':>6} " + " ".join(f"{c:>8}" for c in columns))
    for (low, high), row in zip(DEPTH_BINS, worst["by_depth"]):
        label = f"{low:.0f}-{high:.0f}"
        print(f"{label:<10} {int(row[0]):>6d} " + " ".join(f"{x:>8.3f}" for x in row[1:]))


def fits_main(args):
    """Each `TypeFit` on the preset's camera: a row per density, the by-depth table at 1000 for each."""
    camera, preset = camera_and_preset()
    white = camera.render_white(np.random.default_rng(args.seed), level=0.7)
    locators = {fit: EtcLocator(preset.calibration, white, EtcConfig(type_fit=fit)) for fit in TypeFit}
    print(f"bench_etc_accuracy --fits-only: macro_f2.4, {args.frames} frame(s) per density")
    print(header())
    depth = {}
    for n in args.densities:
        frames = render_frames(camera, preset, n, args.frames, args.seed + n)
        for fit, locator in locators.items():
            all_particles, seen, matchings, cpu = score(locator, frames)
            print(line(f"{n}/frame fit {fit.value}", all_particles, seen, cpu), flush=True)
            if n == 1000:
                depth[fit] = matchings
    for fit, matchings in depth.items():
        print(f"\n1000 particles/frame, fit {fit.value}:", end="")
        by_depth(matchings)


def main(argv=None):
    """Run the benchmark and print its tables."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--densities", type=int, nargs="+", default=[250, 1000, 4000])
    parser.add_argument("--frames", type=int, default=2, help="frames per density")
    parser.add_argument("--seed", type=int, default=2024)
    parser.add_argument("--cameras", type=int, default=0,
                        help="cameras of the family (plen_driver.synth.family) to run over; 0: the preset's camera")
    parser.add_argument("--first-camera", type=int, default=0, help="seed of the family's first camera")
    parser.add_argument("--methods", nargs="+", choices=tuple(FAMILY_METHODS), default=["per_type", "joint"],
                        help="with --cameras: the locators to score (joint-ls2: type_fit joint, large_spot_ratio 2)")
    parser.add_argument("--stages", action="store_true",
                        help="with --cameras: per camera, where each ETC method loses the particles (ground truth)")
    parser.add_argument("--noise-free", action="store_true",
                        help="with --stages: also the centroid scatter on the same particles rendered without noise "
                             "(nf50, nf95)")
    parser.add_argument("--ceiling", action="store_true",
                        help="with --cameras: each ETC method again with its particle images moved onto their true "
                             "spots' noise-free centroids (rows '+ceil': what a perfect centroid would give)")
    parser.add_argument("--depth-uncertainty", action="store_true",
                        help="with --cameras: per camera, whether the joint estimates' own depth uncertainty "
                             "predicts their true depth error and the merge's decisions (depth_uncertainty)")
    parser.add_argument("--psf", choices=PSF_MODELS, default=None,
                        help="with --cameras: every camera drawn with this spot model instead of its own")
    parser.add_argument("--fits-only", action="store_true",
                        help="only the TypeFit comparison: a row per density and fit, by depth at 1000 for each fit")
    args = parser.parse_args(argv)
    if args.cameras > 0:
        family_main(args)
        return
    if args.fits_only:
        fits_main(args)
        return
    camera, preset = camera_and_preset()
    white = camera.render_white(np.random.default_rng(args.seed), level=0.7)
    calibration = preset.calibration
    default = EtcConfig()
    print(f"bench_etc_accuracy: macro_f2.4, focus depths {np.round(preset.best_focus_virtual_depth, 2).tolist()}, "
          f"{args.frames} frame(s) per density, tolerance {TOLERANCE_XY_MM} mm / {TOLERANCE_Z_MM} mm")
    print(header())
    frames_by_density = {}
    locator = EtcLocator(calibration, white, default)
    for n in args.densities:
        frames = render_frames(camera, preset, n, args.frames, args.seed + n)
        frames_by_density[n] = frames
        all_particles, seen, matchings, cpu = score(locator, frames)
        print(line(f"{n} particles/frame", all_particles, seen, cpu))
    if 1000 in frames_by_density:
        frames = frames_by_density[1000]
        for title, name, label, choices in CHOICE_SWEEPS:
            print(f"\n1000 particles/frame, {title}:")
            print(header())
            for choice in choices:
                config = default.with_updates(**{name: choice})
                all_particles, seen, matchings, cpu = score(EtcLocator(calibration, white, config), frames)
                marker = " (default)" if choice is getattr(default, name) else ""
                print(line(f"{label} {choice.value}{marker}", all_particles, seen, cpu))
        print("\n1000 particles/frame, thesis-like settings vs default:")
        print(header())
        thesis = default.with_updates(border_mode=BorderMode.OFF, completion=False, robust_iterations=0,
                                      outlier_residual_px=10.0, error_filter_epsilon=1.5, peak_threshold=0.02,
                                      background_half_width_px=5, centroid_radius_px=2.5,
                                      centroid_refine_iterations=0, peak_half_width_px=3, min_support=0.0,
                                      disparity_tolerance_px=0.0)
        for label, config in (("thesis-like (3.3, eq. 18)", thesis), ("default", default)):
            all_particles, seen, matchings, cpu = score(EtcLocator(calibration, white, config), frames)
            print(line(label, all_particles, seen, cpu))
        _, _, matchings, _ = score(locator, frames)
        by_depth(matchings)


if __name__ == "__main__":
    main()
