"""The hardware contract without ROS: calibration, current clamp, write watchdog, and the plant
simulator behind it (`amb_hardware.sim.SimulatedBoard`)."""

from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from amb_actuators.landing import landing_currents
from amb_hardware.interface import (
    CalibrationError,
    Driver,
    Hardware,
    HardwareConfig,
    RawSample,
)
from amb_hardware.sim import SimulatedBoard
from amb_model import holding_currents, load_table
from amb_model.config import load_parameters
from amb_plant_sim import Plant, PlantOptions

ROOT = Path(__file__).resolve().parents[1]
RTP1 = load_table(ROOT / "config" / "rtp1.yaml")
LANDING = landing_currents(RTP1)
CALIBRATED = {
    "hardware.sensor_gain": [2e-5, 2.1e-5, 1.9e-5, 2e-5, -2e-5, 2e-5],   # m per volt
    "hardware.sensor_offset_m": [1e-6, -2e-6, 0.0, 3e-6, 0.0, -1e-6],
    "hardware.current_gain": [10.0] * 8 + [5.0, -5.0],                  # A per volt
    "hardware.current_offset_a": [0.1] * 10,
}


class RecordingDriver(Driver):
    """A board that hands out given samples and records what it is told."""

    def __init__(self):
        self.samples, self.writes, self.enabled = [], [], []

    def open(self, model, config):
        self.opened = (model, config)

    def read_raw(self, timeout_s=0.0):
        return self.samples.pop(0) if self.samples else None

    def write_raw(self, seq, currents):
        self.writes.append((seq, np.array(currents)))

    def set_enabled(self, enabled):
        self.enabled.append(enabled)

    def feed(self, seqs):
        self.samples.extend(RawSample(k, k * 5e-4, np.full(6, float(k)), None) for k in seqs)


def _hardware(params=None, driver=None):
    hw = Hardware(driver or RecordingDriver())
    hw.configure(RTP1, HardwareConfig.from_parameters(params or {}), LANDING)
    return hw


def test_config_defaults_are_identity_and_shipped_configs_load():
    config = HardwareConfig.from_parameters(load_parameters(ROOT / "config" / "rtp1.yaml"))
    assert config.calibration.identity
    assert config.samples(config.watchdog_s, RTP1.sample_time_s) == 100
    assert not HardwareConfig.from_parameters(CALIBRATED).calibration.identity


@pytest.mark.parametrize("name, value, words", [
    ("hardware.sensor_gain", [1.0] * 5, "6 finite"),
    ("hardware.sensor_gain", [1.0] * 5 + [0.0], "gain of 0"),
    ("hardware.current_offset_a", [0.0] * 9 + [1e3], "current_offset_a[9]"),
    ("hardware.watchdog_s", 0.0, "watchdog_s"),
    ("hardware.watchdog", 0.1, "unknown name"),
])
def test_bad_calibration_is_refused_by_name(name, value, words):
    with pytest.raises(CalibrationError, match=words.replace("[", r"\[").replace("]", r"\]")):
        HardwareConfig.from_parameters({name: value})


def test_calibration_round_trips_and_is_affine():
    cal = HardwareConfig.from_parameters(CALIBRATED).calibration
    x = np.array([1e-5, -2e-5, 3e-5, 0.0, 4e-5, -5e-5])
    raw = cal.gaps_raw(x)
    assert_allclose(cal.gaps_m(raw), x, rtol=0, atol=1e-18)
    assert_allclose(cal.gaps_m(np.zeros(6)), CALIBRATED["hardware.sensor_offset_m"])
    assert_allclose(cal.gaps_m(np.ones(6)) - cal.gaps_m(np.zeros(6)),
                    CALIBRATED["hardware.sensor_gain"])
    i = np.linspace(-20.0, 20.0, 10)
    assert_allclose(cal.currents_a(cal.currents_raw(i)), i, atol=1e-12)
    assert_allclose(cal.currents_raw(np.full(10, 0.1)), 0.0, atol=1e-15)


def test_read_is_si_and_write_is_clamped_and_converted():
    driver = RecordingDriver()
    hw = _hardware(CALIBRATED, driver)
    cal = hw.calibration
    driver.feed([0])
    reading = hw.read()
    assert_allclose(reading.gaps_m, cal.gaps_m(np.zeros(6)))
    limit = RTP1.current_limit_a
    sent = hw.write(2.0 * limit)
    assert_allclose(sent, limit)
    seq, raw = driver.writes[-1]
    assert seq == 0
    assert_allclose(cal.currents_a(raw), limit)
    assert hw.fault_report().clamped == 1
    hw.write(0.5 * limit)
    assert hw.fault_report().clamped == 1
    with pytest.raises(ValueError, match="10 finite"):
        hw.write(np.full(10, np.nan))


