"""Which single coil pair a table can lose (README "A failed coil pair"): ClosedLoop, full plant,
levitating, one pair failed at t = 0.3 s, 0.8 s, against the same run (same seed) without it.

    .venv/bin/python bench/coil_fault_survey.py CONFIG KIND[:AMPS] HEAVY(0|1) SEEDS [PAIRS]
    e.g. bench/coil_fault_survey.py rtp1 open 1 0,1,2     (pairs 0-based, default all ten)

One line per run: detection delay (ms), final state, excursion (translations um, tilts urad),
the first bearing touches. Offline, no wall-clock pacing; about 1.3 s of CPU per run.
"""
import sys

import numpy as np

from amb_loop.closed_loop import ClosedLoop
from amb_model import load_table
from amb_model.configs import config_path
from amb_plant_sim.plant import CoilFault, PlantOptions


def run(m, faults, seed, dur):
    loop = ClosedLoop(m, plant_options=PlantOptions(seed=seed, coil_faults=faults), initial_state="levitating", measure_touchdown=True)
    loop.run(dur)
    return loop, loop.record()
cfg, kind, heavy = sys.argv[1], sys.argv[2], sys.argv[3]=="1"
mag = float(kind.split(":")[1]) if ":" in kind else float("nan"); kind = kind.split(":")[0]
seeds = [int(x) for x in sys.argv[4].split(",")]
pairs = [int(x) for x in sys.argv[5].split(",")] if len(sys.argv)>5 else range(10)
m = load_table(config_path(cfg))
if heavy: m = m.with_payload(m.max_payload_kg, (0,0,0.15), (60,60,0))
T0=0.3
for seed in seeds:
    _, ref = run(m, (), seed, 0.8)
    for j in pairs:
        loop, r = run(m, (CoilFault(j, kind, T0, magnitude=mag),), seed, 0.8)
        det = [t for t,e in loop.events if "actuators: M" in e]
        k0 = round(T0/m.sample_time_s)
        exc = np.abs(r.q[k0:]-ref.q[k0:len(r.q)]).max(axis=0)
        touches = [e for t,e in loop.events if e.startswith("touch")]
        print(cfg, "heavy" if heavy else "empty", kind, f"M{j + 1}", "seed", seed, "delay_ms", None if not det else round((det[0]-T0)*1e3,1),
              "final", r.states_named()[-1], "exc um", np.round(exc[:3]*1e6,2), "urad", np.round(exc[3:]*1e6,2),
              "touch", touches[:2], flush=True)
