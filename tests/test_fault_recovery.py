"""After a fault the table can be reset and lifted off again: the largest disturbance the plant
accepts (just under `max_disturbance_fraction` x the force limit) held on each DOF trips the
table; the fault landing finishes, `reset_fault` is accepted and the next lift-off reaches ready.
On the one closed loop (`amb_loop.ClosedLoop`), full plant with noise, both tables."""

import numpy as np
import pytest

from amb_controller.supervisor import MachineState
from amb_loop.closed_loop import ClosedLoop
from amb_model import load_table
from amb_model.configs import config_path

PUSH = 1.9  # x the DOF's force limit (plant_sim refuses more than 2)


@pytest.mark.parametrize("name", ["rtp1", "rtp2"])
@pytest.mark.parametrize("axis", [0, 2, 3])
def test_a_crash_lands_resets_and_lifts_off_again(name, axis):
    model = load_table(config_path(name))
    loop = ClosedLoop(model, initial_state="levitating")
    loop.run(0.2)
    crash = np.zeros(5)
    crash[axis] = -PUSH * model.force_limit_q[axis]
    loop.run(0.5, force=lambda t: crash)
    sup = loop.side.supervisor
    assert loop.state is MachineState.FAULT
    loop.run(5.0, until=lambda lp: sup.fault_landed)
    assert sup.fault_landed, sup.fault_reasons
    ok, message = loop.request("reset_fault")
    assert ok, message
    loop.run(0.05)
    assert loop.state is MachineState.LANDED
    assert loop.request("levitate")[0]
    loop.run(3.0, until=lambda lp: lp.state in (MachineState.READY, MachineState.FAULT))
    assert loop.state is MachineState.READY, sup.fault_reasons
