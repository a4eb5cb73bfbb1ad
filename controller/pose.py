"""Integral pose control on the virtual inputs F, F_q, alpha (docs/physics.md section 1, controller c, paper eq. 11-15).

Each virtual input integrates its pose error; the clamps are applied to the integrator state itself, so
the integrators cannot wind up past their limits (clamping anti-windup). Switching pose control off
resets them. Also here: the per-magnet integrators that the paper shows to be wrong (negative example).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from controller.allocation import pitch_force_limit

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class PoseGains:
    """Integral gains and clamps: kIz [N/(m s)], kIp [1/(rad s)], kIq [N/(rad s)]."""

    ki_heave_n_per_m_s: float = 1.42e5
    ki_roll_per_rad_s: float = 484.0
    ki_pitch_n_per_rad_s: float = 3.84e4
    alpha_max: float = 0.5
    fq_max_fraction: float = 0.45
    force_min_fraction: float = 0.25
    force_max_fraction: float = 2.0
    fq_scales_with_alpha: bool = True
    """|F_q| <= fq_max_fraction F (1 - |alpha|) (the family's non-negativity); False: fq_max_fraction F."""


WRENCH_ALPHA_MAX = 1.0
"""alpha = +-1 puts the whole force on one side: the largest roll moment any non-negative distribution
over the two rows of magnets has (2 F W for a total force 4 F)."""
WRENCH_FQ_MAX_FRACTION = 1.5
"""|F_q| <= 1.5 F: the pitch moment of the total force 4 F all on magnets at |dx| = 3 L / 8 (the outermost
of four per side at x_cg on a magnet midpoint), F_q L = 4 F 3 L / 8; no non-negative distribution has more."""


def wrench_clamps(gains: PoseGains) -> PoseGains:
    """The integrator clamps of an allocation that respects the coil limits itself (``pose-qp``): the bounds
    of the wrench any non-negative distribution can make, only against wind-up where a load cannot be
    carried; the family's non-negativity clamps (alpha_max, fq_max_fraction F (1 - |alpha|)) do not apply."""
    return replace(gains, alpha_max=WRENCH_ALPHA_MAX, fq_max_fraction=WRENCH_FQ_MAX_FRACTION,
                   fq_scales_with_alpha=False)


@dataclass(frozen=True)
class VirtualInputs:
    """F [N] (per-triangle peak share), F_q [N] (pitch pair), alpha [-] (left/right split)."""

    force_n: float
    pitch_force_n: float = 0.0
    roll_split: float = 0.0


class PoseIntegrators:
    """F = F0 + kIz int(z_ref - z), F_q = kIq int(q_ref - q), alpha = kIp int(p_ref - p), clamped."""

    def __init__(self, gains: PoseGains, base_force_n: float) -> None:
        self.gains = gains
        self.base_force_n = base_force_n
        self.reset()

    def reset(self) -> None:
        self._force = self.base_force_n
        self._pitch_force = 0.0
        self._roll_split = 0.0

    @property
    def value(self) -> VirtualInputs:
        return VirtualInputs(self._force, self._pitch_force, self._roll_split)

    def start_from(self, value: VirtualInputs) -> None:
        """Integrators at ``value`` (bumpless: pose control back on while its release still ramps)."""
        self._force, self._pitch_force, self._roll_split = value.force_n, value.pitch_force_n, value.roll_split


    def step(self, *, heave_error_m: float, roll_error_rad: float, pitch_error_rad: float,
             dt: float) -> VirtualInputs:
        """Integrate the errors (reference minus estimate) over dt [s] and clamp."""
        g = self.gains
        a_max = g.alpha_max
        self._roll_split = min(a_max, max(-a_max, self._roll_split + g.ki_roll_per_rad_s * roll_error_rad * dt))
        f_lo, f_hi = g.force_min_fraction * self.base_force_n, g.force_max_fraction * self.base_force_n
        self._force = min(f_hi, max(f_lo, self._force + g.ki_heave_n_per_m_s * heave_error_m * dt))
        fq_max = pitch_force_limit(self._force, self._roll_split if g.fq_scales_with_alpha else 0.0,
                                   g.fq_max_fraction)
        self._pitch_force = min(fq_max, max(-fq_max, self._pitch_force
                                            + g.ki_pitch_n_per_rad_s * pitch_error_rad * dt))
        return self.value


class LocalIntegrators:
    """The paper's negative example: one integrator per magnet on its own gap error, i += ki int(e_k).

    With biased sensors the eight errors cannot all be zeroed by a three-degree-of-freedom body, so the
    integrators drift apart without bound (held only at +-limit to keep numbers finite).
    """

    def __init__(self, ki_a_per_m_s: float, n: int, limit_a: float) -> None:
        self.ki = ki_a_per_m_s
        self.limit_a = limit_a
        self.value: FloatArray = np.zeros(n)

    def reset(self) -> None:
        self.value[:] = 0.0

    def step(self, error_m: FloatArray, active: BoolArray, dt: float) -> FloatArray:
        e = np.where(active, error_m, 0.0)
        self.value = np.where(active, np.clip(self.value + self.ki * e * dt, -self.limit_a, self.limit_a), 0.0)
        return self.value.copy()


def blend(a: VirtualInputs, b: VirtualInputs, f: float) -> VirtualInputs:
    """(1 - f) a + f b, for f in [0, 1]."""
    return VirtualInputs(a.force_n + f * (b.force_n - a.force_n),
                         a.pitch_force_n + f * (b.pitch_force_n - a.pitch_force_n),
                         a.roll_split + f * (b.roll_split - a.roll_split))
