"""The node graph in one process, lockstep: levitation, live T_sigma and mode, refusals."""

import numpy as np
import pytest
from graph_harness import Graph

from amb_msgs_py import TRUTH

DZ = TRUTH.index("dz")
STEP_M = 40e-6  # Fig. 9


@pytest.fixture
def graph(rtp1_config):
    g = Graph(rtp1_config)
    try:
        g.run_samples(400)  # 0.2 s: settle at the operating point
        yield g
    finally:
        g.close()


def _dz(graph, since_seq):
    seq = np.array(graph.truth.seq)
    values = graph.truth.array()
    keep = seq >= since_seq
    return seq[keep], values[keep, DZ]


def _rise_time_s(graph, start_seq, sample_time_s):
    seq, dz = _dz(graph, start_seq)
    y = (dz - dz[0]) / STEP_M
    t10 = seq[np.argmax(y >= 0.1)]
    t90 = seq[np.argmax(y >= 0.9)]
    assert y.max() >= 0.9, "step not reached"
    return (t90 - t10) * sample_time_s


def test_graph_levitates_in_lockstep(graph):
    graph.run_samples(1000)
    assert graph.k >= 1400
    seq, dz = _dz(graph, graph.k - 800)
    q = graph.truth.array()[-800:, :5]
    assert np.abs(q[:, :3]).max() < 5e-6, "translations stay within 5 um of the operating point"
    assert np.abs(q[:, 3:]).max() < 1e-5, "tilts stay within 10 urad"
    # Every sample went round the ring exactly once: no gaps in the truth sequence.
    assert np.all(np.diff(graph.truth.seq) == 1)


def test_t_sigma_set_through_parameter_service_changes_step_response(graph):
    ts = graph.plant_node.sample_time_s
    assert graph.set_controller_parameters(reference_shaping=False)[0].successful  # raw steps
    rise = {}
    for t_sigma in (0.004, 0.010):
        result = graph.set_controller_parameters(t_sigma=t_sigma)[0]
        assert result.successful, result.reason
        assert graph.get_controller_parameter("t_sigma") == pytest.approx(t_sigma)
        graph.publish_reference([0, 0, 0, 0, 0])
        graph.run_samples(600)
        start = graph.k
        graph.publish_reference([0, 0, STEP_M, 0, 0])
        graph.run_samples(int(12 * t_sigma / ts) + 200)
        rise[t_sigma] = _rise_time_s(graph, start, ts)
    # The symmetrical optimum scales with T_sigma: 2.5x T_sigma gives a much slower rise.
    assert rise[0.010] > 1.8 * rise[0.004], rise


@pytest.mark.parametrize("via", ["parameter", "service"])
def test_mode_switches_are_bumpless(graph, via):
    excursions = []
    for mode in ("sliding_mode", "decoupled", "cascade"):
        start = graph.k
        if via == "parameter":
            result = graph.set_controller_parameters(mode=mode)[0]
            assert result.successful, result.reason
        else:
            response = graph.trigger(f"set_mode_{mode}")
            assert response.success, response.message
            assert mode in response.message
        graph.run_samples(400)
        assert graph.get_controller_parameter("mode") == mode
        q = graph.truth.array()[np.array(graph.truth.seq) >= start, :3]
        excursions.append(np.abs(q).max())
    # bumpless: within 8 um (8 % of the clearance). The excursion depends on the sample the
    # switch lands on (the parameter or service call is taken between samples): over 20 runs
    # of both variants (2026-12-24) sliding mode 3.3-3.5 um, decoupled 1.65-5.21, cascade
    # 1.18-1.25; the bound was 5 um, which the decoupled switch reached once in ten runs
    assert max(excursions) < 8e-6, excursions


@pytest.mark.parametrize("name, value, why", [
    ("t_sigma", 0.001, "out of range"),  # below T_i + T_F + T_S, the descriptor's minimum
    ("t_sigma", -0.004, ""),
    ("mode", "pid", "expected one of"),
])
def test_invalid_values_are_refused_with_reason_and_change_nothing(graph, name, value, why):
    before = graph.get_controller_parameter(name)
    result = graph.set_controller_parameters(**{name: value})[0]
    assert not result.successful
    assert result.reason and why in result.reason
    graph.run_samples(200)
    assert graph.get_controller_parameter(name) == before
    q = graph.truth.array()[-200:, :3]
    assert np.abs(q).max() < 5e-6


