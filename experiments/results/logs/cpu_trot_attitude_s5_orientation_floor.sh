#!/bin/bash
# seed 5: one estimator, PD policies with and without --orientation-floor 0.25, trained side by side
PY=.venv/bin/python; export PYTHONUNBUFFERED=1; D=runs/cpu33/trot
date -Is
C="--data $D/data --batch-size 64 --seeds 5 --unroll 8 --vector-floor 0.0 --lr-schedule constant --start-window-ms 300 --phase-encoding linear --epochs 60 --action-space pd"
$PY -m learning.cli train $C --network estimator --input-noise 0.0 --n-hist 20 --hist-pool 10 --start-oversample 4 --out $D/nets5/estimator > runs/cpu33/train_est_s5.log 2>&1 &
$PY -m learning.cli train $C --network policy --input-noise 0.1 --n-hist 10 --hist-pool 1 --start-oversample 1 --out $D/nets5/policy_pd > runs/cpu33/train_pd_s5.log 2>&1 &
$PY -m learning.cli train $C --network policy --input-noise 0.1 --n-hist 10 --hist-pool 1 --start-oversample 1 --orientation-floor 0.25 --out $D/nets5_of/policy_pd > runs/cpu33/train_pd_s5_of.log 2>&1 &
wait; date -Is
$PY -m learning.cli evaluate --gait trot --policy $D/nets5/policy_pd --estimator $D/nets5/estimator --episodes 100 --seconds 10 --points $D/points.npz --no-expert --write --results-dir experiments/results/cpu_check/trot_attitude_s5
$PY -m learning.cli evaluate --gait trot --policy $D/nets5_of/policy_pd --estimator $D/nets5/estimator --episodes 100 --seconds 10 --points $D/points.npz --no-expert --write --results-dir experiments/results/cpu_check/trot_attitude_s5_orientation_floor
date -Is; echo DONE
