"""The compiled per-sample kernel (amb_kernel): the C and numpy paths agree, and the loader.

Each core picks the C kernel or its numpy code when it is built (``AMB_KERNEL``), so two
instances built under either setting run side by side on the same inputs. Bounds: a
matrix-vector product in C sums its terms in column order, BLAS in blocks, so the two differ by
a few units of the last place of the larger terms (about 1e-15 of the row's scale); 1e-12 of
each output block's scale leaves a margin of 100 or more. Over a closed-loop run these
differences are fed back through the open-loop-unstable rotor (243 rad/s) for thousands of
samples: measured up to 4e-13 of each signal's largest value (bench/equivalence.py's clean
scenarios), bounded here at 1e-11.
"""

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import amb_kernel
from amb_actuators.coil_fault import CURRENT_LOOP_MODELS, CoilFaultSettings, CoilMonitor
from amb_actuators.core import ActuatorAllocator
from amb_controller.composition import ControllerSide
from amb_controller.core import Controller
from amb_controller.laws import MagnetStiffness
from amb_controller.observer import KalmanObserver
from amb_controller.parameters import (
    MARGIN_T_SIGMA_S,
    PAPER_T_SIGMA_S,
    ControllerSettings,
)
from amb_controller.vibration import VibrationMonitor
from amb_loop.closed_loop import ClosedLoop
from amb_model import holding_currents, load_table
from amb_model.configs import config_path
from amb_model.force_law import MIN_GAP_M
from amb_plant_sim.plant import Plant, PlantOptions
from amb_sensors.core import SensorTransform

SRC = Path(__file__).resolve().parents[1] / "src"
SEEDS = range(12)
TOL = 1e-12

pytestmark = pytest.mark.skipif(amb_kernel.library() is None,
                                reason=f"no C kernel here: {amb_kernel.status()}")


@pytest.fixture(scope="module")
def model():
    return load_table(config_path("rtp1"))


def both(monkeypatch, build):
    """(numpy instance, C instance) of `build()`."""
    monkeypatch.setenv("AMB_KERNEL", "numpy")
    reference = build()
    monkeypatch.setenv("AMB_KERNEL", "c")
    compiled = build()
    monkeypatch.delenv("AMB_KERNEL")
    return reference, compiled


def assert_close(compiled, reference, scale, what):
    compiled, reference = np.asarray(compiled, float), np.asarray(reference, float)
    bound = TOL * max(float(np.max(np.abs(scale))), 1e-300)
    worst = float(np.max(np.abs(compiled - reference)))
    assert worst <= bound, f"{what}: C and numpy differ by {worst:.3e} (bound {bound:.3e})"


def observer(model):
    """The controller's observer as `Controller` builds it: the magnets' known force and the
    law's f_s(q_hat) from the output map's gaps."""
    stiffness = MagnetStiffness(model, "nonlinear")
    obs = KalmanObserver(model)
    obs.set_known_force(stiffness.known_force())
    g = stiffness.gap_force
    obs.set_output_map(np.hstack([g.gap_matrix, np.zeros((len(g.gap_offset), 5))]),
                       g.gap_offset, force=stiffness.gap_map)
    obs.reset(f_hold_q=-(model.gravity_q + model.magnet_force_q0))
    return obs, g


