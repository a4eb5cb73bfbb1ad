"""Position-based force allocation (docs/physics.md section 1, controllers b and c; paper eq. 2, 5, 8, 11-15).

Pure functions of the magnet offsets dx_k = x_k - x_cg. With magnets every L/4 and the triangular share
of half-width L/2, each side's shares sum to 2 and their first moment is zero for every x_cg, so:

* sum fz_k = 4 F and sum fz_k dx_k = 0                       (heave only)
* sum fq_k = 0 and -sum fq_k dx_k = F_q L over both sides    (pitch only)
* F_left = (1 + alpha) F, F_right = (1 - alpha) F           (roll moment 2 alpha F W)
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def triangular_share(dx: FloatArray, length_m: float) -> FloatArray:
    """max(0, 1 - |dx| / (L/2)): the nominal share of a magnet at offset dx [m] (eq. 5)."""
    return np.maximum(0.0, 1.0 - np.abs(dx) / (length_m / 2))


def pitch_shape(dx: FloatArray, length_m: float) -> FloatArray:
    """sign(u) (1 - ||u| - 1|) for |u| < 2, else 0, with u = dx / (L/4) (eq. 12 without -F_q)."""
    u = dx / (length_m / 4)
    au = np.abs(u)
    return np.where(au < 2.0, np.sign(u) * (1.0 - np.abs(au - 1.0)), 0.0)


def nominal_forces(dx: FloatArray, side: FloatArray, *, force_n: float, pitch_force_n: float = 0.0,
                   roll_split: float = 0.0, length_m: float = 1.0) -> FloatArray:
    """Nominal force per magnet [N] for the virtual inputs F, F_q, alpha.

    ``side`` is +1 for left-side magnets and -1 for right-side ones. fn_k = (1 + side alpha) F share_k
    - F_q shape_k; the caller clamps |F_q| <= F (1 - |alpha|) / 2 so that fn_k >= 0.
    """
    return ((1.0 + side * roll_split) * force_n * triangular_share(dx, length_m)
            - pitch_force_n * pitch_shape(dx, length_m))


def bias_currents(forces_n: FloatArray, gap_ref_m: float, k_mag: float) -> FloatArray:
    """Current [A] that makes each magnet pull forces_n at gap_ref: gap_ref sqrt(f / K_mag) (eq. 8)."""
    return gap_ref_m * np.sqrt(np.maximum(forces_n, 0.0) / k_mag)


def uniform_bias_current(total_force_n: float, n_active: int, gap_ref_m: float, k_mag: float) -> float:
    """Controller (a): one bias current on all n_active magnets sharing total_force_n at gap_ref [A]."""
    if n_active <= 0:
        return 0.0
    return float(gap_ref_m * np.sqrt(total_force_n / (n_active * k_mag)))


def pitch_force_limit(force_n: float, roll_split: float, fraction: float) -> float:
    """|F_q| limit [N]: fraction * F (1 - |alpha|); fraction <= 0.5 keeps every fn_k >= 0."""
    return fraction * force_n * (1.0 - abs(roll_split))


# --- controller (d) `pose-qp`: the same virtual inputs, an allocation within the current limits ----------
# The paper's family fn(F, F_q, alpha) above needs a magnet below 0 N (0 A) for a heavy load near a corner
# (|F_q| > F (1 - |alpha|) / 2): the command clips and the moment is not produced. ``project_forces`` keeps
# the family's wrench (total force, roll and pitch moments: rows [1, dy, -dx]) and moves the forces as
# little as possible into the bounds lo <= f <= hi (the coil limits at the reference gap):
#
#     min 1/2 sum (f_k - c_k)^2 / w_k   subject to  A f = A c,  lo_k <= f_k <= hi_k
#
# with c the family's forces and w_k the triangular share (plus a floor): a magnet near the plate edge, about
# to switch, keeps its (small) family force, so the handovers stay as smooth as the paper's. Where the
# family is within the bounds, f = c exactly (zero iterations): `pose-qp` is `pose` wherever `pose` works.
#
# Solved on the dual (3 multipliers lambda for the 3 equalities): f(lambda) = clip(c + w A^T lambda, lo, hi)
# is the box minimiser, the dual is concave with gradient r = A c - A f(lambda); semismooth Newton steps
# (A_S w_S A_S^T) d = r over the free magnets S, with Armijo backtracking on the dual, warm-started from the
# previous period's lambda. Exact (to QP_TOL) in a few iterations; bounded by QP_MAX_ITER (an infeasible
# wrench, more than the magnets can carry, ends there with the forces in their bounds and the residual
# reported).

QP_MAX_ITER = 30
QP_MAX_HALVINGS = 50
QP_TOL_N = 1e-9                 # |r| [N, N m] per unit of the target's scale (1 + |A c|)
QP_WEIGHT_FLOOR = 0.02          # w_k = share_k + this (the metric stays definite at the plate edges)
QP_REGULARISATION = 1e-10       # A_S w_S A_S^T + this * A w A^T (definite when few magnets are free)
QP_ARMIJO = 1e-4


def wrench_rows(dx: FloatArray, dy: FloatArray) -> FloatArray:
    """A (3 x n): rows [1, dy_k, -dx_k]: total force [N], roll moment [N m], pitch moment [N m] of forces f."""
    return np.vstack([np.ones_like(dx), dy, -dx])


def force_bounds(gap_ref_m: float, k_mag: float, current_max_a: float, headroom_a: float) -> tuple[float, float]:
    """(lo, hi) [N]: the force of a bias current of headroom_a and of current_max_a - headroom_a at gap_ref
    (so the PD keeps +-headroom_a [A] of authority on every magnet)."""
    lo = k_mag * (headroom_a / gap_ref_m) ** 2
    hi = k_mag * (max(current_max_a - headroom_a, headroom_a) / gap_ref_m) ** 2
    return lo, hi


def qp_weights(dx: FloatArray, length_m: float) -> FloatArray:
    """w_k = triangular share + QP_WEIGHT_FLOOR: the metric of :func:`project_forces`."""
    return triangular_share(dx, length_m) + QP_WEIGHT_FLOOR


def _dual_value(c: FloatArray, w: FloatArray, f: FloatArray, lam: FloatArray, r: FloatArray) -> float:
    # g(lambda) = 1/2 sum (f - c)^2 / w + lambda . r  with f = f(lambda), r = A c - A f (concave in lambda)
    return float(0.5 * np.sum((f - c) ** 2 / w) + lam @ r)


def project_forces(c: FloatArray, rows: FloatArray, w: FloatArray, lo: float, hi: float,
                   lam: FloatArray) -> tuple[FloatArray, int, float]:
    """Forces [N] nearest to c (metric 1/w) with the wrench rows @ c, within [lo, hi]; ``lam`` (3,) is
    the warm start and receives the final multipliers. Returns (forces, Newton iterations, max |residual|
    [N, N m]: 0 to QP_TOL_N where the wrench is reachable).

    The readable definition of :func:`controller.kernels.qp_allocate` (the same steps in the same order)."""
    target = rows @ c
    tol = QP_TOL_N * (1.0 + float(np.max(np.abs(target))))
    full = (rows * w) @ rows.T
    f = np.clip(c + w * (rows.T @ lam), lo, hi)
    r = target - rows @ f
    it = 0
    while float(np.max(np.abs(r))) > tol and it < QP_MAX_ITER:
        y = c + w * (rows.T @ lam)
        free = (y > lo) & (y < hi)
        h = (rows[:, free] * w[free]) @ rows[:, free].T + QP_REGULARISATION * full
        d = np.linalg.solve(h, r)
        g0 = _dual_value(c, w, f, lam, r)
        slope = float(r @ d)
        step = 1.0
        accepted = False
        for _ in range(QP_MAX_HALVINGS):
            lam_t = lam + step * d
            f_t = np.clip(c + w * (rows.T @ lam_t), lo, hi)
            r_t = target - rows @ f_t
            if _dual_value(c, w, f_t, lam_t, r_t) >= g0 + QP_ARMIJO * step * slope:
                accepted = True
                break
            step *= 0.5
        it += 1
        if not accepted:
            break
        lam[:] = lam_t
        f, r = f_t, r_t
    return f, it, float(np.max(np.abs(r)))


def qp_bias_currents(dx: FloatArray, dy: FloatArray, side: FloatArray, active: npt.NDArray[np.bool_], *,
                     force_n: float, pitch_force_n: float, roll_split: float, length_m: float, gap_ref_m: float,
                     k_mag: float, current_max_a: float, headroom_a: float,
                     lam: FloatArray) -> tuple[FloatArray, int, float]:
    """Controller (d)'s bias currents [A] (0 where inactive): the family's forces for (F, F_q, alpha) on the
    active magnets, projected into the coil limits by :func:`project_forces` (warm start and result in
    ``lam``), then gap_ref sqrt(f / K). Returns (currents, iterations, residual [N, N m])."""
    out = np.zeros(dx.shape[0])
    if not active.any():
        return out, 0, 0.0
    c = nominal_forces(dx[active], side[active], force_n=force_n, pitch_force_n=pitch_force_n,
                       roll_split=roll_split, length_m=length_m)
    lo, hi = force_bounds(gap_ref_m, k_mag, current_max_a, headroom_a)
    f, it, res = project_forces(c, wrench_rows(dx[active], dy[active]), qp_weights(dx[active], length_m), lo, hi,
                                lam)
    out[active] = bias_currents(f, gap_ref_m, k_mag)
    return out, it, res
