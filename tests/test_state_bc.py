"""experiments.state_bc: chunk targets, action history, the receding-horizon executor, the
feature mask, the per-suite table, HDF5 loading, and one end-to-end run writing a row."""

import json
import math
import os
import sys

import jax.numpy as jnp
import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from experiments import state_bc as sb  # noqa: E402
from oat_jax.data import hdf5  # noqa: E402
from oat_jax.sim import tasks  # noqa: E402


def _actions(t):
    return (np.arange(t * 7, dtype=np.float32).reshape(t, 7) + 1) / 100


def test_chunk_targets_hand_computed():
    a = _actions(3)
    tgt, ok = sb.chunk_targets(a, 4)
    assert tgt.shape == (3, 4, 7) and ok.shape == (3, 4)
    np.testing.assert_array_equal(tgt[0], np.stack([a[0], a[1], a[2], a[2]]))
    np.testing.assert_array_equal(tgt[1], np.stack([a[1], a[2], a[2], a[2]]))
    np.testing.assert_array_equal(tgt[2], np.stack([a[2]] * 4))
    np.testing.assert_array_equal(ok, [[1, 1, 1, 0], [1, 1, 0, 0], [1, 0, 0, 0]])


def test_history_hand_computed():
    a = _actions(3)
    h = sb.history_of(a, 2)
    np.testing.assert_array_equal(h[0], np.zeros((2, 7)))
    np.testing.assert_array_equal(h[1], np.stack([a[0], np.zeros(7)]))
    np.testing.assert_array_equal(h[2], np.stack([a[1], a[0]]))


def test_executor_schedule_and_history_match_training():
    """execute=3 of chunks queried every step: actions c0[0], c0[1], c0[2], c3[0], c3[1],
    c3[2], c6[0]; the carried history equals history_of(played actions) at every step."""
    carry = sb.executor_init(1)
    played, prevs = [], []
    for i in range(7):
        chunk = np.zeros((1, sb.MAX_CHUNK, 7), np.float32)
        chunk[0, :, 0] = (10 * i + np.arange(sb.MAX_CHUNK)) / 1000
        chunk[0, :, 6] = 0.3
        prevs.append(np.asarray(carry["prev"][0]))
        carry, a = sb.executor_step(carry, jnp.asarray(chunk), jnp.int32(3), jnp.bool_(False))
        played.append(np.asarray(a[0]))
    played = np.stack(played)
    np.testing.assert_allclose(played[:, 0], np.array([0, 1, 2, 30, 31, 32, 60]) / 1000, atol=1e-7)
    np.testing.assert_allclose(played[:, 6], 0.3, atol=1e-7)  # not binarised
    np.testing.assert_allclose(np.stack(prevs), sb.history_of(played), atol=1e-7)
    # binarised gripper and clipping to the env's range
    chunk = np.full((2, sb.MAX_CHUNK, 7), 2.0, np.float32)
    chunk[1, :, 6] = -0.2
    _, a = sb.executor_step(sb.executor_init(2), jnp.asarray(chunk), jnp.int32(1), jnp.bool_(True))
    np.testing.assert_array_equal(np.asarray(a), [[1.0] * 7, [1.0] * 6 + [-1.0]])


