"""`amb figures`, `amb plot` and `amb probe`: argparse subcommands and their handlers.

`add_parsers(subparsers)` adds the three to the `amb` command's subparsers (each parser gets its
handler as `func`, returning the exit status), as amb_bringup.cli does for its own.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

__all__ = ["add_parsers"]


class _Progress:
    """One status line on stderr: rewritten in place on a terminal, else one line per update
    at most every `period_s`."""

    def __init__(self, prefix: str, period_s: float = 1.0):
        self.prefix = prefix
        self.tty = sys.stderr.isatty()
        self.period_s = period_s
        self._last = 0.0
        self._width = 0

    def __call__(self, message: str, force: bool = False) -> None:
        now = time.monotonic()
        if not force and not self.tty and now - self._last < self.period_s:
            return
        self._last = now
        line = f"{self.prefix}: {message}"
        if self.tty:
            sys.stderr.write("\r" + line.ljust(self._width))
            self._width = len(line)
        else:
            sys.stderr.write(line + "\n")
        sys.stderr.flush()

    def close(self) -> None:
        if self.tty and self._width:
            sys.stderr.write("\n")
            sys.stderr.flush()


def add_parsers(subparsers, extra_figures: dict | None = None) -> None:
    """Add `figures`, `plot`, `probe` and `commission` to an argparse subparsers object;
    `extra_figures` join `amb figures` (`make_figures`'s `figures`)."""
    from .figures import FIGURES

    p = subparsers.add_parser(
        "figures", help="write the simulated analogues of the paper's figures (PNG)",
        description="Runs the offline closed loop of the cores for the cases of the paper's "
                    "Fig. 8-12, 14, 15, 17, 18 (and the sensitivity per axis) and writes one PNG "
                    "each plus summary.json into OUTDIR.")
    p.add_argument("outdir", metavar="OUTDIR")
    p.add_argument("--only", default=None, metavar="NAMES",
                   help=f"comma-separated subset of: "
                        f"{', '.join([*FIGURES, *(extra_figures or ())])}")
    p.add_argument("--quick", action="store_true", help="short runs, coarse frequency grids")
    p.set_defaults(func=_run_figures, figures=extra_figures)

    p = subparsers.add_parser(
        "plot", help="draw displacements, currents and controller error of a recording",
        description="Reads an MCAP recording (amb run --record) and writes displacements.png, "
                    "currents.png and controller_error.png into OUTDIR.")
    p.add_argument("file", metavar="FILE", help="MCAP recording")
    p.add_argument("outdir", metavar="OUTDIR")
    p.set_defaults(func=_run_plot)

    p = subparsers.add_parser(
        "probe", help="step or frequency response of a running node graph",
        description="Joins a running graph (amb run) in its namespace, plays a reference or "
                    "force step (or a multisine) into it through controller/reference or "
                    "plant_sim/disturbance, records plant_sim/truth and prints the JSON summary "
                    "of `amb sim` (or the frequency response). Uses ROS_DOMAIN_ID and "
                    "ROS_AUTOMATIC_DISCOVERY_RANGE from the environment.")
    p.add_argument("--namespace", default="amb")
    p.add_argument("--config", default=None, help="table config (default: config/rtp1.yaml)")
    p.add_argument("--axis", default="dz", choices=("dx", "dy", "dz", "phi_x", "phi_y"))
    p.add_argument("--ref-step", type=float, default=0.0, metavar="M")
    p.add_argument("--force-step", type=float, default=0.0, metavar="N")
    p.add_argument("--ref-step-at", type=float, default=0.02, metavar="S")
    p.add_argument("--duration", type=float, default=0.3, metavar="S")
    p.add_argument("--frf", choices=("reference", "disturbance"), default=None,
                   help="measure the frequency response of --axis instead of a step")
    p.add_argument("--frf-amplitude", type=float, default=None,
                   help="multisine peak (m/rad or N/N m); default 5 %% of the clearance or 2 %% "
                        "of the force limit")
    p.add_argument("--timeout", type=float, default=300.0, metavar="S")
    p.set_defaults(func=_run_probe)

    from .commission import add_commission_parser
    add_commission_parser(subparsers)


def _run_figures(args) -> int:
    from .figures import make_figures

    progress = _Progress("amb figures", period_s=0.0)
    names = None if args.only is None else [n.strip() for n in args.only.split(",") if n.strip()]
    t0 = time.monotonic()
    try:
        results = make_figures(args.outdir, names=names, quick=args.quick, progress=progress,
                               figures=args.figures)
    finally:
        progress.close()
    for r in results:
        print(f"{r.path}  {r.title}")
        if "table" in r.summary:  # fig_margins: sensitivity zones and decoupling per table
            print(r.summary["table"])
    print(f"{Path(args.outdir) / 'summary.json'}  ({time.monotonic() - t0:.0f} s)")
    return 0


def _run_plot(args) -> int:
    from .plot import plot_recording

    progress = _Progress("amb plot")
    try:
        results = plot_recording(
            args.file, args.outdir,
            progress=lambda done, total: progress(f"read {done}/{total or '?'} messages",
                                                  force=done == total))
    finally:
        progress.close()
    for r in results:
        print(f"{r.path}  {r.title}")
    return 0


def _run_probe(args) -> int:
    import numpy as np
    import rclpy

    from amb_loop import sim

    from . import graph, offline

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    config = Path(args.config) if args.config else sim.DEFAULT_CONFIG
    model = sim.load_model(config)
    progress = _Progress("amb probe")
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        if args.frf is None:
            if bool(args.ref_step) == bool(args.force_step):
                raise ValueError("give one of --ref-step or --force-step (or --frf)")
            out = graph.graph_step(context, args.namespace, config=config, model=model,
                                   axis=args.axis, ref_step=args.ref_step,
                                   force_step=args.force_step, ref_step_at_s=args.ref_step_at,
                                   duration_s=args.duration, timeout_s=args.timeout,
                                   progress=progress)
            ok = bool(out.get("stable"))
        else:
            j = sim.AXES.index(args.axis)
            default = (0.05 * np.asarray(model.clearance_q_m) if args.frf == "reference"
                       else 0.02 * np.asarray(model.force_limit_q))
            amplitude = default if args.frf_amplitude is None else np.full(5, args.frf_amplitude)
            excitation = offline.default_multisine(model, amplitude, period_s=0.5,
                                                   f_min_hz=2.0, f_max_hz=200.0, n_lines=20)
            frf = graph.graph_frf(context, args.namespace, excitation, args.frf, inputs=[j],
                                  timeout_s=args.timeout, progress=progress)
            out = frf.to_dict()
            ok = True
    finally:
        progress.close()
        rclpy.try_shutdown(context=context)
    json.dump(out, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0 if ok else 1
