"""The controller on the full-fidelity plant (nonlinear force law (8), current loop (9), sensor
filter T_F, sampling, one sample of computation delay, sensor noise and quantisation), through
the offline loop of amb_loop.sim in the order of DESIGN.md."""

import itertools
from pathlib import Path

import numpy as np
import pytest

from amb_analysis.frf import Multisine
from amb_analysis.offline import closed_loop_frf
from amb_controller.parameters import (
    MODES,
    T_SIGMA_MAX_S,
    ControllerParameterError,
    t_sigma_min_s,
)
from amb_loop.sim import is_stable, run_scenario, simulate
from amb_model import load_table

CONFIG = Path(__file__).resolve().parents[1] / "config"
TABLES = ("rtp1", "rtp2")


@pytest.fixture(scope="module", params=TABLES)
def model(request):
    return load_table(CONFIG / f"{request.param}.yaml")


@pytest.fixture(scope="module")
def rtp1():
    return load_table(CONFIG / "rtp1.yaml")


@pytest.mark.parametrize("mode", MODES)
def test_levitates_over_the_t_sigma_range(model, mode):
    """Stable (no bearing contact, bounded, no growing oscillation) with a 10 um reference step
    and a 100 N force step, from the bound T_i + T_F + T_S through the paper's 4..12 ms to the
    documented maximum."""
    for t_sigma in (t_sigma_min_s(model), 4e-3, 8e-3, 12e-3, T_SIGMA_MAX_S):
        assert is_stable(t_sigma, model=model, mode=mode), (model.name, mode, t_sigma)


def test_t_sigma_under_the_bound_is_refused(model):
    with pytest.raises(ControllerParameterError, match=r"T_i \+ T_F \+ T_S"):
        simulate(model=model, t_sigma_s=0.9 * t_sigma_min_s(model), duration_s=0.01)


def test_direct_estimate_does_not_levitate_the_full_plant(model):
    """Why the observer exists: measured q (lagging by T_F, sampling, delay) and a difference
    velocity leave about K_s tau of negative damping (docs/control.md)."""
    assert not is_stable(6e-3, model=model, mode="cascade", estimator="direct")


@pytest.mark.parametrize("mode", MODES)
def test_stationary_disturbance_compensated_completely(model, mode):
    """Fig. 14 right: a constant 2 kN force in d_z leaves no steady displacement."""
    r = simulate(model=model, mode=mode, force_step=2000.0, force_step_at_s=0.02,
                 duration_s=0.4)
    s = r.summary
    assert s["stable"]
    assert s["peak_displacement"] > 2e-6
    assert abs(s["residual_displacement"]) < 0.02 * s["peak_displacement"]


def _normalised_step(model, mode, added_mass_kg, **options):
    r = simulate(model=model, mode=mode, t_sigma_s=5e-3, ref_step=40e-6, ref_step_at_s=0.02,
                 reference_prefilter=False, added_mass_kg=added_mass_kg, duration_s=0.2,
                 **options)
    assert r.summary["stable"]
    sel = r.t >= 0.02
    return r.q[sel, 2] / 40e-6, r.summary["overshoot"]


def test_sliding_mode_is_robust_to_the_added_mass(model):
    """Figs. 9 and 11: +1000 kg on the plant, nominal model in the controller, 40 um step
    without prefilter at T_sigma = 5 ms. Measure: RMS difference of the normalised d_z step
    responses. The cascade's changes visibly, the sliding mode's by less than half as much."""
    change = {}
    for mode in ("cascade", "sliding_mode"):
        nominal, os_nominal = _normalised_step(model, mode, 0.0)
        loaded, os_loaded = _normalised_step(model, mode, 1000.0)
        change[mode] = np.sqrt(np.mean((nominal - loaded) ** 2))
        if mode == "cascade":
            assert os_loaded > os_nominal + 0.05  # visibly more overshoot with the load
    assert change["cascade"] > 0.04
    assert change["sliding_mode"] < 0.5 * change["cascade"], change


def test_decoupled_mode_lowers_the_cross_coupling(rtp1):
    """Figs. 15 vs 18 on RTP1 (Table 2 offsets in the mass matrix), T_sigma = 5 ms: reference
    multisine in all five DOF, off-diagonal peaks of the matrix frequency response. The full
    mass matrix in the velocity loop lowers every coupling, the largest ones by > 10 dB."""
    excitation = Multisine.log_spaced(rtp1.sample_time_s, 0.5, 2.0, 200.0, n_lines=12,
                                      amplitude=(2e-6,) * 5, n_inputs=5, simultaneous=True)
    peaks = {mode: closed_loop_frf(excitation, model=rtp1, mode=mode, t_sigma_s=5e-3,
                                   noise=False).off_diagonal_peaks_db()
             for mode in ("cascade", "decoupled")}
    off = ~np.eye(5, dtype=bool)
    gain = peaks["cascade"][off] - peaks["decoupled"][off]
    assert np.all(gain > -0.5), gain
    assert np.max(gain) > 10.0
    assert np.nanmax(peaks["decoupled"]) < np.nanmax(peaks["cascade"])


SWITCHES = ([dict(mode=a, switch_mode=b) for a, b in itertools.permutations(MODES, 2)]
            + [dict(mode=m, t_sigma_s=t0, t_sigma_change=t1) for m in MODES
               for t0, t1 in ((4e-3, 12e-3), (12e-3, 4e-3))])


def _switch_id(case):
    if "switch_mode" in case:
        return f"{case['mode']}->{case['switch_mode']}"
    return f"{case['mode']}-{case['t_sigma_s'] * 1e3:.0f}->{case['t_sigma_change'] * 1e3:.0f}ms"


@pytest.mark.parametrize("case", SWITCHES, ids=_switch_id)
def test_switch_under_load_is_bumpless_without_noise(rtp1, case):
    """The handover itself: levitating under a 300 N load (soft enough for T_sigma = 12 ms and
    the 0.1 mm clearance) and a 10 um offset, settled, no sensor noise; after the switch the
    table does not move (the incoming integrator reproduces the outgoing output), every DOF
    within 0.05 um / 0.05 urad of the run without the switch."""
    settle = 0.25 + 80.0 * case.get("t_sigma_s", 5e-3)  # T_sigma = 12 ms settles in ~1 s
    s = run_scenario(model=rtp1, noise=False, ref_step=10e-6, ref_step_at_s=0.0,
                     force_step=300.0, force_step_at_s=0.0, switch_at_s=settle,
                     duration_s=settle + 0.15, **case)
    assert s["stable"]
    assert s["switch_excursion"] < 0.05e-6, s["switch_excursion_q"]


@pytest.mark.parametrize("case", [SWITCHES[0], SWITCHES[2], SWITCHES[6]], ids=_switch_id)
def test_switch_with_sensor_noise_stays_within_micrometres(rtp1, case):
    """With 0.5 um sensor noise the deviation from the run without the switch includes the new
    law's different answer to the same noise; it stays within 8 um / 8 urad."""
    switch_at = 0.1 + 25.0 * case.get("t_sigma_s", 5e-3)
    s = run_scenario(model=rtp1, switch_at_s=switch_at, duration_s=switch_at + 0.2, **case)
    assert s["stable"]
    assert s["switch_excursion"] < 8e-6, s["switch_excursion_q"]


def test_invalid_switch_refused_before_running(rtp1):
    with pytest.raises(ControllerParameterError):
        simulate(model=rtp1, t_sigma_change=1e-3, switch_at_s=0.05, duration_s=0.1)
