#!/usr/bin/env bash
# Bounded GPU call for what the first calls left out, most wanted first: the sampler ablation
# with the shipped (or CK) checkpoints on MJX, the 32 objects x 100 grasps latency row, the
# per-step profile, end-to-end latency plain and with command buffers (same call, so the ratio
# is on one card), then simulator throughput at larger batches (SIM=0 skips it).
#   carry: ["wheels"]; env: END_S (default 450), EVAL_S (default 240), SIM_S (default 200), CK (checkpoint folder; default: the shipped ones)
set -u
T0=$(date +%s)
. benchmarks/gpu_env.sh
. benchmarks/gpu_stages.sh
CMDBUF="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1"
left() { echo $(( ${END_S:-450} - ($(date +%s) - T0) )); }
gpu_info
EV=${EVAL_S:-240}; [ $EV -gt $(( $(left) - 10 )) ] && EV=$(( $(left) - 10 ))
[ $EV -gt 30 ] && stage_eval ${CK:-shipped} $EV
save_jax_cache  # the checker's compile, for benchmark_tog in the next call
el latency-objects
[ $(left) -gt 40 ] && timeout 60 python -m benchmarks.latency --model paper --backbone dit --grasps "" --objects 32x100 \
  --out $R/latency-dit-objects.json > $R/latency-objects.log 2>&1; tail -3 $R/latency-objects.log | cut -c1-200; pack
el profile
[ $(left) -gt 70 ] && timeout 70 python -m benchmarks.profile_step --grasps 1,100 --out $R/prof_f32.json > $R/prof.log 2>&1
grep -E "^\||device|Error" $R/prof.log | head -12; pack
el latency-plain  # same-call baseline for the command-buffer ratio (the card may differ from earlier calls)
[ $(left) -gt 100 ] && timeout 45 python -m benchmarks.latency --model paper --backbone dit --grasps 1,100 --objects "" \
  --out $R/latency-dit-plain.json > $R/latency-plain.log 2>&1; tail -4 $R/latency-plain.log | cut -c1-200
el latency-cmdbuf
[ $(left) -gt 55 ] && timeout 55 env XLA_FLAGS="$CMDBUF" python -m benchmarks.latency --model paper --backbone dit --grasps 1,100 --objects "" \
  --out $R/latency-dit-cmdbuf.json > $R/latency-cmdbuf.log 2>&1; tail -5 $R/latency-cmdbuf.log | cut -c1-200; pack
[ "${SIM:-1}" != 0 ] && [ $(left) -gt 60 ] && SIM_S=$(( $(left) - 10 )) stage_sim
el done
