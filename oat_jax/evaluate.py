"""Closed-loop evaluation in the MJX simulator: batched episodes, one fused jit per chunk.

    policy, config, meta = load_vla(checkpoint)
    spec = observe.obs_spec_from_config(config, meta)
    result = evaluate(vla_agent(policy), spec, EvalSettings(tasks=("spatial/0", ...)), out_dir)
    print(format_table(result.report))
    evaluate(expert_agent(), spec, settings)           # the scripted expert, same loop

Episodes: episode j of a task starts from `tasks.eval_init_states(task, n, init_seed)[j]`
(fixed, like LIBERO's init files). All episodes of a run are laid out in chunks of
`batch_size` envs (tasks mixed; the last chunk padded with copies whose results are
dropped). Each chunk runs in ONE jitted call, sharded over the local devices on the env
axis: a `lax.while_loop` over control steps whose body renders the agent view, builds the
policy's observation exactly as training's data pipeline did (`sim.observe.make_observe`),
computes the actions and steps the physics, until every env is done (success or its task's
horizon; `env.step` freezes finished envs) or `max_steps`. The first `video_slots` envs of
every chunk also record their frames, masks and keypoints for the mp4s; nothing else leaves
the device until the chunk ends. One compile serves every chunk.

Randomness: episode (task t, j) draws from `fold_in(fold_in(key(seed), t), j)` only, so an
episode's result does not depend on the chunk it runs in (the VLA is greedy, the expert's
noise comes from that key). Same seed, same numbers.

Outputs of `evaluate(..., out_dir)`: `report.json` (per task successes / rate / binomial SE,
the subgoal rate (partial credit: the fraction of a task's goals reached at some step), per
suite and overall means, env-steps/s, compile time, seed, checkpoint, config), one mp4
per recorded episode under `videos/` (raw frame | object masks + agent grid) and
`success_by_time.png` (success against time as a fraction of the horizon, per suite: is
the horizon what cuts episodes off?); `format_table(report)` is the console table.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import importlib.metadata
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from oat_jax import checkpoint as ckpt_lib
from oat_jax import fileio, viz
from oat_jax.models import action_heads as heads_lib
from oat_jax.observation import Observation
from oat_jax.policy import Policy, load_policy
from oat_jax.sim import env as env_lib
from oat_jax.sim import expert as expert_lib
from oat_jax.sim import generate, scene, tasks
from oat_jax.sim import render as render_lib
from oat_jax.sim.observe import ObsSpec, make_observe

REPORT_FILE = "report.json"
SUCCESS_PLOT = "success_by_time.png"
VIDEO_DIR = "videos"
VIDEO_MIN_SIDE = 256  # small frames are upscaled (nearest) to at least this height


# ============================================================================ agents
@dataclasses.dataclass(frozen=True)
class Agent:
    """A batched policy the rollout runs.

    name: 'vla' | 'expert' (reports).
    params: pytree passed into the jit (replicated over devices).
    init: (params, keys (B,) PRNG keys, State) -> carry.
    act: (params, carry, State, Observation | None (no tokens), ids (B, L), attn_mask (B, L))
      -> (carry, (B, 7)).
    needs_obs: act reads every env's observation (else only the video envs are rendered).
    prompt_tokens: host side, instructions -> (ids (B, L) int32, attn_mask (B, L) bool).
    lazy_obs: act gets a zero-argument function that renders the observation instead of
      the observation, and calls it only when it needs one (a chunked policy at its
      re-plans: the steps in between render nothing but the video envs).
    """

    name: str
    params: Any
    init: Callable[[Any, jax.Array, env_lib.State], Any]
    act: Callable[..., tuple[Any, jax.Array]]
    needs_obs: bool
    prompt_tokens: Callable[[Sequence[str]], tuple[np.ndarray, np.ndarray]]
    lazy_obs: bool = False


def vla_agent(
    policy: Policy,
    *,
    execute: int = 0,
    ensemble_coef: float | None = None,
    gripper_levels: tuple[float, ...] = (),
) -> Agent:
    """The VLA: `Policy.apply` on the observation (greedy decoding: no randomness).

    A chunked policy (K = `policy.chunk` > 1) runs receding-horizon: it re-plans every
    `execute` control steps (0: K) and applies the newest chunk's action for the step, or
    with `ensemble_coef` m ACT's temporal ensemble of every stored chunk covering the step
    (`action_heads.chunk_action`). The carry holds the chunks and the step index (all envs
    of a rollout step together); rendering and the policy run under a `lax.cond`
    (`Agent.lazy_obs`), so steps between re-plans cost neither. A one-action policy
    without ensembling renders and runs every step.
    The observation's proprio is the env's `(ee_pos, gripper_state)`, as the dataset's.
    gripper_levels: the executed gripper command snaps to the nearest of these
    (`action_heads.snap_gripper`, after ensembling); empty: as predicted.
    """
    snap = functools.partial(heads_lib.snap_gripper, levels=tuple(map(float, gripper_levels)))
    k = policy.chunk
    execute = execute or k
    heads_lib.check_execute(k, execute)
    slots = heads_lib.buffer_slots(k, execute, ensemble_coef is not None)

    def plan(params, state, obs, ids, attn_mask):
        grip = policy.needs_gripper
        # only what the tokenizer reads: an annotator fills nothing the observation has
        obs = obs.replace(
            object_masks=obs.object_masks if policy.needs_masks else None,
            gripper_kp=obs.gripper_kp if grip else None,
            gripper_valid=obs.gripper_valid if grip else None,
            ids=ids,
            attn_mask=attn_mask,
            proprio=jnp.concatenate([state.ee_pos, state.gripper_state], -1).astype(jnp.float32)
            if policy.cfg.proprio
            else None,
        )
        return policy.apply(params, obs)  # (B, K, 7)

    if k == 1 and ensemble_coef is None:

        def act(params, carry, state, obs, ids, attn_mask):
            return carry, snap(plan(params, state, obs, ids, attn_mask)[:, 0])

        return Agent(
            "vla", policy.state, lambda params, keys, state: (), act, True, policy.prompt_tokens
        )

    def init(params, keys, state):
        return jnp.int32(0), heads_lib.init_buffer(slots, keys.shape[0], k, 7)

    def act(params, carry, state, observe, ids, attn_mask):
        i, buf = carry
        buf = jax.lax.cond(
            i % execute == 0,
            lambda b: heads_lib.push_chunk(
                b, plan(params, state, observe(), ids, attn_mask), i, execute
            ),
            lambda b: b,
            buf,
        )
        return (i + 1, buf), snap(heads_lib.chunk_action(buf, i, execute, ensemble_coef))

    return Agent("vla", policy.state, init, act, True, policy.prompt_tokens, lazy_obs=True)


def _one_env_batches(tree):
    """(B, ...) leaves -> (B, 1, ...): vmapping over B then sees batches of one env."""
    return jax.tree.map(lambda x: x[:, None], tree)


def expert_agent(control_hz: float = 10.0) -> Agent:
    """The scripted expert (`sim.expert`), each env on its own episode key: the per-episode
    draws of `expert_init` come from the key, the action noise of step t from
    fold_in(key, t), so an episode does not depend on its batch."""

    def init(params, keys, state):
        es = jax.vmap(lambda k, s: expert_lib.expert_init(k, s, control_hz))(
            keys, _one_env_batches(state)
        )
        return jax.tree.map(lambda x: x[:, 0], es), keys

    def act(params, carry, state, obs, ids, attn_mask):
        es, keys = carry
        step_keys = jax.vmap(jax.random.fold_in)(keys, state.t)
        es, action = jax.vmap(expert_lib.expert_act)(
            _one_env_batches(es), _one_env_batches(state), step_keys
        )
        return (jax.tree.map(lambda x: x[:, 0], es), keys), action[:, 0]

    def prompt_tokens(instructions):
        n = len(instructions)
        return np.zeros((n, 1), np.int32), np.ones((n, 1), bool)

    return Agent("expert", (), init, act, False, prompt_tokens)


def episode_keys(seed: int, task_ids: np.ndarray, episodes: np.ndarray) -> jax.Array:
    """(B,) PRNG keys fold_in(fold_in(key(seed), task id), episode)."""
    base = jax.random.key(seed)
    return jax.vmap(lambda t, e: jax.random.fold_in(jax.random.fold_in(base, t), e))(
        jnp.asarray(task_ids, jnp.uint32), jnp.asarray(episodes, jnp.uint32)
    )


# ============================================================================ the rollout
class Rollout:
    """One jitted chunk of `batch` envs: reset, then while any env runs: observe, act, step.

    `rollout(params, qpos (B, nq), task_ids (B,), ids (B, L), attn_mask (B, L), keys (B,),
    limit)` with params = {'agent': agent.params, 'obs': annotator params or None} returns
    numpy arrays:
      success (B,) bool; steps (B,) int32 control steps taken; iterations () int32;
      reached (B, G) bool, which of the task's goals held at some control step of the
      episode (`State.goals` OR-ed over time; padding goals True);
      actions (T, B, 7) float32 and live (T, B) bool (env not done before step t);
      for the first `video_slots` envs: frames (T+1, V, S, S, 3) uint8, the observation at
      env time t (row `steps` is the final state; later rows repeat it), goals (T+1, V, G)
      bool (those holding at t), masks (T+1, V, N, K) float16 and keypoints (T+1, V, 3)
      [x, y, valid] float32 when the observation has them.
    T = max_steps (static buffers); `limit` <= T bounds this chunk's loop. One compile per
    Rollout; batch arrays are sharded over `mesh`'s 'envs' axis, params replicated.
    """

    def __init__(
        self,
        env: env_lib.Env,
        observe: Callable[[Any, env_lib.State], Observation],
        agent: Agent,
        *,
        batch: int,
        max_steps: int,
        video_slots: int = 0,
        mesh: Mesh | None = None,
    ):
        mesh = mesh or Mesh(np.asarray(jax.local_devices()), ("envs",))
        if batch % mesh.devices.size:
            raise ValueError(f"batch {batch} is not a multiple of the {mesh.devices.size} devices")
        if not 0 <= video_slots <= batch:
            raise ValueError(f"video_slots must be in [0, {batch}]; got {video_slots}")
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1; got {max_steps}")
        self.env, self.observe, self.agent, self.mesh = env, observe, agent, mesh
        self.batch, self.max_steps, self.video_slots = batch, max_steps, video_slots
        self._batch = NamedSharding(mesh, P("envs"))
        self._replicated = NamedSharding(mesh, P())
        self._jit = jax.jit(
            self._run, in_shardings=(self._replicated,) + (self._batch,) * 5 + (self._replicated,)
        )
        self._compiled = None
        self.compile_s = 0.0

    # ----------------------------------------------------------------- traced
    def _video(self, params, state: env_lib.State, obs: Observation | None) -> dict[str, jax.Array]:
        v = self.video_slots
        if obs is None:  # an agent without observations: render only the video envs
            obs = self.observe(params["obs"], jax.tree.map(lambda x: x[:v], state))
        rec = {"frames": obs.images[:v], "goals": state.goals[:v]}
        if obs.object_masks is not None:
            rec["masks"] = obs.object_masks[:v].astype(jnp.float16)
        if obs.gripper_kp is not None:
            rec["keypoints"] = jnp.concatenate(
                [obs.gripper_kp[:v], obs.gripper_valid[:v, None].astype(jnp.float32)], -1
            )
        return rec

    def _run(self, params, qpos, task_ids, ids, attn_mask, keys, limit):
        env, agent, t_max, v = self.env, self.agent, self.max_steps, self.video_slots
        s0 = env.reset_to(qpos, task_ids)
        b = qpos.shape[0]
        buf = {
            "actions": jnp.zeros((t_max, b, 7), jnp.float32),
            "live": jnp.zeros((t_max, b), bool),
        }
        if v:
            shapes = jax.eval_shape(lambda s: self._video(params, s, None), s0)
            buf.update({k: jnp.zeros((t_max + 1,) + x.shape, x.dtype) for k, x in shapes.items()})

        def body(c):
            i, s, carry, reached, buf = c
            if agent.lazy_obs:
                obs = None
                carry, action = agent.act(
                    params["agent"],
                    carry,
                    s,
                    lambda: self.observe(params["obs"], s),
                    ids,
                    attn_mask,
                )
            else:
                obs = self.observe(params["obs"], s) if agent.needs_obs else None
                carry, action = agent.act(params["agent"], carry, s, obs, ids, attn_mask)
            action = action.astype(jnp.float32)
            buf = dict(
                buf, actions=buf["actions"].at[i].set(action), live=buf["live"].at[i].set(~s.done)
            )
            if v:
                for k, x in self._video(params, s, obs).items():
                    buf[k] = buf[k].at[i].set(x)
            s = env.step(s, action)
            # a long task's first subgoal may be undone later: keep that it was reached
            return i + 1, s, carry, reached | s.goals, buf

        def cond(c):
            return (c[0] < limit) & ~jnp.all(c[1].done)

        carry0 = agent.init(params["agent"], keys, s0)
        i, s, _, reached, buf = jax.lax.while_loop(
            cond, body, (jnp.int32(0), s0, carry0, s0.goals, buf)
        )
        if v:  # the final state, after each env's last action
            for k, x in self._video(params, s, None).items():
                buf[k] = buf[k].at[i].set(x)
        return {"success": s.success, "steps": s.t, "iterations": i, "reached": reached, **buf}

    # ----------------------------------------------------------------- host
    def _put(self, params, qpos, task_ids, ids, attn_mask, keys, limit):
        b = self._batch
        if np.shape(qpos)[0] != self.batch:
            raise ValueError(f"this rollout runs {self.batch} envs; got {np.shape(qpos)[0]}")
        if not 1 <= int(limit) <= self.max_steps:
            raise ValueError(f"limit {limit} is outside [1, max_steps={self.max_steps}]")
        return (
            jax.device_put(params, self._replicated),
            jax.device_put(np.asarray(qpos, np.float32), b),
            jax.device_put(np.asarray(task_ids, np.int32), b),
            jax.device_put(np.asarray(ids, np.int32), b),
            jax.device_put(np.asarray(attn_mask, bool), b),
            jax.device_put(keys, b),
            jax.device_put(np.int32(limit), self._replicated),
        )

    def compile(self, *args) -> float:
        """Compiles for inputs like `args` (the call's); returns (and keeps) the seconds."""
        t0 = time.perf_counter()
        self._compiled = self._jit.lower(*self._put(*args)).compile()
        self.compile_s = time.perf_counter() - t0
        return self.compile_s

    @property
    def compiled(self) -> bool:
        return self._compiled is not None

    def __call__(self, *args) -> dict[str, np.ndarray]:
        if self._compiled is None:
            self.compile(*args)
        out = jax.device_get(self._compiled(*self._put(*args)))
        return {k: np.asarray(x) for k, x in out.items()}


# ============================================================================ the driver
@dataclasses.dataclass(frozen=True)
class EvalSettings:
    """One evaluation run.

    tasks: task names ('spatial/0', ...).
    episodes_per_task: n; the run covers init states first_episode .. first_episode + n - 1
      of `tasks.eval_init_states(task, ., init_seed)`.
    seed: episode randomness (the expert's); init_seed: which fixed init states.
    batch_size: envs per jitted chunk (capped at the episodes, rounded up to a multiple of
      the local devices).
    videos_per_task: the first episodes of each task recorded as mp4.
    max_steps: cap on control steps per episode (0: each task's horizon).
    horizon_scale: each task's horizon times this (`env.Env`): > 1 asks whether the
      episodes that fail would succeed given more time; the benchmark is at 1.
    """

    tasks: tuple[str, ...]
    episodes_per_task: int = 50
    first_episode: int = 0
    seed: int = 0
    init_seed: int = 0
    batch_size: int = 64
    videos_per_task: int = 2
    max_steps: int = 0
    control_hz: float = 10.0
    horizon_scale: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "tasks", tuple(self.tasks))
        if not self.tasks:
            raise ValueError("EvalSettings.tasks is empty")
        for name in self.tasks:
            tasks.get(name)  # an unknown name raises, naming it
        if len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"duplicate tasks in {self.tasks}")
        if self.episodes_per_task < 1 or self.batch_size < 1:
            raise ValueError(
                f"episodes_per_task ({self.episodes_per_task}) and batch_size "
                f"({self.batch_size}) must be >= 1"
            )
        if self.videos_per_task < 0 or self.max_steps < 0 or self.first_episode < 0:
            raise ValueError("videos_per_task, max_steps and first_episode must be >= 0")
        if not self.horizon_scale > 0:
            raise ValueError(f"horizon_scale must be > 0; got {self.horizon_scale}")

    def horizons(self, env: env_lib.Env) -> np.ndarray:
        """(n_tasks,) control steps each task's episodes may take."""
        h = np.asarray(env.horizon)[[tasks.task_id(n) for n in self.tasks]]
        return np.minimum(h, self.max_steps) if self.max_steps else h


