"""Issue 12 part 2 in the running graph: the sensitivity per axis (ISO 14839-3) at the paper's
5 ms and at MARGIN_T_SIGMA_S, measured through real nodes (composed, lockstep, full plant with
sensor noise) at the controller's own input `controller/excitation`, as `amb commission
--graph` measures it (`amb_bringup.graph_figures.graph_sensitivity_peaks`: the input
sensitivity F_q / F_exc, 4-150 Hz, all five axes at once)."""

import pytest
from conftest import CONFIGS

from amb_analysis.figures import make_figures
from amb_bringup.graph_figures import GRAPH_FIGURES, graph_sensitivity_peaks
from amb_controller.parameters import MARGIN_T_SIGMA_S, PAPER_T_SIGMA_S

SUPPORTING = ("dz", "phi_x", "phi_y")


def _zones(peaks):
    return {axis: (round(p.peak_db, 2), p.zone) for axis, p in peaks.items()}


@pytest.mark.parametrize("table", ["rtp1", "rtp2"])
def test_every_axis_in_zone_a_at_the_margin_tuning_in_the_graph(table):
    """MARGIN_T_SIGMA_S: every axis in zone A (below 9.54 dB) in the cascade for two noise
    seeds and in the decoupled mode; the paper's 5 ms on the same graph: the supporting axes
    above 12 dB (zone C/D), where the margin tuning takes them from."""
    config = CONFIGS[table]
    cases = [("cascade", 0), ("cascade", 1), ("decoupled", 0)]
    for mode, seed in cases:
        peaks, _ = graph_sensitivity_peaks(config, MARGIN_T_SIGMA_S, mode, seed=seed)
        print(table, "margin", mode, seed, _zones(peaks))
        assert {p.zone for p in peaks.values()} == {"A"}, (mode, seed, _zones(peaks))
    paper, _ = graph_sensitivity_peaks(config, PAPER_T_SIGMA_S, "cascade")
    print(table, "5 ms cascade", _zones(paper))
    assert all(paper[axis].peak_db > 12.0 for axis in SUPPORTING), _zones(paper)
    assert paper["dx"].zone == paper["dy"].zone == "A", _zones(paper)


def test_amb_figures_prints_the_graphs_zones_per_tuning(tmp_path):
    """`amb figures --only fig_graph_margins --quick` (RTP1, the cascade): the plot, and the
    summary's table with a row per tuning whose zones are the measured peaks'."""
    (result,) = make_figures(tmp_path, ["fig_graph_margins"], quick=True, figures=GRAPH_FIGURES)
    assert result.path.stat().st_size > 10_000
    cases = result.summary["sensitivity"]["RTP1"]
    assert set(cases) == {"paper 5 ms", "margin"}
    lines = result.summary["table"].splitlines()
    for tuning, modes in cases.items():
        (row,) = [line for line in lines if tuning in line]
        for axis, peak in modes["cascade"].items():
            assert f"{peak['peak_db']:6.1f} dB {peak['zone']}" in row, (axis, row)
    assert {p["zone"] for p in cases["margin"]["cascade"].values()} == {"A"}
