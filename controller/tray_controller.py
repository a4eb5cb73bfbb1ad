"""The tray controller core: active set, estimator, allocation, PD, pose loops and supervisor.

Pure: :meth:`TrayController.step` takes one sensor frame with its bench time and returns the coil
commands; commands from the operator arrive as method calls with an explicit time. No clock, no I/O.

The per-magnet work of a period (virtual sensors, active set, plausibility gate, Kalman update; bias
currents, PD, command limits, the delay line of applied commands, Kalman predict) runs in two compiled
calls of :mod:`controller.kernels` (``sense_period``, ``act_period``) on state arrays the controller
allocates once; what is scalar or rare (supervisor, pose integrators, fault decisions and their messages,
operator commands) stays here. :class:`ReferenceTrayController` (a subclass, below) is the readable
numpy/filterpy definition of the same period (its :meth:`~ReferenceTrayController.step`, with
:class:`controller.kalman.ReferenceTrayKalman`): the oracle the kernel path is tested against
(``tests/controller/test_kernels.py``: the same commands to rounding), and what ``bench/perf_controller_step.py``
times the kernels against.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import numpy.typing as npt

from controller import kernels, laws
from controller.active_set import EdgeRule, initial_active, update_active
from controller.allocation import bias_currents, nominal_forces, qp_bias_currents, uniform_bias_current
from controller.kalman import KalmanTuning, ReferenceTrayKalman, TrayKalman
from controller.pd import GapPd, PdGains
from controller.pose import LocalIntegrators, PoseGains, PoseIntegrators, VirtualInputs, blend, wrench_clamps
from controller.statemachine import LEVITATED, State, Supervisor, SupervisorParams

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

GRAVITY_M_S2 = 9.81
VIRTUAL_SENSOR_MARGIN_M = 0.05   # only magnets this far inside the plate edge run on a predicted gap
PAD_ALLOWANCE_M = 0.3e-3    # on a ramp a tray on its pads sits up to this far below the landed gap (pad compression)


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


def first_argmax(values: Sequence[float]) -> int:
    """``int(np.argmax(values))`` for a short list of floats, without building an array (a period's hot
    path): the index of the first NaN if there is one (numpy's rule), else of the first largest value."""
    best = 0
    for i, v in enumerate(values):
        if v != v:                 # NaN
            return i
        if v > values[best]:
            best = i
    return best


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
class TripEnvelope:
    """The instability trip: the pose errors (heave [m], roll, pitch [rad] of the plane through the
    measured gaps, from the reference pose) that the loop's response to the reference and to any load it
    must carry can explain at the nominal gap. Beyond them the controller drops the tray. They scale with
    the gap reference above the nominal gap (the PD's stiffness falls as 1 / gap, the errors grow with
    it); on the lift and landing ramps a tray (partly) resting on its pads is explained too. Whatever the
    envelope, a measured gap below ``min_gap_m`` (the tray rising into the magnet faces) trips.
    ``bench.params.trip_envelope`` derives one from the model (``controller.stability``); the default
    here is the bench's former fixed limit (1.5 mm at the plate edge) and carries no load."""

    heave_m: float = 1.5e-3
    roll_rad: float = 3.0e-3
    pitch_rad: float = 3.0e-3
    min_gap_m: float = 2.0e-3
    """Floor [m] of the gap a magnet would close to if the coils went off now (its gap minus its stopping
    distance at its closing speed: reaction, then gravity alone; see kernels.stopping_gap)."""
    reaction_s: float = 2.5e-3
    """Command delay plus coil decay [s] before switching off takes effect."""
    drop_speed_m_s: float = 0.04
    """On the landing ramp (where a tray resting on its pads is explained): two measured gap errors
    opening faster than this [m/s] are the tray falling, not landing under control (measured at MIL: at
    most 5.5 mm/s bare, 14 mm/s with 30 kg at (0.3, 0.3) m, 18 mm/s for the just unstable two-sample
    delay; a side whose driver trips 0.48 mm above the pads passes 40 mm/s 3 ms after, 3 ms before its
    touch-down at 108 mm/s, where 100 mm/s saw it only after). ``bench.params.drop_speed`` raises it
    above the sensors' noise. Higher up the limit is the speed a fall reaches over the height left to
    the pads, sqrt(2 g h), up to ``drop_speed_high_m_s``."""
    drop_speed_high_m_s: float = 0.1
    """The landing ramp's drop speed [m/s] well above the pads (where a side that sags and is caught, as
    after 18 ms without its gap frame and 20 kg on it, passes 40 mm/s; a side whose coils went off
    passes 100 mm/s ~10 ms after and reaches the pads at ~350 mm/s)."""
    load_mass_kg: float = 0.0
    """The heaviest load the envelope was computed for [kg] (for the message)."""

    def limits(self, gap_ref_m: float, gap_nom_m: float) -> tuple[float, float, float]:
        """(heave [m], roll [rad], pitch [rad]) at the gap reference [m]."""
        k = max(1.0, gap_ref_m / gap_nom_m)
        return self.heave_m * k, self.roll_rad * k, self.pitch_rad * k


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
    qp_headroom_a: float = 0.1          # pose-qp: bias currents kept within [h, current_max - h] [A]
    trip: TripEnvelope = field(default_factory=TripEnvelope)
    lift_refusal: str | None = None    # why this loop must not be energised (a stability check's verdict)
    min_valid_sensors: int = 6
    min_estimator_sensors: int = 3     # below min_valid_sensors but at least this many: controlled landing
    sensor_gate_m: float = 0.1e-3      # |reading - estimator's prediction| beyond this counts against a sensor
    sensor_gate_count: int = 10        # ... and a sensor whose leaky count reaches this is masked (latched)
    sensor_gate_decay: float = 0.25    # the count falls by this per plausible reading
    encoder_timeout_s: float = 0.1     # position invalid this long: controlled landing
    sensor_grace_s: float = 0.02       # too few sensors this long before the controller acts on it
    pose_release_s: float = 0.5        # pose control off: virtual inputs ramp to the plain ones this long [s]

    def __post_init__(self) -> None:
        if self.kind not in CONTROLLER_KINDS:
            problem = laws.kind_problem(self.kind)    # a plugin law (controller.laws), loadable here
            if problem is not None:
                raise ControllerError(f"controller kind {self.kind!r}: {problem}")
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


def _law_setup(params: ControllerParams) -> laws.LawSetup:
    m = params.model
    return laws.LawSetup(n_magnets=len(m.magnet_x_m), magnet_x_m=tuple(m.magnet_x_m), magnet_y_m=tuple(m.magnet_y_m),
                         dt_s=params.dt, mass_kg=m.mass_kg, k_mag=m.k_mag, gap_nom_m=m.gap_nom_m,
                         gap_landed_m=m.gap_landed_m, current_max_a=m.current_max_a,
                         kp_a_per_m=params.pd.kp_a_per_m, kd_a_s_per_m=params.pd.kd_a_s_per_m,
                         derivative_cutoff_hz=params.pd.derivative_cutoff_hz, delay_samples=params.delay_samples)


class TrayController:
    """Runs one control period per :meth:`step`, in the compiled kernels (:class:`ReferenceTrayController`
    is the same controller in numpy/filterpy)."""

    _kalman_type: ClassVar[type[TrayKalman]] = TrayKalman
    """The estimator's class (:class:`ReferenceTrayController` runs the numpy/filterpy one)."""

    def __init__(self, params: ControllerParams) -> None:
        self.params = params
        m = params.model
        self._mx = np.asarray(m.magnet_x_m, dtype=float)
        self._my = np.asarray(m.magnet_y_m, dtype=float)
        self._side = np.ascontiguousarray(np.sign(self._my))
        n = self._mx.shape[0]
        self._n = n
        self._weight_n = m.mass_kg * GRAVITY_M_S2
        self.supervisor = Supervisor(params.supervisor)
        # A plugin law (controller.laws): the bench's machinery as for pd (its uniform bias is the
        # estimator's operating point and the feed-forward of a magnet on a predicted gap), its commands the law's.
        self.law_ref = None if params.kind in KINDS else laws.resolve(params.kind)
        self.law = None if self.law_ref is None else self.law_ref.factory(_law_setup(params))
        self.spec = KINDS[params.kind] if self.law_ref is None else KindSpec(kernels.ALLOC_UNIFORM)
        self._law_on = False                  # the law has been reset for a lift and not yet stopped
        qp = self.spec.allocation == kernels.ALLOC_QP
        self.pose = PoseIntegrators(wrench_clamps(params.pose) if qp else params.pose, self._weight_n / 4)
        self.local = LocalIntegrators(params.ki_local_a_per_m_s, n, m.current_max_a)
        self.kalman = self._kalman_type(dt=params.dt, tuning=params.kalman, mass_matrix=m.mass_matrix(),
                                        k_mag=m.k_mag, gap_nom_m=m.gap_nom_m)
        self.pose_enabled = self.spec.pose_loops or (self.law_ref is not None and self.law_ref.pose_control)
        self._active: BoolArray | None = None
        self._last_gap_m = m.gap_landed_m
        self._move_request: tuple[float, float] | None = None
        self.masked: set[int] = set()         # sensors the plausibility gate took out (until next levitate)
        self._x_invalid_since: float | None = None
        self._few_since: float | None = None
        self._unpinned_since: float | None = None   # first period on predicted gaps the measured do not pin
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
        pv[kernels.P_VIRTUAL_HALF] = params.edge.off_threshold_m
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
        pv[kernels.P_MIN_EST] = params.min_estimator_sensors
        d = params.delay_samples
        self._line = np.zeros((d, 2, n))                        # the delay line of applied commands: [command, bias]
        self._line_active = np.zeros((d, n), dtype=bool)        # ... and active of each slot
        self._periods = 0                                       # kernel periods stepped (slot period % d)
        # the estimate while the loop is off (see _rest_estimate): the tray on its pads until a reading says
        self._rest: FloatArray = np.zeros(6)
        self._rest[0] = m.gap_nom_m - m.gap_landed_m
        self._rest_fit = np.zeros(3)
        self._pose_error = np.zeros(3)                          # (the trip's plane fit, scratch)
        self._stop = np.zeros(2)                                # (the trip's stopping gap and speed, scratch)
        self._base_virtual = VirtualInputs(self._weight_n / 4)  # (immutable: shared by every period)
        self._release: tuple[float | None, VirtualInputs] | None = None   # pose control's release: (t0, from)
        self._last_t = 0.0                                                 # the last period's bench time [s]

    # --- operator commands (explicit time) -------------------------------------------------------------
    def levitate(self, t: float) -> None:
        """Lift (ControllerError naming why if the loop must not be energised, see ``lift_refusal``)."""
        if self.params.lift_refusal is not None:
            raise ControllerError(self.params.lift_refusal)
        self.supervisor.levitate(t, self._last_gap_m)
        self.masked.clear()
        self._bw[kernels.B_MASKED] = False
        self._gate[:] = 0.0
        self.pose.reset()
        self.local.reset()
        self._qp[:] = 0.0
        if self.law is not None:
            self.law.reset(t, "lift")
            self._law_on = True

    def land(self, t: float) -> None:
        self.supervisor.land(t)

    def travel(self, t: float, until_s: float) -> None:
        self.supervisor.travel(t, until_s)

    def set_pose_control(self, on: bool) -> None:
        """Pose loops on or off; off resets their integrators, and the virtual inputs ramp from the loops'
        last output to the plain allocation's over ``pose_release_s`` (bumpless; 0: a step)."""
        if on and self.law_ref is not None:
            if not self.law_ref.pose_control:
                raise ControllerError(f"pose control: the control law {self.law_ref.target} does not take it "
                                      "(its class has no pose_control = True, docs/control-laws.md)")
        elif on and not self.spec.pose_loops:
            raise ControllerError(f"pose control needs a controller kind with pose loops {POSE_KINDS}, this one "
                                  f"is {self.params.kind!r} (start the bench with --set controller.kind=pose)")
        if not on and self.pose_enabled:
            # Bumpless: the virtual inputs ramp from the loops' last output to the plain allocation's over
            # pose_release_s (from the next period). A step there swung a 27 kg load levelled at a corner
            # through the trip on its way to the tilted equilibrium, and dropped the tray.
            release = self._released(self._last_t)
            self._release = (None, release if release is not None else self.pose.value)
            self.pose.reset()
        elif on and not self.pose_enabled:
            released = self._released(self._last_t)
            if released is not None:
                self.pose.start_from(released)   # back on while releasing: from where the ramp is
            self._release = None
        self.pose_enabled = on

    def _released(self, t: float) -> VirtualInputs | None:
        """The virtual inputs of pose control's release at bench time t [s], or None (no release on)."""
        if self._release is None or self.params.pose_release_s <= 0.0:
            return None
        t0, start = self._release
        if t0 is None:
            self._release = (t, start)
            t0 = t
        f = (t - t0) / self.params.pose_release_s
        if f >= 1.0:
            self._release = None
            return None
        return blend(start, self._base_virtual, max(0.0, f))

    @property
    def state(self) -> State:
        return self.supervisor.state

    # --- the control period ----------------------------------------------------------------------------
    def step(self, frame: SensorFrame) -> ControlOutput:
        """One control period for the sensor frame (bench time [s], gaps [m], x_cg [m]): the commands."""
        return self._step_kernels(frame.t, frame.gap_m, frame.x_m, frame.x_valid)

    def step_values(self, t: float, gap_m: FloatArray, x_m: float, x_valid: bool = True) -> ControlOutput:
        """:meth:`step` for the fields of a :class:`SensorFrame` (t [s], gap_m [m], x_m [m]), without one."""
        return self._step_kernels(t, gap_m, x_m, x_valid)

    def _step_kernels(self, t: float, gap_m: FloatArray, x_cg: float, x_valid: bool) -> ControlOutput:
        """The period as :meth:`ReferenceTrayController.step` defines it, with the per-magnet work in two compiled
        calls on the controller's own state arrays (:func:`controller.kernels.sense_period` and
        :func:`controller.kernels.act_period`); here only what is scalar or rare."""
        p, m, sup, kf = self.params, self.params.model, self.supervisor, self.kalman
        fw, bw = self._fw, self._bw
        gap_in = np.ascontiguousarray(gap_m, dtype=np.float64)
        if gap_in.shape != (self._n,):
            raise ControllerError(f"gap_m must hold {self._n} readings, got shape {gap_in.shape}")
        sup.advance(t)
        self._last_t = t
        state = sup.state
        levitated = state in LEVITATED
        holding = state is State.LEVITATING or state is State.TRAVELLING
        gap_ref = sup.gap_reference(t)
        has_prev = self._active is not None
        ride_through = self._riding_through(t, levitated)
        (n_first, gap_sum, n_active, n_measured, n_newly, on_virtual, worst, n_edge,
         unpinned) = kernels.sense_period(gap_in, x_cg, kf.initialized, levitated, has_prev, ride_through, gap_ref,
                                          fw, bw, self._pv, kf.x, kf.P)
        self._note_unpinned(t, unpinned)
        if not has_prev:
            self._active = bw[kernels.B_GEOMETRIC]
        if n_first:
            self._last_gap_m = gap_sum / n_first
        if n_newly:
            self.masked.update(int(k) for k in np.flatnonzero(bw[kernels.B_NEWLY]))
        if levitated and n_measured >= 3 and not kf.initialized:
            active = bw[kernels.B_ACTIVE]
            kf.reset(fw[kernels.F_DZ][active], fw[kernels.F_DX][active], self._my[active])
        estimate = kf.x.copy() if kf.initialized else self._rest_estimate(gap_in, x_cg)

        if levitated:
            self._check_position(t, x_valid)
            self._check_faults(t, fw[kernels.F_ERROR], n_measured, bw[kernels.B_MEASURED], fw[kernels.F_DX], worst,
                               gap_ref, fw[kernels.F_GAP], n_edge)
            state = sup.state
            levitated = state in LEVITATED
            holding = state is State.LEVITATING or state is State.TRAVELLING

        virtual = self._base_virtual
        if levitated and self.pose_enabled and self.law is None:
            if holding:
                virtual = self.pose.step(heave_error_m=(m.gap_nom_m - gap_ref) - estimate[0],
                                         roll_error_rad=-estimate[2], pitch_error_rad=-estimate[4], dt=p.dt)
            elif state is State.LANDING:
                virtual = self.pose.value  # held, not integrated, while the reference ramps down
        elif self._release is not None:
            released = self._released(t) if levitated else None
            self._release = self._release if released is not None else None
            virtual = released if released is not None else virtual
        local = levitated and holding and self.spec.local_integrators
        if local:
            fw[kernels.F_LOCAL] = self.local.step(fw[kernels.F_ERROR], bw[kernels.B_ACTIVE], p.dt)
        if not levitated and kf.initialized:
            kf.initialized = False     # the loop is off (FAULT, IDLE): no model to predict with, no estimate
        if self.law is not None:
            self._act_law(t, levitated, on_virtual, kf.initialized, n_active, gap_ref, x_cg, x_valid, estimate)
            self._periods += 1
            return ControlOutput(current_cmd_a=fw[kernels.F_COMMAND].copy(), bias_current_a=fw[kernels.F_BIAS].copy(),
                                 active=bw[kernels.B_ACTIVE].copy(), gap_ref_m=gap_ref, estimate=estimate,
                                 virtual=virtual, state=sup.state, fault_reason=sup.fault_reason)
        self.qp_iterations = kernels.act_period(
            self.spec.allocation, levitated, on_virtual, local, kf.initialized, n_active, virtual.force_n,
            virtual.pitch_force_n, virtual.roll_split, gap_ref, sup.coil_scale(t) if levitated else 0.0, fw, bw,
            self._pv, self._line, self._line_active, self._periods, kf.x, kf.P, kf.mass_matrix_inv, kf.q, self._qp)
        self._periods += 1
        return ControlOutput(current_cmd_a=fw[kernels.F_COMMAND].copy(), bias_current_a=fw[kernels.F_BIAS].copy(),
                             active=bw[kernels.B_ACTIVE].copy(), gap_ref_m=gap_ref, estimate=estimate,
                             virtual=virtual, state=state, fault_reason=sup.fault_reason)

    def _act_law(self, t: float, levitated: bool, on_virtual: bool, kf_on: bool, n_active: int, gap_ref: float,
                 x_cg: float, x_valid: bool, estimate: FloatArray) -> None:
        """The acting half of a period for a plugin law (controller.laws): as kernels.act_period for
        ``pd``, with the law's currents in place of bias + PD. The bench keeps its own: the uniform bias
        (the estimator's operating point; a magnet on a predicted gap gets its force-neutral share of it,
        not the law's command), the PD's derivative filter (the trip's closing speed), the coil scale of
        the landing ramp, 0 A on inactive magnets, the current limits, the delay line and the predict."""
        p, m, sup, kf = self.params, self.params.model, self.supervisor, self.kalman
        fw, bw, pv = self._fw, self._bw, self._pv
        active = bw[kernels.B_ACTIVE]
        bias, command = fw[kernels.F_BIAS], fw[kernels.F_COMMAND]
        share = gap_ref * math.sqrt(self._weight_n / (n_active * m.k_mag)) if n_active > 0 else 0.0
        np.copyto(bias, np.where(active, share, 0.0))
        on_reading = bw[kernels.B_MEASURED] if levitated else bw[kernels.B_NONE]   # (the PD on real readings)
        kernels.pd_step(fw[kernels.F_ERROR], on_reading, fw[kernels.F_PD_E_PREV], fw[kernels.F_PD_D],
                        bw[kernels.B_PD_WAS_ACTIVE], pv[kernels.P_PD_BETA], pv[kernels.P_PD_DT], pv[kernels.P_KP],
                        pv[kernels.P_KD], fw[kernels.F_FEEDBACK])
        out = None
        if levitated and self.law is not None:
            virtual = bw[kernels.B_VIRTUAL] if on_virtual else bw[kernels.B_NONE]
            valid = active & bw[kernels.B_MEASURED] & ~virtual
            inp = laws.LawInput(t=t, dt=p.dt, gap_m=np.where(valid, fw[kernels.F_GAP], np.nan), valid=valid,
                                active=active.copy(), x_m=x_cg, x_valid=x_valid, state=sup.state, gap_ref_m=gap_ref,
                                pose_control=self.pose_enabled, estimate=estimate.copy())
            try:
                out = np.asarray(self.law.step(inp), dtype=np.float64)
                why = (f"returned shape {out.shape}, expected ({self._n},) currents [A]" if out.shape != (self._n,)
                       else "returned a non-finite current" if not np.all(np.isfinite(out)) else None)
            except Exception as exc:      # the law is the user's: any error of it is a fault, not a crash
                why = f"raised {type(exc).__name__}: {exc}"
            if why is not None:
                sup.fault(t, f"control law {self.law_ref.target if self.law_ref else '?'} {why}")
                out = None
        if out is not None:
            scale = sup.coil_scale(t)
            np.copyto(command, np.where(active, np.clip(out * scale, 0.0, m.current_max_a), 0.0))
            if on_virtual:
                on_est = active & bw[kernels.B_VIRTUAL]
                command[on_est] = np.minimum(bias[on_est] * scale * (fw[kernels.F_GAP][on_est] / gap_ref),
                                             m.current_max_a)
        else:
            command[:] = 0.0
        if self._law_on and (out is None or sup.state not in LEVITATED):
            self._law_on = False
            if self.law is not None:
                self.law.reset(t, "fault" if sup.state is State.FAULT else "land")
        # the delay line of applied commands and the predict with the one that acts next (as act_period)
        depth = self._line.shape[0]
        slot = self._periods % depth if depth else 0
        if depth == 0:
            a_cmd, a_bias, a_active = command, bias, active
        else:
            a_cmd, a_bias = self._line[slot, kernels.L_COMMAND], self._line[slot, kernels.L_BIAS]
            a_active = self._line_active[slot]
        if kf_on and kf.initialized and a_active.any():
            kernels.kf_predict(kf.x, kf.P, fw[kernels.F_DX], fw[kernels.F_MY], a_bias, a_cmd, a_active, gap_ref,
                               pv[kernels.P_GAP_NOM], pv[kernels.P_K_MAG], kf.mass_matrix_inv, pv[kernels.P_DT], kf.q)
        if depth:
            self._line[slot, kernels.L_COMMAND] = command
            self._line[slot, kernels.L_BIAS] = bias
            self._line_active[slot] = active

    def _rest_estimate(self, gap_m: FloatArray, x_cg: float) -> FloatArray:
        """The estimate while the Kalman filter is off (IDLE, FAULT: no loop, so no model to predict with;
        predicting on regardless diverged to 1e6 m and then NaN): the pose the valid readings say (their
        least-squares plane, at rest: rates 0), else the last such pose (the tray on its pads before the
        first reading). Finite whatever the readings (NaN, inf, a lost position: the last pose)."""
        gap = np.asarray(gap_m, dtype=np.float64)
        on = np.isfinite(gap)
        if self.masked:
            on[list(self.masked)] = False
        dz = np.where(on, self.params.model.gap_nom_m - np.where(on, gap, 0.0), 0.0)
        fit = self._rest_fit
        if math.isfinite(x_cg) and kernels.plane_fit(dz, on, np.ascontiguousarray(self._mx - x_cg), self._my, fit):
            rest = self._rest
            rest[:] = 0.0
            rest[0], rest[2], rest[4] = fit
        return self._rest.copy()

    def _riding_through(self, t: float, levitated: bool) -> bool:
        """Whether magnets without a reading may stay on the predicted gap at bench time t [s] although the
        measured ones do not pin the estimate (a whole side's sample frame missing: roll unobservable): for
        ``sensor_grace_s`` from the first such period, the time the controller rides a short outage
        through before it acts on too few sensors (``_check_faults``). Switching that side off instead
        dropped it: 20 lost frames of one side's gaps, at hover, dropped the tray at 445 mm/s."""
        if not levitated:
            self._unpinned_since = None
            return False
        return self._unpinned_since is None or t - self._unpinned_since < self.params.sensor_grace_s

    def _note_unpinned(self, t: float, unpinned: bool) -> None:
        if not unpinned:
            self._unpinned_since = None
        elif self._unpinned_since is None:
            self._unpinned_since = t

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
                      worst: int, gap_ref: float, gap: FloatArray, n_edge: int = 0) -> None:
        """Too few valid sensors (after a grace time): a controlled landing while the measured rows still
        span heave, roll and pitch, else a fault. The count is of real readings of the plate: the measured
        ones and those of the ``n_edge`` magnets entering or leaving at the plate's edge, outside the
        active set (as the tray travels, the magnet leaving switches off 1 mm before its sensor loses the
        plate and the one entering switches on 3 mm after its sensor finds it: without them a single lost
        sensor made every switching a 'too few sensors' landing at a slow move). Then the instability trip
        over the measured gaps only (a
        predicted gap must never hide a real one closing; ``worst`` is the index of the largest measured
        |error| [m]): a fault when the pose of the plane through them departs from the reference pose by
        more than the trip envelope allows at this gap reference [m], or a gap [m] is below its floor."""
        p = self.params
        measured = np.ascontiguousarray(measured)
        dx = np.ascontiguousarray(dx)
        n_valid_m = n_valid
        n_valid = n_valid + n_edge
        if n_valid >= p.min_valid_sensors:
            self._few_since = None
        elif self._few_since is None or t - self._few_since < p.sensor_grace_s:
            # (a few missing frames: the magnets run on predicted gaps meanwhile, see kernels.sense_period)
            self._few_since = t if self._few_since is None else self._few_since
        else:
            reason = (f"only {n_valid} valid gap sensors under the tray, need at least {p.min_valid_sensors}")
            # The estimator still sees heave, roll and pitch if the measured rows [1, dy, -dx] span 3 dims.
            if kernels.pose_observable(measured, dx, self._my, p.min_estimator_sensors) and self.kalman.initialized:
                self.supervisor.fault_land(t, reason + f" (>= {p.min_estimator_sensors} left: landing on the ramp)")
            else:
                self.supervisor.fault(t, reason)
                return
        if n_valid_m == 0:
            return
        named = self._magnet_name
        trip = p.trip
        fw, bw, stop = self._fw, self._bw, self._stop
        low = kernels.stopping_gap(np.ascontiguousarray(gap), np.ascontiguousarray(error), measured,
                                   fw[kernels.F_PD_E_PREV], fw[kernels.F_PD_D], bw[kernels.B_PD_WAS_ACTIVE],
                                   self.pd.beta, p.dt, trip.reaction_s, GRAVITY_M_S2, stop)
        if low >= 0 and stop[0] < trip.min_gap_m:
            moving = (f" closing at {stop[1] * 1e3:.0f} mm/s: off now it would close to {stop[0] * 1e3:.2f} mm,"
                      if stop[1] > 0 else "")
            self.supervisor.fault(t, f"gap {gap[low] * 1e3:.2f} mm at {named(low)}{moving} below the "
                                     f"{trip.min_gap_m * 1e3:.2f} mm instability limit (the magnet faces)")
            return
        if self.supervisor.state is State.LANDING:
            # ... in position, not in speed (a coil driver tripping on the landing ramp dropped a side at
            # 346 mm/s, unseen, and land replied 'landed'). (On the lift ramp the oscillation of an
            # unstable loop opens gaps this fast too: the envelope and the floor name it an instability.)
            e_prev = np.where(bw[kernels.B_PD_WAS_ACTIVE], fw[kernels.F_PD_E_PREV], error)
            d = fw[kernels.F_PD_D] + self.pd.beta * ((error - e_prev) / p.dt - fw[kernels.F_PD_D])
            # The speed a fall reaches over the height left to the pads: near them (a driver tripping late
            # in the ramp) a fall touches down before it could pass the 100 mm/s that names a fall higher
            # up, where a sag the loop recovers (a side's frames lost for 18 ms, 20 kg) passes 40 mm/s.
            # Two gaps, not one: a side that falls opens all its gaps together, one sensor's glitch one.
            left_m = np.maximum(p.model.gap_landed_m - gap, 0.0)
            limit = np.maximum(trip.drop_speed_m_s, np.minimum(trip.drop_speed_high_m_s,
                                                               np.sqrt(2.0 * GRAVITY_M_S2 * left_m)))
            excess = np.where(measured, d - limit, -np.inf)
            order = np.argsort(excess)
            fast, second = int(order[-1]), int(order[-2])
            if excess[second] > 0.0:
                self.supervisor.fault(t, f"dropping: the gaps at {named(fast)} and {named(second)} open at "
                                         f"{d[fast] * 1e3:.0f} and {d[second] * 1e3:.0f} mm/s on the landing "
                                         f"ramp, {left_m[second] * 1e3:.2f} mm above the pads, faster than the "
                                         f"{limit[second] * 1e3:.0f} mm/s of a controlled landing there")
                return
        pose = self._pose_error
        if not kernels.plane_fit(np.ascontiguousarray(-error), measured, dx, self._my, pose):
            return
        lim = list(trip.limits(gap_ref, p.model.gap_nom_m))
        down = lim[0]
        if self.supervisor.state in (State.LIFTING, State.LANDING):
            # on a ramp the tray may rest on (some of) its pads: a fall to them is explained
            pads = max(0.0, p.model.gap_landed_m - gap_ref) + PAD_ALLOWANCE_M
            down = max(down, pads)
            lim[1] = max(lim[1], pads / (p.model.width_m / 2))
            lim[2] = max(lim[2], pads / (p.model.length_m / 2))
        over = [(pose[0] - lim[0]) / lim[0], (-pose[0] - down) / down,
                (abs(pose[1]) - lim[1]) / lim[1], (abs(pose[2]) - lim[2]) / lim[2]]
        axis = first_argmax(over)
        if over[axis] <= 0:
            return
        what = [f"heave error {pose[0] * 1e3:+.2f} mm beyond {lim[0] * 1e3:.2f} mm",
                f"heave error {pose[0] * 1e3:+.2f} mm beyond {-down * 1e3:.2f} mm",
                f"roll error {pose[1] * 1e3:+.2f} mrad beyond {lim[1] * 1e3:.2f} mrad",
                f"pitch error {pose[2] * 1e3:+.2f} mrad beyond {lim[2] * 1e3:.2f} mrad"][axis]
        load = f"a load up to {trip.load_mass_kg:g} kg" if trip.load_mass_kg > 0 else "no load"
        self.supervisor.fault(
            t, f"gap error {error[worst] * 1e3:+.2f} mm at {named(worst)}: {what}, the instability limit (what "
               f"the reference and {load} explain at the {gap_ref * 1e3:.2f} mm gap reference)")

    def _magnet_name(self, k: int) -> str:
        half = self._n // 2
        return f"{'left' if k < half else 'right'} magnet #{k % half + 1}"


