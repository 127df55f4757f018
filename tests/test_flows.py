"""Synthetic flows: identity, determinism, integration accuracy, and the analytic fields themselves."""
from __future__ import annotations

import numpy as np
import pytest

from plen_driver.synth.flows import (
    FLOW_NAMES,
    DropletFlow,
    FixedFieldFlow,
    VortexRingFlow,
    hadamard_rybczynski_velocity,
    make_flow,
    vortex_ring_velocity,
)
from plen_locate.presets import get_preset

SMALL_VOLUME = ((-3.0, 3.0), (-3.0, 3.0), (150.0, 152.0))


def divergence(field, points: np.ndarray, h: float = 1e-5) -> np.ndarray:
    total = np.zeros(points.shape[0])
    for axis in range(3):
        step = np.zeros(3)
        step[axis] = h
        total += (field(points + step)[:, axis] - field(points - step)[:, axis]) / (2 * h)
    return total


def test_hadamard_rybczynski_surface_velocity_is_tangential_and_far_field_uniform():
    rng = np.random.default_rng(0)
    a, speed = 1.5, 0.02
    directions = rng.standard_normal((200, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    for lam in (0.0, 0.04, 1.0, 30.0, np.inf):
        surface = hadamard_rybczynski_velocity(a * directions, a, speed, lam)
        assert np.max(np.abs(np.einsum("ij,ij->i", surface, directions))) < 1e-15
        # inner and outer solutions agree on the surface (continuous velocity)
        inside = hadamard_rybczynski_velocity((a - 1e-9) * directions, a, speed, lam)
        outside = hadamard_rybczynski_velocity((a + 1e-9) * directions, a, speed, lam)
        np.testing.assert_allclose(inside, outside, atol=1e-10)
        # tangential surface speed U sin(theta) / (2 (1 + lambda)); no slip for a rigid sphere
        sin = np.sqrt(1 - directions[:, 0] ** 2)
        expected = 0.0 if np.isinf(lam) else speed / (2 * (1 + lam))
        np.testing.assert_allclose(np.linalg.norm(surface, axis=1), expected * sin, atol=1e-15)
        far = hadamard_rybczynski_velocity(1e4 * a * directions, a, speed, lam)
        assert np.max(np.linalg.norm(far - [speed, 0, 0], axis=1)) < 2e-4 * speed
        # Stokes flow is incompressible inside and outside
        points = np.vstack([0.5 * a * directions[:20], 2.0 * a * directions[:20]])
        div = divergence(lambda p: hadamard_rybczynski_velocity(p, a, speed, lam), points)
        assert np.max(np.abs(div)) < 1e-8 * speed / a


def test_vortex_ring_field_is_solenoidal_and_matches_closed_forms():
    radius, core, gamma = 12.0, 3.0, 10.0
    centre = np.array([1.0, -2.0, 500.0])
    rng = np.random.default_rng(1)
    points = centre + rng.uniform(-25, 25, (50, 3))
    div = divergence(lambda p: vortex_ring_velocity(p, centre, radius, core, gamma), points)
    assert np.max(np.abs(div)) < 1e-8
    # on the axis: u_x = Gamma R^2 / (2 (R^2 + x^2 + a^2)^(3/2)) for the regularised kernel
    axial = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [-9.0, 0.0, 0.0]])
    u = vortex_ring_velocity(centre + axial, centre, radius, core, gamma)
    expected = gamma * radius**2 / (2 * (radius**2 + axial[:, 0] ** 2 + core**2) ** 1.5)
    np.testing.assert_allclose(u[:, 0], expected, rtol=1e-12)
    assert np.all(u[:, 1:] == 0.0)
    # thin ring: self-induced speed -> Gamma / (4 pi R) (ln(8 R / a) - 1) for the Rosenhead-Moore kernel
    thin = VortexRingFlow(((-50, 50), (-50, 50), (450, 550)), n_particles=0, ring_radius_mm=12.0,
                          core_radius_mm=0.12, circulation_mm2_per_frame=gamma, n_nodes=4096)
    asymptotic = gamma / (4 * np.pi * 12.0) * (np.log(8 * 12.0 / 0.12) - 1.0)
    assert thin.ring_speed(0.0) == pytest.approx(asymptotic, rel=0.01)
    # axisymmetric: rotating a point about the axis rotates its velocity
    p = np.array([[3.0, 7.0, 2.0]])
    angle = 0.7
    rotation = np.array([[1, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]])
    u0 = vortex_ring_velocity(p, np.zeros(3), radius, core, gamma)
    u1 = vortex_ring_velocity(p @ rotation.T, np.zeros(3), radius, core, gamma)
    np.testing.assert_allclose(u1, u0 @ rotation.T, atol=1e-14)


