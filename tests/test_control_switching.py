"""Bumpless handover inside the Controller: equilibrium start, set_model, mode/T_sigma changes on
the linear model of the whole chain (current loop (9), sensor filter, one-sample delay)."""

import time
from pathlib import Path

import numpy as np
import pytest

from amb_controller.core import MODEL_RAMP_SPACING, MODEL_RAMP_STEPS, Controller
from amb_controller.parameters import MARGIN_T_SIGMA_S, MODES, ControllerSettings
from amb_controller.reference_plant import LinearPlant
from amb_model import holding_force_q, load_table

CONFIG = Path(__file__).resolve().parents[1] / "config"
LOAD = np.array([300.0, -200.0, 2000.0, 150.0, -100.0])  # static disturbance force (N, N m)
REF = np.array([5e-6, -5e-6, 10e-6, 5e-6, -5e-6])


@pytest.fixture(scope="module")
def model():
    return load_table(CONFIG / "rtp1.yaml")


def chain(model, mass_matrix=None):
    return LinearPlant.from_model(model, mass_matrix=mass_matrix, current_order=2,
                                  sensor_filter_s=model.sensor_filter_s, delay_samples=1)


def run(model, settings, n, action=None, at=None, plant_mass=None):
    """Linear stiffness everywhere (the linear plant); equilibrium start under LOAD."""
    controller = Controller(model, settings.replace(stiffness_compensation="linear"))
    plant = chain(model, plant_mass)
    controller.reset(f_hold_q=-LOAD)
    plant.reset(f_hold_q=-LOAD)
    q = np.zeros((n, 5))
    for k in range(n):
        if k == at:
            action(controller)
        f = controller.update(plant.measure(), REF)
        plant.step(f, LOAD)
        q[k] = plant.q
    return q


@pytest.mark.parametrize("mode", MODES)
def test_equilibrium_start_output_is_the_hold_force(model, mode):
    c = Controller(model, ControllerSettings(mode=mode))
    hold = np.array([10.0, -20.0, 300.0, 900.0, -900.0])
    c.reset(f_hold_q=hold)
    np.testing.assert_allclose(c.update(np.zeros(5), np.zeros(5)), hold, rtol=1e-9, atol=1e-6)


@pytest.mark.parametrize("after", MODES)
@pytest.mark.parametrize("before", MODES)
def test_mode_and_t_sigma_switch_settled_is_exact(model, before, after):
    """Settled under load: switching mode and T_sigma (5 -> 9 ms) moves nothing (< 1 nm)."""
    n, at = 1200, 900
    old = ControllerSettings(mode=before, t_sigma_s=5e-3)
    new = old.replace(mode=after, t_sigma_s=9e-3, stiffness_compensation="linear")
    q_switch = run(model, old, n, lambda c: c.apply(new), at)
    q_plain = run(model, old, n)
    assert np.max(np.abs(q_switch - q_plain)) < 1e-9


@pytest.mark.parametrize("mode", MODES)
def test_set_model_with_workpiece_is_bumpless(model, mode):
    """The plant carries +800 kg (cog 0.1 m off the axis) from the start; the controller learns
    it at run time through set_model. The switch itself moves the table by < 0.05 um, and the
    model update does not destabilise anything."""
    loaded = model.with_payload(800.0, cog_m=(0.1, 0.0, 0.05))
    n, at = 1600, 1000
    q_switch = run(model, ControllerSettings(mode=mode), n,
                   lambda c: c.set_model(loaded), at, plant_mass=loaded.mass_matrix)
    q_plain = run(model, ControllerSettings(mode=mode), n, plant_mass=loaded.mass_matrix)
    assert np.max(np.abs(q_switch - q_plain)) < 0.05e-6
    assert np.max(np.abs(q_switch[-100:] - REF)) < 0.05e-6


