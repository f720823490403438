"""Plant.step against scipy.integrate.solve_ivp on Plant.derivative, sampling and options."""

from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.integrate import solve_ivp

from amb_model import TableModel, load_table
from amb_plant_sim import Plant, PlantOptions

ROOT = Path(__file__).resolve().parents[1]
RTP1 = load_table(ROOT / "config" / "rtp1.yaml")


def _pd_currents(model, q, dq, omega=150.0, zeta=0.5):
    """A stabilising truth-state PD in generalised forces, allocated linearly."""
    m = model.mass_matrix
    f = (-(model.gravity_q + model.magnet_force_q0)
         - (model.stiffness_q + omega**2 * m) @ q - 2 * zeta * omega * m @ dq)
    return (model.J_BAF @ f) / model.k_i_pair


def _ivp_step(plant, x, i_applied, f_dist, h):
    sol = solve_ivp(lambda t, y: plant.derivative(t, y, i_applied, f_dist), (0.0, h), x,
                    method="DOP853", rtol=1e-11, atol=1e-16)
    assert sol.success
    return sol.y[:, -1]


# relative position error allowed; measured 2.2e-4, 1.5e-3, 1.2e-4: the first-order loop's
# current has a kink at every sample instant, which the remainder's linear-in-time model of the
# period (second-order accurate, see test_open_loop_run_converges_with_second_order) follows least
@pytest.mark.parametrize("current_loop, rtol", [("second_order", 5e-4), ("first_order", 3e-3),
                                                ("ideal", 5e-4)])
def test_closed_loop_50ms_agrees_with_solve_ivp(current_loop, rtol):
    """Nonlinear force law, current loop, sensor filter, disturbance: 100 samples, each side
    closing the same sampled PD loop on its own state."""
    model = RTP1
    plant = Plant(model, PlantOptions(current_loop=current_loop, noise_std_m=0.0,
                                      command_delay_samples=0))
    plant.reset(q=[1e-5, -2e-5, 3e-5, 2e-5, -1e-5])
    lay = plant.layout
    x = plant.x
    f_dist = np.array([300.0, 0.0, -2000.0, 100.0, 0.0])
    h = model.sample_time_s
    err = np.zeros(lay.size)
    scale = np.zeros(lay.size)
    for _ in range(100):
        i_plant = _pd_currents(model, plant.q, plant.dq)
        i_ivp = _pd_currents(model, x[lay.q], x[lay.dq])
        plant.step(i_plant, f_dist)
        x = _ivp_step(plant, x, i_ivp, f_dist, h)
        assert not plant.contact_force_q.any()
        err = np.maximum(err, np.abs(plant.x - x))
        scale = np.maximum(scale, np.abs(x))
    q_amp = scale[lay.q].max()
    assert q_amp > 5e-5                              # a non-trivial trajectory (m, rad)
    assert err[lay.q].max() < rtol * q_amp
    assert err[lay.dq].max() < 2 * rtol * scale[lay.dq].max()
    if current_loop != "ideal":
        assert err[lay.current].max() < 2 * rtol * scale[lay.current].max()
    assert err[lay.sensor].max() < rtol * scale[lay.sensor].max()


def _open_loop_error(sample_time_s, force_law="nonlinear", duration=0.005):
    model = TableModel(RTP1.config.replace({"sample_time_s": sample_time_s}))
    plant = Plant(model, PlantOptions(force_law=force_law, noise_std_m=0.0,
                                      command_delay_samples=0))
    plant.reset(q=[1e-6, -2e-6, 3e-6, 2e-6, -1e-6])
    x = plant.x
    for k in range(round(duration / sample_time_s)):
        i = 2.0 * np.sin(2 * np.pi * 200 * k * sample_time_s + np.arange(10))
        plant.step(i)
        x = _ivp_step(plant, x, i, None, sample_time_s)
    lay = plant.layout
    return np.abs(plant.q - x[lay.q]).max(), np.abs(x[lay.q]).max()


def test_open_loop_run_converges_with_second_order():
    err_h, amp = _open_loop_error(0.0005)
    err_h2, _ = _open_loop_error(0.00025)
    assert amp > 5e-5
    assert err_h < 5e-4 * amp
    assert 3.0 < err_h / err_h2 < 5.0                # second order: 4x per halving


def test_linear_force_law_is_exact():
    err, amp = _open_loop_error(0.0005, force_law="linear")
    assert err < 1e-8 * amp


def test_command_delay_shifts_the_input_by_one_sample():
    i1 = np.linspace(-5, 5, 10)
    runs = {}
    for delay, commands in ((0, [np.zeros(10), i1, np.zeros(10)]),
                            (1, [i1, np.zeros(10), np.zeros(10)])):
        plant = Plant(RTP1, PlantOptions(command_delay_samples=delay, noise_std_m=0.0))
        states = []
        for command in commands:
            plant.step(command)
            states.append(plant.x)
        runs[delay] = np.array(states)
    assert_allclose(runs[1], runs[0], rtol=0, atol=1e-20)
    plant = Plant(RTP1)                                # config default: one sample
    plant.step(i1)
    assert not plant.i_applied.any() and not plant.coil_current.any()   # over [t_0, t_1]
    plant.step(np.zeros(10))
    assert_allclose(plant.i_applied, i1)                                # over [t_1, t_2]