@pytest.mark.parametrize("seed", SEEDS)
def test_observer_step_agrees_on_random_inputs_over_both_clip_branches(model, monkeypatch,
                                                                       seed):
    rng = np.random.default_rng(seed)
    (ref, g), (comp, _) = both(monkeypatch, lambda: observer(model))
    assert (ref.kernel, comp.kernel) == ("numpy", "c")
    clearance = float(np.max(g.gap_max - g.gap_min))
    low = high = 0
    for _ in range(60):
        # poses up to twice the bearing clearance: gaps below gap_min and above gap_max
        q = rng.normal(size=5) * clearance * np.array([1.0, 1.0, 1.0, 5e3, 5e3])
        comp.x_pred = ref.x_pred          # the same state before each step
        q_ref, v_ref = ref.estimate(q)
        q_c, v_c = comp.estimate(q)
        gaps = g.gap_matrix @ q_ref + g.gap_offset
        low += int(np.sum(gaps < g.gap_min))
        high += int(np.sum(gaps > g.gap_max))
        assert_close(q_c, q_ref, q_ref, "q_hat")
        assert_close(v_c, v_ref, v_ref, "v_hat")
        assert_close(comp.disturbance, ref.disturbance, ref.disturbance, "disturbance")
        # f_s(q_hat) sums terms far larger than itself where a gap is near its clip: the bound
        # is relative to the sum of the terms' magnitudes (the products' rounding in numpy's
        # BLAS depends on the CPU: 8.4e-9 N against 3.3e-9 N of |f_s| on an AMD EPYC, seed 4)
        clipped = np.minimum(np.maximum(gaps, g.gap_min), g.gap_max)
        terms = (np.abs(g.force_matrix) @ clipped**-2 + np.abs(g.force_offset)
                 + np.abs(g.linear) @ np.abs(q_ref))
        assert_close(comp.extra, ref.extra, terms, "f_s(q_hat)")
        assert_close(comp.x_pred, ref.x_pred, ref.x_pred, "next prediction")
        f_cmd = rng.normal(size=5) * 2e3
        ref.commit(f_cmd)
        comp.commit(f_cmd)
    assert low > 0 and high > 0, (low, high)   # both clip branches were taken


@pytest.mark.parametrize("seed", SEEDS)
def test_allocator_agrees_on_random_inputs_reachable_saturated_and_unreachable(model,
                                                                               monkeypatch,
                                                                               seed):
    rng = np.random.default_rng(seed)
    ref, comp = both(monkeypatch, lambda: ActuatorAllocator(model))
    assert (ref.kernel, comp.kernel) == ("numpy", "c")
    limit = np.asarray(model.current_limit_a, dtype=float)
    clearance = float(np.max(np.asarray(model.d_upper_m) - np.asarray(model.d_lower_m)))
    seen = {"clipped": 0, "unreachable": 0, "free": 0}
    for _ in range(200):
        f_q = rng.normal(size=5) * 10.0 ** rng.uniform(2.0, 5.5)
        q = rng.normal(size=5) * clearance * np.array([0.5, 0.5, 0.5, 2e3, 2e3])
        i_ref, sat_ref = ref.currents(f_q, q)
        i_c, sat_c = comp.currents(f_q, q)
        assert_close(i_c, i_ref, limit, "currents")
        assert_close(comp.force_pair_n, ref.force_pair_n, ref.force_pair_n, "pair forces")
        # the flags agree except for a current within rounding of its limit
        near = np.abs(np.abs(i_ref) - limit) <= 1e-9 * limit
        assert np.array_equal(sat_c[~near], sat_ref[~near])
        seen["clipped"] += int(np.sum(np.abs(i_ref) >= limit))
        seen["free"] += int(np.sum(~sat_ref))
        # the unreachable branch: alpha i^2 + beta i = F_A has no root ((8) at the gap)
        d = np.clip(model.d_op_m + model.A_actuators @ q, model.d_lower_m, model.d_upper_m)
        inv_u, inv_l = (np.maximum(model.k1 - d, MIN_GAP_M) ** -2.0,
                        np.maximum(model.k2 + d, MIN_GAP_M) ** -2.0)
        alpha, beta = model.a * (inv_u - inv_l), 2.0 * model.a * model.h0 * (inv_u + inv_l)
        seen["unreachable"] += int(np.sum(beta**2 + 4.0 * alpha * ref.force_pair_n < 0.0))
    assert all(seen.values()), seen


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("contact", [False, True])
def test_plant_step_agrees_from_random_states_with_and_without_contact(model, monkeypatch,
                                                                       seed, contact):
    """Contact-free: the holding currents with small random changes, near the centre (the C
    step every period). With contact: random currents up to the limits push the rotor onto
    the bearings, where periods are marched in blocks down to T_S / 1024 with the event times
    found by interpolation (a ratio of small differences), which amplifies the
    rounding of the steps before (each block with contact in C as well, `amb_plant_try_block`):
    measured up to 8.4e-11 of the state's scale over seeds 0-11, bounded at 1e-9."""
    rng = np.random.default_rng(seed)
    options = PlantOptions(noise_std_m=0.0, quantisation_m=0.0)
    ref, comp = both(monkeypatch, lambda: Plant(model, options))
    assert (ref.kernel, comp.kernel) == ("numpy", "c")
    clearance = float(np.min(np.asarray(model.d_upper_m) - np.asarray(model.d_lower_m)))
    limit = np.asarray(model.current_limit_a, dtype=float)
    hold = holding_currents(model)
    contacts = 0
    for _ in range(3):
        # rotations (rad) of about the same gap change over a lever of 0.5 m
        q = rng.normal(size=5) * clearance * (0.3 if contact else 0.05) * np.array(
            [1.0, 1.0, 1.0, 2.0, 2.0])
        dq = rng.normal(size=5) * (1e-4 if contact else 1e-5)
        for plant in (ref, comp):
            plant.reset(q=q, dq=dq)
        states = []
        for _ in range(30 if contact else 8):   # (the rotor falls onto the bearings in ~15)
            i_ref = (rng.uniform(-1.0, 1.0, size=10) * limit if contact
                     else hold + rng.normal(size=10) * 0.02 * limit)
            f = rng.normal(size=5) * 500.0
            ref.step(i_ref, f)
            comp.step(i_ref, f)
            contacts += int(np.any(ref.contact_force_q))
            states.append((ref.x, comp.x))
        x_ref = np.array([s[0] for s in states])
        x_c = np.array([s[1] for s in states])
        scale = np.max(np.abs(x_ref), axis=0)
        for j in range(x_ref.shape[1]):
            assert_close(x_c[:, j], x_ref[:, j], scale[j] * (1000.0 if contact else 1.0),
                         f"state[{j}]")
    assert (contacts > 0) == contact, contacts