def test_write_watchdog_lands_then_disables_counted_in_samples():
    driver = RecordingDriver()
    hw = _hardware({"hardware.watchdog_s": 0.005, "hardware.landing_s": 0.01}, driver)
    assert (hw.watchdog_samples, hw.landing_samples) == (10, 20)
    driver.feed([0])
    hw.read()
    hw.enable()
    # fed: a write for every sample
    for k in range(1, 50):
        driver.feed([k])
        hw.read()
        hw.write(np.zeros(10), k)
    assert hw.watchdog == "ok" and not driver.writes[-1][1].any()
    # starved: sample 49 was the last written; 10 samples later the landing currents
    for k in range(50, 60):
        driver.feed([k])
        hw.read()
    assert hw.watchdog == "ok"
    driver.feed([60])
    hw.read()
    assert hw.watchdog == "landing"
    assert driver.writes[-1][0] == 60
    assert_array_equal(driver.writes[-1][1], LANDING)
    assert hw.write(np.ones(10), 60) is None, "writes are ignored while the watchdog lands"
    for k in range(61, 80):
        driver.feed([k])
        hw.read()
    assert hw.watchdog == "landing" and driver.enabled[-1] is True
    driver.feed([80])
    hw.read()
    report = hw.fault_report()
    assert (report.watchdog, report.enabled, report.watchdog_trips) == ("off", False, 1)
    assert driver.enabled[-1] is False
    assert report.ignored_writes == 1
    hw.enable()
    assert hw.watchdog == "ok" and hw.write(np.zeros(10), 80) is not None


def test_samples_without_enable_do_not_trip_the_watchdog():
    driver = RecordingDriver()
    hw = _hardware({}, driver)
    driver.feed(range(1000))
    while hw.read() is not None:
        pass
    assert hw.watchdog == "ok" and driver.writes == []


def test_simulated_board_in_lockstep_is_the_plant_sample_for_sample():
    """Identity calibration: the board's readings are the plant's own samples, bit for bit."""
    hw = Hardware(SimulatedBoard("lockstep", seed=3))
    hw.configure(RTP1, HardwareConfig(), LANDING)
    reference = Plant(RTP1, PlantOptions(seed=3))
    hw.read()
    hw.enable()
    rng = np.random.default_rng(1)
    for k in range(200):
        i_ref = holding_currents(RTP1) + rng.normal(0.0, 0.5, 10)
        assert_array_equal(hw.last.gaps_m, reference.sample())
        hw.write(i_ref, k)
        reference.step(i_ref)
        reading = hw.read()
        assert reading.seq == k + 1 == reference.k
        assert hw.read() is None, "every sample is read once"
    assert_array_equal(hw.driver.plant.x, reference.x)
    assert_array_equal(reading.currents_a, reference.coil_current)


def test_simulated_board_applies_calibration_both_ways():
    config = HardwareConfig.from_parameters(CALIBRATED)
    board = SimulatedBoard("lockstep")
    hw = Hardware(board)
    hw.configure(RTP1, config, LANDING)
    first = hw.read()
    assert_allclose(first.gaps_m, board.plant.sample(), rtol=1e-12, atol=1e-18)
    hw.enable()
    i_ref = holding_currents(RTP1)
    hw.write(i_ref, 0)
    assert_allclose(board.plant.i_applied, 0.0)       # one sample of delay in lockstep
    hw.read()
    hw.write(i_ref, 1)
    assert_allclose(board.plant.i_applied, i_ref, rtol=1e-12, atol=1e-12)


def test_host_clock_watchdog_lands_a_levitating_sim_board():
    """The host stops writing: the landing currents, then the amplifiers off (zero current)."""
    hw = Hardware(SimulatedBoard("host"))
    hw.configure(RTP1, HardwareConfig(watchdog_s=0.002, landing_s=0.01), LANDING)
    hw.read()
    hw.enable()
    for _ in range(hw.watchdog_samples + 1):
        hw.tick()
        hw.read()
    assert hw.watchdog == "landing"
    hw.tick()                   # queued at this tick, they drive the period after it
    hw.tick()
    assert_allclose(hw.driver.plant.i_applied, LANDING)
    for _ in range(hw.landing_samples):
        hw.tick()
        hw.read()
    assert hw.watchdog == "off"
    hw.tick()
    hw.tick()
    assert not hw.driver.plant.i_applied.any()
