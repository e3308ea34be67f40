#!/usr/bin/env bash
# One bounded GPU call (< 600 s): train DiT + MLP (paper size, in parallel) on the carried
# dataset, then latency, simulator throughput and the sampler ablation, each under a timeout.
# Everything small lands in $OUT/results.tgz; the two parameter files next to it.
set -u
T0=$(date +%s); el() { echo "[$(( $(date +%s) - T0 )) s] $*"; }
. benchmarks/gpu_env.sh
R=/tmp/res; mkdir -p $R
nvidia-smi --query-gpu=name,clocks.sm,clocks.max.sm,power.draw --format=csv > $R/gpu.txt; cat $R/gpu.txt
DATA=${DATA:-data_cache/grasps_cpu8}
TL=${TRAIN_S:-230}
el train
for bb in dit mlp; do
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.45 timeout $((TL + 60)) python -m experiments.train --config paper --backbone $bb \
    --data $DATA --steps 200000 --steps-per-call 250 --lr 3e-4 --time-limit $TL --out /tmp/runs/$bb > $R/train_$bb.log 2>&1 &
done
wait
for bb in dit mlp; do tail -2 $R/train_$bb.log; cp /tmp/runs/$bb/params.npz $OUT/${bb}_params.npz; cp /tmp/runs/$bb/log.csv $R/${bb}_log.csv; done
tar czf $OUT/results.tgz -C $R .
el latency
timeout 110 python -m benchmarks.latency --model paper --backbone dit --out $R/latency-dit.json > $R/latency-dit.log 2>&1; tail -9 $R/latency-dit.log
timeout 45 python -m benchmarks.latency --model paper --backbone mlp --grasps 1,100 --objects "" --out $R/latency-mlp.json > $R/latency-mlp.log 2>&1; tail -4 $R/latency-mlp.log
tar czf $OUT/results.tgz -C $R .
el sim
timeout 70 python -m benchmarks.sim_throughput --batch-sizes 4096 --grid 100x100 --agree-grasps 300 --agree-chunk 512 --out $R/sim-throughput.json > $R/sim.log 2>&1; tail -8 $R/sim.log
tar czf $OUT/results.tgz -C $R .
el eval
[ -n "${SKIP_EVAL:-}" ] && { el done; exit 0; }
timeout $(( 585 - ($(date +%s) - T0) )) python -m experiments.eval_sampler --params $OUT/dit_params.npz --params-mlp $OUT/mlp_params.npz \
  --objects-per-category 1 --grasps 32 --out $R/eval_sampler.json > $R/eval.log 2>&1; tail -4 $R/eval.log
tar czf $OUT/results.tgz -C $R .
el done
