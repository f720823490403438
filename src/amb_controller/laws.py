"""Control laws in generalised forces, all 5 DOF at once.

Every law maps the estimate (q_hat, v_hat), the error e = q_ref - q_hat and its integrator z
(z' = e) to the generalised force F_q (N, N m), the paper's k_i u: the current gain k_i drops out
because the actuators turn forces into currents. The output is affine in z, which is what
bumpless switching uses (`integrator_for` solves for the z that reproduces a given output).

Sign convention: e = q_ref - q_hat, so F grows with e and with z in every law.

All laws compensate the permanent magnets' negative stiffness by feed-forward of the
displacement estimate (Fig. 6), through a `MagnetStiffness`: linear, K_s q_hat, or the
generalised force of (8) at zero current at the estimated gaps ("compensating the magnetic force
in dependence of the air gap", section 3.1).

Speed (docs/performance.md): a law's per-sample work is `forces`, plain float arithmetic on
lists of the 5 DOF (numpy's call overhead, about 0.5 us per operation, dominates 5-vectors);
`output` is the same computation on arrays (bumpless switching, tests), so both give the same
numbers. `MagnetStiffness` evaluates (8) for all 10 pairs and both gaps in 6 numpy calls.
"""

from __future__ import annotations

import math

import numpy as np

from amb_model.force_law import (
    current_for_force_increment,
    force_gradients,
    hybrid_force,
)
from amb_model.holding import holding_force_q

from .observer import GapForce, GapForceMap
from .parameters import STIFFNESS_COMPENSATIONS

__all__ = ["CascadeLaw", "MagnetStiffness", "SlidingModeLaw", "bias_stiffness_q", "force_lag_q"]


def _is_diagonal(matrix: np.ndarray) -> bool:
    return not np.any(matrix - np.diag(np.diag(matrix)))


def bias_stiffness_q(model) -> np.ndarray:
    """Stiffness (5, 5) that the operating-point currents add to K_s: A^T diag(dk_s) A, with
    dk_s,j = k_s(i_op,j, d_op,j) - k_s(0, d_op,j) (14) of each pair at the current that holds the
    rotor at rest at q = 0 (`holding_force_q` through J_BAF (3) and the inverse of (8)).

    On the shipped tables the holding currents carry the moment of gravity at the off-centre
    cog (up to +-7.6 A on RTP1), which changes each supporting pair's k_s by up to +-5.7 %:
    about 1.4 MN/rad between d_z and the tilts (docs/figures.md, Fig. 18)."""
    d_op = np.asarray(model.d_op_m, dtype=float)
    law = (np.asarray(model.a, dtype=float), np.asarray(model.h0, dtype=float),
           np.asarray(model.k1, dtype=float), np.asarray(model.k2, dtype=float))
    f_pair = np.asarray(model.J_BAF, dtype=float) @ holding_force_q(model)     # (3)
    i_op = current_for_force_increment(f_pair, d_op, *law)[0]               # inverse of (8)
    dk_s = force_gradients(i_op, d_op, *law)[1] - force_gradients(0.0, d_op, *law)[1]  # (14)
    a_act = np.asarray(model.A_actuators, dtype=float)
    return a_act.T @ (dk_s[:, None] * a_act)


def force_lag_q(model) -> np.ndarray:
    """T_q = A^T diag(T_i) J_BAF (5, 5), s: the first-order lag with which the coils realise a
    generalised command F_q (each pair's current loop (10), T_i = 2 T_f, the command allocated
    by J_BAF (3)). Its diagonal is `model.current_time_constant_q_s` (RTP1: 0.6 ms on d_x, d_y,
    0.44 ms on d_z and the tilts); off the diagonal the radial pairs' moment arm, which the
    supporting pairs make up (RTP1: 0.0096 ms between d_y and phi_x, d_x and phi_y)."""
    a_act = np.asarray(model.A_actuators, dtype=float)
    t_i = np.asarray(model.current_time_constant_s, dtype=float)
    return a_act.T @ (t_i[:, None] * np.asarray(model.J_BAF, dtype=float))


