"""Demonstration datasets: batched expert rollouts, rendered inside the jit, written as LIBERO HDF5.

CLI:
    python -m oat_jax.sim.generate --suites=spatial,object,goal,long --demos_per_task=50 \\
        --resolution=224 --out=DIR [--seed=0 --batch_size=64 --max_attempts=3 --tasks=... \
        --wrist=1 --drop_rate=0.5]

Python: `generate(suites, demos_per_task, resolution, out, seed, batch_size) -> summary`.

How: batches of `batch_size` envs (tasks mixed; each task gets slots for the demos it still
needs, scaled by its success rate so far) run the scripted expert (`sim.expert`) through
`sim.env` in jitted chunks of CHUNK_STEPS control steps; every step renders the agent view
(`sim.render`) in the same jit (and, with `wrist`, the gripper's eye-in-hand camera,
`scene.WRIST_CAMERA_NAME`, at the same resolution), so the host only receives finished
frames. Observations are recorded before each action, LIBERO style: demo length T = number
of actions, obs[t] is what the expert saw when it chose actions[t]; the expert's start pause
is left out (`START_PAUSE`). With `drop_rate`, that fraction of episodes has the jaws
forced open once while the expert carries the object (`drop_step`): the expert, closed loop
on the object, picks it up again, and the recorded actions stay the expert's own, so the
demos show recoveries and never the drop. Only successful episodes
are kept; a task is topped up until it has `demos_per_task` of them or has used
`max_attempts * demos_per_task` episodes.

Output under `out/`:
    <suite>/<index:02d>_<instruction_slug>_demo.hdf5   one per task (oat_jax.data.hdf5 schema,
                                                        plus obs/agentview_seg, obs/gripper_px;
                                                        obs/eye_in_hand_rgb with `wrist`)
    <suite>/<index:02d>_<instruction_slug>.mp4          the first demos of the task
    contact_sheet.png                                   first frame of every task
    generation.json                                     the settings, written first; removed
                                                        once dataset_info.json exists
    dataset_info.json                                   counts, settings, seed, versions
`states` holds [qpos (nq), qvel (nv)] float32 (data.attrs["env_args"] says so). Every file
is written atomically; existing valid task files are kept (a rerun resumes) unless
`overwrite`. A folder whose recorded settings (`generation.json` of an interrupted run, or
`dataset_info.json`) differ from the call's is refused, naming the keys, unless `overwrite`.

Deterministic: episode `a` (the a-th attempt) of a task runs from
`fold_in(fold_in(key(seed), crc32(task name)), a)`, whatever batch it lands in, and a task's
demos are its first `demos_per_task` successful attempts, so a resumed run writes the same
arrays (and counts) as an uninterrupted one.
"""

from __future__ import annotations

import argparse
import datetime
import functools
import importlib.metadata
import inspect
import json
import math
import os
import re
import sys
import time
import warnings
import zlib
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from oat_jax import fileio, viz
from oat_jax.cli import DataError
from oat_jax.data import hdf5
from oat_jax.sim import env as env_lib
from oat_jax.sim import expert as expert_lib
from oat_jax.sim import render as render_lib
from oat_jax.sim import scene, tasks

CHUNK_STEPS = 16  # control steps per jitted call (bounds device memory for frames)
VIDEO_DEMOS = 3  # demos per task in its mp4
SHEET_TILE = 160  # contact-sheet tiles are upscaled to at least this many pixels
MARKER = "generation.json"  # an unfinished generation's settings (dataset_info.json: finished)
SEEDING = "episode key = fold_in(fold_in(key(seed), crc32(task name)), attempt)"
# Settings that change the data: a folder recorded with others is refused. batch_size and
# videos change neither arrays nor counts, so they are recorded but not compared.
DATA_SETTINGS = (
    "tasks",
    "demos_per_task",
    "resolution",
    "seed",
    "max_attempts",
    "control_hz",
    "seeding",
    "wrist",
    "start_pause",
    "drop_rate",
)
# Settings added after datasets were recorded without them: a folder that lacks one was
# generated with this value (so it stays valid for calls that keep the default, and is
# refused by calls that do not).
SETTING_DEFAULTS = {"wrist": False, "start_pause": "recorded", "drop_rate": 0.0}
# The expert waits a random 0-4 steps before it moves (`expert.START`). Those steps are not
# recorded, as OpenVLA's LIBERO regeneration drops no-op steps: at the initial state the
# demos would otherwise mostly say "stay", and a policy that re-plans every step stalls there
# (a policy on true state: 9 % success with the pause recorded, 49 % without it).
START_PAUSE = "dropped"
_MISSING = object()
_PAD_ATTEMPT = 0xFFFFFFFF  # the attempt index of padding envs (their result is dropped)
_FRAME_KEYS = (
    hdf5.AGENTVIEW_RGB,
    hdf5.AGENTVIEW_SEG,
    hdf5.GRIPPER_PX,
    hdf5.EE_POS,
    hdf5.GRIPPER_STATES,
    hdf5.STATES,
    hdf5.ACTIONS,
)
# The injected drop (`drop_rate`): the jaws are forced open for DROP_STEPS control steps from
# a step of the expert's lifting or carrying drawn per episode from 1..DROP_WINDOW, so both
# slips as the jaws lift and drops on the way happen. One step opens them fully; the expert
# sees the object go within two and commands them open itself, so the third is a margin.
DROP_STEPS = 3
DROP_WINDOW = 8
_DROP_SALT = 0xD809  # folds the episode key into the drop's own draws
_HOLDING = (expert_lib.LIFT, expert_lib.CARRY)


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
def _one(tree):
    return jax.tree.map(lambda x: x[None], tree)


