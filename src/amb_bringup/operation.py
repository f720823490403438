"""Offline closed loop with the operating supervisor: lift-off, machining, landing, faults.

Per sample, in the order of `amb_bringup.sim` (and of the node graph), with the supervisor
between the sensors and the controller::

    x_s = plant.sample(); q, dq = sensors.update(x_s)
    out = supervisor.update(q, dq, saturated, cnc_target)
    if out.controller_reset: controller.reset(f_hold_q=..., q=...)
    F = out.force_scale * controller.update(q, out.q_ref, out.v_ref, out.f_ref, out.reference_limit_q)
    i_ref, sat = allocator.currents(F, q)       # or landing currents, or zero when landed
    plant.step(i_ref, f_machining + f_injected)

Silence is modelled as in the graph: while the sensors (or the controller) are silent the
actuators keep the last current reference; after `watchdog_s` the watchdog reports the fault and
the actuators drive their open-loop landing currents (`amb_actuators.landing.LandingCurrents`).

`TouchdownMeter` measures every new safety-bearing contact of the plant: the contact-normal
velocity at the instant of first touch, from the plant's continuous model integrated over the
sample in which the contact began (solve_ivp with the gap as event), not from the post-impact
sample.

`run_demo` is the CNC demo (900 kg workpiece, lift-off, ready, drill, mill, T_sigma and mode
changed in the middle, landing); `run_fault` injects one fault (displacement trip by a large
force, sustained saturation, sensor silence, controller silence); `run_lift_and_land` lifts off
and lands a payload.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.integrate import solve_ivp

from amb_actuators.core import ActuatorAllocator
from amb_actuators.landing import LandingCurrents
from amb_plant_sim.drilling import DrillingProcess
from amb_controller.core import Controller
from amb_controller.parameters import ControllerSettings
from amb_controller.supervisor import MachineState, Supervisor, SupervisorSettings
from amb_controller.vibration import VibrationMonitor
from amb_model import TableModel, load_table
from amb_plant_sim.machining import MachiningProgram, MillingProcess
from amb_plant_sim.plant import Plant, PlantOptions
from amb_sensors.core import SensorTransform

__all__ = ["FAULTS", "OperationLoop", "OperationResult", "Payload", "Touch", "TouchdownMeter",
           "demo_program", "run_demo", "run_fault", "run_lift_and_land"]

from amb_model.configs import DEFAULT_CONFIG  # noqa: E402
STATES = tuple(MachineState)
FAULTS = ("displacement", "saturation", "sensor_silence", "controller_silence")


@dataclass(frozen=True)
class Payload:
    """A workpiece: mass (kg), centre of gravity relative to B (m), (J_x, J_y, J_xy) about its
    own centre of gravity (kg m^2). Default: a 0.8 x 0.8 x 0.18 m steel block of 900 kg standing
    slightly off centre on the table (assumption)."""

    mass_kg: float = 900.0
    cog_m: tuple = (0.05, -0.03, 0.15)
    inertia_kgm2: tuple = (50.4, 50.4, 0.0)

    def on(self, model: TableModel) -> TableModel:
        return model.with_payload(self.mass_kg, self.cog_m, self.inertia_kgm2)


class Touch(NamedTuple):
    """A new safety-bearing contact: time (s), pair index (0..9), side ("lower" / "upper"),
    contact-normal speed at first touch (m/s, >= 0)."""

    t_s: float
    pair: int
    side: str
    speed_m_s: float


class TouchdownMeter:
    """New contacts of the plant's safety bearings and their normal speed at first touch.

    Call `before` with the plant before `Plant.step` and `after` with the same disturbance force
    after it. A contact row (pair, side) that was open at the sample and is closed after it is a
    touch; its speed is found by integrating `Plant.derivative` from the state before the step
    with the current reference that acted (`Plant.i_applied`) to the event gap = limit. Slow
    touches (approach speed below `exact_above_m_s` by the states' own rate) are recorded with
    that rate, to keep the cost bounded while resting on the bearings.
    """

    def __init__(self, plant: Plant, exact_above_m_s: float = 1e-5):
        self.plant = plant
        self.exact_above_m_s = float(exact_above_m_s)
        self.touches: list[Touch] = []
        m = plant.model
        self._a = np.asarray(m.A_actuators, dtype=float)
        self._lower = np.asarray(m.d_lower_m, dtype=float)
        self._upper = np.asarray(m.d_upper_m, dtype=float)
        self._d_op = np.asarray(m.d_op_m, dtype=float)
        self._x = None
        self._closed = self._rows(plant.q)
        lay = plant.layout
        atol = np.full(lay.size, 1e-14)                 # m: sensor filter states
        atol[lay.q] = 1e-14
        atol[lay.dq] = 1e-11
        atol[lay.current] = 1e-9
        atol[lay.current_rate] = 1e-6
        self._atol = atol

    def _rows(self, q):
        d = self._d_op + self._a @ q
        return np.concatenate([d <= self._lower, d >= self._upper])

    def before(self) -> None:
        self._x = self.plant.x
        self._t = self.plant.t
        self._closed = self._rows(self.plant.q)

    def after(self, f_dist=None) -> list[Touch]:
        closed = self._rows(self.plant.q)
        new = np.flatnonzero(closed & ~self._closed)
        found = []
        for row in new:
            pair, side = int(row % 10), ("lower" if row < 10 else "upper")
            found.append(Touch(self._t, pair, side, self._speed(pair, side, f_dist)))
        self._closed = closed
        self.touches.extend(found)
        return found

    def _speed(self, pair: int, side: str, f_dist) -> float:
        plant = self.plant
        lay = plant.layout
        x0 = self._x
        a = self._a[pair]
        sign = -1.0 if side == "lower" else 1.0
        rate0 = sign * float(a @ x0[lay.dq])
        limit = self._lower[pair] if side == "lower" else self._upper[pair]
        if rate0 < self.exact_above_m_s:
            return max(rate0, 0.0)
        i_applied = plant.i_applied
        f = None if f_dist is None else np.asarray(f_dist, dtype=float)

        def gap(t, x):
            return sign * (limit - (self._d_op[pair] + a @ x[lay.q]))   # > 0 while open

        gap.terminal = True
        gap.direction = -1.0
        # LSODA: other pairs may already rest on their bearings (stiff contacts)
        sol = solve_ivp(lambda t, x: plant.derivative(t, x, i_applied, f),
                        (0.0, plant.model.sample_time_s), x0, events=gap, rtol=1e-8,
                        atol=self._atol, method="LSODA")
        x_touch = sol.y_events[0][0] if sol.t_events[0].size else sol.y[:, -1]
        return max(sign * float(a @ x_touch[lay.dq]), 0.0)

    def max_speed(self, t_from: float = -math.inf, t_to: float = math.inf,
                  side: str | None = None) -> float:
        """Largest touch speed (m/s) in [t_from, t_to] (optionally one side); 0 if none."""
        speeds = [t.speed_m_s for t in self.touches
                  if t_from <= t.t_s <= t_to and (side is None or t.side == side)]
        return max(speeds, default=0.0)


@dataclass
class OperationResult:
    """Time series (one row per sample, the plant state after the step) and the events.

    t (n,); state (n,) index into STATES; q, dq (n, 5) true; q_meas (n, 5) sensors' q; q_ref
    (n, 5) supervisor reference; f_q (n, 5) command after the force scale; f_dist (n, 5)
    machining and injected forces; i_ref, coil_current (n, 10); contact (n,) any bearing closed;
    rms, peak (n, 5) vibration monitor; events [(t, text)]; touches [Touch]; marks: named times.
    """

    t: np.ndarray
    state: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    q_meas: np.ndarray
    q_ref: np.ndarray
    f_q: np.ndarray
    f_dist: np.ndarray
    i_ref: np.ndarray
    coil_current: np.ndarray
    contact: np.ndarray
    rms: np.ndarray
    peak: np.ndarray
    events: list
    touches: list
    marks: dict = field(default_factory=dict)
    summary: dict = field(default_factory=dict)

    def states_named(self) -> list[str]:
        return [STATES[k].value for k in self.state]

    def first_time(self, state: MachineState, after_s: float = -math.inf) -> float | None:
        """First sample time in `state` after `after_s`, or None."""
        idx = np.flatnonzero((self.state == STATES.index(state)) & (self.t > after_s))
        return float(self.t[idx[0]]) if idx.size else None


class OperationLoop:
    """plant -> sensors -> supervisor -> controller -> actuators, one sample per `step`.

    Parameters
    ----------
    model : TableModel
        The table without workpiece.
    payload : Payload, optional
        The workpiece really on the table (the plant's model).
    known_payload : Payload, optional
        The workpiece the controller, the supervisor and the actuators assume (default: the real
        one; give another to study a wrong workpiece mass).
    controller_settings, supervisor_settings : optional
    plant_options : PlantOptions, optional
    landing_options : dict, optional
        Keyword options of `LandingCurrents`.
    watchdog_s : float
        Silence after which the watchdog reports (sensors) or the actuators take over
        (controller), s.
    vibration_window_s : float
        Window of the vibration monitor (s).
    """

    def __init__(self, model: TableModel, payload: Payload | None = None, *,
                 known_payload: Payload | None = None,
                 controller_settings: ControllerSettings | None = None,
                 supervisor_settings: SupervisorSettings | None = None,
                 plant_options: PlantOptions | None = None, landing_options: dict | None = None,
                 watchdog_s: float = 2e-3, vibration_window_s: float = 0.2):
        self.model = model
        self.payload = payload
        known = payload if known_payload is None else known_payload
        self.plant_model = payload.on(model) if payload is not None else model
        self.known_model = known.on(model) if known is not None else model
        km = self.known_model
        self.plant = Plant(self.plant_model, plant_options)
        self.plant.reset(landed=True)
        self.sensors = SensorTransform(km)
        self.controller = Controller(km, controller_settings)
        self.allocator = ActuatorAllocator(km)
        self.supervisor = Supervisor(km, supervisor_settings)
        self.landing = LandingCurrents(km, **(landing_options or {}))
        self.vibration = VibrationMonitor(km.sample_time_s, vibration_window_s, km.clearance_q_m)
        self.meter = TouchdownMeter(self.plant)
        self.sample_time_s = float(km.sample_time_s)
        self.watchdog_s = float(watchdog_s)
        self.cnc_target = np.zeros(5)
        self.sensor_silent = False
        self.controller_silent = False
        self._silent_s = 0.0
        self._watchdog_fired = False
        self._landing_since = None
        self._last_q = np.asarray(km.landed_q_m, dtype=float).copy()
        self._last_dq = np.zeros(5)
        self._i_ref = np.zeros(10)
        self._f_q = np.zeros(5)
        self._sat_q = np.zeros(5, bool)
        # coil p counts for DOF j if it carries a substantial share of j's force (J_BAF also
        # couples, e.g., the supporting coils into d_x through the centering pairs' tilt arm)
        share = np.abs(np.asarray(km.J_BAF))
        self._sat_pattern = share > 0.2 * share.max(axis=0)          # (10, 5) coil -> DOF
        self.events: list[tuple[float, str]] = []
        self.last = None
        self._rows: list = []

    # -- inputs --------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self.plant.t

    def request(self, command: str) -> tuple[bool, str]:
        ok, message = self.supervisor.request(command)
        self.events.append((self.t, f"request {command}: {message}"))
        return ok, message

    def set_payload(self, payload: Payload | None, known: Payload | None = None) -> None:
        """Put another workpiece on the table (the plant's model); the controller (bumplessly),
        supervisor, sensors, allocator and landing currents take `known` (default: the same
        workpiece) as the one they assume."""
        self.payload = payload
        self.plant_model = payload.on(self.model) if payload is not None else self.model
        self.plant.set_model(self.plant_model)
        known = payload if known is None else known
        km = known.on(self.model) if known is not None else self.model
        self.known_model = km
        self.controller.set_model(km)
        self.supervisor.set_model(km)
        self.sensors.set_model(km)
        self.allocator.set_model(km)
        landing = self.landing
        self.landing = LandingCurrents(km, down_force_fraction=landing.down_force_fraction,
                                       radial_force_fraction=landing.radial_force_fraction,
                                       fall_s=landing.fall_s, release_s=landing.release_s)

    # -- one sample ----------------------------------------------------------------------------
    def step(self, f_dist_q=None) -> None:
        t_s = self.sample_time_s
        t = self.plant.t
        f = np.zeros(5) if f_dist_q is None else np.asarray(f_dist_q, dtype=float)
        silent = self.sensor_silent or self.controller_silent
        if silent:
            self._silent_s += t_s
        else:
            self._silent_s = 0.0
        fresh = not self.sensor_silent
        if fresh:
            q, dq = self.sensors.update(self.plant.sample())
            self._last_q, self._last_dq = q, dq
        q, dq = self._last_q, self._last_dq
        if self.controller_silent:
            # nobody computes: the actuators hold the last command, then their landing currents
            if self._silent_s >= self.watchdog_s:
                self._start_landing_currents(t, "controller silent")
                self._i_ref = self.landing.current_ref(t - self._landing_since)
            out = self.last
        else:
            if self.sensor_silent and self._silent_s >= self.watchdog_s and not self._watchdog_fired:
                self._watchdog_fired = True
                self.supervisor.report_fault(
                    f"sensor watchdog: no position sample for {self._silent_s * 1e3:.1f} ms",
                    estimate_valid=False)
            out = self.supervisor.update(q, dq, self._sat_q, self.cnc_target)
            for text in out.events:
                self.events.append((t, text))
            if out.controller_reset is not None:
                f_hold, q0 = out.controller_reset
                self.controller.reset(f_hold_q=f_hold, q=q0)
            if out.use_landing_currents:
                self._start_landing_currents(t, "estimate not trusted")
                self._i_ref = self.landing.current_ref(t - self._landing_since)
                self._f_q = np.zeros(5)
            elif out.controller_enabled:
                if fresh:
                    f_q = self.controller.update(q, out.q_ref, out.v_ref, out.f_ref,
                                                 reference_limit_q=out.reference_limit_q)
                    self._f_q = out.force_scale * f_q
                    self._i_ref, sat = self.allocator.currents(self._f_q, q)
                    self._sat_q = self.controller.last.saturated | (sat @ self._sat_pattern > 0)
                # no fresh sample: the actuators keep the last current reference
            else:
                self._f_q = np.zeros(5)
                self._i_ref = np.zeros(10)
                self._sat_q = np.zeros(5, bool)
            self.last = out
        vib = self.vibration.update(q)
        self.meter.before()
        self.plant.step(self._i_ref, f)
        for touch in self.meter.after(f):
            if touch.speed_m_s < 1e-6:
                continue                        # resting contact re-closing: not an event
            name = self.model.actuator_names[touch.pair]
            text = f"touch {name} {touch.side} at {touch.speed_m_s * 1e3:.3f} mm/s"
            self.events.append((touch.t_s, text))
        state = self.supervisor.state if self.last is not None else MachineState.LANDED
        self._rows.append((self.plant.t, STATES.index(state), self.plant.q, self.plant.dq, q,
                           self.last.q_ref if self.last is not None else q, self._f_q.copy(), f,
                           self._i_ref.copy(), self.plant.coil_current,
                           bool(np.any(self.plant.contact_force_q != 0.0)), vib.rms, vib.peak))

    def _start_landing_currents(self, t: float, why: str) -> None:
        if self._landing_since is None:
            self._landing_since = t
            self.events.append((t, f"actuators: landing currents ({why})"))

    def run(self, duration_s: float, force=None, until=None) -> None:
        """Step for `duration_s` (s) or until ``until(loop)`` is true; ``force(t) -> (5,)`` the
        disturbance (machining, injected)."""
        n = round(duration_s / self.sample_time_s)
        for _ in range(n):
            f = None if force is None else force(self.plant.t)
            self.step(f)
            if until is not None and until(self):
                break

    def result(self, marks: dict | None = None) -> OperationResult:
        cols = list(zip(*self._rows)) if self._rows else [[]] * 13
        arrays = [np.array(c) for c in cols]
        return OperationResult(
            t=arrays[0], state=arrays[1].astype(int), q=arrays[2], dq=arrays[3],
            q_meas=arrays[4], q_ref=arrays[5], f_q=arrays[6], f_dist=arrays[7],
            i_ref=arrays[8], coil_current=arrays[9], contact=arrays[10].astype(bool),
            rms=arrays[11], peak=arrays[12], events=list(self.events),
            touches=list(self.meter.touches), marks=dict(marks or {}))


# -- scenarios ------------------------------------------------------------------------------------
def _model(config) -> TableModel:
    return config if isinstance(config, TableModel) else load_table(Path(config))


def _in_state(*states):
    return lambda loop: loop.supervisor.state in states


def _lift_land_summary(result: OperationResult, lift_at: float, land_at: float | None,
                       clearance) -> dict:
    t = result.t
    levitating = result.first_time(MachineState.LEVITATING, lift_at)
    # lift-off and the first 0.1 s at the operating gap
    end = (levitating + 0.1) if levitating is not None else t[-1]
    lifting = (t >= lift_at) & (t <= end)
    upper = [x for x in result.touches if x.side == "upper"]
    summary = {
        "upper_bearing_touches": len(upper),
        "lift_overshoot_q": (np.max(result.q[lifting], axis=0) if lifting.any()
                             else np.zeros(5)).tolist(),
    }
    summary["levitating_at_s"] = levitating
    summary["ready_at_s"] = result.first_time(MachineState.READY, lift_at)
    if land_at is not None:
        summary["touchdown_speed_m_s"] = max(
            (x.speed_m_s for x in result.touches if x.t_s >= land_at), default=None)
        summary["landed_at_s"] = result.first_time(MachineState.LANDED, land_at)
    return summary


def run_lift_and_land(config=DEFAULT_CONFIG, payload: Payload | None = None, *,
                      known_payload: Payload | None = None, hold_s: float = 0.3,
                      controller_settings: ControllerSettings | None = None,
                      supervisor_settings: SupervisorSettings | None = None,
                      plant_options: PlantOptions | None = None) -> OperationResult:
    """Rest 20 ms on the lower bearings, levitate, wait for ready (max 3 s), hold `hold_s`, land,
    rest 0.1 s. Summary: touches of the upper bearings, the largest q during lift-off and
    levitation (overshoot towards the upper bearings), touchdown speed, times."""
    model = _model(config)
    loop = OperationLoop(model, payload, known_payload=known_payload,
                         controller_settings=controller_settings,
                         supervisor_settings=supervisor_settings, plant_options=plant_options)
    loop.run(0.02)
    lift_at = loop.t
    loop.request("levitate")
    loop.run(3.0, until=_in_state(MachineState.READY, MachineState.FAULT))
    loop.run(hold_s)
    land_at = loop.t
    loop.request("land")
    loop.run(3.0, until=_in_state(MachineState.LANDED, MachineState.FAULT))
    loop.run(0.1)
    result = loop.result({"lift_at_s": lift_at, "land_at_s": land_at})
    result.summary = _lift_land_summary(result, lift_at, land_at, model.clearance_q_m)
    result.summary["final_state"] = loop.supervisor.state.value
    return result


def demo_program(start_s: float, drill_at_m=(0.30, 0.10, 0.25), mill_at_m=(-0.35, 0.20, 0.25),
                 drill_s: float = 2.0, mill_s: float = 2.0) -> MachiningProgram:
    """Drill (30 mm, `amb_plant_sim.drilling`) for drill_s at drill_at_m, then face-mill for
    mill_s at mill_at_m, 0.2 s apart, from start_s."""
    drill = DrillingProcess(hole_position_m=tuple(drill_at_m), entry_s=0.1)
    mill = MillingProcess(position_m=tuple(mill_at_m))
    return MachiningProgram.sequence([("drill", drill, drill_s), ("mill", mill, mill_s)],
                                     start_s=start_s, pause_s=0.2)


def run_demo(config=DEFAULT_CONFIG, payload: Payload = Payload(), *,
             known_payload: Payload | None = None, drill_s: float = 2.0, mill_s: float = 2.0,
             switch_to: ControllerSettings | None = None,
             controller_settings: ControllerSettings | None = None,
             supervisor_settings: SupervisorSettings | None = None,
             plant_options: PlantOptions | None = None) -> OperationResult:
    """The CNC demo: the workpiece is loaded on the landed table, lift-off, ready, drill, mill,
    the controller switched (default: decoupled mode, T_sigma 8 ms) in the middle of the program,
    land. Summary: times, touchdown speed, peak displacement and ISO zone while machining."""
    model = _model(config)
    loop = OperationLoop(model, None, controller_settings=controller_settings,
                         supervisor_settings=supervisor_settings, plant_options=plant_options)
    loop.run(0.01)
    loop.set_payload(payload, known=known_payload)
    loop.run(0.01)
    lift_at = loop.t
    loop.request("levitate")
    loop.run(3.0, until=_in_state(MachineState.READY, MachineState.FAULT))
    ready_at = loop.t
    program = demo_program(ready_at + 0.1, drill_s=drill_s, mill_s=mill_s)
    switch_at = 0.5 * (program.steps[0].start_s + program.end_s)
    base = loop.controller.settings
    switch_to = switch_to or base.replace(mode="decoupled", t_sigma_s=8e-3)
    switched = False
    end = program.end_s + 0.2
    while loop.t < end:
        if not switched and loop.t >= switch_at:
            loop.controller.apply(switch_to)
            text = f"controller: mode {switch_to.mode}, T_sigma {switch_to.t_sigma_s[0] * 1e3:g} ms"
            loop.events.append((loop.t, text))
            switched = True
        loop.step(program.force_q(loop.t))
        if loop.supervisor.state is MachineState.FAULT:
            break
    land_at = loop.t
    loop.request("land")
    loop.run(3.0, until=_in_state(MachineState.LANDED, MachineState.FAULT))
    loop.run(0.1)
    marks = {"lift_at_s": lift_at, "ready_at_s": ready_at, "program_start_s":
             program.steps[0].start_s, "program_end_s": program.end_s, "switch_at_s": switch_at,
             "land_at_s": land_at}
    result = loop.result(marks)
    summary = _lift_land_summary(result, lift_at, land_at, model.clearance_q_m)
    machining = (result.t >= program.steps[0].start_s) & (result.t <= program.end_s)
    if machining.any():
        peak = np.max(np.abs(result.q[machining]), axis=0)
        summary["machining_peak_q"] = peak.tolist()
        summary["machining_peak_ratio"] = (peak / loop.known_model.clearance_q_m).tolist()
    summary["final_state"] = loop.supervisor.state.value
    summary["faults"] = list(loop.supervisor.fault_reasons)
    result.summary = summary
    return result


def run_fault(kind: str, config=DEFAULT_CONFIG, payload: Payload | None = Payload(), *,
              controller_settings: ControllerSettings | None = None,
              supervisor_settings: SupervisorSettings | None = None,
              plant_options: PlantOptions | None = None, watchdog_s: float = 2e-3,
              force_n: float | None = None) -> OperationResult:
    """Lift off, wait for ready, inject one fault, run until landed (or 2 s).

    kind:
      "displacement": a downward force step in d_z that stays on (a tool crash, the feed still
          pressing), `force_n` by default sized so that the peak of the step response, about
          1.62 F T_sigma^2 / m by (22), is 1.2 times the trip displacement: the rotor is pushed
          beyond the trip limit, not onto the bearing, and the trip lands it under control.
      "saturation": the lift-off starts against a table held down by `force_n` (default 1.2 of
          the z force limit, e.g. a clamp left on): the controller saturates on the bearings
          until the saturation trip lands it again.
      "sensor_silence": the sensors stop; after `watchdog_s` the watchdog reports an untrusted
          estimate and the actuators drive their landing currents.
      "controller_silence": the controller (and its supervisor) stop; after `watchdog_s` the
          actuators drive their landing currents.
    """
    if kind not in FAULTS:
        raise ValueError(f"run_fault: kind must be one of {', '.join(FAULTS)}, got {kind!r}")
    model = _model(config)
    loop = OperationLoop(model, payload, controller_settings=controller_settings,
                         supervisor_settings=supervisor_settings, plant_options=plant_options,
                         watchdog_s=watchdog_s)
    limit_z = float(loop.known_model.force_limit_q[2])
    loop.run(0.02)
    lift_at = loop.t
    force = None
    if kind == "saturation":
        hold_down = np.zeros(5)
        hold_down[2] = -(force_n if force_n is not None else 1.2 * limit_z)
        force = lambda t: hold_down
        loop.request("levitate")
        loop.run(2.0, force=force, until=_in_state(MachineState.FAULT))
        inject_at = lift_at
    else:
        loop.request("levitate")
        loop.run(3.0, until=_in_state(MachineState.READY, MachineState.FAULT))
        loop.run(0.05)
        inject_at = loop.t
        if kind == "displacement":
            crash = np.zeros(5)
            if force_n is None:
                t_sigma = float(loop.controller.settings.t_sigma[2])
                trip = loop.supervisor.settings.trip_clearance_fraction * float(
                    loop.known_model.clearance_q_m[2])
                force_n = 1.2 * trip * loop.known_model.mass_kg / (1.62 * t_sigma**2)   # (22)
            crash[2] = -force_n
            force = lambda t: crash
        elif kind == "sensor_silence":
            loop.sensor_silent = True
        else:
            loop.controller_silent = True
        loop.events.append((inject_at, f"inject {kind}"))
    n = round(2.0 / loop.sample_time_s)
    for _ in range(n):
        loop.step(None if force is None else force(loop.t))
        if _fault_landed(loop):
            break
    loop.run(0.1, force=force)
    result = loop.result({"lift_at_s": lift_at, "inject_at_s": inject_at})
    result.summary = {
        "kind": kind,
        "final_state": loop.supervisor.state.value,
        "faults": list(loop.supervisor.fault_reasons),
        "touchdown_speed_m_s": max((x.speed_m_s for x in result.touches if x.t_s >= inject_at),
                                   default=None),
        "upper_bearing_touches": sum(1 for x in result.touches if x.side == "upper"),
        "landing_currents": loop._landing_since is not None,
    }
    return result


def _fault_landed(loop: OperationLoop) -> bool:
    """The fault landing has finished (controlled or by landing currents), or the actuators'
    landing currents have run their course after a controller silence."""
    if loop.controller_silent:
        return (loop._landing_since is not None
                and loop.t - loop._landing_since >= loop.landing.duration_s)
    sup = loop.supervisor
    return sup.state is MachineState.FAULT and sup.fault_landed


# -- measurements (python -m amb_bringup.operation) -----------------------------------------------
def _first_touch_per_pair(result: OperationResult, after_s: float) -> float:
    first = {}
    for touch in result.touches:
        if touch.t_s >= after_s:
            first.setdefault((touch.pair, touch.side), touch.speed_m_s)
    return max(first.values(), default=0.0)


def measure(seeds=(0, 1, 2, 3, 4), configs=("rtp1", "rtp2")) -> list[dict]:
    """The numbers of docs/operation.md: lift-off overshoot and touchdown speeds with the
    heaviest payload (per seed of the sensor noise, and once without noise), a 15 % lighter
    known workpiece, the faults, the landing currents. Speeds in mm/s, overshoot in um/urad."""
    root = DEFAULT_CONFIG.parent
    rows = []
    for name in configs:
        model = load_table(root / f"{name}.yaml")
        mass = model.max_payload_kg
        heavy = Payload(mass, (0.0, 0.0, 0.15), (60.0, 60.0, 0.0))
        cases = [("heaviest", {"payload": heavy, "plant_options": PlantOptions(seed=s)}, s)
                 for s in seeds]
        quiet = PlantOptions(noise_std_m=0.0, quantisation_m=0.0)
        cases.append(("heaviest, no noise", {"payload": heavy, "plant_options": quiet}, None))
        lighter = Payload(0.85 * mass, (0.0, 0.0, 0.15), (51.0, 51.0, 0.0))
        cases.append(("known 15 % light", {"payload": heavy, "known_payload": lighter}, 0))
        for label, kwargs, seed in cases:
            r = run_lift_and_land(model, **kwargs)
            land = r.marks["land_at_s"]
            rows.append({"table": name, "case": label, "seed": seed,
                         "lift_overshoot_um": [round(v * 1e6, 2) for v in
                                               r.summary["lift_overshoot_q"]],
                         "upper_touches": r.summary["upper_bearing_touches"],
                         "touchdown_all_mm_s": round(r.summary["touchdown_speed_m_s"] * 1e3, 3),
                         "touchdown_first_mm_s": round(_first_touch_per_pair(r, land) * 1e3, 3),
                         "landing_s": round(r.summary["landed_at_s"] - land, 3),
                         "lift_s": round(r.summary["levitating_at_s"] - r.marks["lift_at_s"], 3)})
        for kind in FAULTS:
            payload = heavy if kind == "controller_silence" else Payload()
            r = run_fault(kind, model, payload)
            inject = r.marks["inject_at_s"]
            row = {"table": name, "case": f"fault {kind}", "seed": 0,
                   "faults": r.summary["faults"], "upper_touches": r.summary["upper_bearing_touches"],
                   "touchdown_all_mm_s": round(r.summary["touchdown_speed_m_s"] * 1e3, 3),
                   "touchdown_first_mm_s": round(_first_touch_per_pair(r, inject) * 1e3, 3)}
            if r.summary["landing_currents"]:
                row["energy_estimate_mm_s"] = round(LandingCurrents(
                    payload.on(model)).touchdown_velocity_bound_m_s() * 1e3, 2)
            rows.append(row)
    return rows


def _main(argv=None) -> int:
    import argparse
    import json

    parser = argparse.ArgumentParser(prog="python -m amb_bringup.operation",
                                     description="Measure lift-off, landing, faults and the demo "
                                                 "on the full plant (JSON lines).")
    parser.add_argument("--seeds", type=int, default=5, help="noise seeds per table (5)")
    parser.add_argument("--demo", action="store_true", help="run the CNC demo (RTP1) as well")
    args = parser.parse_args(argv)
    for row in measure(seeds=tuple(range(args.seeds))):
        print(json.dumps(row))
    if args.demo:
        r = run_demo()
        s = r.summary
        print(json.dumps({"case": "demo rtp1 900 kg", "final_state": s["final_state"],
                          "faults": s["faults"],
                          "machining_peak_ratio": [round(v, 3) for v in s["machining_peak_ratio"]],
                          "touchdown_all_mm_s": round(s["touchdown_speed_m_s"] * 1e3, 3),
                          "marks_s": {k: round(v, 3) for k, v in r.marks.items()}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
