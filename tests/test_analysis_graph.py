"""Measurements against a composed node graph in this process (real rclpy nodes, lockstep):
step summary with `amb sim`'s keys, compliance FRF against the offline loop, recording + plot."""

import numpy as np
import pytest

from amb_analysis.figures import matrix_excitation
from amb_analysis.frf import db
from amb_analysis.graph import graph_frf, graph_step, run_probe
from amb_analysis.offline import closed_loop_frf, compliance_frf, default_multisine
from amb_analysis.plot import plot_recording
from amb_analysis.recording import read_recording
from amb_bringup.graph_figures import composed_graph, graph_couplings
from amb_controller.parameters import ControllerSettings
from amb_loop import sim

#: the nodes' default tuning (MARGIN_T_SIGMA_S); the offline tools default to the paper's 5 ms,
#: so the offline side of every comparison is given the graph's
NODES_T_SIGMA_S = ControllerSettings().t_sigma_s


@pytest.fixture(scope="module")
def graph(rtp1_config):
    with composed_graph(rtp1_config) as (context, namespace, nodes):
        yield context, namespace, nodes


def test_graph_step_summary_matches_amb_sim(graph, rtp1_config):
    context, namespace, nodes = graph
    summary = graph_step(context, namespace, config=rtp1_config, axis="dz", ref_step=40e-6,
                         duration_s=0.25, nodes=nodes)
    offline = sim.run_scenario(config=rtp1_config, axis="dz", ref_step=40e-6, duration_s=0.25,
                               t_sigma_s=NODES_T_SIGMA_S)
    assert set(offline) - {"sim_s_per_wall_s", "simulated_s"} <= set(summary)
    assert summary["plant"] == "graph" and summary["mode"] == "cascade"
    assert summary["t_sigma_s"] == pytest.approx(NODES_T_SIGMA_S[2])   # the step's axis
    assert summary["stable"] and summary["truth_samples_missing"] == 0
    assert summary["overshoot"] == pytest.approx(offline["overshoot"], abs=0.05)
    assert summary["rise_time_s"] == pytest.approx(offline["rise_time_s"], abs=2e-3)
    assert abs(summary["steady_state_error"]) < 2e-6


def test_graph_compliance_matches_offline_loop(graph, rtp1_config):
    """Disturbance FRF of d_z through plant_sim/disturbance equals the offline loop's."""
    context, namespace, nodes = graph
    model = sim.load_model(rtp1_config)
    ms = default_multisine(model, 0.02 * np.asarray(model.force_limit_q), period_s=0.25,
                           f_min_hz=4.0, f_max_hz=100.0, n_lines=8)
    # four periods: with two, the graph's and the offline run's noise alone moved the 100 Hz
    # line (the smallest response, -174 dB) by 1.7 dB, depending on what ran on the graph before
    on_graph = graph_frf(context, namespace, ms, "disturbance", inputs=[2], nodes=nodes,
                         n_periods=4)
    offline = compliance_frf(ms, n_periods=4, config=rtp1_config, model=model,
                             t_sigma_s=NODES_T_SIGMA_S)
    f, h_graph = on_graph.element(2, 0)
    _, h_off = offline.element(2, 2)
    assert f.size >= 7
    np.testing.assert_allclose(db(h_graph), db(h_off), atol=1.5)
    phase = np.degrees(np.angle(h_graph / h_off))
    np.testing.assert_array_less(np.abs(phase[f < 50]), 10.0)


def test_recorder_on_the_running_graph_and_plot(graph, tmp_path):
    from amb_analysis.recording import Recorder

    context, namespace, nodes = graph
    path = tmp_path / "graph.mcap"
    recorder = Recorder(path, namespace=namespace, context=context, discover_period_s=0.0,
                        fast_path=True)
    try:
        steps = np.zeros((600, 5))
        steps[100:, 2] = 20e-6
        run_probe(context, namespace, steps, "reference", nodes=nodes + [recorder])
        missed = recorder.missed
    finally:
        recorder.destroy_node()
    rec = read_recording(path)
    truth = rec.samples("plant_sim/truth")
    state = rec.samples("controller/state")
    # every sample, in order; one may come twice (lockstep's plant publishes a sample again
    # when no answer came within resend_timeout_s: seen once, at the recording's first sample,
    # with two CPU hogs)
    assert truth.seq.size >= 600 and np.all(np.isin(np.diff(truth.seq), (0, 1)))
    assert not missed
    assert state.seq.size >= 60  # state_decimation 10
    assert len(rec[rec.find("actuators/current_ref")]) >= 600
    figures = {r.name: r for r in plot_recording(path, tmp_path / "plots")}
    assert set(figures) == {"displacements", "currents", "controller_error"}
    assert all(r.path.is_file() for r in figures.values())
    # the 20 um step is in the plotted displacement
    assert figures["displacements"].summary["max_abs"]["dz"] == pytest.approx(20e-6, rel=0.5)
    assert figures["controller_error"].summary["modes"] == ["cascade"]


def test_decoupling_in_the_graph_is_the_offline_loops_and_lowers_dz_couplings_by_10_db(
        rtp1_config):
    """Issue 12, decoupling in the graph: the d_z column of the 5x5 reference response (d_z
    couples most into the tilts) of composed graphs (cascade, decoupled; the plant simulator
    without sensor noise and quantisation, as the offline matrix figures) is the offline
    loop's, line by line; with decoupling every coupling of d_z is 10 dB lower or more."""
    model = sim.load_model(rtp1_config)
    ms, n_periods = matrix_excitation(model, quick=True)      # fig18's, quick
    on_graph = graph_couplings(rtp1_config, ms, n_periods=n_periods, inputs=[2])
    peaks = {}
    for mode, frf in on_graph.items():
        offline = closed_loop_frf(ms, n_periods=n_periods, config=rtp1_config, model=model,
                                  mode=mode, noise=False, t_sigma_s=NODES_T_SIGMA_S)
        for i in (0, 1, 3, 4):
            _, h_graph = frf.element(i, 0)
            _, h_off = offline.element(i, 2)
            np.testing.assert_allclose(db(h_graph), db(h_off), atol=0.05, err_msg=f"{mode} {i}")
        peaks[mode] = frf.peaks_db(snr_db=6.0)[[0, 1, 3, 4], 0]
    assert np.all(np.isfinite(peaks["cascade"])), peaks
    reduction = peaks["cascade"] - np.where(np.isfinite(peaks["decoupled"]), peaks["decoupled"],
                                            -np.inf)
    assert np.all(reduction >= 10.0), (peaks, reduction)
