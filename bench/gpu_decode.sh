#!/usr/bin/env bash
# GPU calls of the 7B's action latency: the autoregressive policy (bf16 and int8 weights)
# and the parallel-decoding heads (one forward pass per chunk of K actions), oat and patches,
# side by side on one card, random weights. Each stage runs under its own wall-clock cap and
# all of them under BUDGET seconds (default 560: a call ends within 10 minutes); rows land in
# $OUT/latency_*.jsonl as they finish, the markdown table of all of them is printed last. A
# stage costs 20 s of random weights per (head, K), about a minute of compile and then its
# timed calls (H200, 2026-12-24), so the latency rows take two calls:
#   bash bench/gpu_decode.sh             the goals' rows: STAGES=$FIRST
#   STAGES="$SECOND" bash bench/gpu_decode.sh   the rest (the names below)
# STAGES="a b" runs only those:
#   bandwidth     the device's read bandwidth (what every row's memory floor divides by)
#   ar_oat        oat, 7 greedy tokens, bf16 then int8 weights (XLA's matmul, int8-gemv's
#                 multiply-reduce, then w8a8's int8 x int8 matmul), batch 1, each traced for
#                 2 more calls: the rows' 'profile' says where the device time goes
#   l1_oat        oat, the L1-regression head, K = 8, batches 1, 64
#   l1_oat_step   l1_oat with one query position per timestep (--action_positions=per_step),
#                 bf16 and w8a8, batch 1 traced for 2 more calls
#   par_oat       oat, parallel head, K = 8, batches 1, 8, 64
#   ar_oat64      ar_oat at batch 64: int8's token agreement with bf16 over 448 tokens
#   par_patches   patches (256 visual tokens), parallel head, K = 8, batches 1, 8, 64
#   ar_patches    patches, 7 greedy tokens, bf16, batches 1, 64
#   par_oat_k1    oat, parallel head, K = 1, batches 1, 64
#   ar_oat_apart  ar_oat's bf16 row with q/k/v and gate/up apart (the policy fuses them)
# The training A/B, not run by default, a call of its own (STAGES="train_scan train_unrolled"
# BUDGET=560; the peers: STAGES="peer16 peer256" BUDGET=300):
#   train_scan, train_unrolled   the 7B oat LoRA step at batch 32, the stacked layers (the
#                 default) against the unrolled stack (no per-layer weight copies: the
#                 scanned step's 15 % memcpy), same process flags otherwise; unrolled ran
#                 1.31x the scanned on an H100 (BENCHMARKS.md) in 18.7 GB less
#   train_unrolled_big       the unrolled oat step at batches 48 and 64, the room it frees
#   train_unrolled_patches   the unrolled patch baseline at batch 16 (oat / patches at equal
#                 batch beside train_unrolled)
#   peer16, peer256              the PyTorch peer given Oat's 16 visual tokens / all 256
#
#   [STAGES=...] [BUDGET=560] bash bench/gpu_decode.sh
# LAT_ARGS / TT_ARGS / PEER_ARGS are appended to every latency / train / peer command (they
# win): the CPU smoke of every stage at tiny sizes is
#   LAT_ARGS="--llm=llama-tiny-test --vision=vit-tiny-test --image_size=64 --batches=1,2 \
#     --iters=1 --parallel_compile=1" TT_ARGS="--sizes=tiny --batches=2 --dtype=float32 \
#     --iters=1 --window=1 --fast_compile=true" PEER_ARGS="--preset=cpu-smoke --no_peft \
#     --batches=2" BW_BYTES=$((64 << 20)) STAGES="..." OUT=/tmp/smoke bash bench/gpu_decode.sh
set -u
FIRST="bandwidth ar_oat l1_oat l1_oat_step par_oat ar_oat64"
SECOND="bandwidth par_patches ar_patches par_oat_k1 ar_oat_apart"
STAGES=${STAGES:-$FIRST}
BUDGET=${BUDGET:-560}
source "$(dirname "$0")/gpu_stage.sh"
# A stage's cap, cut to what is left of the budget (0: skipped by `stage`).
cap() { local left=$((BUDGET - SECONDS)); echo $(($1 < left ? $1 : left)); }
LAT="python -m bench.latency --iters=10 --parallel_compile=6"

BW_BYTES=${BW_BYTES:-$((4 << 30))}
stage bandwidth "$(cap 40)" python -c "
from bench.latency import read_bandwidth
print(f'read bandwidth {read_bandwidth($BW_BYTES) / 1e12:.3f} TB/s')"
# In priority order: a stage that would start past the budget is skipped.
# Batch-1 goals: bf16 <= 40 ms (floor 38.4 ms at 2.40 TB/s), int8 <= 25 ms (floor 19.6).
stage ar_oat "$(cap 210)" $LAT --tokenizers=oat --action_head=tokens \
  --quantize=none,int8,int8-gemv,w8a8 \
  --batches=1 --profile_calls=2 --profile_dir=/tmp/trace_ar_oat \
  --out="$OUT/latency_ar.jsonl" ${LAT_ARGS:-}
# The l1 head (OFT's: K x 7 query positions), K = 8.
stage l1_oat "$(cap 110)" $LAT --tokenizers=oat --action_head=l1 --action_chunk=8 \
  --batches=1,64 --out="$OUT/latency_l1.jsonl" ${LAT_ARGS:-}
