"""Issue 34, Fig. 6 at 2 Hz on the end-clamped rod: a floor on the model correction's low-pass,
in periods (at 2 Hz its 0.15 s is 0.3 of a period: gain 0.96, no averaging of the marker
noise, and one trial wound up; docs/results.md "Issue 34"). CHOOSING run: seeds 0-2 (the
tuning seeds). Usage: python choose_tau_floor_2hz.py SEED0 [FLOOR ...]; prints one line per
floor: converged, mean time to 0.15, peak |b| (N m), wind-up faults.

Run (and recorded in choose_tau_floor_2hz.log) at commit e5861ef, before the floor it chose
was built in: it applies each floor to the low-pass's periods itself. Since commit 1666b63
the controller applies a floor of 2 first, so floors below 2 here read as 2."""
import sys
from multiprocessing import Pool

import numpy as np

SEED0 = int(sys.argv[1]) if len(sys.argv) > 1 else 0
FLOORS = [float(v) for v in sys.argv[2:]] or [0.0, 2.0, 4.0]


def one(args):
    floor, seed, kpa = args
    import core.controller as cc
    from core.experiments import TrialSpec, plant_target, run_trial
    from core.params import load_rig

    orig_init, orig_update = cc.MomentCorrection.__init__, cc.MomentCorrection.update
    peaks = [0.0]

    def init(self, model, *, time_constant_periods=15.0, **kw):
        orig_init(self, model, time_constant_periods=max(time_constant_periods, floor), **kw)

    def update(self, theta, applied):
        moved = orig_update(self, theta, applied)
        peaks[0] = max(peaks[0], self.peak_n_m())
        return moved

    cc.MomentCorrection.__init__, cc.MomentCorrection.update = init, update
    rig = load_rig(None)
    target = plant_target(rig, (kpa * 1e3, 0.0), "elastica-endclamp")
    spec = TrialSpec(rate_hz=2.0, duration_s=15.0, seed=seed, plant="elastica-endclamp")
    r = run_trial(rig, target, spec)
    return floor, seed, kpa, bool(r.converged), r.time_to_converge_s, peaks[0], len(r.faults)


if __name__ == "__main__":
    jobs = [(f, s, p) for f in FLOORS for s in range(SEED0, SEED0 + 3) for p in (10, 20, 30)]
    with Pool(2) as pool:
        rows = pool.map(one, jobs)
    for f in FLOORS:
        mine = [r for r in rows if r[0] == f]
        times = [r[4] for r in mine if r[3] and r[4] is not None]
        print(f"floor {f:g} periods: converged {sum(r[3] for r in mine)}/{len(mine)}, "
              f"mean time {np.mean(times) if times else float('nan'):.2f} s, "
              f"peak |b| {max(r[5] for r in mine):.4f} N m, faults {sum(r[6] for r in mine)}; "
              + " ".join(f"[{r[2]}kPa s{r[1]}: {'ok' if r[3] else 'no'} {r[4]} {r[5]:.3f}]"
                         for r in mine), flush=True)
