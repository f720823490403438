"""The coil force, and the coil currents, that hold the rotor at rest without bearing contact
(no rclpy)."""

from __future__ import annotations

import numpy as np

from . import force_law as fl
from .model import TableModel

__all__ = ["holding_currents", "holding_force_q"]


def holding_force_q(model: TableModel, q=None) -> np.ndarray:
    """Generalised coil force (5,) (N, N m) that holds the rotor at rest at pose q (default 0)
    with no bearing contact: ``-(F_g + A^T F_hyb(0, d(q)))`` (8); the coils' share beyond the
    permanent magnets, in the units of the controller output and the allocator input."""
    q = np.zeros(5) if q is None else np.asarray(q, dtype=float).reshape(5)
    d = model.actuator_gap(q)
    magnets = model.A_actuators.T @ fl.hybrid_force(0.0, d, model.a, model.h0, model.k1, model.k2)
    return -(np.asarray(model.gravity_q, dtype=float) + magnets)


def holding_currents(model: TableModel) -> np.ndarray:
    """Coil currents (10,) (A) that hold the rotor at rest at the operating point: the holding
    force allocated by J_BAF (3) and the force law (8) inverted at the operating gaps, within
    the current limits; what a table started levitating carries before its first reference."""
    current, _ = fl.current_for_force_increment(model.J_BAF @ holding_force_q(model),
                                                model.d_op_m, model.a, model.h0, model.k1,
                                                model.k2)
    return np.clip(current, -model.current_limit_a, model.current_limit_a)
