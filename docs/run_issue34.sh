#!/bin/sh
# Issue 34's runs (docs/results.md, "Issue 34"), in the order they were run. Settings were
# chosen on seeds 0-2 of the end-clamped rod (docs/results/issue34/tune_*); everything here
# but the "departures" block reports on seeds 5-7 (--seed 5 --trials 3). Every trial is a
# Dask task on 2 workers. Usage: sh docs/run_issue34.sh [NAME ...] (default: all).
set -e
X=".venv/bin/softarm experiment"
R=docs/results/issue34
F6="convergence --pressures-kpa 10 20 30 --trials 3 --duration-s 8 --workers 2"
run() { name=$1; shift
  if [ -n "$ONLY" ] && ! echo " $ONLY " | grep -q " $name "; then return; fi
  echo "== $name: $X $*"; date -u +%H:%M:%S; $X "$@" --out $R/$name > $R/$name.log 2>&1 || true
  date -u +%H:%M:%S; grep '^|' $R/$name/*.md | head -40; }
ONLY="$*"
run chain_fig6          $F6 --seed 5
run chain_fig6_paper    $F6 --seed 5 --no-model-correction
run chain_tracking_p    tracking --frequency-hz 0.1 0.2 0.5 --trials 3 --seed 5 --mode p --workers 2
run chain_tracking_p_nocorr tracking --frequency-hz 0.1 0.2 0.5 --trials 3 --seed 5 --mode p --workers 2 \
                        --no-model-correction
run chain_tracking_pd   tracking --frequency-hz 0.2 --trials 3 --seed 5 --mode pd --workers 2
run ec_fig6             $F6 --seed 5 --plant elastica-endclamp
run centred_fig6        $F6 --seed 5 --plant elastica
run ec_corners          $F6 --seed 5 --plant elastica-endclamp --perturbation 0 \
                        --sweep plant.muscle_force_scale=0.75,1.25 --sweep plant.youngs_modulus_scale=0.7,1.3
run ec_nu3              $F6 --seed 5 --plant elastica-endclamp --sweep plant.air_damping_n_s_m2=0.5393
run ec_tracking_0.2hz   tracking --frequency-hz 0.2 --trials 3 --seed 5 --mode p --workers 2 --plant elastica-endclamp
# The box was at load 17-65 from other sessions' suites (6 wall s per simulated s), so what
# follows was sized down: the departures at 30 kPa (the largest mismatch), the rest at 20 kPa
# or 20/30 kPa, 3 seeds each as the rule asks.
run ec_dep_noclamp      $F6 --pressures-kpa 30 --seed 0 --plant elastica-endclamp --sweep controller.clamp_term=false
run ec_dep_lambda1e-5   $F6 --pressures-kpa 30 --seed 0 --plant elastica-endclamp --sweep controller.regularization=1e-5
run ec_dep_cap1e6       $F6 --pressures-kpa 30 --seed 0 --plant elastica-endclamp --sweep controller.gain_upper_ratio=1e6
run ec_fig6_paper       $F6 --pressures-kpa 20 30 --seed 5 --plant elastica-endclamp --no-model-correction
run ec_nu5_nu10         $F6 --pressures-kpa 20 --seed 5 --plant elastica-endclamp --sweep plant.air_damping_n_s_m2=0.8988,1.7976
run ec_fig6_2hz         convergence --pressures-kpa 20 --trials 3 --duration-s 15 --workers 2 --seed 5 \
                        --plant elastica-endclamp --rate-hz 2
# The next session (the controller told the trial's rate, the stillness test a time): the
# 2 Hz run again, the same with the stillness test in periods (a temporary edit of
# core/model_correction.py still_periods to return (5.0, 10); ec_fig6_2hz_rate_periods), and
# the whole of Fig. 6 at 2 Hz.
run ec_fig6_2hz_rate    convergence --pressures-kpa 20 --trials 3 --duration-s 15 --workers 2 --seed 5 \
                        --plant elastica-endclamp --rate-hz 2
run ec_fig6_2hz_all     convergence --pressures-kpa 10 20 30 --trials 3 --duration-s 15 --workers 2 \
                        --seed 5 --plant elastica-endclamp --rate-hz 2
# The floor on the correction's low-pass (2 periods), chosen on seeds 0-2 with
# `python docs/results/issue34/choose_tau_floor_2hz.py 0 0 2 4`, reported here:
run ec_fig6_2hz_floor2  convergence --pressures-kpa 10 20 30 --trials 3 --duration-s 15 --workers 2 \
                        --seed 5 --plant elastica-endclamp --rate-hz 2
# Not run in issue 34's session (the loaded box's time ran out): the two below.
run centred_tracking_0.2hz tracking --frequency-hz 0.2 --trials 3 --seed 5 --mode p --workers 2 --plant elastica
run ec_tracking_0.2hz_oracle tracking --frequency-hz 0.2 --trials 3 --seed 5 --mode p --workers 2 \
                        --plant elastica-endclamp --oracle-feedforward
