"""Offline closed loop of the cores (no ROS): the `amb sim` command and its function API.

Per sample, in the order of DESIGN.md (the node graph does the same):

    x_s = plant.sample(); q, dq = sensors.update(x_s); F = controller.update(q, q_ref)
    i_ref, sat = allocator.currents(F, q); plant.step(i_ref, f_dist)

The table starts in equilibrium: the controller's integrators and observer are preloaded with
the static force the coils must supply (gravity of the plant's mass, including an added
workpiece, against the permanent-magnet force at the operating point), then the loop settles for
`settle_s` before the measured part begins at t = 0.

`simulate(scenario)` returns the time series (`SimResult`), `run_scenario(**options)` the
summary dict that `amb sim` prints as JSON.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from amb_model import holding_force_q
from amb_controller.core import Controller
from amb_controller.parameters import ControllerSettings
from amb_controller.reference_plant import LinearPlant

__all__ = ["AXES", "DEFAULT_CONFIG", "PLANTS", "Scenario", "SimResult", "frequency_response",
           "is_stable",
           "run_scenario", "simulate", "stable_t_sigma_range", "step_metrics", "summarise"]

AXES = ("dx", "dy", "dz", "phi_x", "phi_y")
PLANTS = ("full", "ideal", "linear")
from amb_model.configs import DEFAULT_CONFIG  # noqa: E402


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
    stiffness_compensation: str | None = None  # None: nonlinear for "full", linear otherwise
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
                                      "nonlinear" if full else "linear"), **extra)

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

    t (n,), q (n, 5) true position after the step, q_meas (n, 5), q_ref (n, 5), f_q (n, 5)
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
class _CoreLoop:
    """plant -> sensors -> controller -> allocator, one sample per `step`."""

    def __init__(self, model, plant_model, scenario: Scenario):
        from amb_actuators.core import ActuatorAllocator
        from amb_plant_sim.plant import Plant, PlantOptions
        from amb_sensors.core import SensorTransform

        if scenario.plant == "full":
            options = PlantOptions(seed=scenario.seed)
            if not scenario.noise:
                options = dataclasses.replace(options, noise_std_m=0.0, quantisation_m=0.0)
        else:
            options = PlantOptions(current_loop="ideal", force_law="linear", sensor_filter=False,
                                   command_delay_samples=0, noise_std_m=0.0, quantisation_m=0.0,
                                   seed=scenario.seed)
        self.plant = Plant(plant_model, options)
        self.sensors = SensorTransform(model)
        self.allocator = ActuatorAllocator(model)
        self.n_act = len(np.asarray(model.k_i_pair))

    def reset(self):
        self.plant.reset()

    def step(self, controller, q_ref, f_dist):
        x_s = self.plant.sample()
        q, _dq = self.sensors.update(x_s)
        f = controller.update(q, q_ref)
        i_ref, sat = self.allocator.currents(f, q)
        self.plant.step(i_ref, f_dist)
        return q, f, i_ref, bool(np.any(sat))

    @property
    def q(self):
        return self.plant.q

    @property
    def coil_current(self):
        return self.plant.coil_current

    @property
    def in_contact(self):
        return bool(np.any(np.asarray(self.plant.contact_force_q) != 0.0))


class _LinearLoop:
    """LinearPlant (16)/(17) measured directly in q; the controller's force acts as F_q."""

    def __init__(self, model, plant_model, scenario: Scenario):
        self.plant = LinearPlant.from_model(
            model, mass_matrix=plant_model.mass_matrix,
            sample_time_s=scenario.sample_time_s or model.sample_time_s)
        self.n_act = 0

    def reset(self):
        self.plant.reset()

    def step(self, controller, q_ref, f_dist):
        q = self.plant.measure()
        f = controller.update(q, q_ref)
        self.plant.step(f, f_dist)
        return q, f, np.zeros(0), False

    @property
    def q(self):
        return self.plant.q

    @property
    def coil_current(self):
        return np.zeros(0)

    in_contact = False


