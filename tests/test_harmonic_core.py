"""The harmonic feed-forward's core (amb_controller.harmonic): closed forms, settings, the
fade, bad input."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from amb_controller.harmonic import (
    HARMONIC_PARAMETERS,
    HarmonicFeedforward,
    HarmonicParameterError,
    HarmonicSettings,
    SpindleError,
    adaptation_rates,
    harmonic_orders,
    loop_response,
    notch_change,
    plan_tuning,
)
from amb_controller.parameters import ControllerSettings
from amb_model import load_table
from amb_model.configs import config_path


@pytest.fixture(scope="module")
def model():
    return load_table(config_path("rtp1"))


def test_orders_are_the_spindle_and_tooth_harmonics_without_repeats():
    s = HarmonicSettings(spindle_harmonics=2, tooth_harmonics=2)
    np.testing.assert_array_equal(harmonic_orders(6, s), [1, 2, 6, 12])
    np.testing.assert_array_equal(harmonic_orders(2, s), [1, 2, 4])      # drill: 2 lips
    np.testing.assert_array_equal(harmonic_orders(0, s), [1, 2])
    assert harmonic_orders(3, HarmonicSettings(spindle_harmonics=0, tooth_harmonics=1)).tolist() \
        == [3]


def test_loop_response_is_the_disturbance_compliance_22_times_the_chain(model):
    """Closed form with the full mass matrix in the law (decoupled, one T_sigma): the loop is
    M (s^2 + c(s)) q = F, so q/F = M^-1 8 T^3 s / (8T^3 s^3 + 8T^2 s^2 + 4T s + 1) (22), times
    delay and hold, the current loop (9) of the input DOF and the sensor filter."""
    t = 5e-3
    settings = ControllerSettings(mode="decoupled", t_sigma_s=t)
    omega = 2 * np.pi * np.array([3.0, 10.0, 60.0])
    p = loop_response(model, settings, omega)
    s = 1j * omega[:, None, None]
    shape = 8 * t ** 3 * s / (8 * t ** 3 * s ** 3 + 8 * t ** 2 * s ** 2 + 4 * t * s + 1)
    t_f = np.asarray(model.current_time_constant_q_s)[None, None, :] / 2
    chain = (np.exp(-s * (model.command_delay_samples + 0.5) * model.sample_time_s)
             / (1 + 2 * t_f * s + 2 * (t_f * s) ** 2) / (1 + s * model.sensor_filter_s))
    expected = np.linalg.inv(model.mass_matrix)[None] * shape * chain
    np.testing.assert_allclose(p, expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())


def test_one_harmonic_converges_to_minus_the_disturbance_on_the_model_itself(model):
    """The core against its own P: e = Re(P (theta + D) e^{j phi}) per sample. After the first
    revolution (the mean fills) the error phasor decays as exp(-rate t)."""
    settings = HarmonicSettings(spindle_harmonics=1, tooth_harmonics=0, adaptation_s=0.2)
    law = ControllerSettings(t_sigma_s=5e-3)
    ff = HarmonicFeedforward(model, law, settings)
    ff.set_spindle(600.0, 0)                                   # 10 Hz
    p = loop_response(model, law, [2 * np.pi * 10.0])[0]
    d = np.array([100.0, -50.0, 20.0, 5.0, 0.0]) * np.exp(0.7j)  # the cutting force phasor
    f = np.zeros(5)
    t_s = model.sample_time_s
    for k in range(round(5.0 / t_s)):
        if k % 100 == 0:
            ff.set_spindle(600.0, 0)
        phi = 2 * np.pi * 10.0 * (k + 1) * t_s     # the core's phase after this sample's step
        e = (p @ (ff.theta[0] + d) * np.exp(1j * phi)).real if ff.theta.size else np.zeros(5)
        f = ff.update(e)
    assert f is not None
    residual = np.abs(ff.theta[0] + d).max() / np.abs(d).max()
    rate = ff.rates[0]
    assert 0.2 < rate <= 1 / 0.2                               # the rise bound slows it
    assert residual < 2 * np.exp(-rate * (5.0 - 0.1 - 0.05))   # minus a revolution, its lag
    assert residual < 0.1                                      # -20 dB within 5 s


def test_the_rates_keep_the_predicted_sensitivity_rise_within_the_bound(model):
    law = ControllerSettings(t_sigma_s=5e-3)
    settings = HarmonicSettings(max_sensitivity_rise_db=0.5, adaptation_s=0.05)
    orders = np.array([1, 2, 6])
    rates = adaptation_rates(model, law, 10.0, orders, settings)
    assert np.all(rates < 1 / 0.05)                           # the bound, not the cap, decides
    for m, rate in zip(orders, rates):
        w0 = 2 * np.pi * 10.0 * m
        grid = w0 + np.linspace(-40.0, 40.0, 161) + 0.1
        rise = notch_change(model, law, w0, rate, 0.1, grid)
        assert 20 * np.log10(rise.max()) <= 0.5 + 0.05
        faster = notch_change(model, law, w0, 3 * rate, 0.1, grid)
        assert 20 * np.log10(faster.max()) > 0.5                # and it is not far from it


def test_silence_fades_the_feedforward_out_and_forgets_it(model):
    settings = HarmonicSettings(silence_s=0.05, fade_s=0.1)
    ff = HarmonicFeedforward(model, ControllerSettings(), settings)
    ff.set_spindle(1200.0, 4)
    rng = np.random.default_rng(0)
    for k in range(400):
        if k % 50 == 0:
            ff.set_spindle(1200.0, 4)                          # the CNC, every 25 ms
        ff.update(1e-6 * rng.standard_normal(5) + 2e-6 * np.cos(2 * np.pi * 20 * k * 5e-4))
    assert ff.live and ff.gain == 1.0 and np.abs(ff.theta).max() > 0
    steps = 0
    while ff.update(np.zeros(5)) is not None:
        steps += 1
        assert steps < 1000
    t_s = model.sample_time_s
    # silent silence_s after the last message (50 samples before), then fade_s to zero
    assert steps * t_s == pytest.approx(settings.silence_s + settings.fade_s - 50 * t_s,
                                        abs=2 * t_s)
    assert not ff.live and ff.gain == 0.0 and not ff.theta.any()


def test_speed_zero_and_disabling_fade_out_and_a_message_brings_it_back(model):
    ff = HarmonicFeedforward(model, ControllerSettings(), HarmonicSettings(fade_s=0.01))
    ff.set_spindle(600.0, 6)
    assert ff.live
    ff.set_spindle(0.0, 6)
    assert not ff.live
    ff.set_spindle(600.0, 6)
    ff.apply(HarmonicSettings(enabled=False))
    assert not ff.live
    assert ff.update(np.ones(5)) is None                     # nothing adapted yet: nothing out


@pytest.mark.parametrize("speed, teeth", [(-1.0, 2), (math.nan, 2), (math.inf, 2), (1e6, 2),
                                          (600.0, 2.5), (600.0, -1), (600.0, 1000)])
def test_a_bad_spindle_message_is_refused_and_the_previous_speed_stays(model, speed, teeth):
    ff = HarmonicFeedforward(model, ControllerSettings())
    ff.set_spindle(600.0, 6)
    with pytest.raises(SpindleError):
        ff.set_spindle(speed, teeth)
    assert (ff.speed_rpm, ff.teeth) == (600.0, 6)


@pytest.mark.parametrize("changes", [{"adaptation_s": 0.0}, {"spindle_harmonics": -1},
                                     {"tooth_harmonics": 2.0}, {"fade_s": math.nan},
                                     {"force_fraction": 1.5}, {"enabled": "yes"},
                                     {"max_frequency_hz": 1e4}])
def test_bad_settings_are_refused_with_the_parameter_name(changes):
    with pytest.raises(HarmonicParameterError, match=f"harmonic.{next(iter(changes))}"):
        HarmonicSettings(**changes).validated()


def test_parameters_round_trip_through_the_settings():
    defaults = {spec.name: spec.default for spec in HARMONIC_PARAMETERS}
    assert HarmonicSettings.from_parameters(defaults) == HarmonicSettings()
    changed = HarmonicSettings.from_parameters({"harmonic.adaptation_s": 0.5,
                                                "harmonic.tooth_harmonics": 3})
    assert changed.adaptation_s == 0.5 and changed.tooth_harmonics == 3
    for spec in HARMONIC_PARAMETERS:
        assert not spec.read_only and spec.description


def test_a_deferred_retune_without_orders_is_installed_at_once():
    """Deferred: a tuning without orders (the spindle stopped, or below MIN_SPINDLE_RPM) has
    nothing to compute, so it is installed at once (no worker process at the start of every
    realtime run) and a pending retune it replaces is no longer asked for."""
    model = load_table(config_path("rtp1"))
    law = ControllerSettings().validated(model)
    harmonic = HarmonicFeedforward(model, law, deferred=True)
    assert harmonic.pending is None
    harmonic.set_loop(model, law)
    assert harmonic.pending is None
    harmonic.set_spindle(600.0, 6)
    assert harmonic.pending is not None and harmonic.orders.size == 0
    harmonic.set_spindle(0.0, 6)
    assert harmonic.pending is None and harmonic.orders.size == 0
    harmonic.set_spindle(600.0, 6)
    harmonic.install(plan_tuning(*harmonic.pending))
    assert harmonic.orders.size > 0
    harmonic.set_spindle(0.0, 6)          # stopped: off at once, not after a worker's answer
    assert harmonic.pending is None and harmonic.orders.size == 0


def test_a_deferred_retune_waits_for_its_install_and_gives_the_same_tuning():
    """Deferred (a realtime node): a speed change only asks for the retune (`pending`, the
    arguments of `plan_tuning`, picklable for a worker process) and the present tuning stays;
    installing plan_tuning(*pending) gives what the immediate retune gives."""
    model = load_table(config_path("rtp1"))
    law = ControllerSettings().validated(model)
    now = HarmonicFeedforward(model, law)
    later = HarmonicFeedforward(model, law, deferred=True)
    now.set_spindle(600.0, 6)
    later.set_spindle(600.0, 6)
    assert later.orders.size == 0 and later.pending is not None and not later.live
    request = pickle.loads(pickle.dumps(later.pending))      # as a worker process gets it
    later.install(plan_tuning(*request))
    assert later.pending is None
    np.testing.assert_array_equal(later.orders, now.orders)
    np.testing.assert_allclose(later.rates, now.rates, rtol=1e-12)
    # a newer request replaces an older one; the older's tuning does not clear it
    later.set_spindle(720.0, 6)
    old = later.pending
    later.set_spindle(480.0, 6)
    later.install(plan_tuning(*old))
    assert later.pending is not None and later.pending[3:] == (480.0, 6)
