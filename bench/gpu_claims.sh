#!/usr/bin/env bash
# GPU calls for issue #9: patches vs oat through experiments/sim_claims.py (shared four-suite
# dataset generated first), then short object-model / gripper-detector runs on the same
# dataset scored on held-out episodes by oat_jax.annotator_eval, and oat trained and
# evaluated on those helpers' outputs (stages annotate, learned). Every stage has its own
# cap; small files come back as one tarball ($OUT/claims.tgz). No mp4s: the GPU image has no
# imageio-ffmpeg.
#
# CONFIG: configs/sim_256.py (default: the paper's 256 vs 16 tokens, an LLM-dominated step,
# helpers on its 16x16 grid) or configs/sim_small.py (64 vs 16 tokens, ViT-S/16, 8x8 grid;
# session 29's first run). Session 29 (H100, sim_small): dataset 81 s; per run ~45 s of start
# + compile, then training (oat 870, patches 1,519 samples/s at batch 64 with the old
# loader), evals ~80 s of compile + ~11 s per checkpoint. Two chained calls of
# `STAGES="init claims" bash bench/gpu_claims.sh 540` train and evaluate both at 6000 steps: both
# trainings first (--train_first), the second call resumes. Since session 30 the sim configs
# crop and make the oracle masks in the train step (data.device_transforms): the loader's
# cost per oat sample about halves. Session 33 (H100, sim_256): dataset 65 s; oat trained
# at 2,559 samples/s (input wait 9 %), after a 3 min 43 s compile of its random init that
# used the call (since fixed: `StateFactory.init`'s threefry kernel; stage init measures it).
# Session 35 (H100, sim_256): `STAGES=claims ... 520` then `... 560` trained and evaluated
# both at 6000 steps: dataset 75 s; oat 251 s of training process (init 7.9 s, compile
# 34 s), patches 2000 steps in the first call and the rest (277 s) in the second; evals 106
# and 138 s. Seeds 1-2 of oat: `VARIANTS=oat SEEDS=1 STAGES=claims ... 410`, ~295 s each on
# the warm machine. A baseline seed needs ~550 s (its training ~410 s, eval ~140 s); seeds 1
# and 2 with the dataset ~1,260 s. Session 36 (fresh H100) ran them: `VARIANTS=oat SEEDS=0
# ... 480` (dataset 63 s, oat 233 s, evals 104 s: 414 s), `VARIANTS=patches SEEDS=1 ... 560`
# (537 s), `VARIANTS=patches SEEDS=1,2 ... 550` (529 s) and `... 200` (92 s): 1,620 s of
# the 1,800. Keep each record afterwards: extract claims.tgz into runs/, then
# `python experiments/report.py --results=runs/claims_sim_256 --keep=docs/results/records/NAME`
# (runs/ does not reach the next checkout; docs/results/records/ does).
# Session 37 (one H200) ran the ablations, one seed each, evaluated at step 6000 only:
# `EVERY=6000 VARIANTS=single,objects_only,attnpool,grid5,slots15 STAGES=claims ... 545`,
# `... 550`, `... 575` (dataset 106 s; trainings 208-380 s, evals 55-84 s each), grid5 in a
# fourth call with its own --out; 1,725 s. slots15 is left: `EVERY=6000 VARIANTS=slots15
# STAGES=claims ... 560` (~400 s with the dataset) fits beside the helper stages below.
# Session 39 (one H100) ran the pipeline, oat on the helpers' outputs: `CALL_S=500
# STAGES="data objects gripper annotate" bash bench/gpu_claims.sh` (304 s: data 66 s,
# objects 53 s at 97 steps/s, gripper 1500 steps at 23.5 steps/s in 120 s, killed by its
# then-120 s cap while exiting after its last checkpoint, annotate 61,223 frames in 59 s),
# then `CALL_S=540 EVERY=6000 STAGES="learned heldout annot"` (472 s: heldout 52 s, annot
# 22 s). learned trained oat to step 6000 at 1,486 samples/s (the oracle-label run: 2,418
# on an H100 in session 36) in 379 s of its 400 s budget, which left nothing for the eval.
# Session 40 (one H200, no failed start) ran the rest in six chained calls, 1,559 s held:
# `CALL_S=540 STAGES="data objects gripper annotate heldout annot" bash bench/gpu_claims.sh`
# (249 s), `EVERY=6000 STAGES=learned bash bench/gpu_claims.sh` (247 s: training 179 s at
# 2,988 samples/s, eval 60 s), then one run per call with its own RUNS (sim_claims.py
# refuses a run with another eval_every in an existing --out): `EVERY=6000 VARIANTS=slots15
# RUNS=runs/abl STAGES=claims ... 480` (224 s), the same with `VARIANTS=oat RUNS=runs/oracle
# ... 255` (226 s), `VARIANTS=attnpool SEEDS=1 RUNS=runs/abl1 ... 290` and `VARIANTS=
# objects_only SEEDS=1 RUNS=runs/abl1o ... 290` (~238 s each), and `python
# bench/train_throughput.py --sizes=sim_256 --tokenizers=oat,objects,single,oat_attnpool,patches
# --modes=full --batches=64 --time_budget_s=130` (56 s).
# Session 41 (one H200, after 3 failed starts and 2 machines taken back mid-call):
# `EVERY=6000 VARIANTS=batch3x RUNS=runs/b3 STAGES=claims ... 470` (dataset 81 s, init
# 6.4 s, compile 34.7 s, 5,850 steps in 309 s at 3,648 samples/s, then the deadline; no
# checkpoint then: since fixed, a stopped train.py now checkpoints its step).
# Session 42 (one H100, no failed start): `EVERY=2000 VARIANTS=batch3x RUNS=runs/b3
# STAGES=claims ... 560` (dataset 77 s, training 452 s at 3,171 samples/s; eval skipped by
# the budget), the same with `... 400` (evals 122 s), `EVERY=6000 VARIANTS=single SEEDS=1
# RUNS=runs/abl_single ... 420` then `... 200` (training 313 s, eval 72 s), `EVERY=6000
# VARIANTS=slots15 SEEDS=1 RUNS=runs/abl_slots ... 560` (295 s): 1,418 s held.
# Left: seed 1 of batch3x and grid5, each ~400 s with its eval on a warm machine.
#
#   [CONFIG=configs/sim_256.py STEPS=6000 EVERY=2000 VARIANTS=oat,patches SEEDS=0] \
#   [DATA_DIR=data/sim20 DEMOS=20 SUITES=spatial,object,goal,long EPISODES=5 WARMUP=] \
#   [RUNS=runs] [ANNOTATE_S=200 LEARNED_S=540 (those stages' caps) CALL_S=] \
#     bash bench/gpu_claims.sh [CLAIMS_S] [HELPER_STEPS]
set -u
source "$(dirname "$0")/gpu_stage.sh"
CLAIMS_S=${1:-360}; HSTEPS=${2:-1500}; STEPS=${STEPS:-6000}; EVERY=${EVERY:-2000}
CONFIG=${CONFIG:-configs/sim_256.py}; NAME=$(basename "$CONFIG" .py)
case "$NAME" in  # the helpers' grid must be the VLA's (image_size / patch_size)
  sim_256) GRID=16; OBJECTS=configs/objects_sim.py:grid16 ;;
  sim_small) GRID=8; OBJECTS=configs/objects_sim.py ;;
  *) echo "gpu_claims.sh: no helper grid known for $CONFIG" >&2; exit 2 ;;
