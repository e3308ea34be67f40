#!/usr/bin/env bash
# One bounded GPU call (< 600 s): latency (XLA + fused Pallas) and simulator throughput first
# (they need no training), then train DiT + MLP (paper size, in parallel) on the carried
# dataset for TRAIN_S seconds (0: skip), then the sampler ablation in the time left.
#   carry: ["wheels", "data_cache/grasps_cpu8"]; env: TRAIN_S (default 180), DATA, END_S (585),
#   LATENCY=0 / SIM=0 to skip the latency / simulator stage (already measured on this card),
#   STEPS: the same step count for both backbones (an equal-step comparison; default: time-bound)
set -u
T0=$(date +%s)
. benchmarks/gpu_env.sh
. benchmarks/gpu_stages.sh
gpu_info
[ "${LATENCY:-1}" != 0 ] && stage_latency
[ "${SIM:-1}" != 0 ] && stage_sim
TL=${TRAIN_S:-180}
[ "$TL" -gt 0 ] && stage_train $TL
left=$(( ${END_S:-585} - ($(date +%s) - T0) ))
[ "$TL" -gt 0 ] && [ $left -gt 30 ] && stage_eval $OUT $left
el done
