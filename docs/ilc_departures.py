"""The ilc's departures switched off one at a time on a fast plant (docs/results.md section 8,
"Issue 37"): one tracking trial per parameter set (JSON), the 10 kPa shape and its mirror,
seed 0, printing each cycle's RMS ||e_theta|| (estimate, then the plant's own angles), the
faults and the fallback. ``{"gain": 1e-9, "warmup_s": 1e9}`` is the paper's P form.

    .venv/bin/python docs/ilc_departures.py 0.2 8 chain '{}' '{"project": "none"}'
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
        spec = TrialSpec(seed=0, plant=plant, controller=choose("ilc", json.loads(text)))
        t0 = time.time()
        r = run_tracking(rig, traj, spec)
        print(text, f"{time.time() - t0:.1f} s", [round(v, 3) for v in r.cycle_rms], "truth",
              [round(v, 3) for v in r.truth_cycle_rms], r.faults[:1], r.end_summary["fallback"],
              flush=True)


if __name__ == "__main__":
    main()