def _load(config):
    from amb_model import load_table
    return load_table(Path(config))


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
    model = model if model is not None else _load(scenario.config)
    plant_model = (model.with_payload(scenario.added_mass_kg) if scenario.added_mass_kg
                   else model)
    settings = scenario.controller_settings()
    switched = scenario.switched_settings(settings)
    if switched is not None:
        switched.validated(model)
    sample_time = scenario.sample_time_s if scenario.plant == "linear" else None
    controller = Controller(model, settings, sample_time_s=sample_time)
    loop = (_LinearLoop if scenario.plant == "linear" else _CoreLoop)(model, plant_model, scenario)
    loop.reset()
    f_hold = holding_force_q(plant_model) if scenario.plant != "linear" else np.zeros(5)
    controller.reset(f_hold_q=f_hold)
    t_s = float(sample_time or model.sample_time_s)

    axis = AXES.index(scenario.axis)
    settle_s = scenario.settle_s
    if settle_s is None:
        settle_s = 0.05 + 25.0 * float(np.max(settings.t_sigma))
    n_settle = round(settle_s / t_s)
    n = round(scenario.duration_s / t_s)
    k_ref = round(scenario.ref_step_at_s / t_s) if scenario.ref_step else n + 1
    force_at = scenario.force_step_at_s
    if force_at is None:
        force_at = scenario.ref_step_at_s if not scenario.ref_step else scenario.duration_s / 2
    k_force = round(force_at / t_s) if scenario.force_step else n + 1
    k_switch = (round(scenario.switch_at_s / t_s) if switched is not None else n + 1)

    zeros5 = np.zeros(5)
    t0 = time.perf_counter()
    for _ in range(n_settle):
        loop.step(controller, zeros5, zeros5)
    shape_a = (n, loop.n_act)
    out = dict(q=np.zeros((n, 5)), q_meas=np.zeros((n, 5)), q_ref=np.zeros((n, 5)),
               f_q=np.zeros((n, 5)), f_dist=np.zeros((n, 5)), i_ref=np.zeros(shape_a),
               coil_current=np.zeros(shape_a), saturated=np.zeros(n, bool),
               contact=np.zeros(n, bool))
    q_ref = zeros5.copy()
    f_dist = zeros5.copy()
    ref_signal = signal_array(scenario.reference_signal, n, "reference_signal")
    dist_signal = signal_array(scenario.disturbance_signal, n, "disturbance_signal")
    for k in range(n):
        if k == k_ref:
            q_ref = zeros5.copy()
            q_ref[axis] = scenario.ref_step
        if k == k_force:
            f_dist = zeros5.copy()
            f_dist[axis] = scenario.force_step
        if k == k_switch:
            controller.apply(switched)
        q_ref_k = q_ref if ref_signal is None else q_ref + ref_signal[k]
        f_dist_k = f_dist if dist_signal is None else f_dist + dist_signal[k]
        q_meas, f, i_ref, sat = loop.step(controller, q_ref_k, f_dist_k)
        out["q"][k] = loop.q
        out["q_meas"][k] = q_meas
        out["q_ref"][k] = q_ref_k
        out["f_q"][k] = f
        out["f_dist"][k] = f_dist_k
        out["i_ref"][k] = i_ref
        out["coil_current"][k] = loop.coil_current
        out["saturated"][k] = sat
        out["contact"][k] = loop.in_contact
    wall = time.perf_counter() - t0
    # the plant's state after step k is at t_{k+1}
    t = (np.arange(n) + 1) * t_s
    result = SimResult(scenario, t, clearance_q_m=np.asarray(model.clearance_q_m, dtype=float),
                       wall_s=wall, **out)
    result.summary = summarise(result, k_ref=k_ref, k_force=k_force, k_switch=k_switch,
                               simulated_s=(n + n_settle) * t_s)
    return result


def signal_array(values, n: int, name: str):
    if values is None:
        return None
    values = np.asarray(values, dtype=float)
    if values.shape != (n, 5):
        raise ValueError(f"{name}: expected shape ({n}, 5) for {n} samples, got {values.shape}")
    return values


