#!/usr/bin/env bash
# Bounded GPU call (~150 s): the MLP backbone trained exactly like the shipped one (stage_train:
# same data, seed, lr, warm-up; the schedule does not depend on --steps) but stopped at the
# shipped DiT's step count, for the sampler ablation at equal steps. mlp_params.npz, mlp_state.npz -> $OUT.
#   carry: ["wheels", "data_cache/grasps_cpu8"]; env: STEPS (default 6500), TRAIN_S (time cap, default 200), DATA
set -u
T0=$(date +%s)
. benchmarks/gpu_env.sh
. benchmarks/gpu_stages.sh
gpu_info
BACKBONES=mlp STEPS=${STEPS:-6500} stage_train ${TRAIN_S:-200}
el done
