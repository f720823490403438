"""The `amb` command: the offline simulator, the node graph, benchmarks, analysis, tools.

Each subcommand is registered by an `add_<name>_parser(subparsers)` function that sets
`func` on its parser; `main` dispatches. Add a subcommand by writing such a pair and listing it
in `SUBCOMMANDS`.
"""

from __future__ import annotations

import os

# Before numpy loads (here and in the node processes `amb run` starts): the models are small,
# threaded BLAS only adds hand-over cost on a 2-core machine.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json
import sys

from amb_analysis.cli import add_parsers as add_analysis_parsers
from amb_controller.parameters import ESTIMATORS, MODES, SLIDING_LAWS, STIFFNESS_COMPENSATIONS
from amb_loop.machining import MACHINING_CASES, machining_summary
from amb_loop.sim import (
    AXES,
    DEFAULT_CONFIG,
    EXIT_CODES,
    PLANTS,
    Scenario,
    parse_coil_fault,
    parse_sensor_fault,
    run_scenario,
)

from .bench import add_bench_parser
from .cnc_demo import add_cnc_demo_parser
from .run import add_run_parser
from .tools import add_tool_parsers

SIM_EPILOG = ("exit status: 0 stable, 3 bearing contact (the amplitude reached a safety bearing), "
              "4 unstable (diverging), 2 invalid arguments, settings or config; the JSON "
              "summary's \"outcome\" says the same")


def add_sim_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "sim", help="offline closed loop of the cores (no ROS), prints a JSON summary",
        description="The one closed loop plant -> sensors -> controller side -> actuator side "
                    "(amb_loop), from an equilibrium start. Prints a JSON summary.",
        epilog=SIM_EPILOG)
    p.add_argument("--config", default=str(DEFAULT_CONFIG),
                   help="table config: a ROS 2 params file, or a shipped one by name (rtp1, rtp2)")
    p.add_argument("--mode", choices=MODES, default="cascade")
    p.add_argument("--t-sigma", type=float, default=5e-3, metavar="S", help="T_sigma (s)")
    p.add_argument("--axis", choices=AXES, default="dz", help="DOF of the steps")
    p.add_argument("--ref-step", type=float, default=0.0, metavar="M",
                   help="position reference step (m or rad), e.g. 40e-6 as in Fig. 9")
    p.add_argument("--ref-step-at", type=float, default=0.02, metavar="S")
    p.add_argument("--force-step", type=float, default=0.0, metavar="N",
                   help="disturbance force step (N or N m), e.g. 2000 as in Fig. 10")
    p.add_argument("--force-step-at", type=float, default=None, metavar="S",
                   help="default: with a reference step half the duration, else --ref-step-at")
    p.add_argument("--added-mass", type=float, default=0.0, metavar="KG",
                   help="workpiece the plant carries while the controller keeps the nominal model")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="default 0.3 s; with --machining the case's (8 s drilling, 5 s milling)")
    p.add_argument("--added-mass-cog", type=float, nargs=3, default=(0.0, 0.0, 0.0),
                   metavar=("X", "Y", "Z"), help="centre of gravity of --added-mass relative to B (m)")
    p.add_argument("--announced-mass", type=float, default=None, metavar="KG",
                   help="workpiece the controller is told about (centred; default none)")
    p.add_argument("--workpiece-estimation", action="store_true",
                   help="the controller estimates the workpiece from the holding force while "
                        "ready and takes it as its model; the summary adds the estimates and the "
                        "excursion against the same run without estimation")
    p.add_argument("--plant", choices=PLANTS, default="full",
                   help="full: nonlinear force law, current loops, sensor filter, delay, noise; "
                        "ideal: the paper's (16), linear force law and allocation, no small "
                        "time constants, no delay, no noise; linear: (16)/(17) in q coordinates")
    p.add_argument("--estimator", choices=ESTIMATORS, default=None,
                   help="default: observer on the full plant, direct otherwise")
    p.add_argument("--no-prefilter", action="store_true",
                   help="no reference prefilter 1/(1+4 T_sigma s) (Fig. 9 is without)")
    p.add_argument("--sliding-law", choices=SLIDING_LAWS, default="boundary_layer")
    p.add_argument("--sliding-u-max", type=float, default=None, metavar="FRACTION",
                   help="sliding-mode u_max as a fraction of the force limit (default: the "
                        "settings' default)")
    p.add_argument("--stiffness-compensation", choices=STIFFNESS_COMPENSATIONS, default=None,
                   help="default: predicted on the full plant, linear otherwise")
    p.add_argument("--switch-mode", choices=MODES, default=None, help="mode after --switch-at")
    p.add_argument("--t-sigma-change", type=float, default=None, metavar="S",
                   help="T_sigma after --switch-at")
    p.add_argument("--switch-at", type=float, default=None, metavar="S")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-noise", action="store_true", help="full plant without sensor noise and quantisation")
    p.add_argument("--sensor-fault", action="append", default=[],
                   metavar="KIND:SENSOR:AT[:MAGNITUDE[:DURATION]]",
                   help="a plant-side gap-sensor fault (repeatable): stuck, drift (MAGNITUDE "
                        "m/s), burst (noise, m), dropout (reads MAGNITUDE m), e.g. "
                        "dropout:S2:0.1:-5e-4; the summary adds the detection delay and the "
                        "excursion against the same run without the fault")
    p.add_argument("--coil-fault", action="append", default=[],
                   metavar="KIND:PAIR:AT[:MAGNITUDE[:DURATION]]",
                   help="a plant-side coil-pair fault (repeatable): open (no current), stuck "
                        "(holds its current, or MAGNITUDE A), e.g. open:M3:0.1; the summary "
                        "adds the detection delay, the final state and the excursion against "
                        "the same run without the fault")
    p.add_argument("--csv", default=None, metavar="FILE", help="write the time series")
    p.add_argument("--machining", choices=sorted(MACHINING_CASES), default=None,
                   help="periodic cutting forces with the CNC's spindle messages (drilling: Fig. "
                        "14, RTP2 + 900 kg, 12 ms; milling: RTP1, 5 ms, 600 rpm, 6 teeth) and the "
                        "harmonic feed-forward; the summary gives the displacement at each "
                        "harmonic against the cascade alone (attenuation_db); --config, --mode, "
                        "--t-sigma and the steps do not apply")
    p.add_argument("--no-harmonic-ff", action="store_true",
                   help="with --machining: no spindle messages (the cascade alone)")
    p.add_argument("--spindle-silent-at", type=float, default=None, metavar="S",
                   help="with --machining: the spindle messages stop at S (the cut goes on)")
    p.add_argument("--spindle-change-at", type=float, default=None, metavar="S",
                   help="with --machining: the spindle speed changes at S by --spindle-factor")
    p.add_argument("--spindle-factor", type=float, default=1.2, metavar="F")
    p.set_defaults(func=_run_sim)