def test_set_model_updates_the_decoupling_mass_matrix(model):
    loaded = model.with_payload(800.0, cog_m=(0.1, 0.0, 0.05))
    c = Controller(model, ControllerSettings(mode="decoupled"))
    c.set_model(loaded)
    assert c.model is loaded
    # in MODEL_RAMP_STEPS steps, MODEL_RAMP_SPACING samples apart: the first one at once
    first = model.mass_matrix + (loaded.mass_matrix - model.mass_matrix) / MODEL_RAMP_STEPS
    np.testing.assert_allclose(c._law.mass_matrix, first)
    f_hold = holding_force_q(loaded)
    for k in range(1, MODEL_RAMP_STEPS * MODEL_RAMP_SPACING + 1):
        c.update(np.zeros(5), np.zeros(5), f_ref=f_hold)
        step = 1 + k // MODEL_RAMP_SPACING
        np.testing.assert_allclose(c._law.mass_matrix, model.mass_matrix + (
            loaded.mass_matrix - model.mass_matrix) * (min(step, MODEL_RAMP_STEPS)
                                                       / MODEL_RAMP_STEPS), err_msg=str(k))
    np.testing.assert_allclose(c._law.mass_matrix, loaded.mass_matrix)


class _UnsolvableDesign:
    """The part of a `KalmanObserver` `DesignSolver.request` asks, for a design no process can
    solve (no model)."""

    def design_key(self, model, tuning):
        return ("unsolvable",)

    def prepared(self, model, tuning):
        return False

    def design_arguments(self, model, tuning):
        return (None, tuning, 0.0, 5e-4, 1)


def test_a_design_the_solver_process_cannot_solve_is_logged_once_and_counted(tmp_path):
    """A realtime controller node (its `DesignSolver`): a design that fails in the solver's
    process is recorded in events.jsonl once, whatever the number of /diagnostics turns, and
    counted there (`design_errors`)."""
    import json
    import os

    import rclpy

    from amb_controller.node import ControllerNode
    from amb_model.configs import config_path

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(os.environ["ROS_DOMAIN_ID"]),
               args=["--ros-args", "--params-file", str(config_path("rtp1")),
                     "-p", f"record_dir:={tmp_path}"])
    try:
        node = ControllerNode(context=ctx)
        try:
            solver = node.side.design_solver
            assert solver is not None, "a realtime node has a design solver"
            solver.request(_UnsolvableDesign(), node.side.model, None)
            deadline = time.monotonic() + 60.0     # the process's imports: about a second
            while solver.waiting and time.monotonic() < deadline:
                solver.poll()
                time.sleep(0.01)
            assert len(solver.errors) == 1 and "AttributeError" in solver.errors[0]
            for _ in range(3):
                extra = dict(node._diagnostic_status()[2])
                assert extra["design_errors"] == "1"
            node._deferred.run_all()
            events = [json.loads(line) for line in (tmp_path / "events.jsonl").read_text()
                      .splitlines()]
            failed = [e for e in events if e["event"] == "observer design failed"]
            assert [e["error"] for e in failed] == solver.errors
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=ctx)


