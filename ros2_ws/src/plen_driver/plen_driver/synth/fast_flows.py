"""Fast, turning and dense test flows with identities, and the locator's measurement model.

Flows where the displacement per frame is comparable to the particle spacing, the regime in
which two-frame tracking with a fixed search radius breaks down (issue #16):

* `StandingVortexRingFlow` — a strong Rosenhead-Moore vortex ring (regularised Biot-Savart,
  `flows.vortex_ring_velocity`) seen from a frame that moves with it: the ring stays in the
  volume for any number of frames, fluid streams through it at the ring's self-induced speed,
  and particles near the core circle it at up to ``peak_speed_mm_per_frame``.
* `TurbulenceLikeFlow` — a sum of random divergence-free Fourier modes with a Kolmogorov-like
  energy spectrum E(k) ~ k^(-5/3) between an integral and a smallest length, each mode
  drifting in time at its own eddy frequency; scaled so that the fastest particles move
  ``max_speed_mm_per_frame``.

`observe` applies the locator's measurement model (anisotropic noise, missed detections,
shuffled order) with one seeded generator, so a benchmark and a test see the same input.
Units: mm and frames (velocities are displacements per frame), camera optical frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .flows import AdvectedFlow, Flow, _volume, vortex_ring_velocity

__all__ = ["Observation", "StandingVortexRingFlow", "TurbulenceLikeFlow", "material_acceleration", "observe"]


def material_acceleration(flow: Flow, xyz_mm: np.ndarray, t_frames: float, step_frames: float = 1e-3) -> np.ndarray:
    """Lagrangian acceleration Du/Dt (mm/frame^2) of fluid particles at ``xyz_mm`` (N, 3) and time t.

    Central difference along the particle path, ``[u(x + h u, t + h) - u(x - h u, t - h)] / 2h``
    (error O(h^2)); zero for a flow without a velocity field (the rigid fixed-field target).
    """
    field = getattr(flow, "field", None)
    xyz = np.asarray(xyz_mm, dtype=np.float64).reshape(-1, 3)
    if field is None:
        return np.zeros_like(xyz)
    u = field(xyz, t_frames)
    h = float(step_frames)
    return (field(xyz + h * u, t_frames + h) - field(xyz - h * u, t_frames - h)) / (2.0 * h)


def _peak_scale(speeds: np.ndarray, target: float, quantile: float) -> float:
    top = float(np.quantile(speeds, quantile))
    if not top > 0:
        raise ValueError("the flow has no motion to scale")
    return target / top


class StandingVortexRingFlow(AdvectedFlow):
    """A strong vortex ring (axis +x) held in place: lab flow minus the ring's own speed.

    Parameters
    ----------
    volume_mm : (3, 2)
    n_particles, seed : int
    peak_speed_mm_per_frame : float
        Largest particle speed in the ring's frame (reached next to the core), mm/frame.
    ring_radius_fraction, core_fraction : float
        Ring radius R as a fraction of the smallest volume extent (default 0.25: 15 mm in the
        60 mm cube) and core size a as a fraction of R (default 0.3).
    centre_mm : (3,) or None
        Ring centre; default the volume's centre.
    diameter_range_mm, brightness_spread, substeps : see `AdvectedFlow`.
    """

    name = "strong_ring"

    def __init__(self, volume_mm, n_particles: int = 1000, seed: int = 0, peak_speed_mm_per_frame: float = 3.8,
                 ring_radius_fraction: float = 0.25, core_fraction: float = 0.3, centre_mm=None,
                 diameter_range_mm=(0.05, 0.05), brightness_spread: float = 0.2, substeps: int = 8,
                 n_nodes: int = 64):
        volume = _volume(volume_mm)
        self.ring_radius_mm = float(ring_radius_fraction) * float(np.min(volume[:, 1] - volume[:, 0]))
        self.core_radius_mm = float(core_fraction) * self.ring_radius_mm
        self.centre = volume.mean(axis=1) if centre_mm is None else np.asarray(centre_mm, dtype=np.float64)
        self.n_nodes = int(n_nodes)
        # speeds are linear in the circulation: measure them for Gamma = 1 around the core
        probe_rng = np.random.default_rng(0)
        angle = probe_rng.uniform(0, 2 * np.pi, (4000, 2))
        distance = probe_rng.uniform(0, 3 * self.core_radius_mm, 4000)
        rho = self.ring_radius_mm + distance * np.cos(angle[:, 0])
        probe = self.centre + np.c_[distance * np.sin(angle[:, 0]), rho * np.cos(angle[:, 1]),
                                    rho * np.sin(angle[:, 1])]
        self.circulation = 1.0
        self.ring_speed = 0.0
        self.ring_speed = float(self.field(np.r_[[self.centre + [0, self.ring_radius_mm, 0]]], 0.0)[0, 0])
        speeds = np.linalg.norm(self.field(probe, 0.0), axis=1)
        scale = _peak_scale(speeds, float(peak_speed_mm_per_frame), 1.0)
        self.circulation, self.ring_speed = scale, scale * self.ring_speed
        super().__init__(volume, n_particles, seed, diameter_range_mm, brightness_spread, substeps)

    def field(self, xyz_mm: np.ndarray, t_frames: float) -> np.ndarray:
        u = vortex_ring_velocity(xyz_mm, self.centre, self.ring_radius_mm, self.core_radius_mm, self.circulation,
                                 self.n_nodes)
        u[:, 0] -= self.ring_speed
        return u


class TurbulenceLikeFlow(AdvectedFlow):
    """Random divergence-free Fourier modes with a Kolmogorov-like spectrum, drifting in time.

    ``u(x, t) = s sum_n [a_n cos(k_n . x + w_n t) + b_n sin(k_n . x + w_n t)]`` with a_n, b_n
    perpendicular to k_n (so div u = 0), |a_n| = |b_n| ~ sqrt(E(|k_n|) dk_n), E(k) ~ k^(-5/3),
    |k_n| log-spaced from 2 pi / ``integral_length_mm`` to 2 pi / ``smallest_length_mm``,
    w_n = 0.5 |k_n| u_n (eddy turnover of the mode's own speed u_n) and s chosen so that the
    99.9th percentile of |u| over the volume is ``max_speed_mm_per_frame``.

    Parameters
    ----------
    volume_mm : (3, 2)
    n_particles, seed : int
    max_speed_mm_per_frame : float
    integral_length_mm, smallest_length_mm : float
    n_modes : int
    diameter_range_mm, brightness_spread, substeps : see `AdvectedFlow`.
    """

    name = "turbulence"

    def __init__(self, volume_mm, n_particles: int = 1000, seed: int = 0, max_speed_mm_per_frame: float = 2.0,
                 integral_length_mm: float = 60.0, smallest_length_mm: float = 6.0, n_modes: int = 48,
                 diameter_range_mm=(0.05, 0.05), brightness_spread: float = 0.2, substeps: int = 4):
        volume = _volume(volume_mm)
        rng = np.random.default_rng([int(seed), 16])
        k = 2 * np.pi / np.geomspace(float(integral_length_mm), float(smallest_length_mm), int(n_modes))
        dk = np.gradient(k)
        direction = rng.normal(size=(len(k), 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        self.wavevector = direction * k[:, None]
        amplitude = np.sqrt(k ** (-5.0 / 3.0) * dk)
        self.a = self._perpendicular(direction, rng) * amplitude[:, None]
        self.b = self._perpendicular(direction, rng) * amplitude[:, None]
        self.phase = rng.uniform(0, 2 * np.pi, len(k))
        self.omega = np.zeros(len(k))
        self.scale = 1.0
        probe = volume[:, 0] + (volume[:, 1] - volume[:, 0]) * rng.random((20000, 3))
        self.scale = _peak_scale(np.linalg.norm(self.field(probe, 0.0), axis=1), float(max_speed_mm_per_frame), 0.999)
        self.omega = 0.5 * k * amplitude * self.scale
        super().__init__(volume, n_particles, seed, diameter_range_mm, brightness_spread, substeps)

    @staticmethod
    def _perpendicular(direction: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        v = rng.normal(size=direction.shape)
        v -= (v * direction).sum(axis=1, keepdims=True) * direction
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    def field(self, xyz_mm: np.ndarray, t_frames: float) -> np.ndarray:
        xyz = np.asarray(xyz_mm, dtype=np.float64).reshape(-1, 3)
        arg = xyz @ self.wavevector.T + self.phase + self.omega * t_frames
        return self.scale * (np.cos(arg) @ self.a + np.sin(arg) @ self.b)


@dataclass(frozen=True)
class Observation:
    """Detections of a flow over frames, with their truth; rows sorted by frame, shuffled within.

    frame (P,) int; particle_id (P,) int; true_xyz_mm, measured_xyz_mm (P, 3); true velocity
    (P, 3) mm/frame and acceleration (P, 3) mm/frame^2 at the detection's frame.
    """

    frame: np.ndarray
    particle_id: np.ndarray
    true_xyz_mm: np.ndarray
    measured_xyz_mm: np.ndarray
    true_velocity_mm_per_frame: np.ndarray
    true_acceleration_mm_per_frame2: np.ndarray


def observe(flow: Flow, n_frames: int, seed: int, noise_mm=(0.02, 0.02, 0.4), missing_fraction: float = 0.03,
            volume_mm=None) -> Observation:
    """The locator's view of a flow: particles inside the volume, each missed with probability
    ``missing_fraction`` per frame, positions with Gaussian noise ``noise_mm`` (x, y, z sigma, mm;
    default the locator's 0.02 mm in-plane, 0.4 mm in z), rows shuffled within each frame."""
    rng = np.random.default_rng([int(seed), 19])
    volume = flow.volume_mm if volume_mm is None else _volume(volume_mm)
    parts = []
    for k in range(int(n_frames)):
        ids, xyz = flow.positions(k)
        _, vel = flow.velocity(k)
        keep = np.all((xyz >= volume[:, 0]) & (xyz <= volume[:, 1]), axis=1)
        keep &= rng.random(len(ids)) >= missing_fraction
        order = rng.permutation(int(keep.sum()))
        inside = xyz[keep][order]
        parts.append((np.full(len(order), k), ids[keep][order], inside, vel[keep][order],
                      material_acceleration(flow, inside, float(k))))
    frame, ids, xyz, vel, acc = (np.concatenate(column) for column in zip(*parts))
    measured = xyz + rng.normal(size=xyz.shape) * np.asarray(noise_mm, dtype=np.float64)
    return Observation(frame, ids, xyz, measured, vel, acc)
