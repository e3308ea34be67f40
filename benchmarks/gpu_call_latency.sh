#!/usr/bin/env bash
# Shortest GPU call (~4 min): latency (paper-size models) + simulator throughput/agreement.
set -u
T0=$(date +%s)
. benchmarks/gpu_env.sh
. benchmarks/gpu_stages.sh
gpu_info
stage_latency
stage_sim
el done