def frequency_response(model, *, excite: str = "reference", amplitude=(2e-6,) * 5,
                       f_min_hz: float = 2.0, f_max_hz: float = 200.0, period_s: float = 0.5,
                       n_lines: int = 12, n_periods: int = 2, **options):
    """Closed-loop frequency-response matrix q_i / u_j of the offline loop (Figs. 15, 17, 18).

    `excite` "reference" (u = q_ref, m or rad) or "force" (u = disturbance F_q, N or N m);
    all five inputs at once on interleaved multisine lines (`amb_analysis.frf`), noise off
    unless `noise=True` is given. Returns an `amb_analysis.frf.FrequencyResponse`.
    """
    from amb_analysis.frf import Multisine, measure_matrix

    options.setdefault("noise", False)
    t_s = float(model.sample_time_s)
    excitation = Multisine.log_spaced(t_s, period_s, f_min_hz, f_max_hz, n_lines=n_lines,
                                      amplitude=amplitude, n_inputs=5, simultaneous=True)
    field = "reference_signal" if excite == "reference" else "disturbance_signal"

    def run(u):
        result = simulate(model=model, duration_s=u.shape[0] * t_s, **{field: u}, **options)
        return result.q

    return measure_matrix(run, excitation, n_periods=n_periods, input_names=AXES,
                          output_names=AXES)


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


def summarise(result: SimResult, *, k_ref: int, k_force: int, k_switch: int,
              simulated_s: float) -> dict:
    """The JSON summary of a run (SI units: m, rad, N, N m, s)."""
    sc = result.scenario
    axis = AXES.index(sc.axis)
    t, q = result.t, result.q
    n = t.size
    dev = np.abs(q - result.q_ref)
    tail = slice(int(0.75 * n), n)
    finite = bool(np.all(np.isfinite(q)))
    bounded = finite and bool(np.all(dev[tail] < 0.25 * result.clearance_q_m))
    # a growing oscillation: the peak-to-peak motion of the last fifth more than twice that of
    # the fifth before (plus 5 um / 5 urad, so that noise-driven wander of soft settings passes)
    last, before = q[int(0.8 * n):], q[int(0.6 * n):int(0.8 * n)]
    growing = finite and bool(np.any(np.ptp(last, axis=0) > 2.0 * np.ptp(before, axis=0) + 5e-6))
    stable = bounded and not bool(np.any(result.contact)) and not growing
    summary = {
        "table": str(sc.config), "mode": sc.mode, "t_sigma_s": sc.t_sigma_s, "axis": sc.axis,
        "plant": sc.plant, "added_mass_kg": sc.added_mass_kg, "duration_s": sc.duration_s,
        "stable": stable, "contact": bool(np.any(result.contact)),
        "actuator_saturated": bool(np.any(result.saturated)),
    }
    t_s = t[1] - t[0] if n > 1 else 0.0
    if sc.ref_step and k_ref < n:
        t_end = t[k_force - 1] if k_force < n and k_force > k_ref else t[-1]
        summary.update(step_metrics(t, q[:, axis], t[k_ref] - t_s, sc.ref_step, t_end))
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
    summary["sim_s_per_wall_s"] = simulated_s / result.wall_s if result.wall_s > 0 else math.inf
    return summary


def run_scenario(scenario: Scenario | None = None, *, model=None, csv_path=None,
                 **options) -> dict:
    """Run a scenario and return its summary; with a switch, also the worst switch excursion.

    The excursion is the largest |q| difference (any DOF, m or rad; `switch_excursion_q` per
    DOF) between the run and the same run (same seed, same noise) without the switch. It
    includes the new settings' different answer to the same sensor noise; for comparison,
    `switch_noise_floor_q` is the largest difference after the switch instant between the runs
    with the old and with the new settings throughout.
    """
    scenario = dataclasses.replace(scenario or Scenario(), **options)
    model = model if model is not None else _load(scenario.config)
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
    if csv_path is not None:
        result.to_csv(csv_path)
        summary["csv"] = str(csv_path)
    return summary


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
