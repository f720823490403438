"""More than one coil pair open at once (README "A failed coil pair"): ClosedLoop, full plant,
rated payload (cog 0.15 m above B), the pairs open from t = 0.3 s, 2.5 s run, seeds 0-2.
One line per run: final state, whether the estimate stayed trusted, the fastest bearing touch
(mm/s), the number of upper-bearing touches, the actuators' first event.

    .venv/bin/python bench/coil_fault_multiple.py [PAIRS ...]    (0-based, e.g. 3,4 3,4,5)
"""

import re
import sys

from amb_loop.closed_loop import ClosedLoop
from amb_model import load_table
from amb_model.configs import config_path
from amb_plant_sim.plant import CoilFault, PlantOptions

TOUCH = re.compile(r"touch M\d+ (\w+) at ([\d.]+) mm/s")


def main(sets) -> None:
    for config in ("rtp1", "rtp2"):
        model = load_table(config_path(config))
        model = model.with_payload(model.max_payload_kg, (0, 0, 0.15), (60, 60, 0))
        for pairs in sets:
            for seed in range(3):
                faults = tuple(CoilFault(j, "open", 0.3) for j in pairs)
                loop = ClosedLoop(model, plant_options=PlantOptions(seed=seed, coil_faults=faults),
                                  initial_state="levitating", measure_touchdown=True)
                loop.run(2.5)
                touches = [TOUCH.match(text) for _, text in loop.events]
                touches = [t for t in touches if t]
                speeds = [float(t.group(2)) for t in touches]
                upper = sum(t.group(1) == "upper" for t in touches)
                first = next((text for _, text in loop.events if text.startswith("actuators")),
                             "")
                print(config, "M" + "+M".join(str(j + 1) for j in pairs), seed, loop.state.value,
                      "trusted", loop.side.trusted, f"max touch {max(speeds, default=0):.2f}",
                      "upper", upper, first[:100], flush=True)


if __name__ == "__main__":
    main([tuple(int(j) for j in arg.split(",")) for arg in sys.argv[1:]] or [(3, 4), (3, 4, 5)])
