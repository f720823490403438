"""Lift-off, landing, faults and the CNC demo on the full plant (nonlinear force law, current
loops, sensor filter, sampling, delay, noise, safety-bearing contacts) with the real Controller.

Touchdown speeds are the contact-normal speeds at first touch of every new bearing contact
(bounces included), measured by `TouchdownMeter`. Bounds (docs/operation.md): controlled
landing < 2 mm/s for every sensor-noise seed (`amb_loop.montecarlo`; the noise's velocity
jitter of the pairs is the floor); the open-loop landing currents below
`LandingCurrents.touchdown_bound_m_s` (the fall's energy, about sqrt(k_s/m) times the clearance,
in the point of the rotor that moves fastest: about 52 mm/s) for every seed as well."""

from pathlib import Path

import numpy as np
import pytest

from amb_actuators.landing import LandingCurrents
from amb_controller.parameters import PAPER_T_SIGMA_S
from amb_controller.supervisor import MachineState, SupervisorSettings
from amb_loop.montecarlo import (
    CONTROLLED_TOUCHDOWN_BOUND_M_S as CONTROLLED_TOUCHDOWN_M_S,
)
from amb_loop.montecarlo import (
    DEFAULT_FAULTS,
    DROP_FAULTS,
    LANDING_CURRENTS_FAULTS,
    landing_cases,
    landing_monte_carlo,
)
from amb_loop.operation import Payload, crash_force_n, run_demo, run_fault
from amb_model import load_table
from amb_plant_sim.plant import PlantOptions

#: Sensor-noise seeds of every landing case (docs/operation.md has 40 seeds).
SEEDS = range(6)
# the realtime nodes' 30 ms watchdog: its own test below (it may end wedged, tilted)
FAULTS = DEFAULT_FAULTS + ("sensor_silence", "controller_silence")

CONFIGS = {name: Path(__file__).resolve().parents[1] / "config" / f"{name}.yaml"
           for name in ("rtp1", "rtp2")}


@pytest.fixture(scope="module")
def tables():
    return {name: load_table(path) for name, path in CONFIGS.items()}


def heaviest(model, share=1.0):
    mass = share * model.max_payload_kg
    return Payload(mass, (0.0, 0.0, 0.15), (60.0 * share, 60.0 * share, 0.0))


@pytest.fixture(scope="module")
def landings():
    """Every landing of both tables (payload errors, fault landings, landing currents) for
    every noise seed of SEEDS: `amb landings --seeds 6 --faults displacement,saturation,
    sensor_silence,controller_silence`."""
    return landing_monte_carlo(("rtp1", "rtp2"), SEEDS, faults=FAULTS, jobs=2)


@pytest.mark.parametrize("label", [c.label for c in landing_cases(faults=FAULTS)])
def test_every_landing_is_soft_for_every_noise_seed(landings, tables, label):
    """Lift-off with the heaviest workpiece and landing while the controller, supervisor and
    allocator assume 0.85, 1 or 1.18 times its mass; the controlled landings after a
    displacement and a saturation trip; the landing currents after the sensors or the
    controller fell silent: for every seed, below the case's bound, resting on the lower
    bearings with the coils off, never on an upper bearing."""
    case = next(c for c in landings["cases"] if c["case"] == label)
    print(label, "touchdown mm/s", case["touchdown_mm_s"], "per seed", case["speeds_mm_s"])
    assert case["n"] == len(SEEDS)
    assert [r.get("error") for r in case["runs"]] == [None] * len(SEEDS)
    assert case["not_landed"] == [] and case["over_bound"] == []
    table, kind = label.split()[0], label.split()[-1]
    model = tables[table]
    drop = LandingCurrents(Payload().on(model)).touchdown_bound_m_s() * 1e3
    assert case["drop_bound_mm_s"] == pytest.approx(drop)
    # the default d_z loop reaches its trip only under a crash beyond the coils: every
    # displacement run is a drop onto the bearings (the crashes the coils hold are ridden out
    # without a trip: the test below); no other case may end as one
    assert case["beyond_reserve"] == (list(SEEDS) if kind in DROP_FAULTS else [])
    bound = drop if case["beyond_reserve"] else case["bound_mm_s"]
    assert 0.0 < case["touchdown_mm_s"]["min"] <= case["touchdown_mm_s"]["max"] < bound
    if kind in LANDING_CURRENTS_FAULTS:
        assert case["bound_mm_s"] == pytest.approx(drop)
    else:
        assert case["bound_mm_s"] == CONTROLLED_TOUCHDOWN_M_S * 1e3
    reason = {"displacement": "displacement dz", "saturation": "force saturated in dz",
              "sensor_silence": "sensor watchdog"}
    for run in case["runs"]:
        if run["lift_overshoot_q"] is not None:      # lift-off: no overshoot worth the name
            assert run["ready"]
            overshoot = np.array(run["lift_overshoot_q"])
            assert np.all(overshoot < 0.05 * model.clearance_q_m)
        elif kind in reason:
            assert any(reason[kind] in f for f in run["faults"])


