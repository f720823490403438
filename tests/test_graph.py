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
    assert max(excursions) < 5e-6, excursions


@pytest.mark.parametrize("name, value, why", [
    ("t_sigma", 0.001, "below"),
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


def test_wrong_type_is_refused(graph):
    result = graph.set_controller_parameters(t_sigma="fast")[0]
    assert not result.successful
    assert graph.get_controller_parameter("t_sigma") != "fast"
