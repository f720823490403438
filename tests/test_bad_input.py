"""Bad input gets a clear answer and loses nothing (property-based, real nodes, lockstep).

Random malformed arrays at every subscription, random values at every live parameter, random
references: every node keeps running (the plant keeps integrating, no callback raises), and where
the input was the controller's reference the rotor stays levitated.
"""

import array

import numpy as np
import pytest
from graph_harness import Graph
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, MultiArrayLayout

from amb_controller.node import NODE_PARAMETERS
from amb_controller.parameters import CONTROLLER_PARAMETERS
from amb_msgs_py import ALL_LAYOUTS
from amb_ros.common import CONTROL_QOS, LATCHED_QOS

SUBSCRIBED = {  # topic -> (QoS, layout label it expects)
    "plant_sim/gaps": CONTROL_QOS, "sensors/position": CONTROL_QOS,
    "controller/command": CONTROL_QOS, "actuators/current_ref": CONTROL_QOS,
    "controller/reference": CONTROL_QOS, "plant_sim/disturbance": CONTROL_QOS,
    "controller/excitation": CONTROL_QOS,
    "controller/workpiece": LATCHED_QOS, "plant_sim/workpiece": LATCHED_QOS,
    "controller/machine_state": LATCHED_QOS,
}
LABELS = [layout.label for layout in ALL_LAYOUTS]
SIZES = {layout.label: layout.size + 3 for layout in ALL_LAYOUTS}
SETTINGS = settings(max_examples=25, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
# The graph is shared by the examples of a test on purpose: one long-running graph takes them all.


@pytest.fixture
def graph(rtp1_config):
    g = Graph(rtp1_config)
    g.publishers = {topic: g.probe.create_publisher(Float64MultiArray, topic, qos)
                    for topic, qos in SUBSCRIBED.items()}
    g.set_client = g.probe.create_client(SetParameters,
                                         f"/{g.namespace}/controller/set_parameters")
    try:
        g.run_samples(500)
        yield g
    finally:
        g.close()


@st.composite
def malformed(draw):
    """A Float64MultiArray that no topic's layout accepts: wrong length, wrong label or
    non-finite values (never all three right)."""
    label = draw(st.one_of(st.sampled_from(LABELS), st.text(max_size=30)))
    n = draw(st.integers(0, 40))
    values = draw(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64),
                           min_size=n, max_size=n))
    dims = draw(st.sampled_from(["one", "none", "two"]))
    valid = (label in SIZES and n == SIZES[label] and dims == "one"
             and np.isfinite(values).all() and n > 0 and values[0] >= 0
             and float(values[0]).is_integer())
    if valid:  # make it invalid in one of the three ways
        values[-1] = float("nan")
    layout = MultiArrayLayout(dim={
        "one": [MultiArrayDimension(label=label, size=n, stride=n)], "none": [],
        "two": [MultiArrayDimension(label=label, size=n, stride=n)] * 2}[dims])
    return Float64MultiArray(layout=layout, data=array.array("d", values))


@SETTINGS
@given(topic=st.sampled_from(sorted(SUBSCRIBED)), msg=malformed())
def test_malformed_messages_are_dropped_and_nothing_is_lost(graph, topic, msg):
    k = graph.k
    graph.publishers[topic].publish(msg)
    graph.run_samples(20)
    assert graph.k >= k + 20, "the graph keeps running"
    assert graph.loop.callback_errors == 0, "no exception escaped a callback"
    q = graph.truth.array()[-10:, :5]
    assert np.abs(q[:, :3]).max() < 5e-6, "the last safe output stayed in force"
    assert graph.controller.side.supervisor.state.value in ("levitating", "ready")


VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6), st.booleans(),
    st.text(max_size=12), st.lists(st.floats(-1.0, 1.0), max_size=6),
    st.sampled_from(["cascade", "sliding_mode", "decoupled", "sign", "direct", "linear"]))
LIVE = [s.name for s in CONTROLLER_PARAMETERS + NODE_PARAMETERS if not s.read_only]


def _parameter_msg(name, value) -> ParameterMsg:
    return Parameter(name, value=value).to_parameter_msg()


@SETTINGS
@given(name=st.sampled_from(LIVE), value=VALUES)
def test_random_parameter_values_are_answered_and_the_nodes_survive(graph, name, value):
    before = graph.get_controller_parameter(name)
    try:
        msg = _parameter_msg(name, value)
    except (TypeError, ValueError):
        return  # not expressible as a ROS parameter at all
    result = graph.call(graph.set_client, SetParameters.Request(parameters=[msg])).results[0]
    if not result.successful:
        assert result.reason, "a refusal says why"
        assert graph.get_controller_parameter(name) == before, "a refusal changes nothing"
    k = graph.k
    graph.run_samples(20)
    assert graph.k >= k + 20 and graph.loop.callback_errors == 0
    if result.successful:  # put it back for the next example
        graph.call(graph.set_client, SetParameters.Request(
            parameters=[_parameter_msg(name, before)]))


@SETTINGS
@given(target=st.lists(st.floats(-2e-4, 2e-4), min_size=5, max_size=5)
       | st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=5, max_size=5))
def test_random_references_keep_the_rotor_levitated(graph, target):
    graph.publish_reference(target)
    graph.run_samples(60)
    assert graph.loop.callback_errors == 0
    sup = graph.controller.side.supervisor
    assert sup.state.value in ("levitating", "ready"), sup.fault_reasons
    clearance = graph.plant_node.model.clearance_q_m
    q = graph.truth.array()[-60:, :5]
    assert np.all(np.abs(q) < 0.67 * clearance), "never near the safety bearings"