def _unone(tree):
    return jax.tree.map(lambda x: x[0], tree)


def _act_own_key(expert_state, env_state, key):
    """`expert_act` of one env (leaves without the batch axis) with its own key."""
    return _unone(expert_lib.expert_act(_one(expert_state), _one(env_state), key))


class Drop(NamedTuple):
    """Per-env state of the injected drop, (B,) arrays: `held` control steps the expert has
    spent lifting or carrying since it last did neither, `left` forced-open steps still to
    run, `used` whether the episode's drop has happened."""

    held: jax.Array
    left: jax.Array
    used: jax.Array


def no_drop(batch: int) -> Drop:
    """The drop state of `batch` fresh episodes."""
    return Drop(jnp.zeros(batch, jnp.int32), jnp.zeros(batch, jnp.int32), jnp.zeros(batch, bool))


def drop_plan(run_keys: jax.Array, drop_rate: float) -> tuple[jax.Array, jax.Array]:
    """(B,) episode run keys -> ((B,) bool: the episode gets a drop, (B,) int32: at which
    step of holding, 1..DROP_WINDOW), drawn from each episode's own key."""
    k = jax.vmap(lambda key: jax.random.split(jax.random.fold_in(key, _DROP_SALT)))(run_keys)
    armed = jax.vmap(jax.random.uniform)(k[:, 0]) < drop_rate
    at = jax.vmap(lambda key: jax.random.randint(key, (), 1, DROP_WINDOW + 1))(k[:, 1])
    return armed, at


def drop_step(
    d: Drop, phase: jax.Array, armed: jax.Array, at: jax.Array, grip: jax.Array
) -> tuple[Drop, jax.Array]:
    """One control step of the drop: (state, (B,) the expert's phase this step's action comes
    from, `drop_plan`'s armed and at, (B,) the expert's gripper command) -> (next state, (B,)
    the gripper command to execute: -1 (open) while the drop runs, else the expert's)."""
    holding = jnp.isin(phase, jnp.asarray(_HOLDING))
    held = jnp.where(holding, d.held + 1, 0)
    start = armed & ~d.used & (held == at)
    left = jnp.where(start, DROP_STEPS, d.left)
    executed = jnp.where(left > 0, -1.0, grip)
    return Drop(held, jnp.maximum(left - 1, 0), d.used | start), executed