def _run_machining(args) -> int:
    summary = machining_summary(args.machining, seed=args.seed, duration_s=args.duration,
                                feedforward=not args.no_harmonic_ff,
                                change_at_s=args.spindle_change_at,
                                speed_factor=args.spindle_factor,
                                silent_at_s=args.spindle_silent_at)
    json.dump(summary, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return EXIT_CODES[summary["outcome"]]


def _run_sim(args) -> int:
    if args.machining is not None:
        return _run_machining(args)
    if args.duration is None:
        args.duration = 0.3
    switch_at = args.switch_at
    if switch_at is None and (args.switch_mode or args.t_sigma_change):
        switch_at = args.duration / 2
    scenario = Scenario(
        config=args.config, mode=args.mode, t_sigma_s=args.t_sigma, axis=args.axis,
        ref_step=args.ref_step, ref_step_at_s=args.ref_step_at, force_step=args.force_step,
        force_step_at_s=args.force_step_at, added_mass_kg=args.added_mass,
        duration_s=args.duration, plant=args.plant, estimator=args.estimator,
        reference_prefilter=not args.no_prefilter, sliding_law=args.sliding_law,
        switch_mode=args.switch_mode, switch_at_s=switch_at, t_sigma_change=args.t_sigma_change,
        seed=args.seed, noise=not args.no_noise, sliding_u_max_fraction=args.sliding_u_max,
        stiffness_compensation=args.stiffness_compensation,
        sensor_faults=tuple(parse_sensor_fault(f) for f in args.sensor_fault),
        added_mass_cog_m=tuple(args.added_mass_cog), announced_mass_kg=args.announced_mass,
        workpiece_estimation=args.workpiece_estimation,
        coil_faults=tuple(parse_coil_fault(f) for f in args.coil_fault))
    summary = run_scenario(scenario, csv_path=args.csv)
    json.dump(summary, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return EXIT_CODES[summary["outcome"]]


def add_landings_parser(subparsers) -> None:
    from amb_loop.montecarlo import add_landings_arguments, run_landings

    p = subparsers.add_parser(
        "landings", help="Monte-Carlo of the controlled landings over noise seeds (JSON)",
        description="Every table x payload error (known / real workpiece mass) lift-off and "
                    "landing, and the controlled fault landings, for N sensor-noise seeds on the "
                    "full plant (amb_loop.montecarlo). Prints per case the touchdown speed's "
                    "max, p95, median (mm/s) over the seeds.",
        epilog="exit status: 0 every seed below the bound and landed, 1 otherwise, 2 invalid "
               "arguments")
    add_landings_arguments(p)
    p.set_defaults(func=run_landings)


def _add_analysis_parsers(subparsers) -> None:
    from .graph_figures import GRAPH_FIGURES
    add_analysis_parsers(subparsers, extra_figures=GRAPH_FIGURES)


SUBCOMMANDS = (add_sim_parser, add_run_parser, add_bench_parser, add_tool_parsers,
               _add_analysis_parsers, add_cnc_demo_parser, add_landings_parser)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="amb", description="Electromagnetic rotary table (AMB) "
                                     "tools: offline simulation, node graph, benchmarks")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in SUBCOMMANDS:
        add(subparsers)
    return parser


def main(argv=None) -> int:
    """Entry point of `amb`; returns the exit status (`amb sim`: see SIM_EPILOG)."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (ValueError, FileNotFoundError) as err:  # invalid settings, config errors
        print(f"amb {args.command}: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