def test_parameters_tell_the_truth(graph):
    """The descriptors show the real bounds and choices; an integer is a double where a double
    is meant."""
    from rcl_interfaces.srv import DescribeParameters

    client = graph.probe.create_client(
        DescribeParameters, f"/{graph.namespace}/controller/describe_parameters")
    described = graph.call(client, DescribeParameters.Request(
        names=["t_sigma", "mode", "workpiece.cog_m"])).descriptors
    t_sigma, mode, cog = described
    # the smallest per-DOF bound T_i + T_F + T_S (dz and the tilts: 1.94 ms); each DOF is
    # checked against its own (2.1 ms for dx, dy) when it is set
    assert t_sigma.floating_point_range[0].from_value == pytest.approx(1.94e-3, rel=0.02)
    assert "one per DOF" in t_sigma.additional_constraints
    assert all(m in mode.additional_constraints for m in ("cascade", "sliding_mode", "decoupled"))
    assert "each element" in cog.additional_constraints
    assert graph.set_controller_parameters(**{"workpiece.mass_kg": 500})[0].successful
    assert graph.get_controller_parameter("workpiece.mass_kg") == 500.0
    assert graph.set_controller_parameters(**{"workpiece.mass_kg": 0})[0].successful


def test_wrong_type_is_refused(graph):
    result = graph.set_controller_parameters(t_sigma="fast")[0]
    assert not result.successful
    assert graph.get_controller_parameter("t_sigma") != "fast"


def test_every_refusal_is_logged_counted_and_in_the_event_log(graph):
    """Refusals by rclpy itself (wrong type, read-only) and by the node's validation alike."""
    import json

    stats = graph.controller.statistics
    before = stats.counters.get("parameter_refused", 0)
    cases = {"t_sigma": "fast", "max_missed_samples": 7, "mode": "pid"}  # type, read-only, value
    for name, value in cases.items():
        assert not graph.set_controller_parameters(**{name: value})[0].successful
    assert stats.counters.get("parameter_refused", 0) == before + len(cases)
    events = [json.loads(line) for line in
              (graph.record_dir / "events.jsonl").read_text().splitlines()]
    refused = [e for e in events if e["event"] == "parameters refused"]
    assert len(refused) == len(cases)
    assert all(e["reason"] for e in refused)
    assert [list(e["parameters"]) for e in refused] == [[name] for name in cases]
    assert [e["parameters"][name] for e, name in zip(refused, cases)] == list(cases.values())


def test_a_refused_workpiece_changes_nothing(graph):
    """Topic and parameters alike: a centre of gravity off the table refuses the whole
    workpiece (all three fields or none)."""
    from std_msgs.msg import Float64MultiArray

    from amb_msgs_py import WORKPIECE
    from amb_ros.common import LATCHED_QOS

    pub = graph.probe.create_publisher(Float64MultiArray, "controller/workpiece", LATCHED_QOS)
    pub.publish(WORKPIECE.serialize(np.array([500.0, 6.0, 0.0, 0.2, 10.0, 10.0, 0.0]), 0, 0, 0))
    counters = graph.controller.statistics.counters
    graph.run_until(lambda: counters.get("workpiece_rejected", 0) >= 1, 30)
    assert graph.get_controller_parameter("workpiece.mass_kg") == 0.0
    assert list(graph.get_controller_parameter("workpiece.cog_m")) == [0.0, 0.0, 0.0]
    result = graph.set_controller_parameters(**{"workpiece.cog_m": [0.0, 2.0, 0.0]})[0]
    assert not result.successful and "cog_limit_m" in result.reason
    result = graph.set_controller_parameters(**{"workpiece.cog_m": [0.0, 6.0, 0.0]})[0]
    assert not result.successful and "cog_m[1]" in result.reason  # each element's range


def test_an_absurd_disturbance_is_refused(graph):
    graph.publish_disturbance([0.0, 0.0, -1e7, 0.0, 0.0])  # no tool pushes 10 MN
    counters = graph.plant_node.statistics.counters
    graph.run_until(lambda: counters.get("disturbance_rejected", 0) >= 1, 30)
    graph.run_samples(200)
    assert np.abs(graph.truth.array()[-200:, :3]).max() < 5e-6
