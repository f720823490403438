"""Geometry (J_SB, J_BAF), mass matrix (32), payload and derived limits, against independent
rigid-body computations."""

from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from amb_model import ConfigError, load_table
from amb_model import force_law as fl
from amb_model.mass import combine_bodies, mass_matrix

ROOT = Path(__file__).resolve().parents[1]
MODELS = {name: load_table(ROOT / "config" / f"{name.lower()}.yaml") for name in ("RTP1", "RTP2")}


@pytest.fixture(params=list(MODELS))
def model(request):
    return MODELS[request.param]


def _points(model, group):
    c = model.config
    p = np.array([c[f"{group}.position_{a}_m"] for a in "xyz"]).T
    n = np.array([c[f"{group}.direction_{a}"] for a in "xyz"]).T
    return p, n


def _displacement(q, p):
    """Small rigid displacement of points p for pose q: t + phi x p, phi = (phi_x, phi_y, 0)."""
    t = np.asarray(q[:3])
    phi = np.array([q[3], q[4], 0.0])
    return t + np.cross(phi, p)


def test_shapes(model):
    shapes = {"A_actuators": (10, 5), "C_sensors": (6, 5), "J_SB": (5, 6), "J_BAF": (10, 5),
              "mass_matrix": (5, 5), "mass_matrix_diagonal": (5, 5), "stiffness_q": (5, 5)}
    for name, shape in shapes.items():
        assert getattr(model, name).shape == shape, name
    for name in ("current_loop_tf_s", "current_time_constant_s", "k_i_pair", "k_s_pair",
                 "d_op_m", "d_lower_m", "d_upper_m", "a", "h0", "k1", "k2", "current_limit_a"):
        assert getattr(model, name).shape == (10,), name
    for name in ("current_time_constant_q_s", "force_limit_q", "gravity_q", "magnet_force_q0",
                 "clearance_q_m"):
        assert getattr(model, name).shape == (5,), name
    assert_allclose(model.current_time_constant_s, 2 * model.current_loop_tf_s)
    assert model.sample_time_s == 0.0005 and model.sensor_filter_s == 0.001
    assert model.command_delay_samples == 1


def test_j_sb_recovers_a_known_pose(model):
    p, n = _points(model, "table.sensors")
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.normal(0, 1e-4, 5)
        x_s = np.einsum("kj,kj->k", n, _displacement(q, p))
        assert_allclose(model.J_SB @ x_s, q, rtol=1e-10, atol=1e-16)
        assert_allclose(model.C_sensors @ q, x_s, rtol=1e-10, atol=1e-16)


def test_j_baf_forces_sum_to_the_command(model):
    p, n = _points(model, "table.actuators")
    rng = np.random.default_rng(1)
    for _ in range(5):
        f_q = rng.normal(0, 1e3, 5)
        f_a = model.J_BAF @ f_q
        force = (f_a[:, None] * n).sum(0)
        moment = np.cross(p, f_a[:, None] * n).sum(0)
        assert_allclose(np.r_[force, moment[:2]], f_q, rtol=1e-10, atol=1e-9)
        # minimum norm: no component in the null space of A^T
        null = np.linalg.svd(model.A_actuators.T)[2][5:]
        assert_allclose(null @ f_a, 0.0, atol=1e-9 * np.abs(f_a).max())
    assert_allclose(model.A_actuators.T @ model.J_BAF, np.eye(5), atol=1e-12)
    # pair displacement along n is A q
    q = rng.normal(0, 1e-4, 5)
    assert_allclose(model.actuator_gap(q) - model.d_op_m,
                    np.einsum("kj,kj->k", n, _displacement(q, p)), atol=1e-16)


def _cloud(rng, count, centre, spread):
    r = centre + rng.normal(0, 1, (count, 3)) * spread
    m = rng.uniform(1, 2, count)
    return m, r


def _cloud_mass_matrix(m, r):
    """Sum of m J^T J with J = [I, e_x x r, e_y x r]: the kinetic energy of point masses."""
    total = np.zeros((5, 5))
    for mi, ri in zip(m, r):
        jac = np.hstack([np.eye(3), np.cross(np.eye(3)[0], ri)[:, None],
                         np.cross(np.eye(3)[1], ri)[:, None]])
        total += mi * jac.T @ jac
    return total


