"""Workpiece estimation while levitating (no rclpy): the mass and centre of gravity of what the
table carries, from the holding force (`amb_model.identification.payload_from_holding_force`).

`WorkpieceEstimator.push(f_q, q)` takes the controller's command and pose of every sample that the
table is ready (at rest on its target); every `block_samples` it averages them into the holding
force and returns the workpiece that force carries beyond the empty table.  `differs` says
whether an estimate is far enough from the workpiece the controller assumes to replace it
(the mass by more than `mass_tolerance_kg`, the centre of gravity in x or y by more than
`cog_tolerance_m`); `model_for` builds that model (the height c_z and the inertia about the
workpiece's own cog stay as announced, `payload_cog_m`, `payload_inertia_kgm2`: a static force
gives neither).

A static process force (the thrust of a drill) reads as weight: the estimate follows it.
"""

from __future__ import annotations

import numpy as np

from amb_model import TableModel
from amb_model.config import ConfigError
from amb_model.identification import PayloadEstimate, payload_from_holding_force

__all__ = ["BLOCK_SAMPLES", "WorkpieceEstimator", "payload_cog_m", "payload_inertia_kgm2"]

#: samples averaged into one holding force (0.5 s at 2 kHz: the force noise of the loop averages
#: to a few kg; short against a workpiece change)
BLOCK_SAMPLES = 1000


class WorkpieceEstimator:
    """Block means of the command at rest -> payload estimate (module docstring).

    Parameters
    ----------
    base : TableModel
        The empty table (no workpiece).
    block_samples : int
        Samples per holding-force mean.
    mass_tolerance_kg, cog_tolerance_m : float
        An estimate closer than these to the assumed workpiece changes nothing.
    """

    def __init__(self, base: TableModel, block_samples: int = BLOCK_SAMPLES, *,
                 mass_tolerance_kg: float | None = None, cog_tolerance_m: float = 2e-3):
        if int(block_samples) < 1:
            raise ValueError(f"block_samples: expected >= 1, got {block_samples!r}")
        self.base = TableModel(base.config)
        self.block_samples = int(block_samples)
        # 1 % of the heaviest workpiece (10 kg on RTP1): well above the mean's noise
        self.mass_tolerance_kg = (0.01 * self.base.max_payload_kg if mass_tolerance_kg is None
                                  else float(mass_tolerance_kg))
        self.cog_tolerance_m = float(cog_tolerance_m)
        self.last: PayloadEstimate | None = None
        self.restart()

    def restart(self) -> None:
        """Forget the block in progress (the table moved, a workpiece was announced)."""
        self._f_sum = np.zeros(5)
        self._q_sum = np.zeros(5)
        self._n = 0

    def push(self, f_q, q, cog_z_m: float = 0.0) -> PayloadEstimate | None:
        """Command f_q (5,) (N, N m) at pose q (5,) of a sample at rest; the estimate when a block
        is complete, else None."""
        self._f_sum += f_q
        self._q_sum += q
        self._n += 1
        if self._n < self.block_samples:
            return None
        f_hold, q_mean = self._f_sum / self._n, self._q_sum / self._n
        self.restart()
        self.last = payload_from_holding_force(self.base, f_hold, q_mean, cog_z_m=cog_z_m)
        return self.last

    def differs(self, estimate: PayloadEstimate, model: TableModel) -> bool:
        """`estimate` is far enough from the workpiece `model` assumes to replace it."""
        known_mass = model.payload_mass_kg
        if abs(estimate.mass_kg - known_mass) > self.mass_tolerance_kg:
            return True
        if estimate.mass_kg < self.mass_tolerance_kg:
            return False                       # no workpiece either way: its cog is undefined
        known_cog = payload_cog_m(self.base, model)
        return bool(np.any(np.abs(estimate.cog_m[:2] - known_cog[:2]) > self.cog_tolerance_m))

    def model_for(self, estimate: PayloadEstimate, inertia_kgm2=(0.0, 0.0, 0.0)) -> TableModel:
        """The empty table with the estimated workpiece (raises ConfigError, a ValueError, for
        one the table cannot carry: heavier than rated, the cog off the table)."""
        if estimate.mass_kg < self.mass_tolerance_kg:
            return self.base
        if estimate.mass_kg > self.base.max_payload_kg:
            raise ConfigError("estimated workpiece mass",
                              f"<= table.payload.max_mass_kg = {self.base.max_payload_kg} kg",
                              round(estimate.mass_kg, 1))
        return self.base.with_payload(estimate.mass_kg, estimate.cog_m, inertia_kgm2)


def payload_cog_m(base: TableModel, model: TableModel) -> np.ndarray:
    """Centre of gravity (3,) of the workpiece `model` carries beyond `base` (m, from B)."""
    m_w = model.payload_mass_kg
    if m_w <= 0.0:
        return np.zeros(3)
    return (model.mass_kg * np.asarray(model.r_bc_m) - base.mass_kg * np.asarray(base.r_bc_m)) / m_w



def payload_inertia_kgm2(base: TableModel, model: TableModel) -> np.ndarray:
    """(J_x, J_y, J_xy) (3,) of the workpiece `model` carries beyond `base`, about its own centre
    of gravity: the parallel-axis theorem of `amb_model.mass.combine_bodies` undone."""
    m_w = model.payload_mass_kg
    if m_w <= 0.0:
        return np.zeros(3)
    rx, ry, rz = payload_cog_m(base, model)
    about_b = np.asarray(model.inertia_kgm2) - np.asarray(base.inertia_kgm2)
    own = about_b - m_w * np.array([ry**2 + rz**2, rx**2 + rz**2, -rx * ry])
    own[:2] = np.maximum(own[:2], 0.0)      # a point mass: 0, not the -1e-14 of the round-off
    return own
