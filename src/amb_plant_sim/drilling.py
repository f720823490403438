"""A small drilling force model for Fig. 14 (RTP2, 30 mm drill): a static thrust plus periodic
components at the spindle frequency and its lip-passing harmonic.

The paper gives the drill diameter (30 mm), the table (RTP2), T_sigma = 12 ms and the fundamental
of the vibration (about 8 Hz); everything else here is an assumption, stated in
:class:`DrillingProcess` and docs/figures.md:

- feed force (thrust) of a twist drill, ``F_f = 0.5 k_c (D/2) f_n sin(kappa_r)`` with the
  specific cutting force k_c, feed per revolution f_n and half point angle kappa_r (118 deg point);
- the spindle turns at the 8 Hz fundamental (480 rpm, 45 m/min cutting speed at D = 30 mm);
- a static radial force (a fraction of the thrust, from a slightly inclined drill axis / lip-height
  error), a radial force rotating with the spindle (runout, lip asymmetry) and a thrust ripple at
  the lip-passing frequency (2 lips: 16 Hz);
- the drill point enters over `entry_s` (time-compressed: at the real feed the 9 mm point would
  take seconds), then the force stays until `end_s`.

The reaction on the table acts at the hole position p (relative to B): ``F_q = (F, p x F)``,
of which the moments about x and y are controlled DOF (section 1: phi_z is not).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["DrillingProcess", "drilling_force_q"]


@dataclass(frozen=True)
class DrillingProcess:
    """Parameters of the drilling force model (SI units).

    diameter_m : drill diameter D (paper: 30 mm)
    feed_per_rev_m : f_n (assumption 0.1 mm)
    specific_cutting_force_pa : k_c (assumption 2000 N/mm^2, structural steel)
    point_angle_deg : drill point angle (118 deg)
    spindle_hz : spindle speed (the paper's 8 Hz fundamental)
    lips : cutting lips (2): thrust ripple at lips * spindle_hz
    static_radial_fraction : static radial force / thrust, along +y (assumption 0.10)
    rotating_radial_fraction : radial force rotating with the spindle / thrust (assumption 0.08)
    thrust_ripple_fraction : thrust ripple amplitude / thrust at the lip frequency (0.10)
    hole_position_m : hole on the workpiece relative to B (assumption (0.45, 0, 0.25) m)
    start_s, entry_s, end_s : drill touches at start_s, full engagement after entry_s, leaves at
        end_s (the force falls to zero over entry_s again)
    """

    diameter_m: float = 0.030
    feed_per_rev_m: float = 0.1e-3
    specific_cutting_force_pa: float = 2000e6
    point_angle_deg: float = 118.0
    spindle_hz: float = 8.0
    lips: int = 2
    static_radial_fraction: float = 0.10
    rotating_radial_fraction: float = 0.08
    thrust_ripple_fraction: float = 0.10
    hole_position_m: tuple = (0.45, 0.0, 0.25)
    start_s: float = 0.2
    entry_s: float = 0.2
    end_s: float = math.inf

    @property
    def thrust_n(self) -> float:
        """Static feed force F_f = 0.5 k_c (D/2) f_n sin(kappa_r) (N)."""
        kappa = math.radians(self.point_angle_deg / 2.0)
        return (0.5 * self.specific_cutting_force_pa * (self.diameter_m / 2.0)
                * self.feed_per_rev_m * math.sin(kappa))

    def engagement(self, t) -> np.ndarray:
        """0..1: the drill point entering (linear over entry_s) and leaving."""
        t = np.asarray(t, dtype=float)
        if self.entry_s <= 0.0:
            return ((t >= self.start_s) & (t < self.end_s)).astype(float)
        rise = np.clip((t - self.start_s) / self.entry_s, 0.0, 1.0)
        fall = np.clip((self.end_s + self.entry_s - t) / self.entry_s, 0.0, 1.0)
        return np.minimum(rise, fall)

    def force_on_table(self, t) -> np.ndarray:
        """Force on the workpiece (n, 3) in the stator frame (N): the drill pushes down."""
        t = np.asarray(t, dtype=float)
        w = 2.0 * np.pi * self.spindle_hz * (t - self.start_s)
        f = self.thrust_n * self.engagement(t)
        thrust = f * (1.0 + self.thrust_ripple_fraction * np.sin(self.lips * w))
        radial = self.rotating_radial_fraction * f
        fx = radial * np.cos(w)
        fy = self.static_radial_fraction * f + radial * np.sin(w)
        return np.column_stack([fx, fy, -thrust])


def drilling_force_q(process: DrillingProcess, t) -> np.ndarray:
    """Generalised disturbance force F_q = (F_x, F_y, F_z, M_x, M_y) (n, 5) at B (N, N m)."""
    force = process.force_on_table(t)
    p = np.asarray(process.hole_position_m, dtype=float)
    moment = np.cross(np.broadcast_to(p, force.shape), force)
    return np.column_stack([force, moment[:, :2]])