#: the random poses below are sized for the paper's 5 ms gains (at the stiffer default every
#: sample saturates); the switch halfway goes to the default, MARGIN_T_SIGMA_S, per DOF
_PAPER = ControllerSettings(t_sigma_s=PAPER_T_SIGMA_S)
CONTROLLER_SETTINGS = {
    "cascade": _PAPER,
    "decoupled": _PAPER.replace(mode="decoupled"),
    "boundary layer": _PAPER.replace(mode="sliding_mode"),
    "sign law": _PAPER.replace(mode="sliding_mode", sliding_law="sign"),
    "linear stiffness": _PAPER.replace(stiffness_compensation="linear"),
    "predicted stiffness": _PAPER.replace(stiffness_compensation="predicted"),
}


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("case", CONTROLLER_SETTINGS)
def test_controller_update_agrees_with_limits_saturation_and_a_switch(model, monkeypatch, case,
                                                                      seed):
    """`Controller.update` in C against its Python lines: random poses and references beyond
    the position limit, pre-steering velocity and force now and then, a reference limit of
    its own now and then, forces beyond the output limit (saturation, the anti-windup hold),
    and a T_sigma switch halfway, from 5 ms to the per-DOF default (the handover's means and z
    go back to the Python lines and the C kernel is bound to the new law), and gaps of 1-3
    samples now and then (`coast`: the sample after runs the Python lines, then C again). Each output against
    the force limit, `last` against each field's scale: the integrator and the running means
    carry the rounding of the observer's products (module docstring) over the run, measured
    below 1e-13."""
    settings = CONTROLLER_SETTINGS[case]
    ref, comp = both(monkeypatch, lambda: Controller(model, settings))
    assert (ref.kernel, comp.kernel) == ("numpy", "c")
    rng = np.random.default_rng(seed)
    clearance = np.asarray(model.clearance_q_m, dtype=float)
    f_hold = rng.normal(size=5) * 1e3
    for c in (ref, comp):
        c.reset(f_hold_q=f_hold)
    limit = settings.force_limit_fraction * np.asarray(model.force_limit_q, dtype=float)
    saturated = 0
    for k in range(1200):
        q = rng.normal(size=5) * clearance * 0.1
        q_ref = rng.normal(size=5) * clearance * 0.3
        v_ref = rng.normal(size=5) * 1e-3 if k % 3 == 0 else None
        f_ref = rng.normal(size=5) * limit * 0.3 if k % 5 == 0 else None
        ref_limit = clearance * 0.05 if k % 7 == 0 else None
        if k == 600:
            switched = dataclasses.replace(settings, t_sigma_s=MARGIN_T_SIGMA_S)
            for c in (ref, comp):
                c.apply(switched)
        if k % 97 == 13:
            for c in (ref, comp):
                c.coast(1 + k % 3)
        out_ref = ref.update(q, q_ref, v_ref, f_ref, ref_limit)
        out_c = comp.update(q, q_ref, v_ref, f_ref, ref_limit)
        assert_close(out_c, out_ref, limit, f"output, sample {k}")
        near = np.abs(np.abs(out_ref) - limit) <= 1e-9 * limit
        assert np.array_equal(comp.saturated[~near], ref.saturated[~near]), k
        saturated += int(ref.saturated.any())
        if k % 50 == 0 or k == 599:
            for name, a, b in zip(ref.last._fields, comp.last, ref.last):
                if name == "saturated":
                    continue
                scale = np.max(np.abs(b)) * 10.0 if np.any(b) else 1.0
                assert_close(a, b, scale, f"last.{name}, sample {k}")
    assert comp.kernel == "c"
    assert 0 < saturated < 1200, saturated     # both sides of the output limit