class MagnetStiffness:
    """Generalised permanent-magnet force change f_s(q) (5,) that the laws compensate.

    "linear": f_s = K_s q (K_s = `stiffness_q`, (14)). "nonlinear": f_s = A^T [F_hyb(0, d) -
    F_hyb(0, d_op)] with d = d_op + A q clamped to the safety-bearing range, (8) at i = 0; it
    equals K_s q to first order and stays exact where K_s changes with the gap (about 25 % over
    50 um on the configured tables).

    The nonlinear kind also compensates the stiffness of the operating-point currents (K_s plus
    the bias-current term, `bias_stiffness_q`) at the predicted pose: the allocator inverts (8)
    at the measured gap, which already holds the bias-current stiffness, but at a pose that
    lags the true one by the sensor filter, the sampling and the delay (about 3 ms); the rest,
    dK_b (q - q_meas), is a residual coupling of the form dK (1 - e^(-s tau)) between d_z and
    the tilts. `bias_correction(q_hat, q_meas)` = -dK_b (q_hat - q_meas) moves that term to the
    observer's predicted pose, so the whole stiffness is compensated once, at q_hat.

    The nonlinear form is evaluated on the 20 magnetic gaps at once (`gap_force`): upper
    k1 - d = (k1 - d_op) - A q and lower k2 + d = (k2 + d_op) + A q, clamped to the gaps of the
    safety-bearing range, then f_s = A^T a H0^2 [g_u^-2 - g_l^-2] - A^T F_hyb(0, d_op) as one
    matrix on the squared reciprocals (rounding aside the same as clamping d).

    Parameters
    ----------
    model : TableModel
    kind : {"nonlinear", "linear", "predicted"}
        "predicted": nonlinear, with `bias_correction` (dK_b nonzero); otherwise dK_b = 0.
    """

    def __init__(self, model, kind: str = "nonlinear"):
        if kind not in STIFFNESS_COMPENSATIONS:
            raise ValueError(f"stiffness compensation: expected one of "
                             f"{', '.join(STIFFNESS_COMPENSATIONS)}, got {kind!r}")
        self.kind = kind
        self.stiffness_q = np.asarray(model.stiffness_q, dtype=float)
        #: dK_b (5, 5) of the operating-point currents, compensated at the predicted pose by the
        #: "predicted" kind only (the linear kind's allocation, i = F_A / k_i, has no
        #: gap-dependent current gain)
        self.bias_stiffness_q = (bias_stiffness_q(model) if kind == "predicted"
                                 else np.zeros((5, 5)))
        if kind in ("nonlinear", "predicted"):
            a_act = np.asarray(model.A_actuators, dtype=float)
            d_op = np.asarray(model.d_op_m, dtype=float)
            d_lo = np.asarray(model.d_lower_m, dtype=float)
            d_hi = np.asarray(model.d_upper_m, dtype=float)
            a, h0 = np.asarray(model.a, dtype=float), np.asarray(model.h0, dtype=float)
            k1 = np.asarray(model.k1, dtype=float)
            k2 = np.asarray(model.k2, dtype=float)
            a_h0_sq = a * h0**2
            f0 = hybrid_force(0.0, d_op, a, h0, k1, k2)
            # (8) at i = 0: F = a H0^2 [1/(k1 - d)^2 - 1/(k2 + d)^2]
            self.gap_force = GapForce(
                gap_matrix=np.vstack([-a_act, a_act]),
                gap_offset=np.concatenate([k1 - d_op, k2 + d_op]),
                gap_min=np.concatenate([k1 - d_hi, k2 + d_lo]),
                gap_max=np.concatenate([k1 - d_lo, k2 + d_hi]),
                force_matrix=np.hstack([a_act.T * a_h0_sq, -(a_act.T * a_h0_sq)]),
                force_offset=-(a_act.T @ f0),
                linear=np.zeros((5, 5)))
            g = self.gap_force
            self._gap_matrix = np.ascontiguousarray(g.gap_matrix)
            self._gap_offset = g.gap_offset
            #: f_s from the 20 unclipped gaps (gap_matrix q + gap_offset), e.g. computed by the
            #: observer with its estimate (`KalmanObserver.set_output_map`)
            self.gap_map = GapForceMap(g)
        else:
            self.gap_force = self.gap_map = None

    def known_force(self) -> GapForce | None:
        """f_s(q) - K_s q, the part of the magnet force the linear chain model lacks (for the
        observer's prediction, `KalmanObserver.set_known_force`); None for the linear kind."""
        if self.gap_force is None:
            return None
        return self.gap_force._replace(linear=-self.stiffness_q)

    def __call__(self, q) -> np.ndarray:
        if self.gap_force is None:
            return self.stiffness_q.dot(q)
        w = self._gap_matrix.dot(q)
        w += self._gap_offset
        return self.gap_map(w)

    def bias_correction(self, q_hat, q_meas) -> np.ndarray:
        """-dK_b (q_hat - q_meas) (5,): added to the command, the bias-current stiffness that the
        allocator compensates at the measured pose acts at the predicted pose instead."""
        return self.bias_stiffness_q.dot(np.subtract(q_meas, q_hat))


