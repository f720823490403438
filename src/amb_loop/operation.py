"""Operation scenarios on the one closed loop (`amb_loop.closed_loop.ClosedLoop`): lift-off,
machining, landing, faults (no rclpy).

The loop is the graph's: the controller side (supervisor, controller, vibration monitor) and the
actuator side (allocation, landing currents, controller watchdog) are the compositions the nodes
run. Silence is counted in samples on the loop's clock, as a realtime graph's nodes count it on
theirs: a silent controller leaves the actuators holding the last current reference until their
watchdog drives the open-loop landing currents; silent sensors are noticed by the controller's
and the actuators' sample clocks.

Every new safety-bearing contact is measured by `amb_plant_sim.touchdown.TouchdownMeter`.

`run_demo` is the CNC demo (900 kg workpiece, lift-off, ready, drill, mill, T_sigma and mode
changed in the middle, landing); `run_fault` injects one fault (displacement trip by a large
force, sustained saturation, sensor silence, controller silence); `run_lift_and_land` lifts off
and lands a payload.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from amb_actuators.landing import LandingCurrents
from amb_controller.parameters import ControllerSettings
from amb_controller.supervisor import MachineState, SupervisorSettings
from amb_model import TableModel, load_table
from amb_model.configs import DEFAULT_CONFIG
from amb_plant_sim.drilling import DrillingProcess
from amb_plant_sim.machining import MachiningProgram, MillingProcess
from amb_plant_sim.plant import PlantOptions

from .closed_loop import ClosedLoop, LoopRecord
from .sim import load_model

__all__ = ["FAULTS", "OperationResult", "Payload", "crash_force_n", "demo_program",
           "operation_loop", "result_of", "run_demo", "run_fault", "run_lift_and_land"]

FAULTS = ("displacement", "saturation", "sensor_silence", "controller_silence",
          "sensor_silence_realtime")
#: The nodes' realtime wall-clock watchdog, `position_silence_s` of the controller and the
#: actuators (s): "sensor_silence_realtime" counts it in samples.
REALTIME_SILENCE_S = 0.03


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


@dataclass
class OperationResult(LoopRecord):
    """The loop's record (one row per sample, `LoopRecord`) with the run's events
    [(t, text)], touches [Touch] (`TouchdownMeter`), marks (named times) and summary."""

    events: list = field(default_factory=list)
    touches: list = field(default_factory=list)
    marks: dict = field(default_factory=dict)
    summary: dict = field(default_factory=dict)


def operation_loop(model: TableModel, payload: Payload | None = None, *,
                   known_payload: Payload | None = None,
                   controller_settings: ControllerSettings | None = None,
                   supervisor_settings: SupervisorSettings | None = None,
                   plant_options: PlantOptions | None = None,
                   watchdog_samples: int | None = None) -> ClosedLoop:
    """The table resting on its lower bearings with `payload` on it; the controller side and the
    actuators assume `known_payload` (default: the real one); `watchdog_samples`: the
    controller's `max_missed_samples` and the actuators' `command_timeout_samples` (default:
    `ClosedLoop`'s)."""
    known = payload if known_payload is None else known_payload
    watchdogs = {} if watchdog_samples is None else {
        "max_missed_samples": watchdog_samples, "command_timeout_samples": watchdog_samples}
    return ClosedLoop(known.on(model) if known is not None else model,
                      plant_model=payload.on(model) if payload is not None else model,
                      plant_options=plant_options, controller_settings=controller_settings,
                      supervisor_settings=supervisor_settings, initial_state="landed",
                      measure_touchdown=True, **watchdogs)


def result_of(loop: ClosedLoop, marks: dict | None = None) -> OperationResult:
    record = loop.record()
    return OperationResult(**{f.name: getattr(record, f.name) for f in fields(LoopRecord)},
                           events=list(loop.events), touches=list(loop.meter.touches),
                           marks=dict(marks or {}))


# -- scenarios ------------------------------------------------------------------------------------
def _in_state(*states):
    return lambda loop: loop.state in states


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
    model = load_model(config)
    loop = operation_loop(model, payload, known_payload=known_payload,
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
    result = result_of(loop, {"lift_at_s": lift_at, "land_at_s": land_at})
    result.summary = _lift_land_summary(result, lift_at, land_at, model.clearance_q_m)
    result.summary["final_state"] = loop.state.value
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
    model = load_model(config)
    loop = operation_loop(model, None, controller_settings=controller_settings,
                          supervisor_settings=supervisor_settings, plant_options=plant_options)
    loop.run(0.01)
    known = payload if known_payload is None else known_payload
    loop.set_payload(payload.on(model), known.on(model))
    loop.run(0.01)
    lift_at = loop.t
    loop.request("levitate")
    loop.run(3.0, until=_in_state(MachineState.READY, MachineState.FAULT))
    ready_at = loop.t
    program = demo_program(ready_at + 0.1, drill_s=drill_s, mill_s=mill_s)
    switch_at = 0.5 * (program.steps[0].start_s + program.end_s)
    base = loop.side.settings
    switch_to = switch_to or base.replace(mode="decoupled", t_sigma_s=8e-3)
    switched = False
    end = program.end_s + 0.2
    while loop.t < end:
        if not switched and loop.t >= switch_at:
            loop.side.apply(switch_to)
            text = f"controller: mode {switch_to.mode}, T_sigma {switch_to.t_sigma_s[0] * 1e3:g} ms"
            loop.events.append((loop.t, text))
            switched = True
        loop.step(program.force_q(loop.t))
        if loop.state is MachineState.FAULT:
            break
    land_at = loop.t
    loop.request("land")
    loop.run(3.0, until=_in_state(MachineState.LANDED, MachineState.FAULT))
    loop.run(0.1)
    marks = {"lift_at_s": lift_at, "ready_at_s": ready_at, "program_start_s":
             program.steps[0].start_s, "program_end_s": program.end_s, "switch_at_s": switch_at,
             "land_at_s": land_at}
    result = result_of(loop, marks)
    summary = _lift_land_summary(result, lift_at, land_at, model.clearance_q_m)
    machining = (result.t >= program.steps[0].start_s) & (result.t <= program.end_s)
    if machining.any():
        peak = np.max(np.abs(result.q[machining]), axis=0)
        summary["machining_peak_q"] = peak.tolist()
        summary["machining_peak_ratio"] = (peak / loop.model.clearance_q_m).tolist()
    summary["final_state"] = loop.state.value
    summary["faults"] = list(loop.side.supervisor.fault_reasons)
    result.summary = summary
    return result


def crash_force_n(model: TableModel, t_sigma_s: float, trip_clearance_fraction: float) -> float:
    """The downward step force (N) in d_z whose step response peaks, about 1.62 F T_sigma^2 / m
    by (22), at 1.2 times the displacement trip: the "displacement" case of `run_fault`, on
    `model` (with its workpiece) at that d_z T_sigma (s)."""
    trip = float(trip_clearance_fraction) * float(model.clearance_q_m[2])
    return 1.2 * trip * model.mass_kg / (1.62 * float(t_sigma_s) ** 2)   # (22)


def run_fault(kind: str, config=DEFAULT_CONFIG, payload: Payload | None = Payload(), *,
              controller_settings: ControllerSettings | None = None,
              supervisor_settings: SupervisorSettings | None = None,
              plant_options: PlantOptions | None = None, silence_s: float = 0.05,
              force_n: float | None = None) -> OperationResult:
    """Lift off, wait for ready, inject one fault, run until landed (or 2 s).

    kind:
      "displacement": a downward force step in d_z that stays on (a tool crash, the feed still
          pressing), `force_n` by default sized so that the peak of the step response, about
          1.62 F T_sigma^2 / m by (22), is 1.2 times the trip displacement: the rotor is pushed
          beyond the trip limit, not onto the bearing, and the trip lands it under control. At
          the paper's 5 ms the coils hold that force; at the stiffer default tuning
          (`MARGIN_T_SIGMA_S`, 3 ms on d_z) the force that reaches the trip is beyond what they
          can hold (``coil_limit_before_fault`` in the summary): no landing law catches it,
          and the table drops onto its bearings (`amb_loop.montecarlo`).
      "saturation": the lift-off starts against a table held down by `force_n` (default 1.2 of
          the z force limit, e.g. a clamp left on): the controller saturates on the bearings
          until the saturation trip lands it again.
      "sensor_silence": the sensors stop for `silence_s`; after `max_missed_samples` the
          controller's sample clock reports an untrusted estimate and the actuators' watchdog
          drives the landing currents; when samples come back the controller, in fault, keeps
          asking for them until the fault landing is done.
      "controller_silence": the controller (and its supervisor) stop for good; after
          `command_timeout_samples` the actuators drive their landing currents.
      "sensor_silence_realtime": the sensors stop as in "sensor_silence", seen as the
          realtime nodes see it, whose position samples all stop with them: by their
          wall-clock watchdogs after `REALTIME_SILENCE_S` (counted here in samples), the
          coils holding the last command until then.
    """
    if kind not in FAULTS:
        raise ValueError(f"run_fault: kind must be one of {', '.join(FAULTS)}, got {kind!r}")
    model = load_model(config)
    watchdog = None
    if kind == "sensor_silence_realtime":
        watchdog = round(REALTIME_SILENCE_S / model.sample_time_s)
        silence_s = max(silence_s, 2.0 * REALTIME_SILENCE_S)
    loop = operation_loop(model, payload, controller_settings=controller_settings,
                          supervisor_settings=supervisor_settings, plant_options=plant_options,
                          watchdog_samples=watchdog)
    limit_z = float(loop.model.force_limit_q[2])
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
                force_n = crash_force_n(loop.model, loop.side.settings.t_sigma[2],
                                        loop.side.supervisor.settings.trip_clearance_fraction)
            crash[2] = -force_n
            force = lambda t: crash
        elif kind in ("sensor_silence", "sensor_silence_realtime"):
            loop.sensor_silent = True
        else:
            loop.controller_silent = True
        loop.events.append((inject_at, f"inject {kind}"))
    n = round(2.0 / loop.sample_time_s)
    silence_end = inject_at + silence_s
    for _ in range(n):
        if loop.sensor_silent and loop.t >= silence_end:
            loop.sensor_silent = False
        loop.step(None if force is None else force(loop.t))
        if _fault_landed(loop):
            break
    loop.run(0.1, force=force)
    result = result_of(loop, {"lift_at_s": lift_at, "inject_at_s": inject_at})
    trips = [t for t, e in loop.events if e.startswith("fault:") and t >= inject_at]
    before = (result.t >= inject_at) & (result.t < (trips[0] if trips else np.inf))
    result.summary = {
        "kind": kind,
        "final_state": loop.state.value,
        "faults": list(loop.side.supervisor.fault_reasons),
        # a coil at its current limit between the injection and the first fault: the coils had
        # no reserve left when the fault landing began (a crash beyond what they can hold)
        "coil_limit_before_fault": bool(result.saturated[before].any()),
        "touchdown_speed_m_s": max((x.speed_m_s for x in result.touches if x.t_s >= inject_at),
                                   default=None),
        "upper_bearing_touches": sum(1 for x in result.touches if x.side == "upper"),
        "landing_currents": loop.actuators.counts.get("landing_currents", 0) > 0,
    }
    return result


def _fault_landed(loop: ClosedLoop) -> bool:
    """The fault landing has finished (controlled or by landing currents), or the actuators'
    landing currents have run their course after a controller silence."""
    act = loop.actuators
    if loop.controller_silent:
        return (act.landing_since is not None
                and (loop.k - act.landing_since) * loop.sample_time_s >= act.landing.duration_s)
    sup = loop.side.supervisor
    return sup.state is MachineState.FAULT and sup.fault_landed


# -- measurements (python -m amb_loop.operation) -----------------------------------------------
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
                landing = LandingCurrents(payload.on(model))
                row["fall_speed_mm_s"] = round(landing.fall_speed_m_s() * 1e3, 2)
                row["bound_mm_s"] = round(landing.touchdown_bound_m_s() * 1e3, 2)
            rows.append(row)
    return rows


def _main(argv=None) -> int:
    import argparse
    import json

    parser = argparse.ArgumentParser(prog="python -m amb_loop.operation",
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
