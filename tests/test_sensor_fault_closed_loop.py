"""A failed gap sensor in the offline closed loop on the full plant (noise, quantisation, sensor
filter, delay), over several noise seeds: found, isolated, and the table goes on levitating on
the other five; a second failure (or a lost radial sensor) ends in the landing currents.

Bounds (measured with seeds 0-4, see README "A failed sensor"): the excursion against the same
run without the fault is at most 1.8 um (5 um noise burst), 1.3 um (stuck), 0.9 um (dropout);
the bound here is 3 um. Detection delays: dropout 0 samples, stuck 9-10 samples (stuck_samples;
one fewer when the healthy signal happened to repeat its value just before), 5 um burst 20-24
ms (bound 40 ms), 1 mm/s drift 6-7.5 ms (bound 15 ms).
"""

from __future__ import annotations

import numpy as np
import pytest

from amb_controller.supervisor import MachineState
from amb_loop.closed_loop import ClosedLoop
from amb_loop.sim import parse_sensor_fault, run_scenario
from amb_model import load_table
from amb_model.configs import config_path
from amb_plant_sim.plant import PlantOptions, SensorFault

SEEDS = (0, 1, 2, 3)
EXCURSION_BOUND_M = 3e-6


@pytest.fixture(scope="module")
def model():
    return load_table(config_path("rtp1"))


@pytest.mark.parametrize("spec, sensor, word, delay_s", [
    ("dropout:S2:0.05:-5e-4", 1, "dropout", (0.0, 0.0)),
    ("stuck:S1:0.05", 0, "stuck", (0.0035, 0.005)),
    ("burst:S3:0.05:5e-6", 2, "jump or noise burst", (0.0, 0.04)),
], ids=["dropout", "stuck", "burst"])
def test_one_failed_sensor_is_isolated_and_the_table_stays_ready(model, spec, sensor, word,
                                                                 delay_s):
    for seed in SEEDS:
        s = run_scenario(model=model, duration_s=0.15, seed=seed,
                         sensor_faults=(parse_sensor_fault(spec),))
        first = s["sensor_events"][0]
        assert first["health"].startswith(f"S{sensor + 1} {word}"), (seed, first)
        assert len(s["sensor_events"]) == 1, (seed, s["sensor_events"])
        assert delay_s[0] - 1e-9 <= s["detection_delay_s"] <= delay_s[1] + 1e-9, seed
        assert s["sensor_fault_excursion"] < EXCURSION_BOUND_M, (seed, s)
        assert s["final_state"] == "ready" and s["outcome"] == "stable", seed


def test_a_drift_is_detected_but_left_in_use(model):
    for seed in SEEDS:
        s = run_scenario(model=model, duration_s=0.08, seed=seed,
                         sensor_faults=(parse_sensor_fault("drift:S4:0.05:1e-3"),))
        assert "not isolated" in s["sensor_events"][0]["health"], seed
        assert s["detection_delay_s"] < 0.015, seed


def test_no_fault_no_event_and_the_loop_unchanged(model):
    s = run_scenario(model=model, duration_s=0.2, seed=0)
    assert "sensor_events" not in s and s["outcome"] == "stable"
    loop = ClosedLoop(model, initial_state="levitating")
    loop.run(0.2)
    assert not loop.sensors.health.degraded
    assert not [e for e in loop.events if e[1].startswith("sensors:")]


@pytest.mark.parametrize("faults", [
    (SensorFault(0, "dropout", 0.05, magnitude=-5e-4), SensorFault(2, "stuck", 0.1)),
    (SensorFault(4, "dropout", 0.05, magnitude=-5e-4),),
], ids=["two_axial", "radial"])
def test_an_unobservable_pose_ends_in_the_landing_currents(model, faults):
    for seed in SEEDS[:2]:
        loop = ClosedLoop(model, initial_state="levitating", measure_touchdown=True,
                          plant_options=PlantOptions(seed=seed, sensor_faults=faults))
        loop.request("levitate")
        loop.run(0.6)
        rec = loop.record()
        assert not loop.sensors.health.observable
        assert loop.state is MachineState.FAULT
        assert not loop.side.trusted
        assert any("pose unobservable" in r for r in loop.side.supervisor.fault_reasons)
        assert loop.actuators.landing_active
        t_fault = rec.first_time(MachineState.FAULT)
        last = max(f.start_s for f in faults)
        assert last <= t_fault <= last + 0.006, (seed, t_fault)
        # on its bearings and still, below the landing currents' bound
        assert rec.contact[-1] and np.abs(rec.dq[-20:]).max() < 1e-3
        bound = loop.actuators.landing.touchdown_bound_m_s()
        speeds = [float(text.split(" at ")[1].split()[0]) * 1e-3
                  for _, text in loop.events if text.startswith("touch ")]
        assert speeds and max(speeds) < bound, (seed, speeds, bound)


@pytest.mark.parametrize("offset_fraction, ready", [(0.2, True), (0.35, False)],
                         ids=["zone_A", "zone_B"])
def test_a_degraded_table_is_ready_only_within_its_vibration_zone(model, offset_fraction, ready):
    """The CNC holds d_z at an offset of 0.2 (zone A) or 0.35 (zone B) of the clearance, which
    a healthy table machines at (ready: the error is small); with S2 left out (degraded) the
    table is ready only in zone A, and in zone B it is held at levitating with the reason."""
    target = np.zeros(5)
    target[2] = offset_fraction * model.clearance_q_m[2]
    for seed in SEEDS:
        for fault in (None, SensorFault(1, "dropout", 0.3, magnitude=-5e-4)):
            loop = ClosedLoop(model, initial_state="levitating",
                              plant_options=PlantOptions(seed=seed, sensor_faults=(
                                  () if fault is None else (fault,))))
            loop.side.set_target(target)
            loop.run(0.6)
            degraded = fault is not None
            assert bool(loop.side.degraded) is degraded, (seed, loop.side.degraded)
            if degraded:
                assert loop.side.degraded == {"sensors": "S2 excluded"}
            expect = MachineState.READY if ready or not degraded else MachineState.LEVITATING
            assert loop.state is expect, (seed, offset_fraction, fault, loop.events[-3:])
            if expect is MachineState.LEVITATING:
                assert any("ready lost: degraded (S2 excluded) with vibration in zone B" in text
                           for _, text in loop.events), loop.events
