"""A node of the control path restarted while the others run (issue 16, "the same for a node
that is restarted"): in lockstep simulated time waits for it and the new controller takes the
levitating table over where it was; in realtime the actuators' landing currents put the rotor
down meanwhile, and the new controller finds it there: it starts landed (not with a
displacement fault), and a lift-off brings the table back to ready.

Real rclpy nodes in one process (tests/graph_harness.py); the realtime case at niceness -20,
as `amb run --nice -20` runs its nodes, so that other work on a busy 2-core machine does not
stall the paced loop.
"""

from __future__ import annotations

import contextlib
import os

import numpy as np
from graph_harness import Graph

from amb_controller.supervisor import MachineState

NICE = -20


def test_a_controller_restarted_in_lockstep_takes_the_levitating_table_over(rtp1_config,
                                                                            tmp_path):
    g = Graph(rtp1_config, record_dir=tmp_path)
    try:
        g.run_until(lambda: g.controller.side.state is MachineState.READY, 60)
        g.run_samples(200)
        k = g.k
        before = np.array(g.truth.values[-200:])[:, :5]
        g.restart("controller", pause_s=1.0)
        assert g.k <= k + 1, "simulated time went on without the controller"
        g.run_until(lambda: g.controller.side.state is MachineState.READY, 60)
        g.run_samples(400)
        after = np.array(g.truth.values)[np.array(g.truth.seq) > k][:, :5]
        # the new controller holds the rotor as the old one did (a few um of noise)
        assert np.abs(after).max(axis=0)[:3].max() < np.abs(before).max(axis=0)[:3].max() + 5e-6
        assert g.controller.statistics.counters.get("faults", 0) == 0
        assert not g.actuators.landing
        assert g.actuators.statistics.counters.get("landing_currents", 0) == 0, \
            g.actuators.statistics.counters
    finally:
        g.close()


def test_a_controller_restarted_in_realtime_finds_the_rotor_landed(rtp1_config, tmp_path):
    niceness = os.getpriority(os.PRIO_PROCESS, 0)
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, NICE)
    g = Graph(rtp1_config, timing="realtime", record_dir=tmp_path)
    try:
        g.loop.set_periodic(g.plant_node.sample_time_s, g.plant_node.tick)
        g.run_until(lambda: g.controller.side.state is MachineState.READY, 60)
        g.restart("controller", pause_s=3.0)   # the actuators land the rotor meanwhile
        model = g.plant_node.model
        d = model.d_op_m + np.array(g.truth.values[-1][:5]) @ model.A_actuators.T
        assert np.any(d <= model.d_lower_m + 1e-7), "the rotor is not down"
        side = g.controller.side
        g.run_until(lambda: side.sequence.last is not None, 10)
        assert side.state is MachineState.LANDED, side.state
        # realtime: the event record is written in the loop's next idle turn (DeferredWork)
        said = "started landed: the first sample finds the rotor off its operating point"

        def events() -> str:
            return "".join(f.read_text() for f in tmp_path.rglob("events.jsonl"))
        g.run_until(lambda: said in events(), 10)
        assert said in events(), events()[-2000:]
        assert g.controller.statistics.counters.get("faults", 0) == 0
        assert g.trigger("levitate").success
        g.run_until(lambda: side.state in (MachineState.READY, MachineState.FAULT), 60)
        assert side.state is MachineState.READY, side.supervisor.fault_reasons
    finally:
        g.close()
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, 0, niceness)