class CascadeLaw:
    """Cascade of Fig. 6: outer PI on position -> velocity setpoint, inner P on velocity.

    F = Mc diag(1/T_sigma) (v* - v_hat) - f_s(q_hat) + f_ref      (18)-(19), f_s ~ K_s q feed-forward
    v* = sat(P_q e + I_q z + v_ref),  P_q = 1/(2 T_sigma), I_q = 1/(8 T_sigma^2)   (20)

    With Mc the diagonal mass matrix (18) this is the paper's cascade; with the full mass matrix
    (32) it is the decoupling control of section 3.3.

    Lag matching (`force_lag_q` given, Mc non-diagonal): the coils realise the command with
    the lag T_q (`force_lag_q`; RTP1: 0.6 ms for d_x, d_y, 0.44 ms for d_z and the tilts),
    while the observer predicts q_hat, v_hat to one instant, T_S/2 + max T_i after the
    command's hold starts (`KalmanObserver`, horizon "force"). With Mc non-diagonal that mixes
    instants: (a) the cross terms Mc_ij w_j (w = diag(1/T_sigma)(v* - v_hat)) of a radial row
    act 0.16 ms later than the tilt's own term, (b) the supporting rows' share of f_s(q_hat)
    acts 0.16 ms before the pose it was computed for. Both leave couplings the mass matrix
    does not remove (issue 12: d_x <-> d_y and d_y / phi_y lowered by 8.3-9.8 dB only at
    `MARGIN_T_SIGMA_S`). The law adds, to first order in the lags,

        (T_q Mc - Mc D) dw/dt                     D = diag(T_q), dw/dt = (w_k - w_k-1) / T_S
        ((tau I - T_q) K_s - Mc diag(delta K_s,jj / Mc_jj)) v_hat   tau = max T_i, delta = tau - D

    (the second part of the v_hat term keeps, decoupled, the damping each DOF's early f_s
    gives it, so the loops' margins stay as they were).

    Parameters
    ----------
    mass_matrix : array_like (5, 5)
        Mc, kg and kg m^2.
    stiffness : MagnetStiffness
        f_s(q), compensated by feed-forward of the displacement estimate.
    t_sigma_s : array_like (5,)
    velocity_limit : array_like (5,)
        |v*| limit (m/s, rad/s).
    force_lag_q : array_like (5, 5), optional
        T_q (`force_lag_q`) for the lag matching of a non-diagonal Mc (class notes); None: none
        (a plant without current loops, a direct estimate).
    sample_time_s : float, optional
        T_S of the controller (with `force_lag_q`).
    """

    def __init__(self, mass_matrix, stiffness, t_sigma_s, velocity_limit, force_lag_q=None,
                 sample_time_s=None):
        t = np.asarray(t_sigma_s, dtype=float)
        self.t_sigma_s = t
        self.p_q = 1.0 / (2.0 * t)  # (20) symmetrical optimum
        self.i_q = 1.0 / (8.0 * t**2)  # (20)
        self.mass_matrix = np.asarray(mass_matrix, dtype=float)
        self.velocity_gain = self.mass_matrix / t[None, :]  # (19) P_qq k_i = m / T_sigma
        self._velocity_gain_inv = np.linalg.inv(self.velocity_gain)
        self.stiffness = stiffness
        self.velocity_limit = np.asarray(velocity_limit, dtype=float)
        # per-sample constants as floats (lists of the 5 DOF)
        self._p = self.p_q.tolist()
        self._i = self.i_q.tolist()
        self._vl = self.velocity_limit.tolist()
        self._diagonal = _is_diagonal(self.velocity_gain)
        self._vg = np.diag(self.velocity_gain).tolist()
        self.force_lag_q, self.sample_time_s = force_lag_q, sample_time_s
        #: lag matching (class notes): the gains on dw/dt and on v_hat, if on
        self.lag_matched = force_lag_q is not None and not self._diagonal
        if self.lag_matched:
            lag = np.asarray(force_lag_q, dtype=float)
            m, k_s = self.mass_matrix, np.asarray(stiffness.stiffness_q, dtype=float)
            d = np.diag(lag)
            tau = float(np.max(d))
            delta = tau - d
            self.lag_rate_gain = (lag @ m - m * d[None, :]) / float(sample_time_s)
            self.lag_velocity_gain = ((tau * np.eye(len(d)) - lag) @ k_s
                                      - m * (delta * np.diag(k_s) / np.diag(m))[None, :])
        self._w_prev = None

    def forces(self, e, z, v_hat, v_ref, f_ref, f_s):
        """`output` on lists of the 5 DOF (floats), f_s = f_s(q_hat) given: (force, hold)."""
        v_sat, hold = [], []
        for p, i, lim, ej, zj, vr in zip(self._p, self._i, self._vl, e, z, v_ref):
            v = p * ej + i * zj + vr                                  # v* (20)
            if v > lim:
                v_sat.append(lim)
                hold.append(1.0)
            elif v < -lim:
                v_sat.append(-lim)
                hold.append(-1.0)
            else:
                v_sat.append(v)
                hold.append(v if math.isnan(v) else 0.0)
        if self._diagonal:                                            # (19) per DOF
            return [g * (vs - vh) - fs + fr for g, vs, vh, fs, fr in zip(
                self._vg, v_sat, v_hat, f_s, f_ref)], hold
        dv = [vs - vh for vs, vh in zip(v_sat, v_hat)]
        f_v = self.velocity_gain.dot(dv)                                  # (32) coupled
        if self.lag_matched:                                              # class notes
            w = np.divide(dv, self.t_sigma_s)
            w_prev = w if self._w_prev is None else self._w_prev
            f_v += self.lag_rate_gain.dot(w - w_prev) + self.lag_velocity_gain.dot(v_hat)
            self._w_prev = w
        return [fv - fs + fr for fv, fs, fr in zip(f_v.tolist(), f_s, f_ref)], hold

    def reset_rate(self) -> None:
        """Forget the last sample's w (lag matching): the next sample adds no dw/dt term."""
        self._w_prev = None

    def output(self, e, z, q_hat, v_hat, v_ref, f_ref):
        """Force (5,) before the output limit and the integrator-hold direction (5,) (+1: the
        velocity setpoint is at its upper limit, -1: lower, 0: free)."""
        w_prev, self._w_prev = self._w_prev, None   # a side computation: no dw/dt, state kept
        try:
            force, hold = self.forces(*_lists(e, z, v_hat, v_ref, f_ref),
                                      self.stiffness(np.asarray(q_hat, dtype=float)).tolist())
        finally:
            self._w_prev = w_prev
        return np.array(force), np.array(hold)

    def integrator_for(self, force, e, q_hat, v_hat, v_ref, f_ref):
        """z (5,) for which `output` gives `force` (as near as the velocity limit allows)."""
        if self.lag_matched:
            force = force - self.lag_velocity_gain @ np.asarray(v_hat, dtype=float)
        v_star = self._velocity_gain_inv @ (force + self.stiffness(q_hat) - f_ref) + v_hat
        v_star = np.minimum(np.maximum(v_star, -self.velocity_limit), self.velocity_limit)
        return (v_star - self.p_q * e - v_ref) / self.i_q


