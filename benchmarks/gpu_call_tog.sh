#!/usr/bin/env bash
# Second bounded GPU call (< 600 s): the task-oriented benchmark with the trained
# checkpoints (the shipped ones, or CK=folder carried along) on the carried demo set, then per-step profiles.
# env: SIM=1 (simulator throughput first), EVAL_S (then the sampler ablation, under this timeout),
#   TOG_S, TOG_ARGS, TOG_SIM (reference | mjx), CK, END_S (skip the Pallas and profile stages once this many seconds have passed).
set -u
T0=$(date +%s)
. benchmarks/gpu_env.sh
. benchmarks/gpu_stages.sh
mkdir -p $R/plots
CK=${CK:-shipped}  # or a folder with dit_params.npz and mlp_params.npz (carry it)
[ -n "${SIM:-}" ] && stage_sim
[ -n "${EVAL_S:-}" ] && stage_eval $CK $EVAL_S
el tog
# TOG_SIM: the grasp check; plain MuJoCo on the machine's CPU by default (no union-layout MJX
# compile before the first row, and the same check as the CPU tables); TOG_SIM=mjx for MJX
timeout ${TOG_S:-420} $JAX_CACHE python -m experiments.benchmark_tog $(ckpt_args $CK) \
  --objects-per-category 1 --demos data_cache/demos_test_1 --sim ${TOG_SIM:-reference} ${TOG_ARGS:-} --quiet \
  --out $R/benchmark_tog.json --report $R/benchmark_tog.md --plots $R/plots > $R/tog.log 2>&1; tail -25 $R/tog.log | cut -c1-300
pack
[ $(( $(date +%s) - T0 )) -gt ${END_S:-480} ] && { el done; exit 0; }
el pallas  # fused Pallas DiT forward vs XLA, same card, same call
timeout ${PALLAS_S:-100} python -m benchmarks.latency --model paper --backbone dit --kernel both --grasps 1,10,100 --objects "" \
  --out $R/latency-pallas.json > $R/latency-pallas.log 2>&1; tail -9 $R/latency-pallas.log | cut -c1-300
pack
el profile
timeout 60 python -m benchmarks.profile_step --grasps 1,100 --out $R/prof_f32.json > $R/prof.log 2>&1
timeout 50 env XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1" \
  python -m benchmarks.profile_step --grasps 1,100 --out $R/prof_cmdbuf.json >> $R/prof.log 2>&1
timeout $(( 590 - ($(date +%s) - T0) )) python -m benchmarks.profile_step --grasps 1,100 --dtype bfloat16 --out $R/prof_bf16.json >> $R/prof.log 2>&1
grep -E "^\||device|Error" $R/prof.log | head -20
pack
el done
