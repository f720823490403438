"""Per-stage compute time of one control sample, in one run, on this machine (JSON).

Usage: python bench/per_sample.py [--config rtp1] [--samples 10000] [--modes cascade,...]
                                  [--table]

The control path of the node graph is emulated without rclpy: per sample k the same calls the
nodes make, in the same order, on the same bytes, minus the DDS publish itself:

    plant_sim   x_s = Plant.sample(); GAPS.serialize
    sensors     GAPS.unpack_serialized; SensorTransform.update; POSITION.serialize
    controller  POSITION.unpack_serialized; ControllerSide.step; COMMAND.serialize
    actuators   POSITION.unpack_serialized; ActuatorSide.on_position;
                COMMAND.unpack_serialized; ActuatorSide.on_command; CURRENT_REF.serialize
    plant_sim   CURRENT_REF.unpack_serialized; Plant.step

Each stage is timed on its own (perf_counter_ns); the cores inside a stage (Controller.update,
Supervisor.update, VibrationMonitor.push, ActuatorAllocator.currents) through thin timing
wrappers (about 0.2 us each, included in their stage). ``control_path`` is the sum of the
sensors, controller and actuators stages of one sample: the compute the issue budgets at
<= 100 us p99 (publish excluded; ``amb bench`` measures the nodes with it). The run starts
levitating (as `amb run`), moves the CNC target 20 um in d_z after 1/4 of the samples and puts
a 1 kN force step in d_z at 1/2 (so the trajectory generator and the laws see real signals).
``closed_loop_step`` is `amb_loop.ClosedLoop.step` (what `amb sim` runs per sample) timed alone
over the same scenario in cascade.

Also: the serialize + unpack round trip of every control-path layout, alone; with
``--primitives`` what single numpy and Python operations on 5-vectors cost here (the reasoning
behind docs/performance.md); with ``--cores`` the cores that the C kernel serves
(`amb_kernel`: `Controller.update`, `ActuatorAllocator.currents`, `Plant.step`) in tight loops,
best of 7 (us; ``AMB_KERNEL=numpy`` for their numpy code).
"""

from __future__ import annotations

import os

# Small matrices: BLAS threads only add contention on a loaded 2-core machine.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import sys
import time
import timeit

import numpy as np

from amb_bringup.bench import control_path_emulation
from amb_controller.parameters import MODES
from amb_loop.closed_loop import ClosedLoop
from amb_model import load_table
from amb_model.configs import config_path
from amb_msgs_py import COMMAND, CURRENT_REF, GAPS, POSITION

_ns = time.perf_counter_ns


def _stats(ns) -> dict:
    us = np.asarray(ns, dtype=float) * 1e-3
    if us.size == 0:
        return {"n": 0}
    p50, p99 = np.percentile(us, [50, 99])
    return {"p50_us": round(float(p50), 2), "p99_us": round(float(p99), 2),
            "mean_us": round(float(us.mean()), 2), "n": int(us.size)}


def graph_emulation(model, mode: str, samples: int) -> dict:
    """Per-stage times (module docstring) of `samples` samples in `mode`: the emulation
    `amb bench` runs (`amb_bringup.bench.control_path_emulation`), with the cores timed."""
    inner = {name: [] for name in ("Controller.update", "Supervisor.update",
                                   "VibrationMonitor.push", "ActuatorAllocator.currents")}
    t = control_path_emulation(model, mode, samples, inner=inner)
    out = {name: _stats(v) for name, v in t.items()}
    out.update({name: _stats(v) for name, v in inner.items()})
    return out


def closed_loop(model, samples: int) -> dict:
    loop = ClosedLoop(model, initial_state="levitating", reference_shaping=True)
    times = np.zeros(samples, dtype=np.int64)
    force = np.zeros(5)
    for k in range(samples):
        if k == samples // 4:
            loop.side.set_target([0.0, 0.0, 20e-6, 0.0, 0.0])
        if k == samples // 2:
            force = np.array([0.0, 0.0, 1000.0, 0.0, 0.0])
        t0 = _ns()
        loop.step(force)
        times[k] = _ns() - t0
    return _stats(times)


def round_trips(repeats: int = 20000) -> dict:
    out = {}
    for layout in (GAPS, POSITION, COMMAND, CURRENT_REF):
        values = np.linspace(-1.0, 1.0, layout.size)
        ser = np.zeros(repeats, dtype=np.int64)
        unp = np.zeros(repeats, dtype=np.int64)
        for k in range(repeats):
            t0 = _ns()
            raw = layout.serialize(values, k, k * 5e-4, 1.7e9)
            t1 = _ns()
            layout.unpack_serialized(raw)
            ser[k], unp[k] = t1 - t0, _ns() - t1
        out[layout.name] = {"serialize": _stats(ser), "unpack_serialized": _stats(unp),
                            "round_trip": _stats(ser + unp)}
    return out


PRIMITIVES = (
    ("a + b (5-vectors)", "a + b"),
    ("np.add(a, b, out=c)", "np.add(a, b, out=c)"),
    ("np.minimum(np.maximum(a, -b), b)", "np.minimum(np.maximum(a, lo), b)"),
    ("np.clip(a, lo, b)", "np.clip(a, lo, b)"),
    ("m5 @ a (matmul, 5x5)", "m5 @ a"),
    ("np.dot(m5, a)", "np.dot(m5, a)"),
    ("m5.dot(a)", "m5.dot(a)"),
    ("m60.dot(x61) (60x61)", "m60.dot(x61)"),
    ("bool20.any()", "bool20.any()"),
    ("bool20.tobytes() != zeros20", "bool20.tobytes() != zeros20"),
    ("a.sum()", "a.sum()"),
    ("math.isfinite(sum(a.tolist()))", "math.isfinite(sum(a.tolist()))"),
    ("np.isfinite(a).all()", "np.isfinite(a).all()"),
    ("a.tolist()", "a.tolist()"),
    ("np.array(list5, float)", "np.array(l5, float)"),
    ("a.copy()", "a.copy()"),
    ("c[:] = a", "c[:] = a"),
    ("[x + y for x, y in zip(l5, m5l)]", "[x + y for x, y in zip(l5, m5l)]"),
    ("min(max(x, -1.0), 1.0) (builtins)", "min(max(x, -1.0), 1.0)"),
    ("1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)", "1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)"),
    ("struct.pack('<3d', ...)", "st.pack(1.0, 2.0, 3.0)"),
    ("np.array((1.0, 2.0, 3.0)).tobytes()", "np.array((1.0, 2.0, 3.0)).tobytes()"),
)


