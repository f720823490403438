"""A failed gap sensor in the node graph (lockstep, real rclpy nodes in one process): the
sensors node isolates it, goes on with the other five, says ``degraded`` in /diagnostics, and
the controller stays ready."""

from __future__ import annotations

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from graph_harness import Graph

from amb_controller.supervisor import MachineState
from amb_plant_sim.plant import SensorFault


@pytest.fixture
def levitating(rtp1_config, tmp_path):
    g = Graph(rtp1_config, initial_state="levitating", record_dir=tmp_path)
    try:
        g.run_until(lambda: g.controller.side.state is MachineState.READY, 60)
        g.run_samples(100)
        yield g
    finally:
        g.close()


def test_a_dropout_is_isolated_and_reported_while_the_table_levitates(levitating):
    g = levitating
    statuses = []
    g.probe.create_subscription(DiagnosticArray, "/diagnostics",
                                lambda m: statuses.extend(m.status), 10)
    t_s = g.plant_node.model.sample_time_s
    k_fault = g.k + 20
    g.plant_node.plant.inject_sensor_fault(SensorFault(1, "dropout", start_s=k_fault * t_s,
                                                       magnitude=-5e-4))
    g.run_until(lambda: g.k > k_fault + 400, 60)
    health = g.sensors.health
    assert health.excluded == (1,) and health.observable
    assert health.reason.startswith("S2 dropout")
    assert g.controller.side.trusted
    assert g.controller.side.state is MachineState.READY    # still ready to machine
    truth = np.array(g.truth.values)
    seq = np.array(g.truth.seq)
    after = truth[seq >= k_fault, :3]
    before = truth[(seq < k_fault) & (seq >= k_fault - 100), :3]
    # the switch-over moves the rotor no more than the noise does (a few um)
    assert np.abs(after).max() < np.abs(before).max() + 3e-6
    name = g.sensors.get_fully_qualified_name()
    g.run_until(lambda: any(s.name == name and s.message.startswith("degraded")
                            for s in statuses), 10)
    status = next(s for s in statuses if s.name == name and s.message.startswith("degraded"))
    values = {kv.key: kv.value for kv in status.values}
    assert values["sensors_excluded"] == "S2" and values["degraded"] == "true"
    assert values["pose_observable"] == "true"


def test_a_lost_radial_sensor_lands_the_table_through_the_controllers_fault(levitating):
    """S5 is the only sensor of d_x: its dropout leaves the pose unobservable; the sensors node
    says so on sensors/health, the controller distrusts its samples (the existing fault path)
    and the actuators drive their landing currents."""
    g = levitating
    t_s = g.plant_node.model.sample_time_s
    k_fault = g.k + 20
    g.plant_node.plant.inject_sensor_fault(SensorFault(4, "dropout", start_s=k_fault * t_s,
                                                       magnitude=-5e-4))
    g.run_until(lambda: g.controller.side.state is MachineState.FAULT, 30)
    assert not g.sensors.health.observable
    assert not g.controller.side.trusted
    reasons = g.controller.side.supervisor.fault_reasons
    assert any("sensors: pose unobservable (S5 excluded)" in r for r in reasons), reasons
    g.run_until(lambda: g.actuators.landing, 30)
    # at the faulty sample or the next (the health message and the position of the same
    # sample may be taken in either order)
    fault_seq = [seq for seq, kind, _ in g.controller.side.input_log if kind == "fault"]
    assert fault_seq and k_fault <= fault_seq[0] <= k_fault + 1, (fault_seq, k_fault)
    g.run_samples(1500)
    truth = np.array(g.truth.values)
    model = g.plant_node.model
    d = model.d_op_m + truth[-50:, :5] @ model.A_actuators.T
    assert np.any(d <= model.d_lower_m + 1e-7)                       # on its bearings
    assert np.abs(truth[-50:, 5:10] @ model.A_actuators.T).max() < 1e-4   # and still
