#!/usr/bin/env bash
# Bounded GPU call for a nearly spent device budget: latency (XLA + fused Pallas) and
# simulator throughput first, then - only if END_S leaves time - a short training of both
# paper-size backbones (parameters to $OUT). carry: ["wheels", "data_cache/grasps_cpu8"]
set -u
T0=$(date +%s)
END=${END_S:-420}
. benchmarks/gpu_env.sh
. benchmarks/gpu_stages.sh
gpu_info
stage_latency
stage_sim
TL=$(( END - ($(date +%s) - T0) - 50 ))
if [ $TL -gt 60 ]; then
  el train $TL s
  for bb in dit mlp; do
    XLA_PYTHON_CLIENT_MEM_FRACTION=0.45 timeout $((TL + 40)) python -m experiments.train --config paper --backbone $bb \
      --data data_cache/grasps_cpu8 --steps 200000 --steps-per-call 250 --lr 3e-4 --time-limit $TL --out /tmp/runs/$bb > $R/train_$bb.log 2>&1 &
  done
  wait
  for bb in dit mlp; do tail -2 $R/train_$bb.log; cp /tmp/runs/$bb/params.npz $OUT/${bb}_params.npz; cp /tmp/runs/$bb/log.csv $R/${bb}_log.csv; done
  pack
fi
el done
