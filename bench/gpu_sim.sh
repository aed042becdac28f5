#!/usr/bin/env bash
# One GPU call for issues #4 and #7: simulator throughput, the 256 x 2000 stability run and
# eval env-steps/s of the sim_small policy. Stages run under their own caps; results in $OUT.
#
#   bash bench/gpu_sim.sh
set -u
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
stage() {  # name cap cmd...
  local name=$1 cap=$2; shift 2
  local t0=$SECONDS
  timeout -k 10 "$cap" "$@" > "$OUT/$name.log" 2>&1
  echo "stage $name rc=$? $((SECONDS - t0))s" | tee -a "$OUT/gpu.txt"
}
stage sim1024 100 python bench/sim_throughput.py --batch=1024 --resolution=128,64,224 \
  --steps=20 --repeats=2
stage sim_more 80 python bench/sim_throughput.py --batch=4096,256 --resolution=128 \
  --steps=20 --repeats=2
stage stability 80 python -m oat_jax.sim.env --envs 256 --steps 2000
stage eval_oat 150 python bench/eval_throughput.py --variants= --batches=256,1024,2048 \
  --max_steps=60
stage eval_patches 80 python bench/eval_throughput.py --variants=patches --batches=2048 \
  --max_steps=60
tail -n 5 "$OUT"/*.log
