"""Monte-Carlo of the controlled landings over sensor-noise seeds (no rclpy): `amb landings`.

A touchdown bound that one noise realisation can cross is not a property of the landing, so the
landings are judged as a distribution: every case below is run for every seed of the plant's
sensor noise (`PlantOptions(seed=...)`, 0.5 um RMS per sensor), on the full nonlinear plant with
the real controller, supervisor and actuators (`amb_loop.operation`), and the touchdown speed of
each run is the largest contact-normal speed at the first touch of every new safety-bearing
contact after the landing began (bounces included; `amb_plant_sim.touchdown.TouchdownMeter`).

Cases, per table:

- ``known 0.85``, ``known 1.00``, ``known 1.18``: lift off with the heaviest workpiece the table
  is rated for (`max_payload_kg`, cog 0.15 m above B) and land it while the controller,
  supervisor and actuators assume a workpiece of 0.85, 1.0 or 1.18 times the real mass (a known
  mass above the rating is not accepted, so for 1.18 the real workpiece is 1/1.18 of the rating
  and the known one the rating itself) (`run_lift_and_land`);
- ``fault displacement``, ``fault saturation``: the controlled fault landings after a
  displacement trip or a force-saturation trip (`run_fault`, 900 kg workpiece), which land at
  `fault_gap_velocity_m_s` on the same final approach; a displacement run whose crash force
  took a coil to its current limit before the trip is a drop (`DROP_FAULTS`), judged against
  the landing currents' fall bound;
- on request ``fault sensor_silence``, ``fault controller_silence``, ``fault
  sensor_silence_realtime`` (the realtime nodes' 30 ms wall-clock watchdog): the actuators' open-loop
  landing currents, bound `landing_currents_bound_m_s` (the energy of the fall in the point of
  the rotor that moves fastest, `LandingCurrents.touchdown_bound_m_s`, about 60 mm/s).

`landing_monte_carlo` returns, per case, the seeds' touchdown speeds and their max / p95 /
median (mm/s), the seeds above the bound and the runs that did not end landed; runs go to
`jobs` worker processes (spawned: safe next to rclpy threads in the caller).
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass

import numpy as np

from amb_controller.supervisor import SupervisorSettings
from amb_model.configs import config_path
from amb_plant_sim.plant import PlantOptions

from .parallel import parallel_map

__all__ = ["CONTROLLED_TOUCHDOWN_BOUND_M_S", "DEFAULT_FAULTS", "DEFAULT_PAYLOAD_ERRORS",
           "DROP_FAULTS", "LANDING_CURRENTS_FAULTS", "LandingCase", "landing_cases",
           "landing_currents_bound_m_s", "landing_monte_carlo", "run_case"]

#: Bound of a controlled landing's touchdown speed (m/s), asserted for every seed.
CONTROLLED_TOUCHDOWN_BOUND_M_S = 2e-3
#: Known workpiece mass over the real one.
DEFAULT_PAYLOAD_ERRORS = (0.85, 1.0, 1.18)
#: Fault landings (`run_fault` kinds) that end in a controlled landing.
DEFAULT_FAULTS = ("displacement", "saturation")
#: Faults that end on the actuators' open-loop landing currents: the rotor falls the clearance
#: against the magnets' pull (docs/operation.md).
LANDING_CURRENTS_FAULTS = ("sensor_silence", "controller_silence", "sensor_silence_realtime")
#: Faults whose cause can exceed what the coils hold (a crash force that stays on): a run in
#: which a coil reached its current limit before the trip is a drop onto the bearings, judged
#: against the landing currents' fall bound instead of the controlled one. At the paper's 5 ms
#: no displacement run does; at the default tuning every one, since the stiffer d_z loop
#: reaches its trip only under a force beyond the coils (README "Faults and what follows").
DROP_FAULTS = ("displacement",)


@dataclass(frozen=True)
class LandingCase:
    """One case of the Monte-Carlo: a table and either a payload error (known / real mass) of a
    lift-off and landing, or a fault kind of `run_fault`."""

    config: str
    payload_error: float | None = None
    fault: str | None = None

    @property
    def table(self) -> str:
        return os.path.splitext(os.path.basename(str(self.config)))[0]

    @property
    def label(self) -> str:
        if self.fault is not None:
            return f"{self.table} fault {self.fault}"
        return f"{self.table} known {self.payload_error:.2f}"

    def shares(self) -> tuple[float, float]:
        """(real, known) workpiece mass as shares of the table's rated payload."""
        e = float(self.payload_error)
        return (1.0, e) if e <= 1.0 else (1.0 / e, 1.0)


