"""What ``ros2 topic echo`` sees of a running graph (ros2cli does not install here:
tests/ros2cli_echo.py does what its Jazzy echo verb does, in a process of its own)."""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from graph_harness import Graph

from amb_msgs_py import STATE
from amb_ros.common import flush_subnormals

ECHO = Path(__file__).with_name("ros2cli_echo.py")


def _at_table_rate(graph: Graph, done):
    """`done`, evaluated once per pass of the lockstep loop, which it holds to the table's 2 kHz
    (the rate the publishers' 1000 messages of history are sized for, 0.5 s; lockstep alone
    runs at several kHz, where that history is 0.2 s and an echo process the suite's load held
    up for longer reported lost messages)."""
    start_k, start, t_s = graph.k, time.monotonic(), graph.plant_node.sample_time_s

    def until() -> bool:
        ahead = (graph.k - start_k) * t_s - (time.monotonic() - start)
        if ahead > 0:
            time.sleep(ahead)
        return done()
    return until


def _echo(graph: Graph, topic: str, *args: str) -> dict:
    """Run the echo emulation as a process while the graph runs at the table's rate; its JSON
    summary."""
    proc = subprocess.Popen([sys.executable, str(ECHO), f"/{graph.namespace}/{topic}", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        graph.run_until(_at_table_rate(graph, lambda: proc.poll() is not None), 120)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return json.loads(out.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def graph(rtp1_config):
    g = Graph(rtp1_config)
    try:
        g.run_samples(200)
        yield g
    finally:
        g.close()


@pytest.mark.parametrize("topic", ["sensors/position", "controller/command", "controller/state"])
def test_default_echo_reads_without_loss(graph, topic):
    """Echo's defaults (sensor_data, made reliable because every publisher is): it matches,
    prints, and reports no lost message; it prints fewer than are published (its own queue of
    5 keeps the newest), which is not a loss report."""
    result = _echo(graph, topic, "--seconds", "3")
    assert result["reliability"] == "RELIABLE" and result["durability"] == "VOLATILE"
    assert result["printed"] > 0, result
    assert result["lost"] == 0 and result["lost_reports"] == 0, result


@pytest.mark.parametrize("topic", ["actuators/current_ref", "controller/machine_state"])
def test_echo_once_prints_a_message(graph, topic):
    result = _echo(graph, topic, "--once", "--seconds", "60")
    assert result["printed"] == 1 and result["first_seq"] is not None, result
    if topic == "controller/machine_state":  # latched: echo asks for transient local
        assert result["durability"] == "TRANSIENT_LOCAL"


def test_subnormal_values_are_flushed():
    values = np.array([1e-322, -1e-322, 5e-324, 2.3e-308, -3.0, 0.0])
    assert list(flush_subnormals(values)) == [0.0, 0.0, 0.0, 2.3e-308, -3.0, 0.0]


def test_a_decayed_reference_reads_zero_in_controller_state(rtp1_config):
    """A reference step and back: the prefilter's state decays by a constant factor per
    sample and would stay at a subnormal (about 4e-323 at T_sigma = 2.5 ms) for ever."""
    g = Graph(rtp1_config)
    try:
        assert g.set_controller_parameters(t_sigma=0.0025)[0].successful
        g.run_samples(200)
        g.publish_reference([0, 0, 20e-6, 0, 0])
        g.run_samples(1000)
        g.publish_reference([0, 0, 0, 0, 0])
        start = len(g.state.seq)
        g.run_samples(16000, timeout_s=300)
        values = g.state.array()[start:]
        tiny = (values != 0) & (np.abs(values) < np.finfo(float).tiny)
        assert not tiny.any(), f"subnormal values in {np.array(STATE.names)[tiny.any(axis=0)]}"
        assert values[-1, STATE.index("ref_dz")] == 0.0
    finally:
        g.close()

