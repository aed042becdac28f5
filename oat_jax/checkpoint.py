"""Checkpoints: Orbax `CheckpointManager` (async, keep-N) under `<workdir>/checkpoints/<step>/`.

Each step directory holds four items:

    model/   {'params', 'frozen', 'mutable'}: every variable of the nnx model (nnx.State trees)
    opt/     {'step', 'rng', 'opt_state'}: what only training needs
    data/    the Grain iterator's state, one JSON per process (optional)
    meta/    JSON: config, norm stats, tokenizer (base64 sentencepiece), stage, step

`Checkpointer` is what the train loop uses (save / restore the whole train state, exactly);
`load_for_inference(path)` is what eval and the policy use: it returns the model's variables
as one pure nested dict (`nnx.replace_by_pure_dict` puts them into an abstract model), the
config and the norm stats. Nothing here ever deletes a checkpoint it failed to read.
"""

from __future__ import annotations

import base64
import contextlib
import json
import logging
import os
from collections.abc import Mapping
from typing import Any

import grain
import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint.checkpoint_managers import preservation_policy as preservation

from oat_jax.actions import NormStats

CKPT_DIR = "checkpoints"
MODEL, OPT, DATA, META = "model", "opt", "data", "meta"

# Config keys a resumed run may change: they do not affect the trajectory of the state.
RESUME_FREE_KEYS = frozenset({
    "resume", "train.steps", "train.resume_step", "train.log_every", "train.ckpt_every",
    "train.keep", "train.keep_every", "train.async_ckpt", "train.tqdm", "train.plot",
    "train.sync_every",
    "data.num_workers", "data.read_threads", "data.prefetch", "data.generate",
})


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read, or that does not match what is being restored."""


class _DropOrbaxInfo(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.WARNING or f"{os.sep}orbax{os.sep}" not in record.pathname


def quiet_orbax_logs() -> None:
    """Keeps Orbax's INFO records (a dozen per checkpoint opened or saved) out of absl's
    logger, which entry points run at INFO (`absl.app`); its warnings still show.
    Idempotent; for entry points, not called by the library itself."""
    logger = logging.getLogger("absl")
    if not any(isinstance(f, _DropOrbaxInfo) for f in logger.filters):
        logger.addFilter(_DropOrbaxInfo())


@contextlib.contextmanager
def _absl_at_least(level: int):
    """absl's logger raised to `level` for the block (Orbax logs through it)."""
    logger = logging.getLogger("absl")
    old = logger.level
    logger.setLevel(max(level, old))
    try:
        yield
    finally:
        logger.setLevel(old)


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, Mapping):
        out = {}
        for k, v in d.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def config_to_dict(config: ml_collections.ConfigDict | Mapping) -> dict:
    """JSON-normal form (tuples become lists), as stored in `meta`."""
    if isinstance(config, ml_collections.ConfigDict):
        return json.loads(config.to_json())
    return json.loads(json.dumps(config))


def config_diff(saved: Mapping, current: Mapping,
                ignore: frozenset[str] = RESUME_FREE_KEYS) -> list[str]:
    """Human-readable differences `key: checkpoint value vs config value`."""
    a, b = _flat(config_to_dict(saved)), _flat(config_to_dict(current))
    lines = []
    for k in sorted(set(a) | set(b)):
        if k in ignore:
            continue
        va, vb = a.get(k, "<absent>"), b.get(k, "<absent>")
        if va != vb:
            lines.append(f"{k}: {va!r} (checkpoint) vs {vb!r} (config)")
    return lines


def _strip_values(tree: Any) -> Any:
    """nnx.State as saved ({'kernel': {'value': x}}) -> pure dict ({'kernel': x})."""
    if isinstance(tree, Mapping):
        if set(tree) == {"value"} and not isinstance(tree["value"], Mapping):
            return tree["value"]
        return {k: _strip_values(v) for k, v in tree.items()}
    return tree


def _deep_merge(*trees: Mapping) -> dict:
    out: dict = {}
    for t in trees:
        for k, v in (t or {}).items():
            if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
                out[k] = _deep_merge(out[k], v)
            else:
                out[k] = v
    return out


def keypath_str(path) -> str:
    """'opt_state/0/mu/llm/kernel' for a jax key path (dict keys, attributes, indices alike)."""
    parts = [str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))) for k in path]
    return "/".join(parts[:-1] if parts and parts[-1] == "value" else parts)


