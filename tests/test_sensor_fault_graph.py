"""A failed gap sensor in the node graph (lockstep, real rclpy nodes in one process): the
sensors node isolates it, goes on with the other five, says ``degraded`` in /diagnostics and
the machine state, and the controller stays ready; a repaired sensor is taken back
(``sensors/reset_sensor_faults``) only with the table down."""

from __future__ import annotations

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from amb_controller.supervisor import MachineState
from amb_msgs_py import MACHINE_STATE
from amb_plant_sim.plant import SensorFault
from amb_ros.common import LATCHED_QOS


def _machine_states(g) -> list:
    """Every controller/machine_state message the CNC would see, as {label: value}."""
    seen = []
    g.probe.create_subscription(
        Float64MultiArray, "controller/machine_state",
        lambda m: seen.append(dict(zip(MACHINE_STATE.names, MACHINE_STATE.unpack(m).values))),
        LATCHED_QOS)
    return seen


def _reset_sensors(g) -> Trigger.Response:
    client = g.probe.create_client(Trigger, f"/{g.namespace}/sensors/reset_sensor_faults")
    return g.call(client, Trigger.Request())


def test_a_dropout_is_isolated_and_reported_while_the_table_levitates(ready_graph):
    g = ready_graph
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
    # the CNC reads it in the machine state: ready (zone A) and degraded
    states = _machine_states(g)
    g.run_until(lambda: states and states[-1]["degraded"] == 1.0, 10)
    assert states[-1]["ready"] == 1.0
    # the repaired sensor is not taken back while the table levitates
    answer = _reset_sensors(g)
    assert not answer.success and "land it first" in answer.message, answer.message
    assert g.sensors.health.excluded == (1,)


def test_a_lost_radial_sensor_lands_the_table_through_the_controllers_fault(ready_graph):
    """S5 is the only sensor of d_x: its dropout leaves the pose unobservable; the sensors node
    says so on sensors/health, the controller distrusts its samples (the existing fault path)
    and the actuators drive their landing currents."""
    g = ready_graph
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


def test_a_repaired_sensor_is_taken_back_with_the_table_down(ready_graph):
    """S5 drops out for 0.3 s (then the sensor is repaired): the pose is lost, the table lands
    on the landing currents and a lift-off is refused while the pose is unobservable; with the
    sensor back, the reset of the sensor faults (table in fault, down) puts all six in use
    again, the machine state is no longer degraded, and reset_fault and a lift-off bring the
    table back to ready."""
    g = ready_graph
    states = _machine_states(g)
    t_s = g.plant_node.model.sample_time_s
    k_fault = g.k + 20
    g.plant_node.plant.inject_sensor_fault(SensorFault(4, "dropout", start_s=k_fault * t_s,
                                                       duration_s=0.3, magnitude=-5e-4))
    g.run_until(lambda: g.controller.side.state is MachineState.FAULT, 30)
    g.run_until(lambda: states and states[-1]["degraded"] == 1.0, 10)
    answer = g.trigger("levitate")
    assert not answer.success and "unobservable" in answer.message, answer.message
    g.run_until(lambda: g.k > k_fault + int(0.3 / t_s) + 100, 60)   # repaired meanwhile
    assert g.sensors.health.excluded == (4,)         # excluded for good until the reset
    answer = _reset_sensors(g)
    assert answer.success, answer.message
    g.run_samples(20)
    assert not g.sensors.health.degraded
    g.run_until(lambda: states[-1]["degraded"] == 0.0, 10)
    assert g.controller.side.unobservable is None
    g.run_until(lambda: g.controller.side.supervisor.fault_landed, 60)
    assert g.trigger("reset_fault").success
    assert g.trigger("levitate").success
    g.run_until(lambda: g.controller.side.state is MachineState.READY, 60)
    g.run_until(lambda: states[-1]["ready"] == 1.0, 10)    # the CNC's copy of it
    assert not g.sensors.health.degraded and states[-1]["degraded"] == 0.0


def test_a_second_sensor_fault_that_leaves_the_pose_unobservable_is_reported(ready_graph):
    """S2 fails first (the pose stays observable: a warning), then S5, the only sensor of
    d_x (unobservable: an error). The sensors node logs both and says the second on
    sensors/health, and the controller lands on it. (rclpy refuses a second severity at one
    logging call site: the node's callback raised there and the health was never published.)"""
    g = ready_graph
    t_s = g.plant_node.model.sample_time_s
    k_first = g.k + 20
    g.plant_node.plant.inject_sensor_fault(SensorFault(1, "dropout", start_s=k_first * t_s,
                                                       magnitude=-5e-4))
    g.run_until(lambda: g.sensors.health.excluded == (1,), 30)
    assert g.controller.side.state is MachineState.READY
    k_second = g.k + 20
    g.plant_node.plant.inject_sensor_fault(SensorFault(4, "dropout", start_s=k_second * t_s,
                                                       magnitude=-5e-4))
    g.run_until(lambda: g.controller.side.state is MachineState.FAULT, 30)
    assert not g.sensors.health.observable
    reasons = g.controller.side.supervisor.fault_reasons
    assert any("sensors: pose unobservable" in r and "S5" in r for r in reasons), reasons