@dataclasses.dataclass(frozen=True)
class Job:
    task: int  # index into EvalSettings.tasks
    episode: int  # 0 .. episodes_per_task - 1 (offset by first_episode)


def plan_chunks(
    n_tasks: int, episodes: int, videos_per_task: int, batch: int
) -> tuple[list[list[Job | None]], int]:
    """Lays every (task, episode) out in chunks of `batch` slots (None = padding).

    The episodes to record (the first `videos_per_task` of each task) are spread over the
    chunks, at most V per chunk and in its first V slots: V is static, so one compiled
    rollout records the same few slots of every chunk. Returns (chunks, V).
    """
    n_vid = min(videos_per_task, episodes)
    vids = [Job(t, e) for t in range(n_tasks) for e in range(n_vid)]
    rest = [Job(t, e) for t in range(n_tasks) for e in range(n_vid, episodes)]
    n_chunks = math.ceil(n_tasks * episodes / batch)
    v = math.ceil(len(vids) / n_chunks)
    chunks: list[list[Job | None]] = []
    for c in range(n_chunks):
        chunk: list[Job | None] = list(vids[c * v : (c + 1) * v])
        take = batch - len(chunk)
        chunk += rest[:take]
        rest = rest[take:]
        chunks.append(chunk + [None] * (batch - len(chunk)))
    return chunks, v


