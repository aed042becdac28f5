#!/usr/bin/env bash
# One GPU call of the simulator recipe (configs/sim_best.py): train a variant, then evaluate
# its newest checkpoint at each receding-horizon setting, every stage under its own cap.
#
#   [CONFIG=configs/sim_best.py VARIANT= SEED=0 STEPS=6000 BATCH=64 DEMOS=50] \
#   [EXECUTE="4" ENSEMBLE= EPISODES=10 SUITES=spatial,object,goal,long RUNS=runs] \
#   [TRAIN_S=460 EVAL_S=100 CKPT_EVERY=2000] bash bench/gpu_recipe.sh
#
# EXECUTE lists the actions run per chunk (one eval each); ENSEMBLE=1 adds a temporally
# ensembled eval (every step re-plans). The dataset (DEMOS per task, 128 px) is generated
# by train.py on first use into data/sim<DEMOS>; a rerun resumes training from the newest
# checkpoint. A checkpoint every CKPT_EVERY steps keeps a capped stage's work: the evals
# take the newest complete one. Reports land in $RUNS/<name>/eval/*/report.json and are
# copied to $OUT. On an H200 (2026-12-24) the defaults take about 9 minutes: 2.2 min to
# generate 50 demos per task, 1 min to compile, 25 steps/s (a checkpoint costs about 10 s),
# an eval of 40 tasks x 10 episodes 15 s plus 46 s to compile.
set -u
source "$(dirname "$0")/gpu_stage.sh"
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
CONFIG=${CONFIG:-configs/sim_best.py}; VARIANT=${VARIANT:-}; SEED=${SEED:-0}
STEPS=${STEPS:-6000}; BATCH=${BATCH:-64}; DEMOS=${DEMOS:-50}; RUNS=${RUNS:-runs}
EXECUTE=${EXECUTE:-4}; EPISODES=${EPISODES:-10}; SUITES=${SUITES:-spatial,object,goal,long}
NAME=$(basename "$CONFIG" .py)${VARIANT:+_${VARIANT//,/_}}_s${SEED}
WORK=$RUNS/$NAME
stage train "${TRAIN_S:-460}" python train.py --config="$CONFIG${VARIANT:+:$VARIANT}" \
  --workdir="$WORK" --config.seed="$SEED" --config.train.steps="$STEPS" \
  --config.train.batch_size="$BATCH" --config.train.ckpt_every="${CKPT_EVERY:-2000}" \
  --config.train.tqdm=False --config.train.log_every=500 \
  --config.data.paths="('data/sim$DEMOS',)" --config.data.generate.demos_per_task="$DEMOS" \
  --config.data.generate.batch_size=400 --config.data.generate.videos=False
for k in $EXECUTE; do
  stage "eval_x$k" "${EVAL_S:-100}" python eval.py --checkpoint="$WORK" --suites="$SUITES" \
    --episodes_per_task="$EPISODES" --batch_size=400 --videos_per_task=0 --execute="$k" \
    --progress=0
done
if [ -n "${ENSEMBLE:-}" ]; then
  stage eval_ens "${EVAL_S:-100}" python eval.py --checkpoint="$WORK" --suites="$SUITES" \
    --episodes_per_task="$EPISODES" --batch_size=400 --videos_per_task=0 --execute=1 \
    --temporal_ensemble --progress=0
fi
tar czf "$OUT/$NAME.tgz" --exclude=checkpoints --exclude=tb "$WORK" 2>/dev/null
grep -h "overall\|spatial \|object \|goal \|long " "$OUT/stages.log" | tail -n 40
tail -n 25 "$OUT/stages.log"
