#!/usr/bin/env bash
# One GPU call for issue #8: our train step grid, 7B action latency and the torch peer,
# side by side on one card. Each stage runs under its own wall-clock cap so one slow stage
# cannot eat the others; results land in $OUT (JSON lines + logs).
#
#   bash bench/gpu_perf.sh [TRAIN_S] [LATENCY_S] [PEER_S]
set -u
source "$(dirname "$0")/gpu_stage.sh"
TRAIN_S=${1:-270}; LAT_S=${2:-150}; PEER_S=${3:-130}
stage train $((TRAIN_S + 20)) python bench/train_throughput.py --preset=h100 \
  --time_budget_s="$TRAIN_S" --out="$OUT/train.jsonl"
stage latency "$LAT_S" python bench/latency.py --tokenizers=oat --batches=1,8 --iters=10 \
  --out="$OUT/latency.jsonl"
stage peer "$PEER_S" python bench/peer_torch.py --preset=h100 --out="$OUT/peer.jsonl"
# Where the 7B oat step's time goes: the same step with frozen ViTs and projector (forward
# only) against OpenVLA's LoRA on them; run alone: STAGES=frozen_vit bash bench/gpu_perf.sh
if [[ " ${STAGES:-} " == *" frozen_vit "* ]]; then
  FV="python bench/train_throughput.py --isolate=false --time_budget_s=0 --sizes=7b \
    --tokenizers=oat --modes=lora --batches=64 --out=$OUT/train.jsonl"
  stage frozen_vit 240 bash -c "$FV --lora_vision=true && $FV --lora_vision=false"
fi
tail -n 60 "$OUT/stages.log"