def _shape_mismatches(saved_md: Any, target: Any) -> list[str]:
    """Paths whose saved (shape, dtype) differ from the target's, or exist in only one."""
    def flat(tree, leaf):
        return {keypath_str(p): leaf(x) for p, x in
                jax.tree_util.tree_flatten_with_path(tree, is_leaf=lambda x: x is None)[0]
                if x is not None}

    saved = flat(saved_md, lambda m: f"{tuple(m.shape)} {np.dtype(m.dtype)}")
    want = flat(target, lambda a: f"{tuple(a.shape)} {np.dtype(a.dtype)}")
    lines = [f"{k}: {saved[k]} (checkpoint) vs {want[k]} (model)"
             for k in sorted(set(saved) & set(want)) if saved[k] != want[k]]
    lines += [f"{k}: only in the checkpoint" for k in sorted(set(saved) - set(want))]
    lines += [f"{k}: only in the model" for k in sorted(set(want) - set(saved))]
    return lines


def _meta_dict(config, norm_stats: NormStats | None, tokenizer_bytes: bytes | None,
               tokenizer_kind: str | None, extra: Mapping | None) -> dict:
    meta = {"config": config_to_dict(config),
            "norm_stats": None if norm_stats is None else norm_stats.to_dict()}
    if tokenizer_bytes is not None:
        meta["tokenizer"] = {"kind": tokenizer_kind,
                             "model_b64": base64.b64encode(tokenizer_bytes).decode()}
    meta.update(extra or {})
    return meta


def _item_handlers() -> dict:
    """Handlers by item name, so metadata and restores work in a fresh process (every item
    has one: Orbax warns of an item it cannot read, even one not asked for)."""
    return {MODEL: ocp.PyTreeCheckpointHandler(), OPT: ocp.PyTreeCheckpointHandler(),
            META: ocp.JsonCheckpointHandler(), DATA: grain.checkpoint.CheckpointHandler()}


