#!/bin/bash
# (1) issue 3: the jump centroidal benchmark at 4096 and 16384 with its new ADMM settings,
# the old ones beside them (--solver); (2) issue 6: trot alone through the pipeline with its
# PD policy and estimator from 4 seeds chosen by validation; nets packed after select
# SITE: where the device run installed the mujoco and mujoco-mjx wheels; .robotdata: solo_description
export PYTHONPATH=$SITE SENSORLOCO_ROBOT_DATA=$PWD/.robotdata PYTHONUNBUFFERED=1 MUJOCO_GL=egl XLA_PYTHON_CLIENT_PREALLOCATE=false
W=runs/pipe; mkdir -p $W/results
date -Is
python3 -m experiments.bench_centroidal --gaits jump --batches 4096 16384 --solver "rho_scale=(1,0.5,1),relax=1.0" > $W/bench_centroidal.log 2>&1
cp experiments/results/bench_centroidal.json experiments/results/bench_centroidal.png $W/results/; date -Is; touch $W/BENCH_DONE
F="--gaits trot --gait-procs 3 --group-gaits --batched-eval on --input-noise 0.1 --lr-schedule constant --vector-floor 0.0 --orientation-floor 0.25 --n-hist 20 --hist-pool 10 --start-oversample 4 --precise-bn --seeds 4 --seed-networks policy_pd estimator --work $W --results $W/results"
python3 -m experiments.reproduce $F --stages collect train > $W/pipe1.log 2>&1
echo "collect+train rc=$?"; date -Is
bash .devjob/pack_nets.sh $W; touch $W/NETS_DONE
python3 -m experiments.reproduce $F --stages select > $W/pipe1b.log 2>&1
echo "select rc=$?"; date -Is; touch $W/SELECT_DONE
python3 -m experiments.reproduce $F --stages evaluate > $W/pipe2.log 2>&1
echo "evaluate rc=$?"; date -Is; touch $W/EVAL_DONE
python3 -m experiments.reproduce $F --stages push timing > $W/pipe3.log 2>&1
echo "push+timing rc=$?"; date -Is; touch $W/CHAIN_DONE
