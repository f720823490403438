"""Workpiece estimation while levitating (no rclpy): the mass and centre of gravity of what the
table carries, from the holding force (`amb_model.identification.payload_from_holding_force`).

`WorkpieceEstimator.push(f_q, q)` takes the controller's command and pose of every sample that the
table is ready (at rest on its target); every `block_samples` it averages the force the coils
deliver for those commands into the holding force and returns the workpiece that force carries
beyond the empty table.  `differs` says whether an estimate is far enough from the workpiece the
controller assumes to replace it (the mass by more than `mass_tolerance_kg`, the centre of
gravity in x or y by more than `cog_tolerance_m`); `model_for` builds that model (the height c_z
and the inertia about the workpiece's own cog stay as announced, `payload_cog_m`,
`payload_inertia_kgm2`: a static force gives neither).

The force the coils deliver, not the command: the command answers the sensor noise (kN in F_z
at the margin tuning), and the coils turn it into force through the quadratic force law (8)
behind the current loop (9), which passes only part of the command's noise.  The mean of
``alpha i^2 + beta i`` with the filtered current is then not the mean command: the command's
mean overstates the force by ``alpha (var i_ref - var i)`` per pair, a bias that grows with the
square of the command noise (RTP1 with 900 kg, 0.5 um sensor noise, seeds 0-5, none or 720 kg
announced: -0.1 .. +0.5 kg at T_sigma = 5 ms, +6.4 .. +11.2 kg and up to 1.7 mm in c_y at the
margin tuning (5, 5, 3, 2.7, 2.7) ms).  `CoilForceModel` therefore runs each command through
what the actuators and coils do with it: the allocation J_BAF (3), the current by the inverse
of (8) at the measured gap within the current limits, the model's command delay and current
loop (9) (exact for the held reference, per coil), and (8) at the measured gap; the block mean
of that force is the holding force (the same cases: -0.7 .. +1.0 kg, <= 0.28 mm at the margin
tuning; -0.2 .. +0.2 kg, <= 0.14 mm at 5 ms).  A block after a restart averages from its
`COIL_SETTLE_SAMPLES`-th sample on (before that the coils' current is not yet known: starting
the model settled on a noisy command and averaging from there put 1-3 kg into the mean).  The
window stays 0.5 s: the bias is not noise a longer mean would remove.  Cost: `push` 32 us per
sample (median, p99 47 us; numpy on `amb_model.force_law` and `amb_model.current_loops`, this
2-core machine, quiet) while the estimation is on and the table at rest, nothing while it is
off.

A static process force (the thrust of a drill) reads as weight: the estimate follows it.
"""

from __future__ import annotations

import collections

import numpy as np

from amb_model import TableModel, force_law
from amb_model.config import ConfigError
from amb_model.current_loops import discrete_current_loops
from amb_model.identification import PayloadEstimate, payload_from_holding_force

__all__ = ["BLOCK_SAMPLES", "COIL_SETTLE_SAMPLES", "CoilForceModel", "WorkpieceEstimator",
           "payload_cog_m", "payload_inertia_kgm2"]

#: samples averaged into one holding force (0.5 s at 2 kHz: the force noise of the loop averages
#: to a few kg; short against a workpiece change)
BLOCK_SAMPLES = 1000

#: samples at the start of a block after a restart that the coil model needs to know the coils'
#: current (10 ms, about 45 T_f of the current loop (9)): run through it, not averaged; the block
#: still ends after `block_samples` samples at rest (its mean over the others)
COIL_SETTLE_SAMPLES = 20


