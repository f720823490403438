"""cProfile of the control path without DDS (the `amb bench` emulation), ranked by own time.

Usage: python bench/profile_path.py [--mode cascade] [--samples 4000] [--top 35]
                                    [--callees PATTERN ...]

Runs `amb_bringup.bench.control_path_emulation` (plant, sensors, controller, actuators
callbacks on the same bytes as the nodes, levitating, a CNC move and a force step) once to warm
up, then under cProfile, and prints the functions by own time; ``--callees`` also prints what
the matching functions call (e.g. ``--callees supervisor.py composition.py``). cProfile's own
cost inflates every call; compare shares, not absolute times (the per-stage timers of
`bench/per_sample.py` give those). ufuncs do not show up as calls of their own.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import cProfile
import pstats

from amb_bringup.bench import control_path_emulation
from amb_model import load_table
from amb_model.configs import config_path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="rtp1")
    parser.add_argument("--mode", default="cascade")
    parser.add_argument("--samples", type=int, default=4000)
    parser.add_argument("--top", type=int, default=35)
    parser.add_argument("--callees", nargs="*", default=())
    args = parser.parse_args(argv)
    model = load_table(config_path(args.config))
    control_path_emulation(model, args.mode, min(args.samples, 500))
    profile = cProfile.Profile()
    profile.enable()
    control_path_emulation(model, args.mode, args.samples)
    profile.disable()
    stats = pstats.Stats(profile)
    stats.sort_stats("tottime").print_stats(args.top)
    for pattern in args.callees:
        stats.print_callees(pattern)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
