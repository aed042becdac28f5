"""Demonstration datasets: batched expert rollouts, rendered inside the jit, written as LIBERO HDF5.

CLI:
    python -m oat_jax.sim.generate --suites=spatial,object,goal,long --demos_per_task=50 \\
        --resolution=224 --out=DIR [--seed=0 --batch_size=64 --max_attempts=3 --tasks=...]

Python: `generate(suites, demos_per_task, resolution, out, seed, batch_size) -> summary`.

How: batches of `batch_size` envs (tasks mixed; each task gets slots for the demos it still
needs, scaled by its success rate so far) run the scripted expert (`sim.expert`) through
`sim.env` in jitted chunks of CHUNK_STEPS control steps; every step renders the agent view
(`sim.render`) in the same jit, so the host only receives finished frames. Observations are
recorded before each action, LIBERO style: demo length T = number of actions, obs[t] is what
the expert saw when it chose actions[t]. Only successful episodes are kept; a task is topped
up until it has `demos_per_task` of them or has used `max_attempts * demos_per_task` episodes.

Output under `out/`:
    <suite>/<index:02d>_<instruction_slug>_demo.hdf5   one per task (oat_jax.data.hdf5 schema,
                                                        plus obs/agentview_seg, obs/gripper_px)
    <suite>/<index:02d>_<instruction_slug>.mp4          the first demos of the task
    contact_sheet.png                                   first frame of every task
    dataset_info.json                                   counts, resolution, seed, versions
`states` holds [qpos (nq), qvel (nv)] float32 (data.attrs["env_args"] says so). Every file
is written atomically; existing valid task files are kept (a rerun resumes) unless
`overwrite`.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.metadata
import math
import os
import re
import sys
import time
import warnings
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from oat_jax import fileio
from oat_jax import viz
from oat_jax.data import hdf5
from oat_jax.sim import env as env_lib
from oat_jax.sim import expert as expert_lib
from oat_jax.sim import render as render_lib
from oat_jax.sim import scene, tasks

CHUNK_STEPS = 16        # control steps per jitted call (bounds device memory for frames)
VIDEO_DEMOS = 3         # demos per task in its mp4
SHEET_TILE = 160        # contact-sheet tiles are upscaled to at least this many pixels
_FRAME_KEYS = (hdf5.AGENTVIEW_RGB, hdf5.AGENTVIEW_SEG, hdf5.GRIPPER_PX, hdf5.EE_POS,
               hdf5.GRIPPER_STATES, hdf5.STATES, hdf5.ACTIONS)


# ---- naming ------------------------------------------------------------------------------
def slug(text: str) -> str:
    """'Put the red cube in the tray.' -> 'put_the_red_cube_in_the_tray'."""
    return re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")


def task_stem(task: tasks.Task) -> str:
    """Path of a task's files under `out`, without extension: '<suite>/<index:02d>_<slug>'."""
    return f"{task.suite}/{task.index:02d}_{slug(task.instruction)}"


def task_path(out: str, task: tasks.Task) -> str:
    return os.path.join(out, task_stem(task) + "_demo.hdf5")


# ---- the jitted rollout chunk --------------------------------------------------------------
def make_chunk_fn(env: env_lib.Env, renderer: render_lib.Renderer, steps: int = CHUNK_STEPS):
    """Returns jit((env_state, expert_state, key) -> (env_state, expert_state, frames)).

    frames: schema key -> (steps, B, ...) array of the observations *before* each step and
    the action taken, plus "live" (steps, B) bool: the env was not done before that step (the
    frame belongs to the episode).
    """
    info = env.info
    # Segmentation labels per geom id, with -1 (background) at index 0.
    seg_lut = jnp.asarray(np.concatenate([[0], info.geom_object]).astype(np.uint8))

    def step(carry, key):
        s, e = carry
        rgb, geom_id, _ = render_lib.render_batch(renderer, s.data)
        e, action = expert_lib.expert_act(e, s, key)
        action = jnp.clip(action, -1.0, 1.0)
        frame = {
            hdf5.AGENTVIEW_RGB: rgb,
            hdf5.AGENTVIEW_SEG: seg_lut[geom_id + 1],
            hdf5.GRIPPER_PX: jnp.concatenate(
                [s.gripper_px, s.gripper_visible[:, None].astype(jnp.float32)], -1),
            hdf5.EE_POS: s.ee_pos.astype(jnp.float32),
            hdf5.GRIPPER_STATES: s.gripper_state.astype(jnp.float32),
            hdf5.STATES: jnp.concatenate([s.data.qpos, s.data.qvel], -1).astype(jnp.float32),
            hdf5.ACTIONS: action.astype(jnp.float32),
            "live": ~s.done,
        }
        return (env.step(s, action), e), frame

    @jax.jit
    def chunk(env_state, expert_state, key):
        (s, e), frames = jax.lax.scan(step, (env_state, expert_state),
                                      jax.random.split(key, steps))
        return s, e, frames

    return chunk