def make_chunk_fn(
    env: env_lib.Env,
    renderer: render_lib.Renderer,
    steps: int = CHUNK_STEPS,
    wrist_renderer: render_lib.Renderer | None = None,
    drop_rate: float = 0.0,
):
    """Returns jit((env_state, expert_state, drop, run_keys, t0) -> (env_state, expert_state,
    drop, frames)).

    run_keys: (B,) per-episode keys; the expert's noise at control step t of env b is drawn
    from fold_in(run_keys[b], t), so it depends on the episode alone, not on its batch.
    drop: `Drop` (start from `no_drop`); with drop_rate > 0 the executed gripper command
    follows `drop_step`, while the recorded action stays the expert's.
    frames: schema key -> (steps, B, ...) array of the observations *before* each step and
    the action taken, plus "live" (steps, B) bool: the frame belongs to the episode's record
    (the env was not done before that step, and the expert was not in its start pause,
    `START_PAUSE`). wrist_renderer: also record `hdf5.EYE_IN_HAND_RGB` from it.
    """
    info = env.info
    # Segmentation labels per geom id, with -1 (background) at index 0.
    seg_lut = jnp.asarray(np.concatenate([[0], info.geom_object]).astype(np.uint8))

    act = jax.vmap(_act_own_key)

    def step(carry, t, plan):
        s, e, d, run_keys = carry
        rgb, geom_id, _ = render_lib.render_batch(renderer, s.data)
        phase = e.phase  # the phase this step's action comes from
        e, action = act(e, s, jax.vmap(jax.random.fold_in, in_axes=(0, None))(run_keys, t))
        action = jnp.clip(action, -1.0, 1.0)
        executed = action
        if drop_rate > 0:
            d, grip = drop_step(d, phase, *plan, action[:, 6])
            executed = action.at[:, 6].set(grip)
        frame = {
            hdf5.AGENTVIEW_RGB: rgb,
            hdf5.AGENTVIEW_SEG: seg_lut[geom_id + 1],
            hdf5.GRIPPER_PX: jnp.concatenate(
                [s.gripper_px, s.gripper_visible[:, None].astype(jnp.float32)], -1
            ),
            hdf5.EE_POS: s.ee_pos.astype(jnp.float32),
            hdf5.GRIPPER_STATES: s.gripper_state.astype(jnp.float32),
            hdf5.STATES: jnp.concatenate([s.data.qpos, s.data.qvel], -1).astype(jnp.float32),
            hdf5.ACTIONS: action.astype(jnp.float32),
            "live": ~s.done & (phase != expert_lib.START),
        }
        if wrist_renderer is not None:
            frame[hdf5.EYE_IN_HAND_RGB] = render_lib.render_batch(wrist_renderer, s.data)[0]
        return (env.step(s, executed), e, d, run_keys), frame

    @jax.jit
    def chunk(env_state, expert_state, drop, run_keys, t0):
        # the episode's drop is drawn once per chunk, not in every step of the scan
        plan = drop_plan(run_keys, drop_rate) if drop_rate > 0 else None
        (s, e, d, _), frames = jax.lax.scan(
            functools.partial(step, plan=plan),
            (env_state, expert_state, drop, run_keys),
            t0 + jnp.arange(steps, dtype=jnp.uint32),
        )
        return s, e, d, frames

    return chunk


def make_reset_fn(env: env_lib.Env):
    """Returns jit((episode_keys (B,), task_ids (B,)) -> (env_state, expert_state, run_keys)):
    each env's initial state and expert variation come from its own episode key."""

    def init_one(key, env_state):  # one env's expert variation, from its own key
        return _unone(expert_lib.expert_init(key, _one(env_state), env.control_hz))

    init = jax.vmap(init_one)

    @jax.jit
    def reset(episode_keys, task_ids):
        k = jax.vmap(lambda key: jax.random.split(key, 3))(episode_keys)
        qpos = jax.vmap(tasks.sample_init_qpos, in_axes=(None, 0, 0))(env.table, task_ids, k[:, 0])
        s = env.reset_to(qpos, task_ids)
        return s, init(k[:, 1], s), k[:, 2]

    return reset


def task_key(seed: int, name: str) -> jax.Array:
    """A task's key in a dataset of `seed`: by its name, so neither the other tasks chosen
    nor the task table's order change it."""
    return jax.random.fold_in(jax.random.key(seed), zlib.crc32(name.encode()))


@jax.jit
def episode_keys(task_keys: jax.Array, attempts: jax.Array) -> jax.Array:
    """(B,) task keys, (B,) uint32 attempt indices -> (B,) episode keys."""
    return jax.vmap(jax.random.fold_in)(task_keys, attempts)


def rollout_batch(
    reset_fn, chunk_fn, keys: jax.Array, task_ids: np.ndarray, max_steps: int
) -> tuple[list[dict[str, np.ndarray]], np.ndarray, np.ndarray]:
    """Runs one batch to completion (every env done, or max_steps); keys: (B,) episode keys.

    Returns (episodes, success, dropped): per env a dict of schema key -> (T_b, ...) numpy
    arrays (T_b = actions taken), (B,) bool success, and (B,) bool: the episode had its drop.
    """
    s, e, run_keys = reset_fn(keys, jnp.asarray(task_ids, jnp.int32))
    b = len(task_ids)
    d = no_drop(b)
    parts: list[list[dict]] = [[] for _ in range(b)]
    for i in range(math.ceil(max_steps / CHUNK_STEPS)):
        s, e, d, frames = chunk_fn(s, e, d, run_keys, jnp.uint32(i * CHUNK_STEPS))
        frames = jax.device_get(frames)
        live = frames.pop("live")  # (steps, B): one contiguous run per env (pause, episode)
        for j in np.flatnonzero(live.any(0)):
            parts[j].append({k: v[live[:, j], j] for k, v in frames.items()})
        if bool(jax.device_get(s.done).all()):
            break
    success = np.asarray(jax.device_get(s.success), bool)
    keys = [k for k in (*_FRAME_KEYS, hdf5.EYE_IN_HAND_RGB) if k in frames]
    episodes = [{k: np.concatenate([p[k] for p in ps]) for k in keys} if ps else {} for ps in parts]
    return episodes, success, np.asarray(jax.device_get(d.used), bool)


