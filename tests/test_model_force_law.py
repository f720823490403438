"""Force law (8), its linearisation (13)-(14), the closed-form inverse and the fit to Table 1."""

from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from amb_model import force_law as fl
from amb_model import load_table
from amb_model.derivation import TABLE1_RTP1, TARGETS

ROOT = Path(__file__).resolve().parents[1]
RTP1 = load_table(ROOT / "config" / "rtp1.yaml")
RTP2 = load_table(ROOT / "config" / "rtp2.yaml")
SUPPORTING = slice(0, 8)
CENTERING = slice(8, 10)


def test_rtp1_yaml_numbers_reproduce_table1_within_1_percent():
    """The z DOF is 8 supporting pairs in parallel at x1^b = 0.595 mm, x3^b = 0 A."""
    m = RTP1
    law = (m.a[SUPPORTING], m.h0[SUPPORTING], m.k1[SUPPORTING], m.k2[SUPPORTING])
    d = np.full(8, TABLE1_RTP1["x1b_m"])
    k_i, k_s = fl.force_gradients(0.0, d, *law)
    assert_allclose(k_i.sum(), TABLE1_RTP1["k_i_n_per_a"], rtol=0.01)
    assert_allclose(k_s.sum(), TABLE1_RTP1["k_s_n_per_m"], rtol=0.01)
    # gravity carried by the permanent magnets at zero current
    weight = TABLE1_RTP1["mass_kg"] * m.gravity_m_s2
    assert_allclose(fl.hybrid_force(0.0, d, *law).sum(), weight, rtol=0.01)
    # the same through the model's DOF quantities
    assert_allclose(m.stiffness_q[2, 2], TABLE1_RTP1["k_s_n_per_m"], rtol=0.01)
    assert_allclose(m.k_i_q[2], TABLE1_RTP1["k_i_n_per_a"], rtol=0.01)
    assert_allclose(m.magnet_force_q0[2], weight, rtol=0.01)
    assert_allclose(m.current_time_constant_q_s[2], TABLE1_RTP1["t_i_s"], rtol=0.01)
    assert_allclose(m.mass_kg, TABLE1_RTP1["mass_kg"])
    # the open-loop pole sqrt(k_s / m) = 243 rad/s (38.7 Hz)
    assert_allclose(np.sqrt(m.stiffness_q[2, 2] / m.mass_kg), 243.4, rtol=0.005)


@pytest.mark.parametrize("model", [RTP1, RTP2], ids=["RTP1", "RTP2"])
def test_yaml_numbers_are_the_fit_of_the_derivation_targets(model):
    for kind, pairs in (("supporting", SUPPORTING), ("centering", CENTERING)):
        target = TARGETS[model.name][kind]
        fit = target.fit()
        assert_allclose(model.a[pairs], fit.a, rtol=1e-6)
        assert_allclose(model.h0[pairs], fit.h0, rtol=1e-6)
        assert_allclose(model.k1[pairs], fit.k1, rtol=1e-6)
        assert_allclose(model.k2[pairs], fit.k2, rtol=1e-12)
        assert_allclose(model.d_op_m[pairs], target.d_op_m, rtol=1e-12)
        assert_allclose(model.k_i_pair[pairs], target.k_i_n_per_a, rtol=1e-5)
        assert_allclose(model.k_s_pair[pairs], target.k_s_n_per_m, rtol=1e-5)
        f0 = fl.hybrid_force(0.0, model.d_op_m[pairs], model.a[pairs], model.h0[pairs],
                             model.k1[pairs], model.k2[pairs])
        assert_allclose(f0, target.weight_n, rtol=1e-5, atol=1e-6)
    # nominal rotor weight carried by the supporting magnets at zero current
    assert_allclose(model.magnet_force_q0[2], model.mass_kg * model.gravity_m_s2, rtol=1e-5)