@pytest.mark.parametrize("flow_class, options", [(VortexRingFlow, {"translation_fraction": 0.02}), (DropletFlow, {})])
def test_identity_is_kept_and_never_reused(flow_class, options):
    flow = flow_class(SMALL_VOLUME, n_particles=300, seed=4, **options)
    seen_last: dict[int, int] = {}
    gone: set[int] = set()
    largest = -1
    previous = set()
    reseeded = 0
    for k in range(60):
        ids, xyz = flow.positions(k)
        assert ids.size == 300 and np.unique(ids).size == 300
        assert np.all((xyz >= np.array(SMALL_VOLUME)[:, 0]) & (xyz <= np.array(SMALL_VOLUME)[:, 1]))
        current = set(ids.tolist())
        assert not (current & gone)  # an id that left never comes back
        new = current - previous
        if k:
            assert all(i > largest for i in new)  # new particles get new, larger ids
            reseeded += len(new)
        gone |= previous - current
        largest = max(largest, int(ids.max()))
        previous = current
        for i in ids:
            seen_last[int(i)] = k
    assert reseeded > 0


@pytest.mark.parametrize("flow_class", [VortexRingFlow, DropletFlow])
def test_velocities_match_finite_differences_of_positions(flow_class):
    volume = ((-30, 30), (-30, 30), (820, 880)) if flow_class is VortexRingFlow else SMALL_VOLUME
    flow = flow_class(volume, n_particles=400, seed=2)
    for k in (5, 20):
        ids0, x0 = flow.positions(k - 1)
        ids1, _ = flow.positions(k)
        ids2, x2 = flow.positions(k + 1)
        _, u = flow.velocity(k)
        same = (ids0 == ids1) & (ids1 == ids2)  # re-seeding replaces in place
        assert same.sum() > 300
        central = (x2[same] - x0[same]) / 2.0
        speed = np.linalg.norm(u[same], axis=1)
        assert np.median(speed) > 0
        error = np.linalg.norm(central - u[same], axis=1)
        # central differences err by |d3x/dt3| / 6 per frame^2: small against the speed
        assert np.percentile(error / np.maximum(speed, 1e-12), 95) < 0.02


def test_rk4_converges_and_frames_are_reproducible():
    volume = ((-30, 30), (-30, 30), (820, 880))
    coarse = VortexRingFlow(volume, n_particles=200, seed=8, substeps=2)
    fine = VortexRingFlow(volume, n_particles=200, seed=8, substeps=16)
    ids_c, x_c = coarse.positions(30)
    ids_f, x_f = fine.positions(30)
    same = ids_c == ids_f
    assert same.mean() > 0.9
    assert np.max(np.linalg.norm(x_c[same] - x_f[same], axis=1)) < 1e-4  # mm after 30 frames
    # random access, a second instance and a recomputation after eviction all agree
    again = VortexRingFlow(volume, n_particles=200, seed=8, substeps=2, history=8)
    ids_a, x_a = again.positions(30)
    np.testing.assert_array_equal(ids_a, ids_c)
    np.testing.assert_array_equal(x_a, x_c)
    ids_early, x_early = again.positions(3)  # evicted from the 8-frame history: recomputed from frame 0
    ids_ref, x_ref = coarse.positions(3)
    np.testing.assert_array_equal(ids_early, ids_ref)
    np.testing.assert_array_equal(x_early, x_ref)
    np.testing.assert_array_equal(again.diameter_mm(ids_a), coarse.diameter_mm(ids_c))
    other = VortexRingFlow(volume, n_particles=200, seed=9, substeps=2)
    assert not np.array_equal(other.positions(0)[1], coarse.positions(0)[1])
    with pytest.raises(ValueError, match="frame_index"):
        coarse.positions(-1)


def test_fixed_field_target_steps_rigidly():
    preset = get_preset("macro_f2.4")
    for name, step in (("fixed_field_y", (0.0, 0.5, 0.0)), ("fixed_field_z", (0.0, 0.0, -0.1))):
        flow = make_flow(name, preset.volume_mm, n_frames=101)
        assert isinstance(flow, FixedFieldFlow)
        ids0, x0 = flow.positions(0)
        ids7, x7 = flow.positions(7)
        np.testing.assert_array_equal(ids0, ids7)
        np.testing.assert_allclose(x7 - x0, np.broadcast_to(7 * np.array(step), x0.shape), atol=1e-12)
        _, u = flow.velocity(7)
        np.testing.assert_allclose(u, np.broadcast_to(step, u.shape))
        assert flow.spacing_mm == pytest.approx(5.927, abs=1e-3)
        assert np.all(flow.diameter_mm(ids0) == pytest.approx(5.927 / 20, abs=1e-4))
        # the target fills the 60 mm view over the whole run
        for k in (0, 100):
            _, x = flow.positions(k)
            for axis in (0, 1):
                assert x[:, axis].min() <= preset.volume_mm[axis][0] and x[:, axis].max() >= preset.volume_mm[axis][1]
        # nearest-neighbour distance is the dot pitch
        d = np.linalg.norm(x0[:, None, :2] - x0[None, :, :2], axis=2) + np.eye(len(x0)) * 1e9
        assert np.allclose(d.min(axis=1), flow.spacing_mm)


