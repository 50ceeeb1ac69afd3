#!/bin/sh
# Waits for the two gain-bound tunings (seeds 0-2), picks the bound by the rule fixed before
# they ended (more converged; a tie: the smaller mean time), then runs the reports on seeds 5-7.
R=docs/results/issue38
while [ ! -f $R/tune_t100_k5e4/summary.md ]; do sleep 10; done
pick() { grep '^converged per seed' $R/$1/summary.md | python3 -c "
import re,sys; t=sys.stdin.read(); n=sum(int(v) for v in re.findall(r': (\d+)', t.split(' of ')[0]))
m=re.search(r'mean time ([0-9.]+)', t); print(n, -float(m.group(1)) if m else -99)"; }
a=$(pick tune_t100_k3e4); b=$(pick tune_t100_k5e4)
best=$(python3 -c "a=tuple(map(float,'$a'.split())); b=tuple(map(float,'$b'.split())); print('3e4' if a>=b else '5e4')")
echo "seeds 0-2: k3e4 -> $a, k5e4 -> $b; chosen gain_lower_bound=$best" | tee $R/chosen.txt
SETTING="--set gain_lower_bound=$best" PYTHON=${PYTHON} sh docs/run_issue38.sh t100_seeds5-7 round_seeds5-7
