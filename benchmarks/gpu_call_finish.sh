#!/usr/bin/env bash
# Bounded GPU call for what the first calls left out, most wanted first: the sampler ablation
# with the shipped (or CK) checkpoints on MJX, the 32 objects x 100 grasps latency row, the
# per-step profile, end-to-end latency plain and with command buffers (same call, so the ratio
# is on one card), then simulator throughput at larger batches (SIM=0 skips it).
#   carry: ["wheels"]; env: END_S (default 450), EVAL_S (default 240), SIM_S (default 200), CK (checkpoint folder; default: the shipped ones)
set -u
T0=$(date +%s)
END_DEFAULT=450
. benchmarks/gpu_env.sh
. benchmarks/gpu_stages.sh
gpu_info
EV=${EVAL_S:-240}; [ $EV -gt $(( $(left) - 10 )) ] && EV=$(( $(left) - 10 ))
[ $EV -gt 30 ] && stage_eval ${CK:-shipped} $EV
save_jax_cache  # the checker's compile, for benchmark_tog in the next call
stage_latency_rows
[ "${SIM:-1}" != 0 ] && [ $(left) -gt 60 ] && SIM_S=$(( $(left) - 10 )) stage_sim
el done
