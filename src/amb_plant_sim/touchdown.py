"""Touchdown speeds: every new safety-bearing contact of the plant and its contact-normal speed at
the instant of first touch (no rclpy).

The speed comes from the plant's continuous model integrated over the sample in which the contact
began (solve_ivp with the gap as event), not from the post-impact sample.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy.integrate import solve_ivp

from .plant import Plant

__all__ = ["Touch", "TouchdownMeter"]


class Touch(NamedTuple):
    """A new safety-bearing contact: time (s), pair index (0..9), side ("lower" / "upper"),
    contact-normal speed at first touch (m/s, >= 0)."""

    t_s: float
    pair: int
    side: str
    speed_m_s: float


class TouchdownMeter:
    """New contacts of the plant's safety bearings and their normal speed at first touch.

    Call `before` with the plant before `Plant.step` and `after` with the same disturbance force
    after it. A contact row (pair, side) that was open at the sample and is closed after it is a
    touch; its speed is found by integrating `Plant.derivative` from the state before the step
    with the current reference that acted (`Plant.i_applied`) to the event gap = limit. Slow
    touches (approach speed below `exact_above_m_s` by the states' own rate) are recorded with
    that rate, to keep the cost bounded while resting on the bearings.
    """

    def __init__(self, plant: Plant, exact_above_m_s: float = 1e-5):
        self.plant = plant
        self.exact_above_m_s = float(exact_above_m_s)
        self.touches: list[Touch] = []
        m = plant.model
        self._a = np.asarray(m.A_actuators, dtype=float)
        self._lower = np.asarray(m.d_lower_m, dtype=float)
        self._upper = np.asarray(m.d_upper_m, dtype=float)
        self._d_op = np.asarray(m.d_op_m, dtype=float)
        self._x = None
        self._closed = self._rows(plant.q)
        lay = plant.layout
        atol = np.full(lay.size, 1e-14)                 # m: sensor filter states
        atol[lay.q] = 1e-14
        atol[lay.dq] = 1e-11
        atol[lay.current] = 1e-9
        atol[lay.current_rate] = 1e-6
        self._atol = atol

    def _rows(self, q):
        d = self._d_op + self._a @ q
        return np.concatenate([d <= self._lower, d >= self._upper])

    def before(self) -> None:
        self._x = self.plant.x
        self._t = self.plant.t
        self._closed = self._rows(self.plant.q)

    def after(self, f_dist=None) -> list[Touch]:
        closed = self._rows(self.plant.q)
        new = np.flatnonzero(closed & ~self._closed)
        found = []
        for row in new:
            pair, side = int(row % 10), ("lower" if row < 10 else "upper")
            found.append(Touch(self._t, pair, side, self._speed(pair, side, f_dist)))
        self._closed = closed
        self.touches.extend(found)
        return found

    def _speed(self, pair: int, side: str, f_dist) -> float:
        plant = self.plant
        lay = plant.layout
        x0 = self._x
        a = self._a[pair]
        sign = -1.0 if side == "lower" else 1.0
        rate0 = sign * float(a @ x0[lay.dq])
        limit = self._lower[pair] if side == "lower" else self._upper[pair]
        if rate0 < self.exact_above_m_s:
            return max(rate0, 0.0)
        i_applied = plant.i_applied
        f = None if f_dist is None else np.asarray(f_dist, dtype=float)

        def gap(t, x):
            return sign * (limit - (self._d_op[pair] + a @ x[lay.q]))   # > 0 while open

        gap.terminal = True
        gap.direction = -1.0
        # LSODA: other pairs may already rest on their bearings (stiff contacts)
        sol = solve_ivp(lambda t, x: plant.derivative(t, x, i_applied, f),
                        (0.0, plant.model.sample_time_s), x0, events=gap, rtol=1e-8,
                        atol=self._atol, method="LSODA")
        x_touch = sol.y_events[0][0] if sol.t_events[0].size else sol.y[:, -1]
        return max(sign * float(a @ x_touch[lay.dq]), 0.0)

    def max_speed(self, t_from: float = -math.inf, t_to: float = math.inf,
                  side: str | None = None) -> float:
        """Largest touch speed (m/s) in [t_from, t_to] (optionally one side); 0 if none."""
        speeds = [t.speed_m_s for t in self.touches
                  if t_from <= t.t_s <= t_to and (side is None or t.side == side)]
        return max(speeds, default=0.0)