@pytest.mark.parametrize("mode", ["cascade", "decoupled"])
def test_the_mass_ramp_rewrites_the_kernels_gains_without_binding_it_again(model, monkeypatch,
                                                                           mode):
    """Each step of the mass ramp after `set_model` writes the law's gains into the C kernel's
    bound arrays (`_KernelUpdate.retarget`) instead of binding the kernel anew (0.5-0.8 ms a
    step on the 2-core machines, a period and more, seven times): the commands are those of
    a binding anew, to the bit."""
    loaded = model.with_payload(800.0, cog_m=(0.1, 0.0, 0.05))
    rng = np.random.default_rng(3)
    q_meas = rng.normal(0.0, 2e-6, (20 + MODEL_RAMP_STEPS * MODEL_RAMP_SPACING + 10, 5))

    def controller():
        c = Controller(model, ControllerSettings(mode=mode))
        c.reset(f_hold_q=holding_force_q(model))
        return c

    probe = controller()
    probe.update(np.zeros(5), np.zeros(5), f_ref=holding_force_q(model))
    binding = type(probe._kernel)                   # the class of a kernel binding
    bindings = []
    init = binding.__init__
    monkeypatch.setattr(binding, "__init__",
                        lambda self, *args: bindings.append(1) or init(self, *args))

    def commands():
        c = controller()
        out = []
        for k, q in enumerate(q_meas):
            if k == 20:
                c.set_model(loaded)
                del bindings[:]
            out.append(c.update(q, np.zeros(5), f_ref=holding_force_q(loaded)).copy())
        assert c.kernel == "c"
        np.testing.assert_allclose(c._law.mass_matrix, loaded.mass_matrix if mode ==
                                   "decoupled" else loaded.mass_matrix_diagonal)
        return np.array(out), len(bindings)

    in_place, bound_in_place = commands()
    monkeypatch.setattr(binding, "retarget", lambda self, *args: False)
    anew, bound_anew = commands()
    assert bound_in_place == 1           # the new model's own, at the sample that takes it
    assert bound_anew == MODEL_RAMP_STEPS
    np.testing.assert_array_equal(in_place, anew)


@pytest.mark.parametrize("after", MODES)
def test_switch_to_a_quieter_observer_settled_is_exact(model, after):
    """From MARGIN_T_SIGMA_S (fast disturbance state below 5 ms) to 9 ms (the fixed one): the
    redesigned observer replays the recent samples (`KalmanObserver.replay`), and the switch
    moves nothing either (< 1 nm)."""
    n, at = 1200, 900
    old = ControllerSettings(mode="cascade", t_sigma_s=MARGIN_T_SIGMA_S)
    new = old.replace(mode=after, t_sigma_s=9e-3, stiffness_compensation="linear")
    q_switch = run(model, old, n, lambda c: c.apply(new), at)
    q_plain = run(model, old, n)
    assert np.max(np.abs(q_switch - q_plain)) < 1e-9


def test_replay_gives_the_state_of_the_design_run_all_along(model):
    """`KalmanObserver.replay`: the sliding mode's observer (fixed disturbance random walk) run
    over the last `settling_samples` of what the cascade's at MARGIN_T_SIGMA_S recorded ends
    where the same design run from the start is, to its tolerance (1e-3) of the two designs'
    difference; the Controller does that on a switch to the quieter disturbance state."""
    from amb_controller.observer import KalmanObserver, ObserverHistory, ObserverTuning

    base = ObserverTuning()
    fast = KalmanObserver(model, tuning=base.for_loop(MARGIN_T_SIGMA_S, "cascade"))
    quiet = KalmanObserver(model, tuning=base.for_loop(MARGIN_T_SIGMA_S, "sliding_mode"))
    assert np.all(np.asarray(quiet.tuning.disturbance_accel)
                  <= np.asarray(fast.tuning.disturbance_accel))
    history = ObserverHistory(fast, 128)
    rng = np.random.default_rng(0)
    for _ in range(400):
        y = rng.normal(size=5) * 1e-6
        u = rng.normal(size=5) * 1e3
        for obs in (fast, quiet):
            obs.estimate(y)
            obs.commit(u)
        history.record()
    replayed = KalmanObserver(model, tuning=quiet.tuning)
    steps = replayed.replay(history)
    assert steps == replayed.settling_samples() and 10 <= steps <= 100
    for name, block in quiet.index.items():   # q, v, f, fdot, y, d: each block in its units
        apart = np.abs(fast.x_pred[block] - quiet.x_pred[block]).max()
        error = np.abs(replayed.x_pred[block] - quiet.x_pred[block]).max()
        assert error <= 2e-3 * apart, (name, error, apart)     # measured: at most 4e-4
        assert apart > 0.0 or name in ("f", "fdot")   # the coils' states follow the commands
    np.testing.assert_array_equal(replayed._cmd_block, fast._cmd_block)   # the same commands


