"""A failed coil pair in the node graph (lockstep, real rclpy nodes in one process): the
actuators find it from the measured currents (``plant_sim/currents``), leave it out of the
allocation, say so on the latched ``actuators/health`` and in /diagnostics; the table stays
ready where the other nine hold it, and lands (controlled) where they cannot."""

from __future__ import annotations

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import Float64MultiArray

from amb_controller.supervisor import MachineState
from amb_msgs_py import COIL_HEALTH, MACHINE_STATE, MACHINE_STATES
from amb_plant_sim.plant import CoilFault
from amb_ros.common import LATCHED_QOS


def test_an_open_supporting_pair_is_left_out_and_the_table_stays_ready(ready_graph):
    g = ready_graph
    statuses, health, machine = [], [], []
    g.probe.create_subscription(DiagnosticArray, "/diagnostics",
                                lambda m: statuses.extend(m.status), 10)
    g.probe.create_subscription(Float64MultiArray, "actuators/health",
                                lambda m: health.append(COIL_HEALTH.unpack(m).values.copy()),
                                LATCHED_QOS)
    g.probe.create_subscription(Float64MultiArray, "controller/machine_state",
                                lambda m: machine.append(MACHINE_STATE.unpack(m).values.copy()),
                                LATCHED_QOS)
    t_s = g.plant_node.model.sample_time_s
    k_fault = g.k + 20
    g.plant_node.plant.inject_coil_fault(CoilFault(4, "open", start_s=k_fault * t_s))
    g.run_until(lambda: g.k > k_fault + 400, 60)
    coil = g.actuators.coil_health
    assert coil.failed == ((4, "open"),) and coil.levitation_possible
    assert coil.seq is not None and k_fault < coil.seq <= k_fault + 20     # within 10 ms
    assert g.controller.side.failed_pairs == (4,)
    assert g.controller.side.state is MachineState.READY                  # still ready
    truth = np.array(g.truth.values)
    seq = np.array(g.truth.seq)
    after = truth[seq >= k_fault, :3]
    assert np.abs(after).max() < 10e-6          # the switch-over: a few um (README figures)
    g.run_until(lambda: health and health[-1][4] == 1.0, 10)
    last = health[-1]
    assert last[COIL_HEALTH.index("levitation_possible")] == 1.0
    assert last[COIL_HEALTH.index("degraded")] == 1.0
    # what the CNC reads: still ready, degraded
    g.run_until(lambda: machine and machine[-1][MACHINE_STATE.index("degraded")] == 1.0, 10)
    assert MACHINE_STATES[int(machine[-1][0])] == "ready"
    assert machine[-1][MACHINE_STATE.index("ready")] == 1.0
    name = g.actuators.get_fully_qualified_name()
    g.run_until(lambda: any(s.name == name and s.message.startswith("degraded")
                            for s in statuses), 10)
    status = next(s for s in statuses if s.name == name and s.message.startswith("degraded"))
    values = {kv.key: kv.value for kv in status.values}
    assert values["coils_failed"] == "M5:open" and values["levitation_possible"] == "true"


def test_the_only_centering_pair_of_an_axis_lost_lands_the_table_controlled(ready_graph):
    """M9 is the only pair along x: with it open, d_x cannot be controlled; the actuators say
    so, the controller faults with a controlled landing (its estimate is good)."""
    g = ready_graph
    t_s = g.plant_node.model.sample_time_s
    k_fault = g.k + 20
    g.plant_node.plant.inject_coil_fault(CoilFault(8, "open", start_s=k_fault * t_s))
    g.run_until(lambda: g.controller.side.state is MachineState.FAULT, 30)
    assert not g.actuators.coil_health.levitation_possible
    assert g.actuators.coil_health.uncontrollable == ("d_x",)
    reasons = g.controller.side.supervisor.fault_reasons
    assert any("actuators: M9 open" in r for r in reasons), reasons
    assert g.controller.side.trusted            # a controlled landing, not the landing currents
    g.run_samples(3000)
    assert not g.actuators.landing
    truth = np.array(g.truth.values)
    model = g.plant_node.model
    d = model.d_op_m + truth[-50:, :5] @ model.A_actuators.T
    assert np.any(d <= model.d_lower_m + 1e-7)                       # on its bearings
    assert np.abs(truth[-50:, 5:10] @ model.A_actuators.T).max() < 1e-4   # and still


def test_a_second_coil_fault_that_the_others_cannot_carry_lands_the_table(ready_graph):
    """M5 opens first (the other nine hold the table: a warning), then M9, the only pair along
    x (an error). The actuators log both and land the table on the second. (rclpy refuses a
    second severity at one logging call site: the node's callback raised there and the second
    failure was never reported.)"""
    g = ready_graph
    t_s = g.plant_node.model.sample_time_s
    k_first = g.k + 20
    g.plant_node.plant.inject_coil_fault(CoilFault(4, "open", start_s=k_first * t_s))
    g.run_until(lambda: g.controller.side.failed_pairs == (4,), 30)
    assert g.controller.side.state is MachineState.READY
    k_second = g.k + 20
    g.plant_node.plant.inject_coil_fault(CoilFault(8, "open", start_s=k_second * t_s))
    g.run_until(lambda: g.controller.side.state is MachineState.FAULT, 30)
    assert not g.actuators.coil_health.levitation_possible
    reasons = g.controller.side.supervisor.fault_reasons
    assert any("M9 open" in r for r in reasons), reasons
