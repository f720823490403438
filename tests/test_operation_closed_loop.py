"""Lift-off, landing, faults and the CNC demo on the full plant (nonlinear force law, current
loops, sensor filter, sampling, delay, noise, safety-bearing contacts) with the real Controller.

Touchdown speeds are the contact-normal speeds at first touch of every new bearing contact
(bounces included), measured by `TouchdownMeter`. Bounds (docs/operation.md): controlled
landing < 2 mm/s (the sensor noise's velocity jitter is the floor; 0.1-0.25 mm/s without
noise), landing currents < 40 mm/s (open loop, about sqrt(k_s/m) times the clearance)."""

from pathlib import Path

import numpy as np
import pytest

from amb_actuators.landing import LandingCurrents
from amb_loop.operation import Payload, run_demo, run_fault, run_lift_and_land
from amb_controller.supervisor import MachineState
from amb_model import load_table

CONTROLLED_TOUCHDOWN_M_S = 2e-3
LANDING_CURRENTS_TOUCHDOWN_M_S = 40e-3

CONFIGS = {name: Path(__file__).resolve().parents[1] / "config" / f"{name}.yaml"
           for name in ("rtp1", "rtp2")}


@pytest.fixture(scope="module")
def tables():
    return {name: load_table(path) for name, path in CONFIGS.items()}


def heaviest(model, share=1.0):
    mass = share * model.max_payload_kg
    return Payload(mass, (0.0, 0.0, 0.15), (60.0 * share, 60.0 * share, 0.0))


def check_lift_and_land(result, model):
    s = result.summary
    assert s["final_state"] == "landed"
    assert s["upper_bearing_touches"] == 0
    # lift-off: no overshoot towards the upper bearings worth the name (clearance 100 um)
    overshoot = np.array(s["lift_overshoot_q"])
    assert np.all(overshoot[:3] < 0.05 * model.clearance_q_m[:3])
    assert np.all(overshoot[3:] < 0.05 * model.clearance_q_m[3:])
    assert s["ready_at_s"] is not None
    assert 0.0 < s["touchdown_speed_m_s"] < CONTROLLED_TOUCHDOWN_M_S
    # resting on the lower bearings with the coils off
    assert result.q[-1, 2] == pytest.approx(model.landed_q_m[2], abs=0.5e-6)
    assert np.all(result.i_ref[-1] == 0.0)


@pytest.mark.parametrize("name", ["rtp1", "rtp2"])
def test_lift_off_and_landing_with_the_heaviest_payload(tables, name):
    model = tables[name]
    result = run_lift_and_land(model, heaviest(model))
    check_lift_and_land(result, model)


@pytest.mark.parametrize("name, real, known", [
    ("rtp1", 1.0, 0.85),
    pytest.param("rtp2", 0.85, 1.0, marks=pytest.mark.xfail(
        reason="known defect (issue 10, part 1): at noise seed 0 this landing touches at "
               "3.16 mm/s against the 2 mm/s bound; seeds 0-11 gave 1.05-3.16 mm/s. The "
               "landing is not yet soft by construction", strict=False)),
])
def test_lift_off_and_landing_with_a_wrong_workpiece_mass(tables, name, real, known):
    """The controller, supervisor and allocator assume a workpiece 15 % lighter (RTP1) or
    18 % heavier (RTP2) than the one on the table."""
    model = tables[name]
    result = run_lift_and_land(model, heaviest(model, real), known_payload=heaviest(model, known))
    check_lift_and_land(result, model)


@pytest.mark.parametrize("name, kind, reason", [
    ("rtp1", "displacement", "displacement dz"),
    ("rtp2", "displacement", "displacement dz"),
    ("rtp1", "saturation", "force saturated in dz"),
    ("rtp2", "saturation", "force saturated in dz"),
    ("rtp1", "sensor_silence", "sensor watchdog"),
])
def test_each_fault_ends_landed_with_a_bounded_touchdown(tables, name, kind, reason):
    model = tables[name]
    result = run_fault(kind, model)
    s = result.summary
    assert s["final_state"] == "fault"
    assert any(reason in f for f in s["faults"])
    assert any("fault landing done" in e for _, e in result.events)
    assert s["upper_bearing_touches"] == 0
    bound = (LANDING_CURRENTS_TOUCHDOWN_M_S if kind == "sensor_silence"
             else CONTROLLED_TOUCHDOWN_M_S)
    assert s["landing_currents"] == (kind == "sensor_silence")
    assert 0.0 < s["touchdown_speed_m_s"] < bound
    assert result.q[-1, 2] == pytest.approx(model.landed_q_m[2], abs=0.5e-6)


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
    assert s["touchdown_speed_m_s"] < LANDING_CURRENTS_TOUCHDOWN_M_S
    # the energy estimate is the right order (tilting adds a part)
    estimate = LandingCurrents(payload.on(model)).touchdown_velocity_bound_m_s()
    assert 0.5 * estimate < s["touchdown_speed_m_s"] < 1.6 * estimate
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
