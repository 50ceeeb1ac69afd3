"""Issue 34, Fig. 6 at 2 Hz, end-clamped rod, 30 kPa, seed 7: the correction's peak |b| with
the marker noise on (TrialSpec's default, 0.01 rad) and off; the wind-up limit is 0.095 N m."""
import core.controller as cc
from core.experiments import TrialSpec, plant_target, run_trial
from core.params import load_rig

peaks = []
orig = cc.MomentCorrection.update
def update(self, theta, applied):
    moved = orig(self, theta, applied)
    peaks.append(self.peak_n_m())
    return moved
cc.MomentCorrection.update = update
rig = load_rig(None)
target = plant_target(rig, (30e3, 0.0), "elastica-endclamp")
for rate in (2.0, 30.0):
    for noise in (None, 0.0):
        peaks.clear()
        kw = {} if noise is None else {"noise_rad": noise}
        spec = TrialSpec(rate_hz=rate, duration_s=15.0, seed=7, plant="elastica-endclamp", **kw)
        r = run_trial(rig, target, spec)
        print(f"rate {rate:g} Hz noise {spec.noise_rad}: peak |b| {max(peaks):.4f} N m, "
              f"faults {len(r.faults)}, final error {r.final_error:.3f}", flush=True)
