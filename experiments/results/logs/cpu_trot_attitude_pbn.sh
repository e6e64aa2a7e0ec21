#!/bin/bash
# does --precise-bn (the H100 run had it on) cost trot's CPU-recipe PD + estimator pairs?
set -e
PY=.venv/bin/python
export PYTHONUNBUFFERED=1
for pair in nets:s3 nets2:s2 nets4:s4; do
  d=${pair%%:*}; s=${pair##*:}
  date -Is
  rm -rf runs/cpu33/trot/${d}_pbn; mkdir -p runs/cpu33/trot/${d}_pbn
  $PY -m learning.cli precise-bn --run runs/cpu33/trot/$d/policy_pd --data runs/cpu33/trot/data --out runs/cpu33/trot/${d}_pbn/policy_pd
  $PY -m learning.cli precise-bn --run runs/cpu33/trot/$d/estimator --data runs/cpu33/trot/data --out runs/cpu33/trot/${d}_pbn/estimator
  $PY -m learning.cli evaluate --gait trot --policy runs/cpu33/trot/${d}_pbn/policy_pd --estimator runs/cpu33/trot/${d}_pbn/estimator --episodes 100 --seconds 10 --points runs/cpu33/trot/points.npz --no-expert --write --results-dir runs/cpu33/results/pd_est_pbn_$s
done
date -Is; echo DONE