def test_feature_mask_and_features_layout():
    nq, nv, n_task = 5, 4, len(tasks.all_tasks())
    m = sb.feature_mask(nq, nv, ["task", "history"], 2)
    assert m.shape == (sb.feature_dim(nq, nv),)
    assert m[: nq + nv].sum() == 0 and m[nq + nv : nq + nv + n_task].sum() == n_task
    hist = m[nq + nv + n_task : nq + nv + n_task + sb.MAX_HISTORY * 7]
    np.testing.assert_array_equal(hist, np.arange(sb.MAX_HISTORY * 7) < 14)
    assert m[-sb.PHASE_DIM - 1 :].sum() == 0
    m2 = sb.feature_mask(nq, nv, ["time", "phase"], 0)
    assert m2.sum() == 1 + sb.PHASE_DIM and m2[-sb.PHASE_DIM - 1 :].all()
    prev = np.arange(sb.MAX_HISTORY * 7, dtype=np.float32).reshape(1, sb.MAX_HISTORY, 7)
    x = np.asarray(
        sb.features(
            jnp.ones((1, nq)),
            2 * jnp.ones((1, nv)),
            jnp.array([3]),
            jnp.asarray(prev),
            jnp.array([120]),
            jnp.array([[5, 1, 10]]),
        )
    )
    expect = np.concatenate(
        [
            np.ones(nq),
            2 * np.ones(nv),
            np.eye(n_task)[3],
            prev.ravel(),
            [0.5],
            np.eye(sb.N_PHASES)[5],
            [0, 1],
            [10 / sb.TIMER_SCALE],
        ]
    )
    np.testing.assert_array_equal(x[0], expect)
    with pytest.raises(ValueError, match="unknown group 'image'"):
        sb.feature_mask(nq, nv, ["image"], 0)


def test_predict_denormalises_and_train_fits():
    # zero last layer: every predicted action is the action mean
    d = sb.feature_dim(3, 2)
    layers = sb.mlp_init(sb.jax.random.key(0), d, 8, 1, sb.MAX_CHUNK * 7)
    layers[-1] = {"w": jnp.zeros_like(layers[-1]["w"]), "b": jnp.zeros_like(layers[-1]["b"])}
    a_mean = jnp.arange(7, dtype=jnp.float32) / 10
    model = {
        "x_mean": jnp.zeros(d),
        "x_std": jnp.ones(d),
        "mask": jnp.ones(d),
        "a_mean": a_mean,
        "a_std": 2 * jnp.ones(7),
        "layers": layers,
    }
    out = np.asarray(sb.predict(model, jnp.ones((2, d))))
    np.testing.assert_allclose(out, np.broadcast_to(np.asarray(a_mean), (2, sb.MAX_CHUNK, 7)))
    # a demo whose action is a function of qpos: the L1 loss falls
    rng = np.random.default_rng(0)
    q = rng.normal(size=(64, 3)).astype(np.float32)
    act = np.tanh(q @ rng.normal(size=(3, 7))).astype(np.float32)
    demos = sb.Demos(np.array([0]), [q], [np.zeros((64, 2), np.float32)], [act])
    arrays = sb.training_arrays(demos)
    assert arrays["target"].shape == (64, sb.MAX_CHUNK, 7)
    assert arrays["phase"].shape == (64, 3) and not arrays["phase"].any()
    _, losses = sb.train(
        arrays,
        sb.feature_mask(3, 2, ["state"], 0),
        chunk=1,
        steps=300,
        batch=32,
        width=32,
        depth=2,
        log_every=100,
    )
    assert losses[-1] < 0.5 * losses[0], losses


def test_suite_table_binomial_se():
    names = ["spatial/0", "spatial/1", "goal/0"]
    success = np.array([[1, 1, 0, 0], [1, 0, 0, 0], [1, 1, 1, 0]], bool)
    t = sb.suite_table(names, success)
    assert t["suites"]["spatial"] == {
        "success": 3 / 8,
        "se": math.sqrt(3 / 8 * 5 / 8 / 8),
        "episodes": 8,
    }
    assert t["suites"]["goal"]["success"] == 0.75
    assert t["mean"] == pytest.approx((3 / 8 + 0.75) / 2)
    se = [math.sqrt(3 / 8 * 5 / 8 / 8), math.sqrt(0.75 * 0.25 / 4)]
    assert t["mean_se"] == pytest.approx(math.sqrt(se[0] ** 2 + se[1] ** 2) / 2)


def test_demos_save_load_roundtrip(tmp_path):
    a = [_actions(3), _actions(2)]
    d = sb.Demos(
        np.array([4, 9], np.int32),
        [x[:, :2] for x in a],
        [x[:, 2:5] for x in a],
        a,
        [np.full((3, 3), 1, np.int32), np.full((2, 3), 2, np.int32)],
    )
    d.save(str(tmp_path / "d.npz"))
    e = sb.Demos.load(str(tmp_path / "d.npz"))
    np.testing.assert_array_equal(e.task_ids, [4, 9])
    for f in ("qpos", "qvel", "actions", "phase"):
        for x, y in zip(getattr(d, f), getattr(e, f)):
            np.testing.assert_array_equal(x, y)


