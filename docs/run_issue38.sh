#!/bin/sh
# Issue 38's 3D PyElastica runs (docs/results.md, "The 3D PyElastica judge"), in the order
# they were run. Settings chosen on seeds 0-2 (tune_*), reported on seeds 5-7. Every trial is
# a Dask task on 2 workers. Usage: sh docs/run_issue38.sh [NAME ...] (default: all).
# The drivers run their trials through `softarm experiment convergence|tracking`'s task, Dask
# plumbing and writers (app/cli/experiment3d.py); on a rig file the command itself does, e.g.
#   softarm experiment convergence --rig rigs/sim_ring3.toml --seeds 5 6 7 \
#       --sweep controller.gain_lower_bound=3e4 --workers 2 --out OUT
# (rigs/sim_ring3.toml: muscles at 90/210/330 deg and the torsion100 backbone; the runs below
# are ring rigs of rigs/sim.toml at 0.3 rad, as recorded).
set -e
PY="env PYTHONPATH=. ${PYTHON:-.venv/bin/python}"
R=docs/results/issue38
C="docs/issue38_convergence.py --workers 2"
# run_with DRIVER NAME ARGS...: one run of a driver, its output in $R/NAME; run: the posture one.
run_with() { driver=$1; name=$2; shift 2
  if [ -n "$ONLY" ] && ! echo " $ONLY " | grep -q " $name "; then return; fi
  echo "== $name: $driver $*"; uptime; date -u +%H:%M:%S
  $PY $driver "$@" --out $R/$name > $R/$name.log 2>&1 || true
  date -u +%H:%M:%S; uptime; tail -3 $R/$name.log; }
run() { run_with "$C" "$@"; }
ONLY="$*"
# The plant against the planar plant, a closed-form arc and the 3D statics.
if [ -z "$ONLY" ] || echo " $ONLY " | grep -q " checks "; then
  $PY docs/issue38_plant_checks.py --n 30 > $R/plant_checks_n30.jsonl; fi
# First tries (not reported as results): a backbone stiffened as docs/model.md's stability
# table's last row (J2/J = 100, J_t/J = 400), which is anisotropic: the ring's directions
# then differ (its "on 2" bends about the stiff axis), so the stiffening was changed to
# twist alone (torsion100). Their outputs are kept in tune_stiff_*.
# Tuning on seeds 0-2, the middle magnitude, all four directions, twist stiffened x 100 (every
# target a stable equilibrium): the rig's lambda = 1e-2 and 1e-3.
run tune_t100_l1e-2    --backbone torsion100 --seeds 0 1 2 --magnitudes-kpa 4
run tune_t100_l1e-3    --backbone torsion100 --seeds 0 1 2 --magnitudes-kpa 4 --set regularization=1e-3
run tune_round_l1e-2   --backbone round --seeds 0 1 2 --magnitudes-kpa 4
# None of the three converged anywhere (0/12 each). Isolated on seed 0 (docs/results.md): the
# bends between two muscles whip at k_bar = 1e5 even without noise, and converge at 3e4. So
# the gain bound, on seeds 0-2:
run tune_t100_k3e4     --backbone torsion100 --seeds 0 1 2 --magnitudes-kpa 4 --set gain_lower_bound=3e4
run tune_t100_k5e4     --backbone torsion100 --seeds 0 1 2 --magnitudes-kpa 4 --set gain_lower_bound=5e4
# Reported on seeds 5-7: 3 magnitudes x 4 directions, three muscles, with the bound that
# docs/results/issue38/choose_and_report.sh chose on seeds 0-2 (SETTING="--set
# gain_lower_bound=3e4": 12/12 against 10/12 at 5e4).
run t100_seeds5-7      --backbone torsion100 --seeds 5 6 7 $SETTING
run round_seeds5-7     --backbone round --seeds 5 6 7 $SETTING
# Seeds 5 and 7 draw muscles 13 % and 11 % weak (seed 6: 2 % strong; seeds 0-2 within 4 %)
# and did not converge: the P form's steady offset. Isolated: the same seeds, no perturbation
# (noise kept), the middle magnitude.
run t100_seeds5-7_noperturb --backbone torsion100 --seeds 5 6 7 --magnitudes-kpa 4 \
                        --perturbation 0 $SETTING
# Four muscles at 90 deg, the middle magnitude only (the session's time), the bound chosen on
# three muscles (not tuned on four).
run t100_4m_4kpa_seeds5-7 --backbone torsion100 --muscles 4 --seeds 5 6 7 --magnitudes-kpa 4 \
                        $SETTING
