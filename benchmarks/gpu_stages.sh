# Shared stages of the bounded GPU calls (source after benchmarks/gpu_env.sh).
# Each stage writes into $R and refreshes $OUT/results.tgz, so a later timeout loses nothing.
T0=${T0:-$(date +%s)}
el() { echo "[$(( $(date +%s) - T0 )) s] $*"; }
left() { echo $(( ${END_S:-${END_DEFAULT:-560}} - ($(date +%s) - T0) )); }  # seconds to the call's end
R=${R:-/tmp/res}; mkdir -p "$R"
pack() { tar czf "$OUT/results.tgz" -C "$R" .; }
gpu_info() { nvidia-smi --query-gpu=name,clocks.sm,clocks.max.sm,power.draw --format=csv > "$R/gpu.txt"; cat "$R/gpu.txt"; }
stage_latency() {
  el latency
  timeout 110 python -m benchmarks.latency --model paper --backbone dit --out "$R/latency-dit.json" > "$R/latency-dit.log" 2>&1; tail -9 "$R/latency-dit.log"
  timeout 40 python -m benchmarks.latency --model paper --backbone mlp --grasps 1,100 --objects "" --out "$R/latency-mlp.json" > "$R/latency-mlp.log" 2>&1; tail -4 "$R/latency-mlp.log"
  timeout ${PALLAS_S:-60} python -m benchmarks.latency --model paper --backbone dit --kernel pallas --grasps 1,10,100 --objects "" \
    --out "$R/latency-pallas.json" > "$R/latency-pallas.log" 2>&1; tail -6 "$R/latency-pallas.log" | cut -c1-300
  pack
}
CMDBUF="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1"
stage_latency_rows() {  # what issue 2 lacks, each stage only if left() (the caller's seconds to go) allows
  el latency-objects
  [ $(left) -gt 40 ] && timeout 60 python -m benchmarks.latency --model paper --backbone dit --grasps "" --objects 32x100 \
    --out $R/latency-dit-objects.json > $R/latency-objects.log 2>&1; tail -3 $R/latency-objects.log | cut -c1-200; pack
  el profile
  [ $(left) -gt 70 ] && timeout 70 python -m benchmarks.profile_step --grasps 1,100 --out $R/prof_f32.json > $R/prof.log 2>&1
  grep -E "^\||device|Error" $R/prof.log | head -12; pack
  el latency-plain  # same-call baseline for the command-buffer ratio (the card may differ from earlier calls)
  [ $(left) -gt 100 ] && timeout 45 python -m benchmarks.latency --model paper --backbone dit --grasps 1,100 --objects "" \
    --out $R/latency-dit-plain.json > $R/latency-plain.log 2>&1; tail -4 $R/latency-plain.log | cut -c1-200
  el latency-cmdbuf
  [ $(left) -gt 55 ] && timeout 55 env XLA_FLAGS="$CMDBUF" python -m benchmarks.latency --model paper --backbone dit --grasps 1,100 --objects "" \
    --out $R/latency-dit-cmdbuf.json > $R/latency-cmdbuf.log 2>&1; tail -5 $R/latency-cmdbuf.log | cut -c1-200; pack
}
stage_sim() {
  el sim
  # SIM_ARGS: session 6 measured batch 16384, the grid and the agreement on an H100; larger batches are next
  timeout ${SIM_S:-200} python -m benchmarks.sim_throughput ${SIM_ARGS:---batch-sizes 32768 65536 --grid 100x100 --agree-grasps 0} \
    --out "$R/sim-throughput.json" > "$R/sim.log" 2>&1; tail -8 "$R/sim.log"
  pack
}
ckpt_args() {  # $1: "shipped" (load_pretrained's) or a folder with dit_params.npz and mlp_params.npz
  if [ "$1" != shipped ]; then echo "--params $1/dit_params.npz --params-mlp $1/mlp_params.npz"; fi
}
# The MJX checker's compile (tens of seconds for the 32 stacked test objects) is the same program in
# the ablation and the task-oriented benchmark: a persistent cache lets the second process reuse it.
# Only these stages use it, so the latency stages' compile times stay cold-compile times.
# A later call (a fresh machine) can reuse it too: save_jax_cache puts it under $OUT, and a carried
# data_cache/jax_cache.tgz is unpacked first (a different card or JAX version simply misses).
JAX_CACHE="env JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=2"
[ -f data_cache/jax_cache.tgz ] && tar xzf data_cache/jax_cache.tgz -C /tmp && echo "jax cache: $(ls /tmp/jax_cache | wc -l) entries carried"
save_jax_cache() {
  [ -d /tmp/jax_cache ] || return 0
  tar czf /tmp/jax_cache.tgz -C /tmp jax_cache
  [ $(stat -c %s /tmp/jax_cache.tgz) -lt 15000000 ] && cp /tmp/jax_cache.tgz "$OUT/jax_cache.tgz"
  ls -la /tmp/jax_cache.tgz
}
stage_eval() {  # $1: checkpoints (see ckpt_args); $2: timeout (s)
  el eval
  timeout $2 $JAX_CACHE python -m experiments.eval_sampler $(ckpt_args $1) \
    --objects-per-category 1 --grasps 32 --out $R/eval_sampler.json > $R/eval.log 2>&1; tail -6 $R/eval.log
  pack
}
stage_train() {  # $1: seconds of training per backbone (BACKBONES, default both, in parallel; STEPS caps the steps); parameters -> $OUT
  el train $1 s
  for bb in ${BACKBONES:-dit mlp}; do
    XLA_PYTHON_CLIENT_MEM_FRACTION=0.45 timeout $(($1 + 45)) python -m experiments.train --config paper --backbone $bb \
      --data ${DATA:-data_cache/grasps_cpu8} --steps ${STEPS:-200000} --steps-per-call 250 --lr 3e-4 --time-limit $1 \
      --out /tmp/runs/$bb > $R/train_$bb.log 2>&1 &
  done
  wait
  for bb in ${BACKBONES:-dit mlp}; do tail -2 $R/train_$bb.log; cp /tmp/runs/$bb/params.npz $OUT/${bb}_params.npz; cp /tmp/runs/$bb/state.npz $OUT/${bb}_state.npz; cp /tmp/runs/$bb/log.csv $R/${bb}_log.csv; done
  pack
}
