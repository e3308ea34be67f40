#!/usr/bin/env bash
# Bounded GPU call (< 600 s): simulator throughput with the collision prescreen and, in the same
# run, without it (--compare-full: the ratio on one card), at batches up to 65536; then what issue 2
# still lacks as time allows: the 32 objects x 100 grasps latency row, the per-step profile, and
# end-to-end latency plain and with command buffers (same call, so the ratio is on one card).
#   carry: ["wheels"]; env: END_S (default 560), SIM_S (default 300), SIM_ARGS
set -u
T0=$(date +%s)
. benchmarks/gpu_env.sh
. benchmarks/gpu_stages.sh
CMDBUF="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1"
left() { echo $(( ${END_S:-560} - ($(date +%s) - T0) )); }
gpu_info
SIM_S=${SIM_S:-300} SIM_ARGS=${SIM_ARGS:-"--batch-sizes 16384 32768 65536 --grid 100x100 --agree-grasps 0 --compare-full"} stage_sim
el latency-objects
[ $(left) -gt 40 ] && timeout 60 python -m benchmarks.latency --model paper --backbone dit --grasps "" --objects 32x100 \
  --out $R/latency-dit-objects.json > $R/latency-objects.log 2>&1; tail -3 $R/latency-objects.log | cut -c1-200; pack
el profile
[ $(left) -gt 70 ] && timeout 70 python -m benchmarks.profile_step --grasps 1,100 --out $R/prof_f32.json > $R/prof.log 2>&1
grep -E "^\||device|Error" $R/prof.log | head -12; pack
el latency-plain
[ $(left) -gt 100 ] && timeout 45 python -m benchmarks.latency --model paper --backbone dit --grasps 1,100 --objects "" \
  --out $R/latency-dit-plain.json > $R/latency-plain.log 2>&1; tail -4 $R/latency-plain.log | cut -c1-200
el latency-cmdbuf
[ $(left) -gt 55 ] && timeout 55 env XLA_FLAGS="$CMDBUF" python -m benchmarks.latency --model paper --backbone dit --grasps 1,100 --objects "" \
  --out $R/latency-dit-cmdbuf.json > $R/latency-cmdbuf.log 2>&1; tail -5 $R/latency-cmdbuf.log | cut -c1-200; pack
el done