@pytest.mark.parametrize("name", ["rtp1", "rtp2"])
def test_the_default_loop_rides_out_the_crashes_that_trip_the_papers(tables, name):
    """The crash force of the displacement case sized for the paper's 5 ms (its (22) peak 1.2
    times the trip), which trips that loop and lands under control, and 1.5 times it: the
    default tuning (3 ms on d_z) holds both below the trip, with no fault and no bearing
    contact, for every seed of SEEDS[:3]."""
    model = tables[name]
    trip = SupervisorSettings().trip_clearance_fraction * float(model.clearance_q_m[2])
    paper_force = crash_force_n(Payload().on(model), PAPER_T_SIGMA_S,
                                SupervisorSettings().trip_clearance_fraction)
    for share in (1.0, 1.5):
        for seed in SEEDS[:3]:
            r = run_fault("displacement", model, force_n=share * paper_force,
                          plant_options=PlantOptions(seed=seed))
            inject = r.marks["inject_at_s"]
            peak = float(np.max(np.abs(r.q[r.t >= inject, 2])))
            print(name, share, seed, "peak dz um", round(peak * 1e6, 1))
            assert r.summary["faults"] == [] and r.summary["final_state"] == "ready", (
                share, seed, r.summary["faults"])
            assert peak < trip and not r.contact[r.t >= inject].any()


def test_a_realtime_sensor_silence_lands_below_the_bound_for_every_seed():
    """The sensors fall silent as the realtime nodes see it: no position sample for their
    wall-clock watchdog's 30 ms, the coils holding the last command meanwhile. Too long for the
    counter-pulse: the rotor may tip onto an upper bearing and come to rest wedged, tilted, but
    every contact stays below the landing currents' bound and the fault landing runs to its
    end."""
    result = landing_monte_carlo(("rtp1", "rtp2"), SEEDS, payload_errors=(),
                                 faults=("sensor_silence_realtime",), jobs=2)
    for case in result["cases"]:
        print(case["case"], "touchdown mm/s", case["touchdown_mm_s"], "per seed",
              case["speeds_mm_s"])
        assert [r.get("error") for r in case["runs"]] == [None] * len(SEEDS)
        assert case["over_bound"] == [], case["case"]
        for run in case["runs"]:
            assert run["final_state"] == "fault" and run["landing_s"] is not None
            assert any("60 position samples missing" in f for f in run["faults"])


@pytest.mark.parametrize("name", ["rtp1", "rtp2"])
def test_landing_currents_from_levitation_with_a_silent_controller(tables, name):
    model = tables[name]
    payload = heaviest(model)
    result = run_fault("controller_silence", model, payload)
    s = result.summary
    assert s["landing_currents"] and s["upper_bearing_touches"] == 0
    inject = result.marks["inject_at_s"]
    touches = [t for t in result.touches if t.t_s > inject]
    assert touches and all(t.side == "lower" for t in touches)
    # the far side of a rotor tipping about its first contact can be faster than the fall's
    # energy gives along z, up to the bound
    assert s["touchdown_speed_m_s"] < LandingCurrents(payload.on(model)).touchdown_bound_m_s()
    # down and staying there with the currents ramped to zero
    assert result.q[-1, 2] == pytest.approx(model.landed_q_m[2], abs=0.5e-6)
    assert np.all(result.i_ref[-1] == 0.0)


def test_cnc_demo_drill_mill_switch_and_land(tables):
    model = tables["rtp1"]
    result = run_demo(model, drill_s=1.0, mill_s=1.0)
    s = result.summary
    assert s["final_state"] == "landed" and s["faults"] == []
    assert s["upper_bearing_touches"] == 0
    assert s["touchdown_speed_m_s"] < CONTROLLED_TOUCHDOWN_M_S
    # machining in zone A of the clearance, ready throughout
    assert max(s["machining_peak_ratio"]) < 0.3
    marks = result.marks
    during = (result.t >= marks["program_start_s"]) & (result.t <= marks["program_end_s"])
    ready = result.state[during] == list(MachineState).index(MachineState.READY)
    assert ready.all()
    assert any("mode decoupled" in e for _, e in result.events)
    # machining forces were applied: drilling thrust down, then milling
    assert result.f_dist[during, 2].min() < -1000.0
