#!/bin/bash
# issue 3 (2026-12-24, one NVIDIA H100, code of 02c9e31): the jump's centroidal ADMM at batch
# 4096, its default (rho_scale (3, 0.2, 2), relax 1.4) beside the candidate (relax 1.0), one
# run. mujoco and mujoco-mjx 3.17.0 installed from wheels on PYTHONPATH beforehand.
export SENSORLOCO_ROBOT_DATA=$PWD/.robotdata PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
nvidia-smi --query-gpu=name --format=csv,noheader; date -Is
python3 -m experiments.bench_centroidal --gaits jump --batches 4096 --solver "rho_scale=(3,0.2,2),relax=1.0" 2>&1 | tee bench_4096.log
date -Is