class CoilForceModel:
    """The generalised force (5,) the coils deliver for the commands F_q, sample by sample, as the
    model predicts it (module docstring): allocation J_BAF (3), the current of the inverse of (8)
    at the measured gap (clamped to the safety-bearing range, clipped to the current limits, as
    the actuators do), the command delay and the current loop (9) (2 T_f^2 i'' + 2 T_f i' + i =
    i_ref, exact for the held reference), and (8) at the measured gap.  For a constant command it
    is the command itself (A^T J_BAF = I); for a noisy one it is what the coils' force averages
    to.  Starts (and, after `restart`, starts again) with the coils settled on the first
    command.  The force law is `amb_model.force_law`'s; it runs only while the estimation
    collects a block."""

    def __init__(self, model: TableModel):
        self.model = model
        self._j_baf = np.array(model.J_BAF, dtype=float)
        self._a_t = np.array(model.A_actuators, dtype=float).T
        self._law = tuple(np.array(v, dtype=float) for v in (model.a, model.h0, model.k1,
                                                              model.k2))
        self._d_range = (np.array(model.d_lower_m, dtype=float),
                         np.array(model.d_upper_m, dtype=float))
        self._limit = np.array(model.current_limit_a, dtype=float)
        self.delay_samples = int(model.command_delay_samples)
        # (9) per coil: [i, i'] <- Phi [i, i'] + Gamma i_ref, the reference held over the sample
        self._phi, self._gamma = discrete_current_loops(model, "second_order")
        self.restart()

    def restart(self) -> None:
        """The next command finds the coils settled on it (the table was not at rest, or the
        model changed)."""
        self._state = None                   # (2 n,): i, i' of the coils
        self._queue: collections.deque = collections.deque()

    def push(self, f_q, q) -> np.ndarray:
        """The force (5,) (N, N m) the coils deliver at this sample, the command f_q (5,) of this
        sample at the measured pose q (5,) taking its place in the delay and the current loop."""
        d = np.minimum(np.maximum(self.model.actuator_gap(q), self._d_range[0]),
                       self._d_range[1])
        alpha, beta = force_law.force_increment_coefficients(d, *self._law)
        i_ref, _ = force_law.current_for_force_increment(
            self._j_baf @ np.asarray(f_q, float), d, *self._law, coefficients=(alpha, beta))
        np.minimum(np.maximum(i_ref, -self._limit, out=i_ref), self._limit, out=i_ref)
        if self._state is None:              # settled: i = i_ref of every sample before
            self._state = np.concatenate([i_ref, np.zeros_like(i_ref)])
            self._queue.extend([i_ref] * self.delay_samples)
        i = self._state[:i_ref.size]
        delivered = self._a_t @ ((alpha * i + beta) * i)          # F_hyb(i, d) - F_hyb(0, d)
        # the reference the coils follow over the coming sample: the command of D samples ago
        if self.delay_samples:
            self._queue.append(i_ref)
            i_ref = self._queue.popleft()
        self._state = self._phi @ self._state + self._gamma @ i_ref
        return delivered


class WorkpieceEstimator:
    """Block means of the coils' force at rest -> payload estimate (module docstring).

    Parameters
    ----------
    base : TableModel
        The empty table (no workpiece).
    block_samples : int
        Samples per holding-force mean.
    mass_tolerance_kg, cog_tolerance_m : float
        An estimate closer than these to the assumed workpiece changes nothing.
    coil_model : bool
        Average the force the coils deliver (`CoilForceModel`, default) rather than the
        command itself (False: the command's mean, biased by its noise; for comparisons).
    """

    def __init__(self, base: TableModel, block_samples: int = BLOCK_SAMPLES, *,
                 mass_tolerance_kg: float | None = None, cog_tolerance_m: float = 2e-3,
                 coil_model: bool = True):
        if int(block_samples) < 1:
            raise ValueError(f"block_samples: expected >= 1, got {block_samples!r}")
        self.base = TableModel(base.config)
        self.block_samples = int(block_samples)
        # 1 % of the heaviest workpiece (10 kg on RTP1): well above the mean's noise
        self.mass_tolerance_kg = (0.01 * self.base.max_payload_kg if mass_tolerance_kg is None
                                  else float(mass_tolerance_kg))
        self.cog_tolerance_m = float(cog_tolerance_m)
        self.coils = CoilForceModel(self.base) if coil_model else None
        # (a block of one sample, the unit tests': the coils settled on its command)
        self.settle_samples = (min(COIL_SETTLE_SAMPLES, self.block_samples - 1)
                               if coil_model else 0)
        self.last: PayloadEstimate | None = None
        self.restart()

    def restart(self) -> None:
        """Forget the block in progress (the table moved, a workpiece was announced)."""
        self._new_block()
        if self.coils is not None:
            self.coils.restart()
            self._skip = self.settle_samples

    def _new_block(self) -> None:
        self._f_sum = np.zeros(5)
        self._q_sum = np.zeros(5)
        self._n = 0                          # samples of the block
        self._m = 0                          # of them averaged
        self._skip = 0                       # the coil model's settling samples still to come

    def push(self, f_q, q, cog_z_m: float = 0.0) -> PayloadEstimate | None:
        """Command f_q (5,) (N, N m) at pose q (5,) of a sample at rest; the estimate when a block
        is complete, else None."""
        q = np.asarray(q, dtype=float)
        force = f_q if self.coils is None else self.coils.push(np.asarray(f_q, float), q)
        self._n += 1
        if self._skip:
            self._skip -= 1
        else:
            self._f_sum += force
            self._q_sum += q
            self._m += 1
        if self._n < self.block_samples:
            return None
        f_hold, q_mean = self._f_sum / self._m, self._q_sum / self._m
        self._new_block()                    # the coil model runs on into the next block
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
