"""Offline measurements on the loop of the cores against closed forms."""

import numpy as np
import pytest

from amb_analysis.figures import RTP1, cascade_sensitivity, closed_loop_21
from amb_analysis.frf import db
from amb_analysis.graph import sensitivity_from_compliance
from amb_analysis.offline import (
    closed_loop_frf,
    compliance_frf,
    default_multisine,
    run_excited,
    sensitivity_frf,
    sensitivity_peaks,
)
from amb_loop import sim

T_SIGMA = 5e-3


@pytest.fixture(scope="module")
def model():
    return sim.load_model(RTP1)


@pytest.fixture(scope="module")
def excitation(model):
    return default_multisine(model, 0.02 * np.asarray(model.clearance_q_m), period_s=0.5,
                             f_min_hz=2.0, f_max_hz=200.0, n_lines=16)


def test_sensitivity_of_the_linear_cascade_matches_closed_form(model, excitation):
    """Injection at the controller input on the linear plant (16)/(17), diagonal mass: S_jj
    follows (m s^2 - k_s) / (m s^2 + (m/T)(s + P_q + I_q/s)) within 1.2 dB and 8 deg (the
    difference velocity at T_S = 0.5 ms is the rest)."""
    frf = sensitivity_frf(excitation, config=RTP1, model=model, plant="linear", noise=False,
                          t_sigma_s=T_SIGMA)
    freqs, diag = frf.diagonal()
    for j in range(5):
        ideal = cascade_sensitivity(freqs[j], T_SIGMA, model.mass_matrix_diagonal[j, j],
                                    model.stiffness_q[j, j])
        np.testing.assert_array_less(np.abs(db(diag[j]) - db(ideal)), 1.2)
        np.testing.assert_array_less(np.abs(np.degrees(np.angle(diag[j] / ideal))), 8.0)
    peaks = sensitivity_peaks(frf)
    # the unstable pole sqrt(k_s/m) = 243 rad/s lies above w_D = 100 rad/s: |S| peaks near 14 dB
    assert peaks["dz"].peak_db == pytest.approx(14.0, abs=1.5)
    assert peaks["dz"].zone in ("C", "D")


def test_sensitivity_from_compliance_equals_injection(model, excitation):
    """S = G_qd (-w^2 M - K_s) from a disturbance measurement (what the graph probe can do)
    gives the injection result on the coupled linear plant."""
    kw = dict(config=RTP1, model=model, plant="linear", noise=False, t_sigma_s=T_SIGMA)
    compliance = compliance_frf(excitation, **kw)
    injected = sensitivity_frf(excitation, **kw)
    converted = sensitivity_from_compliance(compliance, model.mass_matrix, model.stiffness_q)
    _, s_conv = converted.diagonal()
    _, s_inj = injected.diagonal()
    np.testing.assert_allclose(db(s_conv), db(s_inj), atol=0.3)


def test_closed_loop_diagonal_follows_21_on_the_linear_plant(model, excitation):
    ms = default_multisine(model, 0.05 * np.asarray(model.clearance_q_m), period_s=0.5,
                           f_min_hz=2.0, f_max_hz=100.0, n_lines=12)
    frf = closed_loop_frf(ms, config=RTP1, model=model, plant="linear", noise=False,
                          mode="decoupled", t_sigma_s=T_SIGMA)
    freqs, diag = frf.diagonal()
    for j in range(5):  # 1.5 dB: sampling at 0.5 ms and the difference velocity
        np.testing.assert_allclose(db(diag[j]), db(closed_loop_21(freqs[j], T_SIGMA)), atol=1.5)
    # decoupled on the plant it was designed for: couplings far below the diagonal
    assert np.nanmax(frf.off_diagonal_peaks_db()) < -25.0


def test_run_excited_lines_up_input_and_response(model):
    n = 400
    f = np.zeros((n, 5))
    f[100:, 2] = 2000.0
    run = run_excited(config=RTP1, model=model, f_dist=f, noise=False)
    assert run.q.shape == (n, 5) and run.coil_current.shape == (n, 10)
    np.testing.assert_array_equal(run.f_dist, f)
    # causal: nothing moves at the sample the force starts, the pose moves right after
    assert abs(run.q[100, 2] - run.q[99, 2]) < 1e-9
    assert run.q[110, 2] - run.q[100, 2] > 1e-7
    with pytest.raises(ValueError, match="shape"):
        run_excited(config=RTP1, model=model, f_dist=np.zeros((10, 3)))
