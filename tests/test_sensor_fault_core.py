"""Sensor fault detection, isolation and the reduced J_SB: closed-form checks on the pure core
(amb_sensors.fault, SensorTransform) and the plant-side fault modes (amb_plant_sim.plant)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from amb_model import load_table
from amb_model.configs import config_path
from amb_plant_sim.plant import Plant, PlantOptions, SensorFault
from amb_sensors.core import SensorTransform
from amb_sensors.fault import (
    SensorFaultDetector,
    SensorFaultError,
    SensorFaultSettings,
    parity_vector,
    reduced_j_sb,
)


@pytest.fixture(scope="module", params=["rtp1", "rtp2"])
def model(request):
    return load_table(config_path(request.param))


def _detector(model, noise=5e-7, quant=1e-7):
    return SensorFaultDetector(model.C_sensors, model.clearance_q_m, noise, quant,
                               model.sample_time_s)


def _poses(n, seed=1, scale=2e-5):
    return np.random.default_rng(seed).normal(scale=scale, size=(n, 5))


def test_residual_of_a_consistent_set_is_zero_and_w_spans_the_residual(model):
    c = np.array(model.C_sensors)
    w = parity_vector(c)
    assert_allclose(np.linalg.norm(w), 1.0)
    assert_allclose(w @ c, 0.0, atol=1e-15)
    # (I - C J_SB) = w w^T: the least-squares residual has the one direction w
    assert_allclose(np.eye(6) - c @ np.array(model.J_SB), np.outer(w, w), atol=1e-12)
    for q in _poses(20):
        assert abs(w @ (c @ q)) < 1e-18
    # the shipped geometry: the four axial sensors are the redundant ones, equally weighted
    assert_allclose(np.abs(w), [0.5, 0.5, 0.5, 0.5, 0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("excluded", range(6))
def test_five_sensor_j_sb_reproduces_q_of_a_consistent_set_or_says_unobservable(model,
                                                                                excluded):
    c = np.array(model.C_sensors)
    healthy = np.ones(6, bool)
    healthy[excluded] = False
    j5, observable = reduced_j_sb(c, healthy)
    assert_allclose(j5[:, excluded], 0.0)
    if excluded < 4:       # an axial sensor: the other five determine q
        assert observable
        for q in _poses(10):
            x = c @ q
            x[excluded] = 1.0           # whatever the excluded one says
            assert_allclose(j5 @ x, q, rtol=0, atol=1e-15)
    else:                  # the only sensor of d_x or d_y
        assert not observable


def test_two_axial_sensors_lost_leave_the_pose_unobservable(model):
    healthy = np.array([False, True, False, True, True, True])
    assert not reduced_j_sb(model.C_sensors, healthy)[1]


@pytest.mark.parametrize("sensor", range(6))
def test_a_dropout_is_isolated_in_its_first_sample(model, sensor):
    det = _detector(model)
    c = np.array(model.C_sensors)
    for q in _poses(5, scale=1e-6):
        assert not det.check(c @ q)
    x = c @ _poses(1, seed=2, scale=1e-6)[0]
    x[sensor] = -5e-4
    assert det.check(x)
    assert det.health.excluded == (sensor,)
    assert det.health.observable == (sensor < 4)
    assert "dropout" in det.health.reason


@pytest.mark.parametrize("sensor", range(6))
def test_a_stuck_sensor_is_isolated_after_stuck_samples(model, sensor):
    settings = SensorFaultSettings()
    det = _detector(model)
    c = np.array(model.C_sensors)
    rng = np.random.default_rng(sensor)
    held = None
    found_at = None
    for k in range(40):
        x = c @ (np.array([1, 1, 4, 1, 1]) * 1e-6 * math.sin(0.3 * k)) \
            + rng.normal(scale=5e-7, size=6)
        if k >= 10:
            held = x[sensor] if held is None else held
            x[sensor] = held
        if det.check(x):
            found_at = k
            break
    # the value of sample 10 repeats from sample 11 on: stuck_samples repeats at sample 20
    assert found_at == 10 + settings.stuck_samples
    assert det.health.excluded == (sensor,)
    assert "stuck" in det.health.reason


def test_a_constant_rotor_without_noise_is_not_stuck(model):
    det = _detector(model, noise=0.0, quant=0.0)
    x = np.array(model.C_sensors) @ _poses(1)[0]
    for _ in range(100):
        assert not det.check(x)
    assert not det.health.degraded


@pytest.mark.parametrize("sensor", range(4))
def test_a_noise_burst_is_isolated_on_the_redundant_sensors(model, sensor):
    det = _detector(model)
    rng = np.random.default_rng(10 + sensor)
    for k in range(400):
        x = rng.normal(scale=5e-7, size=6)
        if k >= 200:
            x[sensor] += rng.normal(scale=1e-5)
        if det.check(x):
            break
    assert k >= 200
    assert det.health.excluded == (sensor,)
    assert "burst" in det.health.reason


@pytest.mark.parametrize("sensor", range(4))
def test_a_drift_is_detected_but_not_isolated(model, sensor):
    det = _detector(model)
    rng = np.random.default_rng(20 + sensor)
    for k in range(400):
        x = rng.normal(scale=5e-7, size=6)
        if k >= 100:
            x[sensor] += 1e-3 * (k - 100) * model.sample_time_s   # 1 mm/s
        det.check(x)
        if det.health.inconsistent:
            break
    assert 100 < k < 150
    assert det.health.excluded == ()
    assert "not isolated" in det.health.reason


def test_healthy_noise_raises_nothing(model):
    det = _detector(model)
    rng = np.random.default_rng(3)
    c = np.array(model.C_sensors)
    quant = 1e-7
    for k in range(20_000):
        x = c @ (2e-6 * np.sin(0.01 * k) * np.ones(5)) + rng.normal(scale=5e-7, size=6)
        det.check(np.round(x / quant) * quant)
    assert not det.health.degraded, det.health.reason


def test_settings_out_of_range_are_refused_with_the_reason():
    with pytest.raises(SensorFaultError, match="threshold_sigmas"):
        SensorFaultSettings(threshold_sigmas=2.0)
    with pytest.raises(SensorFaultError, match="stuck_samples"):
        SensorFaultSettings(stuck_samples=2)


def test_sensor_transform_switches_to_the_five_sensor_j_sb(model):
    st = SensorTransform(model)
    c = np.array(model.C_sensors)
    q = np.array([3e-6, -2e-6, 5e-6, 1e-6, -1e-6])
    assert_allclose(st.update(c @ q)[0], q, atol=1e-15)
    x = c @ q
    x[1] = -5e-4
    q_after, _ = st.update(x)
    assert st.health.excluded == (1,)
    assert_allclose(q_after, q, atol=1e-15)
    st.reset_faults()
    assert st.health.excluded == ()
    off = SensorTransform(model, fault_detection=False)
    assert off.health.observable and off.detector is None


def test_plant_fault_modes_change_only_the_faulty_signal(model):
    opts = PlantOptions(seed=4)
    faults = (SensorFault(0, "stuck", 0.005), SensorFault(1, "drift", 0.005, magnitude=1e-3),
              SensorFault(2, "burst", 0.005, magnitude=1e-5, seed=1),
              SensorFault(3, "dropout", 0.005, duration_s=0.0025, magnitude=-5e-4))
    healthy, faulty = Plant(model, opts), Plant(model, PlantOptions(seed=4, sensor_faults=faults))
    for p in (healthy, faulty):
        p.reset(q=np.array([0, 0, 1e-5, 0, 0]), dq=np.array([0, 0, 1e-3, 0, 0]))
    t_s = model.sample_time_s
    rows = []
    for _ in range(20):
        rows.append((healthy.sample(), faulty.sample(), healthy.k * t_s))
        healthy.step(np.zeros(10))
        faulty.step(np.zeros(10))
    for good, bad, t in rows:
        assert_allclose(bad[4:], good[4:], rtol=0, atol=0)   # S5, S6 untouched, bit for bit
        if t < 0.005 - 1e-12:
            assert_allclose(bad, good, rtol=0, atol=0)
            continue
        assert bad[0] == rows[10][1][0]                       # stuck at its first faulty value
        assert_allclose(bad[1] - good[1], 1e-3 * (t - 0.005), atol=1e-15)
        assert bad[2] != good[2]
        assert bad[3] == (-5e-4 if t < 0.0075 - 1e-12 else good[3])


def test_sensor_fault_spec_is_checked():
    with pytest.raises(ValueError, match="kind"):
        SensorFault(0, "melted", 0.0)
    with pytest.raises(ValueError, match="sensor"):
        SensorFault(6, "stuck", 0.0)
