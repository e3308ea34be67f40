#!/usr/bin/env bash
# Smallest useful GPU call (~240 s): DiT latency (XLA, all cases; fused Pallas, 1/10/100
# grasps) and MJX throughput (one chunk size, the 100 x 100 grid; no agreement run).
# carry: ["wheels"]
set -u
T0=$(date +%s)
. benchmarks/gpu_env.sh
. benchmarks/gpu_stages.sh
gpu_info
el latency
timeout 100 python -m benchmarks.latency --model paper --backbone dit --out "$R/latency-dit.json" > "$R/latency-dit.log" 2>&1; tail -8 "$R/latency-dit.log"
pack
timeout 50 python -m benchmarks.latency --model paper --backbone dit --kernel pallas --grasps 1,10,100 --objects "" \
  --out "$R/latency-pallas.json" > "$R/latency-pallas.log" 2>&1; tail -6 "$R/latency-pallas.log" | cut -c1-400
pack
el sim
timeout 60 python -m benchmarks.sim_throughput --batch-sizes 4096 --grid 100x100 --agree-grasps 0 --out "$R/sim-throughput.json" > "$R/sim.log" 2>&1; tail -6 "$R/sim.log"
pack
el done
