"""`amb sim`: scenarios of the one closed loop (`amb_loop.closed_loop.ClosedLoop`), no ROS.

The table starts in equilibrium, levitating at the operating point: the controller's integrators
and observer are preloaded with the static force the coils must supply (gravity of the plant's
mass, including an added workpiece, against the permanent-magnet force at the operating point),
then the loop settles for `settle_s` before the measured part begins at t = 0. References act
as given (no reference shaping: a step is a step) and the supervisor's trips are off, so that a
tuning's own stability is what the run shows.

`run_signals` runs the loop with per-sample signals (reference, disturbance, injection at the
controller's input and output); `simulate(scenario)` builds the signals of a scenario and returns
its time series (`SimResult`), `run_scenario(**options)` the summary dict that `amb sim` prints as
JSON. Time series follow the loop's one time convention: row k is sample k at t_k = k T_S.

Outcomes (`summary["outcome"]`, and the exit code of `amb sim`): "stable"; "contact" (the
inputs pushed the rotor onto a safety bearing, while the same loop without them is stable);
"unstable" (the motion diverged: not finite, a growing oscillation, not settling within a
quarter of the clearance, or a bearing touched by the loop without any input).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from amb_controller.harmonic import HarmonicSettings
from amb_controller.parameters import ControllerSettings
from amb_model import holding_force_q, load_table
from amb_model.configs import DEFAULT_CONFIG, config_path
from amb_plant_sim.plant import (
    COIL_FAULT_KINDS,
    SENSOR_FAULT_KINDS,
    CoilFault,
    PlantOptions,
    SensorFault,
)

from .closed_loop import PLANTS, ClosedLoop, LoopRecord
from .parallel import default_jobs, parallel_map

__all__ = ["AXES", "DEFAULT_CONFIG", "EXIT_CODES", "OUTCOMES", "PLANTS", "Scenario", "SimResult",
           "is_stable", "load_model", "parse_coil_fault", "parse_sensor_fault", "run_scenario", "run_scenarios", "run_signals", "signal_array", "simulate",
           "stable_t_sigma_range", "step_metrics", "summarise"]

AXES = ("dx", "dy", "dz", "phi_x", "phi_y")
OUTCOMES = ("stable", "contact", "unstable")
#: exit codes of `amb sim` per outcome (1: an error, 2: bad arguments)
EXIT_CODES = {"stable": 0, "contact": 3, "unstable": 4}


@dataclass(frozen=True)
class Scenario:
    """One offline experiment (all times in s, steps in the axis' units).

    plant: "full" (nonlinear force law, current loop (9), sensor filter, sampling, one-sample
    delay, noise), "ideal" (the same Plant with linear force law and no small time constants, no
    delay, no noise: (16)) or "linear" (`LinearPlant` (16)/(17) in q coordinates, no sensor or
    actuator transforms; allows `sample_time_s` other than the model's).
    estimator: None picks "observer" for the full plant, "direct" otherwise; the stiffness
    compensation follows the plant's force law (nonlinear for "full", linear otherwise).
    """

    config: str | Path = DEFAULT_CONFIG
    mode: str = "cascade"
    t_sigma_s: float | tuple = 5e-3
    axis: str = "dz"
    ref_step: float = 0.0
    ref_step_at_s: float = 0.02
    force_step: float = 0.0
    force_step_at_s: float | None = None
    added_mass_kg: float = 0.0
    duration_s: float = 0.3
    plant: str = "full"
    estimator: str | None = None
    reference_prefilter: bool = True
    sliding_law: str = "boundary_layer"
    sliding_u_max_fraction: float | None = None  # None: the settings' default
    stiffness_compensation: str | None = None  # None: predicted for "full", linear otherwise
    switch_mode: str | None = None
    switch_at_s: float | None = None
    t_sigma_change: float | None = None
    seed: int = 0
    settle_s: float | None = None  # default 0.05 s + 25 T_sigma (the slowest DOF)
    sample_time_s: float | None = None
    settings: ControllerSettings | None = None  # overrides mode/t_sigma/estimator/... if given
    noise: bool = True  # False: no sensor noise and no quantisation
    reference_signal: np.ndarray | None = None  # (n, 5) added to q_ref per measured sample
    disturbance_signal: np.ndarray | None = None  # (n, 5) added to the disturbance force
    # sensor faults of the plant (`SensorFault`), start_s counted from t = 0 of the measured part
    sensor_faults: tuple = ()
    # the added mass's centre of gravity relative to B (m); the controller's workpiece (None:
    # none, the nominal model) and its estimation from the holding force (README "A workpiece
    # nobody announced")
    added_mass_cog_m: tuple = (0.0, 0.0, 0.0)
    announced_mass_kg: float | None = None
    workpiece_estimation: bool = False
    # coil faults of the plant (`CoilFault`), start_s counted from t = 0 of the measured part
    coil_faults: tuple = ()

    def controller_settings(self) -> ControllerSettings:
        if self.settings is not None:
            return self.settings
        full = self.plant == "full"
        extra = {}
        if self.sliding_u_max_fraction is not None:
            extra["sliding_u_max_fraction"] = self.sliding_u_max_fraction
        return ControllerSettings(mode=self.mode, t_sigma_s=self.t_sigma_s,
                                  estimator=self.estimator or ("observer" if full else "direct"),
                                  reference_prefilter=self.reference_prefilter,
                                  sliding_law=self.sliding_law,
                                  stiffness_compensation=self.stiffness_compensation or (
                                      "predicted" if full else "linear"), **extra)

    def switched_settings(self, base: ControllerSettings) -> ControllerSettings | None:
        if self.switch_at_s is None or (self.switch_mode is None and self.t_sigma_change is None):
            return None
        changes = {}
        if self.switch_mode is not None:
            changes["mode"] = self.switch_mode
        if self.t_sigma_change is not None:
            changes["t_sigma_s"] = self.t_sigma_change
        return base.replace(**changes)


@dataclass
class SimResult:
    """Time series of a run (measured part, t >= 0), arrays with one row per sample.

    t (n,) t_k = k T_S, q (n, 5) true position at t_k, q_meas (n, 5), q_ref (n, 5), f_q (n, 5)
    command, f_dist (n, 5), i_ref (n, 10), coil_current (n, 10), saturated (n,) any actuator at
    its current limit, contact (n,) safety bearing touched; summary: see `summarise`.
    """

    scenario: Scenario
    t: np.ndarray
    q: np.ndarray
    q_meas: np.ndarray
    q_ref: np.ndarray
    f_q: np.ndarray
    f_dist: np.ndarray
    i_ref: np.ndarray
    coil_current: np.ndarray
    saturated: np.ndarray
    contact: np.ndarray
    clearance_q_m: np.ndarray
    wall_s: float
    summary: dict = dataclasses.field(default_factory=dict)

    def to_csv(self, path) -> None:
        """Write the time series: t, q_*, q_meas_*, q_ref_*, f_q_*, f_dist_*, i_ref_M*, i_M*."""
        head = ["t"]
        for name in ("q", "q_meas", "q_ref", "f_q", "f_dist"):
            head += [f"{name}_{a}" for a in AXES]
        n_act = self.i_ref.shape[1]
        head += [f"i_ref_M{j + 1}" for j in range(n_act)] + [f"i_M{j + 1}" for j in range(n_act)]
        data = np.column_stack([self.t, self.q, self.q_meas, self.q_ref, self.f_q, self.f_dist,
                                self.i_ref, self.coil_current])
        with open(path, "w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(head)
            writer.writerows(data.tolist())


# -- the loop -------------------------------------------------------------------------------------
def load_model(config):
    """The TableModel of a config path or shipped config name (or a TableModel as it is)."""
    from amb_model import TableModel
    return config if isinstance(config, TableModel) else load_table(config_path(config))


def signal_array(values, n: int, name: str):
    if values is None:
        return None
    values = np.asarray(values, dtype=float)
    if values.shape != (n, 5):
        raise ValueError(f"{name}: expected shape ({n}, 5) for {n} samples, got {values.shape}")
    return values


def run_signals(model, *, n_samples: int, settings: ControllerSettings, plant: str = "full",
                plant_model=None, seed: int = 0, noise: bool = True, settle_s: float = 0.1,
                sample_time_s: float | None = None, q_ref=None, f_dist=None, q_inject=None,
                f_inject=None, switch: tuple[int, ControllerSettings] | None = None,
                sensor_faults: tuple = (), events: list | None = None, spindle=None,
                harmonic_settings: HarmonicSettings | None = None,
                workpiece_estimation: bool = False, estimates: list | None = None,
                coil_faults: tuple = ()) -> tuple[LoopRecord, float]:
    """Settle `settle_s` levitating at the operating point, then run `n_samples` samples with
    per-sample signals (arrays (n, 5) or None): the reference q_ref (m, rad, as given), the
    disturbance f_dist (N, N m), q_inject / f_inject added at the controller's input / output;
    `switch` = (sample, settings) changes the controller settings in the measured part;
    `sensor_faults` (`SensorFault`, start_s from the measured part's t = 0) are the plant's;
    the loop's events (t in the measured part's time) are appended to `events` if given;
    `spindle` (n, 2): the CNC's spindle speed (rpm) and teeth per sample, NaN where it is
    silent, given to the controller side as the CNC publishes it (`spindle_messages`), with
    `harmonic_settings` for its feed-forward.
    `workpiece_estimation` switches the controller side's on from the start, and the estimates it
    took as its model are appended to `estimates` as (t, PayloadEstimate), t as the events'.
    `coil_faults` (`CoilFault`, start_s from the measured part's t = 0) are the plant's too.

    `model` is what the controller and the actuators assume, `plant_model` what the plant
    carries (default: the same). Returns the record of the measured part (k from 0) and its
    wall time (s).
    """
    signals = {name: signal_array(v, n_samples, name) for name, v in
               (("q_ref", q_ref), ("f_dist", f_dist), ("q_inject", q_inject),
                ("f_inject", f_inject))}
    plant_model = plant_model or model
    options = None
    t_settle = round(settle_s / (sample_time_s or model.sample_time_s)) * model.sample_time_s
    faults = tuple(dataclasses.replace(f, start_s=f.start_s + t_settle) for f in sensor_faults)
    coils = tuple(dataclasses.replace(f, start_s=f.start_s + t_settle) for f in coil_faults)
    if faults and plant == "linear":
        raise ValueError("sensor_faults: the linear plant has no sensors (use full or ideal)")
    if coils and plant == "linear":
        raise ValueError("coil_faults: the linear plant has no coils (use full or ideal)")
    if plant == "full":
        options = PlantOptions(seed=seed, sensor_faults=faults, coil_faults=coils)
        if not noise:
            options = dataclasses.replace(options, noise_std_m=0.0, quantisation_m=0.0)
    elif plant == "ideal":
        options = PlantOptions(seed=seed, sensor_faults=faults, coil_faults=coils)
    loop = ClosedLoop(model, plant=plant, plant_model=plant_model, plant_options=options,
                      controller_settings=settings, initial_state="levitating",
                      reference_shaping=False, trips=False,
                      sample_time_s=sample_time_s if plant == "linear" else None,
                      f_hold_q=np.zeros(5) if plant == "linear" else holding_force_q(plant_model),
                      harmonic_settings=harmonic_settings,
                      workpiece_estimation=workpiece_estimation)
    for _ in range(round(settle_s / loop.sample_time_s)):
        loop.step()
    k0 = loop.k
    for k, speed_rpm, teeth in spindle_messages(spindle, n_samples, loop.sample_time_s):
        loop.schedule(k0 + k, "spindle", (speed_rpm, teeth))
    if switch is not None:
        loop.schedule(k0 + switch[0], "settings", switch[1])
    zeros = np.zeros(5)
    q_ref, f_dist, q_inject, f_inject = signals.values()
    side = loop.side
    t0 = time.perf_counter()
    # the target as a CNC sends it, when it changes (set_target ignores an unchanged one)
    changes = np.zeros(n_samples, dtype=bool)
    changes[:1] = True
    if q_ref is not None:
        changes[1:] = np.any(q_ref[1:] != q_ref[:-1], axis=1)
    for k in range(n_samples):
        if changes[k]:
            side.set_target(zeros if q_ref is None else q_ref[k])
        loop.step(None if f_dist is None else f_dist[k],
                  q_inject=None if q_inject is None else q_inject[k],
                  f_inject=None if f_inject is None else f_inject[k])
    wall = time.perf_counter() - t0
    t_0 = k0 * loop.sample_time_s
    if events is not None:
        events.extend((t - t_0, text) for t, text in loop.events if t >= t_0)
    if estimates is not None:
        estimates.extend((seq * loop.sample_time_s - t_0, estimate)
                         for seq, estimate in side.workpiece_updates)
    record = loop.record().since(k0)
    record.k = record.k - k0
    record.t = record.t - k0 * loop.sample_time_s
    return record, wall


#: the CNC publishes its spindle speed at this period (s) and on every change
SPINDLE_PERIOD_S = 0.05


def spindle_messages(spindle, n_samples: int, sample_time_s: float):
    """(k, speed_rpm, teeth) of the messages a CNC publishes for a per-sample spindle signal
    (n, 2) (rpm, teeth; NaN: silent): every `SPINDLE_PERIOD_S` and whenever it changes."""
    if spindle is None:
        return []
    spindle = np.asarray(spindle, dtype=float)
    if spindle.shape != (n_samples, 2):
        raise ValueError(f"spindle: expected shape ({n_samples}, 2) (rpm, teeth), "
                         f"got {spindle.shape}")
    period = max(1, round(SPINDLE_PERIOD_S / sample_time_s))
    messages, last, due = [], None, 0
    for k, (speed, teeth) in enumerate(spindle.tolist()):
        if math.isnan(speed):
            last = None
            continue
        if (speed, teeth) != last or k >= due:
            messages.append((k, speed, int(teeth)))
            last, due = (speed, teeth), k + period
    return messages


def simulate(scenario: Scenario | None = None, *, model=None, **options) -> SimResult:
    """Run one scenario and return its time series with the summary.

    Parameters
    ----------
    scenario : Scenario, optional
        Or keyword options of `Scenario`.
    model : TableModel, optional
        Nominal model (default: loaded from `scenario.config`).
    """
    scenario = dataclasses.replace(scenario or Scenario(), **options)
    if scenario.plant not in PLANTS:
        raise ValueError(f"plant: expected one of {', '.join(PLANTS)}, got {scenario.plant!r}")
    if scenario.axis not in AXES:
        raise ValueError(f"axis: expected one of {', '.join(AXES)}, got {scenario.axis!r}")
    model = model if model is not None else load_model(scenario.config)
    plant_model = (model.with_payload(scenario.added_mass_kg, scenario.added_mass_cog_m)
                   if scenario.added_mass_kg else model)
    known = model
    if scenario.announced_mass_kg:     # the workpiece the controller is told about (centred)
        known = model.with_payload(scenario.announced_mass_kg,
                                   (0.0, 0.0, float(scenario.added_mass_cog_m[2])))
    settings = scenario.controller_settings()
    switched = scenario.switched_settings(settings)
    if switched is not None:
        switched.validated(model)
    t_s = float(scenario.sample_time_s if scenario.plant == "linear" and scenario.sample_time_s
                else model.sample_time_s)
    settle_s = scenario.settle_s
    if settle_s is None:
        settle_s = 0.05 + 25.0 * float(np.max(settings.t_sigma))
    n = round(scenario.duration_s / t_s)
    axis = AXES.index(scenario.axis)
    k_ref = round(scenario.ref_step_at_s / t_s) if scenario.ref_step else n + 1
    force_at = scenario.force_step_at_s
    if force_at is None:
        force_at = scenario.ref_step_at_s if not scenario.ref_step else scenario.duration_s / 2
    k_force = round(force_at / t_s) if scenario.force_step else n + 1
    k_switch = round(scenario.switch_at_s / t_s) if switched is not None else n + 1
    q_ref = np.zeros((n, 5))
    q_ref[k_ref:, axis] = scenario.ref_step
    f_dist = np.zeros((n, 5))
    f_dist[k_force:, axis] = scenario.force_step
    ref_signal = signal_array(scenario.reference_signal, n, "reference_signal")
    dist_signal = signal_array(scenario.disturbance_signal, n, "disturbance_signal")
    if ref_signal is not None:
        q_ref = q_ref + ref_signal
    if dist_signal is not None:
        f_dist = f_dist + dist_signal
    events: list = []
    estimates: list = []
    record, wall = run_signals(
        known, n_samples=n, settings=settings, plant=scenario.plant, plant_model=plant_model,
        seed=scenario.seed, noise=scenario.noise, settle_s=settle_s,
        sample_time_s=scenario.sample_time_s, q_ref=q_ref, f_dist=f_dist,
        switch=(k_switch, switched) if switched is not None else None,
        sensor_faults=tuple(scenario.sensor_faults), events=events,
        workpiece_estimation=scenario.workpiece_estimation, estimates=estimates,
        coil_faults=tuple(scenario.coil_faults))
    result = SimResult(scenario, record.t, q=record.q, q_meas=record.q_meas, q_ref=record.q_ref,
                       f_q=record.f_q, f_dist=record.f_dist, i_ref=record.i_ref,
                       coil_current=record.coil_current, saturated=record.saturated,
                       contact=record.contact,
                       clearance_q_m=np.asarray(model.clearance_q_m, dtype=float), wall_s=wall)
    result.summary = summarise(result, k_ref=k_ref, k_force=k_force, k_switch=k_switch,
                               simulated_s=(n + round(settle_s / t_s)) * t_s)
    if scenario.sensor_faults:
        result.summary.update(zip(("sensor_faults", "sensor_events", "detection_delay_s"),
                                  _fault_summary(scenario.sensor_faults, events, "sensors: ")))
    if scenario.workpiece_estimation or scenario.announced_mass_kg:
        result.summary["announced_mass_kg"] = scenario.announced_mass_kg or 0.0
        result.summary["added_mass_cog_m"] = list(scenario.added_mass_cog_m)
        result.summary["workpiece_estimates"] = [dict(t_s=t, **e.to_dict()) for t, e in estimates]
    if scenario.coil_faults:
        result.summary.update(zip(("coil_faults", "coil_events", "coil_detection_delay_s"),
                                  _fault_summary(scenario.coil_faults, events, "actuators: ",
                                                 "actuators: M")))
    if (scenario.sensor_faults or scenario.coil_faults or scenario.workpiece_estimation
            or scenario.announced_mass_kg):
        result.summary["final_state"] = record.states_named()[-1] if n else None
    if result.summary["outcome"] == "contact":
        # pushed onto a bearing by the inputs, or diverging on its own? The same loop without
        # any input tells: if it is not stable either, the loop is unstable.
        quiet = dataclasses.replace(scenario, ref_step=0.0, force_step=0.0, switch_at_s=None,
                                    reference_signal=None, disturbance_signal=None)
        excited = quiet != scenario
        if not excited or simulate(quiet, model=model).summary["outcome"] != "stable":
            result.summary["outcome"] = "unstable"
    return result


def _fault_summary(faults, events, prefix: str, starts: str | None = None) -> tuple:
    """The faults as dicts, the events that report them (those starting with `starts`,
    default `prefix`; the text after `prefix`) and the delay from the first fault to the first
    of them (None if none came)."""
    first = min(f.start_s for f in faults)
    found = [(t, text[len(prefix):]) for t, text in events if text.startswith(starts or prefix)]
    return ([dataclasses.asdict(f) for f in faults],
            [{"t_s": t, "health": text} for t, text in found],
            (found[0][0] - first) if found else None)


def _parse_fault(text: str, what: str, kinds, prefix: str, count: int):
    """``KIND:<prefix>N:AT[:MAGNITUDE[:DURATION]]`` -> (kind, 0-based index, [AT, ...])."""
    parts = text.split(":")
    where = "SENSOR" if prefix == "S" else "PAIR"
    if not 3 <= len(parts) <= 5 or parts[0] not in kinds:
        raise ValueError(f"{what}: expected KIND:{where}:AT[:MAGNITUDE[:DURATION]] with "
                         f"KIND one of {', '.join(kinds)}, got {text!r}")
    name = parts[1].upper()
    if name not in tuple(f"{prefix}{k}" for k in range(1, count + 1)):
        raise ValueError(f"{what}: expected {'a sensor' if prefix == 'S' else 'a pair'} "
                         f"{prefix}1..{prefix}{count}, got {parts[1]!r}")
    return parts[0], int(name[1:]) - 1, [float(v) for v in parts[2:]]


def parse_sensor_fault(text: str) -> SensorFault:
    """``KIND:SENSOR:AT[:MAGNITUDE[:DURATION]]`` -> `SensorFault`, e.g. ``stuck:S1:0.1``,
    ``dropout:S2:0.1:-5e-4`` (reads -0.5 mm), ``burst:S3:0.1:5e-6`` (5 um noise),
    ``drift:S4:0.1:1e-3`` (1 mm/s); AT and DURATION in s from the measured part's t = 0."""
    kind, sensor, values = _parse_fault(text, "sensor fault", SENSOR_FAULT_KINDS, "S", 6)
    return SensorFault(sensor=sensor, kind=kind, start_s=values[0],
                       magnitude=values[1] if len(values) > 1 else 0.0,
                       duration_s=values[2] if len(values) > 2 else math.inf)


def parse_coil_fault(text: str) -> CoilFault:
    """``KIND:PAIR:AT[:MAGNITUDE[:DURATION]]`` -> `CoilFault`, e.g. ``open:M3:0.1``,
    ``stuck:M5:0.1`` (holds its current), ``stuck:M5:0.1:70`` (stuck at 70 A); AT and
    DURATION in s from the measured part's t = 0."""
    kind, pair, values = _parse_fault(text, "coil fault", COIL_FAULT_KINDS, "M", 10)
    return CoilFault(pair=pair, kind=kind, start_s=values[0],
                     magnitude=values[1] if len(values) > 1 else math.nan,
                     duration_s=values[2] if len(values) > 2 else math.inf)


# -- metrics --------------------------------------------------------------------------------------
def step_metrics(t, y, t_step, amplitude, t_end=None) -> dict:
    """Metrics of a step response y (one axis) to a step of `amplitude` at t_step.

    Returns overshoot (fraction of the step), rise_time_s (10-90 %), settling_time_s (2 %,
    after t_step), steady_state_error (in y's unit: mean over the last 20 % of the window minus
    the step); values are None where the response never reaches the level.
    """
    t_end = t[-1] if t_end is None else t_end
    sel = (t >= t_step) & (t <= t_end)
    tt, yy = t[sel] - t_step, y[sel]
    pre = (t < t_step) & (t >= t_step - 0.05)
    base = float(np.mean(y[pre])) if np.any(pre) else 0.0
    r = (yy - base) / amplitude

    def first(level):
        idx = np.flatnonzero(r >= level)
        return float(tt[idx[0]]) if idx.size else None

    t10, t90 = first(0.1), first(0.9)
    outside = np.flatnonzero(np.abs(r - 1.0) > 0.02)
    settling = None
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] < r.size - 1:
        settling = float(tt[outside[-1] + 1])
    tail = yy[int(0.8 * yy.size):]
    return {
        "overshoot": float(np.max(r) - 1.0),
        "rise_time_s": (t90 - t10) if (t10 is not None and t90 is not None) else None,
        "settling_time_s": settling,
        "steady_state_error": float(np.mean(tail) - base - amplitude),
    }


def _config_file(config) -> str:
    try:
        return str(config_path(config))
    except (FileNotFoundError, TypeError):
        return str(config)


def _growing(q) -> bool:
    """A growing oscillation: the peak-to-peak motion of the last fifth more than twice that of
    the fifth before (plus 5 um / 5 urad, so that noise-driven wander of soft settings passes)."""
    n = len(q)
    last, before = q[int(0.8 * n):], q[int(0.6 * n):int(0.8 * n)]
    if len(last) < 2 or len(before) < 2:
        return False
    return bool(np.any(np.ptp(last, axis=0) > 2.0 * np.ptp(before, axis=0) + 5e-6))


def classify(q, deviation, contact, clearance_q_m) -> str:
    """"stable", "contact" or "unstable" of a run's q (n, 5), |q - q_ref| (n, 5) and contact
    flags (n,), on this run alone: "contact" here means only that a bearing was touched;
    `simulate` decides whether the loop itself is unstable (module docstring)."""
    if not np.all(np.isfinite(q)):
        return "unstable"
    if np.any(contact):
        return "contact"
    tail = deviation[int(0.75 * len(q)):]
    if _growing(q) or not bool(np.all(tail < 0.25 * np.asarray(clearance_q_m))):
        return "unstable"
    return "stable"


def summarise(result: SimResult, *, k_ref: int, k_force: int, k_switch: int,
              simulated_s: float) -> dict:
    """The JSON summary of a run (SI units: m, rad, N, N m, s)."""
    sc = result.scenario
    axis = AXES.index(sc.axis)
    t, q = result.t, result.q
    n = t.size
    dev = np.abs(q - result.q_ref)
    outcome = classify(q, dev, result.contact, result.clearance_q_m)
    summary = {
        "table": _config_file(sc.config), "mode": sc.mode, "t_sigma_s": sc.t_sigma_s, "axis": sc.axis,
        "plant": sc.plant, "added_mass_kg": sc.added_mass_kg, "duration_s": sc.duration_s,
        "outcome": outcome, "stable": outcome == "stable",
        "contact": bool(np.any(result.contact)),
        "actuator_saturated": bool(np.any(result.saturated)),
    }
    t_s = t[1] - t[0] if n > 1 else 0.0
    if sc.ref_step and k_ref < n:
        t_end = t[k_force - 1] if k_force < n and k_force > k_ref else t[-1]
        summary.update(step_metrics(t, q[:, axis], t[k_ref], sc.ref_step, t_end))
    if sc.force_step and k_force < n:
        sel = slice(k_force, n)
        pre = slice(max(k_force - int(0.01 / t_s), 0), k_force) if t_s else slice(0, k_force)
        base = np.mean(q[pre, axis]) if k_force > 0 else 0.0
        disp = q[sel, axis] - base
        peak = float(np.max(np.abs(disp)))
        summary["peak_displacement"] = peak
        summary["dynamic_stiffness"] = abs(sc.force_step) / peak if peak > 0 else None
        summary["residual_displacement"] = float(np.mean(disp[int(0.9 * disp.size):]))
    if k_switch < n:
        summary["switch_at_s"] = sc.switch_at_s
        summary["switch_to"] = {"mode": sc.switch_mode, "t_sigma_s": sc.t_sigma_change}
    summary["wall_s"] = result.wall_s
    summary["simulated_s"] = simulated_s   # the settling start included
    summary["sim_s_per_wall_s"] = simulated_s / result.wall_s if result.wall_s > 0 else math.inf
    return summary


def run_scenario(scenario: Scenario | None = None, *, model=None, csv_path=None,
                 **options) -> dict:
    """Run a scenario and return its summary; with a switch, also the worst switch excursion.

    With workpiece estimation, `workpiece_estimation_excursion` is the largest translation
    difference (m; `..._q` per DOF) between the run and the same run without it.

    With sensor faults, `sensor_fault_excursion` is the largest translation difference (m;
    `sensor_fault_excursion_q` per DOF) between the run and the same run without the faults;
    with coil faults the same as `coil_fault_excursion(_q)`.

    The excursion is the largest |q| difference (any DOF, m or rad; `switch_excursion_q` per
    DOF) between the run and the same run (same seed, same noise) without the switch. It
    includes the new settings' different answer to the same sensor noise; for comparison,
    `switch_noise_floor_q` is the largest difference after the switch instant between the runs
    with the old and with the new settings throughout.
    """
    scenario = dataclasses.replace(scenario or Scenario(), **options)
    model = model if model is not None else load_model(scenario.config)
    result = simulate(scenario, model=model)
    summary = dict(result.summary)
    switched = scenario.switched_settings(scenario.controller_settings())
    if switched is not None:
        reference = simulate(scenario, model=model, switch_at_s=None)
        diff = np.max(np.abs(result.q - reference.q), axis=0)
        summary["switch_excursion"] = float(np.max(diff))
        summary["switch_excursion_q"] = diff.tolist()
        # noise floor: the same noise answered by the new settings from the start
        other = simulate(scenario, model=model, switch_at_s=None, settings=switched)
        after = result.t >= scenario.switch_at_s
        floor = np.max(np.abs(other.q[after] - reference.q[after]), axis=0)
        summary["switch_noise_floor_q"] = floor.tolist()
        summary["wall_s"] += reference.wall_s + other.wall_s
    if scenario.sensor_faults:
        # the excursion the faults cause: the same run (same seed, same noise) without them
        reference = simulate(scenario, model=model, sensor_faults=())
        diff = np.max(np.abs(result.q - reference.q), axis=0)
        summary["sensor_fault_excursion"] = float(np.max(diff[:3]))
        summary["sensor_fault_excursion_q"] = diff.tolist()
        summary["wall_s"] += reference.wall_s
    if scenario.workpiece_estimation:
        # the excursion the model update causes: the same run (same noise) without estimation
        reference = simulate(scenario, model=model, workpiece_estimation=False)
        diff = np.max(np.abs(result.q - reference.q), axis=0)
        summary["workpiece_estimation_excursion"] = float(np.max(diff[:3]))
        summary["workpiece_estimation_excursion_q"] = diff.tolist()
    if scenario.coil_faults:
        # the excursion at the switch-over: the same run (same seed, same noise) without them
        reference = simulate(scenario, model=model, coil_faults=())
        diff = np.max(np.abs(result.q - reference.q), axis=0)
        summary["coil_fault_excursion"] = float(np.max(diff[:3]))
        summary["coil_fault_excursion_q"] = diff.tolist()
        summary["wall_s"] += reference.wall_s
    if csv_path is not None:
        result.to_csv(csv_path)
        summary["csv"] = str(csv_path)
    return summary


_MODELS: dict = {}   # a worker's models, by config: loaded once, not once per scenario


def _scenario_summary(scenario: Scenario) -> dict:   # a worker's task (module level: pickled)
    key = str(scenario.config)
    if key not in _MODELS:
        _MODELS[key] = load_model(scenario.config)
    return run_scenario(scenario, model=_MODELS[key])


def run_scenarios(scenarios, jobs: int | None = None) -> dict:
    """`run_scenario` of each scenario (seeds, T_sigma values, payloads, ...), on `jobs` worker
    processes (`parallel_map`; None: one per core). Returns ``summaries`` (in order), their
    simulated seconds (``simulated_s``: the settling starts included, the reference runs of a
    switch or fault scenario not) per second of this call's wall time (the workers' start
    included: what a Monte-Carlo or a scan gets) as ``sim_s_per_wall_s``, ``wall_s`` and
    ``jobs``."""
    scenarios = list(scenarios)
    jobs = default_jobs() if jobs is None else int(jobs)
    t0 = time.perf_counter()
    summaries = parallel_map(_scenario_summary, scenarios, jobs)
    wall = time.perf_counter() - t0
    simulated = sum(s["simulated_s"] for s in summaries)
    return {"summaries": summaries, "simulated_s": simulated,
            "sim_s_per_wall_s": simulated / wall if wall > 0 else math.inf, "wall_s": wall,
            "jobs": min(jobs, len(scenarios))}


def is_stable(t_sigma_s: float, *, model, mode: str = "cascade", duration_s: float | None = None,
              seed: int = 0, **options) -> bool:
    """One probe of the full plant: 10 um reference step and, at a third of the run, a 100 N
    force step in d_z (or `options`), sensor noise, 0.3 s + 50 T_sigma long (the soft settings
    settle slowly); the `stable` flag of the summary."""
    options.setdefault("ref_step", 10e-6)
    options.setdefault("force_step", 100.0)
    if duration_s is None:
        duration_s = 0.3 + 50.0 * t_sigma_s
    options.setdefault("force_step_at_s", duration_s / 3.0)
    return bool(simulate(model=model, mode=mode, t_sigma_s=t_sigma_s, duration_s=duration_s,
                         seed=seed, **options).summary["stable"])


def stable_t_sigma_range(model, mode: str = "cascade", *, low_s: float | None = None,
                         high_s: float | None = None, tolerance_s: float = 0.1e-3,
                         seeds=(0, 1), **options) -> tuple[float | None, float | None]:
    """Smallest and largest T_sigma (s) in [low_s, high_s] (default: the admissible range)
    for which every probe (`is_stable`, one per seed) is stable; bisection on each edge from
    the middle of the range, so a stable band is assumed. None where the middle is unstable."""
    from amb_controller.parameters import T_SIGMA_MAX_S, t_sigma_min_s
    low = t_sigma_min_s(model) if low_s is None else low_s
    high = T_SIGMA_MAX_S if high_s is None else high_s

    def ok(t):
        return all(is_stable(t, model=model, mode=mode, seed=s, **options) for s in seeds)

    middle = math.sqrt(low * high)
    if not ok(middle):
        return None, None
    edges = []
    for outer in (low, high):
        if ok(outer):
            edges.append(outer)
            continue
        good, bad = middle, outer
        while abs(bad - good) > tolerance_s:
            mid = 0.5 * (good + bad)
            good, bad = (mid, bad) if ok(mid) else (good, mid)
        edges.append(good)
    return edges[0], edges[1]