@dataclasses.dataclass
class Episodes:
    """Raw results. success, steps: (n_tasks, n_episodes); goals: (n_tasks, n_episodes, G)
    bool, the goals reached at some step (`Rollout`); actions[t][e]: (steps, 7) float32;
    videos: {(task index, episode): {frames, goals, masks?, keypoints?}} numpy, (steps + 1, ...);
    timing: compile_s, run_s, env_steps (control steps of real episodes), env_steps_per_s,
    slot_steps_per_s (every slot of every loop iteration, padding and finished envs too),
    chunks, batch_size, video_slots, devices, device_kind."""

    success: np.ndarray
    steps: np.ndarray
    goals: np.ndarray
    actions: list[list[np.ndarray]]
    videos: dict[tuple[int, int], dict[str, np.ndarray]]
    timing: dict[str, Any]


def build_rollout(
    agent: Agent, spec: ObsSpec, settings: EvalSettings, *, annotator=None, mesh: Mesh | None = None
) -> Rollout:
    """The Rollout `run_episodes` would build for these settings (reusable across runs
    whose batch, horizon and video slots fit)."""
    mesh = mesh or Mesh(np.asarray(jax.local_devices()), ("envs",))
    n_dev = mesh.devices.size
    total = len(settings.tasks) * settings.episodes_per_task
    batch = -(-min(settings.batch_size, total) // n_dev) * n_dev
    _, v = plan_chunks(
        len(settings.tasks), settings.episodes_per_task, settings.videos_per_task, batch
    )
    env = env_lib.Env(
        image_size=spec.render_size,
        control_hz=settings.control_hz,
        horizon_scale=settings.horizon_scale,
    )
    renderer = render_lib.Renderer(
        env.mj_model, spec.render_size, spec.render_size, scene.CAMERA_NAME
    )
    observe = make_observe(
        spec, renderer, env.info.geom_object, None if annotator is None else annotator.apply_fn
    )
    return Rollout(
        env,
        observe,
        agent,
        batch=batch,
        max_steps=int(settings.horizons(env).max()),
        video_slots=v,
        mesh=mesh,
    )


def run_episodes(
    agent: Agent,
    spec: ObsSpec,
    settings: EvalSettings,
    *,
    annotator=None,
    init_states: Sequence[np.ndarray] | None = None,
    rollout: Rollout | None = None,
    progress: bool = True,
) -> Episodes:
    """Runs every episode of `settings` (see the module docstring).

    annotator: an `annotate.Annotator` for ObsSpec sources 'annotator'.
    init_states: per task `(n, nq)` initial qpos instead of the fixed eval states.
    rollout: a Rollout to reuse (`build_rollout`); its batch decides the chunks.
    """
    names, n_ep, first = settings.tasks, settings.episodes_per_task, settings.first_episode
    task_objs = [tasks.get(n) for n in names]
    ids_of = np.array([tasks.task_id(n) for n in names], np.int32)
    if init_states is None:
        init_states = [
            tasks.eval_init_states(t, first + n_ep, settings.init_seed)[first:] for t in task_objs
        ]
    init_states = [np.asarray(q, np.float32) for q in init_states]
    for name, q in zip(names, init_states):
        if q.ndim != 2 or q.shape[0] < n_ep:
            raise ValueError(f"init states of {name} must be (>= {n_ep}, nq); got {q.shape}")
    if rollout is None:
        rollout = build_rollout(agent, spec, settings, annotator=annotator)
    chunks, v = plan_chunks(len(names), n_ep, settings.videos_per_task, rollout.batch)
    horizon = settings.horizons(rollout.env)
    if rollout.env.horizon_scale != settings.horizon_scale:
        raise ValueError(
            f"the rollout runs horizons x {rollout.env.horizon_scale}; these settings ask"
            f" for x {settings.horizon_scale}"
        )
    if rollout.max_steps < horizon.max() or rollout.video_slots < v:
        raise ValueError(
            f"the rollout holds {rollout.max_steps} steps and {rollout.video_slots}"
            f" video slots; this run needs {horizon.max()} and {v}"
        )
    params = {"agent": agent.params, "obs": None if annotator is None else annotator.params}

    success = np.zeros((len(names), n_ep), bool)
    steps = np.zeros((len(names), n_ep), np.int32)
    goals = np.zeros((len(names), n_ep, tasks.MAX_GOALS), bool)
    actions: list[list[Any]] = [[None] * n_ep for _ in names]
    videos: dict[tuple[int, int], dict[str, np.ndarray]] = {}

    def chunk_inputs(chunk):
        real = [j for j in chunk if j is not None]
        jobs = [j if j is not None else real[0] for j in chunk]  # padding repeats a real env
        t_idx = np.array([j.task for j in jobs])
        e_idx = np.array([j.episode for j in jobs])
        qpos = np.stack([init_states[t][e] for t, e in zip(t_idx, e_idx)])
        ids, mask = agent.prompt_tokens([task_objs[t].instruction for t in t_idx])
        keys = episode_keys(settings.seed, ids_of[t_idx], first + e_idx)
        return params, qpos, ids_of[t_idx], ids, mask, keys, int(horizon[t_idx].max())

    if not rollout.compiled:
        rollout.compile(*chunk_inputs(chunks[0]))
    env_steps = slot_steps = 0
    run_s = 0.0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(chunks), unit="chunk", desc=f"eval {agent.name}", file=sys.stderr)
    for chunk in chunks:
        args = chunk_inputs(chunk)
        t0 = time.perf_counter()
        out = rollout(*args)
        run_s += time.perf_counter() - t0
        slot_steps += int(out["iterations"]) * rollout.batch
        for slot, job in enumerate(chunk):
            if job is None:
                continue
            n = int(out["steps"][slot])
            success[job.task, job.episode] = out["success"][slot]
            steps[job.task, job.episode] = n
            goals[job.task, job.episode] = out["reached"][slot]
            actions[job.task][job.episode] = out["actions"][:n, slot]
            env_steps += n
            if slot < v and job.episode < settings.videos_per_task:
                videos[(job.task, job.episode)] = {
                    k: out[k][: n + 1, slot]
                    for k in ("frames", "goals", "masks", "keypoints")
                    if k in out
                }
        if bar is not None:
            bar.update(1)
            bar.set_postfix(successes=int(success.sum()))
    if bar is not None:
        bar.close()
    timing = {
        "compile_s": rollout.compile_s,
        "run_s": run_s,
        "env_steps": env_steps,
        "env_steps_per_s": env_steps / run_s if run_s else 0.0,
        "slot_steps_per_s": slot_steps / run_s if run_s else 0.0,
        "chunks": len(chunks),
        "batch_size": rollout.batch,
        "video_slots": v,
        "devices": int(rollout.mesh.devices.size),
        "device_kind": rollout.mesh.devices.flat[0].device_kind,
    }
    return Episodes(success, steps, goals, actions, videos, timing)


