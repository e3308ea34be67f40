#!/usr/bin/env bash
# GPU call 1: latency benchmark (paper-size models), per-step profile variants,
# simulator throughput + MJX/MuJoCo agreement, and a timed small MJX-labelled dataset.
set -u
. benchmarks/gpu_env.sh
nvidia-smi --query-gpu=name,clocks.sm,clocks.max.sm,power.draw,temperature.gpu --format=csv
python -m benchmarks.latency --model paper --out $OUT/latency.json > $OUT/latency.log 2>&1; tail -16 $OUT/latency.log
python -m benchmarks.profile_step --grasps 1,100,1000 --out $OUT/prof_f32.json > $OUT/prof.log 2>&1
python -m benchmarks.profile_step --grasps 1,100,1000 --dtype bfloat16 --out $OUT/prof_bf16.json >> $OUT/prof.log 2>&1
XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1" \
  python -m benchmarks.profile_step --grasps 1,100 --out $OUT/prof_cmdbuf.json >> $OUT/prof.log 2>&1
grep -E "^\||device" $OUT/prof.log; grep -iE "error|Traceback" $OUT/prof.log | head -5
timeout 200 python -m benchmarks.sim_throughput --out $OUT/sim.json > $OUT/sim.log 2>&1; tail -15 $OUT/sim.log
( time timeout 100 python -m experiments.make_dataset --out /tmp/ds --labeller mjx --categories mug,knife,bottle,hammer \
   --objects-per-category 8 --grasps-per-object 500 --objects-per-chunk 32 --workers 12 ) > $OUT/ds.log 2>&1; tail -c 600 $OUT/ds.log
