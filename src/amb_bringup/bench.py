"""``amb bench``: how fast the control path runs (a benchmark, not a test).

Measured in one run, on this machine, so the ratios are meaningful:

- lockstep cycles/s with all nodes in one process (``--composed``) on the :class:`ControlLoop`;
- the same graph driven by rclpy's default ``SingleThreadedExecutor`` (the baseline), and on the
  ControlLoop's public-API backend (``backend="public"``, what runs where the fast path is not);
- lockstep cycles/s with one process per node;
- controller compute time per sample (p50/p99);
- realtime mode, composed, paced at T_S: the share of late samples and of samples the plant had
  to integrate without a fresh command.
"""

from __future__ import annotations

import json
import os
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from std_msgs.msg import Float64MultiArray

from amb_bringup.run import (
    NODE_MODULES,
    RunOptions,
    child_command,
    make_nodes,
    stop_children,
)
from amb_model.configs import DEFAULT_CONFIG
from amb_msgs_py import STATE
from amb_ros.common import MONITOR_QOS
from amb_ros.executor import ControlLoop

# The controller's event log of a benchmark run is of no use: keep it out of the working folder.
_RECORDS = Path(tempfile.gettempdir()) / "amb_bench_records"


def _context(config: Path) -> rclpy.Context:
    context = rclpy.Context()
    rclpy.init(context=context, args=["--ros-args", "--params-file", str(config)])
    return context


def _close(context, nodes, loop=None) -> None:
    if loop is not None:
        loop.destroy()
    for node in nodes:
        node.destroy_node()
    rclpy.shutdown(context=context)


def composed(config: Path, seconds: float, fast_path: bool, timing: str = "lockstep",
             backend: str | None = None) -> dict:
    """Run the composed graph for ``seconds`` of wall time after a warm-up.

    ``backend``: of the ControlLoop (``fast_path``); None: ``$AMB_EXECUTOR``, else auto.
    """
    context = _context(config)
    options = RunOptions(config=config, namespace=f"amb_bench_{os.getpid()}", timing=timing,
                         record_dir=_RECORDS)
    nodes = make_nodes(options, context, fast_path=fast_path)
    plant, controller = nodes[0], nodes[2]
    loop = None
    try:
        warmup = 0.5
        if fast_path:
            loop = ControlLoop(nodes, context, backend=backend)
            if timing == "realtime":
                loop.set_periodic(plant.sample_time_s, plant.tick)
            t_end = time.monotonic() + warmup
            loop.spin(until=lambda: time.monotonic() >= t_end)
            k0, c0 = plant._plant.k, dict(plant._stats.counters)
            t0 = time.monotonic()
            loop.spin(until=lambda: time.monotonic() >= t0 + seconds)
        else:
            executor = SingleThreadedExecutor(context=context)
            for node in nodes:
                executor.add_node(node)
            t_end = time.monotonic() + warmup
            while time.monotonic() < t_end:
                executor.spin_once(timeout_sec=0.05)
            k0, c0 = plant._plant.k, dict(plant._stats.counters)
            t0 = time.monotonic()
            while time.monotonic() < t0 + seconds:
                executor.spin_once(timeout_sec=0.05)
            executor.shutdown(timeout_sec=0.0)
        elapsed = time.monotonic() - t0
        samples = plant._plant.k - k0
        counters = {k: v - c0.get(k, 0) for k, v in plant._stats.counters.items()}
        p50, p99 = controller._stats.compute_percentiles_us()
        result = {"cycles_per_s": samples / elapsed, "samples": samples,
                  "controller_compute_us_p50": p50, "controller_compute_us_p99": p99,
                  "executor": loop.backend if loop is not None else "default"}
        if timing == "realtime":
            result.update({
                "late_share": counters.get("late_samples", 0) / max(samples, 1),
                "no_fresh_command_share": counters.get("command_missing", 0) / max(samples, 1),
                "rate_hz": samples / elapsed})
        return result
    finally:
        _close(context, nodes, loop)


def processes(config: Path, seconds: float) -> dict:
    """One process per node, lockstep; cycles/s from the controller state's sample numbers."""
    namespace = f"amb_bench_p{os.getpid()}"
    options = RunOptions(config=config, namespace=namespace, record_dir=_RECORDS)
    children = [subprocess.Popen(child_command(name, options), stdout=subprocess.DEVNULL)
                for name in NODE_MODULES]
    context = _context(config)
    probe = rclpy.create_node("bench_probe", namespace=namespace, context=context)
    seen = []
    probe.create_subscription(Float64MultiArray, "controller/state",
                              lambda m: seen.append((time.monotonic(), STATE.unpack(m).seq)),
                              MONITOR_QOS)
    loop = ControlLoop([probe], context)
    try:
        deadline = time.monotonic() + 60
        loop.spin(until=lambda: (len(seen) > 50) or time.monotonic() > deadline)
        if not seen:
            raise RuntimeError("the node processes did not come up within 60 s")
        t_start = time.monotonic()
        loop.spin(until=lambda: time.monotonic() >= t_start + seconds)
        window = [(t, s) for t, s in seen if t >= t_start]
        (t0, s0), (t1, s1) = window[0], window[-1]
        return {"cycles_per_s": (s1 - s0) / (t1 - t0), "samples": s1 - s0}
    finally:
        stop_children(children)
        _close(context, [probe], loop)


def main(config: Path, seconds: float = 5.0, realtime_seconds: float = 10.0,
         with_processes: bool = True) -> dict:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    report: dict = {"config": str(config), "window_s": seconds, "cpu_count": os.cpu_count()}
    fast = composed(config, seconds, fast_path=True)
    base = composed(config, seconds, fast_path=False)
    report["lockstep_composed"] = fast
    report["lockstep_composed_default_executor"] = base
    report["speedup_vs_default_executor"] = fast["cycles_per_s"] / base["cycles_per_s"]
    report["lockstep_composed_public_backend"] = composed(config, seconds, fast_path=True,
                                                          backend="public")
    if with_processes:
        report["lockstep_processes"] = processes(config, seconds)
    report["realtime_composed"] = dict(composed(config, realtime_seconds, fast_path=True,
                                                timing="realtime"), run_s=realtime_seconds)
    print(json.dumps(report, indent=2, default=lambda x: float(np.asarray(x))))
    return report


def add_bench_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "bench", help="control-path benchmark (cycles/s, compute time, late samples), JSON",
        description=__doc__.split("\n\n")[0])
    p.add_argument("--config", type=Path,
                   default=DEFAULT_CONFIG)
    p.add_argument("--seconds", type=float, default=5.0, help="lockstep measuring window (s)")
    p.add_argument("--realtime-seconds", type=float, default=10.0,
                   help="length of the realtime run (s)")
    p.add_argument("--no-processes", action="store_true", help="skip the multi-process run")
    p.set_defaults(func=lambda a: main(a.config, a.seconds, a.realtime_seconds,
                                       not a.no_processes) and 0)
