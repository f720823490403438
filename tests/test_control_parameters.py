"""Controller settings: validation with reasons, nothing clamped, old settings kept on refusal."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from amb_controller.core import Controller
from amb_controller.parameters import (
    CONTROLLER_PARAMETERS,
    MARGIN_T_SIGMA_S,
    PAPER_T_SIGMA_S,
    T_SIGMA_MAX_S,
    ControllerParameterError,
    ControllerSettings,
    t_sigma_min_q_s,
    t_sigma_min_s,
)
from amb_model import load_table
from amb_model.schema import ParamSpec

CONFIG = Path(__file__).resolve().parents[1] / "config"


@pytest.fixture(scope="module", params=["rtp1", "rtp2"])
def model(request):
    return load_table(CONFIG / f"{request.param}.yaml")


def test_t_sigma_bound_is_sum_of_small_time_constants(model):
    expected = (np.max(model.current_time_constant_q_s) + model.sensor_filter_s
                + model.sample_time_s)
    assert t_sigma_min_s(model) == pytest.approx(expected)
    assert 1.9e-3 < t_sigma_min_s(model) < 2.5e-3  # "about 2 ms", section 3.1


def test_t_sigma_bound_is_per_dof(model):
    """Section 3.1 per axis: T_i + T_F + T_S with the DOF's own T_i (supporting pairs 0.44 ms:
    1.94 ms; centering 0.6 ms: 2.1 ms); each DOF is checked against its own bound."""
    bound = t_sigma_min_q_s(model)
    np.testing.assert_allclose(bound, np.asarray(model.current_time_constant_q_s)
                               + model.sensor_filter_s + model.sample_time_s)
    np.testing.assert_allclose(bound, [2.1e-3, 2.1e-3, 1.94e-3, 1.94e-3, 1.94e-3])
    assert t_sigma_min_s(model) == pytest.approx(bound.max())
    ControllerSettings(t_sigma_s=bound.tolist()).validated(model)
    for j, dof in enumerate(("dx", "dy", "dz", "phi_x", "phi_y")):
        below = bound.copy()
        below[j] *= 0.99
        with pytest.raises(ControllerParameterError, match=rf"t_sigma\[{dof}\]"):
            ControllerSettings(t_sigma_s=below.tolist()).validated(model)


def test_default_is_the_margin_tuning_and_the_papers_t_sigma_is_valid(model):
    """The default is MARGIN_T_SIGMA_S (3 ms on dz, 2.7 ms on the tilts: every axis in zone A,
    issue 12); the paper's 5 ms on every DOF stays admissible on both tables."""
    t = ControllerSettings().validated(model).t_sigma
    np.testing.assert_array_equal(t, MARGIN_T_SIGMA_S)
    np.testing.assert_array_equal(t, [5e-3, 5e-3, 3e-3, 2.7e-3, 2.7e-3])
    assert np.all(t >= t_sigma_min_q_s(model))
    paper = ControllerSettings(t_sigma_s=PAPER_T_SIGMA_S).validated(model)
    assert paper.t_sigma_s == (PAPER_T_SIGMA_S,) * 5 == (5e-3,) * 5


def test_t_sigma_below_bound_refused_with_reason(model):
    bound = t_sigma_min_s(model)
    with pytest.raises(ControllerParameterError, match=r"T_i \+ T_F \+ T_S"):
        ControllerSettings(t_sigma_s=0.95 * bound).validated(model)
    ControllerSettings(t_sigma_s=bound).validated(model)  # the bound itself is allowed


def test_t_sigma_above_max_refused(model):
    with pytest.raises(ControllerParameterError, match="maximum"):
        ControllerSettings(t_sigma_s=T_SIGMA_MAX_S * 1.01).validated(model)


def test_one_dof_out_of_range_is_named(model):
    t = [5e-3, 5e-3, 5e-3, 1e-3, 5e-3]
    with pytest.raises(ControllerParameterError, match=r"t_sigma\[phi_x\]"):
        ControllerSettings(t_sigma_s=t).validated(model)