def test_markdown_table():
    row = {
        "name": "base",
        "demos": 40,
        "per_task": {"spatial/0": 1.0, "spatial/1": 0.5},
        "expert": "full",
        "features": "state,task,history",
        "history": 2,
        "chunk": 8,
        "execute": 4,
        "binarize_gripper": 1,
        "loss": "l1",
        "steps": 6000,
        "suites": {"spatial": {"success": 0.75, "se": math.sqrt(0.75 * 0.25 / 10), "episodes": 10}},
        "mean": 0.75,
        "mean_se": math.sqrt(0.75 * 0.25 / 10),
        "val_l1": 0.1234,
    }
    lines = sb.markdown_table([row]).split("\n")
    assert lines[0].startswith("| run | demos/task |") and "spatial (n)" in lines[0]
    assert "object" not in lines[0]
    assert lines[2] == (
        "| base | 20 | full | state+task+history (h2) | 8/4 bin | l1 | 6000 | "
        "75 ± 14 (10) | 75.0 ± 13.7 | 0.123 |"
    )


def test_parse_variants():
    v = sb.parse_variants("base:;k1:chunk=1,execute=1;t:features=state+task+time")
    assert v == [
        ("base", {}),
        ("k1", {"chunk": "1", "execute": "1"}),
        ("t", {"features": "state+task+time"}),
    ]
    with pytest.raises(ValueError, match="'width'"):
        sb.parse_variants("x:width")
    with pytest.raises(ValueError, match="'colour=1'"):
        sb.parse_variants("x:colour=1")


def _write_dataset(root, nq, nv, t=6):
    qpos = tasks.eval_init_states("spatial/0", 2, seed=7)
    rng = np.random.default_rng(0)
    demos = []
    for q in qpos:
        states = np.concatenate([np.tile(q, (t, 1)), np.zeros((t, nv), np.float32)], 1)
        demos.append(
            {
                hdf5.STATES: states.astype(np.float32),
                hdf5.ACTIONS: rng.uniform(-1, 1, (t, 7)).astype(np.float32),
            }
        )
    path = os.path.join(root, "spatial", "00_demo.hdf5")
    hdf5.write_task_file(
        path,
        demos,
        {"language_instruction": "x", "problem_name": "spatial/0"},
        attrs={"task_name": "spatial/0"},
        required=(hdf5.STATES, hdf5.ACTIONS),
    )
    return demos


def test_load_hdf5(tmp_path):
    nq, nv = tasks.eval_init_states("spatial/0", 1).shape[1], 3
    demos = _write_dataset(str(tmp_path), nq, nv)
    d = sb.load_hdf5(str(tmp_path), nq)
    np.testing.assert_array_equal(d.task_ids, [tasks.task_id("spatial/0")] * 2)
    np.testing.assert_array_equal(d.qpos[1], demos[1][hdf5.STATES][:, :nq])
    np.testing.assert_array_equal(d.actions[0], demos[0][hdf5.ACTIONS])
    one = d.take(1)
    assert one.task_ids.tolist() == [tasks.task_id("spatial/0")]
    np.testing.assert_array_equal(one.actions[0], demos[0][hdf5.ACTIONS])
    np.testing.assert_array_equal(d.rest(1).actions[0], demos[1][hdf5.ACTIONS])
    with pytest.raises(ValueError, match="no demos of the chosen tasks"):
        sb.load_hdf5(str(tmp_path), nq, ["goal/0"])


