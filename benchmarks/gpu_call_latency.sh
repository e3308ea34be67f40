#!/usr/bin/env bash
# Last-resort GPU call (~4 min): latency (paper-size models) + simulator throughput/agreement.
set -u
T0=$(date +%s); el() { echo "[$(( $(date +%s) - T0 )) s] $*"; }
. benchmarks/gpu_env.sh
R=/tmp/res; mkdir -p $R
nvidia-smi --query-gpu=name,clocks.sm,clocks.max.sm,power.draw --format=csv > $R/gpu.txt; cat $R/gpu.txt
el latency
timeout 110 python -m benchmarks.latency --model paper --backbone dit --out $R/latency-dit.json > $R/latency-dit.log 2>&1; tail -9 $R/latency-dit.log
timeout 40 python -m benchmarks.latency --model paper --backbone mlp --grasps 1,100 --objects "" --out $R/latency-mlp.json > $R/latency-mlp.log 2>&1; tail -4 $R/latency-mlp.log
tar czf $OUT/results.tgz -C $R .
el sim
timeout 75 python -m benchmarks.sim_throughput --batch-sizes 4096 --grid 100x100 --agree-grasps 300 --agree-chunk 512 --out $R/sim-throughput.json > $R/sim.log 2>&1; tail -8 $R/sim.log
tar czf $OUT/results.tgz -C $R .
el done