def test_droplet_moves_against_gravity_and_drags_its_neighbours():
    flow = DropletFlow(SMALL_VOLUME, n_particles=2000, seed=3, rise_speed_mm_per_frame=0.03,
                       start_centre_mm=(0.0, 0.0, 151.0), droplet_radius_mm=1.0, viscosity_ratio=1.0)
    assert flow.centre_mm(10)[0] == pytest.approx(-0.3)
    ids, xyz = flow.positions(0)
    _, u = flow.velocity(0)
    r = np.linalg.norm(xyz - flow.centre_mm(0), axis=1)
    inside = r < 0.9
    # inside: the droplet's own motion (-x) plus its internal circulation, mean over the sphere ~ -U
    assert np.mean(u[inside, 0]) == pytest.approx(-0.03, rel=0.15)
    # the disturbance decays away from the droplet (Stokes: like a/r); near it fluid is dragged along -x
    shells = [np.median(np.linalg.norm(u[(r > lo) & (r < hi)], axis=1))
              for lo, hi in ((1.1, 1.5), (1.5, 2.0), (2.0, 3.0))]
    assert shells[0] > shells[1] > shells[2] and shells[2] < 0.6 * 0.03
    assert np.mean(u[(r > 1.0) & (r < 1.3) & (np.abs(xyz[:, 0] - flow.centre_mm(0)[0]) < 0.3), 0]) < -0.005


@pytest.mark.parametrize("preset_name", ["macro_f2.4", "micro_f26", "vortex"])
def test_every_flow_fits_every_preset_volume(preset_name):
    preset = get_preset(preset_name)
    for name in FLOW_NAMES:
        flow = make_flow(name, preset.volume_mm, n_particles=100, seed=1, n_frames=20,
                         particle_diameters_mm=preset.particle_diameters_mm)
        ids, xyz = flow.positions(3)
        assert ids.size > 0 and np.all(np.isfinite(xyz))
        # particles in the volume (the fixed-field target is larger than the view by design)
        inside = np.all((xyz >= np.array(preset.volume_mm)[:, 0] - 1e-9)
                        & (xyz <= np.array(preset.volume_mm)[:, 1] + 1e-9), axis=1)
        assert inside.mean() > (0.2 if name.startswith("fixed") else 0.999)
        d = flow.diameter_mm(ids)
        assert np.all((d >= min(preset.particle_diameters_mm) - 1e-12) | name.startswith("fixed"))
    with pytest.raises(KeyError, match="known flows"):
        make_flow("tornado", preset.volume_mm)


def test_viscous_ring_core_grows_and_the_ring_slows_down():
    volume = ((-30, 30), (-30, 30), (820, 880))
    ring = VortexRingFlow(volume, n_particles=50, seed=1, viscosity_mm2_per_frame=0.05)
    assert ring.core_mm(100.0) == pytest.approx(np.sqrt(3.0**2 + 4 * 0.05 * 100.0))
    speeds = [ring.ring_speed(t) for t in (0.0, 50.0, 100.0)]
    assert speeds[0] > speeds[1] > speeds[2] > 0
    # the centre advances at the ring speed (central differences, also across whole frames)
    for t in (0.3, 10.0, 57.5):
        rate = (ring.centre_mm(t + 1e-3)[0] - ring.centre_mm(t - 1e-3)[0]) / 2e-3
        assert rate == pytest.approx(ring.ring_speed(t), rel=1e-6)
    travel = ring.centre_mm(80.0)[0] - ring.start_centre_mm[0]
    ts = np.linspace(0, 80, 8001)
    assert travel == pytest.approx(np.trapezoid([ring.ring_speed(t) for t in ts], ts), rel=1e-6)


def test_replacements_enter_with_the_fluid_and_keep_the_seeding_uniform():
    flow = DropletFlow(SMALL_VOLUME, n_particles=2000, seed=6)
    ids0, _ = flow.positions(0)
    ids, xyz = flow.positions(120)
    assert np.setdiff1d(ids, ids0).size > 200  # many particles were replaced
    counts, _ = np.histogramdd(xyz, bins=(4, 4, 2), range=SMALL_VOLUME)
    # Poisson counts of a uniform density: mean 62.5, sd 7.9; a void (unseeded inflow) would be far below
    assert counts.min() > 0.55 * counts.mean()
    chi2 = ((counts - counts.mean()) ** 2 / counts.mean()).sum()
    assert chi2 < 70  # 31 degrees of freedom: p < 1e-4 above 70
    # particles new in this frame entered through a face during the last frame: within one step of it
    previous, _ = flow.positions(119)
    new = ~np.isin(ids, previous)
    assert new.sum() > 0
    volume = np.array(SMALL_VOLUME)
    to_face = np.min(np.minimum(xyz[new] - volume[:, 0], volume[:, 1] - xyz[new]), axis=1)
    _, u = flow.velocity(120)
    assert np.all(to_face <= np.linalg.norm(u, axis=1).max() + 1e-12)