@pytest.mark.slow
def test_main_writes_a_row(tmp_path):
    """1 task, 2 demos, 20 training steps, 1 episode of 3 control steps (compiles MJX)."""
    from oat_jax.sim import env as env_lib

    env = env_lib.Env(image_size=8)
    _write_dataset(str(tmp_path / "data"), env.mj_model.nq, env.mj_model.nv)
    out = str(tmp_path / "rows.jsonl")
    rows = sb.main(
        [
            f"--demos={tmp_path / 'data'}",
            "--tasks=spatial/0",
            "--steps=20",
            "--log_every=10",
            "--episodes_per_task=1",
            "--eval_batch=1",
            "--max_eval_steps=3",
            "--width=16",
            "--depth=1",
            "--chunk=4",
            "--execute=2",
            f"--out={out}",
        ]
    )
    with open(out) as f:
        written = [json.loads(line) for line in f]
    assert written == rows and len(rows) == 1
    row = rows[0]
    for k in sb.RUN_KEYS + (
        "suites",
        "mean",
        "mean_se",
        "per_task",
        "train_loss",
        "command",
        "device",
        "date",
        "demos",
        "samples",
    ):
        assert k in row, k
    assert row["demos"] == 2 and row["samples"] == 12 and row["loss"] == "l1"
    assert len(row["train_loss"]) == 2
    assert row["suites"]["spatial"]["episodes"] == 1
    assert row["suites"]["spatial"]["success"] in (0.0, 1.0)
    assert row["chunk"] == 4 and row["execute"] == 2