# ============================================================================ reports
def binomial_se(successes: int, n: int) -> float:
    """Standard error sqrt(p (1 - p) / n) of the success rate p = successes / n."""
    p = successes / n
    return math.sqrt(p * (1.0 - p) / n)


# Fractions of a task's (unscaled) horizon at which `summarize` reads the success rate.
TIME_FRACTIONS = (0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0)


def success_within(
    success: np.ndarray, steps: np.ndarray, horizon: float, fractions: Sequence[float]
) -> list[float]:
    """The fraction of episodes that succeeded within f * horizon control steps, per f.

    success, steps: (n_episodes,) as `Episodes` (an episode ends at its success step)."""
    ok, n = np.asarray(success, bool), np.asarray(steps)
    return [float(np.mean(ok & (n <= f * horizon + 1e-9))) for f in fractions]


def _mean_of(rows: list[dict]) -> dict:
    """Mean of task rates; its SE treats tasks as independent: sqrt(sum_i se_i^2) / T."""
    out = {
        "tasks": len(rows),
        "episodes": int(sum(r["episodes"] for r in rows)),
        "successes": int(sum(r["successes"] for r in rows)),
        "success_rate": float(np.mean([r["success_rate"] for r in rows])),
        "se": math.sqrt(sum(r["se"] ** 2 for r in rows)) / len(rows),
    }
    if all("subgoal_rate" in r for r in rows):
        out["subgoal_rate"] = float(np.mean([r["subgoal_rate"] for r in rows]))
    if all("success_within" in r for r in rows):
        out["success_within"] = np.mean([r["success_within"] for r in rows], 0).tolist()
    return out


