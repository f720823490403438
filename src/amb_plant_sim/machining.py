"""Machining forces on the table for the CNC demo: milling, drilling, and a program of both
(no rclpy).

Every process has ``force_q(t) -> F_q`` (5,) (or (n, 5) for an array of times): the generalised
disturbance force at B, ``F_q = (F, (p x F)_x, (p x F)_y)`` for the force F on the workpiece at
the cutting point p (relative to B); the moment about z is not a controlled DOF (section 1). The
plant takes it as ``Plant.step(i_ref, f_disturbance_q)``.

Milling (`MillingProcess`): a face mill with a vertical spindle, z teeth, spindle speed n, axial
depth a_p, radial width a_e, feed per tooth f_z and specific cutting force k_c (mechanistic model,
e.g. Altintas, "Manufacturing Automation", ch. 2). Tooth j at the immersion angle
``phi_j = 2 pi n (t - start) + 2 pi j / z`` (measured from the normal to the feed) cuts while
``phi_st <= phi_j <= phi_ex`` with the chip thickness ``h = f_z sin(phi_j)``:

    F_t = k_c a_p h,  F_r = K_r F_t,  F_a = K_a F_t            (tangential, radial, axial)
    on the cutter:   F_feed = -F_t cos(phi) - F_r sin(phi),  F_normal = F_t sin(phi) - F_r cos(phi)

and the workpiece feels the opposite, plus the axial force pressing it down (-z). Over one
revolution of a full slot (phi 0..pi) the mean force on the cutter is
``(-z a_p f_z K_r k_c / 4, z a_p f_z k_c / 4)`` (feed, normal): the closed form the tests use.

Drilling: the model of :mod:`amb_plant_sim.drilling` (`DrillingProcess`, Fig. 14), reused through
`Drilling`, not written twice.

`MachiningProgram` runs processes one after another, e.g. drill for 2 s at p1, then mill for 2 s
at p2 (`MachiningProgram.sequence`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from amb_plant_sim.drilling import DrillingProcess, drilling_force_q

__all__ = ["Drilling", "MachiningForce", "MachiningProgram", "MachiningStep", "MillingProcess",
           "generalised_force_q"]

_IMMERSIONS = ("centred", "up", "down")


class MachiningForce(Protocol):
    """Anything with ``force_q(t)``: (5,) for a scalar t, (n, 5) for an array (N, N m)."""

    def force_q(self, t) -> np.ndarray: ...


def generalised_force_q(position_m, force_n) -> np.ndarray:
    """F_q = (F_x, F_y, F_z, (p x F)_x, (p x F)_y) of forces F (n, 3) at p (3,) (N, N m)."""
    force = np.atleast_2d(np.asarray(force_n, dtype=float))
    p = np.asarray(position_m, dtype=float).reshape(3)
    moment = np.cross(np.broadcast_to(p, force.shape), force)
    return np.column_stack([force, moment[:, :2]])


def _engagement(t, start_s, entry_s, end_s):
    """0..1: linear rise over entry_s from start_s, linear fall over entry_s from end_s."""
    if entry_s <= 0.0:
        return ((t >= start_s) & (t < end_s)).astype(float)
    rise = np.clip((t - start_s) / entry_s, 0.0, 1.0)
    fall = np.clip((end_s + entry_s - t) / entry_s, 0.0, 1.0)
    return np.minimum(rise, fall)


def _scalar_or_rows(t, rows: np.ndarray) -> np.ndarray:
    return rows[0] if np.ndim(t) == 0 else rows


@dataclass(frozen=True)
class MillingProcess:
    """Face milling with a vertical spindle (SI units; defaults: an assumed steel roughing cut).

    Attributes
    ----------
    diameter_m : cutter diameter D (0.080 m)
    teeth : z (6)
    spindle_rpm : n (600 rpm: tooth passing at z n / 60 = 60 Hz)
    depth_m : axial depth of cut a_p (2 mm)
    width_m : radial width of cut a_e (40 mm), <= D
    feed_per_tooth_m : f_z (0.15 mm)
    specific_cutting_force_pa : k_c (2000 N/mm^2, structural steel)
    radial_force_ratio : K_r = F_r / F_t (0.3)
    axial_force_ratio : K_a = F_a / F_t (0.2; the axial force presses the workpiece down)
    immersion : "centred" (cutter centre on the middle of the cut), "up" or "down" milling
    feed_direction_deg : feed direction in the x-y plane of the stator, from +x (0 deg)
    position_m : cutting point relative to B (assumption (-0.35, 0.2, 0.25) m: on top of the
        workpiece, off centre)
    start_s, entry_s, end_s : engagement rises over entry_s from start_s and falls over entry_s
        from end_s (the cutter entering and leaving the workpiece)
    """

    diameter_m: float = 0.080
    teeth: int = 6
    spindle_rpm: float = 600.0
    depth_m: float = 2.0e-3
    width_m: float = 0.040
    feed_per_tooth_m: float = 0.15e-3
    specific_cutting_force_pa: float = 2000e6
    radial_force_ratio: float = 0.3
    axial_force_ratio: float = 0.2
    immersion: str = "centred"
    feed_direction_deg: float = 0.0
    position_m: tuple = (-0.35, 0.2, 0.25)
    start_s: float = 0.0
    entry_s: float = 0.05
    end_s: float = math.inf

    def __post_init__(self):
        positive = ("diameter_m", "spindle_rpm", "depth_m", "width_m", "feed_per_tooth_m",
                    "specific_cutting_force_pa")
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"MillingProcess.{name}: expected a finite value > 0, got {value!r}")
        if not (isinstance(self.teeth, (int, np.integer)) and self.teeth >= 1):
            raise ValueError(f"MillingProcess.teeth: expected an int >= 1, got {self.teeth!r}")
        if self.width_m > self.diameter_m:
            raise ValueError(f"MillingProcess.width_m: expected <= diameter_m = {self.diameter_m} m, "
                             f"got {self.width_m}")
        if self.immersion not in _IMMERSIONS:
            raise ValueError(f"MillingProcess.immersion: expected one of {_IMMERSIONS}, "
                             f"got {self.immersion!r}")
        for name in ("radial_force_ratio", "axial_force_ratio", "entry_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"MillingProcess.{name}: expected a finite value >= 0, got {value!r}")
        if len(self.position_m) != 3 or not all(math.isfinite(v) for v in self.position_m):
            raise ValueError(f"MillingProcess.position_m: expected 3 finite values (m), "
                             f"got {self.position_m!r}")

    @property
    def tooth_passing_hz(self) -> float:
        """z n / 60 (Hz)."""
        return self.teeth * self.spindle_rpm / 60.0

    @property
    def immersion_angles_rad(self) -> tuple[float, float]:
        """(phi_st, phi_ex): the teeth cut between these angles from the normal to the feed."""
        ratio = self.width_m / self.diameter_m
        if self.immersion == "up":
            return 0.0, math.acos(1.0 - 2.0 * ratio)
        if self.immersion == "down":
            return math.pi - math.acos(1.0 - 2.0 * ratio), math.pi
        half = math.asin(ratio)
        return 0.5 * math.pi - half, 0.5 * math.pi + half

    def force_on_table(self, t) -> np.ndarray:
        """Force on the workpiece (n, 3) in the stator frame (N)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        phi_st, phi_ex = self.immersion_angles_rad
        rev_hz = self.spindle_rpm / 60.0
        angles = (2.0 * np.pi * rev_hz * (t - self.start_s))[:, None] + (
            2.0 * np.pi * np.arange(self.teeth) / self.teeth)[None, :]
        phi = np.mod(angles, 2.0 * np.pi)
        cutting = (phi >= phi_st) & (phi <= phi_ex)
        chip = np.where(cutting, self.feed_per_tooth_m * np.sin(phi), 0.0)   # h = f_z sin(phi)
        f_t = self.specific_cutting_force_pa * self.depth_m * chip
        f_r = self.radial_force_ratio * f_t
        on_cutter_feed = (-f_t * np.cos(phi) - f_r * np.sin(phi)).sum(axis=1)
        on_cutter_normal = (f_t * np.sin(phi) - f_r * np.cos(phi)).sum(axis=1)
        axial = self.axial_force_ratio * f_t.sum(axis=1)
        scale = _engagement(t, self.start_s, self.entry_s, self.end_s)
        heading = math.radians(self.feed_direction_deg)
        feed = np.array([math.cos(heading), math.sin(heading)])
        normal = np.array([-math.sin(heading), math.cos(heading)])
        planar = -(on_cutter_feed[:, None] * feed + on_cutter_normal[:, None] * normal)
        return scale[:, None] * np.column_stack([planar, -axial])

    def force_q(self, t) -> np.ndarray:
        """Generalised force at B: (5,) for a scalar t, (n, 5) for an array (N, N m)."""
        rows = generalised_force_q(self.position_m, self.force_on_table(t))
        return _scalar_or_rows(t, rows)