class Checkpointer:
    """Save / restore the train state of one workdir.

    Args:
      workdir: checkpoints go to `<workdir>/checkpoints`.
      keep: keep the newest N checkpoints (older ones are deleted after a newer one commits).
      keep_every: > 0: checkpoints at multiples of it are kept as well (a run's periodic
        ones outlive the off-grid checkpoint an interrupted run saves on its way out).
      async_save: write in a background thread (device->host copy happens before `save`
        returns, so the caller may donate the state's buffers right after).
    """

    def __init__(self, workdir: str, *, keep: int = 3, keep_every: int = 0,
                 async_save: bool = True):
        if keep < 1 or keep_every < 0:
            raise ValueError(f"keep must be >= 1 and keep_every >= 0; got {keep}, {keep_every}")
        self.directory = os.path.abspath(os.path.join(workdir, CKPT_DIR))
        retention = (dict(max_to_keep=keep) if not keep_every else dict(
            preservation_policy=preservation.AnyPreservationPolicy(
                [preservation.LatestN(keep), preservation.EveryNSteps(keep_every)])))
        options = ocp.CheckpointManagerOptions(
            create=True, enable_async_checkpointing=async_save, **retention)
        self._mgr = ocp.CheckpointManager(self.directory, options=options,
                                          item_handlers=_item_handlers())

    # ---------------------------------------------------------------- queries
    def steps(self) -> list[int]:
        return sorted(self._mgr.all_steps())

    def latest_step(self) -> int | None:
        return self._mgr.latest_step()

    def step_dir(self, step: int) -> str:
        return os.path.join(self.directory, str(step))

    def read_meta(self, step: int) -> dict:
        try:
            out = self._mgr.restore(step, args=ocp.args.Composite(
                **{META: ocp.args.JsonRestore()}))
        except Exception as e:  # orbax raises many types for unreadable files
            raise self._unreadable(step, e) from e
        return out[META]

    def _unreadable(self, step: int, e: Exception) -> CheckpointError:
        others = [s for s in self.steps() if s != step]
        return CheckpointError(
            f"checkpoint {self.step_dir(step)} could not be read ({type(e).__name__}: {e}). "
            f"Nothing was deleted. Other checkpoints here: {others or 'none'}; restore one with "
            f"--config.train.resume_step=N, or move this one away.")

    # ---------------------------------------------------------------- save
    def save(self, step: int, state, *, config, norm_stats: NormStats | None = None,
             data_iter=None, tokenizer_bytes: bytes | None = None,
             tokenizer_kind: str | None = None, extra: Mapping | None = None,
             force: bool = True) -> bool:
        """Saves `state` (a `train.state.TrainState`) as step `step`. Returns whether saved."""
        items = {
            MODEL: ocp.args.PyTreeSave({"params": state.params, "frozen": state.frozen,
                                        "mutable": state.mutable}),
            OPT: ocp.args.PyTreeSave({"step": state.step, "rng": state.rng,
                                      "opt_state": state.opt_state}),
            META: ocp.args.JsonSave(_meta_dict(
                config, norm_stats, tokenizer_bytes, tokenizer_kind,
                {"step": int(step), **(extra or {})})),
        }
        if data_iter is not None:
            items[DATA] = grain.checkpoint.CheckpointSave(data_iter)
        return self._mgr.save(step, args=ocp.args.Composite(**items), force=force)

    def wait(self) -> None:
        self._mgr.wait_until_finished()

    def close(self) -> None:
        self._mgr.wait_until_finished()
        self._mgr.close()

    # ---------------------------------------------------------------- restore
    def restore(self, step: int, target, *, config=None, data_iter=None):
        """Restores step `step` into `target`'s structure and shardings.

        Args:
          target: an abstract `TrainState` whose leaves are ShapeDtypeStructs with shardings
            (`StateFactory.abstract_with_shardings()`).
          config: when given, must equal the checkpoint's config up to RESUME_FREE_KEYS.
          data_iter: a fresh Grain iterator; its state is set in place.
        Returns:
          (state, meta).
        Raises:
          CheckpointError: unreadable checkpoint, or config / shapes differ (it says which).
        """
        meta = self.read_meta(step)
        if config is not None:
            diff = config_diff(meta.get("config", {}), config)
            if diff:
                raise CheckpointError(
                    f"checkpoint {self.step_dir(step)} was written with a different config; "
                    "differences:\n  " + "\n  ".join(diff) +
                    "\nUse a new workdir, or restore with the checkpoint's config.")
        model_t = {"params": target.params, "frozen": target.frozen,
                   "mutable": target.mutable}
        opt_t = {"step": target.step, "rng": target.rng, "opt_state": target.opt_state}
        try:
            md = self._mgr.item_metadata(step)
            saved_model, saved_opt = md[MODEL].tree, md[OPT].tree
        except Exception as e:
            raise self._unreadable(step, e) from e
        bad = _shape_mismatches(saved_model, model_t) + _shape_mismatches(saved_opt, opt_t)
        if bad:
            raise CheckpointError(
                f"checkpoint {self.step_dir(step)} does not match the model/optimizer being "
                "restored:\n  " + "\n  ".join(bad[:20]) +
                (f"\n  ... {len(bad) - 20} more" if len(bad) > 20 else ""))
        items = {
            MODEL: ocp.args.PyTreeRestore(
                model_t, restore_args=ocp.checkpoint_utils.construct_restore_args(model_t)),
            OPT: ocp.args.PyTreeRestore(
                opt_t, restore_args=ocp.checkpoint_utils.construct_restore_args(opt_t)),
        }
        if data_iter is not None:
            if not os.path.isdir(os.path.join(self.step_dir(step), DATA)):
                raise CheckpointError(f"checkpoint {self.step_dir(step)} has no data iterator "
                                      "state to resume the input pipeline from")
            items[DATA] = grain.checkpoint.CheckpointRestore(data_iter)
        try:
            out = self._mgr.restore(step, args=ocp.args.Composite(**items))
        except Exception as e:
            raise self._unreadable(step, e) from e
        m, o = out[MODEL], out[OPT]
        state = target.replace(step=o["step"], rng=o["rng"], opt_state=o["opt_state"],
                               params=m["params"], frozen=m["frozen"], mutable=m["mutable"])
        return state, meta


# -------------------------------------------------------------------- inference side
def resolve(path: str, step: int | None = None) -> tuple[str, int]:
    """(checkpoints directory, step) from a workdir, its checkpoints dir or a step dir."""
    path = os.path.abspath(os.fspath(path))
    if not os.path.exists(path):
        raise FileNotFoundError(f"no checkpoint at {path}")
    base = os.path.basename(path)
    if base.isdigit() and os.path.isdir(os.path.join(path, META)):
        if step is not None and step != int(base):
            raise ValueError(f"{path} is step {base}, but step={step} was asked for")
        return os.path.dirname(path), int(base)
    ckdir = os.path.join(path, CKPT_DIR) if os.path.isdir(os.path.join(path, CKPT_DIR)) else path
    steps = sorted(int(d) for d in os.listdir(ckdir)
                   if d.isdigit() and os.path.isdir(os.path.join(ckdir, d, META)))
    if not steps:
        raise FileNotFoundError(f"no finished checkpoints under {ckdir}")
    if step is None:
        return ckdir, steps[-1]
    if step not in steps:
        raise FileNotFoundError(f"no checkpoint for step {step} under {ckdir}; have {steps}")
    return ckdir, step


