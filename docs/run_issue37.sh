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
# -- The receding-horizon controller (docs/results.md, "Issue 37: a horizon over the lag") --
# The frequency sweep, reported on seeds 5-7: the paper's P form (3 cycles: its error repeats),
# ilc (5 cycles, at its chosen settings: the default low-pass at 0.1-0.3 Hz, the 2 Hz one
# chosen at 0.5 Hz for 0.4-0.6 Hz).
run paper_sweep  --frequency-hz 0.1 0.2 0.3 0.4 0.5 0.6 --cycles 3 --seed 5
run ilc_sweep_lo --frequency-hz 0.1 0.2 0.3 --cycles 5 --seed 5 --controller ilc
run ilc_sweep_hi --frequency-hz 0.4 0.5 0.6 --cycles 5 --seed 5 --controller ilc $ILC05
# Choosing the horizon's settings (seeds 0-2, 0.5 Hz). The runs with FF ran when the plan
# started from its own feedforward by default (chosen first on the chain at 0.5 Hz), without
# the --set; the same code path. hz_tune_05_sent (run after hz_sweep, hz_learn_lo) chose the
# default now: the plan started from the commands sent.
FF="--set plan_from=feedforward"
run hz_tune_05       --frequency-hz 0.5 --cycles 5 --seed 0 --controller horizon $FF
run hz_tune_05_learn --frequency-hz 0.5 --cycles 5 --seed 0 --controller horizon $FF --set learn=true $ILC05
run hz_tune_05_sent  --frequency-hz 0.5 --cycles 5 --seed 0 --controller horizon --set plan_from=sent
run hz_tune_05_sent_learn --frequency-hz 0.5 --cycles 5 --seed 0 --controller horizon --set learn=true $ILC05
# Reporting (seeds 5-7): the plan alone over the sweep (3 cycles: without learning its error
# repeats, as the paper's does: hz_tune_05's cycles 2-5 0.338 0.337 0.340 0.328).
run hz_sweep     --frequency-hz 0.1 0.2 0.3 0.4 0.5 0.6 --cycles 3 --seed 5 --controller horizon $FF
# The plan from its own feedforward with ilc's learning (then the chosen form: hz_tune_05_learn
# 0.337 0.211 0.175 0.173 against the plan alone's 0.338 0.337 0.340 0.328, seeds 0-2, 0.5 Hz),
# at ilc's own low-pass per band; its 0.4-0.6 Hz half was stopped unfinished when
# hz_tune_05_sent changed the choice.
run hz_learn_lo  --frequency-hz 0.2 0.3 --cycles 5 --seed 5 --controller horizon $FF --set learn=true
# The chosen form (the plan from the commands sent), over the sweep on seeds 5-7.
run hz_sent_sweep --frequency-hz 0.1 0.2 0.3 0.4 0.5 0.6 --cycles 3 --seed 5 --controller horizon
# Isolating (seeds 0-2, 0.5 Hz): is the regulators' lag what limits the paper's P form? The same
# trials with the lag at 1 ms (plant and controller alike: the lead follows it; the slew stays).
run iso_lag      --frequency-hz 0.5 --cycles 3 --seed 0 --sweep regulator.time_constant_s=0.15,0.001
# The chosen form with ilc's learning (hz_tune_05_sent_learn 0.224 0.182 0.177 0.176, seeds 0-2,
# 0.5 Hz, against ilc's 0.337 0.192 0.166 0.165 in tune_05hz_fc2): at 0.2 and 0.5 Hz on seeds
# 5-7, at ilc's low-pass for each (run after hz_sent_sweep, alone on its 2 workers).
run hz_sent_learn_02 --frequency-hz 0.2 --cycles 5 --seed 5 --controller horizon --set learn=true
run hz_sent_learn_05 --frequency-hz 0.5 --cycles 5 --seed 5 --controller horizon --set learn=true $ILC05
# ilc_sweep_hi ran beside three other runs (load 21-25): 1-3 periods of 6 of its 9 trials
# overran their budget and were vented (the faults in its tracking.json); the same command
# again, alone on its 2 workers.
run ilc_sweep_hi_rerun --frequency-hz 0.4 0.5 0.6 --cycles 5 --seed 5 --controller ilc $ILC05
# The horizon on the mismatched plant (issue 37's aim: muscle force -20 %, E +30 %, 0.2 Hz,
# 10 cycles, seeds 5-7, as ilc_mismatch_rerun and paper_mismatch), at the settings chosen on
# seeds 0-2: the defaults (the plan from the commands sent), then with ilc's learning (its
# default low-pass at 0.2 Hz, as hz_sent_learn_02).
run hz_mismatch       --frequency-hz 0.2 --cycles 10 --seed 5 --controller horizon $MIS
run hz_learn_mismatch --frequency-hz 0.2 --cycles 10 --seed 5 --controller horizon --set learn=true $MIS
# Isolating why the plan from the commands sent beats the plan from its own feedforward (seeds
# 0-2, 0.5 Hz, 3 cycles, as hz_tune_05_sent / hz_tune_05): plan_from hands the plan two things,
# the state it starts from and the last command its effort term prices a change from; each
# switched alone (docs/horizon_plan_from.py, the horizon with its solve handed the other side's;
# shadow=true also solves the plan from the other start, recorded, not sent). In this process
# (--workers 1, where the script's controller is registered), two runs at a time.
X="env PYTHONPATH=. .venv/bin/python docs/horizon_plan_from.py experiment tracking --plant elastica-endclamp --mode p --trials 3 --workers 1"
HI="--frequency-hz 0.5 --cycles 3 --seed 0 --controller horizon-iso --set shadow=true"
run iso_pf_sent      $HI
run iso_pf_ff        $HI --set start=feedforward --set anchor=feedforward
run iso_pf_start_ff  $HI --set start=feedforward
run iso_pf_anchor_ff $HI --set anchor=feedforward
# The start is the cause (iso_pf_start_ff against iso_pf_anchor_ff); how much of it: the plan
# started from x_ff + start_mix (x - x_ff), the feedforward's state moved toward the sent's by
# the fraction start_mix (0: the feedforward's, 1: the sent's), with the commands' diagnostics
# (p_err_rms_kpa, fb_rms_kpa, u0_ff_rms_kpa: docs/horizon_plan_from.py), two at a time.
run iso_pf_mix0   $HI --set start_mix=0
run iso_pf_mix025 $HI --set start_mix=0.25
run iso_pf_mix05  $HI --set start_mix=0.5
run iso_pf_mix1   $HI --set start_mix=1
# Does the start still carry a gain on the mismatched plant (where hz_mismatch is at the paper's
# form)? The two starts there (seeds 0-2, 0.2 Hz, 3 cycles: without learning the error repeats).
HM="--frequency-hz 0.2 --cycles 3 --seed 0 --controller horizon-iso --set shadow=true $MIS"
run iso_pf_mis_sent $HM
run iso_pf_mis_ff   $HM --set start=feedforward --set anchor=feedforward
