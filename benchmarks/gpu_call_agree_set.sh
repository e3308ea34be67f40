#!/usr/bin/env bash
# Bounded GPU call (~350 s): the agreement set (6 mixed demo objects + 4 thin procedural ones, 300
# grasps) with MJX's face contacts at the midpoint (SimConfig.contact_midpoint, the default since
# session 10) and, same card, without (the SimConfig before session 10).   carry: ["wheels"]
set -u
T0=$(date +%s)
. benchmarks/gpu_env.sh
. benchmarks/gpu_stages.sh
gpu_info
for mode in true false; do
  el agree contact_midpoint=$mode
  timeout ${AGREE_S:-200} python -m benchmarks.sim_throughput --skip-throughput --agree-grasps 300 --set contact_midpoint=$mode \
    --out $R/sim-agreement-midpoint-$mode.json > $R/agree-$mode.log 2>&1; grep -v warp $R/agree-$mode.log | tail -8; pack
done
el done