def landing_cases(configs=("rtp1", "rtp2"), payload_errors=DEFAULT_PAYLOAD_ERRORS,
                  faults=DEFAULT_FAULTS) -> list[LandingCase]:
    """Every table x (payload errors, then faults)."""
    cases = []
    for config in configs:
        cases += [LandingCase(str(config), payload_error=float(e)) for e in payload_errors]
        cases += [LandingCase(str(config), fault=str(kind)) for kind in faults]
    return cases


def _payload(model, share: float):
    from .operation import Payload

    return Payload(share * model.max_payload_kg, (0.0, 0.0, 0.15), (60.0 * share, 60.0 * share,
                                                                   0.0))


def landing_currents_bound_m_s(config) -> float:
    """Touchdown bound (m/s) of the landing currents on table `config` with the workpiece
    `run_fault` carries (`LandingCurrents.touchdown_bound_m_s`)."""
    from amb_actuators.landing import LandingCurrents

    from .operation import Payload
    from .sim import load_model

    return LandingCurrents(Payload().on(load_model(config_path(config)))).touchdown_bound_m_s()


def run_case(case: LandingCase, seed: int,
             supervisor_settings: SupervisorSettings | None = None) -> dict:
    """One run: `case` with sensor-noise seed `seed`. Returns a dict: case, seed, touchdown_m_s
    (largest touch after the landing began), touches (their number), final_state, landed (ended
    on the lower bearings with the controller off), upper_touches, lift_overshoot_q (lift-off
    cases), landing_s (from the land request or the fault to the end of the release), faults
    (the supervisor's fault reasons; fault cases), ready (the table reached ready before the landing;
    lift-off cases)."""
    from .operation import run_fault, run_lift_and_land
    from .sim import load_model

    model = load_model(config_path(case.config))
    options = PlantOptions(seed=int(seed))
    if case.fault is not None:
        r = run_fault(case.fault, model, supervisor_settings=supervisor_settings,
                      plant_options=options)
        start = r.marks["inject_at_s"]
        if case.fault == "controller_silence":   # the supervisor went silent with it
            landed = r.summary["landing_currents"]
        else:
            landed = r.summary["final_state"] == "fault" and any(
                "fault landing done" in e for _, e in r.events) and (
                r.summary["landing_currents"] == (case.fault in LANDING_CURRENTS_FAULTS))
        done = [t for t, e in r.events if "fault landing done" in e]
        end = done[0] if done else None
        # the fault landing starts at the trip
        trips = [t for t, e in r.events if e.startswith("fault:") and t >= start]
        start_landing = trips[0] if trips else start
        overshoot = None
    else:
        real, known = case.shares()
        r = run_lift_and_land(model, _payload(model, real), known_payload=_payload(model, known),
                              supervisor_settings=supervisor_settings, plant_options=options)
        start = start_landing = r.marks["land_at_s"]
        landed = r.summary["final_state"] == "landed"
        end = r.summary["landed_at_s"]
        overshoot = r.summary["lift_overshoot_q"]
    touches = [t for t in r.touches if t.t_s >= start and t.speed_m_s >= 1e-6]
    resting = abs(float(r.q[-1, 2]) - float(model.landed_q_m[2])) <= 0.5e-6 and bool(
        np.all(r.i_ref[-1] == 0.0))
    return {
        "case": case.label, "seed": int(seed),
        "touchdown_m_s": max((t.speed_m_s for t in touches), default=0.0),
        "touches": len(touches),
        "final_state": r.summary["final_state"],
        "landed": bool(landed and resting),
        "upper_touches": int(r.summary["upper_bearing_touches"]),
        "lift_overshoot_q": overshoot,
        "landing_s": None if end is None else float(end - start_landing),
        "faults": list(r.summary.get("faults", [])),
        "ready": r.summary.get("ready_at_s") is not None if case.fault is None else None,
        "coil_limit_before_fault": bool(r.summary.get("coil_limit_before_fault", False)),
    }


