"""Evaluate a VLA checkpoint (or the scripted expert) in the MJX simulator.

    python eval.py                       # the checkpoint of `python train.py` (runs/tiny)
    python eval.py --checkpoint=runs/sim_small --suites=spatial,object,goal,long \
        --episodes_per_task=50
    python eval.py --policy=expert --suites=spatial --episodes_per_task=50
    python eval.py --checkpoint=runs/sim_best --execute=4   # a chunked head: 4 of each chunk

Every episode starts from its task's fixed eval initial state; chunks of `--batch_size` envs
run as one jitted call each (render -> policy -> physics per control step, sharded over the
local devices) until success or the task's horizon (`oat_jax/evaluate.py`). Prints a success
table (per task, per suite, overall, with binomial standard errors and subgoal rates) and
env-steps/s; writes `report.json` and mp4s of the first `--videos_per_task` episodes of each
task (frame | object masks + agent grid) under `--out`.

Defaults: the tasks the checkpoint was trained on (recorded at training; for older
checkpoints its data's `dataset_info.json`, else all four suites), 50 episodes per task on an
accelerator and 2 on CPU (so the no-flag run takes minutes). Each run writes to its own
folder named by its settings, <workdir>/eval/<policy>_step<N>_<suites or tasks>_s<seed>_e<episodes>
(e.g. eval/vla_step200_spatial_s3_e50), with a -2, -3 ... suffix when that exists: a second
run never overwrites a first; the report records every flag (`args`). The observation
reproduces the checkpoint's training inputs (resolution, crop, oracle masks / keypoints or
an annotator); what cannot be reproduced is refused, as is a checkpoint without norm
statistics, with non-finite weights or (with --config) of another model config (the
config's 0 placeholders, e.g. `model.vocab_size`, mean "the data's" and match any value).
A refusal is one stderr line and exit code 2 (`--debug` for the traceback).
`--policy=expert` runs the scripted expert through the same loop and compares its success
with the generation statistics (`dataset_info.json`) when it finds them.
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

DEFAULT_CHECKPOINT = os.path.join("runs", "tiny")  # `python train.py`'s workdir
CPU_EPISODES, EPISODES = 2, 50


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python eval.py", description=__doc__.split("\n")[0])
    p.add_argument(
        "--checkpoint",
        default=DEFAULT_CHECKPOINT,
        help="train.py workdir, its checkpoints dir or a step dir",
    )
    p.add_argument("--step", type=int, default=-1, help="checkpoint step (-1: newest)")
    p.add_argument("--policy", choices=("vla", "expert"), default="vla")
    p.add_argument("--suites", default="", help="comma-separated; default: the checkpoint's")
    p.add_argument("--tasks", default="", help="exact task names instead, e.g. spatial/0,goal/3")
    p.add_argument(
        "--episodes_per_task", type=int, default=0, help=f"0: {EPISODES} ({CPU_EPISODES} on CPU)"
    )
    p.add_argument("--first_episode", type=int, default=0)
    p.add_argument("--batch_size", type=int, default=64, help="envs per jitted chunk")
    p.add_argument("--videos_per_task", type=int, default=2)
    p.add_argument("--max_steps", type=int, default=0, help="cap per episode (0: horizon)")
    p.add_argument(
        "--gripper_levels",
        default="",
        help="comma-separated gripper commands the executed one snaps to, e.g. -1,0.3,1 "
        "(the simulator expert's) or -1,1 (LIBERO's binary gripper); empty: as predicted",
    )
    p.add_argument(
        "--horizon_scale",
        type=float,
        default=1.0,
        help="each task's horizon times this; > 1 is a diagnostic (would more time add "
        "successes?), the benchmark is at 1",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--init_seed", type=int, default=0, help="which fixed eval init states")
    p.add_argument(
        "--out", default="", help="default <workdir>/eval/vla_step<N> or <workdir>/eval/expert"
    )
    p.add_argument(
        "--config",
        default="",
        help="expected config file (file.py[:variants]); another model is refused",
    )
    p.add_argument(
        "--resolution", type=int, default=128, help="expert without a checkpoint: render size (px)"
    )
    p.add_argument(
        "--dataset_info",
        default="",
        help="expert: generation statistics to compare with (default: the "
        "checkpoint's dataset's dataset_info.json, if any)",
    )
    p.add_argument("--annotator_objects", default="", help="objects-stage checkpoint")
    p.add_argument("--annotator_gripper", default="", help="gripper-stage checkpoint")
    p.add_argument("--progress", type=int, default=1)
    p.add_argument(
        "--execute",
        type=int,
        default=0,
        help="chunked heads: actions of each K-action chunk run before re-planning "
        "(receding horizon; 0: all K)",
    )
    p.add_argument(
        "--temporal_ensemble",
        action="store_true",
        help="chunked heads: ACT's temporal ensemble of the overlapping chunks",
    )
    p.add_argument(
        "--ensemble_coef",
        type=float,
        default=0.01,
        help="the ensemble's m in weights exp(-m i), i = 0 the oldest (ACT: 0.01)",
    )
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


def expected_model(expected, trained):
    """`expected.model` (a config file's) as the checkpoint must match it: its
    `model.vocab_size` 0 means "the data's" (train.py resolves it from the tokenizer), so
    it takes the trained config's value rather than being compared as a literal 0."""
    model = expected.model.copy_and_resolve_references()
    if model.get("vocab_size", None) == 0:
        model.vocab_size = trained.model.get("vocab_size", 0)
    return model


def _workdir(checkpoint: str, step: int | None) -> str | None:
    """The train.py workdir of `checkpoint`; None when there is no checkpoint there at all.
    A checkpoint folder without the asked step is refused, listing the steps it has."""
    from oat_jax import checkpoint as ckpt_lib
    from oat_jax.cli import OatError

    try:
        ckdir, _ = ckpt_lib.resolve(checkpoint, step)
    except FileNotFoundError as e:
        if step is not None and "; have [" in str(e):
            raise OatError(f"--step={step}: {e}") from None
        return None
    return os.path.dirname(ckdir) if os.path.basename(ckdir) == ckpt_lib.CKPT_DIR else ckdir


def trained_tasks(meta: dict | None, config) -> tuple[tuple[str, ...], str]:
    """(simulator task names, where they came from) a checkpoint was trained on: its meta's
    `trained_on` (train.py records it), else its data's dataset_info.json, else the
    generator's suites when train.py generated the data; () when none says."""
    from oat_jax.data import hdf5
    from oat_jax.sim import tasks

    known = {t.name for t in tasks.all_tasks()}
    seen = (meta or {}).get("trained_on") or {}
    if seen.get("tasks"):
        return tuple(n for n in seen["tasks"] if n in known), "the checkpoint's training data"
    if seen.get("instructions"):  # data without task names: the sim tasks of its instructions
        ins = set(seen["instructions"])
        names = tuple(t.name for t in tasks.all_tasks() if t.instruction in ins)
        if names:
            return names, "the checkpoint's training instructions"
    if config is not None and config.get("data", {}).get("paths"):
        path = os.path.join(config.data.paths[0], hdf5.DATASET_INFO)
        if os.path.exists(path):
            with open(path) as f:
                names = tuple(n for n in json.load(f).get("tasks", {}) if n in known)
            if names:
                return names, path
        gen = config.data.get("generate", {})
        if gen.get("enabled", False):
            return (
                tuple(t.name for s in gen.suites for t in tasks.suite(s)),
                "data.generate.suites",
            )
    return (), ""


def _task_names(args, meta: dict | None, config) -> tuple[tuple[str, ...], str]:
    """(task names, where they came from): --tasks, --suites, else the checkpoint's."""
    from oat_jax.cli import OatError
    from oat_jax.sim import tasks

    if args.tasks:
        names = tuple(t for t in args.tasks.split(",") if t)
        for n in names:
            try:
                tasks.get(n)
            except (KeyError, ValueError):
                raise OatError(
                    f"--tasks: unknown task {n!r} (e.g. spatial/0; suites "
                    f"{', '.join(tasks.SUITES)}, 10 tasks each)"
                ) from None
        return names, "--tasks"
    suites = [s for s in args.suites.split(",") if s]
    for s in suites:
        if s not in tasks.SUITES:
            raise OatError(f"--suites: unknown suite {s!r}; expected some of {tasks.SUITES}")
    if suites:
        return tuple(t.name for s in suites for t in tasks.suite(s)), "--suites"
    names, source = trained_tasks(meta, config)
    if names:
        return names, source
    return tuple(t.name for s in tasks.SUITES for t in tasks.suite(s)), "all suites"


def run_label(names: tuple[str, ...]) -> str:
    """'spatial', 'object+goal' for whole suites, else 'spatial0+goal3' (up to 4 tasks) or
    '<n>tasks'; a folder name."""
    from oat_jax.sim import tasks

    suites = [s for s in tasks.SUITES if {t.name for t in tasks.suite(s)} <= set(names)]
    whole = {t.name for s in suites for t in tasks.suite(s)}
    if whole == set(names):
        return "+".join(suites)
    if len(names) <= 4:
        return "+".join(n.replace("/", "") for n in names)
    return f"{len(names)}tasks"


def run_folder(
    workdir: str,
    policy: str,
    step,
    names: tuple[str, ...],
    seed: int,
    episodes: int,
    horizon_scale: float = 1.0,
) -> str:
    """<workdir>/eval/<policy>_step<N>_<label>_s<seed>_e<episodes>[_h<scale>] (no _step<N>
    without a checkpoint, no _h<scale> at the benchmark's horizon), with -2, -3, ... added
    when that folder exists (a run never writes into another's)."""
    at = "" if step is None else f"_step{step}"
    h = "" if horizon_scale == 1 else f"_h{horizon_scale:g}"
    base = os.path.join(workdir, "eval", f"{policy}{at}_{run_label(names)}_s{seed}_e{episodes}{h}")
    out, k = base, 1
    while os.path.exists(out):
        k += 1
        out = f"{base}-{k}"
    return out


def gripper_levels(text: str) -> tuple[float, ...]:
    """'--gripper_levels' as floats in [-1, 1] ('' -> ()); a bad entry raises, naming it."""
    from oat_jax.cli import OatError

    levels = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        try:
            v = float(part)
        except ValueError:
            raise OatError(f"--gripper_levels: {part!r} is not a number") from None
        if not -1.0 <= v <= 1.0:
            raise OatError(f"--gripper_levels: {v} is outside the action range [-1, 1]")
        levels.append(v)
    return tuple(levels)


def check_finite_weights(policy, where: str) -> None:
    """Refuses (CheckpointError) a policy with a NaN / inf weight, naming the first."""
    import jax
    import numpy as np

    from oat_jax import checkpoint as ckpt_lib

    bad = []
    for path, x in jax.tree_util.tree_leaves_with_path(policy.state):
        if np.issubdtype(x.dtype, np.floating) and not bool(jax.numpy.isfinite(x).all()):
            bad.append(ckpt_lib.keypath_str(path))
    if bad:
        raise ckpt_lib.CheckpointError(
            f"{where} has non-finite weights in {len(bad)} arrays (first {bad[0]}); a "
            "diverged run's checkpoint is not evaluated"
        )


def main(argv=None):
    args = parse_args(argv)
    import jax

    from oat_jax import annotate, config_checks
    from oat_jax import checkpoint as ckpt_lib
    from oat_jax import evaluate as ev
    from oat_jax.cli import OatError
    from oat_jax.sim import observe as observation

    levels = gripper_levels(args.gripper_levels)  # bad input fails before any loading
    if levels and args.policy != "vla":
        raise OatError("--gripper_levels applies to --policy=vla only")
    step = None if args.step < 0 else args.step
    workdir = _workdir(args.checkpoint, step)
    have_ckpt = workdir is not None
    if not have_ckpt:
        if args.policy == "vla":
            raise OatError(
                f"no checkpoint at {args.checkpoint}: train one with "
                "`python train.py` (default workdir runs/tiny) or pass "
                "--checkpoint=DIR"
            )
        if step is not None:
            raise OatError(f"--step={step} but no checkpoint at {args.checkpoint}")
        workdir = os.path.join("runs", "expert")

    config = meta = None
    if have_ckpt:
        meta = ckpt_lib.load_meta(args.checkpoint, step)
        import ml_collections

        config = ml_collections.ConfigDict(meta.get("config", {}))
    names, names_from = _task_names(args, meta, config)
    episodes = args.episodes_per_task or (
        CPU_EPISODES if jax.default_backend() == "cpu" else EPISODES
    )
    settings = ev.EvalSettings(
        tasks=names,
        episodes_per_task=episodes,
        first_episode=args.first_episode,
        seed=args.seed,
        init_seed=args.init_seed,
        batch_size=args.batch_size,
        videos_per_task=args.videos_per_task,
        max_steps=args.max_steps,
        horizon_scale=args.horizon_scale,
    )
    step_label = meta.get("step") if meta is not None else None
    if args.out:
        out = args.out
        if os.path.exists(os.path.join(out, ev.REPORT_FILE)):
            raise OatError(
                f"--out {out} already holds a {ev.REPORT_FILE}; pass another "
                "--out or leave it out for a folder of its own (nothing was "
                "overwritten)"
            )
    else:
        out = run_folder(
            workdir, args.policy, step_label, names, args.seed, episodes, args.horizon_scale
        )
    config_checks.check_writable(out, "--out")  # before anything is simulated

    annotator = None
    info: dict = {
        "checkpoint": os.path.abspath(args.checkpoint) if have_ckpt else None,
        "args": vars(args),
        "tasks_from": names_from,
        "out": os.path.abspath(out),
    }
    dataset_info = None
    if args.policy == "vla":
        from oat_jax.sim import tasks

        expect = expected_model(load_config_file(args.config), config) if args.config else None
        policy, config, meta = ev.load_vla(
            args.checkpoint,
            step=step,
            expect_model=expect,
            instructions=[tasks.get(n).instruction for n in names],
        )
        check_finite_weights(policy, f"{args.checkpoint} step {meta.get('step')}")
        with_annotator = bool(args.annotator_objects or args.annotator_gripper)
        if with_annotator and not (args.annotator_objects and args.annotator_gripper):
            raise OatError("pass both --annotator_objects and --annotator_gripper")
        spec = observation.obs_spec_from_config(config, meta, annotator=with_annotator)
        if with_annotator:
            annotator = annotate.load_annotator(
                args.annotator_objects, args.annotator_gripper, mask_grid=spec.grid
            )
        coef = args.ensemble_coef if args.temporal_ensemble else None
        agent = ev.vla_agent(
            policy,
            execute=args.execute,
            ensemble_coef=coef,
            gripper_levels=levels,
        )
        info.update(
            step=meta.get("step"),
            config=ckpt_lib.config_to_dict(config),
            execute=args.execute or policy.chunk,
            ensemble_coef=coef,
            gripper_levels=list(levels),
        )
    else:
        agent = ev.expert_agent(settings.control_hz)
        if config is not None:  # the checkpoint's images, with oracle labels for the videos
            spec = dataclasses.replace(
                observation.obs_spec_from_config(config, meta, annotator=True),
                masks="oracle",
                keypoints="oracle",
            )
        else:
            spec = observation.ObsSpec(
                render_size=args.resolution,
                image_size=args.resolution,
                patch_size=max(1, args.resolution // 8),
            )
        path = args.dataset_info
        if not path and config is not None:
            from oat_jax.data import hdf5

            path = os.path.join(config.data.paths[0], hdf5.DATASET_INFO)
        if path and os.path.exists(path):
            with open(path) as f:
                dataset_info = json.load(f)
            info["dataset_info"] = os.path.abspath(path)
        elif args.dataset_info:
            raise OatError(f"--dataset_info: no file {args.dataset_info}")
        info["step"] = step_label

    print(
        f"eval {args.policy}: {len(names)} tasks x {episodes} episodes "
        f"(init states {args.first_episode}..{args.first_episode + episodes - 1}, seed "
        f"{args.seed}), {spec.image_size} px, masks {spec.masks}, keypoints {spec.keypoints}"
        + (f", checkpoint {info['checkpoint']} step {info['step']}" if have_ckpt else "")
        + f" -> {out}",
        flush=True,
    )
    result = ev.evaluate(
        agent,
        spec,
        settings,
        out,
        annotator=annotator,
        info=info,
        dataset_info=dataset_info,
        progress=bool(args.progress),
    )
    print(ev.format_table(result.report))
    print(f"report: {os.path.join(out, ev.REPORT_FILE)}")
    return result


if __name__ == "__main__":
    from oat_jax import cli

    cli.run_main(main)
