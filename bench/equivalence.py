"""Numerical equivalence of two versions of the cores: record closed-loop runs, compare them.

Usage:
    python bench/equivalence.py record OUT.npz      # with the sources on sys.path
    python bench/equivalence.py compare A.npz B.npz

To compare a change against a commit: export the commit's ``src`` (``git archive``), record with
``PYTHONPATH=<that>/src``, record again with the working tree, compare. Scenarios: the three modes
on the full plant (levitating, 40 um reference step, 2 kN force step, sensor noise), the sign
law, the linear stiffness feed-forward, the direct estimate on the ideal plant, a mode and
T_sigma switch, a lift-off with shaped CNC moves and a landing (supervisor, trajectory
generator, bearing contacts); each with the config's sensor noise and quantisation and once
without (``clean_``). ``compare`` prints the largest differences per signal relative to the
signal's largest value. Without noise, floating-point rounding shows as about 1e-9 and below
and a change of behaviour as far more; with the 0.1 um quantisation a rounding difference can
move a sample to the next quantisation step, and the runs then differ like two noise
realisations (statistically the same, not sample for sample).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import json
import sys

import numpy as np

SIGNALS = ("q", "q_meas", "f_q", "i_ref", "coil_current", "state")


def _scenarios(clean: bool):
    from amb_controller.parameters import ControllerSettings
    from amb_loop.closed_loop import ClosedLoop
    from amb_plant_sim.plant import PlantOptions

    n = 1600
    options = PlantOptions(noise_std_m=0.0, quantisation_m=0.0) if clean else None

    def step_run(settings, plant="full"):
        loop = ClosedLoop(_model(), plant=plant, controller_settings=settings,
                          plant_options=options if plant == "full" else None,
                          initial_state="levitating", reference_shaping=False, trips=False)
        for k in range(n):
            if k == 200:
                loop.side.set_target([0.0, 0.0, 40e-6, 0.0, 0.0])
            loop.step(np.array([0.0, 0.0, 2000.0, 0.0, 0.0]) if k >= 900 else None)
        return loop

    def switch_run():
        loop = ClosedLoop(_model(), controller_settings=ControllerSettings(mode="cascade"),
                          plant_options=options, initial_state="levitating",
                          reference_shaping=False, trips=False)
        for k in range(n):
            if k == 400:
                loop.side.apply(ControllerSettings(mode="sliding_mode"))
            if k == 800:
                loop.side.apply(ControllerSettings(mode="decoupled", t_sigma_s=8e-3))
            if k == 1200:
                loop.side.set_model(_model().with_payload(500.0, [0.05, 0.0, 0.1], [10, 10, 0]))
            loop.step(np.array([300.0, 0.0, 1000.0, 0.0, 0.0]) if k >= 100 else None)
        return loop

    def operation_run():
        loop = ClosedLoop(_model(), plant_options=options, initial_state="landed",
                          measure_touchdown=True)
        loop.request("levitate")
        for k in range(9000):
            if k == 3000:
                loop.side.set_target([10e-6, 0.0, 20e-6, 0.0, 20e-6])
            if k == 5000:
                loop.side.set_target([0.0, -10e-6, 0.0, 10e-6, 0.0])
            if k == 7000:
                loop.request("land")
            loop.step()
        return loop

    yield "cascade", lambda: step_run(ControllerSettings(mode="cascade"))
    yield "sliding_mode", lambda: step_run(ControllerSettings(mode="sliding_mode"))
    yield "decoupled", lambda: step_run(ControllerSettings(mode="decoupled"))
    yield "sign_law", lambda: step_run(ControllerSettings(
        mode="sliding_mode", sliding_law="sign", sliding_u_max_fraction=0.02))
    yield "linear_stiffness", lambda: step_run(ControllerSettings(
        stiffness_compensation="linear", reference_prefilter=False))
    yield "ideal_direct", lambda: step_run(ControllerSettings(
        estimator="direct", stiffness_compensation="linear"), plant="ideal")
    yield "switching", switch_run
    yield "operation", operation_run


_MODEL = None


def _model():
    global _MODEL
    if _MODEL is None:
        from amb_model import load_table
        from amb_model.configs import config_path
        _MODEL = load_table(config_path("rtp1"))
    return _MODEL


def record(path: str) -> None:
    out = {}
    scenarios = [(f"clean_{name}", run) for name, run in _scenarios(clean=True)]
    scenarios += list(_scenarios(clean=False))
    for name, run in scenarios:
        loop = run()
        rec = loop.record()
        for signal in SIGNALS:
            out[f"{name}/{signal}"] = np.asarray(getattr(rec, signal), dtype=float)
        out[f"{name}/events"] = np.array(json.dumps(loop.events))
    np.savez_compressed(path, **out)


def compare(path_a: str, path_b: str) -> int:
    a, b = np.load(path_a), np.load(path_b)
    worst = 0.0
    for key in sorted(a.files):
        if key.endswith("/events"):
            same = str(a[key]) == str(b[key])
            print(f"{key:28s} {'same' if same else 'DIFFER'}")
            if not same:
                ea, eb = json.loads(str(a[key])), json.loads(str(b[key]))
                for x, y in zip(ea, eb):
                    if x != y:
                        print(f"    first difference: {x} | {y}")
                        break
            continue
        x, y = a[key], b[key]
        if x.shape != y.shape:
            print(f"{key:28s} shape {x.shape} vs {y.shape}")
            worst = np.inf
            continue
        both = np.isfinite(x) & np.isfinite(y)
        scale = np.nanmax(np.abs(x)) if np.any(both) else 1.0
        diff = np.nanmax(np.abs(x - y)) if np.any(both) else 0.0
        rel = diff / scale if scale > 0 else diff
        worst = max(worst, rel) if key.split("/")[1] != "state" else worst
        print(f"{key:28s} max |diff| {diff:.3e}  relative to max |x| {rel:.3e}")
    print(f"worst relative difference: {worst:.3e}")
    return 0


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) == 2 and argv[0] == "record":
        record(argv[1])
        return 0
    if len(argv) == 3 and argv[0] == "compare":
        return compare(argv[1], argv[2])
    print(__doc__)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
