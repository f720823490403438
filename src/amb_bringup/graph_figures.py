"""Figures measured on the node graph itself: the four nodes composed in this process
(`amb run --composed`, lockstep), excited through their topics (`amb_analysis.graph`).

`fig_graph_decoupling` (issue 12, part 1): the 5x5 reference response q / q_ref of the graph,
cascade and decoupled, per table, and the off-diagonal peaks with and without decoupling, as
`amb figures --only fig18` measures them offline (the plant simulator without sensor noise and
quantisation; the controller as configured). In lockstep the graph runs the same compositions
as the offline loop, so both give the same lines (`tests/test_analysis_graph.py`).

`fig_graph_margins` (issue 12, part 2): the sensitivity per axis (ISO 14839-3) of the graph,
full plant with sensor noise, per table, tuning (the paper's 5 ms, `MARGIN_T_SIGMA_S`) and
mode, through the controller's own input `controller/excitation` as `amb commission --graph`
measures it (the input sensitivity S_jj = F_q,j / F_exc,j, 4-150 Hz,
`amb_analysis.commission_graph.graph_sensitivity`).
"""

from __future__ import annotations

import contextlib
import itertools
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import rclpy
from rclpy.parameter import Parameter

from amb_analysis.commission_graph import (
    CommissionSession,
    graph_sensitivity,
    sensitivity_excitation,
    t_sigma_parameter,
)
from amb_analysis.figures import (
    MARGIN_TUNINGS,
    RTP1,
    RTP2,
    SNR_DB,
    FigureResult,
    coupling_summary,
    margins_table,
    matrix_excitation,
    matrix_plot,
    save_figure,
    sensitivity_grid,
)
from amb_analysis.frf import FrequencyResponse, Multisine, SensitivityPeak
from amb_analysis.graph import ProbeError, graph_frf, run_probe
from amb_controller.parameters import MODES
from amb_loop import sim

from .run import RunOptions, make_nodes

__all__ = ["GRAPH_FIGURES", "composed_graph", "fig_graph_decoupling", "fig_graph_margins",
           "graph_couplings", "graph_sensitivity_peaks"]

_GRAPHS = itertools.count()


@contextlib.contextmanager
def composed_graph(config, *, controller_parameters: dict | None = None,
                   sensor_noise: bool = True, seed: int | None = None,
                   settle_samples: int = 200) -> Iterator[tuple]:
    """The four nodes in this process, lockstep (`amb run --composed`), the controller's
    `controller_parameters` set before the first sample (as `ros2 param set` sets them, through
    the node's own validation) and `settle_samples` run; yields (context, namespace, nodes) for
    `run_probe` / `graph_frf` and destroys the nodes afterwards. `sensor_noise` False: the
    plant simulator without sensor noise and quantisation (its parameter); `seed`: its noise
    seed (None: the config's)."""
    namespace = f"amb_graph{os.getpid()}_{next(_GRAPHS)}"
    context = rclpy.Context()
    rclpy.init(context=context, args=["--ros-args", "--params-file", str(config)])
    nodes = []
    try:
        with tempfile.TemporaryDirectory(prefix="amb_graph_records_") as records:
            nodes = make_nodes(RunOptions(config=Path(config), namespace=namespace,
                                          timing="lockstep", record_dir=Path(records),
                                          sensor_noise=sensor_noise, seed=seed), context)
            if controller_parameters:
                controller = next(n for n in nodes if n.get_name() == "controller")
                results = controller.set_parameters(
                    [Parameter(k, value=v) for k, v in controller_parameters.items()])
                refused = [r.reason for r in results if not r.successful]
                if refused:
                    raise ProbeError(f"controller parameters refused: {'; '.join(refused)}")
            run_probe(context, namespace, np.zeros((settle_samples, 5)), "disturbance",
                      nodes=nodes)
            yield context, namespace, nodes
    finally:
        for node in nodes:
            node.destroy_node()
        rclpy.shutdown(context=context)


def graph_couplings(config, excitation: Multisine, *, modes=("cascade", "decoupled"),
                    n_periods: int = 2, inputs=None, controller_parameters: dict | None = None,
                    sensor_noise: bool = False, progress=None) -> dict[str, FrequencyResponse]:
    """The 5x5 reference response q / q_ref (`graph_frf`, one DOF excited at a time) of a
    composed graph of `config` per controller mode, each on a graph of its own (no switch
    transient in the measurement); by default without sensor noise and quantisation, as the
    offline matrix figures (the couplings lie 15-40 dB below the diagonal, in the noise of a
    few periods)."""
    out = {}
    for mode in modes:
        if progress:
            progress(f"graph: 5x5 reference response, {mode}")
        with composed_graph(config, sensor_noise=sensor_noise, controller_parameters={
                **(controller_parameters or {}), "mode": mode}) as (context, namespace, nodes):
            out[mode] = graph_frf(context, namespace, excitation, "reference", nodes=nodes,
                                  n_periods=n_periods, inputs=inputs)
    return out


