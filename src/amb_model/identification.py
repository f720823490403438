"""What a levitated table carries and how its bearing responds, identified from what the controller
measures (no rclpy, no loop): the one module of `amb commission` and of the controller's
workpiece estimation (README "amb commission", "A workpiece nobody announced").

Mass and centre of gravity from the holding force.  At rest at pose q the coils hold what the
permanent magnets do not, ``F_hold = -(F_g + A^T F_hyb(0, d(q)))`` (8) with the gravity force at B
(31) ``F_g = (0, 0, -m g, -m g r_y, m g r_x)``.  A workpiece of mass m_w at c = (c_x, c_y, c_z)
relative to B adds ``(0, 0, w, w c_y, -w c_x)``, w = m_w g, to what the empty table needs
(`payload_from_holding_force`); c_z does not enter a static force: it couples translation and
tilt in the mass matrix (32) (``M[0, 4] = m r_z``, ``M[1, 3] = -m r_z``), so it comes from a small
lateral excitation (`fit_cog_height`).

Force gain and stiffness per axis from the excited loop.  Linearised at the operating point,
``M q'' = diag(alpha) u + K_s q + d`` (17), (32), u the controller's generalised force command
(the paper's k_i u in the model's units) as it acts on the rotor (delay, current loop (9)), alpha
the ratio of the real current gain to the model's, K_s the real negative stiffness (5, 5).  With
M known (the rotor is weighed), `fit_gain_and_stiffness` solves each row by least squares on
state-variable-filtered signals (`state_variable_filter`: the same low-pass L(s) = 1/(1 + tau s)^2
on every signal, so no signal is differentiated raw); `command_as_measured` passes u through the
known small time constants (delay, current loop, sensor filter T_F) so that it lines up with the
filtered position samples.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import signal

from . import force_law as fl
from .holding import holding_force_q
from .model import TableModel

__all__ = [
    "AxisFit",
    "BodyFit",
    "IdentificationError",
    "PayloadEstimate",
    "command_as_measured",
    "fit_cog_height",
    "fit_gain_and_stiffness",
    "magnet_force_q",
    "payload_from_holding_force",
    "state_variable_filter",
]


class IdentificationError(ValueError):
    """The data cannot give the asked quantity (too short, not excited, no payload)."""


class PayloadEstimate(NamedTuple):
    """A workpiece as identified: mass (kg) and centre of gravity relative to B (3,) (m)."""

    mass_kg: float
    cog_m: np.ndarray

    def to_dict(self) -> dict:
        return {"mass_kg": float(self.mass_kg), "cog_m": [float(v) for v in self.cog_m]}


class AxisFit(NamedTuple):
    """`fit_gain_and_stiffness`: per-axis current-gain ratio alpha (5,) (real / model), the
    stiffness K_s (5, 5) (N/m, N/rad, ...), the constant force d (5,) and the fit's residual RMS
    relative to the RMS of M q'' per row (5,)."""

    gain_ratio: np.ndarray
    stiffness_q: np.ndarray
    offset_q: np.ndarray
    residual: np.ndarray


def payload_from_holding_force(base: TableModel, f_hold_q, q=None, *, cog_z_m: float = 0.0,
                               gain_ratio=None, empty=None,
                               min_mass_kg: float = 1.0) -> PayloadEstimate:
    """The workpiece that the holding force f_hold_q (5,) (N, N m; the controller's mean command
    at rest at pose q) carries beyond the empty table `base`.

    ``gain_ratio`` (5,) alpha: the real current gain over the model's (default 1).  ``empty`` =
    (f_empty_q, q_empty): the empty table's holding force as measured (commissioning); the
    workpiece is then the difference, ``alpha (f_hold - f_empty)`` less the model's magnet force
    change between the two poses, and the magnets' own force cancels.  Without it the model's
    holding force of the empty table is the reference (its magnets taken as alpha times the
    model's).  ``cog_z_m`` is returned as the height (a static force cannot give it).  Below
    ``min_mass_kg`` the centre of gravity is undefined and returned as (0, 0, cog_z_m).
    """
    f_hold = _five(f_hold_q, "holding force")
    alpha = np.ones(5) if gain_ratio is None else _five(gain_ratio, "gain_ratio")
    q = np.zeros(5) if q is None else _five(q, "pose")
    gravity = np.asarray(base.gravity_q, dtype=float)
    if empty is None:
        # what holds the empty table at q: -(F_g,rotor + alpha A^T F_hyb(0, d(q))) (8), (31)
        magnets = -(holding_force_q(base, q) + gravity)
        extra = alpha * f_hold + alpha * magnets + gravity
    else:
        f_empty, q_empty = _five(empty[0], "empty holding force"), _five(empty[1], "empty pose")
        extra = alpha * (f_hold - f_empty - holding_force_q(base, q)
                         + holding_force_q(base, q_empty))
    weight = float(extra[2])                                   # w = m_w g
    mass = weight / base.gravity_m_s2
    if mass < min_mass_kg:
        return PayloadEstimate(mass, np.array([0.0, 0.0, float(cog_z_m)]))
    return PayloadEstimate(mass, np.array([-extra[4] / weight, extra[3] / weight,
                                           float(cog_z_m)]))


def _five(values, name: str) -> np.ndarray:
    array = np.asarray(values, dtype=float).reshape(-1)
    if array.shape != (5,) or not np.all(np.isfinite(array)):
        raise IdentificationError(f"{name}: expected 5 finite values, got {values!r}")
    return array


def state_variable_filter(x, sample_time_s: float, tau_s: float):
    """L x, L s x, L s^2 x for samples x (n, ...) with L(s) = 1/(1 + tau s)^2, discretised once
    (bilinear) and run from rest at the first sample (the first 10 tau are transient)."""
    x = np.asarray(x, dtype=float)
    if not tau_s > 2 * sample_time_s:
        raise IdentificationError(f"state-variable filter: tau_s must exceed 2 T_S, got {tau_s!r}")
    den = np.polymul([tau_s, 1.0], [tau_s, 1.0])
    x0 = x[:1]
    out = []
    for num in ([1.0], [1.0, 0.0], [1.0, 0.0, 0.0]):
        b, a = signal.bilinear(num, den, fs=1.0 / sample_time_s)
        y = signal.lfilter(b, a, x - x0, axis=0)
        out.append(y + x0 if len(num) == 1 else y)   # L has unit gain, L s and L s^2 none
    return tuple(out)


def command_as_measured(model: TableModel, u) -> np.ndarray:
    """Command samples u (n, 5) as they act on the rotor and are seen through the sensors: the
    model's delay (`command_delay_samples` plus the hold), the current loop (9) per DOF and the
    sensor filter T_F, so that ``M s^2 q_meas = alpha u_meas + K_s q_meas`` holds for the
    position samples (exact for the linearised plant)."""
    u = np.asarray(u, dtype=float)
    ts = model.sample_time_s
    out = np.empty_like(u)
    delay = int(model.command_delay_samples)
    shifted = np.vstack([np.repeat(u[:1], delay, axis=0), u[:len(u) - delay]]) if delay else u
    for j in range(u.shape[1]):
        tf = 0.5 * float(model.current_time_constant_q_s[j])     # (9) T_f, T_i = 2 T_f (10)
        num, den = [1.0], np.polymul([2 * tf**2, 2 * tf, 1.0], [model.sensor_filter_s, 1.0])
        b, a, _ = signal.cont2discrete((num, den), ts, method="zoh")
        b = np.ravel(b)
        # the held command of sample k acts from t_k+delay on: one more sample of the zoh
        out[:, j] = signal.lfilter(b, a, shifted[:, j] - shifted[0, j]) + shifted[0, j]
    return out


def magnet_force_q(model: TableModel, q) -> np.ndarray:
    """f_s(q) = A^T [F_hyb(0, d_op + A q) - F_hyb(0, d_op)] (8) for poses q (n, 5): the permanent
    magnets' force beyond the operating point's, whose Jacobian at q = 0 is K_s."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    a_act = np.asarray(model.A_actuators, dtype=float)
    law = (model.a, model.h0, model.k1, model.k2)
    d_op = np.asarray(model.d_op_m, dtype=float)
    return (fl.hybrid_force(0.0, d_op + q @ a_act.T, *law)
            - fl.hybrid_force(0.0, d_op, *law)) @ a_act


def _filtered(model: TableModel, q_meas, u, tau_s: float, skip: int):
    ts = model.sample_time_s
    lq, _, lqdd = state_variable_filter(q_meas, ts, tau_s)
    lf, _, _ = state_variable_filter(magnet_force_q(model, q_meas), ts, tau_s)
    lu, _, _ = state_variable_filter(command_as_measured(model, u), ts, tau_s)
    return lq[skip:], lqdd[skip:], lu[skip:], lf[skip:], np.ones(len(q_meas) - skip)


def fit_gain_and_stiffness(model: TableModel, q_meas, u, *, mass_matrix=None,
                           tau_s: float = 8e-3) -> AxisFit:
    """alpha (5,) and beta (5,) of ``M q'' = diag(alpha) u + diag(beta) f_s(q) + d`` from
    position samples q_meas (n, 5) (m, rad) and commands u (n, 5) (N, N m) of an excited
    levitating loop; f_s is the model's magnet force (`magnet_force_q`, nonlinear: over the
    0.1 mm clearance K_s changes by a quarter), so the real K_s is ``diag(beta) K_s,model``.

    M: ``mass_matrix`` or the model's (32).  Every axis must be excited (steps of the reference
    and of the command in each DOF); raises IdentificationError otherwise.
    """
    q_meas, u = np.asarray(q_meas, dtype=float), np.asarray(u, dtype=float)
    if q_meas.shape != u.shape or q_meas.ndim != 2 or q_meas.shape[1] != 5:
        raise IdentificationError(f"expected q_meas and u of shape (n, 5), got {q_meas.shape} "
                                  f"and {u.shape}")
    if not np.all(np.isfinite(q_meas)) or not np.all(np.isfinite(u)):
        raise IdentificationError("q_meas and u: expected finite samples")
    skip = round(10 * tau_s / model.sample_time_s)
    if len(q_meas) < skip + 200:
        raise IdentificationError(f"{len(q_meas)} samples: expected at least {skip + 200}")
    mass = np.asarray(model.mass_matrix if mass_matrix is None else mass_matrix, dtype=float)
    _lq, lqdd, lu, lf, ones = _filtered(model, q_meas, u, tau_s, skip)
    lhs_all = lqdd @ mass.T                                     # (M s^2 L q)_j
    alpha, beta, offset, residual = np.zeros(5), np.zeros(5), np.zeros(5), np.zeros(5)
    for j in range(5):
        regressors = np.column_stack([lu[:, j], lf[:, j], ones])   # alpha_j, beta_j, d_j
        scale = np.sqrt(np.mean(regressors**2, axis=0))
        if np.any(scale[:2] == 0.0) or np.linalg.matrix_rank(regressors / scale) < 3:
            raise IdentificationError(f"axis {j}: not excited (no command or position change)")
        theta, *_ = np.linalg.lstsq(regressors / scale, lhs_all[:, j], rcond=None)
        theta = theta / scale
        alpha[j], beta[j], offset[j] = theta
        err = lhs_all[:, j] - regressors @ theta
        residual[j] = np.sqrt(np.mean(err**2) / np.mean(lhs_all[:, j]**2))
    stiffness = beta[:, None] * np.asarray(model.stiffness_q, dtype=float)
    return AxisFit(alpha, stiffness, offset, residual)


class BodyFit(NamedTuple):
    """`fit_cog_height`: r_z (m) of the whole levitated body and its (J_x, J_y, J_xy) about B
    (kg m^2)."""

    r_z_m: float
    inertia_kgm2: np.ndarray


def fit_cog_height(model: TableModel, q_meas, u, fit: AxisFit, mass_kg: float, r_xy_m, *,
                   tau_s: float = 8e-3) -> BodyFit:
    """r_z and the inertia of the whole levitated body (rotor and workpiece: mass ``mass_kg``,
    cog x, y ``r_xy_m`` from the holding force) from a lateral and tilt excitation, with alpha
    and K_s of `fit`: the tilt rows of (32),

        J_x phi_x'' + J_xy phi_y'' - m r_z y'' + m r_y z'' = alpha u_phix + (K_s q)_phix + d
        J_xy phi_x'' + J_y phi_y'' + m r_z x'' - m r_x z'' = alpha u_phiy + (K_s q)_phiy + d

    by least squares (m r_z and J_xy shared).  A lateral acceleration needs the moment m r_z x''
    to keep the table level: that is where r_z shows (in the x, y rows it is a 1 % term)."""
    q_meas, u = np.asarray(q_meas, dtype=float), np.asarray(u, dtype=float)
    skip = round(10 * tau_s / model.sample_time_s)
    if len(q_meas) < skip + 200:
        raise IdentificationError(f"{len(q_meas)} samples: expected at least {skip + 200}")
    _lq, lqdd, lu, lf, ones = _filtered(model, q_meas, u, tau_s, skip)
    beta = np.diag(fit.stiffness_q) / np.diag(np.asarray(model.stiffness_q, dtype=float))
    m = float(mass_kg)
    r_x, r_y = (float(v) for v in r_xy_m)
    n = len(ones)
    # unknowns: m r_z, J_x, J_y, J_xy, d_phix, d_phiy
    a = np.zeros((2 * n, 6))
    b = np.zeros(2 * n)
    rows = slice(0, n)
    a[rows, 0], a[rows, 1], a[rows, 3], a[rows, 4] = -lqdd[:, 1], lqdd[:, 3], lqdd[:, 4], -ones
    b[rows] = fit.gain_ratio[3] * lu[:, 3] + beta[3] * lf[:, 3] - m * r_y * lqdd[:, 2]
    rows = slice(n, 2 * n)
    a[rows, 0], a[rows, 2], a[rows, 3], a[rows, 5] = lqdd[:, 0], lqdd[:, 4], lqdd[:, 3], -ones
    b[rows] = fit.gain_ratio[4] * lu[:, 4] + beta[4] * lf[:, 4] + m * r_x * lqdd[:, 2]
    scale = np.sqrt(np.mean(a**2, axis=0))
    if np.any(scale == 0.0) or np.linalg.matrix_rank(a / scale) < 6:
        raise IdentificationError("cog height: the data do not excite x, y and the tilts")
    theta, *_ = np.linalg.lstsq(a / scale, b, rcond=None)
    theta = theta / scale
    return BodyFit(float(theta[0] / m), theta[1:4].copy())
