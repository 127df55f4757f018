"""Synthetic flows with particle identity: ground truth for the tracker and the locators.

Every flow gives, for frame k, the ids and positions (mm, camera optical frame) of its
particles and their exact velocities (mm/frame); the same seed gives the same particles.
Time is counted in frames: a flow's velocities are displacements per frame.

* `FixedFieldFlow` — thesis ch. 5: a rigid dot target translated by a fixed step per frame
  (0.5 mm in y, or 0.1 mm towards the camera). Dots keep their ids for ever.
* `VortexRingFlow` — thesis ch. 7: a vortex ring with a smooth (Rosenhead-Moore,
  Gaussian-like) core, translating along +x at its self-induced speed, advecting seeded
  particles; optional viscous core growth a^2 = a0^2 + 4 nu t (Lamb-Oseen-like).
* `DropletFlow` — thesis ch. 6: Stokes flow inside and around a rising droplet
  (Hadamard-Rybczynski, viscosity ratio a parameter), the droplet moving along -x
  (gravity along +x).

Advected particles are integrated with classical RK4 in sub-steps; a particle that leaves
the volume is replaced under a NEW id (ids are never reused) by one entering with the fluid
where the flow enters the volume (inflow-flux weighted), so the seeding density stays uniform.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from plen_locate.synth.render import Particles, Pose, dot_grid

__all__ = [
    "DropletFlow",
    "FLOW_NAMES",
    "FixedFieldFlow",
    "Flow",
    "VortexRingFlow",
    "hadamard_rybczynski_velocity",
    "make_flow",
    "vortex_ring_velocity",
]


def _volume(volume_mm) -> np.ndarray:
    volume = np.sort(np.asarray(volume_mm, dtype=np.float64).reshape(3, 2), axis=1)
    if not np.all(np.isfinite(volume)) or np.any(volume[:, 1] <= volume[:, 0]):
        raise ValueError(f"volume_mm must be three finite (min, max) ranges, got {volume_mm}")
    return volume


class Flow(ABC):
    """Particles with identity over frames.

    Attributes
    ----------
    name : str
    volume_mm : (3, 2) float64
        [min, max] of x, y, z (mm, camera optical frame) the particles live in.
    """

    name: str = "flow"
    volume_mm: np.ndarray

    @abstractmethod
    def positions(self, frame_index: int) -> tuple[np.ndarray, np.ndarray]:
        """Ids (N,) int64 and centres (N, 3) mm of the particles at frame ``frame_index``."""

    @abstractmethod
    def velocity(self, frame_index: int) -> tuple[np.ndarray, np.ndarray]:
        """Ids (N,) and exact velocities (N, 3) mm/frame at frame ``frame_index``."""

    @abstractmethod
    def diameter_mm(self, ids) -> np.ndarray:
        """Physical diameters (mm) of particles by id."""

    @abstractmethod
    def brightness(self, ids) -> np.ndarray:
        """Relative brightness of particles by id."""

    def particles(self, frame_index: int) -> Particles:
        """The frame's particles as `render.Particles` (ids, mm, diameters, brightness)."""
        ids, xyz = self.positions(frame_index)
        return Particles(ids, xyz, self.diameter_mm(ids), self.brightness(ids))


def _check_frame(frame_index) -> int:
    k = int(frame_index)
    if k != frame_index or k < 0:
        raise ValueError(f"frame_index must be an integer >= 0, got {frame_index!r}")
    return k


