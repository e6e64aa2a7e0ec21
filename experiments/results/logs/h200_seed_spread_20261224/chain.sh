#!/bin/bash
# (1) issue 3's GPU rates with the structured sweep; (2) the seed spread at paper scale,
# 500 epochs, 4 seeds vmapped: trot PD with --orientation-floor 0.25 and jump PD (the
# pipeline's recipes) with their estimators, every pairing evaluated (seed_spread --cross)
export PYTHONPATH=$SITE SENSORLOCO_ROBOT_DATA=$PWD/.robotdata PYTHONUNBUFFERED=1 MUJOCO_GL=egl XLA_PYTHON_CLIENT_PREALLOCATE=false
W=runs/next; mkdir -p $W/results
date -Is
python3 -m experiments.bench_centroidal --gaits jump --batches 4096 > $W/bench_centroidal.log 2>&1
cp experiments/results/bench_centroidal.json $W/results/; echo "bench rc=$?"; date -Is; touch $W/BENCH_DONE
R="python3 -m experiments.reproduce --input-noise 1.0 trot=0.1 --lr-schedule constant jump=cosine --orientation-floor trot=0.25 --n-hist 20 --hist-pool 10 --start-oversample 4 --precise-bn --work $W --results $W/results --stages collect"
$R --gaits trot > $W/collect.log 2>&1 &
sleep 20; $R --gaits jump > $W/collect_jump.log 2>&1 &
wait; echo "collect rc=$?"; date -Is; touch $W/COLLECT_DONE
T="--action-space pd --epochs 500 --batch-size 64 --seeds 0 1 2 3 --unroll 8 --precise-bn"
POL="--network policy $T --n-hist 10 --hist-pool 1 --start-oversample 1 --phase-encoding linear --vector-floor 0.0"
EST="--network estimator $T --n-hist 20 --hist-pool 10 --start-oversample 4 --start-window-ms 300 --phase-encoding linear --input-noise 0.0"
SS="python3 -m experiments.seed_spread --episodes 100 --seconds 10 --results-dir $W/results"
python3 -m learning.cli train --data $W/trot/data $POL --input-noise 0.1 --lr-schedule constant --orientation-floor 0.25 --out $W/trot/s/pd_of > $W/train_trot_pd_of.log 2>&1
python3 -m learning.cli train --data $W/trot/data $EST --lr-schedule constant --out $W/trot/s/est > $W/train_trot_est.log 2>&1
echo "trot train rc=$?"; date -Is
$SS --gait trot --policy $W/trot/s/pd_of --estimator $W/trot/s/est --points $W/trot/points.npz --label pd_orientation_floor_0.25 --cross > $W/ss_trot_pd_of.log 2>&1
echo "trot eval rc=$?"; date -Is; touch $W/TROT_DONE
python3 -m learning.cli train --data $W/jump/data $POL --input-noise 1.0 --lr-schedule cosine --out $W/jump/s/pd > $W/train_jump_pd.log 2>&1
python3 -m learning.cli train --data $W/jump/data $EST --lr-schedule cosine --out $W/jump/s/est > $W/train_jump_est.log 2>&1
echo "jump train rc=$?"; date -Is
$SS --gait jump --policy $W/jump/s/pd --estimator $W/jump/s/est --points $W/jump/points.npz --label pd > $W/ss_jump_pd.log 2>&1
echo "jump eval rc=$?"; date -Is; touch $W/JUMP_DONE
touch $W/CHAIN_DONE
