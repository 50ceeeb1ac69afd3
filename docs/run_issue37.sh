#!/bin/sh
# Issue 37's runs (docs/results.md section 8, "Issue 37: tracking that learns"), in the order
# they were run, on the end-clamped PyElastica rod (--plant elastica-endclamp). The learning
# gain and filter were chosen on seeds 0-2 (tune_*); the rest reports on seeds 5-7
# (--seed 5 --trials 3). Every trial is a Dask task on 2 workers.
# Usage: sh docs/run_issue37.sh [NAME ...] (default: all).
set -e
X=".venv/bin/softarm experiment tracking --plant elastica-endclamp --mode p --trials 3 --workers 2"
R=docs/results/issue37
# At 0.5 Hz the low-pass at 2 Hz (chosen on seeds 0-2: tune_05hz_fc1 against tune_05hz_fc2).
ILC05="--set cutoff_hz=2"
MIS="--perturbation 0 --sweep plant.muscle_force_scale=0.8 --sweep plant.youngs_modulus_scale=1.3"
run() { name=$1; shift
  if [ -n "$ONLY" ] && ! echo " $ONLY " | grep -q " $name "; then return; fi
  echo "== $name: $X $*"; uptime; date -u +%H:%M:%S
  $X "$@" --out $R/$name > $R/$name.log 2>&1 || true
  date -u +%H:%M:%S; uptime; grep '^|' $R/$name/*.md | head -20; }
ONLY="$*"
# Choosing (seeds 0-2): the learning gain.
run tune_g1      --frequency-hz 0.2 --cycles 5 --seed 0 --controller ilc --set gain=1
run tune_g05     --frequency-hz 0.2 --cycles 5 --seed 0 --controller ilc --set gain=0.5
run tune_g1_fc15 --frequency-hz 0.2 --cycles 5 --seed 0 --controller ilc --set gain=1 --set cutoff_hz=1.5
run tune_05hz_fc1 --frequency-hz 0.5 --cycles 5 --seed 0 --controller ilc --set gain=1
run tune_05hz_fc2 --frequency-hz 0.5 --cycles 5 --seed 0 --controller ilc --set gain=1 --set cutoff_hz=2
# Reporting (seeds 5-7): the ilc at the chosen settings against the paper's P form (whose
# error repeats cycle after cycle, so 3 cycles of it suffice).
run ilc_02       --frequency-hz 0.2 --cycles 5 --seed 5 --controller ilc
run ilc_05       --frequency-hz 0.5 --cycles 5 --seed 5 --controller ilc $ILC05
run paper_02_05  --frequency-hz 0.2 0.5 --cycles 3 --seed 5
run ilc_mismatch --frequency-hz 0.2 --cycles 10 --seed 5 --controller ilc $MIS
run paper_mismatch --frequency-hz 0.2 --cycles 3 --seed 5 $MIS
# Isolating (seeds 0-2, 0.2 Hz): the projection off, the feedforward's correction off.
run iso_noproj   --frequency-hz 0.2 --cycles 5 --seed 0 --controller ilc --set project=none
# The feedforward's correction off (run last, after ilc_mismatch_rerun).
run iso_aim      --frequency-hz 0.2 --cycles 5 --seed 0 --controller ilc --set correct=aim
# ilc_mismatch ran before Controller.prepare_trajectory (its first cycle built the projectors
# inside its periods: 5, 1 and 0 budget faults on seeds 5, 6, 7 at load 16-19, one period at
# the safe pressure each); the same command again with the projectors built before the trial.
run ilc_mismatch_rerun --frequency-hz 0.2 --cycles 10 --seed 5 --controller ilc $MIS
