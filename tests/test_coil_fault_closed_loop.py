"""A failed coil pair in the offline closed loop (`ClosedLoop`, full plant, sensor noise): the
most loaded supporting pair of RTP1 with its heaviest workpiece open, and the only centering
pair of x; the same as `amb sim --coil-fault`, over several noise seeds."""

from __future__ import annotations

import numpy as np
import pytest

from amb_controller.supervisor import MachineState
from amb_loop.closed_loop import ClosedLoop
from amb_model import load_table
from amb_model.configs import config_path
from amb_plant_sim.plant import CoilFault, PlantOptions

T_FAULT_S = 0.3


@pytest.fixture(scope="module")
def heaviest():
    model = load_table(config_path("rtp1"))
    return model.with_payload(model.max_payload_kg, (0.0, 0.0, 0.15), (60.0, 60.0, 0.0))


def _run(model, seed, faults=(), duration_s=0.6, **kwargs):
    loop = ClosedLoop(model, plant_options=PlantOptions(seed=seed, coil_faults=faults),
                      initial_state="levitating", **kwargs)
    loop.run(duration_s)
    return loop, loop.record()


@pytest.mark.parametrize("seed", range(10))
def test_an_open_supporting_pair_under_the_heaviest_workpiece_keeps_it_ready(heaviest, seed):
    """M5 carries the largest share of the 1000 kg: open from 0.3 s (after ready), found within
    the 4 samples of the residual, the other nine hold it, still ready at the end; the
    switch-over moves it less than 10 um / 40 urad against the same run without the fault."""
    loop, rec = _run(heaviest, seed, (CoilFault(4, "open", T_FAULT_S),))
    _, ref = _run(heaviest, seed)
    k0 = round(T_FAULT_S / heaviest.sample_time_s)
    found = [t for t, e in loop.events if e.startswith("actuators: M5 open circuit")]
    assert found and 0.0 < found[0] - T_FAULT_S <= 5e-3, loop.events
    assert loop.side.failed_pairs == (4,) and loop.state is MachineState.READY
    diff = np.abs(rec.q[k0:] - ref.q[k0:]).max(axis=0)
    assert diff[:3].max() < 10e-6 and diff[3:].max() < 40e-6, diff
    assert not rec.contact[k0:].any()


@pytest.mark.parametrize("seed", range(3))
def test_the_only_centering_pair_of_x_lost_lands_controlled(heaviest, seed):
    """M9 open: d_x is no longer controllable; the controller lands (its own controlled path,
    not the landing currents), and the rotor comes to rest on its lower bearings."""
    loop, rec = _run(heaviest, seed, (CoilFault(8, "open", T_FAULT_S),), duration_s=2.0)
    assert loop.state is MachineState.FAULT and loop.side.trusted
    assert any("d_x no longer controllable" in r for r in loop.side.supervisor.fault_reasons)
    assert not loop.actuators.landing_active
    model = heaviest
    d = model.d_op_m + rec.q[-50:] @ np.array(model.A_actuators).T
    assert np.all(d[:, :8] <= model.d_lower_m[:8] + 1e-7)            # on the lower bearings
    assert np.abs(rec.dq[-50:]).max() < 1e-4                         # and still


@pytest.mark.parametrize("seed", range(3))
def test_landing_currents_after_a_coil_failure_leave_the_pair_out(heaviest, seed):
    """Open M5, then the sensors fall silent: the open-loop landing currents are allocated over
    the other nine (M5 gets 0 A) and every touch stays under their bound, none on an upper
    bearing."""
    loop = ClosedLoop(heaviest, plant_options=PlantOptions(
        seed=seed, coil_faults=(CoilFault(4, "open", T_FAULT_S),)), initial_state="levitating",
        measure_touchdown=True)
    loop.run(0.5)
    loop.sensor_silent = True
    loop.run(1.0)
    assert loop.actuators.landing_active
    landing = loop.actuators.landing
    assert landing.failed_pairs == (4,) and landing.currents_a[4] == 0.0
    touches = [text for _, text in loop.events if text.startswith("touch")]
    speeds = [float(text.split(" at ")[1].split()[0]) * 1e-3 for text in touches]
    assert speeds and max(speeds) < landing.touchdown_bound_m_s(), touches
    assert not any(" upper " in text for text in touches), touches


@pytest.mark.parametrize("seed", range(3))
def test_late_references_are_no_coil_fault_where_the_table_says_which_acted(seed):
    """Realtime: 30 % of the references (random) come after the table's next period began, and
    the table holds the one before a period longer. Told which reference drove the coils over
    each period (a board's `ref_seq`, `ClosedLoop.report_applied`), the residual finds no pair
    failed and the table still levitates after 1 s (the vibration then keeps it from ready);
    assuming the nominal delay, it finds a healthy pair
    failed: why the board reports it (without, the graph widens the residual in realtime,
    `coil_fault_realtime_spread_samples`)."""
    model = load_table(config_path("rtp1"))
    for report, found in ((True, False), (False, True)):
        loop = ClosedLoop(model, plant_options=PlantOptions(seed=seed),
                          initial_state="levitating")
        late = np.random.default_rng(seed).random(round(1.0 / model.sample_time_s) + 1) < 0.3
        loop.late_reference = late.__getitem__
        loop.report_applied = report
        loop.run(1.0)
        assert bool(loop.side.failed_pairs) == found, (report, loop.events)
        if report:
            assert loop.state in (MachineState.LEVITATING, MachineState.READY), loop.events
