"""The horizon controller's choices switched one at a time on a fast plant (docs/results.md
section 8, "Issue 37: a horizon over the lag"): one tracking trial per parameter set (JSON; a
"name" key picks another controller, default horizon), the 10 kPa shape and its mirror, seed
0, printing each cycle's RMS ||e_theta|| (estimate, then the plant's own angles) and the
faults.

    .venv/bin/python docs/horizon_departures.py 0.5 4 chain '{"name": "paper-p"}' '{}' \\
        '{"plan_from": "sent"}'
"""

from __future__ import annotations

import json
import sys
import time

from core.controllers.registry import choose
from core.experiments import TrialSpec, plant_trajectory, run_tracking
from core.params import load_rig


def main() -> None:
    rig = load_rig(None)
    f, cycles, plant = float(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
    traj = plant_trajectory(rig, (10e3, 0.0), (0.0, 10e3), f, cycles / f, plant)
    for text in sys.argv[4:]:
        params = json.loads(text)
        name = params.pop("name", "horizon")
        spec = TrialSpec(seed=0, plant=plant, controller=choose(name, params))
        t0 = time.time()
        r = run_tracking(rig, traj, spec)
        print(text, f"{time.time() - t0:.1f} s", [round(v, 3) for v in r.cycle_rms], "truth",
              [round(v, 3) for v in r.truth_cycle_rms], f"faults {len(r.faults)}",
              r.faults[:1], flush=True)


if __name__ == "__main__":
    main()