def _sensor_run(model, transform, seed: int, fault: str):
    """Signals of a rotor moving around the centre with the shipped noise and quantisation, and
    one fault from sample 800 on; q, dq per sample and the health at the end."""
    rng = np.random.default_rng(seed)
    c = np.asarray(model.C_sensors, dtype=float)
    clearance = np.asarray(model.clearance_q_m, dtype=float)
    out = []
    for k in range(2000):
        x = c @ (0.05 * clearance * np.sin(k / 40.0 + np.arange(5))) + rng.normal(size=6) * 5e-7
        x = np.round(x / 1e-7) * 1e-7
        if k >= 800:
            if fault == "stuck":
                x[2] = 1e-5
            elif fault == "burst" and k < 900:
                x[0] += 2e-5 * rng.normal()
            elif fault == "drift":
                x[1] += (k - 800) * 3e-9
            elif fault == "dropout" and k == 1200:
                x[4] = 1.0
            elif fault == "gap" and k % 100 == 0:
                out.append(transform.update(x, samples_since_last=2))
                continue
            elif fault == "reset" and k % 300 == 0:
                transform.reset()
                _ = transform.detector.residual_m      # a read takes the state back
        out.append(transform.update(x))
    return np.array([np.concatenate(qd) for qd in out]), transform.health


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("fault", ["none", "stuck", "burst", "drift", "dropout", "gap",
                                   "reset"])
def test_sensor_transform_agrees_with_its_python_lines_through_each_fault(model, monkeypatch,
                                                                          fault, seed):
    """`SensorTransform.update` in C (samples where nothing is found) against its Python lines
    (every sample), through each fault the detector isolates or reports, a missed sample, a
    reset and a read of the detector: the same health, the same detector memories, q and dq
    within the products' rounding (q against the clearance, dq against its largest value)."""
    ref, comp = both(monkeypatch, lambda: SensorTransform(model))
    assert (ref.kernel, comp.kernel) == ("numpy", "c")
    out_ref, health_ref = _sensor_run(model, ref, seed, fault)
    out_c, health_c = _sensor_run(model, comp, seed, fault)
    assert health_c == health_ref
    assert health_ref.degraded == (fault in ("stuck", "burst", "drift", "dropout")), health_ref
    clearance = np.asarray(model.clearance_q_m, dtype=float)
    assert_close(out_c[:, :5], out_ref[:, :5], clearance, "q")
    assert_close(out_c[:, 5:], out_ref[:, 5:], out_ref[:, 5:], "dq")
    d_ref, d_c = ref.detector, comp.detector
    for name in ("_prev", "_same", "_energy", "_above", "_since_residual", "healthy"):
        assert np.array_equal(np.asarray(getattr(d_c, name), float),
                              np.asarray(getattr(d_ref, name), float)), name
    assert d_c._mean == pytest.approx(d_ref._mean, rel=1e-12, abs=1e-24)
    assert d_c.residual_m == pytest.approx(d_ref.residual_m, rel=1e-12, abs=1e-24)


