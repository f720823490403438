"""Setpoint shaping for the five DOF: range check, rate and acceleration limits (no rclpy).

The cascade's pre-steering (Fig. 6) wants a position reference q_ref with its velocity v_ref and
acceleration a_ref (f_ref = M a_ref is the i_ref pre-steering in force units, section 3.1: "the
possibility of pre-steering all state variables, in case of using a trajectory generator").
`TrajectoryGenerator` makes them per DOF with a discrete time-optimal second-order rate limiter
(trapezoidal velocity profile):

    v_(k+1) = clip(v_stop(e_k), v_k - a_max T, v_k + a_max T),  |v| <= v_max
    q_(k+1) = q_k + T v_(k+1),  a_ref = (v_(k+1) - v_k) / T

where ``v_stop(e)`` is the largest speed towards the target from which braking at a_max in whole
samples still stops at the target (exact for the discrete sequence, not the continuous
sqrt(2 a e)). So a reachable target is approached without overshoot, |v| and |a| never
exceed their limits, and the target is met exactly. A new target behind a moving setpoint is
reached by braking at a_max: it overshoots the new target, never the range.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["SetpointError", "TrajectoryGenerator"]

_DOF_NAMES = ("dx", "dy", "dz", "phi_x", "phi_y")


class SetpointError(ValueError):
    """A setpoint the generator refuses (outside [q_min, q_max], wrong shape or not finite)."""


def _name(j: int, n: int) -> str:
    return _DOF_NAMES[j] if n == len(_DOF_NAMES) else f"[{j}]"


def _vector(value, n: int | None, what: str) -> np.ndarray:
    arr = np.array(value, dtype=float).reshape(-1) if np.ndim(value) else None
    if arr is None or (n is not None and arr.shape != (n,)):
        expected = f"{n} values" if n is not None else "a 1-D array"
        raise ValueError(f"TrajectoryGenerator: {what} must be {expected}, got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"TrajectoryGenerator: {what} must be finite, got {value!r}")
    return arr


class TrajectoryGenerator:
    """Rate- and acceleration-limited position/tilt setpoints (one second-order limiter per DOF).

    Parameters
    ----------
    sample_time_s : float
        T (s), > 0.
    v_max, a_max : array_like (n,)
        Velocity (m/s, rad/s) and acceleration (m/s^2, rad/s^2) limits per DOF, > 0; n = 5 for
        q = (d_x, d_y, d_z, phi_x, phi_y).
    q_min, q_max : array_like (n,)
        Admissible range of targets per DOF (m, rad), q_min <= q_max.

    Attributes
    ----------
    q, v, target : ndarray (n,)
        Setpoint, its velocity and the target (copies).

    Notes
    -----
    Call `reset(q)` with the present position before use (the constructor starts at rest at the
    middle of the range, or at 0 if 0 is inside it).
    """

    def __init__(self, sample_time_s, v_max, a_max, q_min, q_max):
        t = float(sample_time_s)
        if not (math.isfinite(t) and t > 0.0):
            raise ValueError(f"TrajectoryGenerator: sample_time_s must be > 0 s, got {sample_time_s!r}")
        v_max = _vector(v_max, None, "v_max")
        n = v_max.size
        a_max = _vector(a_max, n, "a_max")
        q_min = _vector(q_min, n, "q_min")
        q_max = _vector(q_max, n, "q_max")
        for name, arr in (("v_max", v_max), ("a_max", a_max)):
            if np.any(arr <= 0.0):
                raise ValueError(f"TrajectoryGenerator: {name} must be > 0 for every DOF, "
                                 f"got {arr.tolist()}")
        if np.any(q_min > q_max):
            raise ValueError(f"TrajectoryGenerator: q_min must be <= q_max, got q_min="
                             f"{q_min.tolist()}, q_max={q_max.tolist()}")
        self.sample_time_s = t
        self.n = n
        self.v_max, self.a_max, self.q_min, self.q_max = v_max, a_max, q_min, q_max
        self._a_step = a_max * t                              # largest velocity change per sample
        # rounding tolerance for "at the target" (far below any physical resolution)
        self._eps = 1e-12 * np.maximum(np.maximum(np.abs(q_min), np.abs(q_max)),
                                       np.maximum(q_max - q_min, 1e-300))
        # per DOF constants of `step` as floats: (a T, v_max, a T^2, eps, q_min, q_max)
        self._dof = list(zip(self._a_step.tolist(), v_max.tolist(),
                             (self._a_step * t).tolist(), self._eps.tolist(), q_min.tolist(),
                             q_max.tolist()))
        start = np.where((q_min <= 0.0) & (q_max >= 0.0), 0.0, 0.5 * (q_min + q_max))
        self.reset(start)

    # -- inputs -------------------------------------------------------------------------------------
    def check(self, q) -> np.ndarray:
        """`q` as an array (n,) if it is a valid target, else `SetpointError` saying why."""
        try:
            arr = np.array(q, dtype=float).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise SetpointError(f"setpoint must be {self.n} numbers, got {q!r}") from exc
        if arr.shape != (self.n,):
            raise SetpointError(f"setpoint must be {self.n} values, got {arr.size}")
        if not np.all(np.isfinite(arr)):
            raise SetpointError(f"setpoint must be finite, got {arr.tolist()}")
        bad = np.flatnonzero((arr < self.q_min) | (arr > self.q_max))
        if bad.size:
            parts = [f"{_name(j, self.n)} = {arr[j]:.6g} outside [{self.q_min[j]:.6g}, "
                     f"{self.q_max[j]:.6g}]" for j in bad]
            raise SetpointError("setpoint out of range: " + "; ".join(parts))
        return arr

    def reset(self, q) -> None:
        """Stand still at q (n,) with the target q; raises `SetpointError` outside the range."""
        q = self.check(q)
        self._q = q.tolist()
        self._v = [0.0] * self.n
        self._a = [0.0] * self.n
        self._target = q.tolist()
        self._resting = False

    def set_target(self, q) -> None:
        """New target (n,); raises `SetpointError` (and keeps the old target) if it is refused."""
        self._target = self.check(q).tolist()
        self._resting = False

    # -- run time -----------------------------------------------------------------------------------
    def step(self):
        """Advance one sample; returns copies of (q_ref, v_ref, a_ref), each (n,)."""
        if self._resting:  # standing on the target: nothing to compute (the usual case)
            q, v, a = self._rest
            return q.copy(), v.copy(), a.copy()
        t = self.sample_time_s
        q_next, v_next, a_next = [], [], []
        # per DOF in floats (numpy's call overhead would dominate these few values)
        for q, v, target, (a_step, v_max, unit, eps, q_lo, q_hi) in zip(
                self._q, self._v, self._target, self._dof):
            e = target - q
            distance = abs(e)
            # v_stop(e): the largest v >= 0 for which q += T v followed by braking v -= a T
            # every sample travels at most |e|. With m = floor(v / (a T)) full braking steps the
            # travel is T [(m + 1) v - a T m (m + 1) / 2]; m follows from the real root of
            # a T^2 n (n + 1) / 2 = |e|, then v from the linear relation.
            m = float(math.floor(-0.5 + math.sqrt(0.25 + 2.0 * distance / unit)))
            v_stop = distance / (t * (m + 1.0)) + 0.5 * a_step * m
            direction = 1.0 if e > 0.0 else (-1.0 if e < 0.0 else 0.0)
            # (conditional expressions: the min/max builtins cost ten times as much here)
            v_new = direction * (v_stop if v_stop < v_max else v_max)  # noqa: FURB136
            lo, hi = v - a_step, v + a_step           # |a| <= a_max
            v_new = hi if v_new > hi else (lo if v_new < lo else v_new)  # noqa: FURB136
            v_new = v_max if v_new > v_max else (-v_max if v_new < -v_max else v_new)  # noqa: FURB136
            q_new = q + t * v_new
            # the exact stopping speed lands on the target; rounding may leave it a hair off
            if abs(target - q_new) <= eps:
                q_new = target
            # braking onto a target at the range's end can pass it by an ulp: never the range
            q_new = q_hi if q_new > q_hi else (q_lo if q_new < q_lo else q_new)  # noqa: FURB136
            q_next.append(q_new)
            v_next.append(v_new)
            a_next.append((v_new - v) / t)
        self._q, self._v, self._a = q_next, v_next, a_next
        out = np.array(q_next, float), np.array(v_next, float), np.array(a_next, float)
        self._resting = q_next == self._target and not any(v_next) and not any(a_next)
        if self._resting:
            self._rest = out
            return out[0].copy(), out[1].copy(), out[2].copy()
        return out

    @property
    def at_target(self) -> bool:
        """True when every DOF stands still on its target."""
        return self._resting or (self._q == self._target and not any(self._v))

    @property
    def q(self) -> np.ndarray:
        return np.array(self._q, float)

    @property
    def v(self) -> np.ndarray:
        return np.array(self._v, float)

    @property
    def a(self) -> np.ndarray:
        return np.array(self._a, float)

    @property
    def target(self) -> np.ndarray:
        return np.array(self._target, float)
