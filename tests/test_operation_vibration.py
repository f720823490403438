"""VibrationMonitor: sliding-window RMS and peak against closed forms and a brute-force window;
ISO 14839-2 zones against the clearance."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from amb_controller.vibration import ZONES, VibrationMonitor, zone_of

T_S = 0.5e-3
CLEARANCE = np.array([100e-6, 100e-6, 100e-6, 180e-6, 180e-6])


def test_sine_with_offset_matches_the_closed_form_over_whole_periods():
    amplitude = np.array([10e-6, 20e-6, 5e-6, 30e-6, 1e-6])
    offset = np.array([0.0, -3e-6, 8e-6, 0.0, 2e-6])
    f_hz = 50.0                                   # 40 samples per period: the crest is sampled
    mon = VibrationMonitor(T_S, 0.2, CLEARANCE)   # 400 samples = 10 periods
    assert mon.window_samples == 400
    t = np.arange(4000) * T_S
    for tk in t:
        state = mon.update(offset + amplitude * np.sin(2 * np.pi * f_hz * tk))
    assert state.full
    assert_allclose(state.mean, offset, atol=1e-18)
    assert_allclose(state.rms_ac, amplitude / np.sqrt(2), rtol=1e-9)
    assert_allclose(state.rms, np.sqrt(offset**2 + amplitude**2 / 2), rtol=1e-9)
    assert_allclose(state.peak, np.abs(offset) + amplitude, rtol=1e-12)
    assert_allclose(state.ratio, state.peak / CLEARANCE)


def test_sliding_window_equals_brute_force_and_forgets_a_spike():
    rng = np.random.default_rng(3)
    n, w = 20000, 300
    x = 1e-6 * np.cumsum(rng.standard_normal((n, 5)), axis=0) * 0.05
    x[5000] += 60e-6                              # a spike that must leave the window
    mon = VibrationMonitor(T_S, w * T_S, CLEARANCE)
    for k in range(n):
        state = mon.update(x[k])
        if k in (5000, 5000 + w - 1, 5000 + w, n - 1):
            win = x[max(0, k - w + 1):k + 1]
            assert_allclose(state.mean, win.mean(axis=0), rtol=1e-9, atol=1e-15)
            assert_allclose(state.rms, np.sqrt((win**2).mean(axis=0)), rtol=1e-9)
            assert_allclose(state.peak, np.abs(win).max(axis=0), rtol=0, atol=0)
    assert np.all(state.peak < 60e-6)


@pytest.mark.parametrize("ratio, zone", [(0.0, "A"), (0.29, "A"), (0.3, "B"), (0.39, "B"),
                                         (0.4, "C"), (0.49, "C"), (0.5, "D"), (0.9, "D")])
def test_zone_limits(ratio, zone):
    assert zone_of(ratio) == zone


def test_zone_per_dof_and_worst():
    mon = VibrationMonitor(T_S, 0.01, CLEARANCE)
    state = mon.update(np.array([10e-6, 35e-6, 45e-6, 0.0, -0.6 * 180e-6]))
    assert state.zones == ("A", "B", "C", "A", "D")
    assert state.zone == "D"
    assert not state.full


def test_invalid_input_is_refused():
    with pytest.raises(ValueError, match="window_s"):
        VibrationMonitor(T_S, 0.0, CLEARANCE)
    with pytest.raises(ValueError, match="clearance"):
        VibrationMonitor(T_S, 0.1, [1e-4, 0.0])
    mon = VibrationMonitor(T_S, 0.1, CLEARANCE)
    with pytest.raises(ValueError, match="finite"):
        mon.update([0, 0, np.nan, 0, 0])


def test_the_graph_publishes_the_window_every_vibration_decimation_samples(ready_graph):
    """`controller/vibration` in the levitating graph: every `vibration_decimation` (20)
    samples, never on a sample that also carries `controller/state` (each costs about 100 us
    of that sample), with statistics a CNC can use: a quiet table in zone A everywhere, each
    peak at least its RMS, each zone the one of its peak over the clearance."""
    from graph_harness import Recording
    from std_msgs.msg import Float64MultiArray

    from amb_msgs_py.layouts import VIBRATION
    from amb_ros.common import MONITOR_QOS
    from amb_ros.executor import FastPathGroup

    g = ready_graph
    vibration = Recording()
    g.probe.create_subscription(Float64MultiArray, "controller/vibration",
                                lambda m: g._record(vibration, VIBRATION, m), MONITOR_QOS,
                                callback_group=FastPathGroup(), raw=True)
    g.run_until(lambda: len(vibration.seq) >= 3, 30)
    first_state = len(g.state.seq)
    g.run_samples(400)
    seqs = vibration.seq[1:]
    assert len(seqs) >= 18 and set(np.diff(seqs)) == {20}, seqs
    assert not set(seqs) & set(g.state.seq[first_state:]), "vibration and state on one sample"
    values = vibration.array()[1:]
    rms, peak, zones = values[:, :5], values[:, 5:10], values[:, 10:]
    clearance = np.asarray(g.controller.side.model.clearance_q_m)
    assert np.all(rms > 0.0) and np.all(peak >= rms)
    assert np.all(zones == 0), "a levitating table at rest is in zone A"
    assert_allclose(zones, [[ZONES.index(zone_of(r)) for r in row] for row in peak / clearance])
