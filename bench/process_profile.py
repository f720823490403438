"""Where a lockstep cycle goes with one process per node: each node process under cProfile.

Usage: python bench/process_profile.py [seconds] [outdir]

Starts the four node processes as `amb run` does (lockstep, one process per node), each under
``python -m cProfile``, counts cycles/s from the controller state for `seconds`, stops them with
SIGINT (their profiles are written on exit) and prints per process (JSON): the wall time
profiled, and how much of it went to waiting (the ControlLoop's wait set), taking messages,
publishing, the node's own control-path callbacks and everything else. The profiler costs
time itself (the rate is lower than in `amb bench`); the shares are what to read.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

import json
import pstats
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import rclpy
from std_msgs.msg import Float64MultiArray

from amb_bringup.run import NODE_MODULES, RunOptions, child_command, stop_children
from amb_model.configs import DEFAULT_CONFIG
from amb_msgs_py import STATE
from amb_ros.common import MONITOR_QOS
from amb_ros.executor import ControlLoop

# the node callbacks on the control path, by process
CALLBACKS = {"plant_sim": ("_on_current_ref",), "sensors": ("_on_gaps",),
             "controller": ("_on_position",), "actuators": ("_on_position", "_on_command")}


def _share(stats: pstats.Stats, name: str) -> dict:
    """Shares of the control loop's time (`ControlLoop._spin_fast`, start-up excluded)."""
    loop = wait = take = publish = callbacks = 0.0
    calls = 0
    for (path, _line, func), (_cc, nc, tt, ct, _callers) in stats.stats.items():
        if func == "_spin_fast" and path.endswith("executor.py"):
            loop += ct
        elif path == "~" and func.endswith("_rclpy_pybind11.wait>"):
            wait += tt
        elif path == "~" and "take_message" in func:
            take += tt
        elif path == "~" and "publish" in func:
            publish += tt
        elif func in CALLBACKS[name] and path.endswith("node.py"):
            callbacks += ct
            calls = max(calls, nc)
    loop = max(loop, 1e-9)
    return {"loop_s": round(loop, 3), "wait": round(wait / loop, 3),
            "take": round(take / loop, 3), "publish": round(publish / loop, 3),
            "callbacks_excl_publish": round((callbacks - publish) / loop, 3),
            "rest": round(1.0 - (wait + take + callbacks) / loop, 3),
            "callback_us_per_sample_under_profile": round(1e6 * callbacks / max(calls, 1), 1),
            "publish_us_per_call": round(1e6 * publish / max(calls, 1), 1)}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    seconds = float(argv[0]) if argv else 8.0
    outdir = Path(argv[1]) if len(argv) > 1 else Path(tempfile.mkdtemp(prefix="amb_prof_"))
    outdir.mkdir(parents=True, exist_ok=True)
    namespace = f"amb_prof_{os.getpid()}"
    options = RunOptions(config=DEFAULT_CONFIG, namespace=namespace,
                         record_dir=Path(tempfile.gettempdir()) / "amb_bench_records")
    children = []
    for name in NODE_MODULES:
        cmd = child_command(name, options)
        cmd[1:1] = ["-m", "cProfile", "-o", str(outdir / f"{name}.prof")]
        children.append(subprocess.Popen(cmd, stdout=subprocess.DEVNULL))
    context = rclpy.Context()
    rclpy.init(context=context)
    probe = rclpy.create_node("profile_probe", namespace=namespace, context=context)
    seen = []
    probe.create_subscription(Float64MultiArray, "controller/state",
                              lambda m: seen.append((time.monotonic(), STATE.unpack(m).seq)),
                              MONITOR_QOS)
    loop = ControlLoop([probe], context)
    try:
        deadline = time.monotonic() + 60
        loop.spin(until=lambda: len(seen) > 50 or time.monotonic() > deadline)
        if not seen:
            raise RuntimeError("the node processes did not come up within 60 s")
        t0 = time.monotonic()
        loop.spin(until=lambda: time.monotonic() >= t0 + seconds)
        window = [(t, s) for t, s in seen if t >= t0]
        rate = (window[-1][1] - window[0][1]) / (window[-1][0] - window[0][0])
    finally:
        stop_children(children)
        loop.destroy()
        probe.destroy_node()
        rclpy.shutdown(context=context)
    report = {"cycles_per_s_under_profile": round(rate, 1), "profiles": str(outdir)}
    for name in NODE_MODULES:
        path = outdir / f"{name}.prof"
        report[name] = _share(pstats.Stats(str(path)), name) if path.exists() else "no profile"
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