def fig_graph_decoupling(outdir=None, quick=False, cache=None, progress=None) -> FigureResult:
    """The graph's 5x5 reference response, decoupled against cascade, per table (quick:
    RTP1 and the coarse excitation of `fig18 --quick`); the plot is RTP1's."""
    results, summary, plot = {}, {}, None
    for config in (RTP1,) if quick else (RTP1, RTP2):
        model = sim.load_model(config)
        excitation, n_periods = matrix_excitation(model, quick)    # fig18's
        matrices = graph_couplings(config, excitation, n_periods=n_periods, progress=progress)
        table = model.name or config.stem
        results[table] = matrices
        summary[table] = coupling_summary(matrices["cascade"], matrices["decoupled"])
        if plot is None:
            plot = matrix_plot(
                "fig_graph_decoupling", f"Measured on the node graph (composed, lockstep): "
                f"decoupled vs cascade, T_sigma as configured, {table}", matrices["decoupled"],
                matrices["cascade"], "decoupled", "cascade", outdir)
    summary["peaks_above_noise_floor_db"] = SNR_DB
    rows = [f"| {table} | {c['max_cascade_db']} | {c['max_decoupled_db']} | "
            f"{c['min_reduction_db']} ({c['min_reduction_pair']}) |" for table, c in
            ((t, summary[t]) for t in results)]
    summary["table"] = "\n".join(
        ["| table | largest coupling, cascade (dB) | decoupled (dB) | smallest reduction (dB) |",
         "| --- | --- | --- | --- |", *rows])
    return FigureResult(plot.name, "decoupling measured on the node graph", plot.path,
                        results, summary)


def graph_sensitivity_peaks(config, t_sigma, mode: str = "cascade", *, seed: int = 0,
                            excitation: Multisine | None = None
                            ) -> tuple[dict[str, SensitivityPeak], tuple]:
    """The sensitivity per axis of a composed graph of `config` with `t_sigma` (s, one value or
    five) and `mode` set on the controller, noise seed `seed`: ({axis: SensitivityPeak},
    (freq (5, n), |S_jj| (5, n))) through controller/excitation (`graph_sensitivity`;
    `excitation` default `sensitivity_excitation`)."""
    model = sim.load_model(config)
    parameters = {"mode": mode, "t_sigma": t_sigma_parameter(t_sigma), "commissioning": True}
    with composed_graph(config, seed=seed, controller_parameters=parameters) as (context, namespace,
                                                                                nodes):
        session = CommissionSession(context, namespace, nodes=nodes,
                                    sample_time_s=model.sample_time_s)
        try:
            return graph_sensitivity(session, excitation or sensitivity_excitation(model))
        finally:
            session.close()


def fig_graph_margins(outdir=None, quick=False, cache=None, progress=None) -> FigureResult:
    """The graph's sensitivity per axis per table, tuning and mode (quick: RTP1, the cascade);
    the summary as `fig_margins`' sensitivity (`margins_table`); the plot: the cascade per table
    at both tunings."""
    configs = (RTP1,) if quick else (RTP1, RTP2)
    modes = ("cascade",) if quick else MODES

    def measure(config, model, t_sigma, mode):
        peaks, (freq, mag) = graph_sensitivity_peaks(config, t_sigma, mode)
        return peaks, freq, mag, (freq, mag)

    fig, _, sens, data = sensitivity_grid(configs, modes, measure, progress, what="graph")
    fig.suptitle("Sensitivity per axis measured on the node graph (composed, lockstep, full "
                 "plant with noise; input sensitivity through controller/excitation)\nleft: the "
                 "paper's T_sigma = 5 ms, right: MARGIN_T_SIGMA_S; dotted: ISO 14839-3 zone "
                 "limits", fontsize=9)
    summary = {"sensitivity": sens,
               "t_sigma_s": {k: list(np.broadcast_to(v, (5,))) for k, v in MARGIN_TUNINGS.items()}}
    summary["table"] = margins_table(summary)
    return FigureResult("fig_graph_margins", "sensitivity per axis measured on the node graph",
                        save_figure(fig, outdir, "fig_graph_margins"), data, summary)


#: `amb figures` entries of the bringup (`amb_analysis.cli.add_parsers(extra_figures=...)`)
GRAPH_FIGURES = {"fig_graph_decoupling": fig_graph_decoupling,
                 "fig_graph_margins": fig_graph_margins}