esac
export JAX_COMPILATION_CACHE_DIR=/tmp/jaxcache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1
DATA_DIR=${DATA_DIR:-data/sim20}; DATA="('$DATA_DIR',)"; DEMOS=${DEMOS:-20}
SUITES=${SUITES:-spatial,object,goal,long}; EPISODES=${EPISODES:-5}
# RUNS, and the held-out episodes beside DATA_DIR: a dry run's outputs stay apart from a real one's
RUNS=${RUNS:-runs}; HELDOUT=${DATA_DIR}_heldout128
# WARMUP: a shorter LR warmup for runs shorter than the configs' (a CPU dry run of the stages)
HWARM=${WARMUP:-200}; WARM=${WARMUP:+--set train.warmup=$WARMUP}
VARIANTS=${VARIANTS:-oat,patches}; SEEDS=${SEEDS:-0}
EVAL="--steps=$STEPS --eval_every=$EVERY --episodes_per_task=$EPISODES \
  --suites=$SUITES --eval_batch_size=200"
# train.py's random init per threefry lowering (bench/init_compile.py): session 33's
# sim_256 init compiled for 3 min 43 s with XLA's inlined hash; the kernel is now automatic.
stage init 200 python bench/init_compile.py --config=configs/sim_small.py \
  --lowerings=kernel,default --out="$OUT/init.jsonl"
