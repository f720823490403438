"""Which single coil pair a table can lose (README "A failed coil pair"): ClosedLoop, full plant,
levitating, one pair failed at t = 0.3 s, 0.8 s run, against the same run (same seed) without
the fault.

    .venv/bin/python bench/coil_fault_survey.py CONFIG KIND[:AMPS] {0,1} SEEDS [PAIRS]
    e.g. bench/coil_fault_survey.py rtp1 open 1 0,1,2      (1: the rated payload, cog 0.15 m
         above B, known to the controller; pairs 0-based, default all ten; stuck:70 = stuck
         at 70 A, stuck = holds the current it had)

One line per run: detection delay (ms, fault to the actuators' event), final state, excursion
(largest difference to the fault-free run from the fault on: translations um, tilts urad), the
first two bearing touches. Offline, no wall-clock pacing; about 1.3 s of CPU per run.
"""

import argparse
import math

import numpy as np

from amb_loop.closed_loop import ClosedLoop
from amb_model import load_table
from amb_model.configs import config_path
from amb_plant_sim.plant import CoilFault, PlantOptions

T_FAULT_S = 0.3
DURATION_S = 0.8


def run(model, faults, seed):
    loop = ClosedLoop(model, plant_options=PlantOptions(seed=seed, coil_faults=faults),
                      initial_state="levitating", measure_touchdown=True)
    loop.run(DURATION_S)
    return loop, loop.record()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config")
    parser.add_argument("kind", help="open, stuck or stuck:AMPS")
    parser.add_argument("heavy", type=int, choices=(0, 1))
    parser.add_argument("seeds", help="comma-separated noise seeds")
    parser.add_argument("pairs", nargs="?", default="0,1,2,3,4,5,6,7,8,9")
    args = parser.parse_args()
    kind, _, amps = args.kind.partition(":")
    magnitude = float(amps) if amps else math.nan
    model = load_table(config_path(args.config))
    if args.heavy:
        model = model.with_payload(model.max_payload_kg, (0, 0, 0.15), (60, 60, 0))
    k0 = round(T_FAULT_S / model.sample_time_s)
    for seed in (int(s) for s in args.seeds.split(",")):
        _, reference = run(model, (), seed)
        for pair in (int(p) for p in args.pairs.split(",")):
            loop, rec = run(model, (CoilFault(pair, kind, T_FAULT_S, magnitude=magnitude),),
                            seed)
            found = [t for t, text in loop.events if text.startswith("actuators: M")]
            excursion = np.abs(rec.q[k0:] - reference.q[k0:len(rec.q)]).max(axis=0)
            touches = [text for _, text in loop.events if text.startswith("touch")]
            print(args.config, "heavy" if args.heavy else "empty", kind, f"M{pair + 1}",
                  "seed", seed, "delay_ms",
                  round((found[0] - T_FAULT_S) * 1e3, 1) if found else None,
                  "final", rec.states_named()[-1],
                  "exc um", np.round(excursion[:3] * 1e6, 2),
                  "urad", np.round(excursion[3:] * 1e6, 2), "touch", touches[:2], flush=True)


if __name__ == "__main__":
    main()