# Then, the box quieter, all three magnitudes on four muscles.
run t100_4m_seeds5-7   --backbone torsion100 --muscles 4 --seeds 5 6 7 $SETTING
# The model correction in 3D (core/model_correction3d.py, the planar defaults: time constant
# 0.15 s, still 0.02 rad, wind-up 0.25; the shape low-pass not carried). On seeds 0-2 first, to
# check the planar defaults (kept unless they fail there), then the report runs' arguments
# with the switch, seeds 5-7. SETTING as above (--set gain_lower_bound=3e4).
MC="--set model_correction=true"
run tune_t100_mc       --backbone torsion100 --seeds 0 1 2 --magnitudes-kpa 4 $SETTING $MC
run t100_mc_seeds5-7   --backbone torsion100 --seeds 5 6 7 $SETTING $MC
run t100_4m_mc_seeds5-7 --backbone torsion100 --muscles 4 --seeds 5 6 7 $SETTING $MC
run round_mc_seeds5-7  --backbone round --seeds 5 6 7 $SETTING $MC
# Tracking a cone (docs/issue38_cone.py, core/tracking3d.py): the tip tangent at the bend of
# 4 kPa on one muscle, its direction turning at 0.1 Hz, 3 cycles (the first from rest), 36
# phases, torsion100, k_bar = 3e4 (the posture runs' bound). Tuned on seeds 0-2: the lead
# (0 or the regulators' 0.15 s) x the model correction (off / on); reported on seeds 5-7 with
# the setting chosen there (CONE_SETTING).
CONE="docs/issue38_cone.py --workers 2"
runc() { run_with "$CONE" "$@"; }
K3="--set gain_lower_bound=3e4"
runc cone_tune          --seeds 0 1 2 --leads-s 0 0.15 $K3
runc cone_tune_mc       --seeds 0 1 2 --leads-s 0 0.15 $K3 $MC
# The lead of 0.15 s left the tip 0.12 s late (no lead: 0.27 s): the P form's own lag at this
# bound adds to the regulators'. So longer leads, on the same seeds:
runc cone_tune_lead     --seeds 0 1 2 --leads-s 0.25 0.35 $K3
# 0.25 s put the tip on time (lag 0.02 s) but left ||e|| at 0.33, largest where the bend
# passes a muscle (there the cone's pressures turn sharply: 4 kPa on the muscle, 3.05 at
# 10 deg past it). The correction never updated in the runs above (0 updates: the arm is never
# still by the 0.02 rad rule). Two more on seeds 0-2, lead 0.25 s: the bound 5e4 (faster
# feedback), and the correction updating while the arm moves (still rule 1 rad: always).
runc cone_tune_k5e4_mcmoving --seeds 0 1 2 --leads-s 0.25 \
  --variant k5e4:gain_lower_bound=5e4 \
  --variant mcmoving:gain_lower_bound=3e4,model_correction=true,correction_still_rad=1.0
# The planar tracking's other half: the feedforward (the QP pulled toward the cone's statics
# pressures of the aimed-at time, core/controller3d.py; planar weight 1), leads 0.15 and 0.25 s.
runc cone_tune_ff       --seeds 0 1 2 --leads-s 0.15 0.25 --ff-weights 1 3 $K3
# Weight 3 beat 1 at both leads, and 0.15 s beat 0.25 s with it (the feedforward carries the
# motion, so the lead is the regulators' again). Heavier weights, lead 0.15 s:
runc cone_tune_ff_heavy --seeds 0 1 2 --leads-s 0.15 --ff-weights 10 30 $K3
# Chosen on seeds 0-2: lead 0.15 s, feedforward weight 10, k_bar 3e4, correction off (0.150 /
# 0.140 truth; weight 30: 0.158). Reported on seeds 5-7, and beside it, not chosen (it was
# slightly worse on seeds 0-2), the correction updating while moving: whether seeds 5 and 7's
# weak muscles (the posture runs' offset) are what is left.
CONE_SETTING="--leads-s 0.15 --ff-weights 10"
runc cone_seeds5-7      --seeds 5 6 7 $CONE_SETTING --variant chosen:gain_lower_bound=3e4 \
  --variant mcmoving:gain_lower_bound=3e4,model_correction=true,correction_still_rad=1.0
# Seeds 5 and 7 missed (weak muscles, as in the posture runs). Isolated: the same seeds and
# setting, the plant's parameters not perturbed (noise kept).
runc cone_seeds5-7_noperturb --seeds 5 6 7 $CONE_SETTING --perturbation 0 \
  --variant chosen:gain_lower_bound=3e4
# The next round: the correction updating while the arm moves, now beside the feedforward, and
# the feedforward's pressures on the corrected model (ff_corrected, core/controller3d.py), at
# the correction's own time constant and at 5 and 10 s (about a cycle). Tuned on seeds 0-2
# (the baseline rerun in the same run: its rows reproduce to the digit).
MCM="gain_lower_bound=3e4,model_correction=true,correction_still_rad=1.0"
runc cone_tune_ffcorr     --seeds 0 1 2 $CONE_SETTING --variant chosen:gain_lower_bound=3e4 \
  --variant mcff:$MCM,ff_corrected=true
runc cone_tune_ffcorr_tau --seeds 0 1 2 $CONE_SETTING --variant mcmoving:$MCM \
  --variant mcff_tau5:$MCM,correction_time_constant_s=5.0,ff_corrected=true \
  --variant mcff_tau10:$MCM,correction_time_constant_s=10.0,ff_corrected=true
# Chosen on seeds 0-2: mcmoving (0.139; its seeds 5-7 row is cone_seeds5-7's). Beside it, not
# chosen, the corrected feedforward on seeds 5-7 (the weak arms are its point):
runc cone_ffcorr_seeds5-7 --seeds 5 6 7 $CONE_SETTING --variant mcff:$MCM,ff_corrected=true \
  --variant mcff_tau5:$MCM,correction_time_constant_s=5.0,ff_corrected=true
