#!/bin/bash
# trot, the CPU recipe at 60 epochs on the 33-channel dataset: PD with --orientation-floor 0.25 and the estimator, seeds 6 and 7 vmapped, then experiments.seed_spread --cross
PY=.venv/bin/python; export PYTHONUNBUFFERED=1 SENSORLOCO_ROBOT_DATA=$PWD/.robotdata; D=runs/cpu33/trot; W=runs/cpu33s
date -Is
C="--data $D/data --batch-size 64 --seeds 6 7 --unroll 8 --vector-floor 0.0 --lr-schedule constant --start-window-ms 300 --phase-encoding linear --epochs 60 --action-space pd"
$PY -m learning.cli train $C --network estimator --input-noise 0.0 --n-hist 20 --hist-pool 10 --start-oversample 4 --out $W/estimator > $W/train_est.log 2>&1 &
$PY -m learning.cli train $C --network policy --input-noise 0.1 --n-hist 10 --hist-pool 1 --start-oversample 1 --orientation-floor 0.25 --out $W/policy_pd_of > $W/train_pd_of.log 2>&1 &
wait; date -Is
$PY -m experiments.seed_spread --gait trot --policy $W/policy_pd_of --estimator $W/estimator --cross --episodes 100 --seconds 10 --points $D/points.npz --label cpu_60ep_orientation_floor_0.25 --results-dir experiments/results/cpu_check/trot_seed_spread
date -Is; echo DONE