def test_the_history_is_kept_only_where_a_switch_can_quiet_the_observer(model):
    c = Controller(model, ControllerSettings(t_sigma_s=MARGIN_T_SIGMA_S))
    assert c._history is not None and c._history.observer is c._estimator
    c.apply(c.settings.replace(mode="sliding_mode"))     # the fixed random walk: nothing quieter
    assert c._history is None
    c.apply(c.settings.replace(mode="decoupled"))
    assert c._history is not None
    assert Controller(model, ControllerSettings(t_sigma_s=5e-3))._history is None


@pytest.mark.parametrize("seed", [0, 1])
def test_switch_into_the_sliding_mode_at_the_margin_tuning_is_bumpless(seed):
    """Full plant with sensor noise, RTP1, cascade -> sliding mode at MARGIN_T_SIGMA_S: the
    switch moves the table about as much as the two modes' different answers to the same noise
    (`switch_noise_floor_q`). Seeds 0-5: 2.8-4.0 against a floor of 2.8-3.6 (um / urad); with
    the observer redesigned at the switch from the fast disturbance state it was 6.4-33.8."""
    from amb_loop.sim import run_scenario

    r = run_scenario(mode="cascade", t_sigma_s=MARGIN_T_SIGMA_S, switch_mode="sliding_mode",
                     switch_at_s=0.1, duration_s=0.3, seed=seed)
    excursion, floor = np.array(r["switch_excursion_q"]), np.array(r["switch_noise_floor_q"])
    assert excursion.max() < 2.0 * floor.max(), (excursion, floor)


WORKPIECE = (600.0, (0.01, 0.0, 0.2), (120.0, 120.0, 0.0))   # kg, cog (m), J (kg m^2)


def _give(side, what: str, model):
    """New settings, a workpiece or both to `side`; returns (settings, model) expected."""
    settings, new_model = side.settings, side.model
    if what in ("settings", "both"):
        settings = side.settings.replace(t_sigma_s=0.004)
        side.apply(settings)
    if what in ("workpiece", "both"):
        new_model = model.with_payload(*WORKPIECE)
        side.set_model(new_model)
    return settings, new_model


@pytest.mark.parametrize("what", ["settings", "workpiece", "both"])
def test_a_switch_given_ahead_solves_no_design_in_the_sample(model, monkeypatch, what):
    """The observer designs of settings or a workpiece given to the controller side (a
    parameter or service callback) and of their landing settings (the paper's 5 ms off the
    operating point) are solved where they are given, and at construction for the first
    ones: the sample that switches to them, in the per-sample path, only folds them (the
    Riccati equation took 7-11 ms a switch there, 14-22 periods of a realtime loop). The
    prepared design is the one solved afresh, to the bit."""
    from amb_controller import observer
    from amb_controller.composition import ControllerSide

    side = ControllerSide(model, ControllerSettings(t_sigma_s=MARGIN_T_SIGMA_S),
                          initial_state="levitating")
    for k in range(20):
        side.step(k, np.zeros(5), np.zeros(5))
    settings, new_model = _give(side, what, model)
    solved = []
    solve = observer.KalmanObserver._solve
    monkeypatch.setattr(observer.KalmanObserver, "_solve",
                        lambda self, *args: solved.append(args) or solve(self, *args))
    side.step(20, np.zeros(5), np.zeros(5))
    assert side.model is new_model and side.controller.settings is settings
    side.controller.apply(side.landing_settings)       # and the landing settings of these
    side.controller.apply(side.settings)
    assert solved == [], f"{len(solved)} designs solved in the per-sample path"
    running = side.controller._estimator
    np.testing.assert_array_equal(solve(running, new_model, running.tuning).gain, running.gain)


