"""Benchmark of the controller core and of the offline loop.

Usage: python bench/sim_speed.py [config.yaml] [samples]

1. `Controller.update` per sample (us, p50 / p99 / max), each mode with the default observer
   and with the direct estimate, fed with the measured positions of a levitating run (so the
   laws see realistic signals); each call timed on its own.
2. The whole offline loop (`amb_loop.sim.simulate`, full plant): simulated seconds per wall
   second.
"""

from __future__ import annotations

import os

# Small matrices: BLAS threads only add contention on a loaded 2-core machine.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import sys
import time
from pathlib import Path

import numpy as np

from amb_controller.core import Controller
from amb_controller.parameters import MODES, ControllerSettings
from amb_loop.sim import simulate
from amb_model import load_table

ROOT = Path(__file__).resolve().parents[1]


def time_updates(model, settings, q_meas, q_ref) -> np.ndarray:
    """Seconds per `update` call (one entry per sample)."""
    controller = Controller(model, settings)
    controller.reset(f_hold_q=-(model.gravity_q + model.magnet_force_q0))
    out = np.empty(len(q_meas))
    clock = time.perf_counter
    for k in range(len(q_meas)):
        t0 = clock()
        controller.update(q_meas[k], q_ref[k])
        out[k] = clock() - t0
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    config = Path(argv[0]) if argv else ROOT / "config" / "rtp1.yaml"
    samples = int(argv[1]) if len(argv) > 1 else 20000
    model = load_table(config)
    run = simulate(model=model, ref_step=10e-6, duration_s=samples * model.sample_time_s)
    print(f"{model.name}: Controller.update, {samples} samples (us)")
    print(f"{'mode':14s} {'estimator':9s} {'p50':>6s} {'p99':>6s} {'max':>7s}")
    for mode in MODES:
        for estimator in ("observer", "direct"):
            dt = time_updates(model, ControllerSettings(mode=mode, estimator=estimator),
                              run.q_meas, run.q_ref) * 1e6
            print(f"{mode:14s} {estimator:9s} {np.percentile(dt, 50):6.1f} "
                  f"{np.percentile(dt, 99):6.1f} {dt.max():7.1f}")
    for mode in MODES:
        r = simulate(model=model, mode=mode, ref_step=10e-6, duration_s=2.0)
        print(f"offline loop, full plant, {mode}: "
              f"{r.summary['sim_s_per_wall_s']:.2f} simulated s per wall s "
              f"({r.wall_s / (r.t.size + 0.0) * 1e6:.0f} us per sample incl. settling)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
