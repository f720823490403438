"""Benchmark of Plant.step and Plant.sample with default options: prints us per call.

Usage: python bench/plant_step.py [config.yaml] [steps]

Levitating: a truth-state PD (computed outside the timed call) keeps the rotor near the
operating point, so every step takes the contact-free path.  Resting: zero current, the rotor on
its safety bearings (cached discretisation of the contact set).  Each call is timed on its own;
the median and the mean over the run are printed.
"""

from __future__ import annotations

import os

# Small matrices: OpenBLAS threads only add contention on a loaded 2-core machine (an expm of
# the plant's 56x56 augmented matrix went from 0.4 ms to 13 ms with 2 threads under load).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import sys
import time
from pathlib import Path

import numpy as np

from amb_model import load_table
from amb_plant_sim import Plant
from amb_plant_sim.plant import EVENT_UNITS

ROOT = Path(__file__).resolve().parents[1]


def _pd(model):
    m = model.mass_matrix
    kp = model.stiffness_q + 150.0**2 * m
    kd = 2 * 0.7 * 150.0 * m
    bias = -(model.gravity_q + model.magnet_force_q0)
    alloc = model.J_BAF / model.k_i_pair[:, None]
    return lambda q, dq: alloc @ (bias - kp @ q - kd @ dq)


def _run(plant, command, steps):
    times = np.empty(steps)
    clock = time.perf_counter
    for k in range(steps):
        i_ref = command()
        start = clock()
        plant.step(i_ref)
        times[k] = clock() - start
    return times * 1e6


def main() -> None:
    config = sys.argv[1] if len(sys.argv) > 1 else str(ROOT / "config" / "rtp1.yaml")
    steps = int(sys.argv[2]) if len(sys.argv) > 2 else 20000
    model = load_table(config)
    plant = Plant(model)
    law = _pd(model)
    plant.reset(q=[0.0, 0.0, 2e-5, 0.0, 0.0])
    levitating = _run(plant, lambda: law(plant.q, plant.dq), steps)
    assert not plant.contact_force_q.any(), "the benchmark's PD lost the rotor"
    plant.reset(landed=True)
    zero = np.zeros(10)
    _run(plant, lambda: zero, 200)
    resting = _run(plant, lambda: zero, steps)
    start = time.perf_counter()
    for _ in range(steps):
        plant.sample()
        plant.k += 1
    sample_us = (time.perf_counter() - start) / steps * 1e6
    start = time.perf_counter()
    for _ in range(20):
        plant._exp_cache.clear()
        plant._exponentials(plant._no_contact)
    expm_ms = (time.perf_counter() - start) / 20 * 1e3
    start = time.perf_counter()
    for _ in range(20):
        plant._discretise(plant._no_contact, EVENT_UNITS)
    step_ms = (time.perf_counter() - start) / 20 * 1e3
    print(f"{model.name}: Plant.step levitating: median {np.median(levitating):.1f} us, "
          f"mean {levitating.mean():.1f} us per step (T_S = {model.sample_time_s * 1e6:.0f} us)")
    print(f"{model.name}: Plant.step resting on the bearings: median {np.median(resting):.1f} "
          f"us, mean {resting.mean():.1f} us per step")
    print(f"{model.name}: Plant.sample (noise, quantisation): {sample_us:.1f} us per call")
    print(f"{model.name}: a new contact set's exponentials (one expm, ten squarings, cached): "
          f"{expm_ms:.2f} ms; one block length's matrices from them (cached): {step_ms:.2f} ms")


if __name__ == "__main__":
    main()