# The l1 head with one query per timestep (K positions, not K x 7): the LLM's rows per
# sample fall from about 100 to about 50, what batch 64's compute-bound rate scales with.
# w8a8 beside bf16: the chunk's one LLM pass covers about 56 rows (prompt, visual tokens,
# queries), past int8-gemv's 8-row multiply-reduce, so an int8 x int8 matmul is what halves
# the weight bytes it reads. The trace says where batch 1's time over its floor goes.
stage l1_oat_step "$(cap 150)" $LAT --tokenizers=oat --action_head=l1 --action_chunk=8 \
  --action_positions=per_step --quantize=none,w8a8 --batches=1,64 \
  --profile_calls=2 --profile_dir=/tmp/trace_l1_step --out="$OUT/latency_l1.jsonl" ${LAT_ARGS:-}
# Goals: one chunk of 8 at batch 1 <= 15 ms (floor 6.0 ms), >= 5,000 actions/s at batch 64.
stage par_oat "$(cap 170)" $LAT --tokenizers=oat --action_head=parallel --action_chunk=8 \
  --batches=1,8,64 --out="$OUT/latency_par.jsonl" ${LAT_ARGS:-}
# int8's token agreement over a held-out batch of 64 (448 tokens), and AR actions/s there.
stage ar_oat64 "$(cap 150)" $LAT --tokenizers=oat --action_head=tokens --quantize=none,int8 \
  --batches=64 --out="$OUT/latency_ar.jsonl" ${LAT_ARGS:-}
stage par_patches "$(cap 150)" $LAT --tokenizers=patches --action_head=parallel \
  --action_chunk=8 --batches=1,8,64 --out="$OUT/latency_par.jsonl" ${LAT_ARGS:-}
stage ar_patches "$(cap 130)" $LAT --tokenizers=patches --action_head=tokens --batches=1,64 \
  --out="$OUT/latency_ar.jsonl" ${LAT_ARGS:-}
stage par_oat_k1 "$(cap 120)" $LAT --tokenizers=oat --action_head=parallel --action_chunk=1 \
  --batches=1,64 --out="$OUT/latency_par.jsonl" ${LAT_ARGS:-}
# The A/B of the policy's fused q/k/v and gate/up (ar_oat's bf16 row) against them apart.
stage ar_oat_apart "$(cap 110)" $LAT --tokenizers=oat --action_head=tokens --batches=1 \
  --fuse_projections=false --out="$OUT/latency_ar.jsonl" ${LAT_ARGS:-}

# The training A/B (and the peer beside it), for a call of its own.
TT="python -m bench.train_throughput --isolate=false --time_budget_s=0 --parallel_compile=6"
# One 7B LoRA stage: name, cap, then what sets it apart (TT_ARGS last: they win).
lora_stage() {
  local name=$1 c=$2; shift 2
  stage "$name" "$(cap "$c")" $TT --sizes=7b --modes=lora "$@" --out="$OUT/train_ab.jsonl" \
    ${TT_ARGS:-}
}
lora_stage train_scan 200 --tokenizers=oat --batches=32
lora_stage train_unrolled 330 --tokenizers=oat --batches=32 --scan=false
lora_stage train_unrolled_big 420 --tokenizers=oat --batches=48,64 --scan=false
lora_stage train_unrolled_patches 330 --tokenizers=patches --batches=16 --scan=false
stage peer16 "$(cap 150)" python -m bench.peer_torch --preset=h100 --visual_tokens=16 \
  --batches=32,48,64 --out="$OUT/peer.jsonl" ${PEER_ARGS:-}
stage peer256 "$(cap 130)" python -m bench.peer_torch --preset=h100 --out="$OUT/peer.jsonl" \
  ${PEER_ARGS:-}

grep -h "read bandwidth\|tokens equal to bf16" "$OUT/stages.log" 2>/dev/null
python - "$OUT" <<'EOF'
import glob, sys
from bench import common, latency
rows = [r for p in sorted(glob.glob(f"{sys.argv[1]}/latency_*.jsonl")) for r in common.read_rows(p)]
heads = ["tokens", "parallel", "l1", "flow"]
rows.sort(key=lambda r: (r["tokenizer"] != "oat", heads.index(r["action_head"]), r["chunk"],
                         r["quantize"], r["batch"], not r["fused"]))
if rows:
    print(f"\n{rows[0]['card']}, {rows[0]['date']}, bash bench/gpu_decode.sh "
          f"(each row's command in its 'command' field)\n{latency.table(rows)}")
for r in common.read_rows(f"{sys.argv[1]}/train_ab.jsonl"):
    print(r.get("size"), r.get("tokenizer"), r.get("batch"), "scan" if r.get("scan") else
          "unrolled", r.get("status"), common.fmt(r.get("samples_per_s"), ".1f"), "samples/s")
for r in common.read_rows(f"{sys.argv[1]}/peer.jsonl"):
    print("peer", r.get("what"), r.get("visual_tokens"), "visual tokens, batch", r.get("batch"),
          r.get("status"), common.fmt(r.get("samples_per_s"), ".1f"), "samples/s",
          common.fmt(r.get("latency_ms"), ".1f"), "ms")
EOF