# ---- scheduling ----------------------------------------------------------------------------
def allocate(
    need: np.ndarray, attempts_left: np.ndarray, rate: np.ndarray, batch: int
) -> np.ndarray:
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


def required_keys(wrist: bool) -> tuple[str, ...]:
    """The keys every generated task file holds."""
    return hdf5.GENERATED_KEYS + ((hdf5.EYE_IN_HAND_RGB,) if wrist else ())


def _write_task(
    out: str,
    task: tasks.Task,
    demos: list[dict],
    env: env_lib.Env,
    counts: dict,
    seed: int,
    video: bool,
) -> dict:
    path = task_path(out, task)
    m = env.mj_model
    wrist = hdf5.EYE_IN_HAND_RGB in demos[0]
    cameras = [scene.CAMERA_NAME] + ([scene.WRIST_CAMERA_NAME] if wrist else [])
    hdf5.write_task_file(
        path,
        [_demo_record(d) for d in demos],
        problem_info={
            "problem_name": task.name,
            "domain_name": "oat_tabletop",
            "language_instruction": task.instruction,
        },
        env_args={
            "env_name": "oat_tabletop",
            "type": "mjx",
            "env_kwargs": {
                "camera_names": cameras,
                "camera_heights": env.image_size[0],
                "camera_widths": env.image_size[1],
                "control_freq": env.control_hz,
                "substeps": env.substeps,
            },
            "states_layout": {"qpos": int(m.nq), "qvel": int(m.nv)},
        },
        attrs={
            "task_name": task.name,
            "suite": task.suite,
            "task_index": task.index,
            "resolution": env.image_size[0],
            "seed": seed,
            "attempts": counts["attempts"],
            "successes": counts["successes"],
            "drops": counts["drops"],
        },
        required=required_keys(wrist),
    )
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
            "config data.generate.videos=False, eval --videos_per_task=0"
        ) from e


def write_mp4(path: str, frames: np.ndarray, fps: float) -> None:
    """(T, H, W, 3) uint8 -> H.264 mp4, atomically (temp file with an .mp4 suffix, renamed)."""
    import imageio.v2 as imageio

    require_video_writer()
    with fileio.atomic_path(path, suffix=".mp4") as tmp, warnings.catch_warnings():
        # ffmpeg runs as a subprocess; Python warns about fork under JAX's threads, but
        # the child execs ffmpeg at once and touches no JAX state.
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
        with imageio.get_writer(
            tmp, format="FFMPEG", fps=fps, macro_block_size=16, ffmpeg_log_level="error"
        ) as w:
            for f in frames:
                w.append_data(f)


def write_contact_sheet(
    path: str, frames: Sequence[np.ndarray], labels: Sequence[str], ncols: int = 10
) -> None:
    """First frames (H, W, 3) uint8, upscaled to >= SHEET_TILE px and labelled, in a grid."""
    import cv2

    tiles = []
    for im, label in zip(frames, labels):
        k = max(1, math.ceil(SHEET_TILE / im.shape[0]))
        tile = np.ascontiguousarray(np.repeat(np.repeat(im, k, 0), k, 1))
        cv2.putText(
            tile, label, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA
        )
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
def select_tasks(
    suites: Sequence[str] = tasks.SUITES, names: Sequence[str] | None = None
) -> list[tasks.Task]:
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
    return dict(
        suites=tuple(gen.suites),
        demos_per_task=gen.demos_per_task,
        resolution=gen.get("resolution", 0) or config.model.image_size,
        out=config.data.paths[0],
        seed=gen.seed,
        batch_size=gen.batch_size,
        videos=bool(gen.get("videos", True)),
        wrist=bool(gen.get("wrist", False)),
        drop_rate=float(gen.get("drop_rate", 0.0)),
    )


