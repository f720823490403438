"""Actuator core: pair forces F_A = J_BAF F_q (3) and coil currents by inverting the force law (8)
at the measured gap, clipped to the current limits.  No rclpy."""

from __future__ import annotations

import numpy as np

from amb_model import TableModel
from amb_model.force_law import MIN_GAP_M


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
    """

    def __init__(self, model: TableModel, *, linear: bool = False) -> None:
        self.linear = bool(linear)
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
        self._k_i = np.array(model.k_i_pair)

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
                np.isfinite(f_q).all() and np.isfinite(q).all()):
            raise ValueError(f"ActuatorAllocator.currents: expected 5 finite forces and 5 finite "
                             f"pose values, got f_q={f_q!r}, q={q!r}")
        force = self._j_baf @ f_q                                            # (3)
        if self.linear:
            current = force / self._k_i                                      # (13)
            saturated = np.abs(current) > self._limit
            self.force_pair_n = force
            return np.clip(current, -self._limit, self._limit), saturated
        d = np.minimum(np.maximum(self._d_op + self._a_act @ q, self._d_lo), self._d_hi)
        inv_upper = np.maximum(self._k1 - d, MIN_GAP_M) ** -2
        inv_lower = np.maximum(self._k2 + d, MIN_GAP_M) ** -2
        alpha = self._a * (inv_upper - inv_lower)
        beta = self._two_a_h0 * (inv_upper + inv_lower)
        disc = beta * beta + 4.0 * alpha * force
        reachable = disc >= 0.0
        current = 2.0 * force / (beta + np.sqrt(np.maximum(disc, 0.0)))   # inverse of (8)
        if not reachable.all():
            # unreachable: take the current of the extreme force in that direction (the vertex
            # of the quadratic, alpha != 0 here), which the clip below limits further
            with np.errstate(divide="ignore", invalid="ignore"):
                vertex = -beta / (2.0 * alpha)
            current = np.where(reachable, current, vertex)
        saturated = ~reachable | (np.abs(current) > self._limit)
        self.force_pair_n = force
        return np.clip(current, -self._limit, self._limit), saturated