def test_flow_sampler_integrates_a_constant_velocity():
    """Velocity layers whose output is the constant c: ten Euler steps from noise n end at
    n + c on the chunk's actions and at 0 past it, de-normalised by the action statistics
    (hand-computed)."""
    d = sb.feature_dim(3, 2)
    n_out = sb.MAX_CHUNK * 7
    layers = sb.mlp_init(sb.jax.random.key(0), d + n_out + 1, 8, 1, n_out)
    c = np.linspace(-1, 1, n_out).astype(np.float32)
    layers[-1] = {"w": jnp.zeros_like(layers[-1]["w"]), "b": jnp.asarray(c)}
    a_mean, a_std = jnp.arange(7, dtype=jnp.float32) / 10, 2 * jnp.ones(7)
    model = {
        "x_mean": jnp.zeros(d),
        "x_std": jnp.ones(d),
        "mask": jnp.ones(d),
        "a_mean": a_mean,
        "a_std": a_std,
        "layers": layers,
        "flow": jnp.repeat((jnp.arange(sb.MAX_CHUNK) < 8).astype(jnp.float32), 7),
    }
    keep = np.repeat(np.arange(sb.MAX_CHUNK) < 8, 7)  # a chunk of 8: the rest held at 0
    noise = np.random.default_rng(1).normal(size=(2, n_out)).astype(np.float32)
    out = np.asarray(sb.predict(model, jnp.ones((2, d)), jnp.asarray(noise)))
    want = np.where(keep, noise + c, 0.0).reshape(2, sb.MAX_CHUNK, 7) * 2.0 + np.arange(7) / 10
    np.testing.assert_allclose(out, want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(  # no noise: from zeros
        np.asarray(sb.predict(model, jnp.ones((2, d)))),
        np.broadcast_to(
            np.where(keep, c, 0.0).reshape(sb.MAX_CHUNK, 7) * 2.0 + np.arange(7) / 10, out.shape
        ),
        rtol=1e-5,
        atol=1e-5,
    )


def test_flow_training_fits_a_deterministic_demo():
    """Flow matching on actions that are a function of the state: the loss falls, and the
    sampled first action lands near the demo's (the sampler's L1 well below the actions'
    spread)."""
    rng = np.random.default_rng(0)
    q = rng.normal(size=(128, 3)).astype(np.float32)
    act = np.tanh(q @ rng.normal(size=(3, 7))).astype(np.float32)
    demos = sb.Demos(np.array([0]), [q], [np.zeros((128, 2), np.float32)], [act])
    arrays = sb.training_arrays(demos)
    model, losses = sb.train(
        arrays,
        sb.feature_mask(3, 2, ["state"], 0),
        chunk=1,
        steps=2000,
        batch=64,
        width=128,
        depth=2,
        loss="flow",
        log_every=500,
    )
    assert "flow" in model and losses[-1] < 0.5 * losses[0], losses
    l1 = sb.validate(model, arrays)["val_l1"]
    spread = float(np.abs(act - act.mean(0)).mean())
    assert l1 < 0.4 * spread, (l1, spread)  # predicting the mean gives about 1.0 * spread


def test_drop_phases_removes_those_steps():
    phase = lambda ph: np.stack([ph, np.zeros_like(ph), np.zeros_like(ph)], -1)
    q = [np.arange(5, dtype=np.float32)[:, None], np.arange(3, dtype=np.float32)[:, None]]
    a = [np.arange(5 * 7, dtype=np.float32).reshape(5, 7), np.ones((3, 7), np.float32)]
    demos = sb.Demos(
        np.array([0, 1]),
        q,
        [x.copy() for x in q],
        a,
        [phase(np.array([0, 0, 1, 2, 0])), phase(np.array([1, 1, 1]))],
    )
    kept = demos.drop_phases(["start"])
    np.testing.assert_array_equal(kept.qpos[0][:, 0], [2, 3])
    np.testing.assert_array_equal(kept.actions[0], a[0][[2, 3]])
    np.testing.assert_array_equal(kept.actions[1], a[1])
    assert demos.drop_phases([]) is demos
    with pytest.raises(ValueError, match="unknown phases \\['begin'\\]"):
        demos.drop_phases(["begin"])
    with pytest.raises(ValueError, match="phase records"):
        sb.Demos(np.array([0]), q[:1], q[:1], a[:1]).drop_phases(["start"])


def test_goal_fractions_per_task():
    """spatial/0 has one goal, long/0 two: per task, the fraction of episodes reaching each
    (padding goals left out)."""
    reached = np.zeros((2, 4, 2), bool)
    reached[0, :, 1] = True  # padding goal of the one-goal task
    reached[0, :3, 0] = True
    reached[1, :, 0] = True
    reached[1, :1, 1] = True
    out = sb.goal_fractions(["spatial/0", "long/0"], reached)
    assert out == {"spatial/0": [0.75], "long/0": [1.0, 0.25]}


def test_ema_weights_between_the_initial_and_the_final_iterate():
    """--ema: e <- m e + (1 - m) p after each step, from e = the initial weights. After 10
    steps m = 0.5 weighs the initial weights by 0.5**10 (the result is the last iterates'
    average, near the final weights), m = 0.999 by 0.999**10 = 0.990 (near the initial
    weights, which `mlp_init` with the seed's key gives independently)."""
    rng = np.random.default_rng(1)
    q = rng.normal(size=(64, 3)).astype(np.float32)
    act = np.tanh(q @ rng.normal(size=(3, 7))).astype(np.float32)
    demos = sb.Demos(np.array([0]), [q], [np.zeros((64, 2), np.float32)], [act])
    arrays, mask = sb.training_arrays(demos), sb.feature_mask(3, 2, ["state"], 0)
    kw = dict(chunk=1, steps=10, batch=32, width=16, depth=2, log_every=5, lr=1e-2, seed=3)
    final = sb.train(arrays, mask, **kw)[0]["layers"]
    init = sb.mlp_init(sb.jax.random.key(3), sb.feature_dim(3, 2), 16, 2, sb.MAX_CHUNK * 7)
    slow = sb.train(arrays, mask, ema=0.999, **kw)[0]["layers"]
    fast = sb.train(arrays, mask, ema=0.5, **kw)[0]["layers"]

    def dist(a, b):
        return float(
            sum(
                np.abs(np.asarray(x) - np.asarray(y)).sum()
                for x, y in zip(sb.jax.tree.leaves(a), sb.jax.tree.leaves(b))
            )
        )

    moved = dist(final, init)
    assert moved > 0
    # slow: e_10 - init = 0.001 * sum_t 0.999**(10-t) (p_t - init), about 1 % of the path
    assert dist(slow, init) < 0.2 * moved
    assert dist(fast, final) < 0.5 * moved
    with pytest.raises(ValueError, match="--ema must be in"):
        sb.train(arrays, mask, ema=1.0, **kw)
