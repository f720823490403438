"""Actuator core: pair forces F_A = J_BAF F_q (3) and coil currents by inverting the force law (8)
at the measured gap, clipped to the current limits.  No rclpy.

Per sample the linear parts are two matrix-vector products (pair forces and the 20 magnetic gaps
from [F_q, q, 1]; alpha and beta of the quadratic from the gaps' inverse squares), the rest a
few whole-vector operations: 17 numpy calls instead of about 35 (docs/performance.md), or, where
`amb_kernel` provides the C kernel, one call of it for the usual case (every pair reaches its
force); the numpy code is the reference and the fallback.
"""

from __future__ import annotations

import math

import numpy as np

import amb_kernel
from amb_model import TableModel
from amb_model.allocation import bounded_minimum_norm, reduced_allocation
from amb_model.force_law import (
    MIN_GAP_M,
    current_for_force_increment,
    force_increment_range,
    hybrid_force,
)


class ActuatorAllocator:
    """``currents(f_q, q) -> (i_ref, saturated)`` once per sample.

    The generalised force command F_q (N, N m) is the current-produced force (the controller
    compensates the permanent-magnet stiffness itself), so each pair j gets the current with
    ``F_hyb(i, d_j) - F_hyb(0, d_j) = F_A,j`` at its measured position ``d_j = d_op + A q``
    (clamped to the safety-bearing range): the closed-form root of
    ``alpha i^2 + beta i = F_A,j`` (see :func:`amb_model.force_law.current_for_force_increment`).

    With ``linear=True`` the current is ``F_A,j / k_i,j`` (the linearised force law (13) at the
    operating point): the allocation of the paper's ideal plant (16), for the linear force law.

    Attributes
    ----------
    force_pair_n : ndarray (10,)
        Pair forces F_A of the last call (N).
    failed : tuple of int
        Pairs left out of the allocation (`set_failed`; none by default).
    """

    failed: tuple = ()

    def __init__(self, model: TableModel, *, linear: bool = False) -> None:
        self.linear = bool(linear)
        self._kernel = amb_kernel.library()  # C or numpy for `currents` (amb_kernel)
        self.set_model(model)
        self.force_pair_n = np.zeros(10)

    def set_model(self, model: TableModel) -> None:
        self._j_baf = np.array(model.J_BAF)
        self._a_act = np.array(model.A_actuators)
        self._d_op = np.array(model.d_op_m)
        self._d_lo = np.array(model.d_lower_m)
        self._d_hi = np.array(model.d_upper_m)
        self._a = np.array(model.a)
        self._two_a_h0 = 2.0 * model.a * model.h0
        self._k1 = np.array(model.k1)
        self._k2 = np.array(model.k2)
        self._limit = np.array(model.current_limit_a)
        self._neg_limit = -self._limit
        self._k_i = np.array(model.k_i_pair)
        # [F_A (3), 2 F_A, upper gaps k1 - d, lower gaps k2 + d] = M [F_q, q, 1], d = d_op + A q
        n = self._j_baf.shape[0]
        m = np.zeros((4 * n, 11))
        m[:n, :5] = self._j_baf
        m[n:2 * n, :5] = 2.0 * self._j_baf          # exact: a power of two
        m[2 * n:3 * n, 5:10] = -self._a_act
        m[2 * n:3 * n, 10] = self._k1 - self._d_op
        m[3 * n:, 5:10] = self._a_act
        m[3 * n:, 10] = self._k2 + self._d_op
        self._m = m
        self._u = np.zeros(11)
        self._u[10] = 1.0
        # gaps of d clamped to the safety-bearing range, then to MIN_GAP_M
        self._gap_lo = np.maximum(np.concatenate([self._k1 - self._d_hi, self._k2 + self._d_lo]),
                                  MIN_GAP_M)
        self._gap_hi = np.maximum(np.concatenate([self._k1 - self._d_lo, self._k2 + self._d_hi]),
                                  MIN_GAP_M)
        # [4 alpha, beta] from the inverse squares [1/g_u^2, 1/g_l^2]:
        # alpha = a (1/g_u^2 - 1/g_l^2), beta = 2 a H0 (1/g_u^2 + 1/g_l^2)
        a4, b = np.diag(4.0 * self._a), np.diag(self._two_a_h0)
        self._ab = np.block([[a4, -a4], [b, b]])
        self._n = n
        self._reachable = np.ones(n, dtype=bool)
        self._all_reachable = self._reachable.tobytes()
        self._kernel_currents = None
        if self._kernel is not None:
            mt, abt = amb_kernel.column_major(m), amb_kernel.column_major(self._ab)
            self._h = np.zeros(4 * n)
            self._ab_out = np.zeros(2 * n)
            self._disc = np.zeros(n)
            self._out = np.zeros(2 * n)               # [F_A, clipped currents]
            self._saturated = np.zeros(n, dtype=bool)
            self._kernel_currents = self._kernel.bind(
                "amb_allocator_currents", mt=mt, abt=abt, u=self._u, h=self._h,
                ab=self._ab_out, disc=self._disc, out=self._out, saturated=self._saturated,
                gap_lo=self._gap_lo, gap_hi=self._gap_hi, limit=self._limit, n=n,
                cols=m.shape[1])

    @property
    def kernel(self) -> str:
        """"c" where `currents` runs in the C kernel (amb_kernel), else "numpy"."""
        return "numpy" if self._kernel_currents is None or self.linear else "c"

    def currents(self, f_q, q):
        """Coil current references and which coils saturate.

        Parameters
        ----------
        f_q : array_like (5,)
            Generalised force command (F_x, F_y, F_z, M_x, M_y) in (N, N, N, N m, N m).
        q : array_like (5,)
            Measured pose (m, rad).

        Returns
        -------
        i_ref : ndarray (10,)
            Currents M1..M10 (A), within +- current_limit_a.
        saturated : ndarray (10,) of bool
            True where the force needs more than the limit or no current reaches it.
        """
        f_q = np.asarray(f_q, dtype=float)
        q = np.asarray(q, dtype=float)
        if f_q.shape != (5,) or q.shape != (5,) or not (
                math.isfinite(sum(f_q.tolist()) + sum(q.tolist()))
                or (np.isfinite(f_q).all() and np.isfinite(q).all())):
            raise ValueError(f"ActuatorAllocator.currents: expected 5 finite forces and 5 finite "
                             f"pose values, got f_q={f_q!r}, q={q!r}")
        if self.linear:
            force = self._j_baf @ f_q                                        # (3)
            current = force / self._k_i                                      # (13)
            saturated = np.abs(current) > self._limit
            self.force_pair_n = force
            return np.clip(current, -self._limit, self._limit), saturated
        u = self._u
        u[:5] = f_q
        u[5:10] = q
        n = self._n
        if self._kernel_currents is not None:   # the lines below in C (amb_kernel)
            if self._kernel_currents():         # every pair reaches its force
                out = self._out.copy()
                self.force_pair_n = out[:n]
                return out[n:], self._saturated.copy()
            h, ab, disc = self._h.copy(), self._ab_out.copy(), self._disc.copy()
            force, force2 = h[:n], h[n:2 * n]
            alpha4, beta = ab[:n], ab[n:]
        else:
            h = self._m.dot(u)                     # F_A = J_BAF F_q (3), 2 F_A, the gaps of (8)
            force, force2, gaps = h[:n], h[n:2 * n], h[2 * n:]
            np.maximum(gaps, self._gap_lo, out=gaps)
            np.minimum(gaps, self._gap_hi, out=gaps)
            np.power(gaps, -2.0, out=gaps)
            ab = self._ab.dot(gaps)
            alpha4, beta = ab[:n], ab[n:]
            # F_hyb(i, d) - F_hyb(0, d) = alpha i^2 + beta i = F_A: the root through i(0) = 0
            disc = beta * beta
            disc += alpha4 * force
        limit = self._limit
        # every pair reaches its force (the usual case): disc >= 0 everywhere (the bytes of the
        # bool array against all-true: a numpy reduction costs three times as much)
        if np.greater_equal(disc, 0.0, out=self._reachable).tobytes() == self._all_reachable:
            current = force2 / (beta + np.sqrt(disc))                        # inverse of (8)
            clipped = np.minimum(np.maximum(current, self._neg_limit), limit)
            saturated = clipped != current
        else:
            # unreachable: take the current of the extreme force in that direction (the vertex
            # of the quadratic, alpha != 0 here), which the clip below limits further
            reachable = disc >= 0.0
            current = force2 / (beta + np.sqrt(np.maximum(disc, 0.0)))
            with np.errstate(divide="ignore", invalid="ignore"):
                vertex = -beta / (0.5 * alpha4)
            current = np.where(reachable, current, vertex)
            saturated = ~reachable | (np.abs(current) > limit)
            clipped = np.minimum(np.maximum(current, self._neg_limit), limit)
        self.force_pair_n = force
        return clipped, saturated

    # -- failed pairs (README "A failed coil pair"), apart from the healthy path above ----------
    def set_failed(self, model: TableModel, failed) -> None:
        """Allocate over the pairs not in `failed` (0-based) from now on: J_r = pinv(A_r^T) (3)
        (`amb_model.allocation`); () is every pair again. Call it again after `set_model`."""
        self.failed = tuple(sorted(int(j) for j in failed))
        self._law = (np.array(model.a), np.array(model.h0), np.array(model.k1),
                     np.array(model.k2))
        self._j_reduced = reduced_allocation(self._a_act, self.failed)
        self._free = np.ones(self._n, bool)
        self._free[list(self.failed)] = False

    def currents_with_failed(self, f_q, q, i_failed):
        """`currents` over the pairs that still follow, after `set_failed`.

        The failed pairs carry their measured currents `i_failed` (10,) (A): their force at the
        measured gap, F_hyb(i, d) - F_hyb(0, d) (8) (k_i i with ``linear``), is subtracted, the
        rest allocated by minimum norm over the others (3); a pair beyond its current limit is
        held there and the rest solved again (`amb_model.allocation.bounded_minimum_norm`).
        The failed pairs' references are 0 A.
        """
        law = self._law
        f_q = np.asarray(f_q, dtype=float)
        q = np.asarray(q, dtype=float)
        if f_q.shape != (5,) or q.shape != (5,) or not (np.isfinite(f_q).all()
                                                      and np.isfinite(q).all()):
            raise ValueError(f"ActuatorAllocator.currents_with_failed: expected 5 finite "
                             f"forces and 5 finite pose values, got f_q={f_q!r}, q={q!r}")
        failed = list(self.failed)
        i_failed = np.asarray(i_failed, dtype=float)
        d = np.clip(self._d_op + self._a_act @ q, self._d_lo, self._d_hi)
        fixed = np.zeros(self._n)
        if self.linear:
            fixed[failed] = self._k_i[failed] * i_failed[failed]                 # (13)
            hi = self._k_i * self._limit
            lo = -hi
        else:
            i_f = i_failed[failed]
            part = [np.asarray(x)[failed] for x in law]
            fixed[failed] = hybrid_force(i_f, d[failed], *part) - hybrid_force(0.0 * i_f,
                                                                               d[failed], *part)
            lo, hi = force_increment_range(d, self._limit, *law)
        rest = f_q - self._a_act.T @ fixed
        force = self._j_reduced @ rest                                           # (3)
        held = np.zeros(self._n, bool)
        free = self._free
        if np.any(free & ((force > hi) | (force < lo))):
            force, held, _ = bounded_minimum_norm(self._a_act, rest, lo, hi, free)
        if self.linear:
            current = force / self._k_i
        else:
            current, reachable = current_for_force_increment(force, d, *law)
            held |= free & ~reachable
        current[failed] = 0.0
        clipped = np.clip(current, self._neg_limit, self._limit)
        self.force_pair_n = force + fixed
        return clipped, held | (clipped != current)
