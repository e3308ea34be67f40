#!/usr/bin/env bash
# Bounded GPU call (< 600 s): MJX-vs-plain-MuJoCo agreement with MJX's face contacts at the midpoint
# (SimConfig.contact_midpoint, session 10). 1) every grasp of the committed task benchmark
# (experiments/results/benchmark_tog.json, 14 methods x 128 demonstrations, scored there by plain
# MuJoCo) re-simulated by MJX; 2) the simulator at batch 65536 (throughput with the correction) and
# the agreement set (6 mixed demo objects + 4 thin procedural ones, 300 grasps). The same set with the
# correction on and off, same card: gpu_call_agree_set.sh.
#   carry: ["wheels", "data_cache/demos_test_1"]; env: END_S (default 560), RECHECK_S (default 240)
# Session 10 (H200, END_S=450): the 14-method recheck did not finish in 240 s; give it a call of its own.
set -u
T0=$(date +%s)
. benchmarks/gpu_env.sh
. benchmarks/gpu_stages.sh
gpu_info
el recheck
timeout ${RECHECK_S:-240} python -m experiments.recheck_tog experiments/results/benchmark_tog.json --sim mjx \
  --out $R/benchmark_tog_mjx_all.json --report $R/benchmark_tog_mjx_all.md > $R/recheck.log 2>&1
tail -30 $R/recheck.log | cut -c1-200; pack
SIM_S=$(( $(left) - 20 )) SIM_ARGS="--batch-sizes 65536 --skip-grid --agree-grasps 300" stage_sim
el done
