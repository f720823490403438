"""A failed coil pair, the cores (README "A failed coil pair"): closed-form checks of the
allocation over the remaining pairs, the plant's fault modes and the current residual."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from amb_actuators.coil_fault import CoilFaultSettings, CoilMonitor, force_envelope
from amb_actuators.core import ActuatorAllocator
from amb_model import holding_force_q, load_table
from amb_model.allocation import (
    bounded_minimum_norm,
    controllable_dof,
    reduced_allocation,
)
from amb_model.configs import config_path
from amb_model.force_law import force_increment_range, hybrid_force
from amb_plant_sim.plant import CoilFault, Plant, PlantOptions


@pytest.fixture(scope="module", params=["rtp1", "rtp2"])
def model(request):
    return load_table(config_path(request.param))


@pytest.mark.parametrize("pair", range(8))
def test_nine_pairs_make_every_generalised_force_by_minimum_norm(model, pair):
    a = np.array(model.A_actuators)
    j = reduced_allocation(a, [pair])
    keep = [i for i in range(10) if i != pair]
    assert_allclose(j[pair], 0.0)
    assert_allclose(a.T @ j, np.eye(5), atol=1e-12)                          # A^T J = I (3)
    a_r = a[keep]
    assert_allclose(j[keep], a_r @ np.linalg.inv(a_r.T @ a_r), atol=1e-12)   # A_r (A_r^T A_r)^-1
    assert controllable_dof(a, [pair]).all()


def test_losing_the_only_centering_pair_of_an_axis_leaves_it_uncontrollable(model):
    a = np.array(model.A_actuators)
    assert list(controllable_dof(a, [8])) == [False, True, True, True, True]
    assert list(controllable_dof(a, [9])) == [True, False, True, True, True]
    assert not force_envelope(model, [8], np.zeros(10), holding_force_q(model), 0.8)[0]


def test_bounded_minimum_norm_holds_a_pair_at_its_bound_and_the_others_make_the_rest(model):
    a = np.array(model.A_actuators)
    f_q = np.array([0.0, 0.0, 8000.0, 500.0, -300.0])
    free = np.ones(10, bool)
    free[3] = False
    inf = np.full(10, np.inf)
    f, held, unmet = bounded_minimum_norm(a, f_q, -inf, inf, free)
    assert not held.any() and f[3] == 0.0
    assert_allclose(unmet, 0.0, atol=1e-9)
    assert_allclose(f, reduced_allocation(a, [3]) @ f_q, atol=1e-9)
    hi = np.full(10, 0.9 * f[free].max())         # the most loaded pair cannot take its share
    f2, held2, unmet2 = bounded_minimum_norm(a, f_q, -hi, hi, free)
    assert held2.sum() >= 1 and np.all(f2 <= hi + 1e-9) and f2[3] == 0.0
    assert_allclose(unmet2, 0.0, atol=1e-6)       # the others still make it all


@pytest.mark.parametrize("linear", [False, True])
def test_currents_with_a_failed_pair_make_the_command_at_the_gap(model, linear):
    """The stuck pair's force is accounted for, the others make the rest; no current is asked
    of the failed pair; the force law (8) at the measured gap gives back F_q."""
    alloc = ActuatorAllocator(model, linear=linear)
    alloc.set_failed(model, [2])
    q = np.array([5e-6, -3e-6, 10e-6, 20e-6, -15e-6])
    f_q = np.array([300.0, -200.0, 3000.0, 400.0, -250.0])
    i_failed = np.zeros(10)
    i_failed[2] = 12.0                                          # stuck at 12 A
    current, saturated = alloc.currents_with_failed(f_q, q, i_failed)
    assert current[2] == 0.0 and not saturated.any()
    current = current.copy()
    current[2] = 12.0
    d = np.array(model.d_op_m) + np.array(model.A_actuators) @ q
    if linear:
        f_pair = np.array(model.k_i_pair) * current
    else:
        law = (model.a, model.h0, model.k1, model.k2)
        f_pair = hybrid_force(current, d, *law) - hybrid_force(np.zeros(10), d, *law)
    assert_allclose(np.array(model.A_actuators).T @ f_pair, f_q, rtol=1e-9, atol=1e-6)


def test_the_allocation_respects_the_current_limits(model):
    alloc = ActuatorAllocator(model)
    alloc.set_failed(model, [0])
    _, hi = force_increment_range(model.d_op_m, model.current_limit_a, model.a, model.h0,
                                  model.k1, model.k2)
    f_q = np.array([0.0, 0.0, 6.0 * hi[1], 0.0, 0.0])           # more than six pairs' worth
    current, saturated = alloc.currents_with_failed(f_q, np.zeros(5), np.zeros(10))
    assert np.all(np.abs(current) <= np.array(model.current_limit_a) + 1e-9)
    assert saturated.any()


def test_the_plant_fault_modes(model):
    plant = Plant(model, PlantOptions(noise_std_m=0.0, coil_faults=(
        CoilFault(1, "open", start_s=0.01), CoilFault(4, "stuck", start_s=0.01),
        CoilFault(6, "stuck", start_s=0.01, magnitude=-5.0))))
    plant.reset()
    ref = np.full(10, 3.0)
    for _ in range(20):
        plant.step(ref)
    held = plant.coil_current[4]
    for k in range(40):
        plant.step(ref * (1 + 0.1 * np.sin(k)))
        assert plant.coil_current[1] == pytest.approx(0.0, abs=1e-9)
        assert plant.coil_current[4] == pytest.approx(held, abs=1e-9)
        assert plant.coil_current[6] == pytest.approx(-5.0, abs=1e-9)
    assert abs(plant.coil_current[0] - 3.0) < 0.5                         # the others follow
    with pytest.raises(ValueError, match="CoilFault.kind"):
        CoilFault(0, "shorted", 0.0)
    with pytest.raises(ValueError, match="CoilFault.pair"):
        CoilFault(10, "open", 0.0)
    with pytest.raises(TypeError):
        plant.inject_coil_fault("open")


@pytest.mark.parametrize("kind", ["open", "stuck"])
def test_the_residual_finds_the_pair_and_nothing_else(model, kind):
    """Random references through the plant's own current loop: no residual while every pair
    follows (5 seeds of references); after the fault, that pair within 20 ms."""
    plant = Plant(model, PlantOptions(noise_std_m=0.0, coil_faults=(
        CoilFault(7, kind, start_s=0.05),)))
    for seed in range(5):
        rng = np.random.default_rng(seed)
        plant.reset(landed=True)     # resting on the bearings: the cheap step
        monitor = CoilMonitor(model, CoilFaultSettings())
        limit = np.array(model.current_limit_a)
        pair_7 = np.zeros(10)            # M8 asked for 15 % of its limit, noise of 15 % on it
        found = None
        for k in range(200):
            failed = monitor.measured(k, plant.coil_current)
            if failed:
                assert failed == [7] and found is None
                found = k
            pair_7[7] = 0.15 + 0.15 * rng.standard_normal()
            ref = limit * (0.05 * rng.standard_normal(10) + pair_7)
            monitor.sent(k, ref)
            plant.step(ref)
        assert found is not None and 100 < found <= 100 + 40, (seed, found)   # 20 ms
        assert monitor.failed == {7: kind}


def test_realtime_latency_is_no_fault_when_the_plant_says_which_reference_it_followed(model):
    """Realtime: a reference reaches the coils 1-8 samples after it was sent, varying, and the
    coils hold the newest that came. With the seq of the reference applied (what the plant node
    publishes in `plant_sim/currents`) nothing is flagged over 3 seeds, and an open pair still
    is; from the delay model alone (a board that does not say) the jitter is taken for faults."""
    plant = Plant(model, PlantOptions(noise_std_m=0.0, command_delay_samples=0))
    limit = np.array(model.current_limit_a)
    for seed in range(3):
        rng = np.random.default_rng(seed)
        plant.reset(landed=True)
        plant.inject_coil_fault(CoilFault(2, "open", start_s=100 * model.sample_time_s))
        exact, guessed = CoilMonitor(model), CoilMonitor(model)
        sent, applied, flagged = [], -1, []
        for k in range(150):
            i_meas = plant.coil_current
            flagged += exact.measured(k, i_meas, applied)
            guessed.measured(k, i_meas)
            ref = limit * (0.1 * rng.standard_normal(10) + 0.1)
            exact.sent(k, ref)
            guessed.sent(k, ref)
            sent.append(ref)
            # the graph takes 1-8 samples; the coils hold the newest reference that came
            applied = max(applied, k + 1 - int(rng.integers(1, 9)))
            plant.step(sent[applied] if applied >= 0 else np.zeros(10))
        assert flagged == [2], (seed, flagged)
        assert exact.detected_seq[2] <= 100 + 40                # 20 ms
        assert set(guessed.failed) - {2}, seed          # false ones without the seq


@pytest.mark.parametrize("delay", [1, 2])
def test_lost_samples_are_no_fault_when_the_board_says_which_reference_it_followed(model,
                                                                                 delay):
    """A host that skips samples under load (5 % lost, bursts of 1-3): it neither measures nor
    answers them, and the board applies the answer to sample k over [t_(k+d), t_(k+d+1)],
    holding the last one where it is missing. With the seq the board reports for the samples
    that came, the residual's model steps over each gap with the references the board held
    at the nominal delay: its residual stays at rounding (the plant's own loop) and nothing is
    flagged over 3 seeds of references that vary by 10 % of the limit every sample. (Stepped
    with the reference of the sample before, as without delay, the residual after a gap was
    15-16 % of the limit, five times the threshold.)"""
    plant = Plant(model, PlantOptions(noise_std_m=0.0, command_delay_samples=0))
    limit = np.array(model.current_limit_a)
    for seed in range(3):
        rng = np.random.default_rng(seed)
        plant.reset(landed=True)
        monitor = CoilMonitor(model, CoilFaultSettings(delay_samples=delay))
        lost = rng.random(400) < 0.05
        for k in np.flatnonzero(lost):
            lost[k:k + int(rng.integers(1, 4))] = True
        answers, applied, flagged, worst = {}, -1, [], 0.0
        for k in range(400):
            if not lost[k]:
                flagged += monitor.measured(k, plant.coil_current, applied)
                worst = max(worst, float(np.max(np.abs(monitor.residual_a) / limit)))
                answers[k] = limit * (0.1 * rng.standard_normal(10) + 0.1)
                monitor.sent(k, answers[k])
            if k - delay in answers:               # else the coils hold the one they had
                applied = k - delay
            plant.step(answers[applied] if applied >= 0 else np.zeros(10))
        assert lost.sum() > 20
        assert worst <= 1e-9, (seed, worst)
        assert flagged == [], (seed, flagged)
