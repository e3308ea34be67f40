#!/usr/bin/env bash
# GPU call 1: latency benchmark (paper-size models) + per-step profile variants.
set -u
. benchmarks/gpu_env.sh
nvidia-smi --query-gpu=name,clocks.sm,clocks.max.sm,power.draw,temperature.gpu --format=csv
python -m benchmarks.latency --model paper --out $OUT/latency.json > $OUT/latency.log 2>&1; tail -16 $OUT/latency.log
python -m benchmarks.profile_step --grasps 1,100,1000 --out $OUT/prof_f32.json > $OUT/prof.log 2>&1
python -m benchmarks.profile_step --grasps 1,100,1000 --dtype bfloat16 --out $OUT/prof_bf16.json >> $OUT/prof.log 2>&1
XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1" \
  python -m benchmarks.profile_step --grasps 1,100 --out $OUT/prof_cmdbuf.json >> $OUT/prof.log 2>&1
python -m benchmarks.profile_step --grasps 1,100 --unroll 10 --out $OUT/prof_unroll.json >> $OUT/prof.log 2>&1
grep -E "^\||device" $OUT/prof.log; grep -iE "error|Traceback" $OUT/prof.log | head -5
