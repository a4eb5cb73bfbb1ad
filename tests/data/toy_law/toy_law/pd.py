"""A decentralised PD: each magnet on its own gap, about the current that carries an equal share."""

from __future__ import annotations

import math

import numpy as np


class DecentralisedPd:
    """i_k = i_share + Kp e_k + Kd de_k/dt on every valid magnet, e_k = gap_k - gap_ref (0 A elsewhere)."""

    model_kind = "pd"          # the bench models (and judges) this loop as its own pd
    pose_control = False       # `cmd pose on` is refused

    def __init__(self, setup):
        self.setup = setup
        self.beta = 1.0 - math.exp(-2 * math.pi * setup.derivative_cutoff_hz * setup.dt_s)
        self.reset(0.0, "lift")

    def reset(self, t, why):
        n = self.setup.n_magnets
        self.e_prev = np.zeros(n)
        self.d = np.zeros(n)
        self.seen = np.zeros(n, dtype=bool)

    def step(self, inp):
        s = self.setup
        n_on = int(np.count_nonzero(inp.active))      # the equal share of the weight of every energised magnet
        share = inp.gap_ref_m * math.sqrt(s.mass_kg * 9.81 / (max(n_on, 1) * s.k_mag))
        e = np.where(inp.valid, inp.gap_m - inp.gap_ref_m, 0.0)
        rate = np.where(self.seen, (e - self.e_prev) / inp.dt, 0.0)
        self.d = np.where(inp.valid, self.d + self.beta * (rate - self.d), 0.0)
        self.e_prev, self.seen = e, inp.valid.copy()
        return np.where(inp.valid, share + s.kp_a_per_m * e + s.kd_a_s_per_m * self.d, 0.0)
