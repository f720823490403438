"""`amb commission --graph` (issue 12, part 4) against real nodes in this process (lockstep, the
full plant with noise): the excitation input of the controller (controller/excitation) and its
refusals, its exact offline replay, and the whole procedure on a simulated table whose force
law is 3 % above the config's and which gets a workpiece nobody announced."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import rclpy
from graph_harness import Graph
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray

from amb_analysis.commission import ZONES, real_table, write_outputs
from amb_analysis.commission_graph import (
    CommissionSession,
    commission_graph,
    graph_sensitivity,
    sensitivity_excitation,
)
from amb_analysis.offline import AXES
from amb_bringup.run import NODE_MODULES, RunOptions, node_class, node_overrides
from amb_controller.composition import (
    EXCITATION_AHEAD_SAMPLES,
    EXCITATION_HOLD_SAMPLES,
    ControllerSide,
    ExcitationError,
)
from amb_controller.supervisor import MachineState
from amb_loop.closed_loop import ClosedLoop
from amb_loop.sim import load_model
from amb_model.config import load_parameters
from amb_model.configs import config_path
from amb_msgs_py import DISTURBANCE, EXCITATION
from amb_plant_sim.plant import PlantOptions
from amb_ros.common import CONTROL_QOS

GAIN = 1.03
WORKPIECE = (900.0, (0.05, -0.03, 0.15))
MODEL = load_model("rtp1")
EMPTY = real_table("rtp1", GAIN)
LIMITS = {"A": 3.0, "B": 4.0, "C": 5.0, "D": np.inf}


# -- the composition: what the controller takes ---------------------------------------------------
def _levitating_side(**options) -> ControllerSide:
    side = ControllerSide(MODEL, initial_state="levitating", **options)
    side.step(0, np.zeros(5), np.zeros(5))
    return side


def test_excitation_refusals_say_why_and_change_nothing():
    side = _levitating_side()
    with pytest.raises(ExcitationError, match="commissioning is off"):
        side.set_excitation(np.zeros(5))
    side.set_commissioning(True)
    limit = 0.2 * np.asarray(MODEL.force_limit_q)
    too_large = np.zeros(5)
    too_large[3] = 1.01 * limit[3]
    with pytest.raises(ExcitationError, match="phi_x .* beyond max_excitation_fraction 0.2"):
        side.set_excitation(too_large)
    with pytest.raises(ExcitationError, match="5 finite values"):
        side.set_excitation([0.0, 0.0, np.nan, 0.0, 0.0])
    with pytest.raises(ExcitationError, match="5 finite values"):
        side.set_excitation(np.zeros(4))
    landed = ControllerSide(MODEL, initial_state="landed", commissioning=True)
    landed.step(0, np.zeros(5), np.zeros(5))
    with pytest.raises(ExcitationError, match="the table is landed"):
        landed.set_excitation(np.ones(5))
    # nothing was taken: the next sample's command is the one without excitation
    reference = _levitating_side()
    for k in range(1, 4):
        q = np.full(5, 1e-6 * k)
        np.testing.assert_array_equal(side.step(k, q, np.zeros(5)).command,
                                      reference.step(k, q, np.zeros(5)).command)
    assert [kind for _, kind, _ in side.input_log] == ["commissioning"]
    with pytest.raises(ValueError, match="max_excitation_fraction"):
        ControllerSide(MODEL, max_excitation_fraction=0.8)


@pytest.mark.parametrize("seed", range(5))
def test_an_excitation_adds_to_the_output_for_the_hold_and_no_longer(seed):
    """The excitation is the difference to the same side without it, exactly, from the next
    sample for EXCITATION_HOLD_SAMPLES samples; then (silence) nothing; switching commissioning
    off ends it at once."""
    rng = np.random.default_rng(seed)
    side, reference = _levitating_side(commissioning=True), _levitating_side()
    limit = 0.2 * np.asarray(MODEL.force_limit_q)
    force = rng.uniform(-1.0, 1.0, 5) * limit
    side.set_excitation(force)
    n = EXCITATION_HOLD_SAMPLES + 3
    for k in range(1, n + 1):
        q = rng.normal(0.0, 1e-7, 5)  # the same pose for both: only the output differs
        diff = side.step(k, q, np.zeros(5)).command - reference.step(k, q, np.zeros(5)).command
        expected = force if k <= EXCITATION_HOLD_SAMPLES else np.zeros(5)
        np.testing.assert_allclose(diff, expected, rtol=1e-9, atol=1e-9 * limit.max())
    side.set_excitation(force)
    side.set_commissioning(False)
    q = np.zeros(5)
    np.testing.assert_allclose(side.step(n + 1, q, q).command,
                               reference.step(n + 1, q, q).command, rtol=0, atol=1e-6)


def test_an_excitation_named_for_a_later_sample_acts_then_and_is_logged_there():
    """Sent ahead (what a tool in another process does), it waits for its sample; one for a
    sample already passed acts at the next; more than EXCITATION_AHEAD_SAMPLES ahead is refused."""
    side, reference = _levitating_side(commissioning=True), _levitating_side()
    force = 0.05 * np.asarray(MODEL.force_limit_q)
    side.set_excitation(force, seq=3)
    side.set_excitation(2 * force, seq=0)            # passed: the next sample (1)
    with pytest.raises(ExcitationError, match="more than 100 samples"):
        side.set_excitation(force, seq=1 + EXCITATION_AHEAD_SAMPLES + 1)
    diffs = []
    for k in range(1, 9):
        q = np.zeros(5)
        diffs.append(side.step(k, q, q).command - reference.step(k, q, q).command)
    atol = 1e-9 * force.max()
    for k, diff in enumerate(diffs, start=1):
        expected = 2 * force if k < 3 else force if k < 3 + EXCITATION_HOLD_SAMPLES else 0 * force
        np.testing.assert_allclose(diff, expected, rtol=1e-9, atol=atol, err_msg=str(k))
    assert [(k, kind) for k, kind, _ in side.input_log] == [(1, "excitation"), (3, "excitation")]


# -- the node: topic, refusals, replay -----------------------------------------------------------
def test_the_controller_node_refuses_excitations_it_must_not_take(ready_graph):
    """Not commissioning, bad layout, too large, not levitating: dropped and counted; accepted
    while commissioning and levitating."""
    g = ready_graph
    pub = g.probe.create_publisher(Float64MultiArray, "controller/excitation", CONTROL_QOS)
    counters = g.controller.statistics.counters
    small = 0.01 * np.asarray(MODEL.force_limit_q)

    def refused_after(msg, n):
        pub.publish(msg)
        g.run_until(lambda: counters.get("excitation_rejected", 0) >= n, 30)

    refused_after(EXCITATION.pack(small, g.k, 0.0, 0.0), 1)            # commissioning off
    assert g.set_controller_parameters(commissioning=True)[0].successful
    refused_after(DISTURBANCE.pack(small, g.k, 0.0, 0.0), 2)           # another topic's layout
    refused_after(EXCITATION.pack(0.3 * np.asarray(MODEL.force_limit_q), g.k, 0.0, 0.0), 3)
    assert not any(kind == "excitation" for _, kind, _ in g.controller.side.input_log)
    pub.publish(EXCITATION.pack(small, g.k, 0.0, 0.0))
    g.run_until(lambda: any(kind == "excitation" for _, kind, _ in g.controller.side.input_log))
    assert counters.get("excitation_rejected", 0) == 3
    assert g.trigger("land").success
    g.run_until(lambda: g.controller.side.state is MachineState.LANDED, 60)
    refused_after(EXCITATION.pack(small, g.k, 0.0, 0.0), 4)            # not levitating
    result = g.set_controller_parameters(max_excitation_fraction=0.1)[0]
    assert not result.successful                                       # read-only


def test_an_excited_graph_run_replays_offline_sample_for_sample(rtp1_config, tmp_path):
    """The excitation is in the controller's input log at the sample it acted: the offline loop
    given the log reproduces the graph's commands exactly."""
    g = Graph(rtp1_config, initial_state="landed", record_dir=tmp_path)
    session = CommissionSession(g.context, g.namespace, nodes=g.nodes)
    try:
        session.lift(0.05)
        rng = np.random.default_rng(3)
        excitation = rng.uniform(-0.05, 0.05, (400, 5)) * np.asarray(MODEL.force_limit_q)
        q_graph, f_graph = session.record(0, excitation)
        seqs = np.arange(session._k0, session._k0 + 400)
        side = g.controller.side
        settings, supervision = side.settings, side.supervisor.settings
        log = list(side.input_log)
    finally:
        session.close()
        g.close()
    loop = ClosedLoop(side.model, plant_options=PlantOptions(seed=0), controller_settings=settings,
                      supervisor_settings=supervision, initial_state="landed",
                      max_missed_samples=side.max_missed_samples)
    for seq, kind, value in log:
        loop.schedule(seq, kind, value)
    while loop.k <= seqs[-1]:
        loop.step()
    record = loop.record()
    assert sum(kind == "excitation" for _, kind, _ in log) == 400
    np.testing.assert_allclose(f_graph, record.f_q[seqs], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(q_graph, record.q_meas[seqs], rtol=0, atol=1e-15)


# -- the whole procedure -------------------------------------------------------------------------
class _RealGraph:
    """The four nodes; the plant is the real table (force-law gain GAIN), `args` the context's
    (the table config and, for the check, the written file)."""

    def __init__(self, args, tmp_path, initial_state="levitating", seed=0):
        self.namespace = f"amb_commission{os.getpid()}_{seed}"
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=int(os.environ["ROS_DOMAIN_ID"]), args=args)
        options = RunOptions(config=config_path("rtp1"), namespace=self.namespace,
                             timing="lockstep", initial_state=initial_state,
                             record_dir=tmp_path / f"records{seed}")
        real_a = [float(a) * GAIN for a in
                  load_parameters(config_path("rtp1"))["table.actuators.force_law_a"]]
        self.nodes = []
        for name in NODE_MODULES:
            overrides = node_overrides(name, options)
            if name == "plant_sim":
                overrides.update({"table.actuators.force_law_a": real_a, "seed": seed})
            self.nodes.append(node_class(name)(
                fast_path=True, context=self.context, namespace=self.namespace,
                parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()]))
        self.session = CommissionSession(self.context, self.namespace, nodes=self.nodes)

    def close(self):
        self.session.close()
        for node in self.nodes:
            node.destroy_node()
        rclpy.shutdown(context=self.context)