def test_fit_is_exact_and_keeps_the_root_with_d_op_below_d_max():
    fit = fl.fit_force_law(66.25, 13.825e6, 2289.4, 0.595e-3, 0.5e-3)
    k_i, k_s = fl.force_gradients(0.0, 0.595e-3, *fit)
    assert_allclose([k_i, k_s, fl.hybrid_force(0.0, 0.595e-3, *fit)], [66.25, 13.825e6, 2289.4],
                    rtol=1e-9)
    assert fit.k1 - fit.k2 > 0.595e-3                  # d_op < d_max
    assert_allclose(fit.k1, 1.2885e-3, rtol=1e-3)      # the brief's "k1 ~ 1.31 mm, H0 ~ 170 A"
    assert 150.0 < fit.h0 < 175.0
    with pytest.raises(ValueError, match="k2_m"):
        fl.fit_force_law(66.25, 13.825e6, 2289.4, 0.595e-3, 0.3e-3)  # no admissible root
    sym = fl.fit_force_law(250.0, 25e6, 0.0, 0.4e-3, 0.4e-3)
    assert_allclose(sym.k1, 2 * 0.4e-3 + 0.4e-3)
    assert_allclose(fl.force_gradients(0.0, 0.4e-3, *sym), (250.0, 25e6), rtol=1e-12)


def test_gradients_match_finite_differences():
    law = (RTP1.a, RTP1.h0, RTP1.k1, RTP1.k2)
    rng = np.random.default_rng(0)
    i = rng.uniform(-20, 20, 10)
    d = RTP1.d_op_m + rng.uniform(-8e-5, 8e-5, 10)
    k_i, k_s = fl.force_gradients(i, d, *law)
    di, dd = 1e-4, 1e-10
    assert_allclose(k_i, (fl.hybrid_force(i + di, d, *law) - fl.hybrid_force(i - di, d, *law))
                    / (2 * di), rtol=1e-7)
    assert_allclose(k_s, (fl.hybrid_force(i, d + dd, *law) - fl.hybrid_force(i, d - dd, *law))
                    / (2 * dd), rtol=1e-5)


def test_inverse_round_trips_vectorised():
    law = (RTP1.a[:, None], RTP1.h0[:, None], RTP1.k1[:, None], RTP1.k2[:, None])
    rng = np.random.default_rng(1)
    i = rng.uniform(-70, 70, (10, 200))
    d = RTP1.d_lower_m[:, None] + rng.uniform(0, 1, (10, 200)) * (
        RTP1.d_upper_m - RTP1.d_lower_m)[:, None]
    f = fl.hybrid_force(i, d, *law) - fl.hybrid_force(0.0, d, *law)
    current, reachable = fl.current_for_force_increment(f, d, *law)
    assert reachable.all()
    assert_allclose(current, i, rtol=1e-9, atol=1e-9)
    # tiny forces: no cancellation, i = f / k_i
    small, _ = fl.current_for_force_increment(1e-9, RTP1.d_op_m, RTP1.a, RTP1.h0, RTP1.k1,
                                              RTP1.k2)
    assert_allclose(small, 1e-9 / RTP1.k_i_pair, rtol=1e-9)


def test_unreachable_forces_are_reported_and_finite():
    m = RTP1
    law = (m.a, m.h0, m.k1, m.k2)
    # at d_op the upper gap is smaller (alpha > 0): large negative forces are unreachable
    alpha, beta = fl.force_increment_coefficients(m.d_op_m, *law)
    too_much = -beta**2 / (4 * alpha) * 1.5
    current, reachable = fl.current_for_force_increment(too_much, m.d_op_m, *law)
    assert not reachable[SUPPORTING].any()
    assert np.isfinite(current).all()
    # the reported current gives the extreme force in that direction
    extreme = fl.hybrid_force(current, m.d_op_m, *law) - fl.hybrid_force(0.0, m.d_op_m, *law)
    assert_allclose(extreme[SUPPORTING], (-beta**2 / (4 * alpha))[SUPPORTING], rtol=1e-9)
    # gaps closed beyond the pole face: still finite
    current, _ = fl.current_for_force_increment(np.full(10, 1e3), m.k1 + 1e-3, *law)
    assert np.isfinite(current).all()
