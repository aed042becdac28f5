"""sim.generate's injected drops: the jaws are forced open once as the expert lifts or
carries the object, the expert picks it up again, and the file records the expert's own
actions (a recovery, never the drop), checked against a step-by-step replay written from the
rule itself."""

import jax
import numpy as np
import pytest

from oat_jax.cli import DataError
from oat_jax.data import hdf5
from oat_jax.sim import expert, tasks
from oat_jax.sim import generate as gen

TASK = "spatial/0"
RES = 32


def test_drop_step_opens_the_jaws_once_at_the_drawn_step():
    """Hand-computed: held counts steps in LIFT / CARRY and resets outside them; the jaws
    open for DROP_STEPS steps from the step where held == at, only in an armed episode, and
    never a second time."""
    L, C, A = expert.LIFT, expert.CARRY, expert.APPROACH
    phases = [A, L, L, C, C, C, C, A, L, L, C, C]  # (T,) of env 0; env 1 is the same, unarmed
    at = 2
    d = gen.no_drop(2)
    grips = []
    for ph in phases:
        d, g = gen.drop_step(
            d,
            np.array([ph, ph]),
            np.array([True, False]),
            np.array([at, at]),
            np.array([1.0, 1.0], np.float32),
        )
        grips.append(np.asarray(g))
    grips = np.array(grips)
    want = np.ones(len(phases))
    want[2 : 2 + gen.DROP_STEPS] = -1.0  # held reaches 2 at t = 2 (L, L), then three steps
    np.testing.assert_array_equal(grips[:, 0], want)
    np.testing.assert_array_equal(grips[:, 1], np.ones(len(phases)))
    assert np.asarray(d.used).tolist() == [True, False]


def test_drop_plan_is_a_fraction_of_episodes():
    keys = jax.random.split(jax.random.key(0), 4000)
    armed, at = gen.drop_plan(keys, 0.3)
    assert abs(float(np.mean(armed)) - 0.3) < 0.03  # 4.6 binomial SE
    assert set(np.unique(np.asarray(at)).tolist()) == set(range(1, gen.DROP_WINDOW + 1))
    assert not np.asarray(gen.drop_plan(keys, 0.0)[0]).any()
    assert np.asarray(gen.drop_plan(keys, 1.0)[0]).all()


def test_a_bad_drop_rate_is_refused(tmp_path):
    with pytest.raises(DataError, match="drop_rate is a fraction of episodes in \\[0, 1\\], got 2"):
        gen.generate(task_names=[TASK], out=str(tmp_path), drop_rate=2.0, videos=False)


@pytest.mark.slow
def test_the_demo_recovers_from_its_drop_and_records_the_experts_actions(tmp_path):
    out = str(tmp_path)
    summary = gen.generate(
        task_names=[TASK],
        demos_per_task=1,
        resolution=RES,
        out=out,
        seed=0,
        batch_size=1,
        videos=False,
        drop_rate=1.0,
        progress=False,
    )
    row = summary["tasks"][TASK]
    assert row["kept"] == 1 and row["drops"] == 1 and summary["totals"]["drops"] == 1
    assert summary["settings"]["drop_rate"] == 1.0

    # The replay: the kept demo is the last attempt; the expert acts, and for DROP_STEPS
    # steps from its at-th step of lifting or carrying the env gets an open gripper instead.
    env, reset_fn, _ = gen._simulator(RES, 10.0)
    tid = np.array([tasks.task_id(TASK)], np.int32)
    attempt = np.array([row["attempts"] - 1], np.uint32)
    s, e, run_keys = reset_fn(gen.episode_keys(gen.task_key(0, TASK)[None], attempt), tid)
    at = int(gen.drop_plan(run_keys, 1.0)[1][0])
    act = jax.jit(jax.vmap(gen._act_own_key))
    step = jax.jit(env.step)
    held, left, drop_t = 0, 0, None
    phases, actions, states, grips = [], [], [], []
    for t in range(int(env.horizon[tid[0]])):
        if bool(s.done[0]):
            break
        phase = int(e.phase[0])
        held = held + 1 if phase in (expert.LIFT, expert.CARRY) else 0
        if drop_t is None and held == at:
            drop_t, left = t, gen.DROP_STEPS
        phases.append(phase)
        states.append(np.concatenate([s.data.qpos[0], s.data.qvel[0]]))
        grips.append(np.asarray(s.gripper_state[0]).sum())
        e, a = act(e, s, jax.vmap(jax.random.fold_in, in_axes=(0, None))(run_keys, np.uint32(t)))
        a = np.clip(np.asarray(a), -1.0, 1.0)
        actions.append(a[0].copy())
        if left > 0:
            a[0, 6], left = -1.0, left - 1
        s = step(s, a)
    assert drop_t is not None and bool(s.success[0])
    phases, grips = np.array(phases), np.array(grips)
    moving = phases != expert.START
    tf = hdf5.TaskFile(gen.task_path(out, tasks.get(TASK)))
    assert tf.attrs["drops"] == 1
    recorded = tf.read(0, hdf5.ACTIONS)
    # the expert's actions (gripper closed through the drop), on the states the drop led to;
    # float32 physics stepped one call at a time drifts from the scan by ~1e-4
    np.testing.assert_allclose(recorded, np.array(actions)[moving], atol=2e-3)
    np.testing.assert_allclose(tf.read(0, hdf5.STATES), np.array(states)[moving], atol=2e-3)
    # the record says "closed" as the jaws are forced open, until the expert sees the
    # object go and itself opens them to grasp again
    assert np.array(actions)[drop_t, 6] == 1.0
    assert grips[drop_t + gen.DROP_STEPS] > grips[drop_t] + 0.01  # while the jaws opened
    # the recovery: the expert grasps again after the drop
    assert (phases[drop_t:] == expert.GRASP).any()