class SlidingModeLaw:
    """Sliding mode (23)-(30) per DOF with the integral-augmented state of (29).

    Error state x = (z, e, e') with z' = e, e' = v_ref - v_hat. The switching function (25) with
    k from the cascade parameters (30), k^T x = m / (k_i T) s, is used in velocity units:

        s = e' + e / (2 T) + z / (8 T^2)

    and (28), multiplied through by k_i (force units, k_i drops out), reads

        F = -f_s(q_hat) + m (e' / (2 T) + e / (8 T^2)) + u_max sw(s) + m d s + f_ref

    (equivalent control: -k^T A x / k^T b), so that s' = -(u_max / m) sw(s) - d s (27). sw is
    sgn (the paper's switching) or sat(s / phi) with the boundary layer phi = u_max T / (n m):
    inside the layer the switching term is the linear gain n m / T on s (chattering-reduced).

    Parameters
    ----------
    mass_q : array_like (5,)
        m per DOF (diagonal of (18)).
    stiffness : MagnetStiffness
        f_s(q) ~ K_s q.
    t_sigma_s, u_max : array_like (5,)
        T_sigma (s) and the switching amplitude in force units (N, N m).
    layer_gain : float
        n (boundary layer only).
    d_per_s : float
        d of (27).
    law : {"boundary_layer", "sign"}
    """

    def __init__(self, mass_q, stiffness, t_sigma_s, u_max, layer_gain=2.0, d_per_s=0.0,
                 law="boundary_layer"):
        t = np.asarray(t_sigma_s, dtype=float)
        self.t_sigma_s = t
        self.mass_q = np.asarray(mass_q, dtype=float)
        self.stiffness = stiffness
        self.u_max = np.asarray(u_max, dtype=float)
        self.d_per_s = float(d_per_s)
        self.law = law
        self.k_e = 1.0 / (2.0 * t)  # (30) scaled: k2 / k3
        self.k_z = 1.0 / (8.0 * t**2)  # (30) scaled: k1 / k3
        self.layer = self.u_max * t / (layer_gain * self.mass_q)  # phi (m/s, rad/s)
        self._m_d = self.mass_q * self.d_per_s
        self.last_switching = np.zeros(len(t))
        # per-sample constants as floats (lists of the 5 DOF)
        self._consts = list(zip(self.mass_q.tolist(), self.k_e.tolist(), self.k_z.tolist(),
                                self.u_max.tolist(), self._m_d.tolist(), self.layer.tolist()))
        self._sign_law = law == "sign"

    def switching_function(self, e, z, v_hat, v_ref):
        """s (5,) in velocity units, (25) with (30)."""
        return (v_ref - v_hat) + self.k_e * e + self.k_z * z

    def forces(self, e, z, v_hat, v_ref, f_ref, f_s):
        """`output` on lists of the 5 DOF (floats), f_s = f_s(q_hat) given: (force, hold); the
        switching function s (list) is kept in `last_switch`."""
        force, hold, switch = [], [], []
        sign_law = self._sign_law
        for (m, k_e, k_z, u, m_d, layer), ej, zj, vh, vr, fr, fs in zip(
                self._consts, e, z, v_hat, v_ref, f_ref, f_s):
            de = vr - vh
            s = de + k_e * ej + k_z * zj                              # (25), (30)
            f_eq = m * (k_e * de + k_z * ej) - fs                     # (28)
            if sign_law:                                              # (24)
                sw = 1.0 if s > 0.0 else (-1.0 if s < 0.0 else s * 0.0)
                hold.append(0.0)
            else:                                                     # boundary layer
                sw = s / layer
                sw = 1.0 if sw > 1.0 else (-1.0 if sw < -1.0 else sw)  # noqa: FURB136 (speed)
                hold.append(1.0 if s > layer else (-1.0 if s < -layer else
                                                   (s if math.isnan(s) else 0.0)))
            force.append(f_eq + u * sw + m_d * s + fr)
            switch.append(s)
        self.last_switch = switch
        return force, hold

    def output(self, e, z, q_hat, v_hat, v_ref, f_ref):
        """Force (5,) before the output limit, and the integrator-hold direction (5,) (+1 / -1
        when the boundary layer is left upwards / downwards, always 0 for the sign law)."""
        force, hold = self.forces(*_lists(e, z, v_hat, v_ref, f_ref),
                                  self.stiffness(np.asarray(q_hat, dtype=float)).tolist())
        self.last_switching = np.array(self.last_switch)
        return np.array(force), np.array(hold)

    def integrator_for(self, force, e, q_hat, v_hat, v_ref, f_ref):
        """z (5,) for which `output` gives `force` where the switching term can make it; for the
        sign law the z that puts s just on the side whose output is nearer `force`."""
        de = v_ref - v_hat
        f_eq = self.mass_q * (self.k_e * de + self.k_z * e) - self.stiffness(q_hat)
        needed = force - f_ref - f_eq  # = u_max sw(s) + m d s
        s = self._invert_switch(needed)
        return (s - de - self.k_e * e) / self.k_z

    def _invert_switch(self, needed):
        """s with u_max sw(s) + m d s = needed (monotone in s); sign law: just off zero."""
        u, md = self.u_max, self._m_d
        sign = np.where(needed >= 0.0, 1.0, -1.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            if self.law == "sign":
                s_in = sign * 1e-12
                s_out = np.where(md > 0.0, (needed - u * sign) / md, s_in)
            else:
                s_in = needed / (u / self.layer + md)
                s_out = np.where(md > 0.0, (needed - u * sign) / md, sign * self.layer)
        return np.where(np.abs(needed) > u, s_out, s_in)


def _lists(*arrays):
    return [np.broadcast_to(np.asarray(a, dtype=float), (5,)).tolist() for a in arrays]
