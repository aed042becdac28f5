"""oat_jax.sim.generate end to end at tiny size (1 task, 2 demos, 32 px), and its scheduler."""

import json
import math
import os

import imageio.v2 as imageio
import jax
import mujoco
import numpy as np
import pytest

from oat_jax.data import hdf5
from oat_jax.sim import generate as gen
from oat_jax.sim import render as R
from oat_jax.sim import scene, tasks

TASK = "spatial/0"
RES = 32


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("gen"))
    summary = gen.generate(
        task_names=[TASK],
        demos_per_task=2,
        resolution=RES,
        out=out,
        seed=0,
        batch_size=2,
        progress=False,
    )
    return out, summary


def _task_file(out):
    return gen.task_path(out, tasks.get(TASK))


@pytest.mark.filterwarnings("ignore:os.fork")  # imageio reads the mp4 through ffmpeg
@pytest.mark.slow  # the first test pays for compiling the rollout (~1-2 min on 2 cores)
def test_files_are_valid_and_counted(dataset):
    out, summary = dataset
    task = tasks.get(TASK)
    path = _task_file(out)
    assert path == os.path.join(out, "spatial", "00_" + gen.slug(task.instruction) + "_demo.hdf5")
    info = hdf5.validate(path, required=hdf5.GENERATED_KEYS)
    assert info["num_demos"] == 2 and info["language_instruction"] == task.instruction

    row = summary["tasks"][TASK]
    assert row["kept"] == 2 and row["status"] == "written"
    assert row["successes"] >= 2 and row["attempts"] >= row["successes"]
    assert row["mean_length"] == pytest.approx(np.mean(info["lengths"]))
    with open(os.path.join(out, "dataset_info.json")) as f:
        assert json.load(f) == json.loads(json.dumps(summary))
    assert summary["resolution"] == RES and summary["totals"]["short_tasks"] == []

    tf = hdf5.TaskFile(path)
    assert tf.attrs["resolution"] == RES and tf.attrs["task_name"] == TASK
    assert json.loads(tf.attrs["env_args"])["states_layout"] == {
        "qpos": scene.build_model().nq,
        "qvel": scene.build_model().nv,
    }
    for i in range(2):
        t = int(tf.lengths[i])
        assert 0 < t <= int(np.ceil(task.horizon))
        assert tf.read(i, hdf5.AGENTVIEW_RGB).shape == (t, RES, RES, 3)
        np.testing.assert_array_equal(tf.read(i, hdf5.DONES), np.r_[np.zeros(t - 1), 1])
        np.testing.assert_array_equal(tf.read(i, hdf5.REWARDS), np.r_[np.zeros(t - 1), 1])
        assert np.abs(tf.read(i, hdf5.ACTIONS)).max() <= 1.0

    video = imageio.mimread(os.path.join(out, gen.task_stem(task) + ".mp4"), memtest=False)
    assert len(video) == int(tf.lengths.sum()) and video[0].shape == (RES, RES, 3)
    sheet = imageio.imread(os.path.join(out, "contact_sheet.png"))
    tile = RES * math.ceil(gen.SHEET_TILE / RES)
    assert sheet.shape == (tile + 4, tile + 4, 3)