def generator_settings(**kwargs: Any) -> dict:
    """Every setting of a `generate` call, as recorded in `generation.json` and
    `dataset_info.json`; `DATA_SETTINGS` are the ones the data depends on. Takes `generate`'s
    keyword arguments; those not given take `generate`'s own defaults (read off its
    signature, so the record cannot drift from what a call does)."""
    call = inspect.signature(generate).bind_partial(**kwargs)
    call.apply_defaults()
    a = call.arguments
    return {
        "tasks": [t.name for t in select_tasks(a["suites"], a["task_names"])],
        "demos_per_task": int(a["demos_per_task"]),
        "resolution": int(a["resolution"]),
        "seed": int(a["seed"]),
        "max_attempts": float(a["max_attempts"]),
        "control_hz": float(a["control_hz"]),
        "seeding": SEEDING,
        "batch_size": int(a["batch_size"]),
        "videos": bool(a["videos"]),
        "wrist": bool(a["wrist"]),
        "start_pause": START_PAUSE,
        "drop_rate": float(a["drop_rate"]),
    }


def recorded_settings(out: str) -> tuple[str, dict] | None:
    """(file name, settings) a folder records: `dataset_info.json` (finished), else
    `generation.json` (interrupted); None when it has neither. A dataset_info.json older than
    the recorded settings gives the keys it has at top level."""
    for name in (hdf5.DATASET_INFO, MARKER):
        path = os.path.join(out, name)
        if not os.path.exists(path):
            continue
        try:
            with open(path) as f:
                info = json.load(f)
        except (OSError, ValueError) as e:
            raise DataError(f"{path} is not readable JSON ({e})") from None
        if "settings" in info:
            return name, info["settings"]
        old = {k: info[k] for k in DATA_SETTINGS if k in info}
        if isinstance(info.get("tasks"), dict):
            old["tasks"] = list(info["tasks"])
        return name, old
    return None


def settings_diff(recorded: dict, wanted: dict) -> list[str]:
    """'key: recorded vs wanted' for each `DATA_SETTINGS` key both record and that differ
    (task lists compare as sets: the order of suites changes no file; a key of
    `SETTING_DEFAULTS` missing from either reads as its default)."""
    out = []
    for k in DATA_SETTINGS:
        recorded_k = recorded.get(k, SETTING_DEFAULTS.get(k, _MISSING))
        wanted_k = wanted.get(k, SETTING_DEFAULTS.get(k, _MISSING))
        if recorded_k is _MISSING or wanted_k is _MISSING:
            continue
        a, b = recorded_k, wanted_k
        same = sorted(a) == sorted(b) if k == "tasks" else a == b
        if not same:
            if k == "tasks":
                a, b = _short(sorted(set(a) - set(b))), _short(sorted(set(b) - set(a)))
                out.append(f"tasks: only recorded {a}, only asked {b}")
            else:
                out.append(f"{k}: {a!r} recorded vs {b!r} asked")
    return out


def _short(names: list[str], n: int = 4) -> str:
    return (
        "["
        + ", ".join(names[:n])
        + (f", ... {len(names) - n} more" if len(names) > n else "")
        + "]"
    )


def check_settings(out: str, settings: dict, what: str = "this call") -> None:
    """Refuses (DataError, listing the differing keys) a folder recorded with other
    settings than `settings`."""
    rec = recorded_settings(out)
    if rec is None:
        return
    diff = settings_diff(rec[1], settings)
    if diff:
        raise DataError(
            f"{out} was generated with other settings than {what} "
            f"({os.path.join(out, rec[0])}): {'; '.join(diff)}; use another "
            "folder or the recorded settings"
        )


@functools.lru_cache(maxsize=2)
def _simulator(resolution: int, control_hz: float, wrist: bool = False, drop_rate: float = 0.0):
    """(env, reset_fn, chunk_fn) of one image size, control rate, camera set and drop rate: a
    second `generate` in the same process reuses the compiled rollout."""
    env = env_lib.Env(image_size=resolution, control_hz=control_hz)
    renderer = render_lib.Renderer(env.mj_model, resolution, resolution, scene.CAMERA_NAME)
    wrist_renderer = (
        render_lib.Renderer(env.mj_model, resolution, resolution, scene.WRIST_CAMERA_NAME)
        if wrist
        else None
    )
    chunk_fn = make_chunk_fn(env, renderer, wrist_renderer=wrist_renderer, drop_rate=drop_rate)
    return env, make_reset_fn(env), chunk_fn


