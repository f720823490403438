"""The coil force that holds the rotor at rest without bearing contact (no rclpy)."""

from __future__ import annotations

import numpy as np

from . import force_law as fl
from .model import TableModel

__all__ = ["holding_force_q"]


def holding_force_q(model: TableModel, q=None) -> np.ndarray:
    """Generalised coil force (5,) (N, N m) that holds the rotor at rest at pose q (default 0)
    with no bearing contact: ``-(F_g + A^T F_hyb(0, d(q)))`` (8); the coils' share beyond the
    permanent magnets, in the units of the controller output and the allocator input."""
    q = np.zeros(5) if q is None else np.asarray(q, dtype=float).reshape(5)
    d = model.actuator_gap(q)
    magnets = model.A_actuators.T @ fl.hybrid_force(0.0, d, model.a, model.h0, model.k1, model.k2)
    return -(np.asarray(model.gravity_q, dtype=float) + magnets)
