#!/bin/bash
# which network carries the H100 trot pair's loss: the H100 (500-epoch run, e250) policy with a CPU 60-epoch estimator, and the reverse
PY=.venv/bin/python; export PYTHONUNBUFFERED=1 SENSORLOCO_ROBOT_DATA=$PWD/.robotdata
date -Is
$PY -m learning.cli evaluate --gait trot --policy runs/h100mid/trot/nets/policy_pd --estimator runs/cpu33/trot/nets5/estimator --episodes 100 --seconds 10 --points runs/cpu33/trot/points.npz --no-expert --no-state --write --results-dir runs/mix/h100pol_cpuest > runs/mix/a.log 2>&1 &
$PY -m learning.cli evaluate --gait trot --policy runs/cpu33/trot/nets5/policy_pd --estimator runs/h100mid/trot/nets/estimator --episodes 100 --seconds 10 --points runs/cpu33/trot/points.npz --no-expert --no-state --write --results-dir runs/mix/cpupol_h100est > runs/mix/b.log 2>&1 &
wait; date -Is; echo DONE
#!/bin/bash
# the H100 pair itself on the CPU points (the mixed pairs' starts)
PY=.venv/bin/python; export PYTHONUNBUFFERED=1 SENSORLOCO_ROBOT_DATA=$PWD/.robotdata
date -Is
$PY -m learning.cli evaluate --gait trot --policy runs/h100mid/trot/nets/policy_pd --estimator runs/h100mid/trot/nets/estimator --episodes 100 --seconds 10 --points runs/cpu33/trot/points.npz --no-expert --no-state --write --results-dir runs/mix/h100pair_cpupoints > runs/mix/c.log 2>&1
date -Is; echo DONE
#!/bin/bash
# seed 2's CPU pair (95.9% with its own estimator): its policy on seeds 3, 4, 5's estimators, its estimator under seeds 3, 4, 5's policies
PY=.venv/bin/python; export PYTHONUNBUFFERED=1 SENSORLOCO_ROBOT_DATA=$PWD/.robotdata; N=runs/cpu33/trot
date -Is
for o in nets nets4 nets5; do
  $PY -m learning.cli evaluate --gait trot --policy $N/nets2/policy_pd --estimator $N/$o/estimator --episodes 100 --seconds 10 --points $N/points.npz --no-expert --no-state --write --results-dir runs/mix/pol2_est_$o > runs/mix/pol2_est_$o.log 2>&1 &
  $PY -m learning.cli evaluate --gait trot --policy $N/$o/policy_pd --estimator $N/nets2/estimator --episodes 100 --seconds 10 --points $N/points.npz --no-expert --no-state --write --results-dir runs/mix/pol_${o}_est2 > runs/mix/pol_${o}_est2.log 2>&1 &
  wait; date -Is
done
echo DONE