def summarize(
    names: Sequence[str],
    success: np.ndarray,
    steps: np.ndarray,
    goals: np.ndarray | None = None,
    *,
    control_hz: float = env_lib.TASK_HZ,
    horizon_scale: float = 1.0,
) -> dict:
    """{'tasks': per task row, 'suites': per suite mean, 'overall': mean over all tasks,
    'time_fractions': the f of each success_within}.

    success, steps: (n_tasks, n_episodes). A task row: episodes, successes, success_rate,
    se (`binomial_se`), mean_steps, horizon (at 10 Hz, unscaled), success_by_episode,
    steps_by_episode and success_within (the rate of success within f of the task's
    unscaled horizon, for each f of TIME_FRACTIONS up to `horizon_scale`: still rising at
    1 means more time would add successes). Suite and overall rates are means of their
    tasks' rates (LIBERO's convention), SE as `_mean_of`.
    goals: (n_tasks, n_episodes, >= G) bool, the goals reached at some step (`Episodes`);
    adds to a task row subgoals (its G goals), subgoal_rates (G,) (the fraction of episodes
    that reached goal g) and subgoal_rate (the mean fraction of its goals an episode
    reached: partial credit on the long suite; equals success_rate for one-goal tasks),
    and subgoal_rate to the suite and overall means."""
    success, steps = np.asarray(success, bool), np.asarray(steps)
    if goals is not None:
        goals = np.asarray(goals, bool)
        if goals.shape[:2] != success.shape or goals.ndim != 3:
            raise ValueError(f"goals must be {success.shape + ('G',)}; got {goals.shape}")
    fractions = [f for f in TIME_FRACTIONS if f <= horizon_scale + 1e-9]
    if horizon_scale not in fractions:
        fractions.append(float(horizon_scale))
    rows = {}
    for i, (name, ok, n) in enumerate(zip(names, success, steps)):
        task = tasks.get(name)
        k, e = int(ok.sum()), len(ok)
        horizon = task.horizon * control_hz / env_lib.TASK_HZ
        rows[name] = {
            "suite": task.suite,
            "instruction": task.instruction,
            "episodes": e,
            "successes": k,
            "success_rate": k / e,
            "se": binomial_se(k, e),
            "mean_steps": float(np.mean(n)),
            "horizon": task.horizon,
            "success_by_episode": ok.astype(int).tolist(),
            "steps_by_episode": n.astype(int).tolist(),
            "success_within": success_within(ok, n, horizon, fractions),
        }
        if goals is not None:
            reached = goals[i, :, : len(task.goals)]
            rows[name].update(
                subgoals=len(task.goals),
                subgoal_rates=reached.mean(0).tolist(),
                subgoal_rate=float(reached.mean()),
            )
    suites = {
        s: _mean_of([r for r in rows.values() if r["suite"] == s])
        for s in dict.fromkeys(r["suite"] for r in rows.values())
    }
    return {
        "tasks": rows,
        "suites": suites,
        "overall": _mean_of(list(rows.values())),
        "time_fractions": fractions,
    }


