"""Issue 12 part 2 in the running graph: the sensitivity per axis at MARGIN_T_SIGMA_S, measured
through real nodes (composed, lockstep, full plant with sensor noise).

The graph has no injection point at the controller input; the sensitivity comes from the 5x5
compliance through ``plant_sim/disturbance`` (`graph_frf`) with the model's rigid body,
S = G_qd (-w^2 M - K_s) (`sensitivity_from_compliance`), up to 100 Hz: above that the
conversion of the noisy compliance counts the current loop and the delay as sensitivity too
(README "Stability margins per axis and decoupling")."""

import os

import numpy as np
import pytest
import rclpy
from conftest import CONFIGS

from amb_analysis.frf import sensitivity_peak
from amb_analysis.graph import graph_frf, run_probe, sensitivity_from_compliance
from amb_analysis.offline import default_multisine
from amb_bringup.run import RunOptions, make_nodes
from amb_controller.parameters import MARGIN_T_SIGMA_S
from amb_loop import sim


def _graph_sensitivity_peaks(config, t_sigma, tmp_path):
    namespace = f"amb_margins{os.getpid()}"
    context = rclpy.Context()
    value = "[" + ", ".join(f"{t:g}" for t in t_sigma) + "]"
    rclpy.init(context=context, domain_id=int(os.environ["ROS_DOMAIN_ID"]),
               args=["--ros-args", "--params-file", str(config), "-p", f"t_sigma:={value}"])
    nodes = make_nodes(RunOptions(config=config, namespace=namespace, timing="lockstep",
                                  record_dir=tmp_path), context)
    try:
        run_probe(context, namespace, np.zeros((200, 5)), "disturbance", nodes=nodes)  # settle
        model = sim.load_model(config)
        ms = default_multisine(model, 0.02 * np.asarray(model.force_limit_q), period_s=0.5,
                               f_min_hz=4.0, f_max_hz=100.0, n_lines=10)
        compliance = graph_frf(context, namespace, ms, "disturbance", nodes=nodes)
    finally:
        for node in nodes:
            node.destroy_node()
        rclpy.shutdown(context=context)
    s = sensitivity_from_compliance(compliance, model.mass_matrix, model.stiffness_q)
    return {name: sensitivity_peak(*_diag(s, j)).peak_db for j, name in enumerate(sim.AXES)}


def _diag(frf, j):
    f, h = frf.element(j, j)
    return f, h


@pytest.mark.parametrize("table", ["rtp1", "rtp2"])
def test_margin_tuning_in_zone_a_in_the_graph(table, tmp_path):
    """Every axis below 9.5 dB (zone A) in the graph at MARGIN_T_SIGMA_S, 4-100 Hz; the
    supporting axes' peaks at the paper's 5 ms sit at 10-30 Hz (13-16 dB offline), inside this
    band, so the band sees the change."""
    config = CONFIGS[table]
    peaks = _graph_sensitivity_peaks(config, MARGIN_T_SIGMA_S, tmp_path)
    print(table, {k: round(v, 1) for k, v in peaks.items()})
    assert all(v < 9.5 for v in peaks.values()), peaks
