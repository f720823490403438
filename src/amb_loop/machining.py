"""Periodic machining forces on the one closed loop, with and without the harmonic
feed-forward (`amb_controller.harmonic`), no ROS: `amb sim --machining`.

Two cases (`MACHINING_CASES`):

- "drilling": Fig. 14, RTP2 with the 900 kg workpiece known to the controller, T_sigma = 12 ms,
  the 30 mm drill of `amb_plant_sim.drilling` (480 rpm, 2 lips: 8 and 16 Hz);
- "milling": RTP1, T_sigma = 5 ms, the face mill of `amb_plant_sim.machining` (600 rpm,
  6 teeth: tooth passing at 60 Hz).

The CNC's spindle messages go to the controller side as `amb_loop.sim.run_signals` gives them
(every 50 ms and on a change). A speed change at `change_at_s` by `speed_factor` keeps the
spindle angle continuous (the force model's time runs faster from then on, its phase does not
jump); `silent_at_s` stops the messages while the cut goes on (the feed-forward fades out).

`harmonic_amplitudes` is the displacement at the spindle orders m (one DFT line each over whole
revolutions), `noise_floor` the noise-driven motion on the lines next to each harmonic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from amb_controller.harmonic import HarmonicSettings, harmonic_orders
from amb_controller.parameters import ControllerSettings
from amb_plant_sim.drilling import DrillingProcess
from amb_plant_sim.machining import Drilling, MachiningForce, MillingProcess

from . import sim
from .closed_loop import LoopRecord

__all__ = ["MACHINING_CASES", "MachiningCase", "MachiningRun", "attenuation_db",
           "harmonic_amplitudes", "machining_summary", "noise_floor", "run_machining"]

#: default run length and start of the measured window per case (s): the slowest harmonic
#: adapts in about 2 s on the drill, 0.9 s on the mill's tooth passing
DEFAULT_RUNS = {"drilling": (10.0, 7.0), "milling": (5.0, 3.0)}


@dataclass(frozen=True)
class MachiningCase:
    """A table (with the workpiece the controller knows), its T_sigma, a periodic cutting
    process (``force_q(t)`` (n, 5), N and N m at B) and what the CNC publishes of it."""

    config: str
    t_sigma_s: float
    workpiece_kg: float
    process: MachiningForce
    speed_rpm: float
    teeth: int

    def model(self):
        model = sim.load_model(self.config)
        return model.with_payload(self.workpiece_kg) if self.workpiece_kg else model


_DRILL = DrillingProcess(start_s=0.0, entry_s=0.2)       # Fig. 14 (figures.fig14: 0.2 s later)
_MILL = MillingProcess(start_s=0.0)
MACHINING_CASES = {
    "drilling": MachiningCase("rtp2", 12e-3, 900.0, Drilling(_DRILL), _DRILL.spindle_hz * 60.0,
                              _DRILL.lips),
    "milling": MachiningCase("rtp1", 5e-3, 0.0, _MILL, _MILL.spindle_rpm, _MILL.teeth),
}


@dataclass
class MachiningRun:
    """One run: the loop record (measured part, t from 0), the spindle frequency the CNC
    reported last (Hz) and the orders the feed-forward works on."""

    case: str
    record: LoopRecord
    spindle_hz: float
    orders: np.ndarray


def run_machining(case: str = "drilling", *, seed: int = 0, duration_s: float = 2.0,
                  feedforward: bool = True, harmonic: HarmonicSettings | None = None,
                  change_at_s: float | None = None, speed_factor: float = 1.0,
                  silent_at_s: float | None = None, noise: bool = True) -> MachiningRun:
    """Cut for `duration_s` from t = 0 (module docstring); `feedforward` False: the cascade
    alone (no spindle messages)."""
    if case not in MACHINING_CASES:
        raise ValueError(f"machining: expected one of {', '.join(MACHINING_CASES)}, got {case!r}")
    if not (math.isfinite(speed_factor) and speed_factor > 0.0):
        raise ValueError(f"speed_factor: expected a finite value > 0, got {speed_factor!r}")
    spec = MACHINING_CASES[case]
    model = spec.model()
    t_s = model.sample_time_s
    n = round(duration_s / t_s)
    t = np.arange(n) * t_s
    speed = np.full(n, spec.speed_rpm)
    warped = t.copy()
    if change_at_s is not None:
        after = t >= change_at_s
        warped[after] = change_at_s + (t[after] - change_at_s) * speed_factor
        speed[after] *= speed_factor
    spindle = np.column_stack([speed, np.full(n, float(spec.teeth))])
    if silent_at_s is not None:
        spindle[t >= silent_at_s] = np.nan
    settings = ControllerSettings(t_sigma_s=spec.t_sigma_s)
    record, _wall = sim.run_signals(model, n_samples=n, settings=settings, seed=seed,
                                    noise=noise, settle_s=0.05 + 25.0 * spec.t_sigma_s,
                                    f_dist=spec.process.force_q(warped),
                                    spindle=spindle if feedforward else None,
                                    harmonic_settings=harmonic)
    orders = harmonic_orders(spec.teeth, harmonic or HarmonicSettings())
    return MachiningRun(case, record, speed[-1] / 60.0, orders)


def _lines(record: LoopRecord, frequencies_hz, t0_s: float, t1_s: float | None) -> np.ndarray:
    sel = (record.t >= t0_s) & (record.t < (np.inf if t1_s is None else t1_s))
    t, q = record.t[sel], record.q[sel]
    return np.array([np.abs(2.0 * np.mean(q * np.exp(-2j * np.pi * f * t)[:, None], axis=0))
                     for f in np.atleast_1d(frequencies_hz)])


def harmonic_amplitudes(run: MachiningRun, t0_s: float, t1_s: float | None = None,
                        orders=None) -> np.ndarray:
    """Amplitude (len(orders), 5) (m, rad) of the true displacement at the spindle orders over
    [t0_s, t1_s) (choose whole revolutions)."""
    orders = run.orders if orders is None else np.asarray(orders)
    return _lines(run.record, run.spindle_hz * orders, t0_s, t1_s)


def noise_floor(run: MachiningRun, t0_s: float, t1_s: float | None = None,
                orders=None) -> np.ndarray:
    """Per order (len(orders), 5): the mean amplitude of the DFT lines 1..3 bins either side
    of the harmonic over the same window, the noise-driven motion around it, below which no
    attenuation can be seen (near the loop's resonance it is far above the broadband level)."""
    orders = run.orders if orders is None else np.asarray(orders)
    t1 = run.record.t[-1] + run.record.t[1] if t1_s is None else t1_s
    bin_hz = 1.0 / (t1 - t0_s)
    offsets = np.array([-3, -2, -1, 1, 2, 3]) * bin_hz
    return np.array([_lines(run.record, run.spindle_hz * m + offsets, t0_s, t1_s).mean(axis=0)
                     for m in orders])


def attenuation_db(cascade: MachiningRun, feedforward: MachiningRun, t0_s: float,
                   t1_s: float | None = None) -> dict:
    """Per order and DOF: the cascade's amplitude, the feed-forward's, 20 log10 of their ratio,
    and the cascade's line over its noise floor (dB, `noise_floor`)."""
    a = harmonic_amplitudes(cascade, t0_s, t1_s)
    b = harmonic_amplitudes(feedforward, t0_s, t1_s, orders=cascade.orders)
    floor = noise_floor(cascade, t0_s, t1_s)
    return {"orders": cascade.orders.tolist(), "cascade": a, "feedforward": b,
            "db": 20.0 * np.log10(b / a), "above_floor_db": 20.0 * np.log10(a / floor),
            "floor": floor}



def machining_summary(case: str = "drilling", *, seed: int = 0, duration_s: float | None = None,
                      feedforward: bool = True, change_at_s: float | None = None,
                      speed_factor: float = 1.0, silent_at_s: float | None = None) -> dict:
    """`amb sim --machining`: the run and the cascade alone with the same noise; per order and
    DOF the amplitudes (m, rad), the attenuation (dB) and the cascade's line above its noise
    floor (dB) over the last `DEFAULT_RUNS` window (the last 40 % of a run of another length);
    outcome as `amb_loop.sim.classify`."""
    default_duration, default_t0 = DEFAULT_RUNS[case]
    duration = default_duration if duration_s is None else float(duration_s)
    t0 = default_t0 if duration_s is None else 0.6 * duration
    options = {"seed": seed, "duration_s": duration, "change_at_s": change_at_s,
               "speed_factor": speed_factor, "silent_at_s": silent_at_s}
    run = run_machining(case, feedforward=feedforward, **options)
    cascade = run_machining(case, feedforward=False, **options)
    result = attenuation_db(cascade, run, t0, duration)
    model = MACHINING_CASES[case].model()
    record = run.record
    outcome = sim.classify(record.q, np.abs(record.q - record.q_ref), record.contact,
                           model.clearance_q_m)
    return {"machining": case, "seed": seed, "duration_s": duration, "window_s": [t0, duration],
            "harmonic_feedforward": feedforward, "spindle_hz": run.spindle_hz,
            "orders": result["orders"], "outcome": outcome, "contact": bool(record.contact.any()),
            "amplitude": result["feedforward"].tolist(),
            "amplitude_cascade": result["cascade"].tolist(),
            "attenuation_db": result["db"].tolist(),
            "above_floor_db": result["above_floor_db"].tolist(),
            "peak_displacement": np.abs(record.q).max(axis=0).tolist(),
            "peak_displacement_cascade": np.abs(cascade.record.q).max(axis=0).tolist()}
