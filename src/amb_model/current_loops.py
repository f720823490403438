"""The ten current loops of a table, discretised exactly over T_S with a held reference (no
rclpy): the parallel loop models of the actuators' coil monitor (`amb_actuators.coil_fault`) and
of the controller's workpiece estimate (`amb_controller.workpiece.CoilForceModel`)."""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm

__all__ = ["discrete_current_loops"]


def discrete_current_loops(model, kind: str = "second_order"):
    """(Phi, Gamma) of the ten current loops over T_S with a held reference (exact, expm):
    state [i (10), di/dt (10)] for (9), [i (10)] for (10), None for the ideal loop (i = u)."""
    tf = np.asarray(model.current_loop_tf_s, dtype=float)
    n = tf.size
    if kind == "ideal":
        return None
    if kind == "second_order":                                     # (9)
        a = np.block([[np.zeros((n, n)), np.eye(n)],
                      [np.diag(-1.0 / (2 * tf**2)), np.diag(-1.0 / tf)]])
        b = np.vstack([np.zeros((n, n)), np.diag(1.0 / (2 * tf**2))])
    else:                                                          # (10), T_i = 2 T_f
        a = np.diag(-1.0 / (2 * tf))
        b = np.diag(1.0 / (2 * tf))
    m = a.shape[0]
    block = np.zeros((m + n, m + n))
    block[:m, :m], block[:m, m:] = a, b
    e = expm(block * model.sample_time_s)
    return e[:m, :m], e[:m, m:]