def test_commissioning_the_running_graph(tmp_path):
    """k_i and k_s per axis within 2 % of the real table's (the config's are 3 % off), the
    workpiece's mass within 2 %, its cog within 5 mm (x, y, z); the written file loads into
    fresh nodes, which take its tuning, and their sensitivity (another noise seed, measured in
    the graph the same way) is in the zone the report gives on every axis."""
    table_args = ["--ros-args", "--params-file", str(config_path("rtp1"))]
    graph = _RealGraph(table_args, tmp_path)
    try:
        session = graph.session
        report = commission_graph(
            session, MODEL, load_workpiece=lambda: session.put_workpiece(*WORKPIECE),
            t_sigma_scan_s=(3e-3, 4e-3, 6e-3))
    finally:
        graph.close()
    # the 2 %: offline the worst of seeds 0-7 is 1.71 % (k_s of z), in this set-up
    # 1.19-1.44 % over four runs (k_s of z; README "amb commission")
    np.testing.assert_allclose(report.k_i_q, EMPTY.k_i_q, rtol=0.02)
    np.testing.assert_allclose(report.k_s_q, np.diag(EMPTY.stiffness_q), rtol=0.02)
    assert np.any(np.abs(MODEL.k_i_q / EMPTY.k_i_q - 1.0) > 0.025)
    assert abs(report.mass_kg - WORKPIECE[0]) < 0.02 * WORKPIECE[0]
    assert np.all(np.abs(report.cog_m - WORKPIECE[1]) < 5e-3), report.cog_m
    assert set(report.zones.values()) <= set(ZONES)
    print("k_i, k_s error %", np.round(100 * (report.k_i_q / EMPTY.k_i_q - 1), 2),
          np.round(100 * (report.k_s_q / np.diag(EMPTY.stiffness_q) - 1), 2),
          "tunings measured", [(t.tolist(), peaks) for t, peaks in report.refinement],
          "zones", report.zones)
    files = write_outputs(report, tmp_path / "out", str(config_path("rtp1")))
    data = json.loads(Path(files["commission.json"]).read_text())
    assert data["tuning"]["t_sigma_s"] == dict(zip(AXES, report.chosen_t_sigma_s.tolist()))

    # fresh nodes with the table config and the file: the table lands, the workpiece goes on,
    # it lifts off with the written tuning; the sensitivity in the zone reported
    check = _RealGraph(table_args + ["--params-file", files["commission.yaml"]], tmp_path,
                       initial_state="landed", seed=7)
    try:
        controller = check.nodes[list(NODE_MODULES).index("controller")]
        np.testing.assert_allclose(controller.side.settings.t_sigma_s, report.chosen_t_sigma_s)
        assert controller.side.model.payload_mass_kg == pytest.approx(report.mass_kg, abs=0.01)
        np.testing.assert_allclose(controller.side.model.k_i_q, EMPTY.k_i_q, rtol=0.02)
        check.session.put_workpiece(*WORKPIECE)
        check.session.lift(0.5)
        peaks, _ = graph_sensitivity(check.session, sensitivity_excitation(MODEL))
    finally:
        check.close()
    for axis, peak in peaks.items():
        assert peak.peak < LIMITS[report.zones[axis]], (axis, peak, report.zones[axis])
