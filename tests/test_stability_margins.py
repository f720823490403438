"""Issue 12: stiffness at the operating currents, per-axis T_sigma, sensitivity per axis.

Closed form: the bias-current stiffness of `bias_stiffness_q` against a finite difference of the
force law (8) at the holding currents. Distributions: the sensitivity peaks of the supporting
axes over noise seeds, at the paper's 5 ms and at the default MARGIN_T_SIGMA_S (3 ms on dz, 2.7 ms
on the tilts, the observer's disturbance state following T_sigma).
"""

from pathlib import Path

import numpy as np
import pytest

from amb_analysis.frf import Multisine
from amb_analysis.offline import closed_loop_frf, sensitivity_frf, sensitivity_peaks
from amb_controller.laws import MagnetStiffness, bias_stiffness_q
from amb_controller.parameters import (
    MARGIN_T_SIGMA_S,
    PAPER_T_SIGMA_S,
    ControllerSettings,
)
from amb_model import load_table
from amb_model.force_law import current_for_force_increment, hybrid_force
from amb_model.holding import holding_force_q

CONFIG = Path(__file__).resolve().parents[1] / "config"
SEEDS = range(4)


@pytest.fixture(scope="module", params=["rtp1", "rtp2"])
def model(request):
    return load_table(CONFIG / f"{request.param}.yaml")


def test_bias_stiffness_is_the_force_law_gradient_at_the_holding_currents(model):
    """dK_b = d/dq A^T [F_hyb(i_op, d(q)) - F_hyb(0, d(q))] at q = 0, central differences."""
    law = (model.a, model.h0, model.k1, model.k2)
    i_op = current_for_force_increment(model.J_BAF @ holding_force_q(model), model.d_op_m,
                                       *law)[0]

    def current_part(q):
        d = model.actuator_gap(q)
        return model.A_actuators.T @ (hybrid_force(i_op, d, *law) - hybrid_force(0.0, d, *law))

    step = 1e-8
    numeric = np.column_stack([(current_part(step * e) - current_part(-step * e)) / (2 * step)
                               for e in np.eye(5)])
    expected = bias_stiffness_q(model)
    np.testing.assert_allclose(expected, numeric, rtol=1e-5, atol=1e-6 * np.abs(numeric).max())
    # the cog moment's bias currents couple dz and the tilts by about a MN/rad (Fig. 18)
    assert 0.5e6 < np.abs(expected[2, 3:]).max() < 3e6
    # K_s at the operating currents differs from K_s at zero current by a few percent only
    assert np.abs(expected).max() < 0.1 * np.abs(model.stiffness_q).max()


def test_bias_correction_moves_the_term_to_the_predicted_pose(model):
    stiffness = MagnetStiffness(model, "predicted")
    q_hat = np.array([1e-6, -2e-6, 3e-6, 4e-6, -5e-6])
    q_meas = np.array([0.5e-6, -1e-6, 2e-6, 1e-6, -2e-6])
    np.testing.assert_allclose(stiffness.bias_correction(q_hat, q_meas),
                               -bias_stiffness_q(model) @ (q_hat - q_meas))
    # the linear kind goes with the linear allocation, which has no gap-dependent gain; the
    # default nonlinear kind leaves the term at the measured pose (the allocator's)
    for kind in ("linear", "nonlinear"):
        assert not np.any(MagnetStiffness(model, kind).bias_correction(q_hat, q_meas)), kind


def _peaks_db(model, t_sigma_s, seed, mode="cascade"):
    """Sensitivity peaks (dB) of the five axes: one run, all five DOF excited at once, 2-400 Hz
    (above the 110-200 Hz where a short T_sigma's peak sits)."""
    excitation = Multisine.log_spaced(model.sample_time_s, 0.5, 2.0, 400.0, n_lines=16,
                                      amplitude=0.02 * np.asarray(model.clearance_q_m),
                                      n_inputs=5, simultaneous=True)
    frf = sensitivity_frf(excitation, model=model, seed=seed,
                          settings=ControllerSettings(mode=mode, t_sigma_s=t_sigma_s))
    peaks = sensitivity_peaks(frf)
    return np.array([peaks[n].peak_db for n in ("dx", "dy", "dz", "phi_x", "phi_y")])


@pytest.mark.parametrize("mode", ["cascade", "decoupled"])
def test_margin_tuning_puts_every_axis_in_zone_a(model, mode):
    """Issue 12 part 2, full plant with noise, every seed: at the paper's 5 ms dz and the tilts
    are in zone C/D (above 12 dB); the default, MARGIN_T_SIGMA_S, with the observer's
    disturbance state following T_sigma, puts every axis in zone A (< 9.5 dB) with a dB to
    spare (measured worst 8.3 dB over four seeds, both tables) and lowers the supporting axes by
    more than 4 dB."""
    assert ControllerSettings().t_sigma_s == MARGIN_T_SIGMA_S
    for seed in SEEDS:
        paper = _peaks_db(model, PAPER_T_SIGMA_S, seed, mode)
        default = _peaks_db(model, ControllerSettings().t_sigma_s, seed, mode)
        assert np.all(paper[2:] > 12.0), (seed, paper)
        assert np.all(default < 8.8), (seed, default)
        assert np.all(paper[2:] - default[2:] > 4.0), (seed, paper, default)


