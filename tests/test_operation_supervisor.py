"""Supervisor state machine: transitions, refusals with reasons, faults, outputs. The position
estimate here follows the reference exactly (a perfect table), so the logic is tested alone;
the full plant is in test_operation_closed_loop.py."""

from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from amb_controller.supervisor import (
    MachineState,
    Supervisor,
    SupervisorSettings,
    SupervisorSettingsError,
)
from amb_model import holding_force_q, load_table

CONFIGS = {name: Path(__file__).resolve().parents[1] / "config" / f"{name}.yaml"
           for name in ("rtp1", "rtp2")}


@pytest.fixture(scope="module")
def model():
    return load_table(CONFIGS["rtp1"]).with_payload(900.0, (0.05, -0.03, 0.15), (50.4, 50.4, 0))


def follow(sup, q, n, saturated=None, cnc=None, until=None):
    """Feed the supervisor its own reference as the estimate (a perfect table)."""
    outs = []
    for _ in range(n):
        out = sup.update(q, np.zeros(5), saturated, cnc)
        outs.append(out)
        q = out.q_ref if out.controller_enabled else q
        if until is not None and until(out):
            break
    return outs, q


def to_ready(sup, model):
    q = np.array(model.landed_q_m)
    assert sup.request("levitate")[0]
    outs, q = follow(sup, q, 4000, until=lambda o: o.state is MachineState.READY)
    assert outs[-1].state is MachineState.READY
    return outs, q


def test_state_values_are_the_published_strings():
    assert [s.value for s in MachineState] == ["landed", "lifting", "levitating", "ready",
                                               "landing", "fault"]
    assert str(MachineState.READY) == "ready"


@pytest.mark.parametrize("change, match", [
    ({"trip_clearance_fraction": 1.2}, "trip_clearance_fraction"),
    ({"saturation_time_s": 0.0}, "saturation_time_s"),
    ({"target_clearance_fraction": 0.7}, "below trip_clearance_fraction"),
    ({"ready_drop_fraction": 0.01}, "ready_drop_fraction"),
    ({"landing_gap_velocity_m_s": float("nan")}, "landing_gap_velocity_m_s"),
    ({"radial_landing": "yes"}, "radial_landing"),
])
def test_invalid_settings_are_refused_with_the_reason(change, match):
    with pytest.raises(SupervisorSettingsError, match=match):
        SupervisorSettings(**change)
    assert issubclass(SupervisorSettingsError, ValueError)


def test_landed_gives_no_levitation_force_and_refuses_land(model):
    sup = Supervisor(model)
    out = sup.update(model.landed_q_m)
    assert out.state is MachineState.LANDED and not out.controller_enabled
    assert out.force_scale == 0.0 and not out.use_landing_currents
    ok, msg = sup.request("land")
    assert not ok and "already landed" in msg
    ok, msg = sup.request("reset_fault")
    assert not ok and "no fault" in msg
    ok, msg = sup.request("fly")
    assert not ok and "unknown command" in msg
    assert sup.state is MachineState.LANDED


def test_lift_off_starts_in_equilibrium_and_runs_through_to_ready(model):
    sup = Supervisor(model)
    q0 = np.array(model.landed_q_m) + 1e-7
    ok, _ = sup.request("levitate")
    assert ok and sup.state is MachineState.LIFTING
    ok, msg = sup.request("levitate")
    assert not ok and "already lifting" in msg
    first = sup.update(q0)
    f_hold, q_reset = first.controller_reset
    assert_allclose(q_reset, q0)
    assert_allclose(f_hold, holding_force_q(model, q0))
    assert first.reference_limit_q is not None and np.all(first.reference_limit_q >= np.abs(q0))
    outs, q = follow(sup, first.q_ref, 4000, until=lambda o: o.state is MachineState.READY)
    states = [o.state for o in [first] + outs]
    assert states[-1] is MachineState.READY and outs[-1].ready
    assert MachineState.LEVITATING in states
    lifting = [o for o in [first] + outs if o.state is MachineState.LIFTING]
    gap_rates = np.array([model.A_actuators @ o.v_ref for o in lifting])
    assert np.max(np.abs(gap_rates)) <= SupervisorSettings().lift_gap_velocity_m_s * (1 + 1e-9)
    for o in outs[:50]:
        assert_allclose(o.f_ref, model.mass_matrix @ o.a_ref)
    assert_allclose(q, np.zeros(5), atol=1e-15)
    events = [e for o in [first] + outs for e in o.events]
    assert any("landed -> lifting" in e for e in events)
    assert any("levitating -> ready" in e for e in events)


