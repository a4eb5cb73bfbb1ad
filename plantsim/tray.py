"""Physics of the passive maglev tray (docs/physics.md section 1), as pure functions and a small stepped plant.

Frame: x travel, y left, z up. The tray pose about its geometric centre O is heave ``z`` (0 where every
gap is the nominal gap), roll ``p`` (left side up is positive) and pitch ``q`` (front, +x, down is
positive). Magnet k sits at (x_k, y_k) on the fixed track; with dx_k = x_k - x_cg the tray surface under
it has risen by dz_k = z + p y_k - q dx_k and the gap is gap_k = gap_nom - dz_k.

Nothing here knows about clocks, buses or logging: :meth:`TrayPlant.step` advances the state by an
explicit ``dt`` with explicit inputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

GRAVITY_M_S2 = 9.81
N_PER_SIDE = 10
N_MAGNETS = 2 * N_PER_SIDE


def magnet_positions(
    n_per_side: int = N_PER_SIDE, first_x_m: float = -0.375, pitch_m: float = 0.25, width_m: float = 1.0
) -> tuple[FloatArray, FloatArray]:
    """Track positions (x_k, y_k) [m]: indices 0..n-1 on the left (y=+W/2), n..2n-1 on the right."""
    xs = first_x_m + pitch_m * np.arange(n_per_side)
    x = np.concatenate([xs, xs])
    y = np.concatenate([np.full(n_per_side, width_m / 2), np.full(n_per_side, -width_m / 2)])
    return x, y


@dataclass(frozen=True)
class TrayParams:
    """Physical parameters of the tray rig (docs/physics.md section 1, Parameters). SI units throughout."""

    mass_kg: float = 60.0
    length_m: float = 1.0
    width_m: float = 1.0
    k_mag: float = 0.41e-3
    """Magnet constant K_mag [N m^2 / A^2]: f = K_mag (i / gap)^2."""
    gap_nom_m: float = 5e-3
    gap_landed_m: float = 10e-3
    pad_stiffness_n_per_m: float = 2e6
    pad_damping_n_s_per_m: float = 1e4
    coil_bandwidth_hz: float = 300.0
    current_max_a: float = 8.0
    min_force_gap_m: float = 0.3e-3
    """Gap at which the tray touches the magnet face (a stiff stop acts below it, forces use it)."""
    load_mass_kg: float = 0.0
    load_x_m: float = 0.0
    load_y_m: float = 0.0
    inertia_xx_kg_m2: float | None = None
    """Roll inertia; None means a uniform plate, m W^2 / 12."""
    inertia_yy_kg_m2: float | None = None
    """Pitch inertia; None means a uniform plate, m L^2 / 12."""
    magnet_x_m: tuple[float, ...] = field(default_factory=lambda: tuple(magnet_positions()[0]))
    magnet_y_m: tuple[float, ...] = field(default_factory=lambda: tuple(magnet_positions()[1]))

    def __post_init__(self) -> None:
        checks = {
            "mass_kg": self.mass_kg > 0,
            "k_mag": self.k_mag > 0,
            "gap_nom_m": 0 < self.gap_nom_m < self.gap_landed_m,
            "coil_bandwidth_hz": self.coil_bandwidth_hz > 0,
            "current_max_a": self.current_max_a > 0,
            "load_mass_kg": self.load_mass_kg >= 0,
        }
        for name, ok in checks.items():
            if not ok:
                raise ValueError(f"TrayParams.{name}={getattr(self, name)!r} is out of range")
        if len(self.magnet_x_m) != len(self.magnet_y_m):
            raise ValueError("magnet_x_m and magnet_y_m must have the same length")

    @property
    def ixx(self) -> float:
        return self.inertia_xx_kg_m2 if self.inertia_xx_kg_m2 is not None else self.mass_kg * self.width_m**2 / 12

    @property
    def iyy(self) -> float:
        return self.inertia_yy_kg_m2 if self.inertia_yy_kg_m2 is not None else self.mass_kg * self.length_m**2 / 12

    @property
    def coil_time_constant_s(self) -> float:
        return 1.0 / (2 * math.pi * self.coil_bandwidth_hz)

    def mass_matrix(self) -> FloatArray:
        """M = diag(m, Ixx, Iyy) + m_l v v^T with v = [1, y_l, -x_l] (generalised coords z, p, q)."""
        v = np.array([1.0, self.load_y_m, -self.load_x_m])
        return np.diag([self.mass_kg, self.ixx, self.iyy]) + self.load_mass_kg * np.outer(v, v)

    def gravity_wrench(self) -> FloatArray:
        """Generalised gravity force [N, N m, N m] on tray and load."""
        v = np.array([1.0, self.load_y_m, -self.load_x_m])
        return -GRAVITY_M_S2 * (self.mass_kg * np.array([1.0, 0.0, 0.0]) + self.load_mass_kg * v)


def covered(params: TrayParams, x_cg: float) -> npt.NDArray[np.bool_]:
    """Which magnets have the tray under them (|dx_k| < L/2)."""
    return np.abs(np.asarray(params.magnet_x_m) - x_cg) < params.length_m / 2


def gaps(params: TrayParams, pose: FloatArray, x_cg: float) -> FloatArray:
    """Gap under every magnet [m] for pose (z, p, q); meaningful only where covered."""
    dx = np.asarray(params.magnet_x_m) - x_cg
    dz = pose[0] + pose[1] * np.asarray(params.magnet_y_m) - pose[2] * dx
    return params.gap_nom_m - dz


def magnet_forces(params: TrayParams, currents: FloatArray, gap: FloatArray,
                  is_covered: npt.NDArray[np.bool_]) -> FloatArray:
    """f_k = K_mag (i_k / gap_k)^2 [N] where covered, else 0; the gap is floored at the magnet face."""
    g = np.maximum(gap, params.min_force_gap_m)
    return np.where(is_covered, params.k_mag * (currents / g) ** 2, 0.0)


@dataclass
class TrayState:
    """Plant state: pose (z, p, q), its rate, and the 20 coil currents. SI units."""

    pose: FloatArray = field(default_factory=lambda: np.zeros(3))
    rate: FloatArray = field(default_factory=lambda: np.zeros(3))
    currents: FloatArray = field(default_factory=lambda: np.zeros(N_MAGNETS))

    def copy(self) -> TrayState:
        return TrayState(self.pose.copy(), self.rate.copy(), self.currents.copy())


class TrayPlant:
    """The tray rigid body with landing pads, magnets and first-order current loops.

    The mechanical state is integrated with classical RK4 at a fixed step; the current loop
    di/dt = (i_cmd - i) / tau is linear with a constant command over a step, so it is solved exactly and
    evaluated at each RK4 stage time. The travel position x_cg is prescribed: the caller passes its value
    at the start and end of each step and it is interpolated linearly in between.
    """

    def __init__(self, params: TrayParams) -> None:
        # (the compiled kernels are imported where used: TrayParams alone, e.g. the recorder's geometry,
        # needs no numba)
        from plantsim import kernels

        self.params = params
        self._mx = np.asarray(params.magnet_x_m, dtype=float)
        self._my = np.asarray(params.magnet_y_m, dtype=float)
        self._m_inv = np.linalg.inv(params.mass_matrix())
        self._gravity = params.gravity_wrench()
        half_l, half_w = params.length_m / 2, params.width_m / 2
        self._pad_x = np.array([half_l, half_l, -half_l, -half_l])
        self._pad_y = np.array([half_w, -half_w, half_w, -half_w])
        self._pad_lever = np.array([np.ones(4), self._pad_y, -self._pad_x])
        self._half_l, self._half_w = half_l, half_w
        self._pad_floor = -(params.gap_landed_m - params.gap_nom_m)
        self._contact_height = params.gap_nom_m - params.min_force_gap_m
        self._tau = params.coil_time_constant_s
        # Contiguous copies and a constants vector for the compiled step (plantsim/kernels.py).
        c = np.empty(kernels.N_CONST)
        c[kernels.C_HALF_L], c[kernels.C_HALF_W], c[kernels.C_K_MAG] = half_l, half_w, params.k_mag
        c[kernels.C_GAP_NOM], c[kernels.C_MIN_GAP] = params.gap_nom_m, params.min_force_gap_m
        c[kernels.C_PAD_FLOOR], c[kernels.C_CONTACT] = self._pad_floor, self._contact_height
        c[kernels.C_PAD_K], c[kernels.C_PAD_C] = params.pad_stiffness_n_per_m, params.pad_damping_n_s_per_m
        c[kernels.C_TAU], c[kernels.C_I_MAX] = self._tau, params.current_max_a
        self._consts = c
        self._pad_xy = np.ascontiguousarray(np.stack([self._pad_x, self._pad_y], axis=1).ravel())
        self._m_inv_c = np.ascontiguousarray(self._m_inv)
        self._gravity_c = np.ascontiguousarray(self._gravity, dtype=float)
        self.pack = np.concatenate([c, self._gravity_c, self._m_inv_c.ravel(), self._pad_xy, self._mx, self._my])
        """Everything the emulator's fused kernels need, in one array (layout: ``plantsim.kernels.P_*``)."""

    def landed_state(self) -> TrayState:
        """Resting on the pads with the coils off: the static equilibrium of the four pad springs under
        the weight of tray and load (all pads in contact)."""
        k = self.params.pad_stiffness_n_per_m
        lever = self._pad_lever
        stiffness = k * lever @ lever.T
        rhs = k * self._pad_floor * lever.sum(axis=1) + self._gravity
        return TrayState(pose=np.linalg.solve(stiffness, rhs))

    def wrench(self, pose: FloatArray, rate: FloatArray, currents: FloatArray,
               x_cg: float) -> tuple[FloatArray, FloatArray]:
        """Generalised force (z, p, q) on the tray and the magnet forces [N] at one instant."""
        return self._wrench(pose, rate, currents, *self._geometry(x_cg))

    def _geometry(self, x_cg: float) -> tuple[FloatArray, FloatArray]:
        """Lever matrix G (rows 1, y_k, -dx_k; dz = pose @ G) and K_mag on covered magnets (0 elsewhere)."""
        dx = self._mx - x_cg
        lever = np.empty((3, self._mx.shape[0]))
        lever[0] = 1.0
        lever[1] = self._my
        lever[2] = -dx
        return lever, np.where(np.abs(dx) < self.params.length_m / 2, self.params.k_mag, 0.0)

    def _wrench(self, pose: FloatArray, rate: FloatArray, currents: FloatArray, lever: FloatArray,
                k_covered: FloatArray) -> tuple[FloatArray, FloatArray]:
        p = self.params
        dz = pose @ lever
        f = k_covered * (currents / np.maximum(p.gap_nom_m - dz, p.min_force_gap_m)) ** 2
        q_gen = self._gravity + lever @ f
        # Bounds on how far any point of the plate is above / below O, from scalars (cheap): only when
        # a corner may reach the floor or a point may reach a magnet are the contacts evaluated.
        z, tilt = float(pose[0]), abs(float(pose[1])) * self._half_w + abs(float(pose[2])) * self._half_l
        if z - tilt < self._pad_floor:
            # Landing pads: unilateral spring-dampers at the four corners against the floor.
            corner = pose @ self._pad_lever
            corner_rate = rate @ self._pad_lever
            pen = self._pad_floor - corner
            fp = np.where(pen > 0, np.maximum(
                p.pad_stiffness_n_per_m * pen - p.pad_damping_n_s_per_m * corner_rate, 0.0), 0.0)
            q_gen = q_gen + self._pad_lever @ fp
        if z + tilt > self._contact_height:
            # Magnet face: a stiff stop pushing the tray back down where it reaches a magnet.
            fs = np.where((dz > self._contact_height) & (k_covered > 0),
                          -p.pad_stiffness_n_per_m * (dz - self._contact_height), 0.0)
            q_gen = q_gen + lever @ fs
        return q_gen, f

    def accelerations(self, pose: FloatArray, rate: FloatArray, currents: FloatArray, x_cg: float) -> FloatArray:
        """(z'', p'', q'') from M a = Q."""
        q_gen, _ = self.wrench(pose, rate, currents, x_cg)
        out: FloatArray = self._m_inv @ q_gen
        return out

    def forces(self, state: TrayState, x_cg: float) -> FloatArray:
        """Magnet forces [N] on the tray in this state."""
        return self.wrench(state.pose, state.rate, state.currents, x_cg)[1]

    def currents_after(self, currents: FloatArray, command: FloatArray, dt: float) -> FloatArray:
        """Exact first-order current response to a constant (clipped, unipolar) command after dt."""
        target = np.clip(command, 0.0, self.params.current_max_a)
        return target + (currents - target) * math.exp(-dt / self._tau)

    def step(self, state: TrayState, command: FloatArray, dt: float, x_start: float, x_end: float) -> TrayState:
        """Advance by dt [s] holding the current command [A] constant; x_cg goes x_start -> x_end."""
        return self.step_with_forces(state, command, dt, x_start, x_end)[0]

    def step_with_forces(self, state: TrayState, command: FloatArray, dt: float, x_start: float,
                         x_end: float) -> tuple[TrayState, FloatArray]:
        """:meth:`step`, also returning the magnet forces [N] at the start of the step.

        The lever arms use x_cg at the middle of the step for all four stages (x_cg moves at most tens of
        micrometres within a step, which changes no gap measurably), also for the forces returned.
        Computed by the compiled kernel :func:`plantsim.kernels.rk4_step`; :meth:`step_reference` is the
        same step in numpy (the readable definition the kernel is tested against).
        """
        from plantsim import kernels

        n = self._mx.shape[0]
        pose, rate, cur, forces = np.empty(3), np.empty(3), np.empty(n), np.empty(n)
        kernels.rk4_step(np.ascontiguousarray(state.pose, dtype=float), np.ascontiguousarray(state.rate, dtype=float),
                         np.ascontiguousarray(state.currents, dtype=float),
                         np.ascontiguousarray(command, dtype=float), float(dt), 0.5 * (x_start + x_end),
                         self._mx, self._my, self._gravity_c, self._m_inv_c, self._consts, self._pad_xy,
                         pose, rate, cur, forces)
        return TrayState(pose, rate, cur), forces

    def step_reference(self, state: TrayState, command: FloatArray, dt: float, x_start: float,
                       x_end: float) -> tuple[TrayState, FloatArray]:
        """:meth:`step_with_forces` in numpy: the readable definition of the step."""
        target = np.clip(command, 0.0, self.params.current_max_a)
        i0 = state.currents
        decay_half = math.exp(-0.5 * dt / self._tau)
        i_half = target + (i0 - target) * decay_half
        i_full = target + (i0 - target) * (decay_half * decay_half)
        lever, k_covered = self._geometry(0.5 * (x_start + x_end))
        m_inv = self._m_inv
        p0, v0 = state.pose, state.rate
        q1, forces = self._wrench(p0, v0, i0, lever, k_covered)
        a1 = m_inv @ q1
        p2, v2 = p0 + 0.5 * dt * v0, v0 + 0.5 * dt * a1
        a2 = m_inv @ self._wrench(p2, v2, i_half, lever, k_covered)[0]
        p3, v3 = p0 + 0.5 * dt * v2, v0 + 0.5 * dt * a2
        a3 = m_inv @ self._wrench(p3, v3, i_half, lever, k_covered)[0]
        p4, v4 = p0 + dt * v3, v0 + dt * a3
        a4 = m_inv @ self._wrench(p4, v4, i_full, lever, k_covered)[0]
        pose = p0 + dt / 6 * (v0 + 2 * v2 + 2 * v3 + v4)
        rate = v0 + dt / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
        return TrayState(pose, rate, i_full), forces


def min_jerk(t: float, start_s: float, duration_s: float, x0: float, x1: float) -> float:
    """Minimum-jerk position profile from x0 to x1 starting at start_s over duration_s [m]."""
    if t <= start_s:
        return x0
    if t >= start_s + duration_s:
        return x1
    s = (t - start_s) / duration_s
    return x0 + (x1 - x0) * (10 * s**3 - 15 * s**4 + 6 * s**5)
