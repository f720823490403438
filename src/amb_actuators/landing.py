"""Landing currents: what the actuators drive on their own when the controller falls silent or its
position estimate cannot be trusted (no rclpy).

Open loop there is no stable way down: the permanent magnets' negative stiffness (k_s ~ 110e6 N/m
on RTP1's z axis, (14)) makes every constant-current equilibrium unstable, whatever the current
(k_s of (8) is positive for every i). What open-loop currents can do is choose the direction and
bound the energy of the fall. `LandingCurrents` drives, from the moment it starts, the currents
that make at the operating point q = 0 (the levitating pose, where a silent controller leaves the
rotor) the coil force

    F_land = F_hold(0) - beta m g e_z - gamma m g (e_x + e_y)

with F_hold(0) the coil force that balances gravity against the permanent magnets at q = 0
(`holding_force_q`), i.e. a net force of beta m g down (and gamma m g towards the -x / -y radial
safety bearings), no net moment. The rotor falls onto the lower safety bearings; the work done
on the way is the bias beta m g h plus the magnets' k_s h^2 / 2 over the clearance h, so it
touches with about

    v_touch = sqrt(2 W / m),  W = -integral of F_net(q) . dq from q = 0 to the landed pose

(`touchdown_velocity_bound_m_s`, about sqrt(k_s / m) h ~ 20 mm/s on the configured tables; a
controlled landing by the supervisor touches at < 1 mm/s, docs/operation.md). beta must cover
the uncertainty of the payload the model assumes: a rotor lighter than modelled by more than
beta m g would go up instead. After `fall_s` the currents ramp to zero over `release_s`; at zero
current the rotor on the lower bearings is pressed down by its weight and the magnets
(k_s h ~ 11 kN on RTP1), so it stays there.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import quad

from amb_model import TableModel, holding_force_q
from amb_model import force_law as fl

__all__ = ["LandingCurrents", "landing_currents"]


class LandingCurrents:
    """Open-loop landing currents of one table model (see module docstring).

    Parameters
    ----------
    model : TableModel
        With the payload the table carries (`TableModel.with_payload`).
    down_force_fraction : float
        beta: net downward force at q = 0 as a fraction of the weight m g, in (0, 1].
    radial_force_fraction : float
        gamma: net force towards the -x and -y radial safety bearings, fraction of m g, [0, 1].
    fall_s : float
        Time the landing currents are held (s), > 0.
    release_s : float
        Ramp from the landing currents to zero afterwards (s), >= 0.

    Attributes
    ----------
    currents_a : ndarray (10,)
        Landing currents M1..M10 (A), within the current limits.
    force_q : ndarray (5,)
        The coil force they make at q = 0 (N, N m).
    """

    def __init__(self, model: TableModel, down_force_fraction: float = 0.1,
                 radial_force_fraction: float = 0.02, fall_s: float = 0.3,
                 release_s: float = 0.2) -> None:
        checks = (("down_force_fraction", down_force_fraction, 0.0, 1.0, True),
                  ("radial_force_fraction", radial_force_fraction, 0.0, 1.0, False),
                  ("fall_s", fall_s, 0.0, 60.0, True), ("release_s", release_s, 0.0, 60.0, False))
        for name, value, low, high, open_low in checks:
            ok = math.isfinite(value) and (value > low if open_low else value >= low) and value <= high
            if not ok:
                raise ValueError(f"LandingCurrents.{name}: expected a value in "
                                 f"{'(' if open_low else '['}{low:g}, {high:g}], got {value!r}")
        self.model = model
        self.down_force_fraction = float(down_force_fraction)
        self.radial_force_fraction = float(radial_force_fraction)
        self.fall_s = float(fall_s)
        self.release_s = float(release_s)
        weight = model.mass_kg * model.gravity_m_s2
        bias = np.zeros(5)
        bias[2] = -self.down_force_fraction * weight
        bias[:2] = -self.radial_force_fraction * weight
        self.force_q = holding_force_q(model) + bias
        current, _ = fl.current_for_force_increment(model.J_BAF @ self.force_q, model.d_op_m,
                                                    model.a, model.h0, model.k1, model.k2)
        limit = np.asarray(model.current_limit_a, dtype=float)
        self.currents_a = np.clip(current, -limit, limit)
        self.currents_a.flags.writeable = False

    def current_ref(self, elapsed_s: float) -> np.ndarray:
        """Current references (10,) (A) at ``elapsed_s`` after the landing started."""
        if elapsed_s <= self.fall_s:
            return self.currents_a.copy()
        if self.release_s <= 0.0:
            return np.zeros(10)
        share = max(0.0, 1.0 - (elapsed_s - self.fall_s) / self.release_s)
        return share * self.currents_a

    @property
    def duration_s(self) -> float:
        """Time after which the currents are zero (s)."""
        return self.fall_s + self.release_s

    def touchdown_velocity_bound_m_s(self) -> float:
        """Speed at which the rotor reaches the lower bearings falling from rest at q = 0 along
        the straight line to the landed pose under the landing currents (energy, (8)); a pure
        z-translation, so the tilts' own instability and the current loop's lag are left out
        (they add a little, see docs/operation.md)."""
        m = self.model
        target = np.asarray(m.landed_q_m, dtype=float)
        law = (m.a, m.h0, m.k1, m.k2)

        def power(s):
            q = s * target
            force = m.A_actuators.T @ fl.hybrid_force(self.currents_a, m.actuator_gap(q), *law)
            return float((force + m.gravity_q) @ target)

        work, _ = quad(power, 0.0, 1.0)
        kinetic_mass = float(target @ m.mass_matrix @ target) / float(target[2] ** 2)
        return math.sqrt(max(2.0 * work, 0.0) / kinetic_mass)


def landing_currents(model: TableModel, **options) -> np.ndarray:
    """The landing currents (10,) (A) of `LandingCurrents` (same options)."""
    return LandingCurrents(model, **options).currents_a.copy()