def compare_to_generation(report: dict, dataset_info: dict) -> list[str]:
    """Adds each task's generation success rate (`sim/generate.py`'s dataset_info.json) to
    its report row; returns the tasks whose rates differ by more than 3 combined SEs."""
    off = []
    for name, row in report["tasks"].items():
        g = dataset_info.get("tasks", {}).get(name)
        if not g or not g.get("attempts"):
            continue
        rate, se = g["successes"] / g["attempts"], binomial_se(g["successes"], g["attempts"])
        row["generation_success_rate"], row["generation_se"] = rate, se
        row["generation_episodes"] = g["attempts"]
        if abs(row["success_rate"] - rate) > 3 * math.hypot(row["se"], se) + 1e-9:
            off.append(name)
    report["generation_mismatch"] = off
    return off


def format_table(report: dict) -> str:
    """The console table: one row per task, then per suite and overall, then speed."""
    gen = any("generation_success_rate" in r for r in report["tasks"].values())
    sub = all("subgoal_rate" in r for r in report["tasks"].values())
    head = f"{'task':<11} {'success':>9} {'rate':>6} {'± se':>6} {'steps':>6}"
    head += f" {'goals':>6}" if sub else ""
    lines = [head + ("  generation" if gen else "") + "  instruction"]
    for name, r in report["tasks"].items():
        line = (
            f"{name:<11} {r['successes']:>4}/{r['episodes']:<4} {r['success_rate']:>6.3f} "
            f"{r['se']:>6.3f} {r['mean_steps']:>6.1f}"
        )
        line += f" {r['subgoal_rate']:>6.3f}" if sub else ""
        if gen:
            g = r.get("generation_success_rate")
            line += f"  {'-':>10}" if g is None else f"  {g:>6.3f}±{r['generation_se']:.2f}"
        lines.append(line + f"  {r['instruction'][:56]}")
    lines.append("")
    for s, r in list(report["suites"].items()) + [("overall", report["overall"])]:
        goals = f"  goals {r['subgoal_rate']:.3f}" if "subgoal_rate" in r else ""
        lines.append(
            f"{s:<11} {r['successes']:>4}/{r['episodes']:<4} {r['success_rate']:>6.3f} "
            f"{r['se']:>6.3f}  ({r['tasks']} tasks){goals}"
        )
    if "time_fractions" in report and "success_within" in report["overall"]:
        fr = report["time_fractions"]
        lines.append(
            f"\n{'success by':<11} " + " ".join(f"{f:>5.2f}h" for f in fr) + "  (h: the horizon)"
        )
        for s, r in list(report["suites"].items()) + [("overall", report["overall"])]:
            lines.append(f"{s:<11} " + " ".join(f"{x:>6.3f}" for x in r["success_within"]))
    t = report.get("timing")
    if t:
        lines.append(
            f"\n{t['env_steps_per_s']:.1f} env-steps/s: {t['env_steps']} control steps "
            f"in {t['run_s']:.1f} s (+ compile {t['compile_s']:.1f} s), "
            f"{t['chunks']} chunk(s) of {t['batch_size']} envs on {t['devices']} "
            f"{t['device_kind']} device(s)"
        )
    if report.get("generation_mismatch"):
        lines.append(
            "differs from generation by > 3 SE: " + ", ".join(report["generation_mismatch"])
        )
    return "\n".join(lines)