def test_for_loop_scales_the_disturbance_random_walk():
    """Closed form of ObserverTuning.for_loop: x (5 ms / T)^4 below 5 ms down to 2.7 ms, nothing
    at 5 ms and above or in the sliding mode."""
    from amb_controller.observer import ObserverTuning
    base = ObserverTuning()
    t = (5e-3, 8e-3, 3e-3, 2.7e-3, 2.1e-3)
    got = np.array(base.for_loop(t, "cascade").disturbance_accel)
    expected = 20.0 * np.array([1.0, 1.0, (5 / 3) ** 4, (5 / 2.7) ** 4, (5 / 2.7) ** 4])
    np.testing.assert_allclose(got, expected, rtol=1e-12)
    assert base.for_loop(t, "decoupled") == base.for_loop(t, "cascade")
    assert base.for_loop(t, "sliding_mode").disturbance_accel == (20.0,) * 5


#: couplings weaker than this in the cascade (dB) are not judged below: at this excitation
#: (12 simultaneous lines, 2 um) they are near its distortion floor (at the default tuning the
#: ones at -65 .. -101 dB moved by -2 .. +16 dB, d_x <-> d_y at -88 .. -101 dB by -2 .. +6;
#: fig18's 30 lines at 5 % of the clearance lower every one of the 20 by 14.8 dB or more, in
#: the graph as offline, README)
RELEVANT_COUPLING_DB = -60.0


@pytest.mark.parametrize("t_sigma", ["paper", "default"])
def test_decoupling_lowers_every_coupling(model, t_sigma):
    """Table offsets (RTP1: Table 2), no sensor noise (deterministic), at the paper's 5 ms and
    at the default tuning: with the bias-current stiffness compensated at the predicted pose
    and the decoupled law's lag matching (`laws.force_lag_q`), decoupling lowers every
    off-diagonal peak above RELEVANT_COUPLING_DB by more than 10 dB (measured at least 11.6 dB:
    RTP2 at 5 ms; RTP1 at the default 12.5; without the lag matching, at the default, RTP1's
    d_x / d_y and d_y / phi_y fell short with fig18's excitation: 8.3, 9.8 dB). With the bias term left at the
    measured pose the smallest reductions at 5 ms were 2.9 dB (RTP1) and 4.6 dB (RTP2)."""
    excitation = Multisine.log_spaced(model.sample_time_s, 0.5, 2.0, 200.0, n_lines=12,
                                      amplitude=(2e-6,) * 5, n_inputs=5, simultaneous=True)
    t = PAPER_T_SIGMA_S if t_sigma == "paper" else ControllerSettings().t_sigma_s
    peaks = {mode: closed_loop_frf(excitation, model=model, noise=False, settings=ControllerSettings(
                 mode=mode, t_sigma_s=t, stiffness_compensation="predicted")
             ).off_diagonal_peaks_db()
             for mode in ("cascade", "decoupled")}
    off = ~np.eye(5, dtype=bool)
    reduction = peaks["cascade"][off] - peaks["decoupled"][off]
    assert np.all(np.isfinite(reduction))
    relevant = peaks["cascade"][off] > RELEVANT_COUPLING_DB
    assert relevant.sum() >= 10, np.round(peaks["cascade"], 1)
    assert reduction[relevant].min() > 10.0, np.round(reduction, 1)


def test_margin_tuning_lifts_off_and_lands_at_the_papers_t_sigma():
    """ControllerSide.landing_settings: with MARGIN_T_SIGMA_S the controller runs T_sigma >= 5 ms
    off the operating point (bumpless switch) and the margin tuning at it; the requested landing
    touches down below the 2 mm/s bound (measured 0.4-0.6 mm/s, seeds 0-2; with the margin
    tuning throughout the same runs touched down at 2.8-3.6 mm/s)."""
    from amb_controller.composition import ControllerSide
    from amb_loop.operation import run_lift_and_land
    from amb_plant_sim.plant import PlantOptions
    model = load_table(CONFIG / "rtp1.yaml")
    side = ControllerSide(model, ControllerSettings(t_sigma_s=MARGIN_T_SIGMA_S))
    assert side.controller.settings.t_sigma_s == MARGIN_T_SIGMA_S   # not stepped yet
    np.testing.assert_array_equal(side.landing_settings.t_sigma, 5e-3)
    paper = ControllerSide(model, ControllerSettings(t_sigma_s=5e-3))
    assert paper.landing_settings is paper.settings     # nothing switches at the paper's 5 ms
    for seed in range(2):
        result = run_lift_and_land(CONFIG / "rtp1.yaml",
                                   controller_settings=ControllerSettings(
                                       t_sigma_s=MARGIN_T_SIGMA_S),
                                   plant_options=PlantOptions(seed=seed))
        assert result.summary["final_state"] == "landed", result.summary
        assert result.summary["touchdown_speed_m_s"] < 2e-3, (seed, result.summary)