def _reader(ckdir: str) -> ocp.CheckpointManager:
    """A read-only manager. save_interval_steps=0 is what read_only implies (Orbax warns
    when it has to set it), and its notice that the directory is read only is dropped: eval
    opens checkpoints read-only on purpose, several times a run."""
    with _absl_at_least(logging.ERROR):
        return ocp.CheckpointManager(ckdir, options=ocp.CheckpointManagerOptions(
            create=False, read_only=True, save_interval_steps=0),
            item_handlers=_item_handlers())


def load_meta(path: str, step: int | None = None) -> dict:
    ckdir, step = resolve(path, step)
    with _reader(ckdir) as mgr:
        try:
            return mgr.restore(step, args=ocp.args.Composite(
                **{META: ocp.args.JsonRestore()}))[META]
        except Exception as e:
            raise CheckpointError(f"{ckdir}/{step}: meta unreadable ({e})") from e


def load_for_inference(path: str, step: int | None = None, shardings: Any = None
                       ) -> tuple[dict, ml_collections.ConfigDict, NormStats | None]:
    """(variables, config, norm_stats) of a checkpoint, for eval and the policy.

    Args:
      path: a workdir, its `checkpoints` directory, or one step's directory.
      step: which step (default: the newest finished one).
      shardings: optional pytree prefix of `jax.sharding.Sharding`s for the returned pure
        dict (default: numpy arrays on the host).
    Returns:
      variables: pure nested dict of every model variable (trainable, frozen and mutable
        merged), e.g. `{'llm': {'layers': {0: {...}}}}`; put it into an abstract model with
        `nnx.replace_by_pure_dict(nnx.state(abstract_model), variables)`.
      config: the training config (a ConfigDict, unlocked).
      norm_stats: the action statistics training used (None for stages without actions).
    """
    ckdir, step = resolve(path, step)
    with _reader(ckdir) as mgr:
        try:
            md = mgr.item_metadata(step)[MODEL].tree
            args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), md)
            out = mgr.restore(step, args=ocp.args.Composite(**{
                MODEL: ocp.args.PyTreeRestore(restore_args=args),
                META: ocp.args.JsonRestore()}))
        except Exception as e:
            raise CheckpointError(f"checkpoint {ckdir}/{step} could not be read "
                                  f"({type(e).__name__}: {e})") from e
    m, meta = out[MODEL], out[META]
    variables = _deep_merge(*(_strip_values(m.get(k) or {})
                              for k in ("params", "frozen", "mutable")))
    if shardings is not None:
        variables = jax.device_put(variables, shardings)
    config = ml_collections.ConfigDict(meta["config"])
    stats = NormStats.from_dict(meta["norm_stats"]) if meta.get("norm_stats") else None
    return variables, config, stats


def load_tokenizer_proto(path: str, step: int | None = None) -> tuple[bytes, str] | None:
    """(sentencepiece model bytes, kind) stored with a checkpoint, or None."""
    tok = load_meta(path, step).get("tokenizer")
    if not tok:
        return None
    return base64.b64decode(tok["model_b64"]), tok["kind"]


def save_params(path: str, variables: Mapping, config, *, norm_stats: NormStats | None = None,
                tokenizer_bytes: bytes | None = None, tokenizer_kind: str | None = None,
                step: int = 0, extra: Mapping | None = None) -> str:
    """Writes converted / pretrained weights as a model-only checkpoint that
    `load_for_inference` and `config.train.init_from` read. `variables` is a pure dict.

    The save is synchronous, so host arrays are written without Orbax's defensive deep copy
    (a 15 GB import would otherwise peak at twice its size in RAM)."""
    path = os.path.abspath(path)
    th = ocp.type_handlers
    registry = th.create_type_handler_registry(
        (int, th.ScalarHandler()), (float, th.ScalarHandler()), (np.number, th.ScalarHandler()),
        (np.ndarray, th.NumpyHandler(deepcopy_host_arrays=False)))
    # Host numpy leaves only (a view for arrays already on the CPU).
    variables = jax.tree.map(np.asarray, dict(variables))
    handlers = {MODEL: ocp.PyTreeCheckpointHandler(type_handler_registry=registry),
                META: ocp.JsonCheckpointHandler()}
    with ocp.CheckpointManager(path, options=ocp.CheckpointManagerOptions(
            create=True, enable_async_checkpointing=False), item_handlers=handlers) as mgr:
        mgr.save(step, args=ocp.args.Composite(**{
            MODEL: ocp.args.PyTreeSave({"params": dict(variables)}),
            META: ocp.args.JsonSave(_meta_dict(config, norm_stats, tokenizer_bytes,
                                               tokenizer_kind, {"step": step, **(extra or {})}))}))
    return os.path.join(path, str(step))