def generate(
    suites: Sequence[str] = tasks.SUITES,
    demos_per_task: int = 50,
    resolution: int = 224,
    out: str = "data/sim",
    seed: int = 0,
    batch_size: int = 64,
    *,
    task_names: Sequence[str] | None = None,
    max_attempts: float = 3.0,
    control_hz: float = 10.0,
    videos: bool = True,
    wrist: bool = False,
    drop_rate: float = 0.0,
    overwrite: bool = False,
    progress: bool = True,
) -> dict:
    """Generates (or completes) a dataset; returns the summary also saved as dataset_info.json.

    Args:
      suites: suite names (tasks.SUITES); task_names: exact task names instead (e.g.
        ['spatial/0']).
      demos_per_task: successful demos to keep per task.
      resolution: square image size (px) of obs/agentview_rgb and obs/agentview_seg.
      out: output directory.
      seed: the dataset's seed (each episode's key derives from it, its task and its
        attempt index: `SEEDING`).
      batch_size: envs per batch (one compile; capped at the demos asked for).
      max_attempts: a task stops after max_attempts * demos_per_task episodes.
      videos: also write one mp4 per task; overwrite: redo tasks whose file exists (and
        accept a folder recorded with other settings).
      wrist: also render the gripper's eye-in-hand camera into obs/eye_in_hand_rgb
        (T, resolution, resolution, 3) uint8.
      drop_rate: the fraction of episodes in which the jaws are forced open once as the
        expert lifts or carries the object (`drop_step`); the expert picks it up again, and
        the recorded actions are the expert's, so demos teach the recovery, not the drop.
    Returns:
      {"tasks": {name: {"file", "instruction", "attempts", "successes", "kept", "drops",
       "success_rate", "mean_length", "status"}}, "totals": {...}, "settings", versions}.
      "drops" counts the kept demos with a drop in them.
    """
    if demos_per_task < 1:
        raise DataError(f"demos_per_task must be >= 1, got {demos_per_task}")
    if batch_size < 1 or resolution < 1 or max_attempts <= 0:
        raise DataError(
            f"batch_size, resolution and max_attempts must be positive; got "
            f"{batch_size}, {resolution}, {max_attempts}"
        )
    if not 0.0 <= drop_rate <= 1.0:
        raise DataError(f"drop_rate is a fraction of episodes in [0, 1], got {drop_rate}")
    if videos:  # fail now, not after the first task's simulation
        require_video_writer("generate's per-task videos")
    t_start = time.time()
    chosen = select_tasks(suites, task_names)
    settings = generator_settings(
        suites=suites,
        demos_per_task=demos_per_task,
        resolution=resolution,
        seed=seed,
        batch_size=batch_size,
        task_names=task_names,
        max_attempts=max_attempts,
        control_hz=control_hz,
        videos=videos,
        wrist=wrist,
        drop_rate=drop_rate,
    )
    if not overwrite:
        check_settings(out, settings)
    os.makedirs(out, exist_ok=True)
    if not os.path.exists(os.path.join(out, hdf5.DATASET_INFO)):
        _write_json(os.path.join(out, MARKER), {"settings": settings, "started": _now()})
    env, reset_fn, chunk_fn = _simulator(resolution, control_hz, bool(wrist), float(drop_rate))

    n = len(chosen)
    need = np.full(n, demos_per_task, np.int64)
    limit = math.ceil(max_attempts * demos_per_task)
    # issued: attempt indices handed out (each its own episode key); attempts / successes
    # count results in attempt order up to the task's last kept demo, so they do not depend
    # on how many extra attempts a batch happened to run.
    issued = np.zeros(n, np.int64)
    attempts, successes = np.zeros(n, np.int64), np.zeros(n, np.int64)
    drops = np.zeros(n, np.int64)  # kept demos with their drop
    kept: list[list[dict]] = [[] for _ in range(n)]
    report: dict[str, dict] = {}
    first_frames: dict[int, np.ndarray] = {}
    for i, task in enumerate(chosen):  # resume: keep valid files already written
        path = task_path(out, task)
        if os.path.exists(path) and not overwrite:
            summary = hdf5.validate(path, required=required_keys(wrist))
            tf = hdf5.TaskFile(path)
            need[i] = 0
            first_frames[i] = tf.read(0, hdf5.AGENTVIEW_RGB, 0)
            report[task.name] = {
                "file": os.path.relpath(path, out),
                "status": "existing",
                "kept": summary["num_demos"],
                "attempts": int(tf.attrs.get("attempts", 0)),
                "successes": int(tf.attrs.get("successes", 0)),
                "drops": int(tf.attrs.get("drops", 0)),
                "mean_length": float(np.mean(summary["lengths"])),
            }
            tf.close()

    # The batch depends on the call, not on what a resume has left: one compiled shape.
    batch = int(min(batch_size, n * demos_per_task))
    task_ids = np.array([tasks.task_id(t.name) for t in chosen], np.int64)
    t_keys = jnp.stack([task_key(seed, t.name) for t in chosen])
    max_steps = int(max(int(env.horizon[j]) for j in task_ids))

    def finish(i: int) -> dict:  # task i's file and report row, from its counts so far
        counts = attempts[i], successes[i], drops[i]
        return _finish(out, chosen[i], kept[i], env, *counts, seed, videos, first_frames, i)

    bar = None
    if progress and need.sum():
        from tqdm import tqdm

        bar = tqdm(total=int(need.sum()), unit="demo", desc="generate", file=sys.stderr)
    i_batch = 0
    while True:
        active = (need > 0) & (issued < limit)
        if not active.any():
            break
        rate = (successes + 1) / (attempts + 1)
        slots = allocate(np.where(active, need, 0), limit - issued, rate, batch)
        real = slots >= 0
        tix = np.maximum(slots, 0)
        attempt_ix = np.full(batch, _PAD_ATTEMPT, np.int64)
        for j in np.flatnonzero(real):  # consecutive attempt indices per task, in slot order
            attempt_ix[j] = issued[slots[j]]
            issued[slots[j]] += 1
        keys = episode_keys(t_keys[jnp.asarray(tix)], jnp.asarray(attempt_ix, jnp.uint32))
        episodes, success, dropped = rollout_batch(
            reset_fn, chunk_fn, keys, task_ids[tix], max_steps
        )
        i_batch += 1
        for slot, ep, ok, drop in zip(slots, episodes, success, dropped):
            if slot < 0 or need[slot] == 0:
                continue
            attempts[slot] += 1
            if ok and ep:
                successes[slot] += 1
                drops[slot] += bool(drop)
                kept[slot].append(ep)
                need[slot] -= 1
                if bar is not None:
                    bar.update(1)
        for i in np.unique(slots[real]):  # finished tasks go to disk now
            if (need[i] == 0 or issued[i] >= limit) and chosen[i].name not in report:
                report[chosen[i].name] = finish(i)
                kept[i] = []
        if bar is not None:
            bar.set_postfix(batches=i_batch, attempts=int(issued.sum()), tasks_done=len(report))
    if bar is not None:
        bar.close()
    for i, task in enumerate(chosen):  # tasks that never got a slot
        if task.name not in report:
            report[task.name] = finish(i)

    if first_frames:
        order = sorted(first_frames)
        write_contact_sheet(
            os.path.join(out, "contact_sheet.png"),
            [first_frames[i] for i in order],
            [chosen[i].name for i in order],
        )
    rows = [report[t.name] for t in chosen]
    for t, row in zip(chosen, rows):
        row["instruction"] = t.instruction
        row["success_rate"] = row["successes"] / row["attempts"] if row["attempts"] else None
    summary = {
        "format": "LIBERO HDF5 (oat_jax.data.hdf5), one file per task",
        "created": _now(),
        "suites": sorted({t.suite for t in chosen}),
        "resolution": resolution,
        "seed": seed,
        "demos_per_task": demos_per_task,
        "batch_size": batch,
        "max_attempts": max_attempts,
        "control_hz": control_hz,
        "elapsed_s": round(time.time() - t_start, 1),
        "settings": settings,
        "totals": {
            "tasks": n,
            "kept": int(sum(r["kept"] for r in rows)),
            "attempts": int(sum(r["attempts"] for r in rows)),
            "successes": int(sum(r["successes"] for r in rows)),
            "drops": int(sum(r["drops"] for r in rows)),
            "short_tasks": [t.name for t, r in zip(chosen, rows) if r["kept"] < demos_per_task],
        },
        "tasks": {t.name: r for t, r in zip(chosen, rows)},
        "versions": _versions(),
    }
    _write_json(os.path.join(out, hdf5.DATASET_INFO), summary)
    if os.path.exists(os.path.join(out, MARKER)):  # finished: dataset_info.json says so now
        os.remove(os.path.join(out, MARKER))
    return summary


