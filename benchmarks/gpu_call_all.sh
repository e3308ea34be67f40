#!/usr/bin/env bash
# One bounded GPU call (< 600 s) for a session that may get only one: latency and simulator
# throughput first (they need no training), then train DiT + MLP (paper size, in parallel)
# on the carried dataset, then the sampler ablation in whatever time is left.
#   carry: ["wheels", "data_cache/grasps_cpu8"]; env: DATA, TRAIN_S (default 200)
set -u
T0=$(date +%s)
. benchmarks/gpu_env.sh
. benchmarks/gpu_stages.sh
gpu_info
stage_latency
stage_sim
DATA=${DATA:-data_cache/grasps_cpu8}
TL=${TRAIN_S:-180}
el train
for bb in dit mlp; do
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.45 timeout $((TL + 45)) python -m experiments.train --config paper --backbone $bb \
    --data $DATA --steps 200000 --steps-per-call 250 --lr 3e-4 --time-limit $TL --out /tmp/runs/$bb > $R/train_$bb.log 2>&1 &
done
wait
for bb in dit mlp; do tail -2 $R/train_$bb.log; cp /tmp/runs/$bb/params.npz $OUT/${bb}_params.npz; cp /tmp/runs/$bb/log.csv $R/${bb}_log.csv; done
pack
left=$(( 585 - ($(date +%s) - T0) ))
[ $left -gt 30 ] && stage_eval $OUT $left
el done
