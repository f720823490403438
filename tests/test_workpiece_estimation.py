"""A workpiece nobody announced (issue 13, part 4): the mass and centre of gravity from the
holding force (closed form, `amb_model.identification`), the estimate taken as the controller's
model in the offline closed loop (full plant, noise seeds) and in the lockstep node graph."""

from __future__ import annotations

import json

import numpy as np
import pytest
from graph_harness import Graph
from std_msgs.msg import Float64MultiArray

from amb_controller.parameters import MARGIN_T_SIGMA_S, ControllerSettings
from amb_controller.supervisor import MachineState
from amb_controller.workpiece import (
    COIL_SETTLE_SAMPLES,
    CoilForceModel,
    WorkpieceEstimator,
    payload_cog_m,
    payload_inertia_kgm2,
)
from amb_loop.closed_loop import ClosedLoop
from amb_model import force_law, holding_force_q, load_table
from amb_model.configs import config_path
from amb_model.identification import IdentificationError, payload_from_holding_force
from amb_msgs_py import WORKPIECE
from amb_plant_sim.plant import PlantOptions
from amb_ros.common import LATCHED_QOS

RTP1 = load_table(config_path("rtp1"))
RTP2 = load_table(config_path("rtp2"))
WORKPIECE_900 = (900.0, (0.05, -0.03, 0.15), (60.0, 70.0, 0.0))


@pytest.mark.parametrize("model", [RTP1, RTP2], ids=["rtp1", "rtp2"])
@pytest.mark.parametrize("q", [np.zeros(5), np.array([1e-5, -2e-5, 3e-5, 1e-5, -2e-5])])
def test_the_holding_force_of_a_model_gives_back_its_workpiece(model, q):
    """Closed form: the holding force (8) of the table with a workpiece, at any pose, is the
    empty table's plus (0, 0, w, w c_y, -w c_x): inverted exactly."""
    mass, cog, inertia = 640.0, np.array([0.21, -0.13, 0.4]), (50.0, 40.0, 3.0)
    loaded = model.with_payload(mass, cog, inertia)
    estimate = payload_from_holding_force(model, holding_force_q(loaded, q), q, cog_z_m=0.4)
    np.testing.assert_allclose(estimate.mass_kg, mass, rtol=1e-9)
    np.testing.assert_allclose(estimate.cog_m, cog, atol=1e-9)
    np.testing.assert_allclose(payload_cog_m(model, loaded), cog, atol=1e-12)
    np.testing.assert_allclose(payload_inertia_kgm2(model, loaded), inertia, atol=1e-9)
    empty = payload_from_holding_force(model, holding_force_q(model, q), q)
    assert abs(empty.mass_kg) < 1e-6 and not np.any(empty.cog_m)


def test_bad_holding_forces_are_refused():
    with pytest.raises(IdentificationError, match="5 finite values"):
        payload_from_holding_force(RTP1, [0.0, 0.0, np.nan, 0.0, 0.0])
    with pytest.raises(IdentificationError, match="5 finite values"):
        payload_from_holding_force(RTP1, [0.0, 1.0])
    with pytest.raises(ValueError, match="block_samples"):
        WorkpieceEstimator(RTP1, 0)


def test_an_estimate_the_table_cannot_carry_is_not_taken():
    estimator = WorkpieceEstimator(RTP1, 1)
    too_heavy = RTP1.with_payload(1000.0)
    force = holding_force_q(too_heavy) + np.array([0.0, 0.0, 200.0 * 9.81, 0.0, 0.0])
    estimate = estimator.push(force, np.zeros(5))
    assert estimate.mass_kg > 1100.0 and estimator.differs(estimate, RTP1)
    with pytest.raises(ValueError, match="max_mass_kg"):
        estimator.model_for(estimate)