def data_plan(config) -> str:
    """What `train.py` does with `data.paths[0]` when `data.generate.enabled`:
    'generate' into a folder that is absent (it creates it), holds an interrupted generation
    (MARKER) or that `data.generate.into_existing` names; 'use' a finished dataset (its
    dataset_info.json) or a folder of the user's own with task files (nothing is written
    there); 'none' when generation is off. Refuses (ConfigError / DataError), naming the
    folder and what is missing or which recorded settings differ from `data.generate.*`."""
    from oat_jax.cli import ConfigError

    gen = config.data.generate
    if not gen.enabled:
        return "none"
    if not gen.suites:
        raise ConfigError("data.generate.suites is empty")
    for s in gen.suites:
        if s not in tasks.SUITES:
            raise ConfigError(
                f"data.generate.suites: unknown suite {s!r}; expected some of {tasks.SUITES}"
            )
    for key in ("demos_per_task", "batch_size"):
        if gen[key] < 1:
            raise ConfigError(f"data.generate.{key} must be >= 1; got {gen[key]}")
    if gen.get("resolution", 0) < 0:
        raise ConfigError(f"data.generate.resolution must be >= 0; got {gen.resolution}")
    out = config.data.paths[0]
    settings = generator_settings(**config_kwargs(config))
    what = "data.generate.* (the config)"
    if os.path.exists(os.path.join(out, hdf5.DATASET_INFO)):
        check_settings(out, settings, what)
        return "use"
    if os.path.exists(os.path.join(out, MARKER)):
        check_settings(out, settings, what)
        return "generate"
    if not os.path.exists(out) or gen.get("into_existing", False):
        if os.path.exists(out) and not os.path.isdir(out):
            raise DataError(f"data.paths[0] {out} is a file; generation needs a folder")
        return "generate"
    if not os.path.isdir(out):
        raise DataError(f"data.paths[0] {out} is a file; generation needs a folder")
    if hdf5.find_task_files(out):
        import logging

        logging.getLogger(__name__).warning(
            "%s has no %s: a dataset of your own; training reads its task files and "
            "generates nothing",
            out,
            hdf5.DATASET_INFO,
        )
        return "use"
    raise DataError(
        f"data.paths[0] {out} exists but has no {hdf5.DATASET_INFO}, no {MARKER} and no "
        "*.hdf5 task files: not a dataset; name a new folder to generate one there, or set "
        "data.generate.into_existing=True to generate into this one"
    )


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