# --------------------------------------------------------------------------------------------
# fixed-field test
# --------------------------------------------------------------------------------------------
class FixedFieldFlow(Flow):
    """A rigid planar dot target stepping by a fixed displacement per frame (thesis ch. 5).

    Parameters
    ----------
    pose : Pose
        Target pose at frame 0 (target frame -> camera optical frame).
    spacing_mm, dot_diameter_mm : float
        Dot pitch and diameter (thesis: 5.927 mm, diameter/spacing 1/20).
    grid_shape : (rows, cols)
    step_mm : (3,) float
        Displacement per frame in the camera frame (thesis: (0, 0.5, 0) in-plane,
        (0, 0, -0.1) towards the camera).
    volume_mm : (3, 2)
        Nominal volume (dots are never re-seeded: the target is rigid, its dots keep their
        ids when they leave the view).
    name : str
    """

    def __init__(self, pose: Pose, spacing_mm: float, dot_diameter_mm: float, grid_shape: tuple[int, int],
                 step_mm, volume_mm, name: str = "fixed_field"):
        self.name = name
        self.pose = pose
        self.spacing_mm = float(spacing_mm)
        self.dot_diameter = float(dot_diameter_mm)
        self.grid_ij, self.target_mm = dot_grid(spacing_mm, grid_shape)
        self.step_mm = np.asarray(step_mm, dtype=np.float64).reshape(3)
        self.volume_mm = _volume(volume_mm)
        self._ids = np.arange(self.grid_ij.shape[0], dtype=np.int64)
        self._start = pose.apply(self.target_mm)

    def positions(self, frame_index: int) -> tuple[np.ndarray, np.ndarray]:
        k = _check_frame(frame_index)
        return self._ids.copy(), self._start + k * self.step_mm

    def velocity(self, frame_index: int) -> tuple[np.ndarray, np.ndarray]:
        _check_frame(frame_index)
        return self._ids.copy(), np.broadcast_to(self.step_mm, (self._ids.size, 3)).copy()

    def diameter_mm(self, ids) -> np.ndarray:
        return np.full(np.shape(ids), self.dot_diameter)

    def brightness(self, ids) -> np.ndarray:
        return np.ones(np.shape(ids))


# --------------------------------------------------------------------------------------------
# advected particles (shared by the vortex ring and the droplet)
# --------------------------------------------------------------------------------------------
@dataclass
class _State:
    frame: int
    ids: np.ndarray
    xyz: np.ndarray
    next_id: int
    rng_state: dict