def test_landing_approaches_the_bearings_slowing_down_and_releases_on_contact(model):
    sup = Supervisor(model)
    settings = sup.settings
    _, q = to_ready(sup, model)
    ok, _ = sup.request("land")
    assert ok and sup.state is MachineState.LANDING
    assert not sup.request("land")[0]
    outs, q = follow(sup, q, 6000, until=lambda o: o.state is MachineState.LANDED)
    assert outs[-1].state is MachineState.LANDED and not outs[-1].controller_enabled
    landing = [o for o in outs if o.controller_enabled]
    rest, end = sup.rest_q_m, sup.landing_end_q_m
    assert np.all(np.abs(end[:3]) > model.clearance_q_m[:3])          # beyond the bearings
    # the reference never passes the end of the approach, and is beyond the bearings at the end
    a = np.asarray(model.A_actuators)
    to_end = np.array([a @ (o.q_ref - end) for o in landing])
    assert np.all(to_end >= -1e-15)
    assert np.all(a @ (landing[-1].q_ref - rest) <= 0.0)
    # feedback share: 1 at the start, down to landing_feedback_fraction, then the release fade
    scales = [o.force_scale for o in landing]
    g = settings.landing_feedback_fraction
    assert scales[0] == pytest.approx(1.0, abs=1e-3)
    assert min(scales[:len(scales) // 2]) == pytest.approx(g)
    assert scales[-1] == 0.0 and np.all(np.diff(scales) <= 1e-12)
    # the static force the share does not carry is fed forward outside the controller:
    # g F_ctrl + (1 - g) f_hold(q_hat); the pre-steering is M a_ref alone
    k = len(landing) // 2                     # follow() feeds the previous q_ref as q_hat
    o, q_hat = landing[k], landing[k - 1].q_ref
    assert_allclose(o.f_ref, model.mass_matrix @ o.a_ref)
    assert_allclose(o.f_feedforward, (1.0 - o.force_scale) * holding_force_q(model, q_hat),
                    rtol=1e-12)
    # release: the feedback fades over release_feedback_s, the holding force over release_s
    start = next(i for i, o in enumerate(outs) if any("releasing" in e for e in o.events))
    release = outs[start + 1:len(landing)]
    n_fb = round(settings.release_feedback_s / model.sample_time_s)
    n_ff = round(settings.release_s / model.sample_time_s)
    assert len(release) == n_ff - 1
    assert release[n_fb - 2].force_scale > 0.0 and release[n_fb].force_scale == 0.0
    last = release[-1]
    assert_allclose(last.f_feedforward, holding_force_q(model, landing[-2].q_ref) / n_ff,
                    rtol=1e-9)
    assert outs[len(landing)].f_feedforward is None and not outs[-1].controller_enabled
    # near the bearings at most the touchdown speed, and onto them at overtravel / tau
    above = np.array([a @ (o.q_ref - rest) for o in landing])
    rates = np.array([a @ o.v_ref for o in landing])
    near = rates[above.max(axis=1) < 5e-6]
    assert near.shape[0] > 20
    assert np.max(np.abs(near)) <= settings.touchdown_gap_velocity_m_s * (1 + 1e-9)
    crossing = int(np.argmax(above.min(axis=1) <= 0.0))
    overtravel_gap = np.max(np.abs(a @ (end - rest)))
    assert crossing > 0
    step = settings.touchdown_gap_velocity_m_s * model.sample_time_s      # one sample's travel
    assert np.max(np.abs(rates[crossing])) <= (
        (overtravel_gap + step) / settings.touchdown_time_constant_s)


def test_cnc_target_out_of_range_is_refused_and_the_previous_kept(model):
    sup = Supervisor(model)
    _, q = to_ready(sup, model)
    good = np.array([0, 0, 20e-6, 0, 0])
    outs, q = follow(sup, q, 400, cnc=good)
    assert_allclose(outs[-1].q_ref, good, atol=1e-15)
    bad = np.array([0, 0, 80e-6, 0, 0])
    outs, q = follow(sup, q, 10, cnc=bad)
    refused = [e for o in outs for e in o.events if "cnc target refused" in e]
    assert len(refused) == 1 and "dz" in refused[0] and "outside" in refused[0]
    assert_allclose(outs[-1].q_ref, good, atol=1e-15)
    outs, _ = follow(sup, q, 5, cnc=[np.nan] * 5)
    assert any("finite" in e for o in outs for e in o.events)
    assert sup.state is MachineState.READY


def test_ready_is_lost_when_the_error_grows(model):
    sup = Supervisor(model)
    _, q = to_ready(sup, model)
    off = q + np.array([0, 0, -40e-6, 0, 0])
    out = sup.update(off)
    assert out.state is MachineState.LEVITATING and not out.ready
    assert any("ready lost: dz" in e for e in out.events)


def test_displacement_beyond_two_thirds_of_the_clearance_trips_to_a_controlled_landing(model):
    sup = Supervisor(model)
    _, q = to_ready(sup, model)
    tripped = q + np.array([0, 0, -0.7 * model.clearance_q_m[2], 0, 0])
    out = sup.update(tripped)
    assert out.state is MachineState.FAULT
    assert any("fault: displacement dz" in e and "0.667 of the clearance" in e for e in out.events)
    ok, msg = sup.request("levitate")
    assert not ok and "fault" in msg and "displacement dz" in msg
    ok, msg = sup.request("reset_fault")
    assert not ok and "in progress" in msg
    outs, _ = follow(sup, tripped, 8000, until=lambda o: not o.controller_enabled)
    assert all(not o.use_landing_currents for o in outs)
    assert sup.fault_landed and sup.state is MachineState.FAULT
    ok, msg = sup.request("levitate")
    assert not ok and "reset_fault first" in msg
    assert sup.request("reset_fault")[0]
    assert sup.state is MachineState.LANDED and sup.fault_reasons == ()


def test_sustained_saturation_is_a_fault_a_short_one_is_not(model):
    sup = Supervisor(model)
    _, q = to_ready(sup, model)
    settings = sup.settings
    n_short = int(0.5 * settings.saturation_time_s / model.sample_time_s)
    sat = np.array([False, False, True, False, False])
    outs, q = follow(sup, q, n_short, saturated=sat)
    outs, q = follow(sup, q, 10)
    assert sup.state is MachineState.READY
    outs, q = follow(sup, q, n_short, saturated=None)          # the counter runs down
    n_long = int(1.2 * settings.saturation_time_s / model.sample_time_s)
    outs, q = follow(sup, q, n_long, saturated=sat)
    assert sup.state is MachineState.FAULT
    assert any("force saturated in dz" in e for o in outs for e in o.events)


def test_saturation_that_flickers_with_noise_still_counts(model):
    sup = Supervisor(model)
    _, q = to_ready(sup, model)
    sat, free = np.array([0, 0, 1, 0, 0], bool), np.zeros(5, bool)
    for k in range(int(0.6 / model.sample_time_s)):           # saturated 2 samples in 3
        out = sup.update(q, np.zeros(5), free if k % 3 == 0 else sat)
        q = out.q_ref
    assert sup.state is MachineState.FAULT


def test_outside_fault_without_a_trusted_estimate_hands_over_to_the_landing_currents(model):
    sup = Supervisor(model)
    _, q = to_ready(sup, model)
    sup.report_fault("sensor watchdog: no position sample for 2 ms")
    out = sup.update(q)
    assert out.state is MachineState.FAULT and out.use_landing_currents
    assert not out.controller_enabled
    n = int(sup.settings.landing_currents_s / model.sample_time_s) + 2
    outs, _ = follow(sup, q, n)
    assert sup.fault_landed
    assert any("landing currents" in e for o in [out] + outs for e in o.events)
    assert sup.request("reset_fault")[0]


def test_non_finite_estimate_is_an_untrusted_fault(model):
    sup = Supervisor(model)
    _, _q = to_ready(sup, model)
    out = sup.update([0, 0, np.inf, 0, 0])
    assert out.state is MachineState.FAULT and out.use_landing_currents
    out = sup.update([0, 0, np.inf, 0, 0])
    assert out.events == ()                       # the same fault is not reported twice


def test_emergency_land_is_a_fault_with_a_controlled_landing(model):
    sup = Supervisor(model)
    _, q = to_ready(sup, model)
    ok, _ = sup.request("emergency_land")
    assert ok and sup.state is MachineState.FAULT
    assert sup.fault_reasons == ("emergency landing requested",)
    out = sup.update(q)
    assert out.controller_enabled and not out.use_landing_currents
    ok, msg = sup.request("emergency_land")
    assert not ok and "fault" in msg


def test_land_during_lift_off_turns_back(model):
    sup = Supervisor(model)
    q = np.array(model.landed_q_m)
    sup.request("levitate")
    _outs, q = follow(sup, q, 60)
    assert sup.state is MachineState.LIFTING
    assert sup.request("land")[0]
    out = sup.update(q)
    assert out.state is MachineState.LANDING
    assert_allclose(out.q_ref, q, atol=2e-8)       # continues from the present reference
