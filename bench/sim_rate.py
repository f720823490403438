"""Speed of `amb sim --duration 2 --ref-step 40e-6` (full plant, one scenario), repeated.

Usage: python bench/sim_rate.py [repeats] [duration_s]

Prints JSON per run: ``sim_s_per_wall_s`` as `amb sim` reports it (simulated time including the
settling, over the wall time of the measured part), and ``sim_s_per_cpu_s``: the whole
simulation (settling, measured part, summary) over the CPU time this process used for it. On a
shared machine the wall figure moves with the other processes' load; the CPU figure moves much
less, so it is the one to compare two versions with (run them interleaved).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import json
import sys
import time

from amb_loop.sim import Scenario, run_scenario
from amb_model import load_table
from amb_model.configs import DEFAULT_CONFIG, config_path


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    repeats = int(argv[0]) if argv else 3
    duration = float(argv[1]) if len(argv) > 1 else 2.0
    model = load_table(config_path(DEFAULT_CONFIG))
    scenario = Scenario(ref_step=40e-6, duration_s=duration)
    settle = 0.05 + 25.0 * scenario.t_sigma_s
    for _ in range(repeats):
        cpu0, wall0 = time.process_time(), time.perf_counter()
        summary = run_scenario(scenario, model=model)
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
        print(json.dumps({
            "sim_s_per_wall_s": round(summary["sim_s_per_wall_s"], 3),
            "sim_s_per_cpu_s": round((duration + settle) / cpu, 3),
            "cpu_s": round(cpu, 3), "wall_s_total": round(wall, 3),
            "overshoot": summary["overshoot"], "load_1min": os.getloadavg()[0]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