def make_reset_fn(env: env_lib.Env):
    @jax.jit
    def reset(key, task_ids):
        k_env, k_exp = jax.random.split(key)
        s = env.reset(k_env, task_ids)
        return s, expert_lib.expert_init(k_exp, s, env.control_hz)
    return reset


def rollout_batch(reset_fn, chunk_fn, key: jax.Array, task_ids: np.ndarray,
                  max_steps: int) -> tuple[list[dict[str, np.ndarray]], np.ndarray]:
    """Runs one batch to completion (every env done, or max_steps).

    Returns (episodes, success): per env a dict of schema key -> (T_b, ...) numpy arrays
    (T_b = actions taken), and (B,) bool success.
    """
    k_reset, k_run = jax.random.split(key)
    s, e = reset_fn(k_reset, jnp.asarray(task_ids, jnp.int32))
    b = len(task_ids)
    parts: list[list[dict]] = [[] for _ in range(b)]
    for i in range(math.ceil(max_steps / CHUNK_STEPS)):
        s, e, frames = chunk_fn(s, e, jax.random.fold_in(k_run, i))
        frames = jax.device_get(frames)
        live = frames.pop("live")  # (steps, B); live steps form a prefix per env
        n_live = live.sum(0)
        for j in np.flatnonzero(n_live):
            parts[j].append({k: v[:n_live[j], j] for k, v in frames.items()})
        if bool(jax.device_get(s.done).all()):
            break
    success = np.asarray(jax.device_get(s.success), bool)
    episodes = [{k: np.concatenate([p[k] for p in ps]) for k in _FRAME_KEYS} if ps else {}
                for ps in parts]
    return episodes, success


# ---- scheduling ----------------------------------------------------------------------------
def allocate(need: np.ndarray, attempts_left: np.ndarray, rate: np.ndarray,
             batch: int) -> np.ndarray:
    """Task slot of each env of a batch: (batch,) int, -1 = padding (result ignored).

    Tasks in order get ceil(need / rate) slots (at most their attempts left) until the batch
    is full; spare slots go round-robin to tasks that still need demos and have attempts.
    """
    slots: list[int] = []
    left = attempts_left.copy()
    for t in np.flatnonzero((need > 0) & (left > 0)):
        want = min(int(left[t]), math.ceil(need[t] / max(rate[t], 0.2)), batch - len(slots))
        slots += [int(t)] * want
        left[t] -= want
    open_tasks = [t for t in np.flatnonzero(need > 0)]
    while len(slots) < batch and any(left[t] > 0 for t in open_tasks):
        for t in open_tasks:
            if len(slots) < batch and left[t] > 0:
                slots.append(int(t))
                left[t] -= 1
    return np.array(slots + [-1] * (batch - len(slots)), np.int64)


