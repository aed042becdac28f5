"""The simulator recipe with action chunking and proprio: sim_256's model, data and schedule,
an L1 regression head on 8-action chunks (OpenVLA-OFT's parallel decoding) and the proprio
token, its chunks run temporally ensembled (each control step's action the weighted mean of
the chunks that predicted it).

    python train.py --config=configs/sim_best.py --workdir=runs/sim_best
    python eval.py --checkpoint=runs/sim_best --execute=1 --temporal_ensemble \
        --suites=spatial,object,goal,long --episodes_per_task=50 --batch_size=400
    python train.py --config=configs/sim_best.py:patches --workdir=runs/sim_best_patches
    python -m experiments.sim_claims --config=configs/sim_best.py --variants=oat,patches \
        --seeds=0,1,2 --steps=12000 --eval_every=4000 --episodes_per_task=50 \
        --suites=spatial,object,goal,long --eval_batch_size=200 --execute=1 --ensemble_coef=0.01 \
        --out=runs/best

What it changes from `configs/sim_256.py` (ViT-Ti/8 at 128 px, 12-layer 768-wide Llama,
oracle Oat tokens, AdamW 3e-4 cosine, batch 64, crop augmentation, the four-suite dataset):
`model.action_head='l1'`, `model.action_chunk=8`, `model.proprio=True` (ee_pos +
finger positions, a projected token before the action queries). `eval.py --execute=4` runs
4 of each chunk's 8 actions before re-planning (receding horizon); `--temporal_ensemble`
averages the overlapping chunks instead (ACT).

The 8 x 7 action queries and the proprio token add 57 positions to every LLM row (oat's
16 visual tokens + the prompt), so a training step costs more than sim_256's; one forward
pass then serves 4 control steps at eval.

Variants: every ablation of `common.ABLATIONS` (`:patches` is the 256-patch baseline with
this same recipe, `:single`, `:objects_only`, `:attnpool`, `:grid5`, `:slots15`, `:batch3x`)
and the heads of `common.HEADS` (`:tokens` = the paper's autoregressive tokens, no chunk,
no proprio; `:parallel` = K x 7 action tokens decoded in one pass; `:flow` = flow matching
on the same positions; `:no_proprio`; `:per_step` = one query position per action
timestep instead of per action dimension, 8 LLM positions instead of 56).

Expect (one H200, 2026-12-24, seed 0, docs/results.md "The chunked recipe"): 12,000 steps
at batch 64 on 50 demos per task in 8 minutes of training (27 steps/s, 1,747 samples/s,
12.9 % MFU), then 81.0 ± 0.8 % success over 40 tasks x 50 episodes temporally ensembled
(spatial 85.6, object 86.0, goal 83.4, long 69.0). 6,000 steps give 70.8 % (40 x 10
episodes); 20,000 steps give 79.3 % on the 40 x 50 episodes (one H100, 2026-12-25), no
gain. `:wrist` (the gripper's camera as 2 x 2 more tokens, data in data/sim50_wrist) gives
84.3 ± 0.7 % on the same 40 x 50 episodes (spatial 91.6, object 87.0, goal 86.0, long 72.6;
one H100, 2026-12-25; 20.7 steps/s): `JOBS="wrist:0" EPISODES=50 EVAL_S=180
bash bench/gpu_recipe.sh`, twice. `:flow,per_step,wrist` gives 75.2 % (40 x 10), below
L1's 81.5 % on those episodes. `:flow,per_step` gives 73.0 % at 6,000 steps on the same
40 x 10 episodes (one H100, 2026-12-24; 252 s of training at 28.9 steps/s):
`JOBS="flow,per_step:0" STEPS=6000 bash bench/gpu_recipe.sh`. The patch baseline and other
seeds are not measured yet.
"""

from configs import common, sim_256


def get_config(arg: str = ""):
    """`sim_256.py:l1` and then `arg`'s variants (a later head variant replaces l1)."""
    c = sim_256.get_config("l1")
    c.train.steps = 12_000  # the measured recipe; 20,000 steps do no better
    common.apply_variants(c, arg, {**common.ABLATIONS, **common.HEADS})
    return c
