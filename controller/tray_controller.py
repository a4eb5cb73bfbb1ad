"""The tray controller core: active set, estimator, allocation, PD, pose loops and supervisor.

Pure: :meth:`TrayController.step` takes one sensor frame with its bench time and returns the coil
commands; commands from the operator arrive as method calls with an explicit time. No clock, no I/O.

The per-magnet work of a period (virtual sensors, active set, plausibility gate, Kalman update; bias
currents, PD, command limits, the delay line of applied commands, Kalman predict) runs in two compiled
calls of :mod:`controller.kernels` (``sense_period``, ``act_period``) on state arrays the controller
allocates once; what is scalar or rare (supervisor, pose integrators, fault decisions and their messages,
operator commands) stays here. ``TrayController(params, reference=True)`` runs the readable numpy/filterpy
definition instead (:meth:`TrayController._step_reference`; tested to give the same commands to rounding).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from controller import kernels
from controller.active_set import EdgeRule, initial_active, update_active
from controller.allocation import bias_currents, nominal_forces, qp_bias_currents, uniform_bias_current
from controller.kalman import KalmanTuning, TrayKalman
from controller.pd import GapPd, PdGains
from controller.pose import LocalIntegrators, PoseGains, PoseIntegrators, VirtualInputs, wrench_clamps
from controller.statemachine import LEVITATED, State, Supervisor, SupervisorParams

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

GRAVITY_M_S2 = 9.81
VIRTUAL_SENSOR_MARGIN_M = 0.05   # only magnets this far inside the plate edge run on a predicted gap


@dataclass(frozen=True)
class KindSpec:
    """What a controller kind is made of: its allocation (``controller.kernels.ALLOC_*``), whether it has
    the pose loops (F, F_q, alpha integrators) and whether it has the per-magnet integrators."""

    allocation: int
    pose_loops: bool = False
    local_integrators: bool = False


KINDS: dict[str, KindSpec] = {
    "pd": KindSpec(kernels.ALLOC_UNIFORM),                                  # (a) eq. 1, uniform bias
    "proposed": KindSpec(kernels.ALLOC_FAMILY),                             # (b) position-based forces
    "pose": KindSpec(kernels.ALLOC_FAMILY, pose_loops=True),                # (c) + pose loops (the paper)
    "pose-qp": KindSpec(kernels.ALLOC_QP, pose_loops=True),                 # (d) (c) within the coil limits
    "local-integrators": KindSpec(kernels.ALLOC_FAMILY, local_integrators=True),   # the negative example
}
"""Controller kinds by name. ``pose-qp`` (beyond the paper): the pose loops of (c) on an allocation that
projects the family's forces into the coil limits (:func:`controller.allocation.project_forces`), so it
levels every load the magnets can carry; its integrators are clamped at the wrench bounds of the geometry
(:func:`controller.pose.wrench_clamps`) instead of the family's non-negativity."""
CONTROLLER_KINDS = tuple(KINDS)
POSE_KINDS = tuple(k for k, spec in KINDS.items() if spec.pose_loops)


class ControllerError(ValueError):
    """Bad controller parameters or inputs (the message says what was expected)."""


@dataclass(frozen=True)
class TrayModel:
    """What the controller knows of the rig (not the truth: no load, no sensor bias)."""

    mass_kg: float = 60.0
    length_m: float = 1.0
    width_m: float = 1.0
    k_mag: float = 0.41e-3
    gap_nom_m: float = 5e-3
    gap_landed_m: float = 10e-3
    current_max_a: float = 8.0
    magnet_x_m: tuple[float, ...] = ()
    magnet_y_m: tuple[float, ...] = ()

    def mass_matrix(self) -> FloatArray:
        return np.diag([self.mass_kg, self.mass_kg * self.width_m**2 / 12, self.mass_kg * self.length_m**2 / 12])


