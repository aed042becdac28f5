"""eval.py keeps every run's results: each run gets a folder named by its settings (made
unique, never reused), an explicit --out holding a report is refused, and the default tasks
are the ones the checkpoint was trained on; a missing step lists the steps there are."""

import importlib.util
import json
import os

import ml_collections
import numpy as np
import pytest
import train_testlib as tl

from oat_jax import checkpoint as ckpt_lib
from oat_jax.cli import ConfigError, OatError
from oat_jax.data import hdf5
from oat_jax.sim import tasks


def _load_cli():
    spec = importlib.util.spec_from_file_location("eval_runs_cli", os.path.join(tl.ROOT, "eval.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


eval_cli = _load_cli()
SPATIAL = tuple(t.name for t in tasks.suite("spatial"))


def _snapshot(root) -> dict[str, bytes]:
    out = {}
    for dirpath, _, names in os.walk(root):
        for n in names:
            with open(os.path.join(dirpath, n), "rb") as f:
                out[os.path.relpath(os.path.join(dirpath, n), root)] = f.read()
    return out


@pytest.mark.parametrize(
    "names, label",
    [
        (SPATIAL, "spatial"),
        (tuple(t.name for s in ("object", "goal") for t in tasks.suite(s)), "object+goal"),
        (("spatial/0", "goal/3"), "spatial0+goal3"),
        (SPATIAL[:7], "7tasks"),
    ],
)
def test_run_labels(names, label):
    assert eval_cli.run_label(names) == label


def test_a_second_run_with_the_same_settings_gets_its_own_folder(tmp_path):
    w = str(tmp_path)
    first = eval_cli.run_folder(w, "vla", 200, SPATIAL, 3, 50)
    assert first == os.path.join(w, "eval", "vla_step200_spatial_s3_e50")
    os.makedirs(first)
    second = eval_cli.run_folder(w, "vla", 200, SPATIAL, 3, 50)
    assert second == first + "-2"
    os.makedirs(second)
    assert eval_cli.run_folder(w, "vla", 200, SPATIAL, 3, 50) == first + "-3"
    assert eval_cli.run_folder(w, "vla", 200, SPATIAL, 4, 50) == os.path.join(
        w, "eval", "vla_step200_spatial_s4_e50"
    )
    assert eval_cli.run_folder(w, "expert", None, ("goal/3",), 0, 2) == os.path.join(
        w, "eval", "expert_goal3_s0_e2"
    )
    assert eval_cli.run_folder(w, "vla", 200, SPATIAL, 3, 50, 1.5) == os.path.join(
        w, "eval", "vla_step200_spatial_s3_e50_h1.5"
    )


def test_an_out_holding_a_report_is_refused_and_kept(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "report.json").write_text('{"success": 0.5}')
    before = _snapshot(tmp_path)
    with pytest.raises(OatError) as e:
        eval_cli.main(
            ["--policy=expert", f"--checkpoint={tmp_path / 'none'}", f"--out={out}", "--progress=0"]
        )
    assert str(e.value) == (
        f"--out {out} already holds a report.json; pass another --out or "
        "leave it out for a folder of its own (nothing was overwritten)"
    )
    assert _snapshot(tmp_path) == before


def test_an_unwritable_out_is_refused_before_simulating(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(
        ConfigError,
        match=f"^--out {tmp_path / 'f' / 'o'} cannot be created: {tmp_path / 'f'} is a file$",
    ):
        eval_cli.main(
            [
                "--policy=expert",
                f"--checkpoint={tmp_path / 'none'}",
                f"--out={tmp_path / 'f' / 'o'}",
                "--progress=0",
            ]
        )


def test_a_missing_step_lists_the_steps_there_are(tmp_path):
    for step in (200, 300):  # what resolve() takes for a finished checkpoint
        os.makedirs(tmp_path / ckpt_lib.CKPT_DIR / str(step) / ckpt_lib.META)
    ckdir = tmp_path / ckpt_lib.CKPT_DIR
    for policy in ("vla", "expert"):  # the expert does not fall back to other settings
        with pytest.raises(OatError) as e:
            eval_cli.main(
                [f"--policy={policy}", f"--checkpoint={tmp_path}", "--step=150", "--progress=0"]
            )
        assert str(e.value) == (
            f"--step=150: no checkpoint for step 150 under {ckdir}; have [200, 300]"
        )
    assert not os.path.exists(tmp_path / "eval")


def _meta(**trained_on):
    return {"trained_on": trained_on} if trained_on else {}


def test_the_default_tasks_are_the_trained_ones(tmp_path):
    args = eval_cli.parse_args([])
    config = ml_collections.ConfigDict(tl.load_config("tiny").to_dict())  # spatial generated
    config.data.paths = (str(tmp_path / "gone"),)
    # 1. recorded at training: a model trained on object+goal data is evaluated there
    names = ("object/0", "goal/1")
    assert eval_cli._task_names(args, _meta(tasks=list(names)), config) == (
        names,
        "the checkpoint's training data",
    )
    # 2. files without task names: the simulator tasks of the recorded instructions
    ins = [tasks.get("long/2").instruction]
    assert eval_cli._task_names(args, _meta(tasks=[], instructions=ins), config) == (
        ("long/2",),
        "the checkpoint's training instructions",
    )
    # 3. older checkpoints: the data's dataset_info.json, before the config's generator
    data = tmp_path / "data"
    data.mkdir()
    (data / hdf5.DATASET_INFO).write_text(json.dumps({"tasks": {"goal/4": {}}}))
    config.data.paths = (str(data),)
    assert eval_cli._task_names(args, {}, config) == (("goal/4",), str(data / hdf5.DATASET_INFO))
    config.data.paths = (str(tmp_path / "gone"),)
    assert eval_cli._task_names(args, {}, config) == (SPATIAL, "data.generate.suites")
    config.data.generate.enabled = False
    assert len(eval_cli._task_names(args, {}, config)[0]) == 40
    # flags win
    assert (
        eval_cli._task_names(
            eval_cli.parse_args(["--suites=goal"]), _meta(tasks=list(names)), config
        )[1]
        == "--suites"
    )
    with pytest.raises(OatError, match=r"^--tasks: unknown task 'spatial/10'"):
        eval_cli._task_names(eval_cli.parse_args(["--tasks=spatial/10"]), {}, config)


def test_a_config_files_zero_vocab_is_a_placeholder_not_a_value():
    trained = tl.load_config("tiny")
    trained.model.vocab_size = 768  # what train.py resolved from the tokenizer
    expect = eval_cli.expected_model(tl.load_config("tiny"), trained)
    assert ckpt_lib.config_diff(trained.model, expect) == []
    other = eval_cli.expected_model(tl.load_config("tiny", "grid5"), trained)
    assert ckpt_lib.config_diff(trained.model, other) == ["grid_size: 3 (checkpoint) vs 5 (config)"]
    fixed = tl.load_config("tiny")
    fixed.model.vocab_size = 1024  # a literal size is compared as one
    assert ckpt_lib.config_diff(trained.model, eval_cli.expected_model(fixed, trained)) == [
        "vocab_size: 768 (checkpoint) vs 1024 (config)"
    ]


class _Weights:
    """What check_finite_weights reads of a Policy: its `state` pytree."""

    def __init__(self, state):
        self.state = state


def test_non_finite_weights_are_refused_naming_the_first():
    ok = {"llm": {"w": np.ones((2, 2), np.float32)}, "step": np.int32(3)}
    eval_cli.check_finite_weights(_Weights(ok), "run step 5")
    bad = {
        "llm": {
            "a": np.ones(2, np.float32),
            "b": np.array([1.0, np.nan], np.float32),
            "c": np.array([np.inf], np.float32),
        }
    }
    with pytest.raises(ckpt_lib.CheckpointError) as e:
        eval_cli.check_finite_weights(_Weights(bad), "run step 5")
    assert str(e.value) == (
        "run step 5 has non-finite weights in 2 arrays (first llm/b); a "
        "diverged run's checkpoint is not evaluated"
    )


def test_gripper_levels_parse_and_bad_entries_are_named():
    assert eval_cli.gripper_levels("") == ()
    assert eval_cli.gripper_levels("-1, 0.3,1") == (-1.0, 0.3, 1.0)
    with pytest.raises(OatError, match=r"--gripper_levels: 'x' is not a number"):
        eval_cli.gripper_levels("-1,x")
    with pytest.raises(OatError, match=r"--gripper_levels: 2.0 is outside the action range"):
        eval_cli.gripper_levels("-1,2")
    with pytest.raises(OatError, match="applies to --policy=vla only"):
        eval_cli.main(["--policy=expert", "--gripper_levels=-1,1", "--tasks=spatial/0"])
