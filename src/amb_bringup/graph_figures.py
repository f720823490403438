"""Figures measured on the node graph itself: the four nodes composed in this process
(`amb run --composed`, lockstep), excited through their topics (`amb_analysis.graph`).

`fig_graph_decoupling` (issue 12, part 1): the 5x5 reference response q / q_ref of the graph,
cascade and decoupled, per table, and the off-diagonal peaks with and without decoupling, as
`amb figures --only fig18` measures them offline (the plant simulator without sensor noise and
quantisation; the controller as configured). In lockstep the graph runs the same compositions
as the offline loop, so both give the same lines (`tests/test_analysis_graph.py`).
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

from amb_analysis.figures import (
    RTP1,
    RTP2,
    SNR_DB,
    FigureResult,
    coupling_summary,
    matrix_excitation,
    matrix_plot,
)
from amb_analysis.frf import FrequencyResponse, Multisine
from amb_analysis.graph import ProbeError, graph_frf, run_probe
from amb_loop import sim

from .run import RunOptions, make_nodes

__all__ = ["GRAPH_FIGURES", "composed_graph", "fig_graph_decoupling", "graph_couplings"]

_GRAPHS = itertools.count()


@contextlib.contextmanager
def composed_graph(config, *, controller_parameters: dict | None = None,
                   sensor_noise: bool = True, settle_samples: int = 200) -> Iterator[tuple]:
    """The four nodes in this process, lockstep (`amb run --composed`), the controller's
    `controller_parameters` set before the first sample (as `ros2 param set` sets them, through
    the node's own validation) and `settle_samples` run; yields (context, namespace, nodes) for
    `run_probe` / `graph_frf` and destroys the nodes afterwards. `sensor_noise` False: the
    plant simulator without sensor noise and quantisation (its parameter)."""
    namespace = f"amb_graph{os.getpid()}_{next(_GRAPHS)}"
    context = rclpy.Context()
    rclpy.init(context=context, args=["--ros-args", "--params-file", str(config)])
    nodes = []
    try:
        with tempfile.TemporaryDirectory(prefix="amb_graph_records_") as records:
            nodes = make_nodes(RunOptions(config=Path(config), namespace=namespace,
                                          timing="lockstep", record_dir=Path(records),
                                          sensor_noise=sensor_noise), context)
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


#: `amb figures` entries of the bringup (`amb_analysis.cli.add_parsers(extra_figures=...)`)
GRAPH_FIGURES = {"fig_graph_decoupling": fig_graph_decoupling}
