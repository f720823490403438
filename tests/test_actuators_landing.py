"""Landing currents (`amb_actuators.landing`) and the actuators' hand-over to them
(`ActuatorSide`): closed-form checks of the bias, the counter-pulse and the holding-force mean."""

from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.linalg import expm

from amb_actuators.composition import HOLD_BLOCK_SAMPLES, ActuatorSide
from amb_actuators.landing import LandingCurrents
from amb_model import force_law as fl
from amb_model import holding_force_q, load_table

ROOT = Path(__file__).resolve().parents[1]
MODELS = [load_table(ROOT / "config" / f"rtp{k}.yaml") for k in (1, 2)]


@pytest.fixture(params=MODELS, ids=lambda m: m.name)
def model(request):
    # a workpiece off the axis and above B: M couples translation and tilt
    return request.param.with_payload(900.0, (0.05, -0.03, 0.15), (60.0, 60.0, 0.0))


def coil_force_q(model, currents):
    """Generalised force of the currents beyond the magnets' own at q = 0 (8)."""
    law = (model.a, model.h0, model.k1, model.k2)
    gap = model.actuator_gap(np.zeros(5))
    return model.A_actuators.T @ (fl.hybrid_force(currents, gap, *law)
                                  - fl.hybrid_force(np.zeros(10), gap, *law))


def test_the_bias_is_a_pure_translation(model):
    """F_land - F_hold(0) = M a_land: no angular acceleration, wherever the cog is."""
    landing = LandingCurrents(model, down_force_fraction=0.1, radial_force_fraction=0.02)
    accel = np.linalg.solve(model.mass_matrix, coil_force_q(model, landing.currents_a)
                            - holding_force_q(model))
    g = model.gravity_m_s2
    assert_allclose(accel, [-0.02 * g, -0.02 * g, -0.1 * g, 0.0, 0.0], atol=1e-3 * g)


def test_a_measured_holding_force_replaces_the_models(model):
    hold = holding_force_q(model) + np.array([50.0, -30.0, 400.0, 20.0, -10.0])
    landing = LandingCurrents(model).replaced(hold_force_q=hold)
    bias = LandingCurrents(model).force_q - holding_force_q(model)
    assert_allclose(landing.force_q, hold + bias)
    assert_allclose(coil_force_q(model, landing.currents_a), landing.force_q, rtol=1e-6,
                    atol=1e-3)
    with pytest.raises(ValueError, match="hold_force_q"):
        LandingCurrents(model, hold_force_q=[1.0, 2.0])


@pytest.mark.parametrize("held", [1, 2, 4, 6])
def test_the_counter_pulse_takes_the_kick_out_of_the_unstable_modes(model, held):
    """M q'' = K_s q + F from rest, exact (the matrix exponential of the state space): a kick
    F for `held` samples, then the counter-pulse as long; the state left has nothing along the
    unstable eigenvectors, where the kick alone left a part that grows as e^(p t)."""
    t1 = held * model.sample_time_s
    kick = np.array([-1800.0, 800.0, 3000.0, 300.0, -150.0])
    landing = LandingCurrents(model, kick_q=kick, kick_s=t1)
    assert landing.counter_s == t1
    m_inv = np.linalg.inv(model.mass_matrix)
    a = np.block([[np.zeros((5, 5)), np.eye(5)], [m_inv @ model.stiffness_q, np.zeros((5, 5))]])
    b = np.vstack([np.zeros((5, 5)), m_inv])

    def step(x, force):   # exact for a constant force over t1
        aug = expm(np.block([[a, b @ force[:, None]], [np.zeros((1, 11))]]) * t1)
        return aug[:10, :10] @ x + aug[:10, 10]

    # what the pulse adds to the landing's own force (common to both, left out here)
    counter = (coil_force_q(model, landing.counter_currents_a)
               - coil_force_q(model, landing.currents_a))
    kicked = step(np.zeros(10), kick)
    countered = step(kicked, counter)
    lam, vec = np.linalg.eig(a)
    left = np.linalg.inv(vec)   # rows: the modes' components
    unstable = lam.real > 1.0
    before = np.abs(left[unstable] @ kicked)
    after = np.abs(left[unstable] @ countered)
    assert np.all(after < 1e-4 * before.max())


def test_a_kick_held_longer_than_the_instability_gets_no_counter_pulse(model):
    landing = LandingCurrents(model, kick_q=np.ones(5), kick_s=0.03)   # 30 ms wall watchdog
    assert landing.counter_s == 0.0
    assert_allclose(landing.current_ref(0.0), landing.currents_a)


def test_actuator_side_hands_over_from_the_mean_command(model):
    """The holding force is the mean command of a block of samples near q = 0; the
    watchdog's landing starts from it with the counter-pulse of the last command, held for
    the samples before the watchdog fired."""
    side = ActuatorSide(model, timeout_samples=4)
    rng = np.random.default_rng(0)
    hold = holding_force_q(model) + np.array([80.0, -40.0, 300.0, 25.0, -15.0])
    noise = rng.normal(0.0, 900.0, (HOLD_BLOCK_SAMPLES, 5))
    noise -= noise.mean(axis=0)
    q = np.zeros(5)
    for k in range(HOLD_BLOCK_SAMPLES):
        side.on_position(k, q)
        side.on_command(k, hold + noise[k])
    assert_allclose(side.hold_force_q, hold, atol=1e-9)
    # a block that leaves the band near q = 0 is not averaged
    far = np.array([0.0, 0.0, -0.5 * model.clearance_q_m[2], 0.0, 0.0])
    n = HOLD_BLOCK_SAMPLES
    for k in range(n, 2 * n):
        side.on_position(k, far if k == n + 3 else q)
        side.on_command(k, hold + 1000.0)
    assert_allclose(side.hold_force_q, hold, atol=1e-9)
    last = hold + np.array([-1800.0, 800.0, 3000.0, 300.0, 0.0])
    side.on_position(2 * n, q)
    side.on_command(2 * n, last)
    fired = None
    k = 2 * n
    while fired is None:
        k += 1
        currents, fired = side.on_position(k, q)
    assert "no command for 5 samples" in fired
    held = k - 2 * n - 1
    assert held == 4
    expected = LandingCurrents(model, hold_force_q=hold, kick_q=last - hold,
                               kick_s=held * model.sample_time_s)
    assert_allclose(currents, expected.counter_currents_a)
    assert expected.counter_s == held * model.sample_time_s
    after = round(expected.counter_s / model.sample_time_s)
    assert_allclose(side.on_position(k + after, q)[0], expected.currents_a)


def test_a_new_workpiece_forgets_the_mean(model):
    side = ActuatorSide(model)
    for k in range(HOLD_BLOCK_SAMPLES):
        side.on_position(k, np.zeros(5))
        side.on_command(k, holding_force_q(model))
    assert side.hold_force_q is not None
    lighter = MODELS[0].with_payload(500.0)
    side.set_model(lighter)
    assert side.hold_force_q is None
    assert side.landing.model is lighter
