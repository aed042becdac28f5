#!/usr/bin/env bash
# What issue #8 still lacks after session 29, each stage under its own wall-clock cap so one
# slow stage cannot eat the rest (caps from session 29's cold-machine times). Session 29
# measured on an H200: 7B LoRA at batch 16 with cuDNN attention (oat 106.1, patches 43.7
# samples/s), the torch peer (28.5-33.1 samples/s, 201 ms per action) and per-layer batch-1
# latency (oat 40.1 ms). Left: the oat batches that fit beyond 16 with cuDNN, all of it on an
# H100 (the issue's card: rerun the peer there too), where the oat step's time goes (frozen
# ViTs), and latency against batch (the paper's appendix figure).
#
# A session's plan (chain the calls: a machine is released after 30 s idle; session 30 got
# none, so it is still next):
#   1, 2: STAGES=claims bash bench/gpu_claims.sh 540   # issue #9: both trainings first
#         (--train_first), then the evals; the second call resumes
#   3:    STAGES="train7b train_sim256 peer frozen_vit" bash bench/gpu_all.sh
#   4:    STAGES="latency latency_unroll" bash bench/gpu_all.sh
# With little budget left: STAGES="train7b16 peer" (H100 rows beside the peer, ~200 s), or
# STEPS=2000 EVERY=2000 STAGES=claims bash bench/gpu_claims.sh 290 (sim_256's two trainings).
# bench/gpu_perf.sh and bench/gpu_sim.sh hold the fuller grids.
set -u
source "$(dirname "$0")/gpu_stage.sh"
# Unlimited grid budget, one process (--isolate=false): the stage cap is the budget, and a
# killed stage frees the card (rows are written per batch as they finish).
TT="python bench/train_throughput.py --isolate=false --time_budget_s=0 --parallel_compile=6 --cache_dir=/tmp/oat_jax_xla_cache"
# Ascending batches per tokenizer, stopping at the first that does not fit (patches: 16 on
# an H200; oat: 64 fitted with XLA attention on an H200).
# --profile_steps: each row also says where the device time went (bench/trace_summary.py).
stage train7b 260 $TT --sizes=7b --tokenizers=oat,patches --modes=lora --batches=16,32,64 \
  --profile_steps=2 --out="$OUT/train.jsonl"
# The batch-16 pair alone (session 29's H200 rows), for a short call on another card.
stage train7b16 120 $TT --sizes=7b --tokenizers=oat,patches --modes=lora --batches=16 \
  --out="$OUT/train.jsonl"
# configs/sim_256.py's step (the #9 claims model: 256 vs 16 tokens, 4.47x fewer FLOPs for oat).
stage train_sim256 120 $TT --sizes=sim_256 --tokenizers=oat,patches --modes=full \
  --batches=64,256 --out="$OUT/train.jsonl"
stage peer 130 python bench/peer_torch.py --preset=h100 --out="$OUT/peer.jsonl"
# The oat step with the ViTs and projector frozen (forward only) against LoRA on them.
FV="$TT --sizes=7b --tokenizers=oat --modes=lora --batches=32 --out=$OUT/train.jsonl"
stage frozen_vit 200 bash -c "$FV --lora_vision=false"
# Per-layer policy (the default): ~45-60 s of compile per (tokenizer, batch) on a 7B.
stage latency 420 python bench/latency.py --tokenizers=oat,patches --batches=1,8,64 --iters=10 \
  --out="$OUT/latency.jsonl" --plot="$OUT/latency_vs_batch.png"
# The decode steps unrolled (sessions 28-29's 40.1 / 49.1 ms) against the scan above.
stage latency_unroll 120 python bench/latency.py --tokenizers=oat --batches=1 --iters=10 \
  --unroll_decode --out="$OUT/latency_unroll.jsonl"
grep -h '"status": "ok"' "$OUT/train.jsonl" 2>/dev/null | python -c "
import json,sys
for l in sys.stdin:
  r=json.loads(l); print(r['size'],r['tokenizer'],r['mode'],r['batch'],r['attention'],'lora_vision',r['lora_vision'],round(r['samples_per_s'],1),'samples/s', 'MFU %.1f%%'%(100*(r['mfu'] or 0)))"
grep -h "ms\|samples/s" "$OUT/stages.log" | grep -v cuda_timer | tail -n 30
