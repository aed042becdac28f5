#!/usr/bin/env bash
# First GPU call of a session: the headline number of each GPU issue, in priority order,
# each stage under its own wall-clock cap so one slow stage cannot eat the rest (#8 train
# throughput 7B + sim_small, 7B latency; #4 simulator throughput + stability; #7 eval).
# bench/gpu_perf.sh (with the torch peer) and bench/gpu_sim.sh hold the fuller grids.
#
#   bash bench/gpu_all.sh            # results (logs + JSON lines) in $OUT
#   STAGES="train7b_oat latency" bash bench/gpu_all.sh     # only these stages
set -u
source "$(dirname "$0")/gpu_stage.sh"
# Unlimited grid budget, one process (--isolate=false): the stage cap is the budget, and a
# killed stage frees the card (rows are written per batch as they finish).
TT="python bench/train_throughput.py --isolate=false --time_budget_s=0 --parallel_compile=6 --cache_dir=/tmp/oat_jax_xla_cache"
stage train7b_oat 110 $TT --sizes=7b --tokenizers=oat --modes=lora --batches=16,32,64 \
  --out="$OUT/train.jsonl"
stage train7b_patches 95 $TT --sizes=7b --tokenizers=patches --modes=lora --batches=16,32 \
  --out="$OUT/train.jsonl"
stage train_small 50 $TT --sizes=sim_small --tokenizers=oat,patches --modes=full \
  --batches=64,256 --out="$OUT/train.jsonl"
stage latency 80 python bench/latency.py --scan_layers --tokenizers=oat,patches --batches=1,64 --iters=10 \
  --out="$OUT/latency.jsonl"
stage sim 45 python bench/sim_throughput.py --batch=1024 --resolution=128 --steps=20 --repeats=2
stage stability 35 python -m oat_jax.sim.env --envs 256 --steps 2000
stage eval 50 python bench/eval_throughput.py --variants= --batches=1024 --max_steps=60
grep -h '"status": "ok"' "$OUT/train.jsonl" | python -c "
import json,sys
for l in sys.stdin:
  r=json.loads(l); print(r['size'],r['tokenizer'],r['mode'],r['batch'],round(r['samples_per_s'],1),'samples/s', 'MFU %.1f%%'%(100*(r['mfu'] or 0)))"
grep -h "ms\|steps/s\|nan_envs\|env_steps" "$OUT/stages.log" | tail -n 30
