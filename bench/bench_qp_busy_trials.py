"""Back-to-back trials as bench_server's busy phase runs them (targets from [5,0]/[0,5] kPa,
gain_lower_bound 3e4), lock-step on the chain plant with rendered frames: how often does the
QP end at OSQP's iteration limit, and with how many iterations otherwise? (Issue 22, round 3:
one such "solver failure" aborted 1 of 239 trials in the server bench's busy phase.)

    .venv/bin/python bench/bench_qp_busy_trials.py [TRIALS] [MAX_ITER]
"""
import collections
import dataclasses
import sys

import numpy as np

from core.controller import QPController
from core.experiments import _vision_source, perturb_rig, plant_target
from core.params import load_rig
from core.plants import make_plant
from core.procedure import TrialProcedure

trials = int(sys.argv[1]) if len(sys.argv) > 1 else 60
max_iter = int(sys.argv[2]) if len(sys.argv) > 2 else 4000
rig = load_rig(None)
cfg = dataclasses.replace(rig.controller, gain_lower_bound=3e4)
ctrl = QPController(rig, cfg, osqp_settings={"max_iter": max_iter})
plant = make_plant("chain", perturb_rig(rig, 0, 0.0))
source = _vision_source(rig, plant, 0)
dt = 1 / 30
statuses: collections.Counter = collections.Counter()
ends: collections.Counter = collections.Counter()
iters = []
orig = ctrl.solve


def solve(*a, **k):
    r = orig(*a, **k)
    statuses[r.status] += 1
    iters.append(r.iterations)
    return r


ctrl.solve = solve
targets = [plant_target(rig, [5e3, 0.0]), plant_target(rig, [0.0, 5e3])]
cmd = np.zeros(2)
for i in range(trials):
    proc = TrialProcedure(ctrl, targets[i % 2], 10.0, 0.5)
    t = 0.0
    while True:
        est = source(t)
        d = proc.step(est, t)
        if d.outcome is not None:
            ends[d.outcome.status] += 1
            break
        if d.fault:
            ends["fault: " + d.fault] += 1
            break
        cmd = d.command_pa
        plant.step(dt, cmd)
        t += dt
it = np.array(iters)
print("trials", trials, "max_iter", max_iter, dict(ends))
print("statuses", dict(statuses))
print("iterations p50/p99/max", np.percentile(it, 50), np.percentile(it, 99), it.max())