def _cloud_inertia(m, r, about):
    d = r - about
    return np.array([(m * (d[:, 1]**2 + d[:, 2]**2)).sum(), (m * (d[:, 0]**2 + d[:, 2]**2)).sum(),
                     -(m * d[:, 0] * d[:, 1]).sum()])


def test_mass_matrix_32_is_the_rigid_body_kinetic_energy():
    rng = np.random.default_rng(2)
    m, r = _cloud(rng, 200, np.array([-0.05, -0.05, 0.027]), np.array([0.5, 0.4, 0.1]))
    cog = (m[:, None] * r).sum(0) / m.sum()
    assert_allclose(mass_matrix(m.sum(), cog, _cloud_inertia(m, r, np.zeros(3))),
                    _cloud_mass_matrix(m, r), rtol=1e-12, atol=1e-9)


def test_combine_bodies_parallel_axis():
    rng = np.random.default_rng(3)
    ma, ra = _cloud(rng, 100, np.zeros(3), np.array([0.5, 0.5, 0.1]))
    mb, rb = _cloud(rng, 100, np.array([0.2, -0.1, 0.3]), np.array([0.2, 0.3, 0.2]))
    cog_a = (ma[:, None] * ra).sum(0) / ma.sum()
    cog_b = (mb[:, None] * rb).sum(0) / mb.sum()
    mass, cog, inertia = combine_bodies(ma.sum(), cog_a, _cloud_inertia(ma, ra, np.zeros(3)),
                                        mb.sum(), cog_b, _cloud_inertia(mb, rb, cog_b))
    m_all, r_all = np.r_[ma, mb], np.vstack([ra, rb])
    assert_allclose(mass, m_all.sum())
    assert_allclose(cog, (m_all[:, None] * r_all).sum(0) / m_all.sum(), rtol=1e-12)
    assert_allclose(inertia, _cloud_inertia(m_all, r_all, np.zeros(3)), rtol=1e-12)


def test_with_payload_adds_mass_matrix_and_gravity(model):
    rng = np.random.default_rng(4)
    mw, rw = _cloud(rng, 300, np.array([0.1, -0.05, 0.3]), np.array([0.3, 0.3, 0.15]))
    mw *= 0.8 * model.max_payload_kg / mw.sum()
    cog = (mw[:, None] * rw).sum(0) / mw.sum()
    loaded = model.with_payload(mw.sum(), cog, _cloud_inertia(mw, rw, cog))
    assert_allclose(loaded.mass_kg, model.mass_kg + mw.sum())
    assert_allclose(loaded.payload_mass_kg, mw.sum())
    assert_allclose(loaded.mass_matrix, model.mass_matrix + _cloud_mass_matrix(mw, rw),
                    rtol=1e-10, atol=1e-8)
    g = model.gravity_m_s2
    weight = np.zeros_like(rw)
    weight[:, 2] = -mw * g
    moment = np.cross(rw, weight).sum(0)
    assert_allclose(loaded.gravity_q, model.gravity_q + np.r_[0, 0, -mw.sum() * g, moment[:2]],
                    rtol=1e-10)
    assert_allclose(np.diag(loaded.mass_matrix_diagonal), np.diag(loaded.mass_matrix))
    # geometry and force law unchanged, the nominal model untouched
    assert_allclose(loaded.stiffness_q, model.stiffness_q)
    assert model.payload_mass_kg == 0.0
    with pytest.raises(ConfigError, match="max_mass_kg"):
        loaded.with_payload(0.3 * model.max_payload_kg)
    with pytest.raises(ConfigError, match="payload mass_kg"):
        model.with_payload(-1.0)


def test_gravity_acts_at_the_cog(model):
    w = model.mass_kg * model.gravity_m_s2
    rx, ry, _ = model.r_bc_m
    assert_allclose(model.gravity_q, [0, 0, -w, -w * ry, w * rx])