class ReferenceTrayController(TrayController):
    """:class:`TrayController` with the control period in numpy/filterpy (:meth:`step`, and the
    :class:`controller.kalman.ReferenceTrayKalman` estimator): the readable definition the kernel path
    is tested against, to rounding (docs/performance.md has both paths' times).

    A subclass in this module rather than a module of its own: it shares the core's state (supervisor,
    pose and local integrators, PD, masks, the rows ``_fw``/``_bw`` where both paths keep the held
    feedback and the gate counts, the QP's warm start) and its scalar helpers (faults, the rest
    estimate, the ride-through); only the per-magnet period differs, so each class holds one
    implementation of it and the core no flag. A plugin law (``controller.laws``) runs the core's path
    here too: the reference defines the built-in kinds' period only."""

    _kalman_type = ReferenceTrayKalman

    def __init__(self, params: ControllerParams) -> None:
        super().__init__(params)
        n = self._n
        zero = _Applied(np.zeros(n), np.zeros(n), np.zeros(n, dtype=bool))
        self._pending: list[_Applied] = [zero] * params.delay_samples   # the delay line of applied commands

    def step(self, frame: SensorFrame) -> ControlOutput:
        """One control period for the sensor frame (bench time [s], gaps [m], x_cg [m]): the commands."""
        if self.law is not None:
            return super().step(frame)
        return self._step_reference(frame)

    def step_values(self, t: float, gap_m: FloatArray, x_m: float, x_valid: bool = True) -> ControlOutput:
        """:meth:`step` for the fields of a :class:`SensorFrame` (t [s], gap_m [m], x_m [m]), without one."""
        if self.law is not None:
            return super().step_values(t, gap_m, x_m, x_valid)
        return self._step_reference(SensorFrame(t=t, gap_m=gap_m, x_m=x_m, x_valid=x_valid))

    def _step_reference(self, frame: SensorFrame) -> ControlOutput:
        """The control period in numpy/filterpy: the readable definition the kernel path is tested against."""
        p, m, t = self.params, self.params.model, frame.t
        sup = self.supervisor
        sup.advance(t)
        self._last_t = t
        x_cg = frame.x_m
        # The geometric set (with edge hysteresis) is kept apart from sensor validity, so a magnet whose
        # reading drops out for a sample comes back as soon as it reads again.
        gap = np.asarray(frame.gap_m, dtype=float)
        if self.masked:
            gap = gap.copy()
            gap[list(self.masked)] = np.nan
        readings = np.isfinite(gap)
        virtual_gap: BoolArray | None = None
        if self.kalman.initialized and sup.state in LEVITATED:
            gap, virtual_gap = self._virtual_sensors(gap, x_cg)
        geometric = (initial_active(p.edge, self._mx, x_cg) if self._active is None
                     else update_active(p.edge, self._active, self._mx, x_cg))
        self._active = geometric
        active = geometric & np.isfinite(gap)
        n_edge = int(np.count_nonzero(~active & readings))   # (real readings outside the active set)
        dx = self._mx - x_cg
        n_active = int(np.count_nonzero(active))
        if n_active:
            self._last_gap_m = float(gap[active].mean())   # the active readings are finite

        levitated = sup.state in LEVITATED
        measured, n_measured = active, n_active
        ride_through = self._riding_through(frame.t, levitated)
        unpinned = False
        if virtual_gap is not None:
            measured = active & ~virtual_gap
            n_measured = int(np.count_nonzero(measured))
            unpinned = not kernels.pose_observable(measured, dx, self._my, p.min_estimator_sensors)
            if unpinned and not ride_through:
                # Predicted gaps only while the real ones pin the estimate (heave, roll and pitch observable),
                # in every levitated state (a ramp that starts must not change the active set), or for the
                # ride-through of a short outage (see _riding_through).
                n_active -= int(np.count_nonzero(active & virtual_gap))
                active = measured
                gap = np.where(virtual_gap, np.nan, gap)
                virtual_gap = None
        self._note_unpinned(frame.t, unpinned)
        if levitated and self.kalman.initialized and n_measured:
            newly, suspect = self._gate_sensors(gap, dx, measured)
            out_now = np.flatnonzero(np.isin(np.arange(self._n), newly) | (np.arange(self._n) == suspect))
            if out_now.shape[0]:
                # masked now, or this period's outlier: on the predicted gap while the rest pin the estimate
                measured = measured.copy()
                measured[out_now] = False
                n_measured -= int(out_now.shape[0])
                gap = gap.copy()
                if kernels.pose_observable(measured, dx, self._my, p.min_estimator_sensors):
                    gap[out_now] = self._predicted_gap(dx)[out_now]
                    virtual_gap = np.zeros(self._n, dtype=bool) if virtual_gap is None else virtual_gap.copy()
                    virtual_gap[out_now] = True
                else:
                    gap[newly] = np.nan
                    active = active.copy()
                    active[newly] = False
                    n_active -= int(newly.shape[0])
                    if suspect >= 0 and suspect not in newly:   # an outlier the estimate cannot do without
                        measured[suspect] = True
                        n_measured += 1
        # Estimator: correct with this period's samples (measured sensors only).
        if levitated and n_measured >= 3:
            dz_meas = m.gap_nom_m - gap
            if not self.kalman.initialized:
                self.kalman.reset(dz_meas[active], dx[active], self._my[active])
            else:
                self.kalman.update(dz_meas, dx, self._my, measured)
        estimate = self.kalman.state if self.kalman.initialized else self._rest_estimate(frame.gap_m, x_cg)

        gap_ref = sup.gap_reference(t)
        error = gap - gap_ref
        if levitated:
            self._check_position(t, frame.x_valid)
            worst = int(np.argmax(np.where(measured, np.abs(error), -1.0)))
            self._check_faults(t, error, n_measured, measured, dx, worst, gap_ref, gap, n_edge)
            levitated = sup.state in LEVITATED

        virtual = VirtualInputs(self._weight_n / 4)
        if levitated and self.pose_enabled:
            if sup.state in (State.LEVITATING, State.TRAVELLING):
                z_ref = m.gap_nom_m - gap_ref
                virtual = self.pose.step(heave_error_m=z_ref - estimate[0], roll_error_rad=-estimate[2],
                                         pitch_error_rad=-estimate[4], dt=p.dt)
            elif sup.state is State.LANDING:
                virtual = self.pose.value  # held, not integrated, while the reference ramps down
        elif self._release is not None:
            released = self._released(frame.t) if levitated else None
            self._release = self._release if released is not None else None
            virtual = released if released is not None else virtual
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

        held = self._fw[kernels.F_FB_HELD]
        if levitated:
            # the PD on real readings only (a magnet on a predicted gap restarts its derivative on return)
            feedback = self.pd.step_reference(error, measured)
            if self.spec.local_integrators and sup.state in (State.LEVITATING, State.TRAVELLING):
                feedback = feedback + self.local.step(error, active, p.dt)
            held[:] = np.where(measured, feedback, np.where(active, held, 0.0))
            raw = (bias + feedback) * sup.coil_scale(t)
            command = np.where(active, np.clip(raw, 0.0, m.current_max_a), 0.0)
            if virtual_gap is not None:
                # A magnet on a predicted gap gets its share's current at that gap (the current that makes its
                # nominal force there: neither stiffness nor the negative stiffness of a fixed current) plus
                # the feedback of its last reading, held (the load's share it carried), and no feedback on
                # an estimate, so an estimator that drifts cannot pull the tray up.
                on_estimate = active & virtual_gap
                command[on_estimate] = np.clip((bias[on_estimate] + held[on_estimate]) * sup.coil_scale(t)
                                               * (gap[on_estimate] / gap_ref), 0.0, m.current_max_a)
        else:
            self.pd.step_reference(error, np.zeros(self._n, dtype=bool))
            held[:] = 0.0
            command = np.zeros(self._n)
            self.kalman.initialized = False    # the loop is off (FAULT, IDLE): no estimate until the next lift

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
        dx = self._mx - x_cg
        fill = missing & (np.abs(dx) < self.params.edge.off_threshold_m)
        if not fill.any():
            return gap, None
        out = gap.copy()
        out[fill] = self._predicted_gap(dx)[fill]
        return out, fill

    def _predicted_gap(self, dx: FloatArray) -> FloatArray:
        """The gap [m] under every magnet (offsets dx [m]) that the estimator's state predicts."""
        x = self.kalman.x
        out: FloatArray = self.params.model.gap_nom_m - ((x[0] + x[2] * self._my) - x[4] * dx)
        return out

    def _gate_sensors(self, gap: FloatArray, dx: FloatArray, active: BoolArray) -> tuple[npt.NDArray[np.intp], int]:
        """Plausibility: the measured gaps of a rigid tray lie on one plane (heave, roll, pitch). Each
        reading is compared with the least-squares plane through all of them; the sensor that keeps
        disagreeing by more than ``sensor_gate_m`` (biased, noisy, stuck while the tray moves) is masked out
        of the estimator and runs on the predicted gap (see _virtual_sensors), latched until the next
        levitation. Geometry only (no dynamic model), so a mis-modelled command cannot trip it; it needs
        redundancy (at least min_valid_sensors readings for 3 unknowns). Returns the sensors masked now and
        this period's outlier (the worst one if it is off by more than ``sensor_gate_m``, else -1): the
        caller runs both on the predicted gap, so one wrong reading never reaches the PD, the estimator or
        the instability trip."""
        p = self.params
        idx = np.flatnonzero(active)
        if idx.shape[0] < p.min_valid_sensors:   # too little redundancy to tell which one is wrong
            return idx[:0], -1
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
        return newly, (int(idx[worst]) if off[worst] else -1)
