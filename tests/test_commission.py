"""`amb commission` (issue 12, part 4) on the full plant with noise: the simulated real table has
a force-law gain 3 % above its config and carries a workpiece nobody announced; the procedure
sees only the sensors' q and the controller's command."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
import rclpy

from amb_analysis.commission import REFINE_ROUNDS, REFINE_STEP_S, identify, real_table
from amb_analysis.frf import Multisine
from amb_analysis.offline import sensitivity_frf, sensitivity_peaks
from amb_bringup.cli import main
from amb_controller.node import ControllerNode
from amb_controller.parameters import ControllerSettings
from amb_loop.sim import load_model
from amb_model import TableModel
from amb_model.config import TableConfig, load_parameters
from amb_model.configs import config_path
from amb_model.identification import IdentificationError, fit_gain_and_stiffness

GAIN = 1.03
WORKPIECE = (900.0, (0.05, -0.03, 0.15), (60.0, 70.0, 0.0))
MODEL = load_model("rtp1")
EMPTY = real_table("rtp1", GAIN)
REAL = real_table("rtp1", GAIN, WORKPIECE)
POINT = real_table("rtp1", GAIN, (*WORKPIECE[:2], (0.0, 0.0, 0.0)))   # what the CLI simulates


@pytest.mark.parametrize("seed", range(3))
def test_the_real_table_and_its_workpiece_are_identified(seed):
    """k_i and k_s per axis within 2 % of the real table's (the model's are 3 % off), the mass
    within 2 %, the centre of gravity within 5 mm (measured over seeds 0-7: x, y < 1 mm, the
    height up to 3.8 mm)."""
    report = identify(MODEL, REAL, seed=seed)
    np.testing.assert_allclose(report.k_i_q, EMPTY.k_i_q, rtol=0.02)
    np.testing.assert_allclose(report.k_s_q, np.diag(EMPTY.stiffness_q), rtol=0.02)
    # (the model's own k_i is 3 % off: the test would fail on it)
    assert np.any(np.abs(MODEL.k_i_q / EMPTY.k_i_q - 1.0) > 0.025)
    assert abs(report.mass_kg - WORKPIECE[0]) < 0.02 * WORKPIECE[0]
    error = np.abs(report.cog_m - WORKPIECE[1])
    assert np.all(error < 5e-3), report.cog_m
    # the workpiece's own inertia (60, 70, 0) kg m^2 about its cog, from the tilt rows
    np.testing.assert_allclose(report.inertia_kgm2, WORKPIECE[2], atol=25.0)


def test_an_empty_table_reports_no_workpiece():
    report = identify(MODEL, EMPTY, seed=0)
    assert report.mass_kg == 0.0 and not np.any(report.cog_m)
    assert any("no workpiece" in note for note in report.notes)


def test_a_loop_that_was_not_excited_is_refused():
    q = np.zeros((600, 5))
    with pytest.raises(IdentificationError, match="not excited"):
        fit_gain_and_stiffness(MODEL, q, q)
    with pytest.raises(IdentificationError, match="shape"):
        fit_gain_and_stiffness(MODEL, q, q[:, :4])


def test_the_written_tuning_meets_the_zone_it_reports_and_the_nodes_load_it(tmp_path, capsys):
    """`amb commission` writes commission.yaml / .json / sensitivity.png; the tuning it writes,
    measured again with two other noise seeds, has every axis' peak in the zone the report
    gives; the controller node started with the table config and the file takes the tuning,
    the workpiece and the identified force law."""
    code = main(["commission", str(tmp_path), "--real-force-law-gain", str(GAIN),
                 "--real-workpiece", str(WORKPIECE[0]), *map(str, WORKPIECE[1]),
                 "--t-sigma-scan", "3", "4", "6"])
    report = json.loads(capsys.readouterr().out)
    assert code == (0 if report["tuning"]["target_met"] else 1)
    assert (tmp_path / "sensitivity.png").stat().st_size > 10_000
    assert json.loads((tmp_path / "commission.json").read_text())["tuning"] == report["tuning"]
    tuning = report["tuning"]
    t_sigma = tuple(tuning["t_sigma_s"][a] for a in ("dx", "dy", "dz", "phi_x", "phi_y"))
    # each axis at a scanned value, or moved from it by the refinement's steps
    for t in t_sigma:
        steps = min(abs(t - s) for s in (3e-3, 4e-3, 6e-3)) / REFINE_STEP_S
        assert abs(steps - round(steps)) < 1e-6 and round(steps) <= REFINE_ROUNDS, t
    assert len(report["refinement_db"]) <= REFINE_ROUNDS + 1
    assert report["refinement_db"][-1]["t_sigma_s"] == tuning["t_sigma_s"] or not (
        tuning["target_met"])

    # the params file, through the loaders and the node
    table = load_parameters(config_path("rtp1"))
    written = load_parameters(tmp_path / "commission.yaml", node="/**/controller")
    model = TableModel(TableConfig.from_parameters({**table, **{
        k: v for k, v in written.items() if k.startswith("table.")}}))
    np.testing.assert_allclose(model.k_i_q, EMPTY.k_i_q, rtol=0.02)
    known = model.with_payload(written["workpiece.mass_kg"], written["workpiece.cog_m"],
                               written["workpiece.inertia_kgm2"])
    settings = ControllerSettings.from_parameters(written).validated(known)
    np.testing.assert_allclose(settings.t_sigma_s, t_sigma)

    limits = {"A": 3.0, "B": 4.0, "C": 5.0, "D": np.inf}
    excitation = Multisine.log_spaced(MODEL.sample_time_s, 1.0, 4.0, 150.0, 24,
                                      amplitude=0.02 * np.asarray(MODEL.clearance_q_m),
                                      n_inputs=5, simultaneous=True)
    for seed in (7, 8):
        peaks = sensitivity_peaks(sensitivity_frf(excitation, model=known, plant_model=POINT,
                                                  settings=settings, seed=seed))
        for axis, peak in peaks.items():
            zone = tuning["sensitivity"][axis]["zone"]
            assert peak.peak < limits[zone], (seed, axis, peak, zone)

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(os.environ["ROS_DOMAIN_ID"]),
               args=["--ros-args", "--params-file", str(config_path("rtp1")),
                     "--params-file", str(tmp_path / "commission.yaml"),
                     "-p", f"record_dir:={tmp_path / 'records'}"])
    try:
        node = ControllerNode(context=ctx)
        try:
            assert tuple(node.side.settings.t_sigma_s) == t_sigma
            assert node.side.model.payload_mass_kg == pytest.approx(
                written["workpiece.mass_kg"])
            np.testing.assert_allclose(node.side.model.k_i_q, model.k_i_q)
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)
