"""Evaluate a VLA checkpoint (or the scripted expert) in the MJX simulator.

    python eval.py                       # the checkpoint of `python train.py` (runs/tiny)
    python eval.py --checkpoint=runs/sim_small --suites=spatial,object,goal,long \
        --episodes_per_task=50
    python eval.py --policy=expert --suites=spatial --episodes_per_task=50

Every episode starts from its task's fixed eval initial state; chunks of `--batch_size` envs
run as one jitted call each (render -> policy -> physics per control step, sharded over the
local devices) until success or the task's horizon (`oat_jax/evaluate.py`). Prints a success
table (per task, per suite, overall, with binomial standard errors and subgoal rates) and
env-steps/s; writes `report.json` and mp4s of the first `--videos_per_task` episodes of each
task (frame | object masks + agent grid) under `--out`.

Defaults: the checkpoint's training suites (`data.generate.suites` when train.py generated
its data, else all four), 50 episodes per task on an accelerator and 2 on CPU (so the
no-flag run takes minutes), out = <workdir>/eval/vla_step<N> (or .../eval/expert). The observation
reproduces the checkpoint's training inputs (resolution, crop, oracle masks / keypoints or
an annotator); what cannot be reproduced is refused, as is a checkpoint without norm
statistics or (with --config) of another model config. `--policy=expert` runs the scripted
expert through the same loop and compares its success with the generation statistics
(`dataset_info.json`) when it finds them.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import os
import sys

_ROOT = os.path.dirname(os.path.abspath(__file__))
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

import oat_jax  # noqa: E402,F401  (sets the CPU XLA flag before jax is imported)

DEFAULT_CHECKPOINT = os.path.join("runs", "tiny")   # `python train.py`'s workdir
CPU_EPISODES, EPISODES = 2, 50


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python eval.py", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", default=DEFAULT_CHECKPOINT,
                   help="train.py workdir, its checkpoints dir or a step dir")
    p.add_argument("--step", type=int, default=-1, help="checkpoint step (-1: newest)")
    p.add_argument("--policy", choices=("vla", "expert"), default="vla")
    p.add_argument("--suites", default="", help="comma-separated; default: the checkpoint's")
    p.add_argument("--tasks", default="", help="exact task names instead, e.g. spatial/0,goal/3")
    p.add_argument("--episodes_per_task", type=int, default=0,
                   help=f"0: {EPISODES} ({CPU_EPISODES} on CPU)")
    p.add_argument("--first_episode", type=int, default=0)
    p.add_argument("--batch_size", type=int, default=64, help="envs per jitted chunk")
    p.add_argument("--videos_per_task", type=int, default=2)
    p.add_argument("--max_steps", type=int, default=0, help="cap per episode (0: horizon)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--init_seed", type=int, default=0, help="which fixed eval init states")
    p.add_argument("--out", default="",
                   help="default <workdir>/eval/vla_step<N> or <workdir>/eval/expert")
    p.add_argument("--config", default="",
                   help="expected config file (file.py[:variants]); another model is refused")
    p.add_argument("--resolution", type=int, default=128,
                   help="expert without a checkpoint: render size (px)")
    p.add_argument("--dataset_info", default="",
                   help="expert: generation statistics to compare with (default: the "
                        "checkpoint's dataset's dataset_info.json, if any)")
    p.add_argument("--annotator_objects", default="", help="objects-stage checkpoint")
    p.add_argument("--annotator_gripper", default="", help="gripper-stage checkpoint")
    p.add_argument("--progress", type=int, default=1)
    return p.parse_args(argv)


def load_config_file(spec: str):
    """`configs/x.py[:variant,...]` -> its get_config(variant)."""
    path, _, arg = spec.partition(":")
    if not os.path.exists(path):
        raise FileNotFoundError(f"no config file {path}")
    module = importlib.util.spec_from_file_location("eval_expected_config", path)
    mod = importlib.util.module_from_spec(module)
    module.loader.exec_module(mod)
    return mod.get_config(arg)


def _workdir(checkpoint: str, step: int) -> str:
    from oat_jax import checkpoint as ckpt_lib
    ckdir, _ = ckpt_lib.resolve(checkpoint, step)
    return os.path.dirname(ckdir) if os.path.basename(ckdir) == ckpt_lib.CKPT_DIR else ckdir


def _task_names(args, config) -> tuple[str, ...]:
    from oat_jax.sim import tasks
    if args.tasks:
        return tuple(t for t in args.tasks.split(",") if t)
    suites = [s for s in args.suites.split(",") if s]
    if not suites and config is not None and config.data.generate.get("enabled", False):
        suites = list(config.data.generate.suites)
    for s in suites or tasks.SUITES:
        tasks.suite(s)  # an unknown suite raises, naming it
    return tuple(t.name for s in (suites or tasks.SUITES) for t in tasks.suite(s))


def main(argv=None):
    args = parse_args(argv)
    import jax
    from oat_jax import annotate
    from oat_jax import checkpoint as ckpt_lib
    from oat_jax import evaluate as ev
    from oat_jax import observation

    step = None if args.step < 0 else args.step
    have_ckpt = True
    try:
        workdir = _workdir(args.checkpoint, step)
    except FileNotFoundError:
        if args.policy == "vla":
            raise SystemExit(f"no checkpoint at {args.checkpoint}: train one with "
                             "`python train.py` (default workdir runs/tiny) or pass "
                             "--checkpoint=DIR") from None
        have_ckpt, workdir = False, os.path.join("runs", "expert")

    config = meta = None
    if have_ckpt:
        meta = ckpt_lib.load_meta(args.checkpoint, step)
        import ml_collections
        config = ml_collections.ConfigDict(meta.get("config", {}))
    names = _task_names(args, config)
    episodes = args.episodes_per_task or (CPU_EPISODES if jax.default_backend() == "cpu"
                                          else EPISODES)
    settings = ev.EvalSettings(tasks=names, episodes_per_task=episodes,
                               first_episode=args.first_episode, seed=args.seed,
                               init_seed=args.init_seed, batch_size=args.batch_size,
                               videos_per_task=args.videos_per_task, max_steps=args.max_steps)

    annotator = None
    info: dict = {"checkpoint": os.path.abspath(args.checkpoint) if have_ckpt else None}
    dataset_info = None
    if args.policy == "vla":
        from oat_jax.sim import tasks
        expect = load_config_file(args.config).model if args.config else None
        policy, config, meta = ev.load_vla(args.checkpoint, step=step, expect_model=expect,
                                           instructions=[tasks.get(n).instruction for n in names])
        with_annotator = bool(args.annotator_objects or args.annotator_gripper)
        if with_annotator and not (args.annotator_objects and args.annotator_gripper):
            raise SystemExit("pass both --annotator_objects and --annotator_gripper")
        spec = observation.obs_spec_from_config(config, meta, annotator=with_annotator)
        if with_annotator:
            annotator = annotate.load_annotator(args.annotator_objects, args.annotator_gripper,
                                                mask_grid=spec.grid)
        agent = ev.vla_agent(policy)
        info.update(step=meta.get("step"), config=ckpt_lib.config_to_dict(config))
    else:
        agent = ev.expert_agent(settings.control_hz)
        if config is not None:  # the checkpoint's images, with oracle labels for the videos
            spec = dataclasses.replace(
                observation.obs_spec_from_config(config, meta, annotator=True),
                masks="oracle", keypoints="oracle")
        else:
            spec = observation.ObsSpec(render_size=args.resolution,
                                       image_size=args.resolution,
                                       patch_size=max(1, args.resolution // 8))
        path = args.dataset_info
        if not path and config is not None:
            from oat_jax.data import hdf5
            path = os.path.join(config.data.paths[0], hdf5.DATASET_INFO)
        if path and os.path.exists(path):
            with open(path) as f:
                dataset_info = json.load(f)
            info["dataset_info"] = os.path.abspath(path)
        elif args.dataset_info:
            raise SystemExit(f"no dataset_info.json at {args.dataset_info}")
        info["step"] = None if meta is None else meta.get("step")

    out = args.out or os.path.join(
        workdir, "eval", f"vla_step{info['step']}" if args.policy == "vla" else "expert")
    print(f"eval {args.policy}: {len(names)} tasks x {episodes} episodes "
          f"(init states {args.first_episode}..{args.first_episode + episodes - 1}, seed "
          f"{args.seed}), {spec.image_size} px, masks {spec.masks}, keypoints {spec.keypoints}"
          + (f", checkpoint {info['checkpoint']} step {info['step']}" if have_ckpt else "")
          + f" -> {out}", flush=True)
    result = ev.evaluate(agent, spec, settings, out, annotator=annotator, info=info,
                         dataset_info=dataset_info, progress=bool(args.progress))
    print(ev.format_table(result.report))
    print(f"report: {os.path.join(out, ev.REPORT_FILE)}")
    return result


if __name__ == "__main__":
    main()
