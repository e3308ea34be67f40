#!/usr/bin/env bash
# One bounded GPU call (< 600 s): train DiT + MLP (paper size, in parallel) on the carried
# dataset, then latency, simulator throughput and the sampler ablation, each under a timeout.
# Small results land in $OUT/results.tgz; the two parameter files next to it.
#   carry: ["wheels", "data_cache/grasps_cpu8"]; env: DATA, TRAIN_S (default 230), SKIP_EVAL
set -u
T0=$(date +%s)
. benchmarks/gpu_env.sh
. benchmarks/gpu_stages.sh
gpu_info
DATA=${DATA:-data_cache/grasps_cpu8}
TL=${TRAIN_S:-230}
el train
for bb in dit mlp; do
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.45 timeout $((TL + 60)) python -m experiments.train --config paper --backbone $bb \
    --data $DATA --steps 200000 --steps-per-call 250 --lr 3e-4 --time-limit $TL --out /tmp/runs/$bb > $R/train_$bb.log 2>&1 &
done
wait
for bb in dit mlp; do tail -2 $R/train_$bb.log; cp /tmp/runs/$bb/params.npz $OUT/${bb}_params.npz; cp /tmp/runs/$bb/log.csv $R/${bb}_log.csv; done
pack
stage_latency
stage_sim
[ -n "${SKIP_EVAL:-}" ] && { el done; exit 0; }
stage_eval $OUT $(( 585 - ($(date +%s) - T0) ))
el done
