"""The graph and the offline loop are one loop: a scenario run through the composed node graph in
lockstep (noise on, seed 0) and replayed offline on `amb_loop.ClosedLoop` from the graph's own
input logs gives the same pose, command and current references sample for sample.

The graph's inputs arrive at samples that wall timing decides (service calls, topics); each
composition logs the sample at which an input took effect (`ControllerSide.input_log`, the plant
node's `input_log`), and the offline run takes them at the same samples. Scenario: lift-off
through the levitate service, a shaped 20 um step in d_z, a drilling pass (Fig. 14's force
model, published every 10 samples), back to the operating point, then a tool crash that trips the displacement fault and
ends in the controlled fault landing.
"""

import numpy as np
import pytest
from graph_harness import Graph, Recording
from std_msgs.msg import Float64MultiArray

from amb_loop.closed_loop import ClosedLoop
from amb_loop.operation import crash_force_n
from amb_msgs_py import COMMAND, CURRENT_REF
from amb_plant_sim.drilling import DrillingProcess, drilling_force_q
from amb_plant_sim.plant import PlantOptions
from amb_ros.common import CONTROL_QOS
from amb_ros.executor import FastPathGroup


def _first_per_seq(rec: Recording) -> dict[int, np.ndarray]:
    out = {}
    for seq, values in zip(rec.seq, rec.values):
        out.setdefault(seq, values)
    return out


@pytest.fixture
def graph_run(rtp1_config, tmp_path):
    g = Graph(rtp1_config, initial_state="landed", record_dir=tmp_path)
    try:
        commands, currents = Recording(), Recording()
        group = FastPathGroup()
        for topic, layout, rec in (("controller/command", COMMAND, commands),
                                   ("actuators/current_ref", CURRENT_REF, currents)):
            g.probe.create_subscription(Float64MultiArray, topic,
                                        lambda m, lay=layout, r=rec: g._record(r, lay, m),
                                        CONTROL_QOS, callback_group=group, raw=True)
        side = g.controller.side
        initial = (side.settings, side.supervisor.settings)
        g.run_samples(40)
        assert g.trigger("levitate").success
        g.run_until(lambda: side.state.value == "ready", 60)
        g.publish_reference([0.0, 0.0, 20e-6, 0.0, 0.0])
        g.run_samples(400)
        drill = DrillingProcess(hole_position_m=(0.3, 0.1, 0.25), start_s=0.0, entry_s=0.05)
        t0 = g.k * g.plant_node.sample_time_s
        for _ in range(30):
            t = g.k * g.plant_node.sample_time_s - t0
            g.publish_disturbance(drilling_force_q(drill, np.array([t]))[0])
            g.run_samples(10)
        g.publish_disturbance([0.0] * 5)
        g.publish_reference([0.0] * 5)
        g.run_samples(400)
        # a crash: displacement trip (the force of `run_fault`'s case, (22) for the running
        # d_z T_sigma: at the default tuning beyond the coils, a drop onto the bearings)
        crash = crash_force_n(side.model, side.settings.t_sigma[2],
                              side.supervisor.settings.trip_clearance_fraction)
        g.publish_disturbance([0.0, 0.0, -crash, 0.0, 0.0])
        g.run_until(lambda: side.supervisor.fault_landed, 60)
        g.publish_disturbance([0.0] * 5)
        g.run_samples(100)
        end = g.k - 1      # the last sample whose whole cycle the recordings hold
        yield g, initial, commands, currents, end
    finally:
        g.close()


def test_graph_and_offline_loop_agree_sample_for_sample(graph_run):
    g, (settings, supervision), commands, currents, end = graph_run
    side = g.controller.side
    loop = ClosedLoop(side.model, plant_options=PlantOptions(seed=0), controller_settings=settings,
                      supervisor_settings=supervision, initial_state="landed",
                      max_missed_samples=side.max_missed_samples)
    for seq, kind, value in side.input_log:
        loop.schedule(seq, kind, value)
    disturbance = {k: f for k, kind, f in g.plant_node.input_log if kind == "disturbance"}
    f_dist = np.zeros(5)
    while loop.k <= end:
        f_dist = disturbance.get(loop.k, f_dist)
        loop.step(f_dist)
    record = loop.record()

    kinds = [kind for _, kind, _ in side.input_log]
    assert kinds == ["request", "target", "target"]
    states = set(record.states_named())
    assert {"lifting", "levitating", "ready", "fault"} <= states
    assert any("displacement dz" in r for r in side.supervisor.fault_reasons)
    assert len(disturbance) == 33

    truth = _first_per_seq(g.truth)
    command = _first_per_seq(commands)
    current = _first_per_seq(currents)
    seqs = [k for k in range(1, end + 1) if k in truth and k in command and k in current]
    assert len(seqs) > 0.99 * end          # lossless recording of the whole run
    q_graph = np.array([truth[k][:5] for k in seqs])
    np.testing.assert_allclose(q_graph, record.q[seqs], rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.array([command[k][:5] for k in seqs]), record.f_q[seqs],
                               rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(np.array([current[k] for k in seqs]), record.i_ref[seqs],
                               rtol=1e-12, atol=1e-12)
    # the landing-currents flag never went up: the crash landing was the controlled one
    assert not any(command[k][5] for k in seqs)
