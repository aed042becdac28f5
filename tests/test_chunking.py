"""Action chunks: targets at episode ends, and receding-horizon execution (with and without
ACT's temporal ensembling) against hand-written schedules."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from oat_jax import actions as A
from oat_jax.models import action_heads as H


def test_chunk_targets_repeat_the_last_action_past_the_episode_end():
    # An episode of 5 steps, chunks of 4: by hand, t=3 -> 3 4 4 4, t=4 -> 4 4 4 4.
    assert A.chunk_indices(0, 5, 4).tolist() == [0, 1, 2, 3]
    assert A.chunk_indices(2, 5, 4).tolist() == [2, 3, 4, 4]
    assert A.chunk_indices(3, 5, 4).tolist() == [3, 4, 4, 4]
    assert A.chunk_indices(4, 5, 4).tolist() == [4, 4, 4, 4]
    assert A.chunk_indices(4, 5, 1).tolist() == [4]
    actions = np.arange(5 * 7, dtype=np.float32).reshape(5, 7)
    np.testing.assert_array_equal(
        actions[A.chunk_indices(3, 5, 4)],
        np.stack([actions[3], actions[4], actions[4], actions[4]]),
    )
    with pytest.raises(ValueError, match="outside"):
        A.chunk_indices(5, 5, 4)


def _fake_chunk(t, batch, k):
    """A chunk whose entry j for env b reads 100 * plan step + 10 * j + b (every dim)."""
    v = 100.0 * t + 10.0 * jnp.arange(k)[None, :] + jnp.arange(batch)[:, None]
    return jnp.broadcast_to(v[..., None], (batch, k, 7)).astype(jnp.float32)


def _run(k, execute, steps, batch=3, coef=None):
    """Executes fake chunks for `steps` control steps in a jitted scan, re-planning when the
    step is a multiple of `execute` (as the eval rollout's agent does)."""
    slots = H.buffer_slots(k, execute, coef is not None)

    def body(buf, t):
        buf = jax.lax.cond(
            t % execute == 0,
            lambda b: H.push_chunk(b, _fake_chunk(t, batch, k), t, execute),
            lambda b: b,
            buf,
        )
        return buf, H.chunk_action(buf, t, execute, coef)

    _, acts = jax.jit(
        lambda: jax.lax.scan(body, H.init_buffer(slots, batch, k, 7), jnp.arange(steps))
    )()
    return np.asarray(acts)  # (steps, B, 7)


def test_receding_horizon_applies_the_scheduled_entry_of_the_newest_chunk():
    # K = 4, execute 2: step t applies entry t mod 2 of the chunk planned at 2 * (t // 2).
    acts = _run(4, 2, 7)
    want = [
        [100 * p + 10 * j + b for b in range(3)]
        for p, j in [(0, 0), (0, 1), (2, 0), (2, 1), (4, 0), (4, 1), (6, 0)]
    ]
    np.testing.assert_array_equal(acts[..., 0], np.asarray(want, np.float32))
    assert (acts == acts[..., :1]).all()
    # execute = K: every entry of a chunk, then the next chunk.
    acts = _run(3, 3, 6)
    want = [100 * p + 10 * j for p, j in [(0, 0), (0, 1), (0, 2), (3, 0), (3, 1), (3, 2)]]
    np.testing.assert_array_equal(acts[:, 0, 0], np.asarray(want, np.float32))


def test_temporal_ensemble_weights_older_chunks_as_act():
    # K = 3, execute 1, m = 0.5. Step t is covered by the chunks planned at t-2, t-1, t
    # (those that exist), entries 2, 1, 0; ACT's weights exp(-m i), i = 0 the oldest.
    m, k = 0.5, 3
    acts = _run(k, 1, 5, batch=2, coef=m)
    for t in range(5):
        plans = [p for p in range(max(0, t - k + 1), t + 1)]  # oldest first
        w = np.exp(-m * np.arange(len(plans)))
        for b in range(2):
            vals = np.array([100 * p + 10 * (t - p) + b for p in plans], np.float64)
            np.testing.assert_allclose(acts[t, b, 0], (w * vals).sum() / w.sum(), rtol=1e-6)
    # execute 2 with K = 4: chunks two steps apart; step 5 sees those of steps 2 and 4.
    acts = _run(4, 2, 6, batch=1, coef=m)
    w = np.exp(-m * np.arange(2))
    vals = np.array([100 * 2 + 10 * 3, 100 * 4 + 10 * 1], np.float64)
    np.testing.assert_allclose(acts[5, 0, 0], (w * vals).sum() / w.sum(), rtol=1e-6)
    # step 0 has a single chunk: its first entry whatever the weights.
    np.testing.assert_allclose(acts[0, 0, 0], 0.0)


def test_execute_must_fit_the_chunk():
    with pytest.raises(ValueError, match="execute"):
        H.check_execute(4, 5)
    with pytest.raises(ValueError, match="execute"):
        H.check_execute(4, 0)


# ---------------------------------------------------------------------------- data + train
def _write_proprio_dataset(root, length=6):
    """One task file (2 demos) of train_testlib frames with a moving ee_pos / fingers."""
    import train_testlib as tl

    from oat_jax.data import hdf5

    demos = []
    for d in range(2):
        frames = [tl.frame(0, d, t) for t in range(length)]
        imgs, segs, kps, acts = (np.stack(x) for x in zip(*frames))
        t = np.arange(length, dtype=np.float32)[:, None]
        demos.append(
            {
                hdf5.ACTIONS: acts,
                hdf5.STATES: np.zeros((length, 4), np.float32),
                hdf5.REWARDS: np.zeros(length, np.float32),
                hdf5.DONES: np.eye(1, length, length - 1, dtype=np.uint8)[0],
                hdf5.AGENTVIEW_RGB: imgs,
                hdf5.AGENTVIEW_SEG: segs,
                hdf5.GRIPPER_PX: kps,
                hdf5.EE_POS: np.concatenate([0.1 * t + d, -0.2 * t, 0.05 * t * t], 1),
                hdf5.GRIPPER_STATES: np.concatenate([0.04 - 0.005 * t, 0.01 * t], 1),
            }
        )
    hdf5.write_task_file(
        f"{root}/task_0.hdf5", demos, {"language_instruction": tl.INSTRUCTIONS[0]}, required=()
    )
    return root


def test_loader_samples_carry_chunks_prompt_rows_and_normalised_proprio(tmp_path):
    import train_testlib as tl

    from oat_jax import text
    from oat_jax.data import pipeline
    from oat_jax.data import stats as stats_lib

    root = _write_proprio_dataset(str(tmp_path))
    files = pipeline.open_task_files(root)
    tok = text.Tokenizer.train_local(tl.INSTRUCTIONS)
    spec = pipeline.PipelineSpec(
        image_size=64, patch_size=8, max_len=48, proprio=True, action_head="l1", action_chunk=3
    )
    hw = pipeline.check_dataset(files, spec)
    stats = stats_lib.compute_stats(files)
    pstats = stats_lib.load_or_compute_proprio(str(tmp_path), files)
    # proprio statistics: numpy's quantiles of the 12 stacked vectors, by hand
    pro = np.concatenate(
        [
            np.concatenate([f.read(d, "obs/ee_pos"), f.read(d, "obs/gripper_states")], 1)
            for f in files
            for d in range(2)
        ]
    ).astype(np.float64)
    np.testing.assert_allclose(pstats.q01, np.quantile(pro, 0.01, 0), rtol=1e-6)
    np.testing.assert_allclose(pstats.q99, np.quantile(pro, 0.99, 0), rtol=1e-6)
    loader = pipeline.FrameLoader(
        files, spec, hw, norm_stats=stats, tokenizer=tok, proprio_stats=pstats
    )
    rng = np.random.default_rng(0)
    for t, steps in [(0, [0, 1, 2]), (4, [4, 5, 5]), (5, [5, 5, 5])]:
        s = loader.random_map(np.array([0, 1, t]), rng)
        want = np.stack([tl.frame(0, 1, j)[3] for j in steps])
        np.testing.assert_array_equal(s["actions"], want)
        row = tok.inference_tokens([tl.INSTRUCTIONS[0]], 48)
        np.testing.assert_array_equal(s["ids"], row["ids"][0])
        assert "loss_mask" not in s
        lo, hi = np.quantile(pro, 0.01, 0), np.quantile(pro, 0.99, 0)
        ref = np.clip(2 * (pro[6 + t] - lo) / (hi - lo + 1e-8) - 1, -1, 1)
        np.testing.assert_allclose(s["proprio"], ref, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("head", ["parallel", "l1", "flow", "l1:per_step"])
def test_tiny_train_of_each_chunked_head_runs_and_its_policy_returns_chunks(tmp_path, head):
    import train_testlib as tl

    from oat_jax.observation import Observation
    from oat_jax.policy import load_policy
    from oat_jax.train import loop

    root = _write_proprio_dataset(str(tmp_path / "data"))
    c = tl.tiny_config(root, steps=3, ckpt_every=3, batch_size=4)
    head, _, positions = head.partition(":")
    c.model.action_head, c.model.action_chunk, c.model.proprio = head, 3, True
    c.model.action_positions = positions or "per_dim"
    if head == "l1":  # sim_best's input path: crop augmentation and oracle masks in the step
        c.data.image_aug = c.data.device_transforms = True
    last = loop.train(c, str(tmp_path / "run"))
    assert np.isfinite(last["loss"]) and np.isfinite(last["l1_unnorm"])
    if head == "parallel":
        assert 0.0 <= last["action_accuracy"] <= 1.0
    policy = load_policy(str(tmp_path / "run"), prompt_len=48)
    img, seg, kp, _ = tl.frame(0, 0, 2)
    from oat_jax.data import transforms as T

    obs = Observation(
        images=img,
        object_masks=T.oracle_masks(seg, 7, (8, 8)),
        gripper_kp=kp[:2],
        gripper_valid=np.asarray(True),
        proprio=np.array([0.2, -0.4, 0.2, 0.03, 0.02], np.float32),
    )
    chunk = policy.act(obs, tl.INSTRUCTIONS[0])
    assert chunk.shape == (3, 7) and np.isfinite(chunk).all()
    # de-normalised predictions stay inside the q01..q99 box of the training actions
    s = policy.norm_stats
    inside = (chunk >= s.q01 - 1e-5) & (chunk <= s.q99 + 1e-5)
    assert inside[:, s.mask].all()


def test_vla_agent_executes_chunks_receding_horizon_in_an_env_batch():
    """`evaluate.vla_agent` over 3 envs for 7 control steps, as the rollout's loop calls it:
    a stand-in policy returns chunks that name their plan step; the applied actions follow
    the hand-written schedule, the policy runs only at re-plans, and it sees the env's
    (ee_pos, gripper_state) as proprio."""
    import types

    from oat_jax import evaluate as ev
    from oat_jax.observation import Observation

    calls = []

    class StandIn:
        chunk, needs_masks, needs_gripper, state = 4, False, False, ()
        cfg = types.SimpleNamespace(proprio=True)

        def apply(self, params, obs):
            calls.append(obs.proprio.shape)
            # plan step read back from the proprio the agent built: ee_pos[0] = 10 * t
            t = obs.proprio[:, 0] / 10.0
            return _fake_chunk(0, 3, 4) + 100.0 * t[:, None, None]

        def prompt_tokens(self, instructions):
            return np.zeros((len(instructions), 2), np.int32), np.ones((len(instructions), 2), bool)

    def state_at(t):
        ee = jnp.stack([jnp.full(3, 10.0 * t), jnp.zeros(3), jnp.zeros(3)], 1)
        return types.SimpleNamespace(ee_pos=ee, gripper_state=jnp.zeros((3, 2)))

    for coef, want_fn in [(None, lambda t: 100 * (t - t % 2) + 10 * (t % 2)), (0.5, None)]:
        agent = ev.vla_agent(StandIn(), execute=2, ensemble_coef=coef)
        obs = Observation(images=jnp.zeros((3, 8, 8, 3), jnp.uint8))
        ids, mask = StandIn().prompt_tokens(["a"] * 3)

        def body(carry, t):
            assert agent.lazy_obs  # it renders only when it re-plans
            carry, a = agent.act((), carry, state_at(t), lambda: obs, ids, mask)
            return carry, a

        carry0 = agent.init((), jnp.zeros(3), state_at(0))
        _, acts = jax.lax.scan(body, carry0, jnp.arange(7))
        acts = np.asarray(acts)
        if coef is None:
            want = np.array([[want_fn(t) + b for b in range(3)] for t in range(7)], np.float32)
            np.testing.assert_allclose(acts[..., 0], want, atol=1e-4)
        else:
            # step 3: chunks of steps 0 and 2 cover it (entries 3 and 1), weights 1, e^-0.5
            w = np.exp(-0.5 * np.arange(2))
            np.testing.assert_allclose(
                acts[3, 0, 0], (w * [30.0, 210.0]).sum() / w.sum(), rtol=1e-5
            )
    assert calls and all(c == (3, 5) for c in calls)  # (ee_pos, gripper_state) per env


def test_snap_gripper_picks_the_nearest_level_and_leaves_the_arm():
    a = jnp.array([[0.1, -0.2, 0.3, 0, 0, 0.5, -0.4], [0, 0, 0, 0, 0, 0, 0.64]], jnp.float32)
    out = np.asarray(H.snap_gripper(a, (-1.0, 0.3, 1.0)))
    np.testing.assert_array_equal(out[:, :6], np.asarray(a)[:, :6])
    # -0.4: 0.6 from -1, 0.7 from 0.3; 0.64: 0.34 from 0.3, 0.36 from 1
    np.testing.assert_allclose(out[:, 6], [-1.0, 0.3])
    np.testing.assert_allclose(np.asarray(H.snap_gripper(a, (-1.0, 1.0)))[:, 6], [-1.0, 1.0])
    assert H.snap_gripper(a, ()) is a
    chunks = jnp.tile(a[:, None], (1, 4, 1))  # (B, K, 7): every step snapped alike
    np.testing.assert_allclose(
        np.asarray(H.snap_gripper(chunks, (-1.0, 1.0)))[:, :, 6], [[-1.0] * 4, [1.0] * 4]
    )


def test_vla_agent_snaps_the_ensembled_gripper_command():
    """Two chunks' gripper entries -1 and +1 ensemble (weights 1, e^-m) to a value in
    between; the agent with levels (-1, 1) executes its nearest level, the arm unchanged."""
    import types

    from oat_jax import evaluate as ev
    from oat_jax.observation import Observation

    class StandIn:
        chunk, needs_masks, needs_gripper, state = 2, False, False, ()
        cfg = types.SimpleNamespace(proprio=False)

        def apply(self, params, obs):
            # a plan at step t: gripper -1 at t = 0, +1 at t = 1; arm dims 0.5
            sign = jnp.where(obs.images[:, 0, 0, 0] > 0, 1.0, -1.0)
            arm = jnp.full((obs.images.shape[0], 2, 6), 0.5)
            return jnp.concatenate(
                [arm, jnp.broadcast_to(sign[:, None, None], (sign.shape[0], 2, 1))], -1
            )

        def prompt_tokens(self, instructions):
            return np.zeros((len(instructions), 2), np.int32), np.ones((len(instructions), 2), bool)

    ids, mask = StandIn().prompt_tokens(["a"])
    for m, levels, want in [(0.1, (), None), (0.1, (-1.0, 1.0), -1.0), (-2.0, (-1.0, 1.0), 1.0)]:
        agent = ev.vla_agent(StandIn(), execute=1, ensemble_coef=m, gripper_levels=levels)
        carry = agent.init((), jnp.zeros(1), None)
        for t in range(2):
            obs = Observation(images=jnp.full((1, 4, 4, 3), t, jnp.uint8))
            carry, a = agent.act((), carry, None, lambda: obs, ids, mask)
        a = np.asarray(a)[0]
        np.testing.assert_allclose(a[:6], 0.5)
        w = np.exp(-m * np.arange(2))  # step 1: chunks of steps 0 (-1) and 1 (+1)
        raw = (w * [-1.0, 1.0]).sum() / w.sum()
        assert 0 < abs(raw) < 1
        np.testing.assert_allclose(a[6], raw if want is None else want, rtol=1e-5)
        if want is not None:
            assert np.sign(raw) == want
