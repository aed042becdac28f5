"""Env reset/step semantics, observations and predicates (one jit each of reset and step)."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from oat_jax.sim import env as env_lib
from oat_jax.sim import scene, tasks

_IDS = np.array([0, 13, 24, 27, 35, 5, 19, 39], np.int32)  # mixed suites and goal kinds


@pytest.fixture(scope="module")
def env():
    return env_lib.Env(image_size=(200, 240))


@pytest.fixture(scope="module")
def fns(env):
    return jax.jit(env.reset), jax.jit(env.step)


@pytest.fixture(scope="module")
def state0(fns):
    return fns[0](jax.random.key(3), jnp.asarray(_IDS))


def _project64(p, d, m, h, w):
    cam = scene.scene_info().camera_id
    c = (np.asarray(p, np.float64) - d.cam_xpos[cam]) @ d.cam_xmat[cam].reshape(3, 3)
    f = 0.5 * h / math.tan(math.radians(m.cam_fovy[cam]) / 2)
    return np.array([0.5 * w + f * c[0] / -c[2], 0.5 * h - f * c[1] / -c[2]])


def _take(state, idx):
    return jax.tree.map(lambda x: x[jnp.asarray(idx)], state)


# --- predicates on hand-built states (eager, no jit) --------------------------------------
def _qpos(poses, aperture=2 * scene.FINGER_OPEN):
    """poses: {name: (x, y, z_above_table, yaw)}; everything else parked."""
    info = scene.scene_info()
    q = scene.default_qpos()
    for name, (x, y, z, yaw) in poses.items():
        a = info.object_qpos[scene.OBJECT_NAMES.index(name)]
        q[a : a + 7] = (x, y, scene.TABLE_Z + z, math.cos(yaw / 2), 0, 0, math.sin(yaw / 2))
    q[info.gripper_qpos[4:]] = aperture / 2
    return jnp.asarray(q, jnp.float32)


def _ok(name, q):
    return bool(tasks.success(tasks.task_table(), tasks.task_id(name), q))


def test_place_in_tray_predicate():
    tray_z = 0.018  # tray centre above the table (height 3.6 cm)
    floor = -0.018 + 0.008  # inner floor relative to the tray centre
    yaw = 0.4
    off = np.array([0.05, -0.03])  # inside the 7.7 x 6.2 cm interior, in the tray frame
    world_off = np.array(
        [
            math.cos(yaw) * off[0] - math.sin(yaw) * off[1],
            math.sin(yaw) * off[0] + math.cos(yaw) * off[1],
        ]
    )
    cube_z = tray_z + floor + 0.02
    inside = {
        "wooden_tray": (0.1, 0.05, tray_z, yaw),
        "red_cube_a": (0.1 + world_off[0], 0.05 + world_off[1], cube_z, 0.2),
    }
    assert _ok("object/0", _qpos(inside))
    assert not _ok("object/0", _qpos(inside, aperture=0.04))  # still held
    # world offset (0.07, 0.05) is inside an unrotated tray, but in the tray's frame it is
    # x = 0.07 cos 0.4 + 0.05 sin 0.4 = 0.084 > 0.072: outside
    outside = dict(inside, red_cube_a=(0.1 + 0.07, 0.05 + 0.05, cube_z, 0.0))
    assert not _ok("object/0", _qpos(outside))
    above = dict(inside, red_cube_a=(*inside["red_cube_a"][:2], cube_z + 0.1, 0.0))
    assert not _ok("object/0", _qpos(above))
    # the other red cube in the tray does not count
    other = {"wooden_tray": inside["wooden_tray"], "red_cube_b": inside["red_cube_a"]}
    assert not _ok("object/0", _qpos(other))


def test_stack_push_lift_and_long_predicates():
    on = {"green_cube": (0.0, 0.0, 0.02, 0.3), "red_cube_a": (0.012, -0.01, 0.06, 1.0)}
    assert _ok("goal/2", _qpos(on))  # red cube on green cube
    assert not _ok("goal/2", _qpos(dict(on, red_cube_a=(0.03, 0.0, 0.06, 0.0))))  # overhangs
    assert not _ok("goal/2", _qpos(dict(on, red_cube_a=(0.3, 0.0, 0.02, 0.0))))
    # push the yellow ball left of x = -0.19
    assert _ok("goal/4", _qpos({"yellow_ball": (-0.24, -0.12, 0.022, 0.0)}))
    assert not _ok("goal/4", _qpos({"yellow_ball": (-0.15, -0.12, 0.022, 0.0)}))
    # lift: held 15 cm up (jaws closed on it) counts; resting on the table does not
    assert _ok("goal/7", _qpos({"blue_block": (0.1, 0.0, 0.15, 0.0)}, aperture=0.036))
    assert not _ok("goal/7", _qpos({"blue_block": (0.1, 0.0, 0.018, 0.0)}, aperture=0.036))
    # long/0: both cubes in the tray at once; one of them is not enough
    tray = (0.15, -0.08, 0.018, 0.0)
    both = {
        "wooden_tray": tray,
        "red_cube_a": (0.11, -0.08, 0.03, 0.0),
        "green_cube": (0.19, -0.08, 0.03, 0.0),
    }
    assert _ok("long/0", _qpos(both))
    assert not _ok("long/0", _qpos(dict(both, green_cube=(0.0, 0.13, 0.02, 0.0))))
    g = tasks.goals_satisfied(
        tasks.task_table(),
        tasks.task_id("long/0"),
        _qpos(dict(both, green_cube=(0.0, 0.13, 0.02, 0.0))),
    )
    assert np.asarray(g).tolist() == [True, False]


def test_eval_init_states_deterministic_and_prefix_stable():
    a = tasks.eval_init_states("goal/3", n=6, seed=1)
    b = tasks.eval_init_states(tasks.get("goal/3"), n=6, seed=1)
    c = tasks.eval_init_states("goal/3", n=3, seed=1)
    d = tasks.eval_init_states("goal/3", n=3, seed=2)
    assert a.shape == (6, scene.build_model().nq)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a[:3], c)
    assert np.abs(a[:3] - d).max() > 1e-3
    assert len({r.tobytes() for r in a}) == 6


# --- reset ---------------------------------------------------------------------------------
def test_reset_deterministic(fns, state0):
    again = fns[0](jax.random.key(3), jnp.asarray(_IDS))
    jax.tree.map(np.testing.assert_array_equal, again, state0)
    other = fns[0](jax.random.key(4), jnp.asarray(_IDS))
    assert np.abs(np.asarray(other.data.qpos - state0.data.qpos)).max() > 1e-3


def test_mixed_batch_reset_matches_per_task_sampling(env, state0):
    """Row i of a mixed batch equals task i sampled alone, and honours the Task's layout."""
    keys = jax.random.split(jax.random.key(3), len(_IDS))
    info = scene.scene_info()
    for i, tid in enumerate(_IDS):
        alone = tasks.sample_init_qpos(tasks.task_table(), jnp.int32(tid), keys[i])
        np.testing.assert_allclose(np.asarray(state0.data.qpos[i]), np.asarray(alone), atol=1e-6)
        task = tasks.all_tasks()[tid]
        q = np.asarray(state0.data.qpos[i], np.float64)
        active = {p.obj: p for p in task.layout}
        for k, name in enumerate(scene.OBJECT_NAMES):
            a = info.object_qpos[k]
            if name in active:
                p = active[name]
                assert np.abs(q[a : a + 2] - (p.x, p.y)).max() <= task.pos_jitter + 1e-6
                assert q[a + 2] == pytest.approx(
                    scene.TABLE_Z + scene.CATALOGUE[k].half_extents[2] + 1e-3, abs=1e-6
                )
                yaw = 2 * math.atan2(q[a + 6], q[a + 3])
                assert abs(yaw - p.yaw) <= task.yaw_jitter + 1e-5
            else:
                np.testing.assert_allclose(q[a : a + 3], scene.park_position(k), atol=1e-6)
        g = q[info.gripper_qpos]
        assert np.abs(g[:3] - scene.GRIPPER_HOME).max() <= tasks.GRIPPER_JITTER + 1e-6
        np.testing.assert_allclose(g[3:], (0, scene.FINGER_OPEN, scene.FINGER_OPEN), atol=1e-7)
    assert not np.asarray(state0.done).any() and not np.asarray(state0.success).any()
    np.testing.assert_array_equal(np.asarray(state0.t), 0)
    np.testing.assert_array_equal(np.asarray(state0.task_id), _IDS)