def test_the_coil_model_gives_the_force_of_the_plants_coil_currents():
    """`CoilForceModel` against the full plant: per sample, the force law (8) at the measured
    gap with the plant's own coil currents (current loop (9), command delay), from
    `COIL_SETTLE_SAMPLES` on; a constant command is delivered as it is. The noisy command's
    mean is not the coils' force (the reason the estimator averages the model's): at the margin
    tuning it exceeds it by 61-82 N in F_z (6-8 kg; RTP1 empty, seeds 0-2; -3 .. +6 N at 5 ms)."""
    loop = ClosedLoop(RTP1, plant_options=PlantOptions(seed=0), initial_state="levitating",
                      controller_settings=ControllerSettings(t_sigma_s=MARGIN_T_SIGMA_S))
    loop.run(0.3)
    record = loop.record()
    coils = CoilForceModel(RTP1)
    delivered = np.array([coils.push(f, q) for f, q in zip(record.f_q, record.q_meas)])
    a_act = np.asarray(RTP1.A_actuators)
    d = np.clip(RTP1.d_op_m + record.q_meas @ a_act.T, RTP1.d_lower_m, RTP1.d_upper_m)
    i = record.coil_current
    plant = (force_law.hybrid_force(i, d, RTP1.a, RTP1.h0, RTP1.k1, RTP1.k2)
             - force_law.hybrid_force(0.0, d, RTP1.a, RTP1.h0, RTP1.k1, RTP1.k2)) @ a_act
    settled = slice(COIL_SETTLE_SAMPLES, None)
    np.testing.assert_allclose(delivered[settled], plant[settled], rtol=0, atol=1e-3)
    bias = record.f_q[settled].mean(axis=0) - delivered[settled].mean(axis=0)
    assert bias[2] > 20.0, bias                    # N: kilograms of a workpiece
    coils.restart()
    f_hold = holding_force_q(RTP1.with_payload(900.0, (0.05, -0.03, 0.15)))
    for _ in range(5):
        np.testing.assert_allclose(coils.push(f_hold, np.zeros(5)), f_hold, rtol=1e-12,
                                   atol=1e-9)


def _lift_with_estimation(known, seed, duration_s=2.0):
    true = RTP1.with_payload(*WORKPIECE_900)
    loop = ClosedLoop(known, plant_model=true, plant_options=PlantOptions(seed=seed),
                      initial_state="landed")
    loop.side.set_workpiece_estimation(True)
    loop.request("levitate")
    loop.run(duration_s)
    return loop


@pytest.mark.parametrize("announced", ["none", "20 % light"])
def test_the_estimate_becomes_the_model_on_the_full_plant(announced):
    """Seeds 0-5 (README: 0-9 measured): lift-off with the workpiece unknown or 20 % light, ready, then one 0.5 s
    holding-force mean: mass within 1 % (the issue asks 2 %), cog x, y within 2 mm (5 mm asked),
    the announced cog height and inertia kept, the table still ready, no bearing contact after
    the update, and the rotor no further out after the switch than before it + 2 um."""
    known = RTP1 if announced == "none" else RTP1.with_payload(720.0, (0.0, 0.0, 0.15),
                                                              (60.0, 70.0, 0.0))
    for seed in range(6):
        loop = _lift_with_estimation(known, seed)
        side = loop.side
        assert side.state is MachineState.READY, seed
        assert len(side.workpiece_updates) == 1, (seed, side.workpiece_updates)
        seq, _estimate = side.workpiece_updates[0]
        model = side.model
        assert abs(model.payload_mass_kg - 900.0) < 9.0, (seed, model.payload_mass_kg)
        cog = payload_cog_m(RTP1, model)
        assert np.all(np.abs(cog[:2] - (0.05, -0.03)) < 2e-3), (seed, cog)
        expected_z = 0.0 if announced == "none" else 0.15
        np.testing.assert_allclose(cog[2], expected_z, atol=1e-9)
        inertia = payload_inertia_kgm2(RTP1, model)
        np.testing.assert_allclose(inertia, (0, 0, 0) if announced == "none" else (60, 70, 0),
                                   atol=1e-6)
        record = loop.record()
        after = record.k > seq
        before = (record.k <= seq) & (record.k > seq - 400)
        assert not record.contact[after].any(), seed
        # Measured, seeds 0-5 (none / 20 % light): mass -0.2 .. +0.1 / -0.0 .. +0.2 kg, cog
        # <= 0.14 mm, growth <= 0.70 / 0.33 um at T_sigma = 5 ms; at the margin tuning (the
        # default) -0.7 .. +1.0 / -0.4 .. +0.6 kg, <= 0.28 mm, growth <= 1.65 / 0.28 um (the mean
        # command instead of the coils' force: +6.4 .. +7.5 / +10.0 .. +11.2 kg, 1.7 mm). The
        # growth is the switch to the new model at the sample the block ends: at the margin
        # tuning it depends on the sensor noise of the samples right after it (the switch to
        # 900 kg at 6 instants over the 42 ms after the block's end, seeds 0-5: median 0.5 um,
        # 2 of 36 above 2 um, up to 2.4 um; at 5 ms at most 1.0 um).
        assert (np.abs(record.q[after, :3]).max()
                < np.abs(record.q[before, :3]).max() + 2e-6), seed


