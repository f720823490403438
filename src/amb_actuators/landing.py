"""Landing currents: what the actuators drive on their own when the controller falls silent or its
position estimate cannot be trusted (no rclpy).

Open loop there is no stable way down: the permanent magnets' negative stiffness (k_s ~ 110e6 N/m
on RTP1's z axis, (14)) makes every constant-current equilibrium unstable, in z and in the tilts
alike (k_s of (8) is positive for every i). What open-loop currents can do is choose the
direction of the fall and bound its energy. `LandingCurrents` drives the currents that make at
the operating point q = 0 (the levitating pose, where a silent controller leaves the rotor) the
coil force

    F_land = F_hold(0) + M a_land,   a_land = -g (gamma, gamma, beta, 0, 0)

- F_hold(0), the coil force that balances gravity against the magnets at q = 0: the mean of the
  controller's commands while the rotor levitated near q = 0 (`hold_force_q`, measured by the
  actuators; it carries what the model misses: a workpiece heavier or lighter than announced,
  its centre of gravity, the sensors' offsets), else the model's `holding_force_q`;
- M a_land, with M the mass matrix (workpiece included): a pure translation, beta g down and
  gamma g towards the -x / -y radial safety bearings, no angular acceleration (a force of
  beta m g along z alone tips the rotor wherever the centre of gravity is off the axis or above
  B: M couples translation and tilt).

The hand-over matters as much. A silent controller's last command stays on the coils until the
watchdog fires (4 samples); that command carries the loop's noise (about 900 N RMS per axis on
RTP1), and its push, grown by the instability, tipped 2 of 24 noise seeds onto an upper safety
bearing on one side, where the magnets held it until the currents faded and it then dropped
the whole clearance and more. So the landing starts with a counter-pulse as long as the hold
(`kick_q`, `kick_s`) that takes that push back out of every unstable mode exactly
(`_counter_force_q`).

The rotor then falls onto the lower safety bearings; the work done on the way is the bias
beta m g h plus the magnets' k_s h^2 / 2 over the clearance h, so z reaches them at about

    v_fall = sqrt(2 W / m),  W = -integral of F_net(q) . dq from q = 0 to the landed pose

(`fall_speed_m_s`, about sqrt(k_s / m) h, 28-29 mm/s on the configured tables with 900 kg). A
rotor that tips about its first contact meets the bearings faster at the far side; the energy W
in the one point that moves fastest bounds every contact (`touchdown_bound_m_s`, about 2 v_fall). A
controlled landing by the supervisor touches at < 2 mm/s (docs/operation.md). After `fall_s`
the currents ramp to zero over `release_s`; at zero current the rotor on the lower bearings is
pressed down by its weight and the magnets (k_s h ~ 11 kN on RTP1), so it stays there.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import quad

from amb_model import TableModel, holding_force_q
from amb_model import force_law as fl
from amb_model.allocation import reduced_allocation

__all__ = ["DOWN_FORCE_FRACTION", "LandingCurrents", "landing_currents"]

#: beta of the module docstring. The fall along z has to outrun the tilt that the rotor's own
#: motion at the silence grows into (the counter-pulse takes out the held command, not the
#: state): the z bias beta g / p^2 (cosh p t - 1) against the rim's R omega_0 / p sinh p t, so
#: the tilt rate tolerated grows with beta. At 0.1 the margin tuning (`MARGIN_T_SIGMA_S`, whose
#: loop follows the sensor noise 3-4x more) tipped seed 3 of 0-11 onto an upper bearing on both
#: tables, wedged there; at 0.2 none of 0-11, at the paper's 5 ms none of 0-5 either, every
#: touch below `touchdown_bound_m_s` (which the bias raises from 53 to 61 mm/s on RTP1).
DOWN_FORCE_FRACTION = 0.2


class LandingCurrents:
    """Open-loop landing currents of one table model (see module docstring).

    Parameters
    ----------
    model : TableModel
        With the payload the table carries (`TableModel.with_payload`).
    down_force_fraction : float
        beta: downward acceleration at q = 0 as a fraction of g, in (0, 1]; default
        `DOWN_FORCE_FRACTION`.
    radial_force_fraction : float
        gamma: acceleration towards the -x and -y radial safety bearings, fraction of g, [0, 1].
    fall_s : float
        Time the landing currents are held (s), > 0.
    release_s : float
        Ramp from the landing currents to zero afterwards (s), >= 0.
    hold_force_q : array (5,), optional
        F_hold(0) (N, N m) as measured (the mean command while levitating near q = 0); default
        the model's `holding_force_q`.
    kick_q : array (5,), optional
        Force (N, N m) that the coils held beyond F_hold(0) for `kick_s` before the landing
        started (a silent controller's last command, held until the watchdog fired).
    kick_s : float
        How long it was held (s), >= 0. The landing starts with a pulse as long that takes the
        kick back out of the unstable modes (`counter_currents_a` for `counter_s`).

    Attributes
    ----------
    currents_a : ndarray (10,)
        Landing currents M1..M10 (A), within the current limits.
    force_q : ndarray (5,)
        The coil force they make at q = 0 (N, N m).
    """

    def __init__(self, model: TableModel, down_force_fraction: float = DOWN_FORCE_FRACTION,
                 radial_force_fraction: float = 0.02, fall_s: float = 0.3,
                 release_s: float = 0.2, hold_force_q=None, kick_q=None,
                 kick_s: float = 0.0, failed_pairs: tuple = ()) -> None:
        checks = (("down_force_fraction", down_force_fraction, 0.0, 1.0, True),
                  ("radial_force_fraction", radial_force_fraction, 0.0, 1.0, False),
                  ("fall_s", fall_s, 0.0, 60.0, True), ("release_s", release_s, 0.0, 60.0, False))
        for name, value, low, high, open_low in checks:
            ok = math.isfinite(value) and (value > low if open_low else value >= low) and value <= high
            if not ok:
                raise ValueError(f"LandingCurrents.{name}: expected a value in "
                                 f"{'(' if open_low else '['}{low:g}, {high:g}], got {value!r}")
        self.model = model
        # pairs that no longer follow their reference (README "A failed coil pair"): the
        # others make the force, minimum norm (3) over them
        self.failed_pairs = tuple(sorted(int(j) for j in failed_pairs))
        self._allocation = (np.asarray(model.J_BAF, dtype=float) if not self.failed_pairs
                            else reduced_allocation(model.A_actuators, self.failed_pairs))
        self.down_force_fraction = float(down_force_fraction)
        self.radial_force_fraction = float(radial_force_fraction)
        self.fall_s = float(fall_s)
        self.release_s = float(release_s)
        a_land = np.zeros(5)   # a_land = -g (gamma, gamma, beta, 0, 0)
        a_land[:2] = -self.radial_force_fraction * model.gravity_m_s2
        a_land[2] = -self.down_force_fraction * model.gravity_m_s2
        bias = np.asarray(model.mass_matrix, dtype=float) @ a_land
        hold = holding_force_q(model) if hold_force_q is None else np.asarray(hold_force_q, float)
        if hold.shape != (5,) or not np.all(np.isfinite(hold)):
            raise ValueError(f"LandingCurrents.hold_force_q: expected 5 finite values (N, N m), "
                             f"got {hold_force_q!r}")
        self.force_q = hold + bias
        self.currents_a = self._currents(self.force_q)
        self.counter_s, self.counter_currents_a = 0.0, self.currents_a
        counter = None if kick_q is None or kick_s <= 0.0 else self._counter_force_q(
            kick_q, float(kick_s))
        if counter is not None:
            self.counter_s = float(kick_s)
            self.counter_currents_a = self._currents(self.force_q + counter)

    def _currents(self, force_q) -> np.ndarray:
        m = self.model
        current, _ = fl.current_for_force_increment(self._allocation @ force_q, m.d_op_m, m.a,
                                                    m.h0, m.k1, m.k2)
        limit = np.asarray(m.current_limit_a, dtype=float)
        current = np.clip(current, -limit, limit)
        current.flags.writeable = False
        return current

    def _counter_force_q(self, kick_q, t1: float) -> np.ndarray | None:
        """The force -M e^(P t1) M^-1 kick_q that, held for t1 after a kick held for t1, leaves
        nothing in the unstable modes of M q'' = K_s q + F (P = (M^-1 K_s)^(1/2)): there
        u = q + P^-1 q' obeys u' = P u + P^-1 M^-1 F, the kick leaves u1 = P^-2 (e^(P t1) - I)
        M^-1 kick_q and the pulse takes it out exactly. None if t1 > 1/p_max (e^(p t1) > e):
        the rotor has moved on its own by then beyond the linear prediction (a wall-clock
        watchdog's 30 ms in realtime)."""
        m = self.model
        lam, vec = np.linalg.eig(np.linalg.solve(m.mass_matrix, m.stiffness_q))
        lam, vec = lam.real, vec.real
        if t1 * math.sqrt(max(float(lam.max()), 0.0)) > 1.0:
            return None
        # stable modes (lam <= 0): the pulse just takes the momentum back
        growth = np.exp(np.sqrt(np.clip(lam, 0.0, None)) * t1)
        expm = vec @ np.diag(growth) @ np.linalg.inv(vec)
        return -m.mass_matrix @ expm @ np.linalg.solve(m.mass_matrix, np.asarray(kick_q, float))

    def replaced(self, model: TableModel | None = None, hold_force_q=None, kick_q=None,
                 kick_s: float = 0.0, failed_pairs: tuple | None = None) -> LandingCurrents:
        """The same landing for another `model` (workpiece), a measured `hold_force_q`, a held
        `kick_q` (see the class), `failed_pairs` left out (default: the same as now)."""
        return LandingCurrents(self.model if model is None else model, self.down_force_fraction,
                               self.radial_force_fraction, self.fall_s, self.release_s,
                               hold_force_q, kick_q, kick_s,
                               self.failed_pairs if failed_pairs is None else failed_pairs)

    def current_ref(self, elapsed_s: float) -> np.ndarray:
        """Current references (10,) (A) at ``elapsed_s`` after the landing started."""
        if elapsed_s < self.counter_s - 0.5 * self.model.sample_time_s:
            return self.counter_currents_a.copy()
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

    def fall_speed_m_s(self) -> float:
        """Speed at which the rotor reaches the lower bearings falling from rest at q = 0 along
        the straight line to the landed pose under the landing currents: sqrt(2 W / m) with W
        the work of coils, magnets (8) and gravity on the way; a pure z-translation (no tilt,
        no current-loop lag)."""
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

    def touchdown_bound_m_s(self) -> float:
        """Bound of the contact speed anywhere on the rotor: the fall's energy W all in the one
        point that moves fastest for a given kinetic energy. With a_j the row of A of pair j,
        the speed of its gap is a_j q', and (q' M q') / 2 = W allows at most
        sqrt(2 W a_j M^-1 a_j^T): the fall speed times sqrt(m max_j a_j M^-1 a_j^T) (about 2
        here, what a rotor tipping about a first contact adds at the far side). Assumes the
        hand-over's push is taken back out (`kick_q`)."""
        m = self.model
        a = np.asarray(m.A_actuators, dtype=float)
        reach = np.einsum("ij,ij->i", a, np.linalg.solve(m.mass_matrix, a.T).T)
        return self.fall_speed_m_s() * math.sqrt(m.mass_kg * float(reach.max()))


def landing_currents(model: TableModel, **options) -> np.ndarray:
    """The landing currents (10,) (A) of `LandingCurrents` (same options)."""
    return LandingCurrents(model, **options).currents_a.copy()