CLAIMS="experiments/sim_claims.py --config=$CONFIG --variants=$VARIANTS --seeds=$SEEDS $EVAL
  --out=$RUNS/claims_$NAME $WARM --set data.paths=$DATA --set data.generate.demos_per_task=$DEMOS
  --set data.generate.batch_size=400 --set data.generate.videos=False"
# data: only the shared dataset (claims makes it too), for a call of helper stages alone
stage data 240 python $CLAIMS --dataset_only
stage claims $((CLAIMS_S + 15)) python $CLAIMS --time_budget_s="$CLAIMS_S" --allow_partial \
  --train_first
# CALL_S (the call's limit): the caps of the stages after the helpers' trainings shrink to
# what is left of it (less 30 s for the tarball); annotate and learned resume when rerun
left() {  # cap
  local c=$1 rest=$(( ${CALL_S:-0} - SECONDS - 30 ))
  [ -n "${CALL_S:-}" ] && [ "$rest" -lt "$c" ] && c=$rest
  echo "$c"
}
H="--config.data.paths=$DATA --config.data.generate.enabled=False --config.train.steps=$HSTEPS \
  --config.train.warmup=$HWARM --config.train.log_every=100 --config.train.tqdm=False \
  --config.train.ckpt_every=$(( HSTEPS < 500 ? HSTEPS : 500 ))"
# ckpt_every 500: a helper cut by its cap keeps its latest checkpoint (rerun resumes)
stage objects 150 python train.py --config="$OBJECTS" --workdir="$RUNS/objects_$NAME" $H
stage gripper 150 python train.py --config=configs/gripper_sim.py --workdir=$RUNS/gripper $H
# The paper's full pipeline: oat on the helpers' masks and keypoints instead of the
# simulator's labels (a copy of the dataset annotated by oat_jax.annotate on the VLA's
# grid), evaluated with both helpers inside the control loop. Its own --out, so the oracle
# experiment's record stays as it is. Resumable: the copy is made once (whole or not at
# all) and a stage cut by its cap continues with the files not yet annotated in full.
ANN=${DATA_DIR}_$NAME
stage annotate "$(left "${ANNOTATE_S:-200}")" bash -c "{ [ -d $ANN ] || { rm -rf $ANN.tmp \
  && cp -r $DATA_DIR $ANN.tmp && mv $ANN.tmp $ANN; }; } && python -m oat_jax.annotate \
  --objects=$RUNS/objects_$NAME --gripper=$RUNS/gripper --data=$ANN --grid=$GRID \
  --batch_size=256 --resume"
LEARNED_S=$(left "${LEARNED_S:-540}")
stage learned "$LEARNED_S" python experiments/sim_claims.py --config="$CONFIG" --variants=oat \
  --seeds=0 $EVAL --out="$RUNS/claims_${NAME}_learned" --time_budget_s=$((LEARNED_S - 20)) $WARM \
  --set "data.paths=('$ANN',)" --set data.masks=dataset \
  --set data.keypoints=dataset --set data.generate.enabled=False \
  --annotator_objects="$RUNS/objects_$NAME" --annotator_gripper=$RUNS/gripper
# The helpers scored on held-out episodes (after the pipeline: a short call keeps that first)
stage heldout "$(left 60)" python -m oat_jax.sim.generate --suites=$SUITES \
  --demos_per_task=1 --resolution=128 --out=$HELDOUT --seed=7 --batch_size=400 --videos=0
stage annot "$(left 60)" python -m oat_jax.annotator_eval --objects="$RUNS/objects_$NAME" \
  --gripper=$RUNS/gripper --data=$HELDOUT --out="$RUNS/annotator_eval_$NAME" \
  --episodes_per_task=1
tar czf "$OUT/claims.tgz" --exclude=checkpoints --exclude=tb --exclude=xla_cache \
  $RUNS/claims_* $RUNS/annotator_eval_* $RUNS/objects_*/metrics.jsonl \
  $RUNS/gripper/metrics.jsonl $DATA_DIR/dataset_info.json 2>/dev/null
ls -la "$OUT"; tail -n 30 "$OUT/stages.log"
