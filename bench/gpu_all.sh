#!/usr/bin/env bash
# First GPU call of a session: what the GPU issues still lack, in priority order, each stage
# under its own wall-clock cap so one slow stage cannot eat the rest. Session 28 measured the
# first headline of each (BENCHMARKS.md); left: #8's torch peer, our 7B patches vs oat at equal
# batch on the same card, per-layer 7B latency; #4's 64 / 224 px rows. Caps come from that
# session's cold-machine times (empty compilation cache) and sum to 570 s.
# bench/gpu_perf.sh, bench/gpu_sim.sh and bench/gpu_claims.sh hold the fuller grids.
#
#   bash bench/gpu_all.sh            # results (logs + JSON lines) in $OUT
#   STAGES="peer latency" bash bench/gpu_all.sh     # only these stages
set -u
source "$(dirname "$0")/gpu_stage.sh"
# Unlimited grid budget, one process (--isolate=false): the stage cap is the budget, and a
# killed stage frees the card (rows are written per batch as they finish).
TT="python bench/train_throughput.py --isolate=false --time_budget_s=0 --parallel_compile=6 --cache_dir=/tmp/oat_jax_xla_cache"
# cuDNN attention first (the ViT now pads to a multiple of 8); on a refusal the group
# recompiles with XLA attention, hence the cap.
stage train7b 200 $TT --sizes=7b --tokenizers=oat,patches --modes=lora --batches=16 \
  --out="$OUT/train.jsonl"
stage peer 130 python bench/peer_torch.py --preset=h100 --out="$OUT/peer.jsonl"
# Per-layer policy (the default): ~60 s of compile per (tokenizer, batch) on a 7B.
stage latency 160 python bench/latency.py --tokenizers=oat,patches --batches=1 --iters=10 \
  --out="$OUT/latency.jsonl"
stage sim 80 python bench/sim_throughput.py --batch=1024 --resolution=64,224 --steps=20 --repeats=2
grep -h '"status": "ok"' "$OUT/train.jsonl" 2>/dev/null | python -c "
import json,sys
for l in sys.stdin:
  r=json.loads(l); print(r['size'],r['tokenizer'],r['mode'],r['batch'],round(r['samples_per_s'],1),'samples/s', 'MFU %.1f%%'%(100*(r['mfu'] or 0)))"
grep -h "ms\|steps/s\|samples/s\|env_steps" "$OUT/stages.log" | grep -v cuda_timer | tail -n 30
