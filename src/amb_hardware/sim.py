"""The plant simulator as one implementation of the hardware contract (no rclpy).

:class:`SimulatedBoard` is a :class:`amb_hardware.interface.Driver` over
:class:`amb_plant_sim.plant.Plant`, unchanged: a board whose gap channels read the plant's sensor
signals and whose current channels drive its coils, in the board units the configured calibration
describes (identity by default: raw values are SI, bit for bit).  Two clocks:

- ``lockstep``: the board steps when the references answering its newest sample are written
  (the plant holds the one sample of computation delay, as ``plant_sim`` does in lockstep);
- ``host``: the host drives the clock with ``tick`` at T_S; the newest references written before
  a tick are queued there to act over the period that starts there, and the sample of that tick
  shows the period that ended there, as in lockstep and on the UDP board emulator (the model's
  one sample of computation delay).

Disabled amplifiers drive no current.  The simulation's extras (ground truth, disturbance force,
workpiece) are attributes of this class only: a real board has none.
"""

from __future__ import annotations

import numpy as np

from amb_model import TableModel, holding_currents
from amb_plant_sim.plant import Plant, PlantOptions

from .interface import Driver, HardwareConfig, RawSample

CLOCKS = ("lockstep", "host")


class SimulatedBoard(Driver):
    """The plant simulator behind the driver contract (module docstring).

    Parameters
    ----------
    clock : {"lockstep", "host"}
    landed : bool
        Start resting on the lower safety bearings (else at the operating point, carrying the
        holding currents).
    seed : int
        Seed of the sensor noise.
    """

    def __init__(self, clock: str = "lockstep", landed: bool = False, seed: int = 0) -> None:
        if clock not in CLOCKS:
            raise ValueError(f"SimulatedBoard.clock: expected one of {CLOCKS}, got {clock!r}")
        self.clock = clock
        self.landed = bool(landed)
        self.seed = int(seed)
        self.plant: Plant | None = None
        #: generalised disturbance force (5,) (N, N m) held over every period (simulation only)
        self.disturbance_q = np.zeros(5)
        self._returned = -1

    def open(self, model: TableModel, config: HardwareConfig) -> None:
        self.plant = Plant(model, PlantOptions(seed=self.seed))
        self.plant.reset(landed=self.landed)
        self._calibration = config.calibration
        self._current = np.zeros(10) if self.landed else holding_currents(model)
        self._enabled = False
        self._returned = -1
        self._current_seq = -1        # the seq of `_current` (host clock)

    def read_raw(self, timeout_s: float = 0.0) -> RawSample | None:
        plant = self.plant
        if plant.k == self._returned:
            return None
        self._returned = plant.k
        cal = self._calibration
        return RawSample(plant.k, plant.t, cal.gaps_raw(plant.sample()),
                         cal.currents_raw(plant.coil_current), 1 if self._enabled else 0,
                         plant.applied_seq)

    def write_raw(self, seq: int, currents: np.ndarray) -> None:
        current = self._calibration.currents_a(np.asarray(currents, dtype=float))
        if self.clock == "lockstep":
            if seq == self.plant.k:
                self._step(current, seq)
        else:
            self._current, self._current_seq = current.copy(), int(seq)

    def set_enabled(self, enabled: bool) -> None:
        self._enabled = bool(enabled)

    @property
    def enabled(self) -> bool:
        """Amplifiers enabled (disabled: the next periods drive no current)."""
        return self._enabled

    def tick(self) -> bool:
        if self.clock != "host":
            return False
        self._step(self._current, self._current_seq)
        return True

    def _step(self, current: np.ndarray, seq: int) -> None:
        force = self.disturbance_q if np.count_nonzero(self.disturbance_q) else None
        if self._enabled:
            self.plant.step(current, force, seq)
        else:
            self.plant.step(np.zeros(10), force, -1)

    def set_model(self, model: TableModel) -> None:
        """A workpiece put on (or taken off) the simulated table."""
        self.plant.set_model(model)
