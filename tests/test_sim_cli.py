"""`amb sim`: argparse subcommand, JSON summary, CSV time series, exit codes."""

import csv
import json

import numpy as np
import pytest

from amb_bringup import cli
from amb_loop import sim
from amb_loop.parallel import parallel_map
from amb_loop.sim import simulate, step_metrics


def run_cli(capsys, *args):
    status = cli.main(["sim", *args])
    out = capsys.readouterr()
    return status, out


def test_sim_prints_summary_and_writes_csv(capsys, tmp_path):
    path = tmp_path / "run.csv"
    status, out = run_cli(capsys, "--ref-step", "20e-6", "--duration", "0.15", "--csv", str(path))
    assert status == 0
    summary = json.loads(out.out)
    for key in ("stable", "overshoot", "rise_time_s", "settling_time_s", "steady_state_error",
                "wall_s", "sim_s_per_wall_s"):
        assert key in summary
    assert summary["stable"] is True
    with open(path) as fh:
        rows = list(csv.reader(fh))
    head = rows[0]
    assert head[:3] == ["t", "q_dx", "q_dy"] and "f_q_dz" in head and "i_M10" in head
    assert len(rows) - 1 == 300  # 0.15 s at 0.5 ms


def test_sim_force_step_and_switch(capsys):
    status, out = run_cli(capsys, "--force-step", "1000", "--duration", "0.2",
                          "--switch-mode", "decoupled", "--switch-at", "0.15")
    assert status == 0
    summary = json.loads(out.out)
    assert summary["peak_displacement"] > 0
    assert summary["dynamic_stiffness"] == pytest.approx(1000 / summary["peak_displacement"])
    assert "switch_excursion" in summary and len(summary["switch_excursion_q"]) == 5


def test_sim_refuses_t_sigma_under_the_bound(capsys):
    status, out = run_cli(capsys, "--t-sigma", "1e-3", "--duration", "0.05")
    assert status == 2
    assert "T_i + T_F + T_S" in out.err


def test_parser_has_subcommands():
    parser = cli.build_parser()
    with pytest.raises(SystemExit):
        parser.parse_args([])
    args = parser.parse_args(["sim", "--mode", "sliding_mode", "--axis", "phi_x"])
    assert args.command == "sim" and args.mode == "sliding_mode" and args.axis == "phi_x"


def test_step_metrics_of_a_first_order_response():
    t = np.arange(0, 1.0, 1e-4)
    tau = 0.05
    y = np.where(t >= 0.1, 1.0 - np.exp(-(t - 0.1) / tau), 0.0)
    m = step_metrics(t, y, 0.1, 1.0)
    assert m["overshoot"] == pytest.approx(0.0, abs=1e-6)
    assert m["rise_time_s"] == pytest.approx(tau * np.log(9.0), rel=1e-2)
    assert m["settling_time_s"] == pytest.approx(tau * np.log(50.0), rel=1e-2)


def test_ideal_plant_equilibrium_start_is_at_rest():
    """The equilibrium start: no step, no noise -> the table stays at the operating point."""
    r = simulate(plant="ideal", duration_s=0.1)
    assert np.max(np.abs(r.q)) < 0.05e-6


@pytest.mark.parametrize("t_sigma", [4e-3, 6e-3, 8e-3])
def test_ideal_plant_is_the_papers_16_like_the_linear_one(t_sigma):
    """`--plant ideal` (the Plant with linear force law, linear allocation, no small time
    constants, no delay, no noise) answers a step as `--plant linear` ((16) in q coordinates)
    does: the same loop, so the same response, near (21)'s 8 % overshoot."""
    runs = {plant: simulate(plant=plant, ref_step=40e-6, t_sigma_s=t_sigma, duration_s=0.25)
            for plant in ("ideal", "linear")}
    q = {plant: r.q[:, 2] / 40e-6 for plant, r in runs.items()}
    assert np.sqrt(np.mean((q["ideal"] - q["linear"]) ** 2)) < 0.01
    for r in runs.values():
        assert r.summary["outcome"] == "stable"
        assert 0.05 < r.summary["overshoot"] < 0.10


@pytest.mark.parametrize("args, outcome, status", [
    (["--ref-step", "20e-6"], "stable", 0),
    (["--force-step", "-30000"], "contact", 3),     # pushed onto the bearing, the loop is stable
    (["--estimator", "direct"], "unstable", 4),     # diverges on the full plant (docs/control.md)
])
def test_amb_sim_tells_the_three_outcomes_apart(args, outcome, status, capsys):
    assert cli.main(["sim", *args]) == status
    assert json.loads(capsys.readouterr().out)["outcome"] == outcome


def test_amb_landings_prints_the_touchdown_distribution_per_case(capsys):
    status = cli.main(["landings", "--seeds", "2", "--config", "rtp1", "--payload-errors", "1",
                       "--faults", "", "--jobs", "1", "--per-seed"])
    out = json.loads(capsys.readouterr().out)
    assert status == 0 and out["all_below_bound"] and out["all_landed"]
    assert out["bound_mm_s"] == pytest.approx(2.0) and out["seeds"] == 2
    (case,) = out["cases"]
    assert case["case"] == "rtp1 known 1.00" and case["n"] == 2 and "runs" not in case
    stats = case["touchdown_mm_s"]
    assert 0.0 < stats["min"] <= stats["median"] <= stats["p95"] <= stats["max"] < 2.0
    assert len(case["speeds_mm_s"]) == 2 and max(case["speeds_mm_s"]) == stats["max"]


@pytest.mark.parametrize("args, reason", [
    (["--seeds", "0"], "--seeds"),
    (["--faults", "tool_crash"], "the fault landings are"),
    (["--payload-errors", "heavy"], "--payload-errors: expected numbers"),
    (["--payload-errors", "0,1"], "positive ratios"),
])
def test_amb_landings_refuses_bad_arguments_with_the_reason(args, reason, capsys):
    assert cli.main(["landings", *args]) == 2
    assert reason in capsys.readouterr().err


def _without_wall(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in ("wall_s", "sim_s_per_wall_s")}


def test_scenarios_on_worker_processes_give_what_each_gives_alone():
    """`run_scenarios` (the scans' and the Monte-Carlo's pool): the same summaries, in order, as
    `run_scenario` of each in this process (same seeds, same noise), and the simulated seconds
    of all of them."""
    scenarios = [sim.Scenario(ref_step=20e-6, duration_s=0.06, seed=seed, t_sigma_s=t_sigma)
                 for seed, t_sigma in ((0, 5e-3), (1, 5e-3), (0, 4e-3))]
    alone = [sim.run_scenario(s) for s in scenarios]
    pooled = sim.run_scenarios(scenarios, jobs=2)
    assert pooled["jobs"] == 2
    assert [_without_wall(s) for s in pooled["summaries"]] == [_without_wall(s) for s in alone]
    assert pooled["simulated_s"] == pytest.approx(sum(s["simulated_s"] for s in alone))
    assert pooled["sim_s_per_wall_s"] == pytest.approx(pooled["simulated_s"] / pooled["wall_s"])
    # the seeds differ: their noise does, so their runs do
    assert pooled["summaries"][0]["overshoot"] != pooled["summaries"][1]["overshoot"]


def test_parallel_map_refuses_fewer_than_one_job():
    with pytest.raises(ValueError, match="jobs must be at least 1"):
        parallel_map(abs, [1, 2], jobs=0)
