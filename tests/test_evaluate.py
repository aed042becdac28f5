"""Batched MJX evaluation: observation parity with the training pipeline, a trained tiny VLA
through the CLI, batch independence, determinism, reports, videos, refusals, the expert.

Compiles, all shared through module fixtures: the tiny VLA's train step (in-process
`loop.train`), one fused VLA rollout (3 envs, 6 steps), and for the slow expert check one
expert rollout plus a one-env `expert.rollout` reference.
"""

import contextlib
import importlib.util
import io
import json
import math
import os
import warnings

import imageio.v2 as imageio
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import train_testlib as tl

from oat_jax import actions as actions_lib
from oat_jax import checkpoint as ckpt_lib
from oat_jax import evaluate as ev
from oat_jax.cli import OatError
from oat_jax.data import hdf5, pipeline
from oat_jax.sim import env as env_lib
from oat_jax.sim import expert as expert_lib
from oat_jax.sim import observe as obs_lib
from oat_jax.sim import render as render_lib
from oat_jax.sim import scene, tasks
from oat_jax.train import loop

TASKS = ("spatial/0", "spatial/1")
EPISODES, MAX_STEPS, BATCH, SIZE = 2, 6, 3, 64


def _load_cli():
    spec = importlib.util.spec_from_file_location("eval_cli", os.path.join(tl.ROOT, "eval.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


eval_cli = _load_cli()


def training_action(t: int, e: int) -> np.ndarray:
    """The action the tiny VLA is trained to take on the reset frame of (task t, episode e)."""
    return np.array(
        [
            0.8 - 0.5 * t - 0.3 * e,
            -0.6 + 0.4 * e + 0.2 * t,
            0.5 * (-1) ** e,
            0.0,
            0.0,
            0.3 * (t - e),
            1.0 if t else -1.0,
        ],
        np.float32,
    )


def write_reset_frames(root: str) -> str:
    """A generate.py-schema dataset whose demos are the reset frames (one frame each) of the
    eval init states 0..EPISODES-1 of TASKS, rendered as sim/generate.py renders them."""
    env = env_lib.Env(image_size=SIZE)
    renderer = render_lib.Renderer(env.mj_model, SIZE, SIZE, scene.CAMERA_NAME)
    seg_lut = jnp.asarray(np.concatenate([[0], env.info.geom_object]).astype(np.uint8))

    @jax.jit
    def frames(qpos, task_ids):
        s = env.reset_to(qpos, task_ids)
        rgb, geom_id, _ = render_lib.render_batch(renderer, s.data)
        return {
            hdf5.AGENTVIEW_RGB: rgb,
            hdf5.AGENTVIEW_SEG: seg_lut[geom_id + 1],
            hdf5.GRIPPER_PX: jnp.concatenate(
                [s.gripper_px, s.gripper_visible[:, None].astype(jnp.float32)], -1
            ),
            hdf5.EE_POS: s.ee_pos,
            hdf5.GRIPPER_STATES: s.gripper_state,
            hdf5.STATES: jnp.concatenate([s.data.qpos, s.data.qvel], -1),
        }

    for t, name in enumerate(TASKS):
        q = tasks.eval_init_states(name, EPISODES, 0)
        f = jax.device_get(frames(q, np.full(EPISODES, tasks.task_id(name), np.int32)))
        demos = [
            {
                **{k: np.asarray(v[e : e + 1]) for k, v in f.items()},
                hdf5.ACTIONS: training_action(t, e)[None],
                hdf5.REWARDS: np.ones(1, np.uint8),
                hdf5.DONES: np.ones(1, np.uint8),
            }
            for e in range(EPISODES)
        ]
        hdf5.write_task_file(
            os.path.join(root, f"task_{t}.hdf5"),
            demos,
            {"language_instruction": tasks.get(name).instruction},
            required=hdf5.GENERATED_KEYS,
        )
    return root


def read_mp4(path: str) -> np.ndarray:
    with warnings.catch_warnings():  # ffmpeg runs as a subprocess (fork under JAX's threads)
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
        with imageio.get_reader(path) as reader:
            return np.stack([f for f in reader])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """configs/tiny.py trained (real train step) to memorise the reset frames."""
    base = tmp_path_factory.mktemp("eval_train")
    data = write_reset_frames(str(base / "data"))
    workdir = str(base / "run")
    config = tl.tiny_config(data, steps=90, ckpt_every=90, log_every=30)
    last = loop.train(config, workdir)
    return data, workdir, last


@pytest.fixture(scope="module")
def vla_run(trained, tmp_path_factory):
    """`python eval.py` on the trained checkpoint: 2 tasks x 2 episodes, 6 steps, 3 envs per
    chunk (2 chunks, one padded), one video per task."""
    _, workdir, _ = trained
    out = str(tmp_path_factory.mktemp("eval_out"))
    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        result = eval_cli.main(
            [
                f"--checkpoint={workdir}",
                f"--tasks={','.join(TASKS)}",
                f"--episodes_per_task={EPISODES}",
                f"--batch_size={BATCH}",
                "--videos_per_task=1",
                f"--max_steps={MAX_STEPS}",
                f"--out={out}",
                "--progress=0",
            ]
        )
    return result, out, text.getvalue()


# ----------------------------------------------------------------- planning and reports
def test_plan_chunks_places_every_episode_once_videos_first():
    for n_tasks, eps, vids, batch in [(2, 2, 1, 3), (3, 5, 2, 4), (4, 50, 2, 64), (1, 1, 0, 1)]:
        chunks, v = ev.plan_chunks(n_tasks, eps, vids, batch)
        jobs = [j for c in chunks for j in c if j is not None]
        assert sorted((j.task, j.episode) for j in jobs) == [
            (t, e) for t in range(n_tasks) for e in range(eps)
        ]
        assert len(chunks) == math.ceil(n_tasks * eps / batch)
        assert all(len(c) == batch for c in chunks)
        recorded = {(j.task, j.episode) for c in chunks for j in c[:v] if j is not None}
        assert {(t, e) for t in range(n_tasks) for e in range(min(vids, eps))} <= recorded
        assert v == (math.ceil(n_tasks * min(vids, eps) / len(chunks)) if vids else 0)
        assert (
            all(j is None for j in chunks[-1][chunks[-1].index(None) :])
            if None in chunks[-1]
            else True
        )
        assert all(None not in c for c in chunks[:-1])


def test_summary_against_hand_computation():
    names = ["spatial/0", "spatial/1", "goal/3"]
    success = np.array([[1, 1, 1, 0], [0, 0, 0, 0], [1, 0, 1, 0]], bool)
    steps = np.array([[10, 20, 30, 120], [120] * 4, [50, 120, 70, 120]])
    r = ev.summarize(names, success, steps)
    t0 = r["tasks"]["spatial/0"]
    assert (t0["successes"], t0["episodes"], t0["success_rate"]) == (3, 4, 0.75)
    assert t0["se"] == pytest.approx(math.sqrt(0.75 * 0.25 / 4))  # 0.2165
    assert t0["mean_steps"] == 45.0 and t0["success_by_episode"] == [1, 1, 1, 0]
    assert r["tasks"]["spatial/1"]["se"] == 0.0
    sp = r["suites"]["spatial"]
    assert sp["success_rate"] == pytest.approx(0.375) and sp["episodes"] == 8
    assert sp["se"] == pytest.approx(math.sqrt(0.75 * 0.25 / 4) / 2)
    assert r["suites"]["goal"]["se"] == pytest.approx(0.25)  # sqrt(.25/4)
    assert r["overall"]["success_rate"] == pytest.approx((0.75 + 0 + 0.5) / 3)
    assert r["overall"]["se"] == pytest.approx(math.sqrt(0.75 * 0.25 / 4 + 0.25 / 4) / 3)
    info = {
        "tasks": {
            "spatial/0": {"attempts": 100, "successes": 80},
            "spatial/1": {"attempts": 100, "successes": 90},
        }
    }
    assert ev.compare_to_generation(r, info) == ["spatial/1"]  # 0 vs 0.9: > 3 SE apart
    assert r["tasks"]["spatial/0"]["generation_success_rate"] == 0.8
    assert r["tasks"]["spatial/0"]["generation_se"] == pytest.approx(0.04)
    table = ev.format_table(r)
    assert "spatial/0" in table and "0.750" in table and "0.800" in table
    assert "differs from generation by > 3 SE: spatial/1" in table
    assert "goals" not in table  # no subgoal columns without goals


def test_success_by_time_against_hand_computation(tmp_path):
    # spatial/0's horizon is 120 steps at 10 Hz, goal/7's 80 (tasks._HORIZON)
    names = ["spatial/0", "goal/7"]
    assert [tasks.get(n).horizon for n in names] == [120, 80]
    success = np.array([[1, 1, 1, 0], [1, 1, 0, 0]], bool)
    steps = np.array([[30, 61, 150, 240], [20, 100, 160, 160]])
    r = ev.summarize(names, success, steps, horizon_scale=2.0)
    assert r["time_fractions"] == [0.25, 0.5, 0.75, 1.0, 1.5, 2.0]
    sp, goal = r["tasks"]["spatial/0"], r["tasks"]["goal/7"]
    assert sp["steps_by_episode"] == [30, 61, 150, 240]
    # 30 <= 30; 61 > 60 until 90; 150 <= 180: 1, 1, 2, 2, 3, 3 of 4
    assert sp["success_within"] == [0.25, 0.25, 0.5, 0.5, 0.75, 0.75]
    # 20 <= 20; 100 <= 120 (1.5 h)
    assert goal["success_within"] == [0.25, 0.25, 0.25, 0.25, 0.5, 0.5]
    assert r["overall"]["success_within"] == pytest.approx([0.25, 0.25, 0.375, 0.375, 0.625, 0.625])
    assert r["suites"]["goal"]["success_within"] == goal["success_within"]
    # at 20 Hz a step is half the time: the horizon is 240 steps
    r20 = ev.summarize(names, success, steps, control_hz=20.0, horizon_scale=1.0)
    assert r20["time_fractions"] == [0.25, 0.5, 0.75, 1.0]
    assert r20["tasks"]["spatial/0"]["success_within"] == [0.25, 0.5, 0.75, 0.75]
    # a scale off the grid is read too; the table prints every fraction
    r3 = ev.summarize(names, success, steps, horizon_scale=1.2)
    assert r3["time_fractions"] == [0.25, 0.5, 0.75, 1.0, 1.2]
    table = ev.format_table(r)
    assert " 2.00h" in table and "0.625" in table
    # the curve: at t = 1.5 the table's value; at t = 0 nothing
    r["settings"] = {"control_hz": 10.0}
    t, curves = ev.success_curve(r, points=9)  # t = 0, 0.25, ..., 2.0
    np.testing.assert_allclose(t, np.linspace(0, 2, 9))
    np.testing.assert_allclose(
        curves["overall"][[0, 1, 2, 3, 4, 6, 8]], [0, 0.25, 0.25, 0.375, 0.375, 0.625, 0.625]
    )
    np.testing.assert_allclose(curves["spatial"][[1, 2, 8]], [0.25, 0.25, 0.75])
    png = ev.plot_success_by_time(r, str(tmp_path / "s.png"))
    with open(png, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_subgoal_rates_against_hand_computation():
    names = ["long/0", "spatial/0"]
    success = np.array([[0, 1, 0, 0], [1, 0, 0, 1]], bool)
    goals = np.zeros((2, 4, tasks.MAX_GOALS), bool)
    goals[0, :, 0] = [1, 1, 1, 0]
    goals[0, :, 1] = [0, 1, 0, 0]
    goals[1, :, 0] = [1, 0, 0, 1]
    goals[1, :, 1] = True  # spatial/0's padding goal: ignored
    r = ev.summarize(names, success, np.full((2, 4), 100), goals)
    long0, sp0 = r["tasks"]["long/0"], r["tasks"]["spatial/0"]
    assert long0["subgoals"] == 2 and long0["subgoal_rates"] == [0.75, 0.25]
    assert long0["subgoal_rate"] == pytest.approx((0.5 + 1 + 0.5 + 0) / 4)
    assert sp0["subgoals"] == 1 and sp0["subgoal_rates"] == [0.5] and sp0["subgoal_rate"] == 0.5
    assert r["suites"]["long"]["subgoal_rate"] == 0.5
    assert r["overall"]["subgoal_rate"] == pytest.approx(0.5)
    table = ev.format_table(r)
    assert "goals" in table and "goals 0.500" in table
    with pytest.raises(ValueError, match=r"goals must be \(2, 4, 'G'\)"):
        ev.summarize(names, success, np.full((2, 4), 100), goals[:, :3])


# ----------------------------------------------------------------- the trained VLA
@pytest.mark.slow
def test_cli_report_table_and_videos(trained, vla_run):
    result, out, text = vla_run
    report = json.load(open(os.path.join(out, ev.REPORT_FILE)))
    ep = result.episodes
    for t, name in enumerate(TASKS):
        row = report["tasks"][name]
        assert row["success_by_episode"] == ep.success[t].astype(int).tolist()
        assert row["successes"] == int(ep.success[t].sum()) and row["episodes"] == EPISODES
        assert row["mean_steps"] == float(ep.steps[t].mean())
        assert all(0 < n <= MAX_STEPS for n in ep.steps[t])
    assert report["policy"] == "vla" and report["step"] == 90
    assert report["checkpoint"] == os.path.abspath(trained[1])
    assert report["config"]["model"]["visual_tokenizer"] == "oat"
    timing = report["timing"]
    assert timing["env_steps"] == int(ep.steps.sum()) and timing["env_steps_per_s"] > 0
    assert timing["compile_s"] > 0 and timing["chunks"] == 2 and timing["batch_size"] == BATCH
    assert "env-steps/s" in text and "spatial/0" in text and "overall" in text
    # one mp4 per task: steps + 1 frames of (raw | overlay), upscaled 4x
    for t, name in enumerate(TASKS):
        (rel,) = report["tasks"][name]["videos"]
        frames = read_mp4(os.path.join(out, rel))
        rec = ep.videos[(t, 0)]
        assert frames.shape == (ep.steps[t, 0] + 1, 4 * SIZE, 8 * SIZE, 3)
        raw = np.repeat(np.repeat(rec["frames"], 4, 1), 4, 2).astype(float)
        assert np.abs(frames[:, 20:, : 4 * SIZE].astype(float) - raw[:, 20:]).mean() < 6.0
        assert rel.endswith("_success.mp4" if ep.success[t, 0] else "_failure.mp4")
        assert report["tasks"][name]["steps_by_episode"] == ep.steps[t].tolist()
    assert os.path.isfile(os.path.join(out, ev.SUCCESS_PLOT))
    assert "success by" in text


@pytest.mark.slow
def test_eval_sees_the_training_frames_and_reproduces_training_actions(trained, vla_run):
    data, workdir, last = trained
    result, _, _ = vla_run
    ep = result.episodes
    # 1. The rollout's first observation is exactly what the training pipeline fed.
    files = pipeline.open_task_files(data)
    spec = pipeline.PipelineSpec(
        image_size=SIZE, patch_size=8, fields=("images", "masks", "keypoints")
    )
    loader = pipeline.FrameLoader(files, spec, (SIZE, SIZE))
    for t in range(len(TASKS)):
        sample = loader.random_map(np.array([t, 0, 0]), np.random.default_rng(0))
        rec = ep.videos[(t, 0)]
        np.testing.assert_array_equal(rec["frames"][0], sample["images"])
        np.testing.assert_allclose(
            rec["masks"][0].astype(np.float32), sample["object_masks"], atol=1e-3
        )  # float16 in the video record
        np.testing.assert_array_equal(rec["keypoints"][0][:2], sample["gripper_kp"])
        assert bool(rec["keypoints"][0][2]) == bool(sample["gripper_valid"])
    # 2. On those frames the trained policy takes its training actions (to the bin).
    policy, _, _ = ev.load_vla(workdir)
    # Restored as numpy, held on the device (not copied there again on every call).
    assert all(isinstance(x, jax.Array) for x in jax.tree.leaves(policy.state))
    stats, tok = policy.norm_stats, policy.action_tokenizer
    for t in range(len(TASKS)):
        for e in range(EPISODES):
            a = training_action(t, e)
            want = actions_lib.unnormalize(
                tok.decode(tok.encode(actions_lib.normalize(a, stats))), stats
            )
            got = ep.actions[t][e][0]
            bin_width = np.where(stats.mask, (stats.q99 - stats.q01) / 255 * 1.01, 2 / 255 * 1.01)
            assert np.all(np.abs(got - want) <= bin_width + 1e-6), (t, e, got, want)


@pytest.mark.slow
def test_batched_equals_single_env_evals_and_same_seed_same_numbers(vla_run):
    result, _, _ = vla_run
    ep, rollout = result.episodes, result.rollout
    agent = rollout.agent
    spec = obs_lib.ObsSpec(**result.report["obs"])
    # each episode alone in a chunk (the other slots pad with copies of it)
    for t, name in enumerate(TASKS):
        for e in range(EPISODES):
            one = ev.run_episodes(
                agent,
                spec,
                ev.EvalSettings(
                    tasks=(name,),
                    episodes_per_task=1,
                    first_episode=e,
                    batch_size=BATCH,
                    videos_per_task=0,
                    max_steps=MAX_STEPS,
                ),
                rollout=rollout,
                progress=False,
            )
            assert one.success[0, 0] == ep.success[t, e]
            assert one.steps[0, 0] == ep.steps[t, e]
            np.testing.assert_array_equal(one.actions[0][0], ep.actions[t][e])
    # the same run again (same seed), and with the tasks in the other order (other chunks)
    for names in (TASKS, TASKS[::-1]):
        again = ev.run_episodes(
            agent,
            spec,
            ev.EvalSettings(
                tasks=names,
                episodes_per_task=EPISODES,
                batch_size=BATCH,
                videos_per_task=1,
                max_steps=MAX_STEPS,
            ),
            rollout=rollout,
            progress=False,
        )
        order = [TASKS.index(n) for n in names]
        np.testing.assert_array_equal(again.success, ep.success[order])
        np.testing.assert_array_equal(again.steps, ep.steps[order])
        for i, t in enumerate(order):
            for e in range(EPISODES):
                np.testing.assert_array_equal(again.actions[i][e], ep.actions[t][e])
    assert rollout.compile_s == result.episodes.timing["compile_s"]  # never recompiled
    longer = ev.EvalSettings(tasks=TASKS, episodes_per_task=1, horizon_scale=2.0)
    with pytest.raises(ValueError, match="rollout runs horizons x 1.0"):
        ev.run_episodes(agent, spec, longer, rollout=rollout, progress=False)


# ----------------------------------------------------------------- refusals
@pytest.mark.slow
def test_refuses_bad_checkpoints(trained, tmp_path):
    _, workdir, _ = trained
    variables, config, stats = ckpt_lib.load_for_inference(workdir)
    bare = ckpt_lib.save_params(str(tmp_path / "no_stats"), variables, config)
    with pytest.raises(ckpt_lib.CheckpointError, match="no action norm statistics"):
        ev.load_vla(bare)
    with pytest.raises(ckpt_lib.CheckpointError, match="no action norm statistics"):
        eval_cli.main([f"--checkpoint={bare}", "--tasks=spatial/0", "--progress=0"])
    config.stage = "objects"
    other = ckpt_lib.save_params(str(tmp_path / "objects"), variables, config, norm_stats=stats)
    with pytest.raises(ckpt_lib.CheckpointError, match="'objects' checkpoint, not a VLA"):
        ev.load_vla(other)
    # another model config (the 5x5 agent-grid ablation) than the checkpoint's
    with pytest.raises(ckpt_lib.CheckpointError, match="grid_size: 3 .checkpoint. vs 5"):
        eval_cli.main(
            [
                f"--checkpoint={workdir}",
                "--tasks=spatial/0",
                "--progress=0",
                f"--config={os.path.join(tl.ROOT, 'configs', 'tiny.py')}:grid5",
            ]
        )
    with pytest.raises(OatError, match="no checkpoint at"):
        eval_cli.main([f"--checkpoint={tmp_path / 'missing'}", "--progress=0"])


@pytest.mark.slow
def test_a_second_eval_keeps_the_first_runs_results(trained):
    """Two runs with the same flags and no --out: two folders named by the settings, the
    first's report untouched, every flag recorded (vla_run's shapes: a compile-cache hit)."""
    _, workdir, _ = trained
    flags = [
        f"--checkpoint={workdir}",
        f"--tasks={','.join(TASKS)}",
        f"--episodes_per_task={EPISODES}",
        f"--batch_size={BATCH}",
        "--videos_per_task=1",
        f"--max_steps={MAX_STEPS}",
        "--progress=0",
        "--seed=4",
    ]
    first = os.path.join(workdir, "eval", f"vla_step90_spatial0+spatial1_s4_e{EPISODES}")
    with contextlib.redirect_stdout(io.StringIO()):
        eval_cli.main(flags)
        with open(os.path.join(first, ev.REPORT_FILE), "rb") as f:
            before = f.read()
        second = eval_cli.main(flags).report
    assert second["out"] == first + "-2"
    with open(os.path.join(first, ev.REPORT_FILE), "rb") as f:
        assert f.read() == before
    assert second["args"] == {**vars(eval_cli.parse_args(flags))}
    assert sorted(os.listdir(first + "-2")) == sorted(os.listdir(first))


@pytest.mark.slow
def test_eval_defaults_to_the_trained_tasks_and_refuses_non_finite_weights(trained, tmp_path):
    _, workdir, _ = trained
    meta = ckpt_lib.load_meta(workdir)
    assert meta["trained_on"]["instructions"] == sorted(tasks.get(n).instruction for n in TASKS)
    names, source = eval_cli._task_names(eval_cli.parse_args([]), meta, None)
    assert set(names) >= set(TASKS) and all(
        tasks.get(n).instruction in meta["trained_on"]["instructions"] for n in names
    )
    # A diverged run's weights are refused before any rollout; with --config=configs/tiny.py,
    # whose vocab_size 0 is a placeholder, the model config is accepted (the refusal is the
    # weights', not "vocab_size: 768 vs 0").
    variables, config, stats = ckpt_lib.load_for_inference(workdir)
    first = next(iter(variables))
    variables[first] = jax.tree.map(lambda x: np.full_like(x, np.nan), variables[first])
    tok = ckpt_lib.load_tokenizer_proto(workdir)
    nan = ckpt_lib.save_params(
        str(tmp_path / "nan"),
        variables,
        config,
        norm_stats=stats,
        tokenizer_bytes=tok[0],
        tokenizer_kind=tok[1],
    )
    with pytest.raises(ckpt_lib.CheckpointError, match="has non-finite weights in"):
        eval_cli.main(
            [
                f"--checkpoint={nan}",
                "--tasks=spatial/0",
                "--progress=0",
                f"--config={os.path.join(tl.ROOT, 'configs', 'tiny.py')}",
            ]
        )
    assert not os.path.exists(os.path.join(os.path.dirname(nan), "eval"))


def test_cli_defaults_follow_train_py():
    args = eval_cli.parse_args([])
    assert args.checkpoint == os.path.join("runs", "tiny")  # train.py: runs/<config name>
    assert args.policy == "vla" and args.episodes_per_task == 0 and args.seed == 0
    names, _ = eval_cli._task_names(args, None, tl.load_config("tiny"))
    assert names == tuple(t.name for t in tasks.suite("spatial"))  # what tiny trains on
    assert (
        len(eval_cli._task_names(eval_cli.parse_args(["--suites=goal,long"]), None, None)[0]) == 20
    )


# ----------------------------------------------------------------- the expert
@pytest.mark.slow
def test_expert_through_the_eval_loop_equals_expert_rollout(tmp_path):
    # long/5: the expert reaches its first subgoal by step ~55, its second not within 60
    names, n_ep, steps = ("goal/7", "spatial/2", "long/5"), 2, 60
    info = {"tasks": {"goal/7": {"attempts": 40, "successes": 40}}}
    path = tmp_path / "dataset_info.json"
    path.write_text(json.dumps(info))
    result = eval_cli.main(
        [
            "--policy=expert",
            f"--checkpoint={tmp_path / 'none'}",
            f"--tasks={','.join(names)}",
            f"--episodes_per_task={n_ep}",
            f"--batch_size={BATCH}",
            f"--max_steps={steps}",
            "--videos_per_task=1",
            f"--dataset_info={path}",
            "--resolution=32",
            f"--out={tmp_path / 'out'}",
            "--progress=0",
            "--seed=0",
        ]
    )
    ep, report = result.episodes, result.report
    # Reference: each episode alone through sim.expert.rollout, with the documented keys.
    env = env_lib.Env(image_size=32)

    @jax.jit
    def single(qpos, task_id, key):
        s0 = env.reset_to(qpos[None], task_id[None])
        policy = expert_lib.Policy(
            lambda rng, s: expert_lib.expert_init(key, s, env.control_hz),
            lambda p, s, rng: expert_lib.expert_act(p, s, jax.random.fold_in(key, s.t[0])),
        )
        final, traj = expert_lib.rollout(
            env,
            task_id[None],
            jax.random.key(0),
            policy,
            steps=steps,
            init_state=s0,
            record=lambda s: s.goals,
        )
        reached = jnp.any(traj["obs"][:, 0], 0) | final.goals[0]
        return (final.success[0], final.t[0], traj["action"][:, 0], traj["valid"][:, 0], reached)

    for t, name in enumerate(names):
        tid = tasks.task_id(name)
        q = tasks.eval_init_states(name, n_ep, 0)
        for e in range(n_ep):
            key = jax.random.fold_in(jax.random.fold_in(jax.random.key(0), tid), e)
            ok, n, acts, valid, reached = jax.device_get(single(q[e], jnp.int32(tid), key))
            assert ok == ep.success[t, e] and n == ep.steps[t, e], (name, e)
            np.testing.assert_array_equal(ep.goals[t, e], reached, err_msg=f"{name} {e}")
            # Same keys, same outcome. The 3-env and the 1-env programs round the contact
            # solver differently, so actions agree to float precision only until contacts
            # (measured: 1e-4 by step 30, 4e-3 by step 50), not bit for bit; long/5's push
            # touches the cube earlier (4e-2 at step 31).
            a, b = ep.actions[t][e], acts[valid]
            n_close = 30 if name == "long/5" else 50
            np.testing.assert_allclose(a[:20], b[:20], atol=1e-5, rtol=0)
            np.testing.assert_allclose(
                a[:n_close], b[:n_close], atol=2e-2, rtol=0, err_msg=f"{name} {e}"
            )
    assert ep.success[0].all(), "the expert lifts the blue block within 50 steps"
    # long/5 in 60 steps: the first subgoal reached (and, in the rollout, latched), not both
    assert ep.goals[2, :, 0].all() and not ep.goals[2, :, 1].any() and not ep.success[2].any()
    assert report["tasks"]["long/5"]["subgoal_rates"] == [1.0, 0.0]
    assert report["tasks"]["long/5"]["subgoal_rate"] == 0.5
    assert report["suites"]["long"]["subgoal_rate"] == 0.5
    rec = ep.videos[(2, 0)]  # its video records the goals holding at each step, final row too
    assert rec["goals"].shape == (ep.steps[2, 0] + 1, tasks.MAX_GOALS)
    np.testing.assert_array_equal(rec["goals"].any(0), ep.goals[2, 0])
    assert not rec["goals"][0, 0] and rec["goals"][-1, 0]
    for name in names[:2]:  # one-goal tasks: a goal reached ends the episode
        assert report["tasks"][name]["subgoal_rate"] == report["tasks"][name]["success_rate"]
    row = report["tasks"]["goal/7"]
    assert row["generation_success_rate"] == 1.0 and report["generation_mismatch"] == []
    assert "generation_success_rate" not in report["tasks"]["spatial/2"]
    assert os.path.exists(tmp_path / "out" / row["videos"][0])