# ---- files ---------------------------------------------------------------------------------
def _demo_record(ep: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    t = len(ep[hdf5.ACTIONS])
    last = np.zeros(t, np.uint8)
    last[-1] = 1
    return {**ep, hdf5.REWARDS: last, hdf5.DONES: last.copy()}


def _write_task(out: str, task: tasks.Task, demos: list[dict], env: env_lib.Env,
                counts: dict, seed: int, video: bool) -> dict:
    path = task_path(out, task)
    m = env.mj_model
    hdf5.write_task_file(
        path, [_demo_record(d) for d in demos],
        problem_info={"problem_name": task.name, "domain_name": "oat_tabletop",
                      "language_instruction": task.instruction},
        env_args={"env_name": "oat_tabletop", "type": "mjx",
                  "env_kwargs": {"camera_names": [scene.CAMERA_NAME],
                                 "camera_heights": env.image_size[0],
                                 "camera_widths": env.image_size[1],
                                 "control_freq": env.control_hz, "substeps": env.substeps},
                  "states_layout": {"qpos": int(m.nq), "qvel": int(m.nv)}},
        attrs={"task_name": task.name, "suite": task.suite, "task_index": task.index,
               "resolution": env.image_size[0], "seed": seed,
               "attempts": counts["attempts"], "successes": counts["successes"]},
        required=hdf5.GENERATED_KEYS)
    if video:
        frames = np.concatenate([d[hdf5.AGENTVIEW_RGB] for d in demos[:VIDEO_DEMOS]])
        write_mp4(os.path.join(out, task_stem(task) + ".mp4"), frames, fps=env.control_hz)
    return {"file": os.path.relpath(path, out), "first_frame": demos[0][hdf5.AGENTVIEW_RGB][0]}


def require_video_writer(what: str = "videos") -> None:
    """Raises before any work is done when mp4s cannot be written (no imageio-ffmpeg)."""
    try:
        import imageio_ffmpeg  # noqa: F401  (imageio's FFMPEG plugin needs it)
    except ImportError as e:
        raise RuntimeError(
            f"{what} need imageio-ffmpeg to write mp4s (pip install imageio-ffmpeg, a "
            "dependency of this package); or turn them off: generate --videos=0, "
            "config data.generate.videos=False, eval --videos_per_task=0") from e


def write_mp4(path: str, frames: np.ndarray, fps: float) -> None:
    """(T, H, W, 3) uint8 -> H.264 mp4, atomically (temp file with an .mp4 suffix, renamed)."""
    import imageio.v2 as imageio
    require_video_writer()
    with fileio.atomic_path(path, suffix=".mp4") as tmp, warnings.catch_warnings():
        # ffmpeg runs as a subprocess; Python warns about fork under JAX's threads, but
        # the child execs ffmpeg at once and touches no JAX state.
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
        with imageio.get_writer(tmp, format="FFMPEG", fps=fps, macro_block_size=16,
                                ffmpeg_log_level="error") as w:
            for f in frames:
                w.append_data(f)


def write_contact_sheet(path: str, frames: Sequence[np.ndarray], labels: Sequence[str],
                        ncols: int = 10) -> None:
    """First frames (H, W, 3) uint8, upscaled to >= SHEET_TILE px and labelled, in a grid."""
    import cv2
    tiles = []
    for im, label in zip(frames, labels):
        k = max(1, math.ceil(SHEET_TILE / im.shape[0]))
        tile = np.ascontiguousarray(np.repeat(np.repeat(im, k, 0), k, 1))
        cv2.putText(tile, label, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1,
                    cv2.LINE_AA)
        tiles.append(tile)
    viz.save_png(path, viz.contact_sheet(tiles, ncols))


def _write_json(path: str, obj: Any) -> None:
    fileio.write_json(path, obj)


def _versions() -> dict[str, str]:
    out = {}
    for pkg in ("oat-jax", "jax", "jaxlib", "mujoco", "mujoco-mjx", "h5py", "numpy"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            out[pkg] = "unknown"
    return out


# ---- the driver ----------------------------------------------------------------------------
def select_tasks(suites: Sequence[str] = tasks.SUITES,
                 names: Sequence[str] | None = None) -> list[tasks.Task]:
    """The tasks of `suites`, or exactly the tasks `names` (e.g. 'spatial/3') if given."""
    if names:
        return [tasks.get(n) for n in names]
    for s in suites:
        if s not in tasks.SUITES:
            raise ValueError(f"unknown suite {s!r}; expected some of {tasks.SUITES}")
    return [t for s in suites for t in tasks.suite(s)]


def config_kwargs(config) -> dict[str, Any]:
    """`generate`'s arguments from a training config (its `data.generate` and `data.paths[0]`).

    `data.generate.resolution` 0 means the model's `image_size`."""
    gen = config.data.generate
    return dict(suites=tuple(gen.suites), demos_per_task=gen.demos_per_task,
                resolution=gen.get("resolution", 0) or config.model.image_size,
                out=config.data.paths[0], seed=gen.seed, batch_size=gen.batch_size,
                videos=bool(gen.get("videos", True)))


def generate(suites: Sequence[str] = tasks.SUITES, demos_per_task: int = 50,
             resolution: int = 224, out: str = "data/sim", seed: int = 0,
             batch_size: int = 64, *, task_names: Sequence[str] | None = None,
             max_attempts: float = 3.0, control_hz: float = 10.0, videos: bool = True,
             overwrite: bool = False, progress: bool = True) -> dict:
    """Generates (or completes) a dataset; returns the summary also saved as dataset_info.json.

    Args:
      suites: suite names (tasks.SUITES); task_names: exact task names instead (e.g.
        ['spatial/0']).
      demos_per_task: successful demos to keep per task.
      resolution: square image size (px) of obs/agentview_rgb and obs/agentview_seg.
      out: output directory.
      seed: the run's seed (episode b of batch i uses fold_in(key(seed), i)).
      batch_size: envs per batch (one compile; capped at the demos needed).
      max_attempts: a task stops after max_attempts * demos_per_task episodes.
      videos: also write one mp4 per task; overwrite: redo tasks whose file exists.
    Returns:
      {"tasks": {name: {"file", "instruction", "attempts", "successes", "kept",
       "success_rate", "mean_length", "status"}}, "totals": {...}, config and versions}.
    """
    if demos_per_task < 1:
        raise ValueError(f"demos_per_task must be >= 1, got {demos_per_task}")
    if videos:  # fail now, not after the first task's simulation
        require_video_writer("generate's per-task videos")
    t_start = time.time()
    chosen = select_tasks(suites, task_names)
    os.makedirs(out, exist_ok=True)
    env = env_lib.Env(image_size=resolution, control_hz=control_hz)
    renderer = render_lib.Renderer(env.mj_model, resolution, resolution, scene.CAMERA_NAME)

    n = len(chosen)
    need = np.full(n, demos_per_task, np.int64)
    limit = math.ceil(max_attempts * demos_per_task)
    attempts, successes = np.zeros(n, np.int64), np.zeros(n, np.int64)
    kept: list[list[dict]] = [[] for _ in range(n)]
    report: dict[str, dict] = {}
    first_frames: dict[int, np.ndarray] = {}
    for i, task in enumerate(chosen):  # resume: keep valid files already written
        path = task_path(out, task)
        if os.path.exists(path) and not overwrite:
            summary = hdf5.validate(path, required=hdf5.GENERATED_KEYS)
            tf = hdf5.TaskFile(path)
            need[i] = 0
            first_frames[i] = tf.read(0, hdf5.AGENTVIEW_RGB, 0)
            report[task.name] = {"file": os.path.relpath(path, out), "status": "existing",
                                 "kept": summary["num_demos"],
                                 "attempts": int(tf.attrs.get("attempts", 0)),
                                 "successes": int(tf.attrs.get("successes", 0)),
                                 "mean_length": float(np.mean(summary["lengths"]))}
            tf.close()

    batch = int(min(batch_size, max(1, need.sum())))
    task_ids = np.array([tasks.task_id(t.name) for t in chosen], np.int64)
    max_steps = int(max(int(env.horizon[j]) for j in task_ids))
    reset_fn, chunk_fn = make_reset_fn(env), make_chunk_fn(env, renderer)

    bar = None
    if progress and need.sum():
        from tqdm import tqdm
        bar = tqdm(total=int(need.sum()), unit="demo", desc="generate", file=sys.stderr)
    key = jax.random.key(seed)
    i_batch = 0
    while True:
        active = (need > 0) & (attempts < limit)
        if not active.any():
            break
        rate = (successes + 1) / (attempts + 1)
        slots = allocate(np.where(active, need, 0), limit - attempts, rate, batch)
        ids = np.where(slots >= 0, task_ids[np.maximum(slots, 0)], task_ids[0])
        episodes, success = rollout_batch(reset_fn, chunk_fn, jax.random.fold_in(key, i_batch),
                                          ids, max_steps)
        i_batch += 1
        for slot, ep, ok in zip(slots, episodes, success):
            if slot < 0:
                continue
            attempts[slot] += 1
            if ok and ep:
                successes[slot] += 1
                if need[slot] > 0:
                    kept[slot].append(ep)
                    need[slot] -= 1
                    if bar is not None:
                        bar.update(1)
        for i in np.unique(slots[slots >= 0]):  # finished tasks go to disk now
            if (need[i] == 0 or attempts[i] >= limit) and chosen[i].name not in report:
                report[chosen[i].name] = _finish(out, chosen[i], kept[i], env, attempts[i],
                                                 successes[i], seed, videos, first_frames, i)
                kept[i] = []
        if bar is not None:
            bar.set_postfix(batches=i_batch, attempts=int(attempts.sum()),
                            tasks_done=len(report))
    if bar is not None:
        bar.close()
    for i, task in enumerate(chosen):  # tasks that never got a slot
        if task.name not in report:
            report[task.name] = _finish(out, task, kept[i], env, attempts[i], successes[i],
                                        seed, videos, first_frames, i)

    if first_frames:
        order = sorted(first_frames)
        write_contact_sheet(os.path.join(out, "contact_sheet.png"),
                            [first_frames[i] for i in order], [chosen[i].name for i in order])
    rows = [report[t.name] for t in chosen]
    for t, row in zip(chosen, rows):
        row["instruction"] = t.instruction
        row["success_rate"] = row["successes"] / row["attempts"] if row["attempts"] else None
    summary = {
        "format": "LIBERO HDF5 (oat_jax.data.hdf5), one file per task",
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "suites": sorted({t.suite for t in chosen}), "resolution": resolution, "seed": seed,
        "demos_per_task": demos_per_task, "batch_size": batch, "max_attempts": max_attempts,
        "control_hz": control_hz, "elapsed_s": round(time.time() - t_start, 1),
        "totals": {"tasks": n, "kept": int(sum(r["kept"] for r in rows)),
                   "attempts": int(sum(r["attempts"] for r in rows)),
                   "successes": int(sum(r["successes"] for r in rows)),
                   "short_tasks": [t.name for t, r in zip(chosen, rows)
                                   if r["kept"] < demos_per_task]},
        "tasks": {t.name: r for t, r in zip(chosen, rows)},
        "versions": _versions(),
    }
    _write_json(os.path.join(out, hdf5.DATASET_INFO), summary)
    return summary


def _finish(out, task, demos, env, attempts, successes, seed, videos, first_frames, i) -> dict:
    row = {"attempts": int(attempts), "successes": int(successes), "kept": len(demos)}
    if not demos:
        return {**row, "file": None, "status": "no successful demo", "mean_length": None}
    written = _write_task(out, task, demos, env, row, seed, videos)
    first_frames[i] = written["first_frame"]
    return {**row, "file": written["file"], "status": "written",
            "mean_length": float(np.mean([len(d[hdf5.ACTIONS]) for d in demos]))}


def main(argv: Sequence[str] | None = None) -> dict:
    p = argparse.ArgumentParser(prog="python -m oat_jax.sim.generate",
                                description=__doc__.split("\n")[0])
    p.add_argument("--suites", default=",".join(tasks.SUITES))
    p.add_argument("--tasks", default="", help="exact task names, e.g. spatial/0,goal/3")
    p.add_argument("--demos_per_task", type=int, default=50)
    p.add_argument("--resolution", type=int, default=224)
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch_size", type=int, default=64)
    p.add_argument("--max_attempts", type=float, default=3.0,
                   help="episodes per task, as a multiple of demos_per_task")
    p.add_argument("--control_hz", type=float, default=10.0)
    p.add_argument("--videos", type=int, default=1)
    p.add_argument("--overwrite", type=int, default=0)
    a = p.parse_args(argv)
    summary = generate([s for s in a.suites.split(",") if s], a.demos_per_task, a.resolution,
                       a.out, a.seed, a.batch_size,
                       task_names=[t for t in a.tasks.split(",") if t] or None,
                       max_attempts=a.max_attempts, control_hz=a.control_hz,
                       videos=bool(a.videos), overwrite=bool(a.overwrite))
    tot = summary["totals"]
    print(f"kept {tot['kept']} demos of {tot['tasks']} tasks ({tot['successes']} successes in "
          f"{tot['attempts']} episodes) in {summary['elapsed_s']} s -> {a.out}")
    for name, r in summary["tasks"].items():
        rate = "-" if r["success_rate"] is None else f"{r['success_rate']:.2f}"
        print(f"  {name:12s} kept {r['kept']:3d}  attempts {r['attempts']:4d}  "
              f"success {rate}  {r['status']}")
    if tot["short_tasks"]:
        print(f"short of {summary['demos_per_task']} demos: {', '.join(tot['short_tasks'])}")
    return summary


if __name__ == "__main__":
    main()
