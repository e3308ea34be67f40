#!/usr/bin/env bash
# Bounded GPU call (~150 s): the MLP backbone trained exactly like the shipped one (same data,
# seed, lr, warm-up; the schedule does not depend on --steps) but stopped at the shipped DiT's
# step count, for the sampler ablation at equal steps. Parameters, state and log -> $OUT.
#   carry: ["wheels", "data_cache/grasps_cpu8"]; env: STEPS (default 6500), DATA
set -u
T0=$(date +%s)
. benchmarks/gpu_env.sh
. benchmarks/gpu_stages.sh
gpu_info
el train mlp ${STEPS:-6500} steps
timeout ${TRAIN_S:-240} python -m experiments.train --config paper --backbone mlp --data ${DATA:-data_cache/grasps_cpu8} \
  --steps ${STEPS:-6500} --steps-per-call 250 --lr 3e-4 --no-plot --out /tmp/runs/mlp > $R/train_mlp.log 2>&1
tail -3 $R/train_mlp.log
for f in params.npz state.npz log.csv; do cp /tmp/runs/mlp/$f $OUT/mlp_$f; done
pack
el done
