#!/usr/bin/env bash
# Shortest useful GPU call (~5 min): latency (paper-size models), simulator throughput +
# agreement, then a short paper-size DiT training on the carried dataset.
set -u
T0=$(date +%s); el() { echo "[$(( $(date +%s) - T0 )) s] $*"; }
. benchmarks/gpu_env.sh
R=/tmp/res; mkdir -p $R
nvidia-smi --query-gpu=name,clocks.sm,clocks.max.sm,power.draw --format=csv > $R/gpu.txt; cat $R/gpu.txt
el latency
timeout 120 python -m benchmarks.latency --model paper --backbone dit --out $R/latency-dit.json > $R/latency-dit.log 2>&1; tail -9 $R/latency-dit.log
timeout 40 python -m benchmarks.latency --model paper --backbone mlp --grasps 1,100 --objects "" --out $R/latency-mlp.json > $R/latency-mlp.log 2>&1; tail -4 $R/latency-mlp.log
tar czf $OUT/results.tgz -C $R .
el sim
timeout 75 python -m benchmarks.sim_throughput --batch-sizes 4096 --grid 100x100 --agree-grasps 300 --agree-chunk 512 --out $R/sim-throughput.json > $R/sim.log 2>&1; tail -8 $R/sim.log
tar czf $OUT/results.tgz -C $R .
el train
timeout $(( ${END_S:-330} - ($(date +%s) - T0) )) python -m experiments.train --config paper --data data_cache/grasps_cpu8 --steps 200000 \
  --steps-per-call 250 --lr 3e-4 --time-limit $(( ${END_S:-330} - 25 - ($(date +%s) - T0) )) --out /tmp/runs/dit > $R/train_dit.log 2>&1
tail -2 $R/train_dit.log; cp /tmp/runs/dit/params.npz $OUT/dit_params.npz; cp /tmp/runs/dit/log.csv $R/dit_log.csv
tar czf $OUT/results.tgz -C $R .
el done