@dataclass(frozen=True)
class Drilling:
    """`amb_plant_sim.drilling.DrillingProcess` behind the common ``force_q(t)`` interface."""

    process: DrillingProcess = field(default_factory=DrillingProcess)

    def force_q(self, t) -> np.ndarray:
        rows = drilling_force_q(self.process, np.atleast_1d(np.asarray(t, dtype=float)))
        return _scalar_or_rows(t, rows)


@dataclass(frozen=True)
class MachiningStep:
    """One operation of a program: ``name``, the process (times already placed), its window."""

    name: str
    process: MachiningForce
    start_s: float
    end_s: float


class MachiningProgram:
    """Operations one after another; ``force_q(t)`` is the sum of the active ones.

    Build it with `sequence`; ``steps`` lists the placed operations, ``end_s`` the end of the last.
    """

    def __init__(self, steps: Sequence[MachiningStep]):
        self.steps = tuple(steps)
        self.end_s = max((s.end_s for s in self.steps), default=0.0)

    @classmethod
    def sequence(cls, operations, start_s: float = 0.0, pause_s: float = 0.0) -> MachiningProgram:
        """Place operations ``(name, process, duration_s)`` back to back from ``start_s`` with
        ``pause_s`` between them. ``process`` is a `MillingProcess`, a `DrillingProcess` (wrapped
        in `Drilling`) or a `Drilling`; its start and end are set so that the force rises from
        the step's start and is gone at its end (the ramps of entry_s stay inside the window)."""
        steps = []
        t = float(start_s)
        for name, process, duration in operations:
            duration = float(duration)
            if not (math.isfinite(duration) and duration > 0.0):
                raise ValueError(f"MachiningProgram: duration of {name!r} must be > 0 s, "
                                 f"got {duration!r}")
            if isinstance(process, Drilling):
                process = process.process
            entry = min(float(process.entry_s), 0.5 * duration)
            placed = dataclasses.replace(process, start_s=t, entry_s=entry,
                                         end_s=t + duration - entry)
            if isinstance(placed, DrillingProcess):
                placed = Drilling(placed)
            steps.append(MachiningStep(str(name), placed, t, t + duration))
            t += duration + float(pause_s)
        return cls(steps)

    def force_q(self, t) -> np.ndarray:
        """Sum of the steps' generalised forces: (5,) for a scalar t, (n, 5) for an array."""
        t_arr = np.atleast_1d(np.asarray(t, dtype=float))
        total = np.zeros((t_arr.size, 5))
        for step in self.steps:
            inside = (t_arr >= step.start_s) & (t_arr <= step.end_s)
            if inside.any():
                total[inside] += np.atleast_2d(step.process.force_q(t_arr[inside]))
        return _scalar_or_rows(t, total)

    def active(self, t: float) -> str | None:
        """Name of the step running at t, or None."""
        for step in self.steps:
            if step.start_s <= t <= step.end_s:
                return step.name
        return None