@dataclass(frozen=True)
class ControllerParams:
    """Everything the controller needs, validated on construction."""

    kind: str
    dt: float
    model: TrayModel
    delay_samples: int = 1
    pd: PdGains = field(default_factory=PdGains)
    pose: PoseGains = field(default_factory=PoseGains)
    ki_local_a_per_m_s: float = 3.0e4
    edge: EdgeRule = field(default_factory=EdgeRule)
    kalman: KalmanTuning = field(default_factory=KalmanTuning)
    supervisor: SupervisorParams = field(default_factory=SupervisorParams)
    fault_gap_error_m: float = 1.5e-3
    qp_headroom_a: float = 0.1          # pose-qp: bias currents kept within [h, current_max - h] [A]
    min_valid_sensors: int = 6
    min_estimator_sensors: int = 3     # below min_valid_sensors but at least this many: controlled landing
    sensor_gate_m: float = 0.1e-3      # |reading - estimator's prediction| beyond this counts against a sensor
    sensor_gate_count: int = 10        # ... and a sensor whose leaky count reaches this is masked (latched)
    sensor_gate_decay: float = 0.25    # the count falls by this per plausible reading
    encoder_timeout_s: float = 0.1     # position invalid this long: controlled landing
    sensor_grace_s: float = 0.02       # too few sensors this long before the controller acts on it

    def __post_init__(self) -> None:
        if self.kind not in CONTROLLER_KINDS:
            raise ControllerError(f"controller kind {self.kind!r} is unknown; expected one of {CONTROLLER_KINDS}")
        if not self.dt > 0:
            raise ControllerError(f"dt={self.dt!r} must be > 0 s")
        if self.delay_samples < 0:
            raise ControllerError(f"delay_samples={self.delay_samples!r} must be >= 0")
        if not 0 <= self.qp_headroom_a < self.model.current_max_a / 2:
            raise ControllerError(f"qp_headroom_a={self.qp_headroom_a!r} A must be >= 0 and below half the "
                                  f"current limit ({self.model.current_max_a / 2:g} A)")
        if len(self.model.magnet_x_m) == 0 or len(self.model.magnet_x_m) != len(self.model.magnet_y_m):
            raise ControllerError("model.magnet_x_m/magnet_y_m must be non-empty and of equal length")


@dataclass(frozen=True)
class SensorFrame:
    """One period's samples: gap readings [m] (NaN = invalid or no target) and x_cg [m]."""

    t: float
    gap_m: FloatArray
    x_m: float
    x_valid: bool = True


@dataclass(frozen=True)
class ControlOutput:
    """The commands and the controller's view of the period, for telemetry and the trace."""

    current_cmd_a: FloatArray
    bias_current_a: FloatArray
    active: BoolArray
    gap_ref_m: float
    estimate: FloatArray
    virtual: VirtualInputs
    state: State
    fault_reason: str | None


@dataclass
class _Applied:
    command: FloatArray
    bias: FloatArray
    active: BoolArray