def test_current_reference_is_clipped_and_validated():
    plant = Plant(RTP1, PlantOptions(command_delay_samples=0, current_loop="ideal"))
    plant.step(np.full(10, 1e4))
    assert_allclose(plant.i_applied, RTP1.current_limit_a)
    with pytest.raises(ValueError, match="i_ref"):
        plant.step(np.zeros(9))
    with pytest.raises(ValueError, match="i_ref"):
        plant.step(np.r_[np.zeros(9), np.nan])
    with pytest.raises(ValueError, match="f_disturbance_q"):
        plant.step(np.zeros(10), np.zeros(4))
    with pytest.raises(ValueError, match="current_loop"):
        PlantOptions(current_loop="third_order")


def test_sampling_noise_offset_quantisation():
    offset = np.linspace(-1e-6, 1e-6, 6)
    opts = PlantOptions(noise_std_m=0.0, quantisation_m=0.0, sensor_offset_m=offset)
    plant = Plant(RTP1, opts)
    q = np.array([1e-5, -1e-5, 2e-5, 1e-5, 0.0])
    plant.reset(q=q)
    assert_allclose(plant.sample(), RTP1.C_sensors @ q + offset, rtol=1e-12)
    # config defaults: 0.5 um RMS noise, 0.1 um quantisation, seeded and repeatable
    plant = Plant(RTP1)
    samples = []
    for _ in range(2000):
        samples.append(plant.sample())
        assert_allclose(plant.sample(), samples[-1])     # same k, same sample
        plant.k += 1                                     # sampling only, the rotor at rest
    samples = np.array(samples)
    assert_allclose(samples.std(axis=0), RTP1.sensor_noise_std_m, rtol=0.1)
    steps = samples / RTP1.sensor_quantisation_m
    assert_allclose(steps, np.round(steps), atol=1e-6)
    plant.reset()
    assert_allclose(plant.sample(), samples[0])
    other = Plant(RTP1, PlantOptions(seed=1))
    assert not np.allclose(other.sample(), samples[0])


def test_sensor_filter_off_samples_the_pose():
    plant = Plant(RTP1, PlantOptions(sensor_filter=False, noise_std_m=0.0, quantisation_m=0.0))
    assert plant.layout.size == 30
    q = np.array([0.0, 0.0, 3e-5, 0.0, 0.0])
    plant.reset(q=q)
    plant.step(np.zeros(10))
    assert_allclose(plant.sample(), RTP1.C_sensors @ plant.q)
    assert Plant(RTP1, PlantOptions(current_loop="ideal")).layout.size == 16


def test_set_model_keeps_the_state_and_changes_the_dynamics():
    plant = Plant(RTP1, PlantOptions(noise_std_m=0.0))
    plant.reset(q=[0, 0, 1e-6, 0, 0])
    for _ in range(5):
        plant.step(np.zeros(10))
    x = plant.x
    k = plant.k
    heavy = RTP1.with_payload(1000.0, (0.0, 0.0, 0.3))
    plant.set_model(heavy)
    assert_allclose(plant.x, x)
    assert plant.k == k and plant.model is heavy
    dx = plant.derivative(0.0, x, np.zeros(10))
    lay = plant.layout
    assert dx[lay.dq][2] < -2.0      # about 1000 kg * g more on the same magnets
    plant.step(np.zeros(10))
    assert plant.dq[2] < x[lay.dq][2]


@pytest.mark.parametrize("current_loop", ["second_order", "ideal"])
def test_discretisations_by_squaring_agree_with_one_expm_per_block_length(current_loop):
    """The 11 block lengths of a contact set come from one expm and squarings; each agrees with
    its own expm of the generator, with the ramp normalised to 0 -> 1 over the block (relative
    to each column's largest entry: measured 3e-13 at most)."""
    from scipy.linalg import expm
    plant = Plant(RTP1, PlantOptions(current_loop=current_loop))
    n = plant._n
    contact = np.zeros(20, dtype=bool)
    contact[[0, 3, 17]] = True
    powers, ni, _ = plant._exponentials(contact)
    big, _, _ = plant._augmented(contact)
    ramp = slice(n + ni + 5, None)
    for level, units in enumerate(2 ** np.arange(11)):
        h = RTP1.sample_time_s * units / 1024
        scaled = big.copy()
        scaled[n + ni:n + ni + 5, ramp] /= h               # the ramp 0 -> 1 over h
        direct = expm(scaled * h)[:n]
        squared = powers[level][:n].copy()
        squared[:, ramp] /= h
        scale = np.abs(direct).max(axis=0)
        assert np.all(np.abs(squared - direct) <= 1e-10 * scale), units
