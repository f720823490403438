"""The landings when M9 or M10 fails (README "A failed coil pair"): ClosedLoop, full plant, both
tables empty and with the rated payload, open and stuck, seeds 0-2, fault at 0.3 s, 2 s run;
one line per run: final state, whether the estimate stayed trusted (the controlled landing,
not the landing currents), the fastest touch of a supporting pair (M1-M8) and of the lost
centering pair's bearing (mm/s).

    .venv/bin/python bench/coil_fault_landings.py
"""

import itertools
import re

from amb_loop.closed_loop import ClosedLoop
from amb_model import load_table
from amb_model.configs import config_path
from amb_plant_sim.plant import CoilFault, PlantOptions

TOUCH = re.compile(r"touch M(\d+) (\w+) at ([\d.]+) mm/s")


def main() -> None:
    for config, heavy in itertools.product(("rtp1", "rtp2"), (False, True)):
        model = load_table(config_path(config))
        if heavy:
            model = model.with_payload(model.max_payload_kg, (0, 0, 0.15), (60, 60, 0))
        for pair, kind, seed in itertools.product((8, 9), ("open", "stuck"), (0, 1, 2)):
            options = PlantOptions(seed=seed, coil_faults=(CoilFault(pair, kind, 0.3),))
            loop = ClosedLoop(model, plant_options=options, initial_state="levitating",
                              measure_touchdown=True)
            loop.run(2.0)
            supporting, centering = [], []
            for _, text in loop.events:
                touch = TOUCH.match(text)
                if touch:
                    speeds = centering if int(touch.group(1)) > 8 else supporting
                    speeds.append(float(touch.group(3)))
            print(config, "heavy" if heavy else "empty", f"M{pair + 1}", kind, seed,
                  loop.state.value, "trusted", loop.side.trusted,
                  f"max touch supporting {max(supporting, default=0):.2f} "
                  f"centering {max(centering, default=0):.2f}", flush=True)


if __name__ == "__main__":
    main()
