# Sourced by the bench/gpu_*.sh call drivers: $OUT, the card and versions in $OUT/gpu.txt,
# and `stage NAME CAP CMD...`, which runs CMD under a wall-clock cap of CAP seconds (so one
# slow stage cannot eat the call), appends its output to $OUT/stages.log (one file: a GPU
# call brings back at most 8) and its exit code and seconds to $OUT/gpu.txt, the code also
# to $STAGE_RC (empty for a skipped stage). With STAGES="a b" set, only the stages named
# there run.
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
LOG="$OUT/gpu.txt"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$LOG"
python -c "import jax, flax; print('jax', jax.__version__, 'flax', flax.__version__, jax.devices())" \
  | tee -a "$LOG"
stage() {  # name cap cmd...
  local name=$1 cap=$2; shift 2
  STAGE_RC=
  if [ -n "${STAGES:-}" ] && [[ " $STAGES " != *" $name "* ]]; then return; fi
  # timeout 0 would mean no cap: a stage with no time left is skipped
  if [ "$cap" -lt 1 ]; then echo "stage $name skipped (cap ${cap}s)" | tee -a "$LOG"; return; fi
  local t0=$SECONDS
  echo "== $name (cap ${cap}s)" >> "$OUT/stages.log"
  # SIGTERM at the cap, SIGKILL GRACE seconds later: train.py saves a checkpoint on SIGTERM,
  # and a 100M-parameter save with its optimizer state needs more than 10 s
  timeout -k "${GRACE:-30}" "$cap" "$@" >> "$OUT/stages.log" 2>&1
  STAGE_RC=$?
  echo "stage $name rc=$STAGE_RC $((SECONDS - t0))s" | tee -a "$LOG"
}