def test_estimation_off_leaves_the_announced_workpiece():
    loop = ClosedLoop(RTP1, plant_model=RTP1.with_payload(*WORKPIECE_900),
                      plant_options=PlantOptions(seed=0), initial_state="landed")
    loop.request("levitate")
    loop.run(1.5)
    assert loop.side.state is MachineState.READY
    assert loop.side.model.payload_mass_kg == 0.0 and not loop.side.workpiece_updates


def test_a_workpiece_20_percent_off_in_the_lockstep_graph(rtp1_config, tmp_path):
    """Real nodes, lockstep: the plant carries 900 kg, the CNC announced 720 kg at the wrong
    cog; with `workpiece_estimation` set through SetParameters the controller takes the
    estimate, publishes it on controller/workpiece_estimate and stays ready."""
    g = Graph(rtp1_config, initial_state="landed", record_dir=tmp_path)
    try:
        estimates = []
        g.probe.create_subscription(
            Float64MultiArray, "controller/workpiece_estimate",
            lambda m: estimates.append(WORKPIECE.unpack(m).values.copy()), LATCHED_QOS)
        plant_pub = g.probe.create_publisher(Float64MultiArray, "plant_sim/workpiece",
                                             LATCHED_QOS)
        mass, cog, inertia = WORKPIECE_900
        plant_pub.publish(WORKPIECE.pack(np.array([mass, *cog, *inertia]), 0, 0.0, 0.0))
        g.run_until(lambda: g.plant_node.plant.model.payload_mass_kg == mass, 30)
        results = g.set_controller_parameters(**{
            "workpiece.mass_kg": 720.0, "workpiece.cog_m": [0.0, 0.0, 0.15],
            "workpiece.inertia_kgm2": [60.0, 70.0, 0.0], "workpiece_estimation": True})
        assert all(r.successful for r in results), [r.reason for r in results]
        assert g.trigger("levitate").success
        g.run_until(lambda: bool(estimates), 120)
        side = g.controller.side
        g.run_samples(400)
        assert side.state is MachineState.READY
        assert len(side.workpiece_updates) == 1
        published = estimates[-1]
        assert abs(published[0] - mass) < 9.0, published
        assert np.all(np.abs(published[1:3] - cog[:2]) < 2e-3), published
        np.testing.assert_allclose(published[3:], (0.15, 60.0, 70.0, 0.0), atol=1e-6)
        assert abs(side.model.payload_mass_kg - published[0]) < 1e-9
        truth = g.truth.array()
        seq = np.array(g.truth.seq)
        k_update = side.workpiece_updates[0][0]
        after, before = seq > k_update, (seq <= k_update) & (seq > k_update - 400)
        assert (np.abs(truth[after, :3]).max() < np.abs(truth[before, :3]).max() + 2e-6)
    finally:
        g.close()


def test_amb_sim_workpiece_estimation_flag(capsys):
    """`amb sim --workpiece-estimation`: the estimate in the JSON summary, with the excursion
    against the same run without estimation."""
    from amb_bringup.cli import main

    code = main(["sim", "--added-mass", "900", "--added-mass-cog", "0.05", "-0.03", "0.15",
                 "--announced-mass", "720", "--workpiece-estimation", "--duration", "1.0",
                 "--seed", "3"])
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary["outcome"] == "stable" and summary["final_state"] == "ready"
    (estimate,) = summary["workpiece_estimates"]
    assert abs(estimate["mass_kg"] - 900.0) < 9.0
    np.testing.assert_allclose(estimate["cog_m"], (0.05, -0.03, 0.15), atol=2e-3)
    assert summary["announced_mass_kg"] == 720.0
    assert 0.0 < summary["workpiece_estimation_excursion"] < 3e-6
