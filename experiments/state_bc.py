"""Behaviour cloning on ground-truth simulator state: the data-side ceiling of image policies.

    python -m experiments.state_bc --demos=DIR --chunk=8 --execute=4 --steps=6000 \\
        --suites=spatial,object,goal,long --episodes_per_task=10 --out=runs/state_bc.jsonl
    python -m experiments.state_bc --collect=20 --expert=no_noise ...     # demos made here
    python -m experiments.state_bc --collect=20 --variants='base:;k1:chunk=1,execute=1'

A small MLP maps the simulator state (qpos, qvel, task one-hot, optionally the last
`--history` executed actions and the episode time) to a chunk of `--chunk` future actions,
trained with L1 (or L2) on normalised actions, or with flow matching (`--loss=flow`: the MLP
is a velocity field sampled from noise in FLOW_STEPS Euler steps, as pi0's action expert).
It is evaluated in closed loop with the project's own rollout (`oat_jax.evaluate.
run_episodes`: the fixed eval init states, each task's horizon, `env.step`'s clipping) by
a state agent that renders nothing: it queries the MLP every `--execute` steps and plays the
chunk's actions in between (receding horizon), optionally binarising the gripper command at
0. One JSON row per run goes to `--out` (settings, per-suite success with its binomial SE,
the goals reached per task, training loss, timings, device).

Demos: `--demos=DIR` reads a generated dataset's task files (`states` = [qpos, qvel],
`actions`, the task from the file's `task_name`); `--collect=N` instead runs the scripted
expert here (no rendering) until each task has N successful episodes, with `--expert`
full (as `oat_jax.sim.generate`), no_noise (the per-step Gaussian action noise off) or fixed
(no noise and no per-episode variation: start delay, speed gain, hover height, offsets and
wait times at their mid values). Collection init states come from `--data_seed`, never from
the eval states.

Every variant of one call shares one compiled rollout: features, chunk length and execute
count are padded to fixed maxima (`MAX_HISTORY`, `MAX_CHUNK`) and switched by masks and
traced parameters, so only the MLP's width / depth change its shapes.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import shlex
import sys
import time
import zlib
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from oat_jax import fileio
from oat_jax.data import hdf5
from oat_jax.sim import env as env_lib
from oat_jax.sim import expert as expert_lib
from oat_jax.sim import tasks

MAX_CHUNK = 16  # predicted actions per query (the model's output, masked to --chunk)
MAX_HISTORY = 4  # previous executed actions the features can hold
TIME_SCALE = 240.0  # episode step -> feature (the longest horizon at 10 Hz)
GROUPS = ("state", "task", "history", "time", "phase")
N_PHASES = 15  # expert_lib's phase constants (START .. P_LIFTOFF)
PHASE_NAMES = (
    "start",
    "approach",
    "descend",
    "grasp",
    "lift",
    "carry",
    "lower",
    "release",
    "retreat",
    "hold",
    "done",
    "push_approach",
    "push_descend",
    "push",
    "push_liftoff",
)
TIMER_SCALE = 40.0
EXPERT_MODES = ("full", "no_noise", "fixed")
STD_FLOOR = 1e-2  # constant inputs (parked objects, unused action dims) normalise to 0
FLOW_STEPS = 10  # Euler steps of the flow head's sampler (pi0 uses 10)
LOSSES = ("l1", "l2", "flow")


# ============================================================================ data
@dataclasses.dataclass
class Demos:
    """Episodes of one dataset. task_ids (E,) int; qpos[e] (T_e, nq), qvel[e] (T_e, nv),
    actions[e] (T_e, 7): obs[t] is the state in which actions[t] was taken."""

    task_ids: np.ndarray
    qpos: list[np.ndarray]
    qvel: list[np.ndarray]
    actions: list[np.ndarray]
    phase: list[np.ndarray] | None = None  # (T_e, 3) expert [phase, subgoal, timer] (collect)

    def _first(self, per_task: int) -> np.ndarray:
        """(E,) bool: the episode is among the first `per_task` of its task."""
        rank = np.array([np.sum(self.task_ids[:i] == t) for i, t in enumerate(self.task_ids)])
        return rank < per_task

    def take(self, per_task: int) -> Demos:
        """The first `per_task` episodes of each task."""
        return self._subset(np.flatnonzero(self._first(per_task)).tolist())

    def rest(self, per_task: int) -> Demos:
        """The episodes `take(per_task)` leaves out (held out for validation)."""
        return self._subset(np.flatnonzero(~self._first(per_task)).tolist())

    def _subset(self, keep: list[int]) -> Demos:
        pick = lambda xs: None if xs is None else [xs[i] for i in keep]
        return Demos(
            self.task_ids[np.asarray(keep, np.int64)],
            pick(self.qpos),
            pick(self.qvel),
            pick(self.actions),
            pick(self.phase),
        )

    def drop_phases(self, names: Sequence[str]) -> Demos:
        """The episodes with the steps taken in the expert phases `names` removed, as a
        no-op filter removes pauses: the states before and after a removed step then
        pair with the actions that follow it."""
        if not names:
            return self
        if self.phase is None:
            raise ValueError("--drop_phases needs demos with expert phase records (--collect)")
        bad = [n for n in names if n not in PHASE_NAMES]
        if bad:
            raise ValueError(f"--drop_phases: unknown phases {bad}; expected some of {PHASE_NAMES}")
        ids = [PHASE_NAMES.index(n) for n in names]
        keep = [~np.isin(ph[:, 0], ids) for ph in self.phase]
        cut = lambda xs: [x[k] for x, k in zip(xs, keep)]
        return Demos(
            self.task_ids, cut(self.qpos), cut(self.qvel), cut(self.actions), cut(self.phase)
        )

    def save(self, path: str) -> None:
        arrays = {
            "task_ids": self.task_ids,
            "lengths": np.array([len(a) for a in self.actions], np.int64),
            "qpos": np.concatenate(self.qpos),
            "qvel": np.concatenate(self.qvel),
            "actions": np.concatenate(self.actions),
        }
        if self.phase is not None:
            arrays["phase"] = np.concatenate(self.phase)
        with fileio.atomic_path(path, suffix=".npz") as tmp:
            np.savez(tmp, **arrays)

    @classmethod
    def load(cls, path: str) -> Demos:
        with np.load(path) as z:
            cut = np.cumsum(z["lengths"])[:-1]
            split = lambda k: np.split(z[k], cut) if k in z else None
            return cls(
                z["task_ids"], split("qpos"), split("qvel"), split("actions"), split("phase")
            )


def load_hdf5(root: str, nq: int, names: Sequence[str] | None = None) -> Demos:
    """Every demo of the task files under `root` (of the tasks `names`, if given)."""
    ids, qpos, qvel, actions = [], [], [], []
    files = hdf5.find_task_files(root)
    if not files:
        raise FileNotFoundError(f"--demos: no *.hdf5 task files under {root}")
    for path in files:
        with hdf5.TaskFile(path) as tf:
            name = tf.attrs.get("task_name") or tf.problem_info.get("problem_name")
            if name is None:
                raise KeyError(f"{path}: no task_name attribute or problem_info.problem_name")
            if names is not None and name not in names:
                continue
            tid = tasks.task_id(name)
            for d in range(tf.num_demos):
                states, act = tf.read(d, hdf5.STATES), tf.read(d, hdf5.ACTIONS)
                if states.shape[1] < nq or len(states) != len(act):
                    raise ValueError(
                        f"{path} demo {d}: states {states.shape} and actions {act.shape} do "
                        f"not hold [qpos ({nq}), qvel] per action"
                    )
                ids.append(tid)
                qpos.append(states[:, :nq].astype(np.float32))
                qvel.append(states[:, nq:].astype(np.float32))
                actions.append(act.astype(np.float32))
    if not ids:
        raise ValueError(f"--demos: {root} has no demos of the chosen tasks")
    return Demos(np.asarray(ids, np.int32), qpos, qvel, actions)


def expert_policy(mode: str, control_hz: float = 10.0) -> expert_lib.Policy:
    """The scripted expert with its randomness switched per `EXPERT_MODES`."""
    if mode not in EXPERT_MODES:
        raise ValueError(f"--expert must be one of {EXPERT_MODES}; got {mode!r}")

    def init(rng, state):
        es = expert_lib.expert_init(rng, state, control_hz)
        if mode == "full":
            return es
        const = lambda x, v: jnp.full_like(x, v)
        es = dataclasses.replace(es, noise=jnp.zeros_like(es.noise))
        if mode == "fixed":  # mid values of expert_init's ranges
            es = dataclasses.replace(
                es,
                delay=const(es.delay, 2),
                gain=const(es.gain, 0.85),
                hover=const(es.hover, 0.135),
                wait_grasp=const(es.wait_grasp, 3),
                wait_release=const(es.wait_release, 2),
                grasp_off=jnp.zeros_like(es.grasp_off),
                place_off=jnp.zeros_like(es.place_off),
            )
        return es

    return expert_lib.Policy(init, expert_lib.expert_act)


COLLECT_CHUNK = 40  # control steps per jitted collection call


def collect(
    env: env_lib.Env,
    names: Sequence[str],
    per_task: int,
    mode: str = "full",
    seed: int = 1,
    batch: int = 256,
    max_rounds: int = 6,
) -> Demos:
    """Runs the expert (no rendering) until every task of `names` has `per_task` successful
    episodes (or `max_rounds` rounds), recording state, clipped action and the expert's
    [phase, subgoal, timer] before each step; init states from key(seed), never the eval
    states. Batches stop once all their envs are done."""
    policy = expert_policy(mode, env.control_hz)

    @jax.jit
    def start(ids, key):
        k_reset, k_init = jax.random.split(key)
        s = env.reset(k_reset, ids)
        return s, policy.init(k_init, s)

    @jax.jit
    def run(s, es, key, t0):
        def body(c, t):
            s, es = c
            es2, a = policy.act(es, s, jax.random.fold_in(key, t))
            a = jnp.clip(a, -1.0, 1.0)
            rec = dict(
                qpos=s.data.qpos,
                qvel=s.data.qvel,
                action=a,
                valid=~s.done,
                phase=jnp.stack([es.phase, es.sub, es.timer], -1),
            )
            return (env.step(s, a), es2), rec

        (s, es), rec = jax.lax.scan(body, (s, es), t0 + jnp.arange(COLLECT_CHUNK))
        return s, es, rec

    ids_all = [tasks.task_id(n) for n in names]
    have = {t: 0 for t in ids_all}
    rate = {t: 1.0 for t in ids_all}
    out = Demos(np.zeros(0, np.int32), [], [], [], [])
    ids_l: list[int] = []
    for r in range(max_rounds):
        slots = [
            t
            for t in ids_all
            for _ in range(math.ceil(max(per_task - have[t], 0) / max(rate[t], 0.2)))
        ]
        if not slots:
            break
        # whole batches: the list repeated from its start (spare attempts for the first tasks)
        slots = np.resize(np.asarray(slots, np.int32), batch * math.ceil(len(slots) / batch))
        ok_n, tried = {t: 0 for t in have}, {t: 0 for t in have}
        for c in range(0, len(slots), batch):
            ids = slots[c : c + batch]
            key = jax.random.fold_in(jax.random.key(seed), r * 100_000 + c)
            s, es = start(jnp.asarray(ids), key)
            parts = []
            for t0 in range(0, int(np.max(np.asarray(env.horizon)[ids])), COLLECT_CHUNK):
                s, es, rec = run(s, es, jax.random.fold_in(key, 1), jnp.int32(t0))
                parts.append(jax.device_get(rec))
                if bool(jnp.all(s.done)):
                    break
            rec = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
            ok = np.asarray(s.success)
            for b, t in enumerate(ids.tolist()):
                tried[t] += 1
                ok_n[t] += int(ok[b])
                if not ok[b] or have[t] >= per_task:
                    continue
                n = int(rec["valid"][:, b].sum())
                have[t] += 1
                ids_l.append(t)
                for k, dst in (
                    ("qpos", out.qpos),
                    ("qvel", out.qvel),
                    ("action", out.actions),
                    ("phase", out.phase),
                ):
                    dst.append(rec[k][:n, b])
        rate = {t: ok_n[t] / tried[t] if tried[t] else rate[t] for t in have}
    short = [tasks.all_tasks()[t].name for t, n in have.items() if n < per_task]
    if short:
        print(f"collect: fewer than {per_task} demos for {short}", file=sys.stderr)
    out.task_ids = np.asarray(ids_l, np.int32)
    return out


# ============================================================================ features
PHASE_DIM = N_PHASES + tasks.MAX_GOALS + 1


def feature_dim(nq: int, nv: int) -> int:
    return nq + nv + len(tasks.all_tasks()) + MAX_HISTORY * 7 + 1 + PHASE_DIM


def features(
    qpos: jax.Array,
    qvel: jax.Array,
    task_id: jax.Array,
    prev: jax.Array,
    t: jax.Array,
    phase: jax.Array,
) -> jax.Array:
    """(B, nq), (B, nv), (B,) int, prev (B, MAX_HISTORY, 7) (newest first), t (B,), phase
    (B, 3) int [expert phase, subgoal, timer] (the oracle's hidden state) -> (B, F): every
    group, always (a mask picks the ones a run uses)."""
    f32 = jnp.float32
    onehot = jax.nn.one_hot(task_id, len(tasks.all_tasks()), dtype=f32)
    hidden = jnp.concatenate(
        [
            jax.nn.one_hot(phase[:, 0], N_PHASES, dtype=f32),
            jax.nn.one_hot(phase[:, 1], tasks.MAX_GOALS, dtype=f32),
            (phase[:, 2:3].astype(f32) / TIMER_SCALE),
        ],
        -1,
    )
    return jnp.concatenate(
        [
            qpos,
            qvel,
            onehot,
            prev.reshape(prev.shape[0], -1),
            (t.astype(f32) / TIME_SCALE)[:, None],
            hidden,
        ],
        -1,
    )


def feature_mask(nq: int, nv: int, groups: Sequence[str], history: int) -> np.ndarray:
    """(F,) float32: 1 for the inputs of `groups` (and the newest `history` actions)."""
    for g in groups:
        if g not in GROUPS:
            raise ValueError(f"--features: unknown group {g!r}; expected some of {GROUPS}")
    if not 0 <= history <= MAX_HISTORY:
        raise ValueError(f"--history must be in [0, {MAX_HISTORY}]; got {history}")
    n_task = len(tasks.all_tasks())
    parts = [
        np.full(nq + nv, "state" in groups),
        np.full(n_task, "task" in groups),
        np.arange(MAX_HISTORY * 7) < history * 7,
        np.full(1, "time" in groups),
        np.full(PHASE_DIM, "phase" in groups),
    ]
    return np.concatenate(parts).astype(np.float32)


def chunk_targets(actions: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """actions (T, 7) -> targets (T, k, 7), valid (T, k): targets[t, j] = actions[t + j],
    past the end the last action (masked out of the loss)."""
    n = len(actions)
    idx = np.arange(n)[:, None] + np.arange(k)[None, :]
    return actions[np.minimum(idx, n - 1)], idx < n


def history_of(actions: np.ndarray, h: int = MAX_HISTORY) -> np.ndarray:
    """actions (T, 7) -> (T, h, 7): row t holds actions[t-1], ..., actions[t-h] (0 before the
    episode starts), as the executor's carry holds them at step t."""
    n = len(actions)
    idx = np.arange(n)[:, None] - 1 - np.arange(h)[None, :]
    return np.where((idx >= 0)[..., None], actions[np.maximum(idx, 0)], 0.0).astype(np.float32)


def training_arrays(demos: Demos) -> dict[str, np.ndarray]:
    """Per-step samples of every demo: qpos, qvel, task, prev (N, MAX_HISTORY, 7), t, phase
    (N, 3) (zeros without records), target (N, MAX_CHUNK, 7), valid (N, MAX_CHUNK)."""
    cols: dict[str, list] = {
        k: [] for k in ("qpos", "qvel", "task", "prev", "t", "phase", "target", "valid")
    }
    phases = demos.phase or [np.zeros((len(a), 3), np.int32) for a in demos.actions]
    for tid, q, v, a, ph in zip(demos.task_ids, demos.qpos, demos.qvel, demos.actions, phases):
        cols["phase"].append(ph.astype(np.int32))
        tgt, ok = chunk_targets(a, MAX_CHUNK)
        cols["qpos"].append(q)
        cols["qvel"].append(v)
        cols["task"].append(np.full(len(a), tid, np.int32))
        cols["prev"].append(history_of(a))
        cols["t"].append(np.arange(len(a), dtype=np.int32))
        cols["target"].append(tgt)
        cols["valid"].append(ok)
    return {k: np.concatenate(x) for k, x in cols.items()}


# ============================================================================ model
def mlp_init(rng: jax.Array, d_in: int, width: int, depth: int, d_out: int) -> list:
    dims = [d_in] + [width] * depth + [d_out]
    keys = jax.random.split(rng, len(dims) - 1)
    init = jax.nn.initializers.lecun_normal()
    return [
        {"w": init(k, (a, b), jnp.float32), "b": jnp.zeros(b, jnp.float32)}
        for k, a, b in zip(keys, dims[:-1], dims[1:])
    ]


def _normalise(model: dict, x: jax.Array) -> jax.Array:
    """Raw features (B, F) -> the MLP's input: standardised, unused groups masked to 0."""
    return (x - model["x_mean"]) / model["x_std"] * model["mask"]


def _mlp(layers: list, h: jax.Array) -> jax.Array:
    for layer in layers[:-1]:
        h = jax.nn.gelu(h @ layer["w"] + layer["b"])
    return h @ layers[-1]["w"] + layers[-1]["b"]


def flow_velocity(layers: list, h: jax.Array, x: jax.Array, tau: jax.Array) -> jax.Array:
    """The flow head's velocity: normalised features h (B, F), the noisy normalised chunk
    x (B, MAX_CHUNK * 7) at flow time tau (B,) -> (B, MAX_CHUNK * 7)."""
    return _mlp(layers, jnp.concatenate([h, x, tau[:, None]], -1))


def predict(model: dict, x: jax.Array, noise: jax.Array | None = None) -> jax.Array:
    """model params, raw features (B, F) -> action chunk (B, MAX_CHUNK, 7), de-normalised.
    A flow model (`"flow"` in model: (MAX_CHUNK * 7,), 1 on the trained chunk's actions)
    integrates its velocity from `noise` (B, MAX_CHUNK * 7) (zeros when None) to flow time 1
    in FLOW_STEPS Euler steps, as pi0 samples; the actions past the chunk stay 0."""
    h = _normalise(model, x)
    b = x.shape[0]
    if "flow" in model:
        # the actions past the chunk are never trained: held at 0 in and out
        keep = model["flow"]
        out = (jnp.zeros((b, MAX_CHUNK * 7)) if noise is None else noise) * keep
        for i in range(FLOW_STEPS):
            tau = jnp.full((b,), i / FLOW_STEPS)
            out = out + flow_velocity(model["layers"], h, out, tau) * keep / FLOW_STEPS
    else:
        out = _mlp(model["layers"], h)
    return out.reshape(b, MAX_CHUNK, 7) * model["a_std"] + model["a_mean"]


def train(
    arrays: dict[str, np.ndarray],
    mask: np.ndarray,
    *,
    chunk: int,
    steps: int,
    batch: int = 256,
    lr: float = 1e-3,
    width: int = 512,
    depth: int = 3,
    loss: str = "l1",
    seed: int = 0,
    log_every: int = 1000,
    ema: float = 0.0,
) -> tuple[dict, list[float]]:
    """Trains the MLP; returns (model params, mean loss of each `log_every` steps). With
    `ema` in (0, 1) the params returned are the exponential moving average of the
    iterates, `e <- ema e + (1 - ema) p` after every step (from e = the initial params)."""
    if not 0.0 <= ema < 1.0:
        raise ValueError(f"--ema must be in [0, 1); got {ema}")
    if not 1 <= chunk <= MAX_CHUNK:
        raise ValueError(f"--chunk must be in [1, {MAX_CHUNK}]; got {chunk}")
    if loss not in LOSSES:
        raise ValueError(f"--loss must be one of {LOSSES}; got {loss!r}")
    flow = loss == "flow"
    data = {k: jnp.asarray(v) for k, v in arrays.items()}
    n = len(arrays["t"])
    x_all = np.asarray(
        features(data["qpos"], data["qvel"], data["task"], data["prev"], data["t"], data["phase"])
    )
    a_flat = arrays["target"][:, 0]
    model = {
        "x_mean": jnp.asarray(x_all.mean(0)),
        "x_std": jnp.asarray(np.maximum(x_all.std(0), STD_FLOOR)),
        "mask": jnp.asarray(mask),
        "a_mean": jnp.asarray(a_flat.mean(0)),
        "a_std": jnp.asarray(np.maximum(a_flat.std(0), STD_FLOOR)),
        "layers": mlp_init(
            jax.random.key(seed),
            x_all.shape[1] + flow * (MAX_CHUNK * 7 + 1),
            width,
            depth,
            MAX_CHUNK * 7,
        ),
    }
    k_mask = (jnp.arange(MAX_CHUNK) < chunk).astype(jnp.float32)
    if flow:  # (MAX_CHUNK * 7,) 1 on the chunk's actions
        model["flow"] = jnp.repeat(k_mask, 7)
    x_all = jnp.asarray(x_all)
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.scale_by_adam())
    layers = model.pop("layers")
    opt_state = opt.init(layers)

    def loss_fn(layers, fixed, x, target, valid, key):
        m = dict(fixed, layers=layers)
        tgt = (target - m["a_mean"]) / m["a_std"]
        if flow:  # conditional flow matching: x_tau = tau a + (1 - tau) eps, v = a - eps
            k_eps, k_tau = jax.random.split(key)
            keep = fixed["flow"]
            a = tgt.reshape(x.shape[0], -1) * keep
            eps = jax.random.normal(k_eps, a.shape) * keep
            tau = jax.random.uniform(k_tau, (x.shape[0],))
            x_tau = tau[:, None] * a + (1 - tau[:, None]) * eps
            v = flow_velocity(layers, _normalise(m, x), x_tau, tau)
            err = jnp.square(v - (a - eps)).reshape(tgt.shape)
        else:
            pred = (predict(m, x) - m["a_mean"]) / m["a_std"]
            err = jnp.abs(pred - tgt) if loss == "l1" else jnp.square(pred - tgt)
        w = valid.astype(jnp.float32) * k_mask
        return jnp.sum(err.mean(-1) * w) / jnp.maximum(w.sum(), 1.0)

    @jax.jit
    def run(layers, ema_layers, opt_state, key, step0, total, fixed, x_all, target, valid):
        def body(c, i):
            layers, ema_layers, opt_state = c
            k_idx, k_loss = jax.random.split(jax.random.fold_in(key, i))
            idx = jax.random.randint(k_idx, (batch,), 0, n)
            l, g = jax.value_and_grad(loss_fn)(
                layers, fixed, x_all[idx], target[idx], valid[idx], k_loss
            )
            u, opt_state = opt.update(g, opt_state)
            frac = (step0 + i).astype(jnp.float32) / total
            scale = -lr * 0.5 * (1.0 + jnp.cos(jnp.pi * frac))  # cosine decay to 0
            layers = jax.tree.map(lambda p, d: p + scale * d, layers, u)
            if ema:  # static: without it the carry passes through untouched
                ema_layers = jax.tree.map(lambda e, p: ema * e + (1 - ema) * p, ema_layers, layers)
            return (layers, ema_layers, opt_state), l

        return jax.lax.scan(body, (layers, ema_layers, opt_state), jnp.arange(log_every))

    key, losses = jax.random.key(seed + 1), []
    ema_layers = layers
    for s0 in range(0, steps, log_every):
        (layers, ema_layers, opt_state), ls = run(
            layers,
            ema_layers,
            opt_state,
            jax.random.fold_in(key, s0),
            jnp.int32(s0),
            jnp.float32(steps),
            model,
            x_all,
            data["target"],
            data["valid"],
        )
        losses.append(float(jnp.mean(ls)))
    return dict(model, layers=ema_layers if ema else layers), losses


