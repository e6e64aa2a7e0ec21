#!/bin/bash
# (1) issue 3 on an H100 only: trot, jump, bound at 1, 4096, 16384 with the current code;
# (2) issue 6: jump and bound through the pipeline with --recipe tuned (trot ran 2026-12-24
# with the same flags, experiments/results/h200_tuned_trot); nets packed after train;
# timing is left to the 2-core CPU at home
export PYTHONPATH=$SITE SENSORLOCO_ROBOT_DATA=$PWD/.robotdata PYTHONUNBUFFERED=1 MUJOCO_GL=egl XLA_PYTHON_CLIENT_PREALLOCATE=false
W=runs/pipe; mkdir -p $W/results
date -Is; nvidia-smi --query-gpu=name --format=csv,noheader | tee $W/gpu.txt
if grep -q H100 $W/gpu.txt; then
  python3 -m experiments.bench_centroidal --gaits jump trot bound --batches 1 4096 16384 > $W/bench_centroidal.log 2>&1
  cp experiments/results/bench_centroidal.json experiments/results/bench_centroidal.png $W/results/
fi
date -Is; touch $W/BENCH_DONE
F="--recipe tuned --gaits jump bound --gait-procs 2 --group-gaits --batched-eval on --work $W --results $W/results"
python3 -m experiments.reproduce $F --stages collect train > $W/pipe1.log 2>&1
echo "collect+train rc=$?"; date -Is
bash .devjob/pack_nets.sh $W; touch $W/NETS_DONE
python3 -m experiments.reproduce $F --stages evaluate push > $W/pipe2.log 2>&1
echo "evaluate+push rc=$?"; date -Is; touch $W/EVAL_DONE; touch $W/CHAIN_DONE