def test_observation_matches_c_mujoco(env, state0):
    m = scene.build_model()
    d = mujoco.MjData(m)
    info = scene.scene_info()
    for i in (0, 4):
        d.qpos[:] = np.asarray(state0.data.qpos[i], np.float64)
        mujoco.mj_forward(m, d)
        tcp = d.site_xpos[info.tcp_site]
        np.testing.assert_allclose(np.asarray(state0.ee_pos[i]), tcp, atol=1e-5)
        np.testing.assert_allclose(
            np.asarray(state0.gripper_px[i]), _project64(tcp, d, m, 200, 240), atol=0.02
        )
        assert bool(state0.gripper_visible[i])
        np.testing.assert_allclose(np.asarray(state0.data.geom_xpos[i]), d.geom_xpos, atol=1e-5)
    behind = env.project(jnp.array([[0.0, -2.0, 0.5], [0.0, 0.0, scene.TABLE_Z]]))
    assert np.asarray(behind[1]).tolist() == [False, True]


# --- step ----------------------------------------------------------------------------------
def test_step_semantics(env, fns, state0):
    """dx moves the target by pos_step, roll/pitch are ignored, the jaws follow the gripper
    command, and finished envs freeze."""
    s = _take(state0, [0, 0, 0, 1, 1, 2, 3, 4])
    t = np.asarray(s.t).copy()
    t[6] = int(env.horizon[s.task_id[6]]) - 1  # reaches its horizon
    done = np.zeros(8, bool)
    done[7] = True  # already finished
    s = dataclasses.replace(s, t=jnp.asarray(t), done=jnp.asarray(done))
    a = np.zeros((8, 7), np.float32)
    a[:, 6] = -1.0
    a[0, 0] = 1.0  # +x
    a[1, 0], a[1, 3], a[1, 4] = 1.0, 1.0, -1.0  # +x with roll/pitch: same as env 0
    a[2, 2], a[2, 6] = -0.5, 1.0  # down at half speed, close the jaws
    a[3, 5] = 1.0  # yaw
    a[7] = 1.0
    s1 = fns[1](s, jnp.asarray(a))
    c0, c1 = np.asarray(s.data.ctrl), np.asarray(s1.data.ctrl)
    assert c1[0, 0] - c0[0, 0] == pytest.approx(env.pos_step, abs=1e-6)
    assert c1[2, 2] - c0[2, 2] == pytest.approx(-0.5 * env.pos_step, abs=1e-6)
    assert c1[3, 3] - c0[3, 3] == pytest.approx(env.yaw_step, abs=1e-6)
    np.testing.assert_allclose(c1[2, 4:], 0.0)
    np.testing.assert_allclose(c1[0, 4:], scene.FINGER_OPEN)
    dx = float(s1.ee_pos[0, 0] - s.ee_pos[0, 0])
    assert 0.5 * env.pos_step < dx < 1.5 * env.pos_step
    jax.tree.map(np.testing.assert_array_equal, _take(s1, 0), _take(s1, 1))
    assert float(s1.gripper_state[2].sum()) < float(s.gripper_state[2].sum()) - 0.01
    assert float(s1.ee_yaw[3] - s.ee_yaw[3]) > 0.5 * env.yaw_step
    assert np.asarray(s1.t).tolist()[:7] == (t[:7] + 1).tolist()
    assert bool(s1.done[6]) and not bool(s1.success[6])
    assert not np.asarray(s1.done[:6]).any()
    jax.tree.map(np.testing.assert_array_equal, _take(s1, 7), _take(s, 7))  # frozen
    with pytest.raises(ValueError, match="action must be"):
        env.step(s, jnp.zeros((8, 6)))


