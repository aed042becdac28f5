"""oat_jax.sim.generate is a function of its settings: a resumed generation (after a task
file was lost, or a run stopped half way) writes the arrays and counts of an uninterrupted
one, byte for byte; a folder recorded with other settings is refused, naming the keys."""

import json
import os
import shutil

import numpy as np
import pytest

from oat_jax.cli import DataError
from oat_jax.data import hdf5
from oat_jax.sim import generate as gen
from oat_jax.sim import tasks

TASKS = ["spatial/0", "spatial/1"]
RES = 32  # with batch 2: the same compiled rollout as tests/test_generate.py's
KW = dict(
    task_names=TASKS,
    demos_per_task=2,
    resolution=RES,
    seed=3,
    batch_size=2,
    videos=False,
    progress=False,
)


def _arrays(out: str) -> dict[str, bytes]:
    """Every array and count of every task file: (task, demo, key) -> raw bytes."""
    got = {}
    for name in TASKS:
        tf = hdf5.TaskFile(gen.task_path(out, tasks.get(name)))
        for i in range(tf.num_demos):
            for key in tf.keys(i):
                got[(name, i, key)] = np.ascontiguousarray(tf.read(i, key)).tobytes()
        got[(name, "counts")] = (tf.attrs["attempts"], tf.attrs["successes"])
        tf.close()
    return got


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("full"))
    gen.generate(out=out, **KW)
    return out, _arrays(out)


@pytest.mark.slow  # compiles the rollout once (shared with the resumed runs)
def test_resumed_generation_writes_the_uninterrupted_bytes(full, tmp_path):
    out, want = full
    assert len(want) > 2 * 2 * len(hdf5.GENERATED_KEYS) // 2  # both tasks, both demos
    for lost in TASKS:  # either task's file lost: the rerun redoes that task alone
        part = str(tmp_path / lost.replace("/", "_"))
        shutil.copytree(out, part)
        os.remove(gen.task_path(part, tasks.get(lost)))
        os.remove(os.path.join(part, hdf5.DATASET_INFO))
        summary = gen.generate(out=part, **KW)
        assert {n: r["status"] for n, r in summary["tasks"].items()} == {
            n: "written" if n == lost else "existing" for n in TASKS
        }
        assert _arrays(part) == want


@pytest.mark.slow
def test_generation_stopped_mid_run_resumes_to_the_same_bytes(full, tmp_path, monkeypatch):
    out, want = full
    part = str(tmp_path / "stopped")
    real = gen._write_task

    def stop_after_first(*args, **kwargs):
        real(*args, **kwargs)
        raise KeyboardInterrupt

    monkeypatch.setattr(gen, "_write_task", stop_after_first)
    with pytest.raises(KeyboardInterrupt):
        gen.generate(out=part, **KW)
    monkeypatch.setattr(gen, "_write_task", real)
    with open(os.path.join(part, gen.MARKER)) as f:  # the in-progress marker, settings first
        assert json.load(f)["settings"] == gen.generator_settings(**KW)
    assert not os.path.exists(os.path.join(part, hdf5.DATASET_INFO))
    gen.generate(out=part, **KW)
    assert _arrays(part) == want
    assert not os.path.exists(os.path.join(part, gen.MARKER))
    with open(os.path.join(part, hdf5.DATASET_INFO)) as f:
        assert json.load(f)["settings"]["seed"] == 3


def test_episode_keys_depend_on_seed_task_and_attempt_only():
    import jax

    k = gen.task_key(3, "spatial/1")
    a = gen.episode_keys(jax.numpy.stack([k, k]), jax.numpy.asarray([0, 1], "uint32"))
    b = gen.episode_keys(
        jax.numpy.stack([gen.task_key(3, "goal/0"), k]), jax.numpy.asarray([5, 1], "uint32")
    )
    data = jax.random.key_data
    assert np.array_equal(data(a[1]), data(b[1]))  # same task, same attempt
    assert not np.array_equal(data(a[0]), data(a[1]))  # another attempt
    assert not np.array_equal(data(gen.task_key(4, "spatial/1")), data(k))  # another seed


@pytest.mark.parametrize(
    "change, key",
    [
        ({"seed": 4}, "seed: 3 recorded vs 4 asked"),
        ({"demos_per_task": 3}, "demos_per_task: 2 recorded vs 3 asked"),
        ({"resolution": 64}, "resolution: 32 recorded vs 64 asked"),
        ({"drop_rate": 0.5}, "drop_rate: 0.0 recorded vs 0.5 asked"),
        (
            {"task_names": ["spatial/0", "goal/1"]},
            "tasks: only recorded [spatial/1], only asked [goal/1]",
        ),
    ],
)
def test_a_folder_with_other_settings_is_refused_naming_the_keys(tmp_path, change, key):
    out = str(tmp_path)
    with open(os.path.join(out, gen.MARKER), "w") as f:
        json.dump({"settings": gen.generator_settings(**KW)}, f)
    before = sorted(os.listdir(out))
    with pytest.raises(DataError) as e:
        gen.generate(out=out, **{**KW, **change})
    assert str(e.value) == (
        f"{out} was generated with other settings than this call "
        f"({os.path.join(out, gen.MARKER)}): {key}; use another folder or the recorded "
        "settings"
    )
    assert sorted(os.listdir(out)) == before  # nothing written
    # batch_size and videos change no file: not a difference
    gen.check_settings(out, gen.generator_settings(**{**KW, "batch_size": 7, "videos": True}))


def test_an_old_dataset_info_compares_by_its_top_level_keys(tmp_path):
    out = str(tmp_path)
    with open(os.path.join(out, hdf5.DATASET_INFO), "w") as f:
        json.dump(
            {"resolution": 32, "seed": 0, "demos_per_task": 2, "tasks": {n: {} for n in TASKS}}, f
        )
    with pytest.raises(DataError, match=r": seed: 0 recorded vs 3 asked; start_pause"):
        gen.check_settings(out, gen.generator_settings(**KW))
    # a folder from before the start pause was dropped recorded it: its data differs
    with pytest.raises(
        DataError, match=r": start_pause: 'recorded' recorded vs 'dropped' asked; use"
    ):
        gen.check_settings(out, gen.generator_settings(**{**KW, "seed": 0}))
    with open(os.path.join(out, hdf5.DATASET_INFO)) as f:
        info = json.load(f)
    with open(os.path.join(out, hdf5.DATASET_INFO), "w") as f:
        json.dump({**info, "start_pause": "dropped"}, f)
    gen.check_settings(out, gen.generator_settings(**{**KW, "seed": 0}))