@pytest.mark.parametrize("ran", [True, False])
def test_a_workpiece_s_f_s_and_limits_are_built_ahead_in_the_deferred_work(model, monkeypatch,
                                                                           ran):
    """A workpiece given with a `defer` (a realtime node's deferred work): its f_s
    (`MagnetStiffness`) and the supervisor's limits are built in the deferred work, neither
    where it is given nor in the sample that takes it; deferred work that did not run yet
    leaves them to that sample, with the same commands."""
    from amb_controller import core, supervisor
    from amb_controller.composition import ControllerSide

    def commands(defer):
        side = ControllerSide(model, ControllerSettings(t_sigma_s=0.005),
                              initial_state="levitating", defer=defer)
        rng = np.random.default_rng(5)
        out = [side.step(k, rng.normal(0.0, 1e-6, 5), np.zeros(5)).command for k in range(20)]
        new_model = model.with_payload(*WORKPIECE)
        built.clear()
        side.set_model(new_model)
        given = list(built)
        if ran:
            for work in deferred:
                work()
        ahead = list(built)
        out += [side.step(k, rng.normal(0.0, 1e-6, 5), np.zeros(5)).command
                for k in range(20, 60)]
        assert side.model is new_model
        return np.array(out), given, ahead, list(built)

    built = []
    stiffness, limits = core.MagnetStiffness, supervisor.Supervisor._limits_for
    monkeypatch.setattr(core, "MagnetStiffness",
                        lambda *args: built.append("f_s") or stiffness(*args))
    monkeypatch.setattr(supervisor.Supervisor, "_limits_for",
                        lambda self, m: built.append("limits") or limits(self, m))
    deferred = []
    later, given, ahead, after = commands(deferred.append)
    assert given == [] and len(deferred) == 1
    if ran:
        assert ahead == after == ["f_s", "limits"]      # none in the sample that took it
    else:
        assert after == ["f_s", "limits"]               # that sample built them
    at_once, given, _, after = commands(None)
    assert given == after == ["f_s", "limits"]          # where it is given
    np.testing.assert_array_equal(later, at_once)


@pytest.mark.parametrize("what", ["settings", "workpiece", "both"])
def test_realtime_switches_wait_for_their_designs_from_the_solver_process(model, monkeypatch,
                                                                          what):
    """With a `DesignSolver` (a realtime controller): the observer designs of new settings, of
    a workpiece announced, or of both, are solved in its process, none in this one; they are
    taken together at the first sample after the designs came, logged at that sample for the
    replay, and the design is the one solved here, to the bit. The solver's process ends with
    `close`."""
    from amb_controller import observer
    from amb_controller.composition import ControllerSide
    from amb_controller.design_solver import DesignSolver

    solver = DesignSolver()
    try:
        side = ControllerSide(model, ControllerSettings(t_sigma_s=0.005),
                              initial_state="levitating", design_solver=solver)
        solved_here = []
        solve = observer.solve_design
        monkeypatch.setattr(observer, "solve_design",
                            lambda *args: solved_here.append(args) or solve(*args))
        seq = 0
        for seq in range(5):
            side.step(seq, np.zeros(5), np.zeros(5))
        settings, new_model = _give(side, what, model)
        taken = None
        deadline = time.monotonic() + 60.0     # the process's imports: about a second
        while taken is None and time.monotonic() < deadline:
            seq += 1
            side.step(seq, np.zeros(5), np.zeros(5))
            if side.model is new_model and side.controller.settings is settings:
                taken = seq
            else:   # nothing of it before all of it
                assert side.model is model
                assert what == "workpiece" or side.settings is not settings
            time.sleep(0.001)
        assert taken is not None, "not taken within 60 s"
        assert solved_here == [], "a design was solved in this process"
        kinds = {"settings": ["settings"], "workpiece": ["model"], "both": ["model", "settings"]}
        assert [(s, kind) for s, kind, _ in side.input_log] == [(taken, k) for k in kinds[what]]
        running = side.controller._estimator
        np.testing.assert_array_equal(
            solve(*running.design_arguments(new_model, running.tuning)).gain, running.gain)
    finally:
        solver.close()
    assert not solver.alive