def _finish(
    out, task, demos, env, attempts, successes, drops, seed, videos, first_frames, i
) -> dict:
    row = {
        "attempts": int(attempts),
        "successes": int(successes),
        "kept": len(demos),
        "drops": int(drops),
    }
    if not demos:
        return {**row, "file": None, "status": "no successful demo", "mean_length": None}
    written = _write_task(out, task, demos, env, row, seed, videos)
    first_frames[i] = written["first_frame"]
    return {
        **row,
        "file": written["file"],
        "status": "written",
        "mean_length": float(np.mean([len(d[hdf5.ACTIONS]) for d in demos])),
    }


def main(argv: Sequence[str] | None = None) -> dict:
    p = argparse.ArgumentParser(
        prog="python -m oat_jax.sim.generate", description=__doc__.split("\n")[0]
    )
    p.add_argument("--suites", default=",".join(tasks.SUITES))
    p.add_argument("--tasks", default="", help="exact task names, e.g. spatial/0,goal/3")
    p.add_argument("--demos_per_task", type=int, default=50)
    p.add_argument("--resolution", type=int, default=224)
    p.add_argument("--out", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch_size", type=int, default=64)
    p.add_argument(
        "--max_attempts",
        type=float,
        default=3.0,
        help="episodes per task, as a multiple of demos_per_task",
    )
    p.add_argument("--control_hz", type=float, default=10.0)
    p.add_argument("--videos", type=int, default=1)
    p.add_argument("--wrist", type=int, default=0, help="also render the wrist camera")
    p.add_argument(
        "--drop_rate",
        type=float,
        default=0.0,
        help="fraction of episodes with the jaws forced open once while carrying (recoveries)",
    )
    p.add_argument("--overwrite", type=int, default=0)
    a = p.parse_args(argv)
    summary = generate(
        [s for s in a.suites.split(",") if s],
        a.demos_per_task,
        a.resolution,
        a.out,
        a.seed,
        a.batch_size,
        task_names=[t for t in a.tasks.split(",") if t] or None,
        max_attempts=a.max_attempts,
        control_hz=a.control_hz,
        videos=bool(a.videos),
        wrist=bool(a.wrist),
        drop_rate=a.drop_rate,
        overwrite=bool(a.overwrite),
    )
    tot = summary["totals"]
    print(
        f"kept {tot['kept']} demos of {tot['tasks']} tasks ({tot['successes']} successes in "
        f"{tot['attempts']} episodes) in {summary['elapsed_s']} s -> {a.out}"
        + (f"; {tot['drops']} kept demos recover from a drop" if a.drop_rate else "")
    )
    for name, r in summary["tasks"].items():
        rate = "-" if r["success_rate"] is None else f"{r['success_rate']:.2f}"
        print(
            f"  {name:12s} kept {r['kept']:3d}  attempts {r['attempts']:4d}  "
            f"success {rate}  {r['status']}"
        )
    if tot["short_tasks"]:
        print(f"short of {summary['demos_per_task']} demos: {', '.join(tot['short_tasks'])}")
    return summary


if __name__ == "__main__":
    from oat_jax import cli

    cli.run_main(main)