class AdvectedFlow(Flow):
    """Particles advected by a velocity field u(x, t) [mm/frame], RK4 with sub-steps.

    Subclasses implement `field(xyz_mm, t_frames)`. States are cached: the last
    ``history`` frames, plus checkpoints every ``history`` frames (with the random state),
    so any frame is reproducible and an endless run keeps bounded memory.

    Parameters
    ----------
    volume_mm : (3, 2)
    n_particles : int
    seed : int
    diameter_range_mm : (lo, hi)
        Diameters are drawn uniformly in this range per particle.
    brightness_spread : float
        Log-normal sigma of the per-particle brightness (illumination, scattering).
    substeps : int
        RK4 steps per frame.
    history : int
        Frames kept in memory (and checkpoint interval).
    """

    def __init__(self, volume_mm, n_particles: int, seed: int, diameter_range_mm=(0.05, 0.05),
                 brightness_spread: float = 0.2, substeps: int = 4, history: int = 256):
        if int(n_particles) < 0:
            raise ValueError(f"n_particles must be >= 0, got {n_particles}")
        if int(substeps) < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        self.volume_mm = _volume(volume_mm)
        self.n_particles = int(n_particles)
        self.seed = int(seed)
        lo, hi = (float(d) for d in diameter_range_mm)
        if not 0 <= lo <= hi:
            raise ValueError(f"diameter_range_mm must be 0 <= lo <= hi, got {diameter_range_mm}")
        self.diameter_range_mm = (lo, hi)
        self.brightness_spread = float(brightness_spread)
        self.substeps = int(substeps)
        self.history = max(2, int(history))
        self._rng = np.random.default_rng(self.seed)
        self._diameters = np.zeros(0)
        self._brightness = np.zeros(0)
        ids, xyz = self._new_particles(0, self.n_particles)
        self._recent: dict[int, _State] = {}
        self._checkpoints: dict[int, _State] = {}
        self._store(_State(0, ids, xyz, self.n_particles, self._rng.bit_generator.state))
        self._head = self._recent[0]

    @abstractmethod
    def field(self, xyz_mm: np.ndarray, t_frames: float) -> np.ndarray:
        """Velocity (N, 3) mm/frame at points (N, 3) mm and time t (frames)."""

    # ---- particle bookkeeping --------------------------------------------------------------
    def _new_particles(self, first_id: int, count: int) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.volume_mm[:, 0], self.volume_mm[:, 1]
        xyz = lo + (hi - lo) * self._rng.random((count, 3))
        diameters = self._rng.uniform(*self.diameter_range_mm, count)
        brightness = np.exp(self.brightness_spread * self._rng.standard_normal(count))
        ids = np.arange(first_id, first_id + count, dtype=np.int64)
        needed = first_id + count
        if needed > self._diameters.size:
            grow = max(needed, 2 * self._diameters.size)
            self._diameters = np.concatenate([self._diameters, np.zeros(grow - self._diameters.size)])
            self._brightness = np.concatenate([self._brightness, np.zeros(grow - self._brightness.size)])
        self._diameters[first_id:needed] = diameters
        self._brightness[first_id:needed] = brightness
        return ids, xyz

    def diameter_mm(self, ids) -> np.ndarray:
        return self._diameters[np.asarray(ids, dtype=np.int64)]

    def brightness(self, ids) -> np.ndarray:
        return self._brightness[np.asarray(ids, dtype=np.int64)]

    def _store(self, state: _State) -> None:
        self._recent[state.frame] = state
        for old in [f for f in self._recent if f <= state.frame - self.history]:
            del self._recent[old]
        if state.frame % self.history == 0:
            self._checkpoints[state.frame] = state

    def _advance(self, state: _State) -> _State:
        dt = 1.0 / self.substeps
        xyz = state.xyz
        t = float(state.frame)
        for _ in range(self.substeps):
            k1 = self.field(xyz, t)
            k2 = self.field(xyz + 0.5 * dt * k1, t + 0.5 * dt)
            k3 = self.field(xyz + 0.5 * dt * k2, t + 0.5 * dt)
            k4 = self.field(xyz + dt * k3, t + dt)
            xyz = xyz + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            t += dt
        self._rng.bit_generator.state = state.rng_state
        lo, hi = self.volume_mm[:, 0], self.volume_mm[:, 1]
        left = np.flatnonzero(np.any((xyz < lo) | (xyz > hi), axis=1))
        ids = state.ids.copy()
        next_id = state.next_id
        if left.size:
            new_ids, _ = self._new_particles(next_id, left.size)
            ids[left] = new_ids
            xyz[left] = self._inflow_positions(left.size, t)
            next_id += left.size
        return _State(state.frame + 1, ids, xyz, next_id, self._rng.bit_generator.state)

    def _inflow_positions(self, count: int, t_frames: float) -> np.ndarray:
        """Where fresh fluid brings new particles in: on the faces, weighted by the inflow flux.

        Seeding fluid uniformly keeps a uniform density only if replacements enter where fluid
        enters (placing them anywhere would leave voids where unseeded fluid flows in). Face
        points are drawn by area, accepted with probability u_in / max(u_in) (rejection
        sampling of the inflow flux density) and moved inwards by u_in * xi frames, xi ~ U(0, 1)
        (they entered at a random moment of the last frame). Falls back to uniform positions in
        the volume where nothing flows in.
        """
        lo, hi = self.volume_mm[:, 0], self.volume_mm[:, 1]
        size = hi - lo
        areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]])
        chosen: list[np.ndarray] = []
        needed = count
        for _ in range(50):
            m = max(256, 8 * needed)
            axis = self._rng.choice(3, size=m, p=areas / areas.sum())
            high_face = self._rng.random(m) < 0.5
            points = lo + size * self._rng.random((m, 3))
            rows = np.arange(m)
            points[rows, axis] = np.where(high_face, hi[axis], lo[axis])
            inward = np.where(high_face, -1.0, 1.0)
            u = self.field(points, t_frames)
            u_in = np.maximum(u[rows, axis] * inward, 0.0)
            top = float(u_in.max())
            if top <= 0.0:
                break
            accept = self._rng.random(m) * top < u_in
            points = points + u[:] * self._rng.random(m)[:, None]
            points = np.clip(points, lo, hi)
            chosen.append(points[accept][:needed])
            needed -= chosen[-1].shape[0]
            if needed <= 0:
                break
        if needed > 0:
            chosen.append(lo + size * self._rng.random((needed, 3)))
        return np.concatenate(chosen)[:count]

    def _state(self, frame_index: int) -> _State:
        k = _check_frame(frame_index)
        if k in self._recent:
            return self._recent[k]
        start = self._head if self._head.frame <= k else self._checkpoints[max(f for f in self._checkpoints if f <= k)]
        state = start
        while state.frame < k:
            state = self._advance(state)
            self._store(state)
        if state.frame > self._head.frame:
            self._head = state
        return state

    def positions(self, frame_index: int) -> tuple[np.ndarray, np.ndarray]:
        state = self._state(frame_index)
        return state.ids.copy(), state.xyz.copy()

    def velocity(self, frame_index: int) -> tuple[np.ndarray, np.ndarray]:
        state = self._state(frame_index)
        return state.ids.copy(), self.field(state.xyz, float(state.frame))