@pytest.mark.parametrize("change, pattern", [
    (dict(mode="pid"), "mode"),
    (dict(estimator="magic"), "estimator"),
    (dict(sliding_law="tanh"), "sliding_law"),
    (dict(force_limit_fraction=1.5), "force_limit_fraction"),
    (dict(sliding_u_max_fraction=0.0), "sliding_u_max_fraction"),
    (dict(velocity_limit=[0.1, 0.1, -1.0, 0.1, 0.1]), r"velocity_limit\[dz\]"),
    (dict(position_limit_fraction=1.0), "position_limit_fraction"),
])
def test_invalid_settings_refused(model, change, pattern):
    with pytest.raises(ControllerParameterError, match=pattern):
        ControllerSettings(**change).validated(model)


def test_wrong_length_refused():
    with pytest.raises(ControllerParameterError, match="t_sigma"):
        ControllerSettings(t_sigma_s=[5e-3, 5e-3])


def test_scalar_t_sigma_applies_to_all_dof():
    assert ControllerSettings(t_sigma_s=8e-3).t_sigma_s == (8e-3,) * 5


def test_refused_apply_keeps_old_settings(model):
    c = Controller(model, ControllerSettings(t_sigma_s=6e-3))
    for _ in range(5):
        c.update(np.zeros(5), np.zeros(5))
    before = c.settings
    with pytest.raises(ControllerParameterError):
        c.apply(before.replace(t_sigma_s=1e-3))
    assert c.settings is before
    c.update(np.zeros(5), np.zeros(5))  # still runs


def test_parameter_declarations_match_settings():
    names = [spec.name for spec in CONTROLLER_PARAMETERS]
    fields = [f.name for f in dataclasses.fields(ControllerSettings)]
    assert sorted(names) == sorted(["t_sigma" if f == "t_sigma_s" else f for f in fields])
    defaults = ControllerSettings().to_parameters()
    for spec in CONTROLLER_PARAMETERS:
        assert isinstance(spec, ParamSpec)
        assert spec.read_only is False
        assert spec.description
        assert spec.default == defaults[spec.name]


def test_from_parameters_round_trip(model):
    settings = ControllerSettings(mode="decoupled", t_sigma_s=[4e-3, 4e-3, 6e-3, 5e-3, 5e-3],
                                  sliding_law="sign", reference_prefilter=False)
    again = ControllerSettings.from_parameters(settings.to_parameters())
    assert again == settings
    partial = ControllerSettings.from_parameters({"mode": "sliding_mode"}, base=settings)
    assert partial.mode == "sliding_mode" and partial.t_sigma_s == settings.t_sigma_s
    single = ControllerSettings.from_parameters({"t_sigma": [7e-3]})
    assert single.t_sigma_s == (7e-3,) * 5


def test_t_sigma_parameter_is_one_value_or_five():
    """`t_sigma` sets all five DOF with one value, or each with five; it shows as one value
    when all DOF share it."""
    assert ControllerSettings.from_parameters({"t_sigma": 8e-3}).t_sigma_s == (8e-3,) * 5
    per_dof = [4e-3, 4e-3, 6e-3, 5e-3, 5e-3]
    assert ControllerSettings.from_parameters({"t_sigma": per_dof}).t_sigma_s == tuple(per_dof)
    base = ControllerSettings(t_sigma_s=per_dof)
    assert ControllerSettings.from_parameters({"t_sigma": 6e-3}, base=base).t_sigma_s == \
        (6e-3,) * 5
    assert ControllerSettings(t_sigma_s=9e-3).to_parameters()["t_sigma"] == 9e-3
    assert ControllerSettings(t_sigma_s=per_dof).to_parameters()["t_sigma"] == per_dof
    with pytest.raises(ControllerParameterError, match="t_sigma"):
        ControllerSettings.from_parameters({"t_sigma": "fast"})