@pytest.mark.parametrize("window_s", [5e-4, 0.01, 0.2])
def test_vibration_monitor_agrees_bit_for_bit_across_both_paths(model, monkeypatch, window_s):
    """`VibrationMonitor.push` in C against its Python lines, windows of 1, 20 and 400
    samples: the same statistics bit for bit (the same operations in the same order, no
    product), with repeated peaks (ties in the deque), a non-finite sample refused without a
    change, and the Python lines taking over for a sample given as a list and handing back."""
    clearance = np.asarray(model.clearance_q_m, dtype=float)
    ref, comp = both(monkeypatch, lambda: VibrationMonitor(model.sample_time_s, window_s,
                                                           clearance))
    assert (ref.kernel, comp.kernel) == ("numpy", "c")
    rng = np.random.default_rng(3)
    for k in range(3000):
        q = rng.normal(size=5) * 0.1 * clearance * (1.0 + np.sin(k / 100.0))
        if k % 333 == 0:
            q = np.zeros(5)
        if k % 500 == 7:
            with pytest.raises(ValueError, match="finite"):
                comp.push(np.full(5, np.nan))
        ref.push(q)
        comp.push(q.tolist() if k == 1500 else q)
        if k % 17 == 0 or k == 1501:
            for name, a, b in zip(ref.state._fields, comp.state, ref.state):
                assert np.array_equal(np.asarray(a), np.asarray(b)), (k, name)
            assert comp.worst_zone() == ref.worst_zone()


def test_coil_saturation_check_agrees_near_and_beyond_the_coils_capacity(model, monkeypatch):
    """`ControllerSide`'s check of which DOF the coils cannot carry at the estimated pose, in
    C against its numpy lines: commands whose largest pair force is 0.3-4 times the threshold
    of the check (half a pair's capacity at the operating point), poses across the clearance:
    the same DOF, or no check (None), in each of 2,000 cases, of which both kinds are many."""
    ref, comp = both(monkeypatch, lambda: ControllerSide(model, ControllerSettings(),
                                                         initial_state="levitating"))
    j_baf = np.asarray(model.J_BAF, dtype=float)
    clearance = np.asarray(model.clearance_q_m, dtype=float)
    rng = np.random.default_rng(11)
    kinds = {"none": 0, "clear": 0, "saturated": 0}
    for _ in range(2000):
        u = rng.normal(size=5)
        u *= rng.uniform(0.3, 4.0) / np.max(np.abs(j_baf @ u) / ref._near)
        q = rng.uniform(-0.9, 0.9, size=5) * clearance
        expected, got = ref._coil_saturated(u, q), comp._coil_saturated(u, q)
        assert (expected is None) == (got is None), (u, q)
        if expected is not None:
            assert np.array_equal(expected, got), (u, q, expected, got)
        kinds["none" if got is None else "saturated" if got.any() else "clear"] += 1
    assert min(kinds.values()) >= 100, kinds


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("current_loop", CURRENT_LOOP_MODELS)
def test_coil_monitor_agrees_through_failures_gaps_and_both_reference_modes(model, monkeypatch,
                                                                           current_loop,
                                                                           seed):
    """`CoilMonitor.measured` with its step and residual in C against the numpy lines, each
    current-loop model: slow references around the holding currents, the measured currents
    those references plus noise, one pair stuck and one open from halfway, gaps in the
    sequence (the numpy lines then step the periods), repeated samples, the exact reference
    seq and the delay model in turns. The same pairs failed at the same samples, the
    residuals within the loop model's rounding (against the current limit)."""
    settings = CoilFaultSettings(current_loop=current_loop)
    ref, comp = both(monkeypatch, lambda: CoilMonitor(model, settings))
    assert (ref.kernel, comp.kernel) == ("numpy", "c")
    rng = np.random.default_rng(seed)
    hold = holding_currents(model)
    limit = np.asarray(model.current_limit_a, dtype=float)
    failures, seq, phase = [], 0, rng.uniform(0.0, 6.0, size=10)
    for k in range(1500):
        seq += 3 if k % 97 == 0 else 1
        i_ref = hold + 0.05 * limit * np.sin(seq / 200.0 + phase)   # slow: the loops follow
        for mon in (ref, comp):
            mon.sent(seq, i_ref)
        i_meas = i_ref + rng.normal(size=10) * 0.002 * limit
        if k >= 750:
            i_meas[3], i_meas[7] = 0.0, 0.9 * limit[7]          # open, stuck
        ref_seq = seq - 1 if k % 2 else None
        new_ref = ref.measured(seq, i_meas, ref_seq)
        new_comp = comp.measured(seq, i_meas, ref_seq)
        if k % 211 == 0:                                         # repeated: nothing new
            assert comp.measured(seq, i_meas, ref_seq) == [] == ref.measured(seq, i_meas,
                                                                           ref_seq)
        assert new_comp == new_ref, k
        failures += new_ref
        assert_close(comp.residual_a, ref.residual_a, limit, f"residual, sample {k}")
    assert sorted(failures) == [3, 7] and comp.failed == ref.failed == {3: "open", 7: "stuck"}