@pytest.mark.slow
def test_recorded_observations_match_their_states(dataset):
    """Frames, labels, ee_pos, gripper_px and finger states at step t all describe states[t]:
    recomputed from that state with C MuJoCo (and the notes' projection formula)."""
    out, _ = dataset
    tf = hdf5.TaskFile(_task_file(out))
    m = scene.build_model()
    info = scene.scene_info()
    d = mujoco.MjData(m)
    r = R.Renderer(m, RES, RES)
    render = jax.jit(R.render)
    cam = info.camera_id
    f = 0.5 * RES / np.tan(np.radians(m.cam_fovy[cam]) / 2)
    t_last = int(tf.lengths[0]) - 1
    for t in (0, t_last // 2, t_last):
        state = tf.read(0, hdf5.STATES, t)
        d.qpos[:] = state[: m.nq]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        tcp = d.site_xpos[info.tcp_site]
        np.testing.assert_allclose(tf.read(0, hdf5.EE_POS, t), tcp, atol=1e-4)
        np.testing.assert_allclose(
            tf.read(0, hdf5.GRIPPER_STATES, t), d.qpos[info.gripper_qpos[4:]], atol=1e-5
        )
        c = (tcp - d.cam_xpos[cam]) @ d.cam_xmat[cam].reshape(3, 3)
        want_px = [0.5 * RES + f * c[0] / -c[2], 0.5 * RES - f * c[1] / -c[2]]
        px = tf.read(0, hdf5.GRIPPER_PX, t)
        np.testing.assert_allclose(px[:2], want_px, atol=1e-2)
        assert px[2] == 1.0  # the TCP is in view over the table

        rgb, gid, _ = map(
            np.asarray,
            render(
                r,
                d.geom_xpos,
                d.geom_xmat.reshape(-1, 3, 3),
                d.cam_xpos[cam],
                d.cam_xmat[cam].reshape(3, 3),
            ),
        )
        labels = np.where(gid >= 0, info.geom_object[np.maximum(gid, 0)], 0)
        seg = tf.read(0, hdf5.AGENTVIEW_SEG, t)
        assert (seg == labels).mean() >= 0.99  # float32 MJX vs float64 MuJoCo kinematics
        assert np.abs(tf.read(0, hdf5.AGENTVIEW_RGB, t).astype(int) - rgb).mean() < 1.0
        assert hdf5.SEG_GRIPPER in seg
    # The task's objects are labelled 2 + catalogue index in the first frame.
    seg0 = tf.read(0, hdf5.AGENTVIEW_SEG, 0)
    for p in tasks.get(TASK).layout:
        assert hdf5.SEG_FIRST_OBJECT + scene.OBJECT_NAMES.index(p.obj) in seg0


@pytest.mark.slow
def test_the_start_pause_is_not_recorded(dataset):
    """Demo 0 is the expert's own rollout from its episode key (attempt 0) with the steps
    it took in its start pause (`expert.START`) left out: the same actions and states."""
    from oat_jax.sim import expert

    out, _ = dataset
    tf = hdf5.TaskFile(_task_file(out))
    env, reset_fn, _ = gen._simulator(RES, 10.0)
    tid = np.array([tasks.task_id(TASK)], np.int32)
    keys = gen.episode_keys(gen.task_key(0, TASK)[None], np.zeros(1, np.uint32))
    s, e, run_keys = reset_fn(keys, tid)
    act = jax.jit(jax.vmap(gen._act_own_key))
    step = jax.jit(env.step)
    phases, actions, states = [], [], []
    for t in range(int(env.horizon[tid[0]])):
        if bool(s.done[0]):
            break
        phases.append(int(e.phase[0]))
        states.append(np.concatenate([s.data.qpos[0], s.data.qvel[0]]))
        e, a = act(e, s, jax.vmap(jax.random.fold_in, in_axes=(0, None))(run_keys, np.uint32(t)))
        a = jax.numpy.clip(a, -1.0, 1.0)
        actions.append(np.asarray(a[0]))
        s = step(s, a)
    moving = np.array(phases) != expert.START
    assert phases[0] == expert.START and moving.any()  # the pause lasts at least one step
    # float32 physics stepped one call at a time drifts from the generator's scan by ~1e-4;
    # a record shifted by one step would differ by a step's motion (~1e-2)
    np.testing.assert_allclose(tf.read(0, hdf5.ACTIONS), np.array(actions)[moving], atol=2e-3)
    np.testing.assert_allclose(tf.read(0, hdf5.STATES), np.array(states)[moving], atol=2e-3)


@pytest.mark.slow
def test_rerun_keeps_existing_files(dataset, capsys):
    out, _ = dataset
    path = _task_file(out)
    before = os.stat(path).st_mtime_ns
    summary = gen.main(
        [
            "--tasks",
            TASK,
            "--demos_per_task",
            "2",
            "--resolution",
            str(RES),
            "--out",
            out,
            "--batch_size",
            "2",
        ]
    )
    assert os.stat(path).st_mtime_ns == before
    assert summary["tasks"][TASK]["status"] == "existing"
    assert summary["tasks"][TASK]["kept"] == 2
    assert "kept 2 demos of 1 tasks" in capsys.readouterr().out


def test_allocate():
    # Task 0 needs 3 at rate 1 -> 3 slots; task 2 needs 2 at rate 0.5 but has 1 attempt left;
    # the 4 spare slots go to task 0 (the only open task with attempts left).
    slots = gen.allocate(np.array([3, 0, 2]), np.array([10, 10, 1]), np.array([1.0, 1.0, 0.5]), 8)
    np.testing.assert_array_equal(slots, [0, 0, 0, 2, 0, 0, 0, 0])
    # Round-robin over open tasks; padding (-1) once no attempts are left.
    slots = gen.allocate(np.array([1, 1]), np.array([2, 2]), np.array([1.0, 1.0]), 6)
    np.testing.assert_array_equal(slots, [0, 1, 0, 1, -1, -1])
    # A batch smaller than the demand is filled in task order.
    slots = gen.allocate(np.array([5, 5]), np.array([9, 9]), np.array([0.5, 1.0]), 4)
    np.testing.assert_array_equal(slots, [0, 0, 0, 0])


def test_names_and_task_selection():
    assert gen.slug("Put the red cube  in the tray.") == "put_the_red_cube_in_the_tray"
    assert [t.name for t in gen.select_tasks(["goal"])] == [f"goal/{i}" for i in range(10)]
    assert [t.name for t in gen.select_tasks(names=["long/2", "object/1"])] == [
        "long/2",
        "object/1",
    ]
    with pytest.raises(ValueError, match="unknown suite 'kitchen'"):
        gen.select_tasks(["kitchen"])
    with pytest.raises(ValueError, match="demos_per_task must be >= 1"):
        gen.generate(task_names=[TASK], demos_per_task=0, out="/nonexistent")


def test_missing_video_writer_fails_before_any_simulation(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # `import` now raises
    out = tmp_path / "gen"
    with pytest.raises(RuntimeError, match="imageio-ffmpeg.*--videos=0"):
        gen.generate(task_names=[TASK], demos_per_task=1, resolution=RES, out=str(out))
    assert not out.exists()  # raised before the output directory or any episode
    with pytest.raises(RuntimeError, match="imageio-ffmpeg"):
        gen.write_mp4(str(tmp_path / "v.mp4"), np.zeros((2, 16, 16, 3), np.uint8), fps=10)


def test_config_kwargs_from_a_training_config():
    import ml_collections

    c = ml_collections.ConfigDict(
        {
            "model": {"image_size": 96},
            "data": {
                "paths": ("data/x", "data/y"),
                "generate": {
                    "suites": ["goal"],
                    "demos_per_task": 3,
                    "seed": 4,
                    "resolution": 0,
                    "batch_size": 5,
                    "videos": False,
                },
            },
        }
    )
    assert gen.config_kwargs(c) == dict(
        suites=("goal",),
        demos_per_task=3,
        resolution=96,
        out="data/x",
        seed=4,
        batch_size=5,
        videos=False,
        wrist=False,
        drop_rate=0.0,
    )
    c.data.generate.resolution = 64
    assert gen.config_kwargs(c)["resolution"] == 64