# --------------------------------------------------------------------------------------------
# vortex ring
# --------------------------------------------------------------------------------------------
def vortex_ring_velocity(xyz_mm, centre_mm, radius_mm: float, core_mm: float, circulation_mm2: float,
                         n_nodes: int = 128) -> np.ndarray:
    """Velocity of a vortex ring with axis +x (Rosenhead-Moore regularised Biot-Savart).

    ``u(x) = Gamma / (4 pi) * oint dl x (x - y) / (|x - y|^2 + a^2)^(3/2)`` over the ring
    (radius R in the y-z plane through ``centre``): the curl of
    ``Gamma / (4 pi) oint dl / sqrt(|x - y|^2 + a^2)``, hence divergence-free, with a
    smooth core of size a (peak vorticity on the ring line, Gaussian-like fall-off).
    By symmetry only the axial and radial components remain; with the point at axial
    offset x and radius rho, ``u_x = G/(4 pi) oint R (R - rho cos phi) / D^(3/2) dphi``,
    ``u_rho = G/(4 pi) oint R x cos phi / D^(3/2) dphi``, ``D = x^2 + rho^2 + R^2 -
    2 rho R cos phi + a^2``. The integrands are smooth and periodic, so the midpoint
    rule on ``n_nodes`` angles converges spectrally (128: ~1e-12 relative for a/R = 0.25).
    Positive circulation drives the fluid through the ring centre along +x.

    Parameters
    ----------
    xyz_mm : (N, 3)
    centre_mm : (3,)
    radius_mm, core_mm : float
        Ring radius R and core size a.
    circulation_mm2 : float
        Circulation Gamma (mm^2 per time unit; velocities come out in mm per that unit).
    n_nodes : int

    Returns
    -------
    (N, 3) velocity.
    """
    rel = np.asarray(xyz_mm, dtype=np.float64).reshape(-1, 3) - np.asarray(centre_mm, dtype=np.float64)
    axial = rel[:, 0:1]
    rho = np.hypot(rel[:, 1], rel[:, 2])[:, None]
    # symmetric in phi -> -phi: integrate over [0, pi] with doubled weights
    half = max(1, int(n_nodes) // 2)
    phi = (np.arange(half) + 0.5) * (np.pi / half)
    cos = np.cos(phi)[None, :]
    radius = float(radius_mm)
    rho_cos = rho * cos
    d = (axial**2 + rho**2 + radius**2 + float(core_mm) ** 2) - (2.0 * radius) * rho_cos
    kernel = 1.0 / (d * np.sqrt(d))  # d^(-3/2); pow is several times slower
    weight = circulation_mm2 / (4.0 * np.pi) * radius * (np.pi / half) * 2.0
    u_axial = weight * (radius * kernel.sum(axis=1) - np.einsum("nk,nk->n", rho_cos, kernel))
    u_radial = weight * axial[:, 0] * (kernel @ np.cos(phi))
    out = np.zeros_like(rel)
    out[:, 0] = u_axial
    on_axis = rho[:, 0] == 0.0
    safe = np.where(on_axis, 1.0, rho[:, 0])
    out[:, 1] = np.where(on_axis, 0.0, u_radial * rel[:, 1] / safe)
    out[:, 2] = np.where(on_axis, 0.0, u_radial * rel[:, 2] / safe)
    return out


class VortexRingFlow(AdvectedFlow):
    """Particles advected by a translating vortex ring (thesis ch. 7), axis along +x.

    Parameters
    ----------
    volume_mm : (3, 2)
    n_particles, seed : int
    ring_radius_mm, core_radius_mm : float or None
        Default 0.2 and 0.05 of the smallest volume extent (12 mm and 3 mm in a 60 mm cube).
    circulation_mm2_per_frame : float or None
        Default: the ring then moves ``translation_fraction`` of the x extent per frame.
    start_centre_mm : (3,) or None
        Ring centre at frame 0; default 1/4 along x, centred in y and z.
    viscosity_mm2_per_frame : float
        Core growth a^2 = a0^2 + 4 nu t (0: frozen core).
    diameter_range_mm, brightness_spread, substeps : see `AdvectedFlow`.

    Notes
    -----
    The ring translates at the field's own velocity at its core centre-line (for the
    Rosenhead-Moore kernel and a thin core, Gamma / (4 pi R) (ln(8 R / a) - 1)).
    """

    name = "vortex_ring"

    def __init__(self, volume_mm, n_particles: int = 1000, seed: int = 0, ring_radius_mm: float | None = None,
                 core_radius_mm: float | None = None, circulation_mm2_per_frame: float | None = None,
                 start_centre_mm=None, viscosity_mm2_per_frame: float = 0.0, translation_fraction: float = 1.0 / 300,
                 diameter_range_mm=(0.5, 0.6), brightness_spread: float = 0.2, substeps: int = 4,
                 n_nodes: int = 128, history: int = 256):
        volume = _volume(volume_mm)
        extent = float(np.min(volume[:, 1] - volume[:, 0]))
        self.ring_radius_mm = float(ring_radius_mm) if ring_radius_mm else 0.2 * extent
        self.core_radius_mm = float(core_radius_mm) if core_radius_mm else 0.25 * self.ring_radius_mm
        self.viscosity = float(viscosity_mm2_per_frame)
        self.n_nodes = int(n_nodes)
        if circulation_mm2_per_frame is None:
            unit = self._self_speed(1.0, self.core_radius_mm)
            circulation_mm2_per_frame = translation_fraction * (volume[0, 1] - volume[0, 0]) / unit
        self.circulation = float(circulation_mm2_per_frame)
        if start_centre_mm is None:
            start_centre_mm = [volume[0, 0] + 0.25 * (volume[0, 1] - volume[0, 0]), volume[1].mean(), volume[2].mean()]
        self.start_centre_mm = np.asarray(start_centre_mm, dtype=np.float64).reshape(3)
        self._travel = {0: 0.0}  # ring travel (mm) at whole frames, filled as time advances
        super().__init__(volume, n_particles, seed, diameter_range_mm, brightness_spread, substeps, history)

    def core_mm(self, t_frames: float) -> float:
        """Core size a(t) (mm)."""
        return float(np.sqrt(self.core_radius_mm**2 + 4.0 * self.viscosity * max(t_frames, 0.0)))

    def _self_speed(self, circulation: float, core: float) -> float:
        probe = np.array([[0.0, self.ring_radius_mm, 0.0]])
        velocity = vortex_ring_velocity(probe, np.zeros(3), self.ring_radius_mm, core, circulation, self.n_nodes)
        return float(velocity[0, 0])

    def ring_speed(self, t_frames: float) -> float:
        """Translation speed of the ring along +x (mm/frame) at time t."""
        return self._self_speed(self.circulation, self.core_mm(t_frames))

    def centre_mm(self, t_frames: float) -> np.ndarray:
        """Ring centre (mm) at time t (frames): x advances by the integrated ring speed."""
        if self.viscosity == 0.0:
            return self.start_centre_mm + np.array([self.ring_speed(0.0) * t_frames, 0.0, 0.0])
        whole = int(np.floor(max(t_frames, 0.0)))
        last = max(k for k in self._travel if k <= whole) if self._travel else 0
        for k in range(last, whole):
            self._travel[k + 1] = self._travel[k] + self._travel_between(float(k), float(k + 1))
        travel = self._travel[whole] + self._travel_between(float(whole), float(t_frames))
        return self.start_centre_mm + np.array([travel, 0.0, 0.0])

    def _travel_between(self, t0: float, t1: float) -> float:
        """Distance the ring moves from t0 to t1 (Simpson's rule on 4 panels; a(t) varies slowly)."""
        if t1 <= t0:
            return 0.0
        ts = np.linspace(t0, t1, 5)
        speeds = np.array([self.ring_speed(t) for t in ts])
        return float((t1 - t0) / 12.0 * (speeds[0] + 4 * speeds[1] + 2 * speeds[2] + 4 * speeds[3] + speeds[4]))

    def field(self, xyz_mm: np.ndarray, t_frames: float) -> np.ndarray:
        return vortex_ring_velocity(xyz_mm, self.centre_mm(t_frames), self.ring_radius_mm, self.core_mm(t_frames),
                                    self.circulation, self.n_nodes)


# --------------------------------------------------------------------------------------------
# rising droplet
# --------------------------------------------------------------------------------------------
def hadamard_rybczynski_velocity(relative_mm, radius_mm: float, speed: float, viscosity_ratio: float) -> np.ndarray:
    """Stokes flow past a spherical droplet in the droplet frame (Hadamard-Rybczynski).

    Far stream ``speed`` along +x; with r, theta about +x and lambda = mu_inside/mu_outside,
    outer stream function ``psi = U/2 r^2 sin^2(theta) [1 - (2+3 lambda)/(2(1+lambda)) a/r
    + lambda/(2(1+lambda)) a^3/r^3]``, inner ``psi = U/(4(1+lambda)) r^2 sin^2(theta)
    (r^2/a^2 - 1)``. Written as ``u = cos(theta) (F - G) e_r + G e_x`` (u_r = F cos,
    u_theta = -G sin), regular on the axis and at the centre.

    Parameters
    ----------
    relative_mm : (N, 3)
        Points relative to the droplet centre (mm).
    radius_mm : float
    speed : float
        Far-field speed U (any length/time unit; the result has the same).
    viscosity_ratio : float
        lambda >= 0 (0: inviscid bubble; infinity: rigid sphere, Stokes).

    Returns
    -------
    (N, 3) velocity in the droplet frame.
    """
    d = np.asarray(relative_mm, dtype=np.float64).reshape(-1, 3)
    lam = float(viscosity_ratio)
    a = float(radius_mm)
    r = np.linalg.norm(d, axis=1)
    safe_r = np.where(r > 0.0, r, 1.0)
    cos = np.where(r > 0.0, d[:, 0] / safe_r, 1.0)
    e_r = d / safe_r[:, None]
    if np.isinf(lam):
        c_a, c_b, inner_scale = 1.5, 0.5, 0.0
    else:
        c_a, c_b = (2.0 + 3.0 * lam) / (2.0 * (1.0 + lam)), lam / (2.0 * (1.0 + lam))
        inner_scale = 1.0 / (2.0 * (1.0 + lam))
    outside = r >= a
    q = np.where(outside, a / safe_r, 0.0)
    f_out = speed * (1.0 - c_a * q + c_b * q**3)
    g_out = 0.5 * speed * (2.0 - c_a * q - c_b * q**3)
    s = (r / a) ** 2
    f_in = speed * inner_scale * (s - 1.0)
    g_in = speed * inner_scale * (2.0 * s - 1.0)
    f = np.where(outside, f_out, f_in)
    g = np.where(outside, g_out, g_in)
    u = ((cos * (f - g))[:, None]) * e_r
    u[:, 0] += g
    return u


class DropletFlow(AdvectedFlow):
    """Particles around and inside a droplet rising along -x (gravity +x), thesis ch. 6.

    Lab-frame velocity ``u = u_HR(x - X_d(t)) - U e_x`` with the droplet centre
    ``X_d(t) = X_0 - U t e_x``: still fluid far away, the droplet moving at U.

    Parameters
    ----------
    volume_mm : (3, 2)
    n_particles, seed : int
    droplet_radius_mm : float or None
        Default 1/4 of the y extent (1.5 mm in the 6 mm channel).
    rise_speed_mm_per_frame : float or None
        Default: crosses the x extent plus its diameter in 200 frames.
    viscosity_ratio : float
        mu_droplet / mu_fluid (vegetable oil in glycerol: ~0.04).
    start_centre_mm : (3,) or None
        Default: just outside the +x face, 0.5 mm towards -y from the centre, with its
        centre a third of its radius in front of the volume's near face (only the back of
        the droplet inside the depth of field, as in the thesis).
    """

    name = "droplet"

    def __init__(self, volume_mm, n_particles: int = 1000, seed: int = 0, droplet_radius_mm: float | None = None,
                 rise_speed_mm_per_frame: float | None = None, viscosity_ratio: float = 0.04,
                 start_centre_mm=None, diameter_range_mm=(0.04, 0.04), brightness_spread: float = 0.2,
                 substeps: int = 4, history: int = 256):
        volume = _volume(volume_mm)
        size = volume[:, 1] - volume[:, 0]
        self.droplet_radius_mm = float(droplet_radius_mm) if droplet_radius_mm else 0.25 * size[1]
        if rise_speed_mm_per_frame is None:
            rise_speed_mm_per_frame = (size[0] + 2.0 * self.droplet_radius_mm) / 200.0
        self.rise_speed = float(rise_speed_mm_per_frame)
        if viscosity_ratio < 0:
            raise ValueError(f"viscosity_ratio must be >= 0, got {viscosity_ratio}")
        self.viscosity_ratio = float(viscosity_ratio)
        if start_centre_mm is None:
            start_centre_mm = [volume[0, 1] + self.droplet_radius_mm, volume[1].mean() - 0.5 * size[1] / 6.0,
                               volume[2, 0] - self.droplet_radius_mm / 3.0]
        self.start_centre_mm = np.asarray(start_centre_mm, dtype=np.float64).reshape(3)
        super().__init__(volume, n_particles, seed, diameter_range_mm, brightness_spread, substeps, history)

    def centre_mm(self, t_frames: float) -> np.ndarray:
        """Droplet centre (mm) at time t (frames)."""
        return self.start_centre_mm - np.array([self.rise_speed * t_frames, 0.0, 0.0])

    def field(self, xyz_mm: np.ndarray, t_frames: float) -> np.ndarray:
        relative = np.asarray(xyz_mm, dtype=np.float64) - self.centre_mm(t_frames)
        u = hadamard_rybczynski_velocity(relative, self.droplet_radius_mm, self.rise_speed, self.viscosity_ratio)
        u[:, 0] -= self.rise_speed
        return u


# --------------------------------------------------------------------------------------------
# flows by name, sized for a preset
# --------------------------------------------------------------------------------------------
FLOW_NAMES = ("fixed_field_y", "fixed_field_z", "vortex_ring", "droplet")

#: the thesis's fixed-field test was sized for a 60 mm volume; other volumes scale its numbers
_THESIS_FIXED_FIELD_EXTENT_MM = 60.0
_THESIS_DOT_SPACING_MM = 5.927


def make_flow(name: str, volume_mm, *, n_particles: int = 1000, seed: int = 0, n_frames: int = 101,
              particle_diameters_mm=(0.05,), **overrides) -> Flow:
    """A named flow sized for a measurement volume (e.g. a preset's ``volume_mm``).

    Parameters
    ----------
    name : {'fixed_field_y', 'fixed_field_z', 'vortex_ring', 'droplet'}
    volume_mm : (3, 2)
    n_particles : int
        Particle count of the advected flows (the fixed-field target has its own dots).
    seed : int
    n_frames : int
        Fixed field: the target is made large enough to fill the view for this many steps.
    particle_diameters_mm : sequence of float
        One value or (lo, hi) range (e.g. a preset's ``particle_diameters_mm``).
    overrides
        Keyword arguments of the flow class (e.g. ``viscosity_ratio=1.0``, ``step_mm=...``).

    Notes
    -----
    Fixed field (thesis 5.1): dot pitch 5.927 mm, dot diameter = pitch / 20, steps 0.5 mm
    in y or 0.1 mm towards the camera, for a 60 mm wide volume; all scaled with the
    volume's x extent otherwise (0.59 mm pitch in the 6 mm micro volume). ``fixed_field_y`` stands at mid
    depth; ``fixed_field_z`` starts 2 % of the depth in front of the far face.
    """
    volume = _volume(volume_mm)
    diameters = tuple(float(d) for d in np.atleast_1d(particle_diameters_mm))
    diameter_range = (min(diameters), max(diameters))
    if name in ("fixed_field_y", "fixed_field_z"):
        size = volume[:, 1] - volume[:, 0]
        scale = size[0] / _THESIS_FIXED_FIELD_EXTENT_MM
        spacing = overrides.pop("spacing_mm", _THESIS_DOT_SPACING_MM * scale)
        dot = overrides.pop("dot_diameter_mm", spacing / 20.0)
        if name == "fixed_field_y":
            step = np.asarray(overrides.pop("step_mm", (0.0, 0.5 * scale, 0.0)), dtype=np.float64)
            z = overrides.pop("z_mm", volume[2].mean())
        else:
            step = np.asarray(overrides.pop("step_mm", (0.0, 0.0, -0.1 * scale)), dtype=np.float64)
            z = overrides.pop("z_mm", volume[2, 1] - 0.02 * size[2])
        travel = np.abs(step) * max(int(n_frames) - 1, 0)
        cols = int(np.ceil((size[0] + travel[0]) / spacing)) + 1
        rows = int(np.ceil((size[1] + travel[1]) / spacing)) + 1
        centre = np.array([volume[0].mean(), volume[1].mean(), z]) - 0.5 * step * max(int(n_frames) - 1, 0) * [1, 1, 0]
        pose = overrides.pop("pose", Pose(np.eye(3), centre))
        if overrides:
            raise TypeError(f"unknown options for flow {name}: {sorted(overrides)}")
        return FixedFieldFlow(pose, spacing, dot, (rows, cols), step, volume, name=name)
    if name == "vortex_ring":
        overrides.setdefault("diameter_range_mm", diameter_range)
        return VortexRingFlow(volume, n_particles, seed, **overrides)
    if name == "droplet":
        overrides.setdefault("diameter_range_mm", diameter_range)
        return DropletFlow(volume, n_particles, seed, **overrides)
    raise KeyError(f"unknown flow {name!r}; known flows: {', '.join(FLOW_NAMES)}")
