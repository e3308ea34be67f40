#!/usr/bin/env bash
# Multi-GPU call (issue 7; a kind with several GPUs, NVLink multicast left off):
# data-parallel training and sharded sampling on 1, 2, 4, (8) GPUs -> $OUT/multi-gpu.json.
# carry: ["wheels"]
set -u
. benchmarks/gpu_env.sh
nvidia-smi --query-gpu=name --format=csv
timeout 540 python -m benchmarks.multi_gpu --out $OUT/multi-gpu.json 2>&1 | tail -12