def _run(args) -> dict:
    case, seed, _settings = args
    try:
        return run_case(*args)
    except Exception as exc:  # noqa: BLE001 - a failed run is a result of the Monte-Carlo
        return {"case": case.label, "seed": int(seed), "touchdown_m_s": math.inf, "touches": 0,
                "final_state": "error", "landed": False, "upper_touches": 0,
                "lift_overshoot_q": None, "landing_s": None, "faults": [], "ready": False,
                "coil_limit_before_fault": False, "error": f"{type(exc).__name__}: {exc}"}


def _stats_mm_s(speeds) -> dict:
    v = np.asarray(speeds, dtype=float) * 1e3
    if v.size == 0:
        return {"max": None, "p95": None, "median": None, "min": None}
    return {"max": round(float(v.max()), 3), "p95": round(float(np.percentile(v, 95)), 3),
            "median": round(float(np.median(v)), 3), "min": round(float(v.min()), 3)}


def landing_monte_carlo(configs=("rtp1", "rtp2"), seeds=range(8),
                        payload_errors=DEFAULT_PAYLOAD_ERRORS, faults=DEFAULT_FAULTS, *,
                        jobs: int = 2, supervisor_settings: SupervisorSettings | None = None,
                        bound_m_s: float = CONTROLLED_TOUCHDOWN_BOUND_M_S) -> dict:
    """Every case of `landing_cases(configs, payload_errors, faults)` for every seed.

    Parameters
    ----------
    configs : iterable of str
        Table configs (shipped names ``rtp1``, ``rtp2`` or paths).
    seeds : iterable of int, or int
        Sensor-noise seeds (an int n: seeds 0 .. n-1).
    payload_errors : iterable of float
        Known workpiece mass over the real one (lift-off and landing cases).
    faults : iterable of str
        `run_fault` kinds landed under control ("displacement", "saturation").
    jobs : int
        Worker processes (1: in this process).
    supervisor_settings : SupervisorSettings, optional
    bound_m_s : float
        Touchdown bound (m/s) every seed of a controlled landing must stay below (the
        landing-currents faults: `landing_currents_bound_m_s`).

    Returns
    -------
    dict with ``bound_mm_s``, ``seeds`` (their number), ``cases``: one dict per case with
    ``case``, ``n``, ``bound_mm_s``, ``touchdown_mm_s`` (max, p95, median, min over the seeds), ``worst_seed``,
    ``drop_bound_mm_s`` (the landing currents' fall bound) and ``beyond_reserve`` (the seeds of
    a `DROP_FAULTS` case whose coils reached their limit before the trip: judged against the
    drop bound), ``over_bound`` (seeds at or above their bound), ``not_landed`` (seeds that did
    not end resting on the lower bearings with the coils off, or touched an upper bearing),
    ``speeds_mm_s`` (per seed, in seed order), ``runs`` (the `run_case` dicts); ``all_below_bound`` and ``all_landed``
    over every case; ``wall_s``.
    """
    seeds = list(range(seeds)) if isinstance(seeds, int) else [int(s) for s in seeds]
    cases = landing_cases(configs, payload_errors, faults)
    work = [(case, seed, supervisor_settings) for case in cases for seed in seeds]
    t0 = time.perf_counter()
    runs = parallel_map(_run, work, max(1, int(jobs)))
    out = []
    for case in cases:
        rows = [r for r in runs if r["case"] == case.label]
        speeds = [r["touchdown_m_s"] for r in rows]
        worst = max(rows, key=lambda r: r["touchdown_m_s"])
        drop = landing_currents_bound_m_s(case.config)
        bound = drop if case.fault in LANDING_CURRENTS_FAULTS else bound_m_s
        # a crash beyond the coils' reserve (`DROP_FAULTS`): a drop, judged as the fall it is
        beyond = [r["seed"] for r in rows
                  if case.fault in DROP_FAULTS and r["coil_limit_before_fault"]]
        out.append({
            "case": case.label, "n": len(rows), "bound_mm_s": round(bound * 1e3, 6),
            "drop_bound_mm_s": round(drop * 1e3, 6), "beyond_reserve": beyond,
            "touchdown_mm_s": _stats_mm_s(speeds),
            "worst_seed": worst["seed"],
            "over_bound": [r["seed"] for r in rows if not r["touchdown_m_s"] < (
                drop if r["seed"] in beyond else bound)],
            "not_landed": [r["seed"] for r in rows if not r["landed"] or r["upper_touches"]],
            "speeds_mm_s": [round(v * 1e3, 3) for v in speeds],
            "runs": rows,
        })
    return {
        "bound_mm_s": bound_m_s * 1e3, "seeds": len(seeds), "cases": out,
        "all_below_bound": all(not c["over_bound"] for c in out),
        "all_landed": all(not c["not_landed"] for c in out),
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def summary_json(result: dict, per_seed: bool = False) -> dict:
    """The printable part of a `landing_monte_carlo` result (without the per-run dicts; the
    per-seed speeds only with `per_seed`)."""
    cases = []
    for c in result["cases"]:
        row = {k: v for k, v in c.items() if k not in ("runs", "speeds_mm_s")}
        if per_seed:
            row["speeds_mm_s"] = c["speeds_mm_s"]
        cases.append(row)
    return {**{k: v for k, v in result.items() if k != "cases"}, "cases": cases}


# -- command line (amb landings, python -m amb_loop.montecarlo) ----------------------------------
def add_landings_arguments(parser) -> None:
    """The options of `amb landings` (also `python -m amb_loop.montecarlo`)."""
    parser.add_argument("--seeds", type=int, default=40, metavar="N",
                        help="sensor-noise seeds 0 .. N-1 per case (40)")
    parser.add_argument("--config", action="append", default=None, metavar="CONFIG",
                        help="table config, a shipped name (rtp1, rtp2) or a path; repeat for "
                             "several (default: rtp1 and rtp2)")
    parser.add_argument("--payload-errors", default=",".join(f"{e:g}" for e in
                                                             DEFAULT_PAYLOAD_ERRORS),
                        metavar="LIST", help="known over real workpiece mass, comma separated "
                                             "(0.85,1,1.18); empty: none")
    parser.add_argument("--faults", default=",".join(DEFAULT_FAULTS), metavar="LIST",
                        help="fault landings (run_fault kinds), comma separated "
                             "(displacement,saturation; also sensor_silence, sensor_silence_realtime, "
                             "controller_silence: landing currents, bound about 60 mm/s, "
                             "see docs/operation.md); empty: none")
    parser.add_argument("--jobs", type=int, default=2, metavar="N",
                        help="worker processes (2)")
    parser.add_argument("--bound-mm-s", type=float, default=CONTROLLED_TOUCHDOWN_BOUND_M_S * 1e3,
                        metavar="V", help="touchdown bound every seed must stay below (2 mm/s)")
    parser.add_argument("--per-seed", action="store_true",
                        help="also print every seed's touchdown speed")


def run_landings(args) -> int:
    """`amb landings`: print the JSON summary; exit status 0 if every seed of every case stayed
    below the bound and ended landed, 1 otherwise."""
    import json
    import sys

    def floats(text):
        try:
            values = [float(x) for x in text.split(",") if x.strip()]
        except ValueError:
            raise ValueError(f"--payload-errors: expected numbers separated by commas, got "
                             f"{text!r}") from None
        if not all(math.isfinite(v) and v > 0.0 for v in values):
            raise ValueError(f"--payload-errors: expected positive ratios, got {text!r}")
        return values

    def names(text):
        return [x.strip() for x in text.split(",") if x.strip()]

    if args.seeds < 1:
        raise ValueError(f"--seeds: expected >= 1, got {args.seeds}")
    faults = names(args.faults)
    from .operation import FAULTS
    bad = [f for f in faults if f not in FAULTS]
    if bad:
        raise ValueError(f"--faults: the fault landings are {', '.join(FAULTS)}, got "
                         f"{', '.join(bad)}")
    result = landing_monte_carlo(args.config or ("rtp1", "rtp2"), args.seeds,
                                 floats(args.payload_errors), faults, jobs=args.jobs,
                                 bound_m_s=args.bound_mm_s * 1e-3)
    json.dump(summary_json(result, per_seed=args.per_seed), sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0 if result["all_below_bound"] and result["all_landed"] else 1


def _main(argv=None) -> int:
    import argparse

    parser = argparse.ArgumentParser(prog="python -m amb_loop.montecarlo",
                                     description=__doc__.split("\n\n")[0])
    add_landings_arguments(parser)
    return run_landings(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(_main())
