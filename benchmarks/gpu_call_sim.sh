#!/usr/bin/env bash
# Bounded GPU call (< 600 s): simulator throughput with the collision prescreen and, in the same
# run, without it (--compare-full: the ratio on one card), at batches up to 65536; then what issue 2
# still lacks as time allows: the 32 objects x 100 grasps latency row, the per-step profile, and
# end-to-end latency plain and with command buffers (same call, so the ratio is on one card).
#   carry: ["wheels"]; env: END_S (default 560), SIM_S (default 300), SIM_ARGS
set -u
T0=$(date +%s)
. benchmarks/gpu_env.sh
. benchmarks/gpu_stages.sh
gpu_info
SIM_S=${SIM_S:-300} SIM_ARGS=${SIM_ARGS:-"--batch-sizes 16384 32768 65536 --grid 100x100 --agree-grasps 0 --compare-full"} stage_sim
stage_latency_rows
el done
