"""The time series of one run, one row per control period, preallocated and filled in place.

Signals (all SI; index k = magnet 0..19, 0..9 left side, 10..19 right side):

====================  =========  ==========================================================
name                  shape      meaning
====================  =========  ==========================================================
t                     (N,)       bench time of the sample [s]
x_cg                  (N,)       true tray-centre travel position [m]
z, roll, pitch        (N,)       true pose: heave [m] (0 = nominal gap), roll p, pitch q [rad]
z_hat, roll_hat, ...  (N,)       Kalman-filter estimates (loop off: the pose the readings say, at rest; never NaN)
z_ref                 (N,)       heave reference [m]
gap                   (N, 20)    true gap under each magnet [m] (NaN where uncovered)
gap_meas              (N, 20)    gap-sensor reading [m] (NaN where invalid)
current               (N, 20)    actual coil current [A]
current_cmd           (N, 20)    commanded coil current [A]
force                 (N, 20)    magnet force on the tray [N]
active                (N, 20)    magnet in the controller's active set
virt_f, virt_fq,      (N,)       virtual inputs F [N], F_q [N], alpha [-]
virt_alpha
state                 (N,)       controller state-machine code (controller.statemachine.State)
====================  =========  ==========================================================
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import numpy.typing as npt

from plantsim.tray import N_MAGNETS  # (the tray model owns the magnet count; re-exported here)

FloatArray = npt.NDArray[np.float64]


@dataclass
class Trace:
    """Per-period signals of a run; see the module docstring for names and units."""

    t: FloatArray
    x_cg: FloatArray
    z: FloatArray
    roll: FloatArray
    pitch: FloatArray
    z_hat: FloatArray
    roll_hat: FloatArray
    pitch_hat: FloatArray
    z_ref: FloatArray
    gap: FloatArray
    gap_meas: FloatArray
    current: FloatArray
    current_cmd: FloatArray
    force: FloatArray
    active: npt.NDArray[np.bool_]
    virt_f: FloatArray
    virt_fq: FloatArray
    virt_alpha: FloatArray
    state: npt.NDArray[np.int8]
    length: int = 0

    @classmethod
    def allocate(cls, capacity: int) -> Trace:
        """Preallocate ``capacity`` rows (NaN-filled floats, False, 0)."""
        if capacity <= 0:
            raise ValueError(f"trace capacity must be positive, got {capacity}")
        vec = lambda: np.full(capacity, np.nan)  # noqa: E731
        mat = lambda: np.full((capacity, N_MAGNETS), np.nan)  # noqa: E731
        return cls(
            t=vec(), x_cg=vec(), z=vec(), roll=vec(), pitch=vec(),
            z_hat=vec(), roll_hat=vec(), pitch_hat=vec(), z_ref=vec(),
            gap=mat(), gap_meas=mat(), current=mat(), current_cmd=mat(), force=mat(),
            active=np.zeros((capacity, N_MAGNETS), dtype=bool),
            virt_f=vec(), virt_fq=vec(), virt_alpha=vec(),
            state=np.zeros(capacity, dtype=np.int8),
        )

    @property
    def capacity(self) -> int:
        return int(self.t.shape[0])

    def view(self) -> Trace:
        """The filled rows only (arrays are views, not copies)."""
        n = self.length
        kwargs = {f.name: getattr(self, f.name)[:n] for f in fields(self) if f.name != "length"}
        return Trace(**kwargs, length=n)

    def between(self, t0: float, t1: float) -> npt.NDArray[np.bool_]:
        """Boolean mask of filled rows with t0 <= t < t1."""
        t = self.t[: self.length]
        return (t >= t0) & (t < t1)
