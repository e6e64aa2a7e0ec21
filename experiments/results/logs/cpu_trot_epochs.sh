#!/bin/bash
# does training longer cost trot's closed loop? The CPU floor runs of seeds 2 and 5 (60 epochs, constant lr: a longer run's first 60 epochs are these) continued to 120 and 200 epochs, each evaluated on the state and with its seed's 60-epoch estimator
PY=.venv/bin/python; export PYTHONUNBUFFERED=1 SENSORLOCO_ROBOT_DATA=$PWD/.robotdata; D=runs/cpu33/trot; W=runs/cpu33e
C="--data $D/data --batch-size 64 --unroll 8 --vector-floor 0.0 --lr-schedule constant --start-window-ms 300 --phase-encoding linear --action-space pd --network policy --input-noise 0.1 --n-hist 10 --hist-pool 1 --start-oversample 1 --orientation-floor 0.25"
date -Is
for s in 2 5; do rm -rf $W/s$s; mkdir -p $W/s$s; cp -r $D/nets${s}_of/policy_pd $W/s$s/policy_pd; done
for E in 120 200; do
  for s in 2 5; do $PY -m learning.cli train $C --seeds $s --epochs $E --out $W/s$s/policy_pd > $W/train_s${s}_$E.log 2>&1 & done
  wait; date -Is
  for s in 2 5; do
    est=$D/nets$s/estimator; [ -d $est ] || est=$D/nets2/estimator
    $PY -m learning.cli evaluate --gait trot --policy $W/s$s/policy_pd --estimator $est --episodes 100 --seconds 10 --points $D/points.npz --no-expert --write --results-dir $W/results/s${s}_ep$E > $W/eval_s${s}_$E.log 2>&1
    date -Is
  done
done
echo DONE