def cores(model) -> dict:
    """Best of 7 tight loops per core (us per call), levitating at the operating point."""
    from amb_actuators.core import ActuatorAllocator
    from amb_controller.core import Controller
    from amb_controller.parameters import ControllerSettings
    from amb_model import holding_currents
    from amb_plant_sim.plant import Plant

    controller = Controller(model, ControllerSettings())
    controller.reset(f_hold_q=-(model.gravity_q + model.magnet_force_q0))
    q = np.zeros(5)
    allocator = ActuatorAllocator(model)
    f_q = np.array([10.0, -20.0, 300.0, 1.0, -2.0])
    plant, hold = Plant(model), holding_currents(model)

    def plant_steps():      # 5 periods from rest (it drifts off later: open-loop unstable)
        total = 0.0
        for _ in range(40):
            plant.reset()
            total += timeit.timeit(lambda: plant.step(hold), number=5)
        return total / 200

    out = {"Controller.update": min(timeit.repeat(lambda: controller.update(q, q),
                                                  number=2000, repeat=7)) / 2000,
           "ActuatorAllocator.currents": min(timeit.repeat(lambda: allocator.currents(f_q, q),
                                                           number=4000, repeat=7)) / 4000,
           "Plant.step": min(plant_steps() for _ in range(7))}
    # which code ran ("numpy" for a version before amb_kernel)
    ran = {type(core).__name__: getattr(core, "kernel", "numpy") for core in (allocator, plant)}
    return {name: round(t * 1e6, 2) for name, t in out.items()} | {"kernel": ran}


def primitives() -> dict:
    import math
    import struct
    rng = np.random.default_rng(0)
    env = {"np": np, "math": math, "a": rng.random(5), "b": rng.random(5) + 1.0,
           "lo": -(rng.random(5) + 1.0), "c": np.zeros(5), "m5": rng.random((5, 5)),
           "m60": rng.random((60, 61)), "x61": rng.random(61), "bool20": np.zeros(20, bool),
           "zeros20": bytes(20), "l5": [0.1] * 5, "m5l": [0.2] * 5, "x": 0.3,
           "st": struct.Struct("<3d")}
    out = {}
    for label, stmt in PRIMITIVES:
        best = min(timeit.repeat(stmt, globals=env, number=20000, repeat=7)) / 20000
        out[label] = round(best * 1e9)
    return out


STAGE_ORDER = ("control_path", "sensors", "SensorTransform.update", "controller",
               "ControllerSide.step", "Controller.update", "Supervisor.update",
               "VibrationMonitor.push", "actuators", "ActuatorAllocator.currents",
               "plant_sample", "Plant.step")


def markdown(report: dict) -> str:
    modes = list(report["graph"])
    head = "| stage | " + " | ".join(f"{m} p50 / p99 (us)" for m in modes) + " |"
    lines = [head, "| --- |" + " --- |" * len(modes)]
    for stage in STAGE_ORDER:
        cells = [f"{report['graph'][m][stage]['p50_us']:.1f} / "
                 f"{report['graph'][m][stage]['p99_us']:.1f}" for m in modes]
        lines.append(f"| {stage} | " + " | ".join(cells) + " |")
    cl = report["closed_loop_step"]
    lines.append(f"| ClosedLoop.step (amb sim, cascade) | {cl['p50_us']:.1f} / "
                 f"{cl['p99_us']:.1f} | | |")
    for name, rt in report["round_trip"].items():
        lines.append(f"| {name} serialize + unpack | {rt['round_trip']['p50_us']:.1f} / "
                     f"{rt['round_trip']['p99_us']:.1f} | | |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default="rtp1")
    parser.add_argument("--samples", type=int, default=10000)
    parser.add_argument("--modes", default=",".join(MODES))
    parser.add_argument("--table", action="store_true", help="also a markdown table on stderr")
    parser.add_argument("--primitives", action="store_true",
                        help="only the cost of single operations (ns, best of 7)")
    parser.add_argument("--cores", action="store_true",
                        help="only the kernel's cores in tight loops (us, best of 7)")
    args = parser.parse_args(argv)
    if args.cores:
        print(json.dumps({"cores_us": cores(load_table(config_path(args.config)))}))
        return 0
    if args.primitives:
        print(json.dumps({"cpu_count": os.cpu_count(), "numpy": np.__version__,
                          "primitives_ns": primitives()}, indent=1))
        return 0
    model = load_table(config_path(args.config))
    report = {"config": args.config, "samples": args.samples, "cpu_count": os.cpu_count(),
              "numpy": np.__version__, "graph": {}}
    for mode in args.modes.split(","):
        graph_emulation(model, mode, min(500, args.samples))      # warm-up (caches, imports)
        report["graph"][mode] = graph_emulation(model, mode, args.samples)
    report["closed_loop_step"] = closed_loop(model, args.samples)
    report["round_trip"] = round_trips()
    print(json.dumps(report, indent=1))
    if args.table:
        print(markdown(report), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