def test_env_rejects_bad_rates():
    with pytest.raises(ValueError, match="substeps"):
        env_lib.Env(control_hz=10.0, substeps=7)
    with pytest.raises(ValueError, match="horizon_scale must be > 0"):
        env_lib.Env(horizon_scale=0.0)


def test_horizon_scale_multiplies_each_tasks_horizon(env):
    base = np.asarray(env.table.horizon)
    np.testing.assert_array_equal(np.asarray(env.horizon), base)  # 10 Hz, scale 1
    longer = env_lib.Env(image_size=8, horizon_scale=1.25)
    np.testing.assert_array_equal(np.asarray(longer.horizon), np.ceil(base * 1.25))
    fast = env_lib.Env(image_size=8, control_hz=20.0, horizon_scale=0.5)
    np.testing.assert_array_equal(np.asarray(fast.horizon), base)  # 2x the steps, half the time


@pytest.mark.slow
def test_random_actions_stay_finite_and_bounded(env, fns, state0):
    """8 mixed envs x 150 random steps (3000 physics steps each): no NaN, bounded state."""
    s = state0
    key = jax.random.key(0)
    lo = np.asarray(scene.WORKSPACE_LO) - 0.02
    hi = np.asarray(scene.WORKSPACE_HI) + 0.02
    vmax = 0.0
    for k in range(150):
        a = jax.random.uniform(jax.random.fold_in(key, k), (8, 7), minval=-1.0, maxval=1.0)
        s = fns[1](dataclasses.replace(s, done=jnp.zeros(8, bool), t=jnp.zeros(8, jnp.int32)), a)
        if k % 10 == 9:
            q, v = np.asarray(s.data.qpos), np.asarray(s.data.qvel)
            assert np.isfinite(q).all() and np.isfinite(v).all()
            vmax = max(vmax, np.abs(v).max())
            g = q[:, scene.scene_info().gripper_qpos[:3]]
            assert (g >= lo).all() and (g <= hi).all()
            pos = q[:, scene.scene_info().object_qpos[:, None] + np.arange(3)]
            assert (pos[..., 2] > 0.0).all() and (np.abs(pos[..., :2]) < 3.0).all()
    assert vmax < 20.0
