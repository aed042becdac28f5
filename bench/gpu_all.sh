#!/usr/bin/env bash
# What issue #8 still lacks, each stage under its own wall-clock cap so one slow stage cannot
# eat the rest. Session 33 measured on one H100 (BENCHMARKS.md): 7B LoRA at batches 16-64 with
# cuDNN and a profile (train7b), the torch peer (peer), the frozen-ViT step (frozen_vit),
# latency at batches 1-64 (latency) and unrolled decode (latency_unroll), sim_256's step
# (train_sim256): 412 + 312 s in two chained calls. Session 34: 7B full fine-tuning
# (full7b, 146 s) and the 1B size's full groups (train1b, cut at its 200 s cap before
# the LoRA groups; the cap is now 320 s) in one 355 s call.
#
# A session's plan (chain the calls: a machine is released after 30 s idle):
#   1, 2: STAGES="init claims" bash bench/gpu_claims.sh 540             # issue #9
#   3:    STAGES="latency_profile unrolled7b" bash bench/gpu_all.sh     # the next levers
#   4:    STAGES=train1b_lora bash bench/gpu_all.sh                     # 1B LoRA, ~150 s
# Reruns of session 33's set: STAGES="train7b peer latency" LAT_BATCHES=1,64 LAT_CAP=180
# and STAGES="frozen_vit latency latency_unroll train_sim256" LAT_BATCHES=8,32 LAT_CAP=170.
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
# The 1B size (SigLIP + a 1B Llama) full and LoRA, and 7B full fine-tuning with bf16 master
# weights and remat (the preset's groups; the planner reports what does not fit).
stage train1b 320 $TT --preset=h100 --sizes=1b --out="$OUT/train.jsonl"
# The 1B LoRA groups alone (session 34's train1b ran out before them).
stage train1b_lora 200 $TT --preset=h100 --sizes=1b --modes=lora --out="$OUT/train.jsonl"
stage full7b 220 $TT --preset=h100 --sizes=7b --modes=full --out="$OUT/train.jsonl"
# The oat step with the ViTs and projector frozen (forward only) against LoRA on them.
FV="$TT --sizes=7b --tokenizers=oat --modes=lora --batches=32 --out=$OUT/train.jsonl"
stage frozen_vit 200 bash -c "$FV --lora_vision=false"
# Per-layer policy (the default): ~45-60 s of compile per (tokenizer, batch) on a 7B.
# LAT_BATCHES / LAT_CAP shrink it for a short call.
stage latency "${LAT_CAP:-420}" python bench/latency.py --tokenizers=oat,patches \
  --batches="${LAT_BATCHES:-1,8,64}" --iters=10 \
  --out="$OUT/latency.jsonl" --plot="$OUT/latency_vs_batch.png"
# Where oat's 48.6 ms at batch 1 go (H100, session 33; floor 28.7 ms): kernels of 3 calls.
stage latency_profile 120 python bench/latency.py --tokenizers=oat --batches=1 --iters=10 \
  --profile_calls=3 --out="$OUT/latency_profile.jsonl"
# The 7B oat step without the stacked layers' per-layer copies (session 33: memcpy128, 15 %
# of the step): predicted ~40 ms less of 290 at batch 32, at a longer compile.
stage unrolled7b 330 $TT --sizes=7b --tokenizers=oat --modes=lora --batches=32 --scan=false \
  --profile_steps=2 --out="$OUT/train.jsonl"
# The decode steps unrolled (sessions 28-29's 40.1 / 49.1 ms) against the scan above.
stage latency_unroll 120 python bench/latency.py --tokenizers=oat --batches=1 --iters=10 \
  --unroll_decode --out="$OUT/latency_unroll.jsonl"
grep -h '"status": "ok"' "$OUT/train.jsonl" 2>/dev/null | python -c "
import json,sys
for l in sys.stdin:
  r=json.loads(l); print(r['size'],r['tokenizer'],r['mode'],r['batch'],r['attention'],'lora_vision',r['lora_vision'],round(r['samples_per_s'],1),'samples/s', 'MFU %.1f%%'%(100*(r['mfu'] or 0)))"
grep -h "ms\|samples/s" "$OUT/stages.log" | grep -v cuda_timer | tail -n 30