@pytest.mark.parametrize("mode", ["cascade", "sliding_mode", "decoupled"])
def test_closed_loop_agrees_over_a_run(model, monkeypatch, mode):
    """Levitating, a 20 um step and a 1 kN force step, each signal against its largest
    value: the C kernel changes rounding only (module docstring)."""
    def run():
        loop = ClosedLoop(model, initial_state="levitating", reference_shaping=True,
                          controller_settings=ControllerSettings(mode=mode),
                          plant_options=PlantOptions(noise_std_m=0.0, quantisation_m=0.0))
        out, force = [], np.zeros(5)
        for k in range(2400):
            if k == 400:
                loop.side.set_target([0.0, 0.0, 20e-6, 0.0, 0.0])
            if k == 1200:
                force = np.array([0.0, 0.0, 1000.0, 0.0, 0.0])
            loop.step(force)
            out.append(np.concatenate([loop.plant.x, loop.plant.i_applied]))
        return np.array(out)
    reference, compiled = both(monkeypatch, run)
    diff = np.max(np.abs(compiled - reference), axis=0)
    scale = np.maximum(np.max(np.abs(reference), axis=0), 1e-300)
    assert np.all(diff <= 1e-11 * scale), float(np.max(diff / scale))
    assert np.max(np.abs(reference[-1, 2] - reference[1100, 2])) > 0.0   # the run moved


# -- the loader -----------------------------------------------------------------------------------
def _python(code, cache, **env):
    environ = {**os.environ, "XDG_CACHE_HOME": str(cache), "PYTHONPATH": str(SRC), **env}
    return subprocess.Popen([sys.executable, "-c", code], env=environ, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def test_four_processes_starting_at_once_compile_one_kernel(tmp_path):
    """A fresh cache: four processes build it together (each compiles to a temporary file and
    renames it into place), all load the C kernel, one file is left and no temporary."""
    code = ("import amb_kernel; lib = amb_kernel.library(); "
            "print(lib.path.name if lib else amb_kernel.status())")
    procs = [_python(code, tmp_path) for _ in range(4)]
    names = set()
    for proc in procs:
        out, err = proc.communicate(timeout=120)
        assert proc.returncode == 0, err
        names.add(out.strip())
    files = sorted(p.name for p in (tmp_path / "amb_kernel").iterdir())
    assert len(names) == 1 and files == sorted(names), (names, files)
    assert files[0].startswith("kernel-") and files[0].endswith(".so")


def test_no_compiler_falls_back_to_numpy_and_says_why(tmp_path):
    code = ("import amb_kernel; from amb_model import load_table; "
            "from amb_model.configs import config_path; from amb_plant_sim.plant import Plant; "
            "p = Plant(load_table(config_path('rtp1'))); p.step([0.0] * 10); "
            "print(amb_kernel.status()); print(amb_kernel.library())")
    proc = _python(code, tmp_path, CC="no-such-compiler-here")
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    status, lib = out.strip().splitlines()
    assert status == "per-sample kernel: numpy (no C compiler found ('no-such-compiler-here' " \
                     "is not on PATH))"
    assert lib == "None"
    # required but not there: a clear error, not a silent fallback
    proc = _python(code, tmp_path, CC="no-such-compiler-here", AMB_KERNEL="c")
    out, err = proc.communicate(timeout=120)
    assert proc.returncode != 0
    assert "KernelUnavailable: AMB_KERNEL=c: no C compiler found" in err


def test_amb_kernel_numpy_switches_it_off(monkeypatch):
    monkeypatch.setenv("AMB_KERNEL", "numpy")
    assert amb_kernel.library() is None
    assert amb_kernel.status() == "per-sample kernel: numpy (AMB_KERNEL=numpy)"
    monkeypatch.setenv("AMB_KERNEL", "C")
    assert amb_kernel.library() is not None
    assert amb_kernel.status().startswith("per-sample kernel: C (kernel-")
    monkeypatch.setenv("AMB_KERNEL", "fast")
    with pytest.raises(ValueError, match="AMB_KERNEL: expected one of"):
        amb_kernel.library()
