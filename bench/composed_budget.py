"""Where a composed lockstep sample goes: each control-path callback's time per sample, and the
rest of the cycle (the ControlLoop's waits and takes, the other entities' turns).

Usage: python bench/composed_budget.py [seconds] [config]

Runs the composed graph (`amb run --composed`, lockstep) on the ControlLoop for a 2 s warm-up
and then `seconds` (default 5), with each fast-path subscription's callback timed (publishes
inside a callback included). Prints a table (us per sample; callbacks / sample) and JSON.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import collections
import inspect
import json
import sys
import time
from pathlib import Path

from amb_bringup.bench import RECORDS_DIR, close_graph, graph_context
from amb_bringup.run import RunOptions, make_nodes
from amb_model.configs import DEFAULT_CONFIG
from amb_ros.executor import ControlLoop, FastPathGroup


def _timed(callback, name: str, totals: dict):
    """`callback` timed into totals[name], with its signature's arity (rclpy tells from it
    whether a callback takes the message info)."""
    def timed(*args):
        t0 = time.perf_counter_ns()
        try:
            return callback(*args)
        finally:
            entry = totals[name]
            entry[0] += time.perf_counter_ns() - t0
            entry[1] += 1
    if len(inspect.signature(callback).parameters) == 2:
        return lambda msg, info: timed(msg, info)
    return lambda msg: timed(msg)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    seconds = float(argv[0]) if argv else 5.0
    config = Path(argv[1]) if len(argv) > 1 else DEFAULT_CONFIG
    context = graph_context(config)
    options = RunOptions(config=config, namespace=f"amb_budget_{os.getpid()}", timing="lockstep",
                         record_dir=RECORDS_DIR)
    nodes = make_nodes(options, context)
    totals: dict = collections.defaultdict(lambda: [0, 0])
    for node in nodes:
        for sub in node.subscriptions:
            if isinstance(sub.callback_group, FastPathGroup):
                name = f"{node.get_name()}: {sub.topic_name.rsplit('/', 1)[-1]}"
                sub.callback = _timed(sub.callback, name, totals)
    loop = ControlLoop(nodes, context)
    plant = nodes[0]
    try:
        t_end = time.monotonic() + 2.0
        loop.spin(until=lambda: time.monotonic() >= t_end)
        totals.clear()
        k0, t0 = plant.plant.k, time.monotonic()
        loop.spin(until=lambda: time.monotonic() >= t0 + seconds)
        elapsed, samples = time.monotonic() - t0, plant.plant.k - k0
    finally:
        close_graph(context, nodes, loop)
    cycle_us = 1e6 * elapsed / samples
    rows = {name: ns / 1e3 / samples for name, (ns, _) in totals.items()}
    rows["rest: waits, takes, other entities"] = cycle_us - sum(rows.values())
    print(f"| composed lockstep, {samples / elapsed:.0f} cycles/s | us per sample |",
          file=sys.stderr)
    print("| --- | --- |", file=sys.stderr)
    for name, us in sorted(rows.items(), key=lambda kv: -kv[1]):
        print(f"| {name} | {us:.1f} |", file=sys.stderr)
    print(f"| **cycle** | {cycle_us:.1f} |", file=sys.stderr)
    print(json.dumps({"cycles_per_s": samples / elapsed, "cycle_us": cycle_us,
                      "us_per_sample": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
