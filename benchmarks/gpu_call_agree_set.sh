#!/usr/bin/env bash
# Bounded GPU call (< 600 s): the agreement set (6 mixed demo objects + 4 thin procedural ones, 300
# grasps) once per entry of SETS, same card, then (THROUGHPUT=1) the simulator's throughput at batch
# 65536 with the default config; first (LAPACK=1) the jaxlib CPU-deadlock probe.   carry: ["wheels"]
# MLP_EQUAL=1 (carry also data_cache/grasps_cpu8): meanwhile, on the same card, train the MLP of
# gpu_call_mlp_equal.sh (6,500 steps, for the equal-steps ablation); it ends before the throughput
# stage starts, so only outcome-based stages share the card with it. mlp_params.npz -> $OUT.
# SETS: space-separated runs; each a '+'-joined list of SimConfig overrides for --set.
#   session 11 (default): the mass floor on and off: "min_mass=0.02 min_mass=0"
#   session 10: "contact_midpoint=true+min_mass=0 contact_midpoint=false+min_mass=0" (min_mass came later)
set -u
T0=$(date +%s)
END_DEFAULT=560
. benchmarks/gpu_env.sh
. benchmarks/gpu_stages.sh
gpu_info
if [ "${MLP_EQUAL:-0}" = 1 ]; then
  export XLA_PYTHON_CLIENT_MEM_FRACTION=0.4  # the trainer and the agreement run share the card
  ( BACKBONES=mlp STEPS=6500 stage_train ${TRAIN_S:-200} > $R/stage_train.log 2>&1 ) &
  TRAIN_PID=$!
fi
if [ "${LAPACK:-1}" = 1 ]; then  # does this jaxlib's CPU LAPACK deadlock (hgd_jax.sim.cpu_deadlock)? 2 pinned cores
  el lapack
  timeout 80 python -m benchmarks.lapack_deadlock --cpus 0,1 --batches 64,1024 --timeout 20 --json $R/lapack-deadlock.json; pack
fi
for s in ${SETS:-min_mass=0.02 min_mass=0}; do
  tag=${s//[=+]/-}
  el agree $s
  timeout ${AGREE_S:-200} python -m benchmarks.sim_throughput --skip-throughput --agree-grasps 300 --set ${s//+/ } \
    --out $R/sim-agreement-$tag.json > $R/agree-$tag.log 2>&1; grep -v warp $R/agree-$tag.log | tail -8; pack
done
if [ -n "${TRAIN_PID:-}" ]; then
  el wait-train; wait $TRAIN_PID; cat $R/stage_train.log; unset XLA_PYTHON_CLIENT_MEM_FRACTION; pack
fi
if [ "${THROUGHPUT:-1}" = 1 ]; then
  SIM_S=$(( $(left) - 20 )) SIM_ARGS="--batch-sizes 65536 --skip-grid --agree-grasps 0" stage_sim
fi
el done