def success_curve(report: dict, points: int = 121) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(t (points,) in units of the unscaled horizon, {suite or 'overall': (points,)}): the
    mean over a suite's tasks of the fraction of episodes that succeeded by t, from the task
    rows' steps_by_episode and success_by_episode (report: `summarize`'s, with settings)."""
    scale = max(report.get("time_fractions") or [1.0])
    t = np.linspace(0.0, scale, points)
    hz = report.get("settings", {}).get("control_hz", env_lib.TASK_HZ)
    per_task = {}
    for name, r in report["tasks"].items():
        horizon = r["horizon"] * hz / env_lib.TASK_HZ
        per_task[name] = np.asarray(
            success_within(r["success_by_episode"], r["steps_by_episode"], horizon, t)
        )
    curves = {}
    for s in report["suites"]:
        curves[s] = np.mean([c for k, c in per_task.items() if report["tasks"][k]["suite"] == s], 0)
    curves["overall"] = np.mean(list(per_task.values()), 0)
    return t, curves


def plot_success_by_time(report: dict, png_path: str) -> str:
    """Success against time as a fraction of the horizon, one line per suite and overall
    (`success_curve`); a curve still rising at 1 says the horizon cuts successes off.
    Written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, curves = success_curve(report)
    fig, ax = plt.subplots(figsize=(5.2, 3.4))
    if len(curves) == 2:  # one suite: its curve is the overall one
        curves.pop("overall")
    for name, c in curves.items():
        ax.plot(t, c, lw=2.0 if name == "overall" else 1.2, label=name)
    ax.axvline(1.0, color="k", lw=0.8, ls="--")
    ax.set_xlabel("time / the task's horizon")
    ax.set_ylabel("success rate")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with fileio.atomic_path(png_path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return png_path


def write_json(path: str, obj: Any) -> None:
    """Atomic JSON write."""
    fileio.write_json(path, obj)


# ============================================================================ videos
def video_frames(
    rec: dict[str, np.ndarray], spec: ObsSpec, caption: str = "", n_goals: int = 0
) -> np.ndarray:
    """One episode's mp4 frames: the policy's image | the same with the object masks and the
    agent grid drawn (`viz`), both upscaled (nearest, factor k) to >= VIDEO_MIN_SIDE px.

    rec: frames (T, S, S, 3) uint8, optional goals (T, G) bool, masks (T, N, K), keypoints
    (T, 3). With a caption, each frame's reads "<caption> t=<t>", plus "goals <k>/<n_goals>"
    (goals reached by t) for a task of n_goals > 1 goals. Returns (T, S*k, 2*S*k, 3) uint8."""
    import cv2

    frames = rec["frames"]
    reached = None
    if n_goals > 1 and "goals" in rec:
        reached = np.logical_or.accumulate(rec["goals"][:, :n_goals], axis=0).sum(1)
    k = max(1, math.ceil(VIDEO_MIN_SIDE / frames.shape[1]))
    colors = None
    if "masks" in rec:
        colors = viz.PALETTE[np.arange(rec["masks"].shape[1]) % len(viz.PALETTE)].copy()
        if spec.masks == "oracle":  # slot 0 is the background: darken it, colour the rest
            colors[0] = 0
    out = []
    for t, im in enumerate(frames):
        big = np.ascontiguousarray(np.repeat(np.repeat(im, k, 0), k, 1))
        over = big
        if "masks" in rec:
            over = viz.overlay_masks(
                big, rec["masks"][t].astype(np.float32), 0.45, grid_hw=spec.grid, colors=colors
            )
        if "keypoints" in rec:
            kp = rec["keypoints"][t]
            over = viz.draw_agent_grid(
                over,
                kp[:2] * k,
                bool(kp[2] > 0.5),
                spec.patch_size * k,
                spec.grid_size,
                thickness=max(1, k // 2),
            )
        frame = np.concatenate([big, over], axis=1)
        if caption:
            text = f"{caption} t={t}"
            if reached is not None:
                text += f" goals {reached[t]}/{n_goals}"
            cv2.putText(
                frame,
                text,
                (4, 14),
                cv2.FONT_HERSHEY_SIMPLEX,
                0.45,
                (255, 255, 255),
                1,
                cv2.LINE_AA,
            )
        out.append(frame)
    return np.stack(out)


def write_videos(
    out_dir: str, episodes: Episodes, settings: EvalSettings, spec: ObsSpec
) -> dict[str, list[str]]:
    """One mp4 per recorded episode (atomic writes), named
    videos/<suite>/<index>_<instruction>_ep<j>_<success|failure>.mp4; returns the paths
    relative to out_dir, per task."""
    written: dict[str, list[str]] = {}
    for (t, e), rec in sorted(episodes.videos.items()):
        name = settings.tasks[t]
        result = "success" if episodes.success[t, e] else "failure"
        j = settings.first_episode + e
        task = tasks.get(name)
        rel = os.path.join(VIDEO_DIR, f"{generate.task_stem(task)}_ep{j:02d}_{result}.mp4")
        generate.write_mp4(
            os.path.join(out_dir, rel),
            video_frames(rec, spec, f"{name} ep{j} {result}", n_goals=len(task.goals)),
            fps=settings.control_hz,
        )
        written.setdefault(name, []).append(rel)
    return written


# ============================================================================ entry points
@dataclasses.dataclass
class EvalResult:
    report: dict  # what report.json holds
    episodes: Episodes  # raw per-episode arrays
    rollout: Rollout  # the compiled rollout (reusable by run_episodes / evaluate)


def _versions() -> dict[str, str]:
    out = {}
    for pkg in ("oat-jax", "jax", "jaxlib", "flax", "mujoco", "mujoco-mjx"):
        try:
            out[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            out[pkg] = "unknown"
    return out


def evaluate(
    agent: Agent,
    spec: ObsSpec,
    settings: EvalSettings,
    out_dir: str | None = None,
    *,
    annotator=None,
    info: dict | None = None,
    dataset_info: dict | None = None,
    rollout: Rollout | None = None,
    progress: bool = True,
) -> EvalResult:
    """Runs the episodes; builds the report (`summarize` + timing + settings + `info`, e.g.
    the checkpoint); with `dataset_info` compares to generation (`compare_to_generation`);
    with `out_dir` writes the videos and `report.json` there."""
    if out_dir is not None and settings.videos_per_task:  # fail before the rollouts
        generate.require_video_writer("eval videos (videos_per_task > 0)")
    rollout = rollout or build_rollout(agent, spec, settings, annotator=annotator)
    episodes = run_episodes(
        agent, spec, settings, annotator=annotator, rollout=rollout, progress=progress
    )
    report = summarize(
        settings.tasks,
        episodes.success,
        episodes.steps,
        episodes.goals,
        control_hz=settings.control_hz,
        horizon_scale=settings.horizon_scale,
    )
    report.update(
        policy=agent.name,
        settings=dataclasses.asdict(settings),
        obs=dataclasses.asdict(spec),
        timing=episodes.timing,
        **(info or {}),
    )
    if dataset_info is not None:
        compare_to_generation(report, dataset_info)
    report["created"] = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    report["versions"] = _versions()
    if out_dir is not None:
        for name, paths in write_videos(out_dir, episodes, settings, spec).items():
            report["tasks"][name]["videos"] = paths
        report["success_by_time_plot"] = plot_success_by_time(
            report, os.path.join(out_dir, SUCCESS_PLOT)
        )
        write_json(os.path.join(out_dir, REPORT_FILE), report)
    return EvalResult(report, episodes, rollout)


def load_vla(
    checkpoint: str, *, step: int | None = None, expect_model=None, instructions: Sequence[str] = ()
) -> tuple[Policy, Any, dict]:
    """(Policy, training config, meta) of a `train.py` VLA checkpoint.

    Refuses (`checkpoint.CheckpointError`, saying why) a checkpoint without norm statistics
    or tokenizer, of another stage, or whose `config.model` differs from `expect_model`.
    The prompt length covers `instructions` (left padding changes no logit)."""
    import ml_collections

    from oat_jax.text import PROMPT_MULTIPLE, Tokenizer, round_up

    meta = ckpt_lib.load_meta(checkpoint, step)
    config = ml_collections.ConfigDict(meta.get("config", {}))
    stage = config.get("stage", "vla")
    if stage != "vla":
        raise ckpt_lib.CheckpointError(f"{checkpoint} is a {stage!r} checkpoint, not a VLA")
    if not meta.get("norm_stats"):
        raise ckpt_lib.CheckpointError(
            f"{checkpoint} holds no action norm statistics; a "
            "policy cannot unnormalise its actions without them"
        )
    prompt_len = int(config.get("tokenizer", {}).get("max_len", 0) or 64)
    tok = ckpt_lib.load_tokenizer_proto(checkpoint, step)
    if tok is not None and instructions:
        need = Tokenizer.from_bytes(*tok).max_prompt_len(instructions)
        prompt_len = max(prompt_len, round_up(need, PROMPT_MULTIPLE))
    policy = load_policy(checkpoint, step=step, expect_model=expect_model, prompt_len=prompt_len)
    return policy, config, meta


__all__ = [
    "Agent",
    "vla_agent",
    "expert_agent",
    "episode_keys",
    "Rollout",
    "EvalSettings",
    "plan_chunks",
    "Episodes",
    "build_rollout",
    "run_episodes",
    "binomial_se",
    "summarize",
    "compare_to_generation",
    "format_table",
    "write_json",
    "video_frames",
    "write_videos",
    "EvalResult",
    "evaluate",
    "load_vla",
]