class TrayController:
    """Runs one control period per :meth:`step`."""

    def __init__(self, params: ControllerParams, *, reference: bool = False) -> None:
        """``reference``: the numpy/filterpy implementations instead of the compiled kernels."""
        self.params = params
        self.reference = reference
        m = params.model
        self._mx = np.asarray(m.magnet_x_m, dtype=float)
        self._my = np.asarray(m.magnet_y_m, dtype=float)
        self._side = np.ascontiguousarray(np.sign(self._my))
        n = self._mx.shape[0]
        self._n = n
        self._weight_n = m.mass_kg * GRAVITY_M_S2
        self.supervisor = Supervisor(params.supervisor)
        self.spec = KINDS[params.kind]
        qp = self.spec.allocation == kernels.ALLOC_QP
        self.pose = PoseIntegrators(wrench_clamps(params.pose) if qp else params.pose, self._weight_n / 4)
        self.local = LocalIntegrators(params.ki_local_a_per_m_s, n, m.current_max_a)
        self.kalman = TrayKalman(dt=params.dt, tuning=params.kalman, mass_matrix=m.mass_matrix(),
                                 k_mag=m.k_mag, gap_nom_m=m.gap_nom_m, reference=reference)
        self.pose_enabled = self.spec.pose_loops
        self._active: BoolArray | None = None
        zero = _Applied(np.zeros(n), np.zeros(n), np.zeros(n, dtype=bool))
        self._pending: list[_Applied] = [zero] * params.delay_samples
        self._last_gap_m = m.gap_landed_m
        self._move_request: tuple[float, float] | None = None
        self.masked: set[int] = set()         # sensors the plausibility gate took out (until next levitate)
        self._x_invalid_since: float | None = None
        self._few_since: float | None = None
        # The kernel path's per-magnet state (rows F_*/B_* of controller.kernels, see there): allocated
        # once, updated in place every period by kernels.sense_period and kernels.act_period.
        self._fw = np.zeros((kernels.N_FROWS, n))
        self._bw = np.zeros((kernels.N_BROWS, n), dtype=bool)
        self._fw[kernels.F_MX], self._fw[kernels.F_MY], self._fw[kernels.F_SIDE] = self._mx, self._my, self._side
        self._gate = self._fw[kernels.F_GATE]                   # (a view: both paths keep the count there)
        self.pd = GapPd(params.pd, params.dt, n, state=(self._fw[kernels.F_PD_E_PREV], self._fw[kernels.F_PD_D],
                                                        self._bw[kernels.B_PD_WAS_ACTIVE]))
        self._pv = np.zeros(kernels.N_PARAMS)
        pv = self._pv
        pv[kernels.P_GAP_NOM], pv[kernels.P_LENGTH], pv[kernels.P_WEIGHT] = m.gap_nom_m, m.length_m, self._weight_n
        pv[kernels.P_VIRTUAL_HALF] = m.length_m / 2 - VIRTUAL_SENSOR_MARGIN_M
        pv[kernels.P_EDGE_OFF], pv[kernels.P_EDGE_ON] = params.edge.off_threshold_m, params.edge.on_threshold_m
        pv[kernels.P_MIN_VALID], pv[kernels.P_GATE_M] = params.min_valid_sensors, params.sensor_gate_m
        pv[kernels.P_GATE_COUNT], pv[kernels.P_GATE_DECAY] = params.sensor_gate_count, params.sensor_gate_decay
        pv[kernels.P_R_VAR], pv[kernels.P_K_MAG], pv[kernels.P_I_MAX] = self.kalman.r_var, m.k_mag, m.current_max_a
        pv[kernels.P_DT] = params.dt
        pv[kernels.P_PD_BETA], pv[kernels.P_PD_DT] = self.pd.beta, self.pd.dt
        pv[kernels.P_KP], pv[kernels.P_KD] = params.pd.kp_a_per_m, params.pd.kd_a_s_per_m
        pv[kernels.P_QP_HEADROOM] = params.qp_headroom_a
        self._qp = np.zeros(kernels.N_QP_STATE)     # the QP's warm start (both paths keep it here)
        self.qp_iterations = 0                      # Newton iterations of the last period's QP
        d = params.delay_samples
        self._line = np.zeros((d, 2, n))                        # the delay line of _pending: [command, bias]
        self._line_active = np.zeros((d, n), dtype=bool)        # ... and active of each slot
        self._periods = 0                                       # kernel periods stepped (slot period % d)
        self._no_estimate: FloatArray = np.full(6, np.nan)
        self._base_virtual = VirtualInputs(self._weight_n / 4)  # (immutable: shared by every period)

    # --- operator commands (explicit time) -------------------------------------------------------------
    def levitate(self, t: float) -> None:
        self.supervisor.levitate(t, self._last_gap_m)
        self.masked.clear()
        self._bw[kernels.B_MASKED] = False
        self._gate[:] = 0.0
        self.pose.reset()
        self.local.reset()
        self._qp[:] = 0.0

    def land(self, t: float) -> None:
        self.supervisor.land(t)

    def travel(self, t: float, until_s: float) -> None:
        self.supervisor.travel(t, until_s)

    def set_pose_control(self, on: bool) -> None:
        """Pose loops on or off; off resets their integrators (SPEC)."""
        if on and not self.spec.pose_loops:
            raise ControllerError(f"pose control needs a controller kind with pose loops {POSE_KINDS}, this one "
                                  f"is {self.params.kind!r} (start the bench with --set controller.kind=pose)")
        if not on:
            self.pose.reset()
        self.pose_enabled = on

    @property
    def state(self) -> State:
        return self.supervisor.state

    # --- the control period ----------------------------------------------------------------------------
    def step(self, frame: SensorFrame) -> ControlOutput:
        """One control period for the sensor frame (bench time [s], gaps [m], x_cg [m]): the commands."""
        if self.reference:
            return self._step_reference(frame)
        return self._step_kernels(frame.t, frame.gap_m, frame.x_m, frame.x_valid)

    def step_values(self, t: float, gap_m: FloatArray, x_m: float, x_valid: bool = True) -> ControlOutput:
        """:meth:`step` for the fields of a :class:`SensorFrame` (t [s], gap_m [m], x_m [m]), without one."""
        if self.reference:
            return self._step_reference(SensorFrame(t=t, gap_m=gap_m, x_m=x_m, x_valid=x_valid))
        return self._step_kernels(t, gap_m, x_m, x_valid)

    def _step_kernels(self, t: float, gap_m: FloatArray, x_cg: float, x_valid: bool) -> ControlOutput:
        """The period as :meth:`_step_reference` defines it, with the per-magnet work in two compiled
        calls on the controller's own state arrays (:func:`controller.kernels.sense_period` and
        :func:`controller.kernels.act_period`); here only what is scalar or rare."""
        p, m, sup, kf = self.params, self.params.model, self.supervisor, self.kalman
        fw, bw = self._fw, self._bw
        gap_in = np.ascontiguousarray(gap_m, dtype=np.float64)
        if gap_in.shape != (self._n,):
            raise ControllerError(f"gap_m must hold {self._n} readings, got shape {gap_in.shape}")
        sup.advance(t)
        state = sup.state
        levitated = state in LEVITATED
        holding = state is State.LEVITATING or state is State.TRAVELLING
        gap_ref = sup.gap_reference(t)
        has_prev = self._active is not None
        n_first, gap_sum, n_active, n_measured, n_newly, on_virtual, worst = kernels.sense_period(
            gap_in, x_cg, kf.initialized, levitated, holding, has_prev, gap_ref, fw, bw, self._pv, kf.x, kf.P)
        if not has_prev:
            self._active = bw[kernels.B_GEOMETRIC]
        if n_first:
            self._last_gap_m = gap_sum / n_first
        if n_newly:
            self.masked.update(int(k) for k in np.flatnonzero(bw[kernels.B_NEWLY]))
        if levitated and n_measured >= 3 and not kf.initialized:
            active = bw[kernels.B_ACTIVE]
            kf.reset(fw[kernels.F_DZ][active], fw[kernels.F_DX][active], self._my[active])
        estimate = kf.x.copy() if kf.initialized else self._no_estimate.copy()

        if levitated:
            self._check_position(t, x_valid)
            self._check_faults(t, fw[kernels.F_ERROR], n_measured, bw[kernels.B_MEASURED], fw[kernels.F_DX], worst)
            state = sup.state
            levitated = state in LEVITATED
            holding = state is State.LEVITATING or state is State.TRAVELLING

        virtual = self._base_virtual
        if levitated and self.pose_enabled:
            if holding:
                virtual = self.pose.step(heave_error_m=(m.gap_nom_m - gap_ref) - estimate[0],
                                         roll_error_rad=-estimate[2], pitch_error_rad=-estimate[4], dt=p.dt)
            elif state is State.LANDING:
                virtual = self.pose.value  # held, not integrated, while the reference ramps down
        local = levitated and holding and self.spec.local_integrators
        if local:
            fw[kernels.F_LOCAL] = self.local.step(fw[kernels.F_ERROR], bw[kernels.B_ACTIVE], p.dt)
        if not levitated and kf.initialized and state is State.IDLE:
            kf.initialized = False
        self.qp_iterations = kernels.act_period(
            self.spec.allocation, levitated, on_virtual, local, kf.initialized, n_active, virtual.force_n,
            virtual.pitch_force_n, virtual.roll_split, gap_ref, sup.coil_scale(t) if levitated else 0.0, fw, bw,
            self._pv, self._line, self._line_active, self._periods, kf.x, kf.P, kf.mass_matrix_inv, kf.q, self._qp)
        self._periods += 1
        return ControlOutput(current_cmd_a=fw[kernels.F_COMMAND].copy(), bias_current_a=fw[kernels.F_BIAS].copy(),
                             active=bw[kernels.B_ACTIVE].copy(), gap_ref_m=gap_ref, estimate=estimate,
                             virtual=virtual, state=state, fault_reason=sup.fault_reason)

    def _step_reference(self, frame: SensorFrame) -> ControlOutput:
        """The control period in numpy/filterpy: the readable definition the kernel path is tested against."""
        p, m, t = self.params, self.params.model, frame.t
        sup = self.supervisor
        sup.advance(t)
        x_cg = frame.x_m
        # The geometric set (with edge hysteresis) is kept apart from sensor validity, so a magnet whose
        # reading drops out for a sample comes back as soon as it reads again.
        gap = np.asarray(frame.gap_m, dtype=float)
        if self.masked:
            gap = gap.copy()
            gap[list(self.masked)] = np.nan
        virtual_gap: BoolArray | None = None
        if self.kalman.initialized and sup.state in LEVITATED:
            gap, virtual_gap = self._virtual_sensors(gap, x_cg)
        geometric = (initial_active(p.edge, self._mx, x_cg) if self._active is None
                     else update_active(p.edge, self._active, self._mx, x_cg))
        self._active = geometric
        active = geometric & np.isfinite(gap)
        dx = self._mx - x_cg
        n_active = int(np.count_nonzero(active))
        if n_active:
            self._last_gap_m = float(gap[active].mean())   # the active readings are finite

        levitated = sup.state in LEVITATED
        measured, n_measured = active, n_active
        if virtual_gap is not None:
            measured = active & ~virtual_gap
            n_measured = int(np.count_nonzero(measured))
            if n_measured < p.min_valid_sensors or sup.state not in (State.LEVITATING, State.TRAVELLING):
                # Predicted gaps only while enough real ones pin the estimate, and never on a ramp (the
                # feed-forward at a moving reference would pull a tray that is not following it).
                n_active -= int(np.count_nonzero(active & virtual_gap))
                active = measured
                gap = np.where(virtual_gap, np.nan, gap)
                virtual_gap = None
        if sup.state in (State.LEVITATING, State.TRAVELLING) and self.kalman.initialized and n_measured:
            newly = self._gate_sensors(gap, dx, measured)
            if newly.shape[0]:
                gap = gap.copy()
                gap[newly] = np.nan
                active = active.copy()
                active[newly] = False
                measured = active if virtual_gap is None else active & ~virtual_gap
                n_active -= int(newly.shape[0])
                n_measured -= int(newly.shape[0])
        # Estimator: correct with this period's samples (measured sensors only).
        if levitated and n_measured >= 3:
            dz_meas = m.gap_nom_m - gap
            if not self.kalman.initialized:
                self.kalman.reset(dz_meas[active], dx[active], self._my[active])
            else:
                self.kalman.update(dz_meas, dx, self._my, measured)
        estimate = self.kalman.state if self.kalman.initialized else np.full(6, np.nan)

        gap_ref = sup.gap_reference(t)
        error = gap - gap_ref
        if levitated:
            self._check_position(t, frame.x_valid)
            worst = int(np.argmax(np.where(measured, np.abs(error), -1.0)))
            self._check_faults(t, error, n_measured, measured, dx, worst)
            levitated = sup.state in LEVITATED

        virtual = VirtualInputs(self._weight_n / 4)
        if levitated and self.pose_enabled:
            if sup.state in (State.LEVITATING, State.TRAVELLING):
                z_ref = m.gap_nom_m - gap_ref
                virtual = self.pose.step(heave_error_m=z_ref - estimate[0], roll_error_rad=-estimate[2],
                                         pitch_error_rad=-estimate[4], dt=p.dt)
            elif sup.state is State.LANDING:
                virtual = self.pose.value  # held, not integrated, while the reference ramps down
        allocation = self.spec.allocation
        if allocation == kernels.ALLOC_UNIFORM:
            bias = np.where(active, uniform_bias_current(self._weight_n, n_active, gap_ref, m.k_mag), 0.0)
        elif allocation == kernels.ALLOC_QP:
            lam = self._qp[:3].copy()
            bias, self.qp_iterations, self._qp[6] = qp_bias_currents(
                dx, self._my, self._side, active, force_n=virtual.force_n, pitch_force_n=virtual.pitch_force_n,
                roll_split=virtual.roll_split, length_m=m.length_m, gap_ref_m=gap_ref, k_mag=m.k_mag,
                current_max_a=m.current_max_a, headroom_a=p.qp_headroom_a, lam=lam)
            self._qp[:3] = lam
        else:
            fn = nominal_forces(dx, self._side, force_n=virtual.force_n, pitch_force_n=virtual.pitch_force_n,
                                roll_split=virtual.roll_split, length_m=m.length_m)
            bias = np.where(active, bias_currents(fn, gap_ref, m.k_mag), 0.0)

        if levitated:
            feedback = self.pd.step_reference(error, active)
            if self.spec.local_integrators and sup.state in (State.LEVITATING, State.TRAVELLING):
                feedback = feedback + self.local.step(error, active, p.dt)
            raw = (bias + feedback) * sup.coil_scale(t)
            command = np.where(active, np.clip(raw, 0.0, m.current_max_a), 0.0)
            if virtual_gap is not None:
                # A magnet on a predicted gap gets its feed-forward share only: no feedback on an estimate,
                # so an estimator that drifts (a stuck or wrong reading it trusts) cannot pull the tray up.
                on_estimate = active & virtual_gap
                command[on_estimate] = np.minimum(bias[on_estimate] * sup.coil_scale(t), m.current_max_a)
        else:
            self.pd.step_reference(error, np.zeros(self._n, dtype=bool))
            command = np.zeros(self._n)
            if self.kalman.initialized and sup.state is State.IDLE:
                self.kalman.initialized = False

        # Estimator: predict to the next sample with the command that will act over that period.
        self._pending.append(_Applied(command, bias, active))   # (active is this period's own array)
        applied = self._pending.pop(0)
        if self.kalman.initialized:
            self._predict(applied, dx, gap_ref)

        return ControlOutput(current_cmd_a=command, bias_current_a=bias, active=active, gap_ref_m=gap_ref,
                             estimate=estimate, virtual=virtual, state=sup.state,
                             fault_reason=sup.fault_reason)

    def _predict(self, applied: _Applied, dx: FloatArray, gap_ref: float) -> None:
        if not applied.active.any():
            return
        self.kalman.predict_about(dx=dx, dy=self._my, bias_currents_a=applied.bias, command_a=applied.command,
                                  gap0_m=gap_ref, active=applied.active)

    def _virtual_sensors(self, gap: FloatArray, x_cg: float) -> tuple[FloatArray, BoolArray | None]:
        """A magnet well under the tray whose sensor reads nothing (lost, masked, its frame missing) keeps
        working on the gap the estimator predicts there (the prior of this period), so its share of the
        force stays and the pose holds; the estimator itself is corrected only by measured sensors."""
        missing = ~np.isfinite(gap)
        if not missing.any():
            return gap, None
        m = self.params.model
        dx = self._mx - x_cg
        fill = missing & (np.abs(dx) < m.length_m / 2 - VIRTUAL_SENSOR_MARGIN_M)
        if not fill.any():
            return gap, None
        x = self.kalman.state
        predicted = m.gap_nom_m - (x[0] + x[2] * self._my - x[4] * dx)
        out = gap.copy()
        out[fill] = predicted[fill]
        return out, fill

    def _gate_sensors(self, gap: FloatArray, dx: FloatArray, active: BoolArray) -> npt.NDArray[np.intp]:
        """Plausibility: the measured gaps of a rigid tray lie on one plane (heave, roll, pitch). Each
        reading is compared with the least-squares plane through all of them; the sensor that keeps
        disagreeing by more than ``sensor_gate_m`` (biased, noisy, stuck while the tray moves) is masked out
        of the estimator and runs on the predicted gap (see _virtual_sensors), latched until the next
        levitation. Geometry only (no dynamic model), so a mis-modelled command cannot trip it; it needs
        redundancy (at least min_valid_sensors readings for 3 unknowns). Returns the sensors masked now."""
        p = self.params
        idx = np.flatnonzero(active)
        if idx.shape[0] < p.min_valid_sensors:   # too little redundancy to tell which one is wrong
            return idx[:0]
        rows = np.column_stack([np.ones(idx.shape[0]), self._my[idx], -dx[idx]])
        dz = p.model.gap_nom_m - gap[idx]
        coef = np.linalg.solve(rows.T @ rows, rows.T @ dz)
        residual = np.abs(dz - rows @ coef)
        worst = int(np.argmax(residual))   # one bad reading drags the plane: blame only the worst one
        off = np.zeros(idx.shape[0], dtype=bool)
        off[worst] = residual[worst] > p.sensor_gate_m
        g = self._gate[idx] + np.where(off, 1.0, -p.sensor_gate_decay)
        self._gate[idx] = np.maximum(g, 0.0)
        newly = idx[self._gate[idx] >= p.sensor_gate_count]
        self.masked.update(int(k) for k in newly)
        return newly

    def _check_position(self, t: float, x_valid: bool) -> None:
        if x_valid:
            self._x_invalid_since = None
            return
        if self._x_invalid_since is None:
            self._x_invalid_since = t
        elif t - self._x_invalid_since >= self.params.encoder_timeout_s:
            self.supervisor.fault_land(t, f"position encoder invalid for {t - self._x_invalid_since:.3f} s: "
                                          "landing on the ramp (x held at its last reading)")

    def _check_faults(self, t: float, error: FloatArray, n_valid: int, measured: BoolArray, dx: FloatArray,
                      worst: int) -> None:
        """Too few valid sensors (after a grace time): a controlled landing while the measured rows still
        span heave, roll and pitch, else a fault; a measured gap error [m] beyond the instability limit
        (``worst`` is the index of the largest measured |error|): a fault."""
        p = self.params
        if n_valid >= p.min_valid_sensors:
            self._few_since = None
        elif self._few_since is None or t - self._few_since < p.sensor_grace_s:
            # (a few missing frames: the magnets run on predicted gaps meanwhile, see _virtual_sensors)
            self._few_since = t if self._few_since is None else self._few_since
        else:
            reason = (f"only {n_valid} valid gap sensors under the tray, need at least {p.min_valid_sensors}")
            # The estimator still sees heave, roll and pitch if the measured rows [1, dy, -dx] span 3 dims.
            rows = np.column_stack([np.ones(n_valid), self._my[measured], -dx[measured]])
            observable = n_valid >= p.min_estimator_sensors and int(np.linalg.matrix_rank(rows, tol=1e-6)) == 3
            if observable and self.kalman.initialized:
                self.supervisor.fault_land(t, reason + f" (>= {p.min_estimator_sensors} left: landing on the ramp)")
            else:
                self.supervisor.fault(t, reason)
                return
        # (over the measured gaps only: a predicted gap must never hide a real one closing)
        if abs(error[worst]) > p.fault_gap_error_m:
            side = "left" if worst < self._n // 2 else "right"
            self.supervisor.fault(
                t, f"gap error {error[worst] * 1e3:+.2f} mm at {side} magnet #{worst % (self._n // 2) + 1} "
                   f"exceeds the {p.fault_gap_error_m * 1e3:.2f} mm instability limit")