def validate(model: dict, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """Held-out error of the first predicted action (raw units, mean over the 7 dims): overall,
    per dim, and per expert phase (where the demos record it), with sample counts."""
    x = features(*(jnp.asarray(arrays[k]) for k in ("qpos", "qvel", "task", "prev", "t", "phase")))
    err = np.abs(np.asarray(predict(model, x))[:, 0] - arrays["target"][:, 0])
    out = {
        "val_l1": float(err.mean()),
        "val_l1_dims": err.mean(0).round(4).tolist(),
        "val_samples": int(len(err)),
    }
    ph = arrays["phase"][:, 0]
    if ph.any():
        out["val_l1_by_phase"] = {
            PHASE_NAMES[p]: [round(float(err[ph == p].mean()), 4), int((ph == p).sum())]
            for p in np.unique(ph)
        }
    return out


# ============================================================================ executor
def executor_init(b: int) -> dict[str, jax.Array]:
    """The agent's carry: chunk buffer, index of the next action in it (MAX_CHUNK: query
    now), the previous executed actions (newest first)."""
    return {
        "buf": jnp.zeros((b, MAX_CHUNK, 7), jnp.float32),
        "idx": jnp.full((b,), MAX_CHUNK, jnp.int32),
        "prev": jnp.zeros((b, MAX_HISTORY, 7), jnp.float32),
    }


def executor_step(
    carry: dict, chunk: jax.Array, execute: jax.Array, binarize: jax.Array
) -> tuple[dict, jax.Array]:
    """Receding horizon: once `execute` actions of the held chunk are played, take the new
    `chunk` (B, MAX_CHUNK, 7); play its next action. binarize: gripper -> +-1 at 0.
    Returns (carry, action (B, 7) clipped to [-1, 1])."""
    query = carry["idx"] >= execute
    buf = jnp.where(query[:, None, None], chunk, carry["buf"])
    idx = jnp.where(query, 0, carry["idx"])
    a = jnp.take_along_axis(buf, idx[:, None, None], 1)[:, 0]
    a = jnp.clip(a, -1.0, 1.0)
    a = a.at[:, 6].set(jnp.where(binarize, jnp.where(a[:, 6] > 0, 1.0, -1.0), a[:, 6]))
    prev = jnp.concatenate([a[:, None], carry["prev"][:, :-1]], 1)
    return {"buf": buf, "idx": idx + 1, "prev": prev}, a


def state_agent():
    """An `oat_jax.evaluate.Agent` playing the MLP's chunks from the env state (no render).
    params: {'model', 'execute' () int32, 'binarize' () bool, 'flow_noise' () float32}. The
    scripted expert runs beside it (its actions unused) so that its phase, subgoal and timer
    can be an input: the 'phase' feature group, an oracle of the demonstrator's hidden
    state."""
    from oat_jax import evaluate

    expert = evaluate.expert_agent()

    def init(params, keys, state):
        return {
            "exec": executor_init(state.task_id.shape[0]),
            "expert": expert.init((), keys, state),
            "keys": keys,
        }

    def act(params, carry, state, obs, ids, attn_mask):
        es = carry["expert"][0]
        x = features(
            state.data.qpos,
            state.data.qvel,
            state.task_id,
            carry["exec"]["prev"],
            state.t,
            jnp.stack([es.phase, es.sub, es.timer], -1),
        )
        # a flow model's noise: from the episode's key and the step, so runs repeat
        noise = jax.vmap(
            lambda k, t: jax.random.normal(jax.random.fold_in(k, t), (MAX_CHUNK * 7,))
        )(carry["keys"], state.t)
        ex, a = executor_step(
            carry["exec"],
            predict(params["model"], x, noise * params["flow_noise"]),
            params["execute"],
            params["binarize"],
        )
        es_carry, _ = expert.act((), carry["expert"], state, None, ids, attn_mask)
        return {"exec": ex, "expert": es_carry, "keys": carry["keys"]}, a

    def prompt_tokens(instructions):
        n = len(instructions)
        return np.zeros((n, 1), np.int32), np.ones((n, 1), bool)

    return evaluate.Agent("state", None, init, act, False, prompt_tokens)


# ============================================================================ runs
def suite_table(names: Sequence[str], success: np.ndarray) -> dict[str, Any]:
    """success (n_tasks, n_episodes) bool -> per suite {success, se, episodes} (binomial SE of
    the pooled episodes), the mean over suites and its SE (suites independent)."""
    out: dict[str, Any] = {}
    for s in tasks.SUITES:
        rows = [i for i, n in enumerate(names) if tasks.get(n).suite == s]
        if rows:
            x = success[rows].ravel()
            p = float(x.mean())
            out[s] = {"success": p, "se": math.sqrt(p * (1 - p) / x.size), "episodes": int(x.size)}
    ps = [v["success"] for v in out.values()]
    ses = [v["se"] for v in out.values()]
    return {
        "suites": out,
        "mean": float(np.mean(ps)),
        "mean_se": float(math.sqrt(sum(s * s for s in ses)) / len(ses)),
    }


def goal_fractions(names: Sequence[str], reached: np.ndarray) -> dict[str, list[float]]:
    """reached (n_tasks, n_episodes, G) bool (goals that held at some step) -> per task the
    fraction of episodes that reached each of its goals, in the task's order."""
    return {
        n: [round(float(x), 3) for x in reached[i, :, : len(tasks.get(n).goals)].mean(0)]
        for i, n in enumerate(names)
    }


RUN_KEYS = (
    "chunk",
    "execute",
    "steps",
    "batch",
    "lr",
    "width",
    "depth",
    "loss",
    "ema",
    "features",
    "history",
    "binarize_gripper",
    "demos_per_task",
    "expert",
    "seed",
    "drop_phases",
    "flow_noise",
)


def parse_variants(text: str) -> list[tuple[str, dict[str, str]]]:
    """'name:key=v,key=v;name2:' -> [(name, {key: v})]; keys are RUN_KEYS (features takes
    '+' between groups: features=state+task+time)."""
    out = []
    for part in [p for p in text.split(";") if p.strip()]:
        name, _, rest = part.partition(":")
        kv = {}
        for item in [i for i in rest.split(",") if i.strip()]:
            k, eq, v = item.partition("=")
            if not eq or k.strip() not in RUN_KEYS:
                raise ValueError(
                    f"--variants: {item!r} in {name!r} is not key=value with a key in {RUN_KEYS}"
                )
            kv[k.strip()] = v.strip()
        out.append((name.strip(), kv))
    return out


def apply_variant(args: argparse.Namespace, kv: dict[str, str]) -> argparse.Namespace:
    new = argparse.Namespace(**vars(args))
    for k, v in kv.items():
        cur = getattr(args, k)
        if isinstance(cur, bool):
            setattr(new, k, v.lower() in ("1", "true", "yes"))
        elif k in ("features", "drop_phases"):
            setattr(new, k, v.replace("+", ","))
        else:
            setattr(new, k, type(cur)(v))
    return new


def markdown_table(rows: Sequence[dict]) -> str:
    """Rows -> a markdown table: run, its settings, success per suite (SE, episodes), mean,
    held-out L1."""
    suites = [s for s in tasks.SUITES if any(s in r["suites"] for r in rows)]
    head = (
        ["run", "demos/task", "expert", "features", "K/exec", "loss", "steps"]
        + [f"{s} (n)" for s in suites]
        + ["mean", "val L1"]
    )
    out = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for r in rows:
        n_demo = round(r["demos"] / max(len(r["per_task"]), 1))
        feats = r["features"].replace(",", "+") + (f" (h{r['history']})" if r["history"] else "")
        cells = [
            r["name"],
            str(n_demo),
            r["expert"],
            feats,
            f"{r['chunk']}/{r['execute']}" + (" bin" if r["binarize_gripper"] else ""),
            r["loss"],
            str(r["steps"]),
        ]
        for s in suites:
            v = r["suites"].get(s)
            cells.append(
                f"{100 * v['success']:.0f} ± {100 * v['se']:.0f} ({v['episodes']})" if v else "-"
            )
        cells += [
            f"{100 * r['mean']:.1f} ± {100 * r['mean_se']:.1f}",
            f"{r['val_l1']:.3f}" if "val_l1" in r else "-",
        ]
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.state_bc", description=__doc__.split("\n")[0]
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--demos", default="", help="a generated dataset folder (HDF5 task files)")
    src.add_argument(
        "--collect",
        type=int,
        default=0,
        help="run the expert here for this many successful demos per task",
    )
    src.add_argument("--report", default="", help="print the markdown table of a rows file")
    p.add_argument("--expert", default="full", help=f"with --collect: one of {EXPERT_MODES}")
    p.add_argument("--data_seed", type=int, default=1)
    p.add_argument(
        "--val_demos",
        type=int,
        default=2,
        help="with --collect: extra demos per task held out for the validation error",
    )
    p.add_argument("--collect_batch", type=int, default=128, help="envs per collection call")
    p.add_argument("--cache", default="", help="with --collect: a folder keeping collected demos")
    p.add_argument("--demos_per_task", type=int, default=0, help="use the first N (0: all)")
    p.add_argument("--suites", default="spatial,object,goal,long")
    p.add_argument("--tasks", default="", help="exact task names instead of --suites")
    p.add_argument("--chunk", type=int, default=8)
    p.add_argument("--execute", type=int, default=4)
    p.add_argument("--steps", type=int, default=6000)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--width", type=int, default=512)
    p.add_argument("--depth", type=int, default=3)
    p.add_argument("--loss", default="l1", help=f"one of {LOSSES}")
    p.add_argument("--ema", type=float, default=0.0, help="evaluate the EMA of the weights")
    p.add_argument("--features", default="state,task", help=f"groups of {GROUPS}")
    p.add_argument("--history", type=int, default=0, help="previous actions as input")
    p.add_argument("--binarize_gripper", type=int, default=0)
    p.add_argument(
        "--flow_noise", type=float, default=1.0, help="scale of the flow sampler's noise (0: none)"
    )
    p.add_argument(
        "--drop_phases", default="", help="expert phases whose steps training skips (start,...)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes_per_task", type=int, default=10)
    p.add_argument("--eval_batch", type=int, default=400)
    p.add_argument("--max_eval_steps", type=int, default=0, help="0: each task's horizon")
    p.add_argument("--variants", default="", help="'name:key=v,...;name2:...' runs")
    p.add_argument("--out", default="", help="JSON lines file, one row per run")
    p.add_argument("--log_every", type=int, default=1000)
    return p


def _check(a: argparse.Namespace) -> None:
    if not 1 <= a.execute <= a.chunk:
        raise ValueError(f"--execute must be in [1, --chunk={a.chunk}]; got {a.execute}")
    if a.steps < 1 or a.steps % a.log_every:
        raise ValueError(
            f"--steps ({a.steps}) must be a positive multiple of --log_every ({a.log_every})"
        )
    if a.expert not in EXPERT_MODES:
        raise ValueError(f"--expert must be one of {EXPERT_MODES}; got {a.expert!r}")


def _demos(args, env, names, a, n_max) -> tuple[Demos, int]:
    """(all demos, how many per task are for training): a dataset's files, or collected
    (n_max + val_demos per task; kept under --cache)."""
    if not args.collect:
        return load_hdf5(args.demos, env.mj_model.nq, names), 10**9
    n = n_max + args.val_demos
    tag = zlib.crc32(",".join(names).encode())
    path = os.path.join(args.cache, f"{a.expert}_s{a.data_seed}_n{n}_{tag:08x}.npz")
    if args.cache and os.path.exists(path):
        return Demos.load(path), n_max
    demos = collect(env, names, n, a.expert, a.data_seed, batch=args.collect_batch)
    if args.cache:
        os.makedirs(args.cache, exist_ok=True)
        demos.save(path)
    return demos, n_max


def main(argv: Sequence[str] | None = None) -> list[dict]:
    from oat_jax import evaluate
    from oat_jax.sim.observe import ObsSpec

    args = build_parser().parse_args(argv)
    if args.report:
        with open(args.report) as f:
            rows = [json.loads(line) for line in f if line.strip()]
        print(markdown_table(rows))
        return rows
    if not args.out:
        raise ValueError("--out (the rows file) is required to train and evaluate")
    names = [t for t in args.tasks.split(",") if t] or [
        t.name for s in args.suites.split(",") if s for t in tasks.suite(s)
    ]
    variants = parse_variants(args.variants) or [("run", {})]
    runs = [(n, apply_variant(args, kv)) for n, kv in variants]
    for _, a in runs:
        _check(a)
    env = env_lib.Env(image_size=8)
    nq, nv = env.mj_model.nq, env.mj_model.nv
    data_cache: dict[tuple, Demos] = {}
    rollouts: dict[tuple, Any] = {}
    agent = state_agent()
    spec = ObsSpec(render_size=8, image_size=8, patch_size=8, masks="none", keypoints="none")
    settings = evaluate.EvalSettings(
        tasks=tuple(names),
        episodes_per_task=args.episodes_per_task,
        batch_size=args.eval_batch,
        videos_per_task=0,
        max_steps=args.max_eval_steps,
    )
    rows = []
    for name, a in runs:
        t0 = time.time()
        key = (a.expert, a.data_seed) if args.collect else ("hdf5",)
        if key not in data_cache:
            # the pool is --collect demos per task (or more, if a run asks): runs take its first N
            data_cache[key] = _demos(
                args, env, names, a, max([args.collect] + [r.demos_per_task for _, r in runs])
            )
        full, n_train = data_cache[key]
        if "phase" in a.features.split(",") and full.phase is None:
            raise ValueError("--features=phase needs demos with expert phase records (--collect)")
        per = a.demos_per_task or n_train
        demos = full.take(per).drop_phases([p for p in a.drop_phases.split(",") if p])
        val = full.rest(n_train)
        collect_s = time.time() - t0
        arrays = training_arrays(demos)
        mask = feature_mask(nq, nv, a.features.split(","), a.history)
        t1 = time.time()
        model, losses = train(
            arrays,
            mask,
            chunk=a.chunk,
            steps=a.steps,
            batch=a.batch,
            lr=a.lr,
            width=a.width,
            depth=a.depth,
            loss=a.loss,
            seed=a.seed,
            log_every=args.log_every,
            ema=a.ema,
        )
        train_s = time.time() - t1
        val_row = validate(model, training_arrays(val)) if len(val.task_ids) else {}
        params = {
            "model": model,
            "execute": jnp.int32(a.execute),
            "binarize": jnp.bool_(bool(a.binarize_gripper)),
            "flow_noise": jnp.float32(a.flow_noise),
        }
        run_agent = dataclasses.replace(agent, params=params)
        shape_key = (a.width, a.depth, a.loss == "flow")
        if shape_key not in rollouts:
            rollouts[shape_key] = evaluate.build_rollout(run_agent, spec, settings)
        t2 = time.time()
        ep = evaluate.run_episodes(
            run_agent, spec, settings, rollout=rollouts[shape_key], progress=False
        )
        eval_s = time.time() - t2
        table = suite_table(names, ep.success)
        row = {
            "name": name,
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "device": jax.devices()[0].device_kind,
            "source": args.demos or "collect",
            **{k: getattr(a, k) for k in RUN_KEYS},
            "data_seed": a.data_seed,
            "episodes_per_task": args.episodes_per_task,
            "max_eval_steps": args.max_eval_steps,
            "demos": int(len(demos.task_ids)),
            "samples": int(len(arrays["t"])),
            "demo_mean_length": float(np.mean([len(x) for x in demos.actions])),
            **table,
            "per_task": {n: float(s.mean()) for n, s in zip(names, ep.success)},
            "goals_reached": goal_fractions(names, ep.goals),
            "mean_steps": float(ep.steps.mean()),
            "train_loss": losses,
            **val_row,
            "collect_s": round(collect_s, 1),
            "train_s": round(train_s, 1),
            "eval_s": round(eval_s, 1),
            "eval_compile_s": round(ep.timing["compile_s"], 1),
            "command": "python -m experiments.state_bc "
            + " ".join(shlex.quote(x) for x in (sys.argv[1:] if argv is None else argv)),
        }
        fileio.append_jsonl(args.out, row)
        rows.append(row)
        su = "  ".join(f"{s} {v['success']:.3f}±{v['se']:.3f}" for s, v in table["suites"].items())
        print(
            f"{name}: mean {table['mean']:.3f}±{table['mean_se']:.3f}  {su}  loss "
            f"{losses[-1]:.4f}  train {train_s:.0f}s eval {eval_s:.0f}s",
            flush=True,
        )
    return rows


if __name__ == "__main__":
    from oat_jax import cli

    cli.run_main(main)