def test_clearance_and_force_limits(model):
    for j in range(5):
        e = np.zeros(5)
        e[j] = model.clearance_q_m[j]
        d = model.actuator_gap(e)
        d_neg = model.actuator_gap(-e)
        margin = min((d - model.d_lower_m).min(), (model.d_upper_m - d).min(),
                     (d_neg - model.d_lower_m).min(), (model.d_upper_m - d_neg).min())
        assert_allclose(margin, 0.0, atol=1e-12)
    law = (model.a, model.h0, model.k1, model.k2)
    for j in range(5):
        for sign in (1.0, -1.0):
            f = np.zeros(5)
            f[j] = sign * model.force_limit_q[j]
            i, ok = fl.current_for_force_increment(model.J_BAF @ f, model.d_op_m, *law)
            assert ok.all()
            assert (np.abs(i) / model.current_limit_a).max() <= 1 + 1e-9
        worst = max(
            (np.abs(fl.current_for_force_increment(model.J_BAF @ (s * model.force_limit_q[j]
                                                                  * np.eye(5)[j]),
                                                   model.d_op_m, *law)[0])
             / model.current_limit_a).max() for s in (1.0, -1.0))
        assert_allclose(worst, 1.0, rtol=1e-9)


def test_with_payload_is_the_model_built_with_that_payload(model):
    """`with_payload` shares what does not depend on the body instead of building the model
    anew: every attribute is the one of the model built from the config with that payload (as
    a pickled model is built, `TableModel.__reduce__`), to the bit, also for a payload on a
    payload."""
    import pickle

    once = model.with_payload(300.0, (0.05, -0.02, 0.1), (20.0, 30.0, 1.0))
    twice = once.with_payload(200.0, (-0.1, 0.0, 0.2))
    for loaded in (once, twice):
        built = pickle.loads(pickle.dumps(loaded))         # TableModel(config, its payload)
        assert built is not loaded and sorted(vars(loaded)) == sorted(vars(built))
        for name, value in vars(built).items():
            if isinstance(value, np.ndarray):
                np.testing.assert_array_equal(getattr(loaded, name), value, err_msg=name)
                assert not getattr(loaded, name).flags.writeable, name
            elif name != "config":
                np.testing.assert_equal(getattr(loaded, name), value, err_msg=name)
        with pytest.raises(AttributeError, match="immutable"):
            loaded.mass_kg = 1.0
    assert model.payload_mass_kg == 0.0 and once.payload_mass_kg == 300.0


def test_lift_off_with_the_heaviest_payload_needs_at_most_70_percent(model):
    """Assumption (a) of docs/model.md: from the lower bearings with the heaviest allowed
    (centred) workpiece, within 70 % of the current limit."""
    loaded = model.with_payload(model.max_payload_kg, (0.0, 0.0, 0.3))
    current = loaded.lift_off_current_a()
    assert (np.abs(current) / model.current_limit_a).max() <= 0.70
    # and these currents indeed balance gravity on the bearings
    f_q = model.A_actuators.T @ loaded.actuator_force(current, loaded.landed_q_m)
    assert_allclose(f_q + loaded.gravity_q, 0.0, atol=1e-6 * loaded.mass_kg)


def test_static_holding_currents_stay_well_inside_the_limits(model):
    """Assumption (b): the heaviest workpiece held 40 um off the operating point while a 2 kN
    force acts, in any direction, needs less than the current limit (static part)."""
    loaded = model.with_payload(model.max_payload_kg, (0.0, 0.0, 0.3))
    law = (model.a, model.h0, model.k1, model.k2)
    for j in (0, 1, 2):
        for sign in (1.0, -1.0):
            q = np.zeros(5)
            q[j] = sign * 40e-6
            d = loaded.actuator_gap(q)
            f_dist = np.zeros(5)
            f_dist[j] = sign * 2000.0
            needed = -(loaded.gravity_q + f_dist + model.A_actuators.T
                       @ fl.hybrid_force(0.0, d, *law))
            i, ok = fl.current_for_force_increment(model.J_BAF @ needed, d, *law)
            assert ok.all()
            assert (np.abs(i) / model.current_limit_a).max() < 0.75, (j, sign)
