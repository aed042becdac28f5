"""Checkpoints: Orbax `CheckpointManager` (async, keep-N) under `<workdir>/checkpoints/<step>/`.

Each step directory holds four items:

    model/   {'params', 'frozen', 'mutable'}: every variable of the nnx model (nnx.State trees)
    opt/     {'step', 'rng', 'opt_state'}: what only training needs
    data/    the Grain iterator's state, one JSON per process (optional)
    meta/    JSON: config, norm stats, tokenizer (base64 sentencepiece), stage, step

and `checksums.json`: the sha256 of every file of those items and a 64-bit fingerprint
(`fingerprint`), shape and dtype of every array, written into the step directory before
Orbax renames it into place, so a step appears with its checksums or not at all.

`Checkpointer` is what the train loop uses (save / restore the whole train state, exactly);
`load_for_inference(path)` is what eval and the policy use: it returns the model's variables
as one pure nested dict (`nnx.replace_by_pure_dict` puts them into an abstract model), the
config and the norm stats.

Integrity: a restore verifies the files and the arrays against `checksums.json`; any
difference, missing or unreadable file is a `CorruptCheckpointError` of one line naming the
step, the array and the file. A step without `checksums.json` (written before checksums were
kept) restores with a one-line warning. A save whose parameters or optimizer state hold a
NaN / inf is refused (`NonFiniteError`). Nothing here ever deletes a checkpoint it failed to
read: `Checkpointer.resume` moves a corrupt newest step to `checkpoints/corrupt/<step>` and
steps newer than the one resumed to `checkpoints/superseded/<step>`, where retention
(`keep`, `keep_every`) does not see them.
"""

from __future__ import annotations

import base64
import collections
import concurrent.futures
import contextlib
import glob
import hashlib
import json
import logging
import os
import re
import threading
from collections.abc import Mapping
from typing import Any

import grain
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
from orbax.checkpoint.checkpoint_managers import preservation_policy as preservation

from oat_jax import fileio
from oat_jax.actions import NormStats

CKPT_DIR = "checkpoints"
MODEL, OPT, DATA, META = "model", "opt", "data", "meta"
CHECKSUMS = "checksums.json"
CORRUPT_DIR, SUPERSEDED_DIR = "corrupt", "superseded"  # under CKPT_DIR; never deleted

# Config keys a resumed run may change: they do not affect the trajectory of the state.
RESUME_FREE_KEYS = frozenset(
    {
        "resume",
        "train.steps",
        "train.resume_step",
        "train.log_every",
        "train.ckpt_every",
        "train.keep",
        "train.keep_every",
        "train.async_ckpt",
        "train.tqdm",
        "train.plot",
        "train.sync_every",
        "data.num_workers",
        "data.read_threads",
        "data.prefetch",
        "data.generate",
    }
)


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read, or that does not match what is being restored."""


class CorruptCheckpointError(CheckpointError):
    """A checkpoint whose bytes differ from what was saved, or that cannot be read."""


class NonFiniteError(FloatingPointError):
    """A train state with NaN / inf values, which is never saved."""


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


# Keys the config schema gained after checkpoints were written without them: absent from
# one side, they read as these defaults (what those runs did), so such runs still resume.
ADDED_KEY_DEFAULTS = {
    "model.wrist_tokens": "none",
    "data.wrist": False,
    "data.proprio_keys": "auto",
}


def config_diff(
    saved: Mapping, current: Mapping, ignore: frozenset[str] = RESUME_FREE_KEYS
) -> list[str]:
    """Human-readable differences `key: checkpoint value vs config value`."""
    a, b = _flat(config_to_dict(saved)), _flat(config_to_dict(current))
    lines = []
    for k in sorted(set(a) | set(b)):
        if k in ignore or any(k.startswith(p + ".") for p in ignore):  # a section: all its keys
            continue
        absent = ADDED_KEY_DEFAULTS.get(k, "<absent>")
        va, vb = a.get(k, absent), b.get(k, absent)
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
        return {
            keypath_str(p): leaf(x)
            for p, x in jax.tree_util.tree_flatten_with_path(tree, is_leaf=lambda x: x is None)[0]
            if x is not None
        }

    saved = flat(saved_md, lambda m: f"{tuple(m.shape)} {np.dtype(m.dtype)}")
    want = flat(target, lambda a: f"{tuple(a.shape)} {np.dtype(a.dtype)}")
    lines = [
        f"{k}: {saved[k]} (checkpoint) vs {want[k]} (model)"
        for k in sorted(set(saved) & set(want))
        if saved[k] != want[k]
    ]
    lines += [f"{k}: only in the checkpoint" for k in sorted(set(saved) - set(want))]
    lines += [f"{k}: only in the model" for k in sorted(set(want) - set(saved))]
    return lines


def _meta_dict(
    config,
    norm_stats: NormStats | None,
    tokenizer_bytes: bytes | None,
    tokenizer_kind: str | None,
    extra: Mapping | None,
) -> dict:
    meta = {
        "config": config_to_dict(config),
        "norm_stats": None if norm_stats is None else norm_stats.to_dict(),
    }
    if tokenizer_bytes is not None:
        meta["tokenizer"] = {
            "kind": tokenizer_kind,
            "model_b64": base64.b64encode(tokenizer_bytes).decode(),
        }
    meta.update(extra or {})
    return meta


def _item_handlers() -> dict:
    """Handlers by item name, so metadata and restores work in a fresh process (every item
    has one: Orbax warns of an item it cannot read, even one not asked for)."""
    return {
        MODEL: ocp.PyTreeCheckpointHandler(),
        OPT: ocp.PyTreeCheckpointHandler(),
        META: ocp.JsonCheckpointHandler(),
        DATA: grain.checkpoint.CheckpointHandler(),
    }


# -------------------------------------------------------------------- integrity
# fingerprint(): two 32-bit lanes, each the wrapping sum over the array's 32-bit words w_i
# (flat C-order index i) of a mix that is a bijection of w_i for a fixed i, so any one
# changed word changes both lanes. Integer sums are exact in any order: a sharded array
# hashes on its devices, with no gather, to the same value as on one host.
_LANES = (
    (0x9E3779B1, 0x7F4A7C15, 0x85EBCA77, 0xC2B2AE3D),
    (0x27D4EB2F, 0x165667B1, 0xCC9E2D51, 0x1B873593),
)


def _words(x: jax.Array) -> jax.Array:
    """x's bytes as uint32 words, one per element (two per 8-byte element, trailing axis)."""
    if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
        x = jax.random.key_data(x)
    if x.dtype == jnp.bool_:
        x = x.astype(jnp.uint8)
    size = np.dtype(x.dtype).itemsize
    unsigned = {1: jnp.uint8, 2: jnp.uint16, 4: jnp.uint32, 8: jnp.uint32}[size]
    return jax.lax.bitcast_convert_type(x, unsigned).astype(jnp.uint32)


def _flat_index(shape: tuple[int, ...]) -> jax.Array:
    """C-order flat index of every element (mod 2**32), built without a reshape (which
    would gather a sharded array)."""
    idx, stride = jnp.zeros(shape, jnp.uint32), 1
    for ax in reversed(range(len(shape))):
        idx = idx + jax.lax.broadcasted_iota(jnp.uint32, shape, ax) * np.uint32(stride % 2**32)
        stride *= shape[ax]
    return idx


def fingerprint(x: jax.Array) -> jax.Array:
    """(2,) uint32 fingerprint of an array's bytes (any dtype, any sharding).

    Lane k: sum_i mix_k(w_i ^ (i * a_k + b_k)) mod 2**32 over the words w_i of `x` in C
    order, mix(v) = ((v * c_k) ^ ((v * c_k) >> 15)) * d_k, then v ^ (v >> 13)."""
    w = _words(x)
    i = _flat_index(w.shape)
    lanes = []
    for a, b, c, d in _LANES:
        v = (w ^ (i * np.uint32(a) + np.uint32(b))) * np.uint32(c)
        v = (v ^ (v >> np.uint32(15))) * np.uint32(d)
        lanes.append(jnp.sum(v ^ (v >> np.uint32(13)), dtype=jnp.uint32))
    return jnp.stack(lanes)


def _finite(x: jax.Array) -> jax.Array:
    if jnp.issubdtype(x.dtype, jnp.inexact):
        return jnp.all(jnp.isfinite(x))
    return jnp.asarray(True)


@jax.jit
def _summaries(tree: Any) -> tuple[Any, Any]:
    """(fingerprints, all-finite flags): two trees like `tree`, computed where it lives."""
    return jax.tree.map(fingerprint, tree), jax.tree.map(_finite, tree)


def _named_leaves(tree: Any) -> dict[str, Any]:
    return {keypath_str(p): x for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _fp_hex(fp) -> str:
    return "".join(f"{int(v):08x}" for v in np.asarray(fp))


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()


def _sha256_many(paths: list[str]) -> list[str | None]:
    """sha256 of each file (None: unreadable), several at a time: hashlib releases the GIL,
    and a large model's checkpoint is many files of hundreds of MB."""

    def one(path):
        try:
            return _sha256(path)
        except OSError:
            return None

    with concurrent.futures.ThreadPoolExecutor(min(8, max(1, len(paths)))) as pool:
        return list(pool.map(one, paths))


def _item_files(step_dir: str, items: tuple[str, ...] = (MODEL, OPT, DATA, META)) -> list[str]:
    """Paths (relative to `step_dir`) of every file under the step's item directories."""
    out = []
    for item in items:
        for root, _, names in os.walk(os.path.join(step_dir, item)):
            out += [os.path.relpath(os.path.join(root, n), step_dir) for n in names]
    return sorted(out)


def _one_line(e: BaseException, limit: int = 240) -> str:
    """'Type: first line' of an exception (Orbax's run to hundreds of lines)."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    text = f"{type(e).__name__}: {lines[0] if lines else ''}"
    return text if len(text) <= limit else text[: limit - 3] + "..."


# Tensorstore's error on an unreadable array names it: 'Error reading "params.head.kernel.value/
# .zarray" in OCDBT database at local file ".../checkpoints/3/model/"'.
_TS_ARRAY = re.compile(r'reading "([^"/]+)/[^"]*" in OCDBT database at local file "[^"]*/(\w+)/"')


def _unreadable_array(err: BaseException) -> str | None:
    """'model/params/head/kernel' of the array an Orbax restore error names, if any."""
    m = _TS_ARRAY.search(str(err))
    if m is None:
        return None
    parts = m.group(1).split(".")
    return "/".join([m.group(2)] + (parts[:-1] if parts[-1] == "value" else parts))


def _sync_processes(name: str) -> None:
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def _state_trees(state) -> dict:
    """The train state as the two saved items' trees (the names checksums use)."""
    return {
        MODEL: {"params": state.params, "frozen": state.frozen, "mutable": state.mutable},
        OPT: {"step": state.step, "rng": state.rng, "opt_state": state.opt_state},
    }


# What a NaN / inf blocks the save of: what training changes (frozen weights do not).
_FINITE_CHECKED = (f"{MODEL}/params", f"{MODEL}/mutable", f"{OPT}/opt_state")


def read_checksums(step_dir: str) -> dict | None:
    """The step's checksums, or None when it has none (written before checksums were kept).
    Raises CorruptCheckpointError for an unreadable file."""
    path = os.path.join(step_dir, CHECKSUMS)
    if not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            sums = json.load(f)
        if not isinstance(sums.get("files"), dict) or not isinstance(sums.get("arrays"), dict):
            raise ValueError("no 'files' / 'arrays' tables")
    except (OSError, ValueError) as e:
        raise CorruptCheckpointError(
            f"checkpoint step {os.path.basename(step_dir)} is corrupt: {path} is unreadable "
            f"({_one_line(e)}). Nothing was deleted."
        ) from e
    return sums


def changed_files(
    step_dir: str, sums: Mapping, items: tuple[str, ...] = (MODEL, OPT, DATA, META)
) -> list[str]:
    """Absolute paths of the files under `items` that are missing, unreadable or whose
    sha256 differs from `sums`."""
    want = [
        (os.path.join(step_dir, rel), digest)
        for rel, digest in sorted(sums["files"].items())
        if rel.split(os.sep)[0] in items
    ]
    got = _sha256_many([p for p, _ in want])
    return [p for (p, digest), h in zip(want, got) if h != digest]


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

    def __init__(
        self, workdir: str, *, keep: int = 3, keep_every: int = 0, async_save: bool = True
    ):
        if keep < 1 or keep_every < 0:
            raise ValueError(f"keep must be >= 1 and keep_every >= 0; got {keep}, {keep_every}")
        self.directory = os.path.abspath(os.path.join(workdir, CKPT_DIR))
        self._async = async_save
        # (step, {array name: record}) of saves in flight, sealed in Orbax's finalize thread.
        self._pending: collections.deque = collections.deque()
        self._pending_lock = threading.Lock()
        retention = (
            dict(max_to_keep=keep)
            if not keep_every
            else dict(
                preservation_policy=preservation.AnyPreservationPolicy(
                    [preservation.LatestN(keep), preservation.EveryNSteps(keep_every)]
                )
            )
        )
        # Always Orbax's async checkpointer (its post-finalization hook writes the checksums
        # into the step directory before it is renamed into place); a sync save waits.
        options = ocp.CheckpointManagerOptions(
            create=True,
            enable_async_checkpointing=True,
            async_options=ocp.AsyncOptions(post_finalization_callback=self._seal),
            **retention,
        )
        self._mgr = ocp.CheckpointManager(
            self.directory, options=options, item_handlers=_item_handlers()
        )

    # ---------------------------------------------------------------- queries
    def steps(self) -> list[int]:
        return sorted(self._mgr.all_steps())

    def latest_step(self) -> int | None:
        return self._mgr.latest_step()

    def step_dir(self, step: int) -> str:
        return os.path.join(self.directory, str(step))

    def read_meta(self, step: int) -> dict:
        try:
            out = self._mgr.restore(step, args=ocp.args.Composite(**{META: ocp.args.JsonRestore()}))
        except Exception as e:  # orbax raises many types for unreadable files
            raise self._corrupt(step, "its meta is unreadable", err=e) from e
        return out[META]

    def _unreadable(
        self, step: int, err: BaseException, otherwise: str, files: list[str]
    ) -> CorruptCheckpointError:
        """`_corrupt` for an Orbax read error: the array it names, else `otherwise`."""
        leaf = _unreadable_array(err)
        return self._corrupt(step, f"array {leaf} is unreadable" if leaf else otherwise, files, err)

    def _corrupt(
        self, step: int, what: str, files: list[str] = (), err: BaseException | None = None
    ) -> CorruptCheckpointError:
        """One line: the step, what is wrong, the file(s), Orbax's first line."""
        where = ""
        if files:
            where = f"; file {files[0]}" + (f" and {len(files) - 1} more" if files[1:] else "")
        why = f" ({_one_line(err)})" if err is not None else ""
        others = [s for s in self.steps() if s != step]
        return CorruptCheckpointError(
            f"checkpoint step {step} is corrupt: {what}{where}{why}. Nothing was deleted; "
            f"other checkpoints in {self.directory}: {others or 'none'}"
        )

    # ---------------------------------------------------------------- save
    def save(
        self,
        step: int,
        state,
        *,
        config,
        norm_stats: NormStats | None = None,
        data_iter=None,
        tokenizer_bytes: bytes | None = None,
        tokenizer_kind: str | None = None,
        extra: Mapping | None = None,
        force: bool = True,
    ) -> bool:
        """Saves `state` (a `train.state.TrainState`) as step `step`. Returns whether saved.

        Raises:
          NonFiniteError: a NaN / inf in the params, mutable variables or optimizer state
            (nothing is written: the newest checkpoint stays the last good one).
        """
        trees = _state_trees(state)
        fps, finite = _summaries(trees)
        fps, arrays = _named_leaves(fps), _named_leaves(trees)
        finite = _named_leaves(jax.device_get(finite))  # one small sync per save
        bad = [k for k, ok in finite.items() if k.startswith(_FINITE_CHECKED) and not ok]
        if bad:
            raise NonFiniteError(
                f"step {step} not saved: non-finite values in {bad[0]}"
                + (f" and {len(bad) - 1} more arrays" if bad[1:] else "")
                + f"; the newest checkpoint stays step {self.latest_step()}"
            )
        records = {
            k: {"shape": list(x.shape), "dtype": str(x.dtype), "fp": fps[k]}
            for k, x in arrays.items()
        }
        items = {
            MODEL: ocp.args.PyTreeSave(trees[MODEL]),
            OPT: ocp.args.PyTreeSave(trees[OPT]),
            META: ocp.args.JsonSave(
                _meta_dict(
                    config,
                    norm_stats,
                    tokenizer_bytes,
                    tokenizer_kind,
                    {"step": int(step), **(extra or {})},
                )
            ),
        }
        if data_iter is not None:
            items[DATA] = grain.checkpoint.CheckpointSave(data_iter)
        with self._pending_lock:
            self._pending.append((int(step), records))
        try:
            saved = self._mgr.save(step, args=ocp.args.Composite(**items), force=force)
        except BaseException:
            self._drop_pending(step)
            raise
        if not saved:
            self._drop_pending(step)
        elif not self._async:
            self._mgr.wait_until_finished()
        return saved

    def _drop_pending(self, step: int) -> None:
        with self._pending_lock:
            self._pending = collections.deque(p for p in self._pending if p[0] != step)

    def _seal(self) -> None:
        """Orbax's post-finalization hook (its finalize thread, one save at a time): writes
        `checksums.json` into the finished step directory, which Orbax then renames into
        place. A failure here leaves a step without checksums, never a broken one."""
        with self._pending_lock:
            if not self._pending:
                return
            step, records = self._pending.popleft()
        if jax.process_index() != 0:
            return
        try:
            tmp = sorted(glob.glob(glob.escape(self.step_dir(step)) + ".orbax-checkpoint-tmp*"))
            step_dir = tmp[-1] if tmp else self.step_dir(step)
            if not os.path.isdir(step_dir):  # never create the step directory Orbax renames to
                raise FileNotFoundError(
                    f"neither {self.step_dir(step)} nor its temporary directory exists"
                )
            rels = _item_files(step_dir)
            sums = {
                "format": 1,
                "files": dict(zip(rels, _sha256_many([os.path.join(step_dir, r) for r in rels]))),
                "arrays": {
                    k: {**r, "fp": _fp_hex(jax.device_get(r["fp"]))} for k, r in records.items()
                },
            }
            fileio.write_json(os.path.join(step_dir, CHECKSUMS), sums, sort_keys=True)
        except Exception as e:  # a missing checksum file costs a warning at restore
            logging.warning("checkpoint step %d: checksums not written (%s)", step, _one_line(e))

    def wait(self) -> None:
        self._mgr.wait_until_finished()

    def close(self) -> None:
        self._mgr.wait_until_finished()
        self._mgr.close()

    # ---------------------------------------------------------------- restore
    def restore(self, step: int, target, *, config=None, data_iter=None):
        """Restores step `step` into `target`'s structure and shardings, verified against
        the step's checksums.

        Args:
          target: an abstract `TrainState` whose leaves are ShapeDtypeStructs with shardings
            (`StateFactory.abstract_with_shardings()`).
          config: when given, must equal the checkpoint's config up to RESUME_FREE_KEYS.
          data_iter: a fresh Grain iterator; its state is set in place.
        Returns:
          (state, meta).
        Raises:
          CorruptCheckpointError: a file or array differs from its checksum, is missing or
            unreadable (one line: step, array, file).
          CheckpointError: no such step, or config / shapes differ (it says which).
        """
        if step not in self.steps():
            raise CheckpointError(
                f"no checkpoint step {step} in {self.directory}; have {self.steps() or 'none'}"
            )
        step_dir = self.step_dir(step)
        sums = read_checksums(step_dir)
        bad_files: list[str] = []
        if sums is None:
            logging.warning(
                "checkpoint step %d has no %s (written before checksums were "
                "kept): restoring it unverified",
                step,
                CHECKSUMS,
            )
        else:
            bad_files = changed_files(step_dir, sums)
            # A changed meta or iterator file has no array to name; stop before reading it.
            first = [
                f
                for f in bad_files
                if os.path.relpath(f, step_dir).split(os.sep)[0] in (META, DATA)
            ]
            if first:
                what = (
                    "the data iterator state"
                    if f"{os.sep}{DATA}{os.sep}" in first[0]
                    else "its meta"
                ) + " differs from its checksum or is missing"
                raise self._corrupt(step, what, first)
        meta = self.read_meta(step)
        if config is not None:
            diff = config_diff(meta.get("config", {}), config)
            if diff:
                raise CheckpointError(
                    f"checkpoint {step_dir} was written with a different config; "
                    "differences:\n  "
                    + "\n  ".join(diff)
                    + "\nUse a new workdir, or restore with the checkpoint's config."
                )
        want = _state_trees(target)
        try:
            md = self._mgr.item_metadata(step)
            saved_model, saved_opt = md[MODEL].tree, md[OPT].tree
        except Exception as e:
            raise self._unreadable(step, e, "its array metadata is unreadable", bad_files) from e
        bad = _shape_mismatches(saved_model, want[MODEL]) + _shape_mismatches(saved_opt, want[OPT])
        if bad:
            raise CheckpointError(
                f"checkpoint {step_dir} does not match the model/optimizer being "
                "restored:\n  "
                + "\n  ".join(bad[:20])
                + (f"\n  ... {len(bad) - 20} more" if len(bad) > 20 else "")
            )
        items = {
            k: ocp.args.PyTreeRestore(
                t, restore_args=ocp.checkpoint_utils.construct_restore_args(t)
            )
            for k, t in want.items()
        }
        if data_iter is not None:
            if not os.path.isdir(os.path.join(step_dir, DATA)):
                raise CheckpointError(
                    f"checkpoint {step_dir} has no data iterator "
                    "state to resume the input pipeline from"
                )
            items[DATA] = grain.checkpoint.CheckpointRestore(data_iter)
        try:
            with _absl_at_least(logging.CRITICAL):  # its error is re-raised in one line
                out = self._mgr.restore(step, args=ocp.args.Composite(**items))
        except Exception as e:
            raise self._unreadable(step, e, "its arrays are unreadable", bad_files) from e
        m, o = out[MODEL], out[OPT]
        if sums is not None:
            got = _named_leaves(jax.device_get(_summaries({MODEL: m, OPT: o})[0]))
            recs = sums["arrays"]
            differ = sorted(
                k
                for k in set(got) | set(recs)
                if k not in got or k not in recs or _fp_hex(got[k]) != recs[k].get("fp")
            )
            if differ or bad_files:
                what = (
                    f"array {differ[0]}"
                    + (f" and {len(differ) - 1} more" if differ[1:] else "")
                    + " differs from its checksum"
                    if differ
                    else "a file differs from its checksum (its arrays read back as saved)"
                )
                raise self._corrupt(step, what, bad_files or [os.path.join(step_dir, CHECKSUMS)])
        state = target.replace(
            step=o["step"],
            rng=o["rng"],
            opt_state=o["opt_state"],
            params=m["params"],
            frozen=m["frozen"],
            mutable=m["mutable"],
        )
        return state, meta

    # ---------------------------------------------------------------- resume
    def resume(self, target, *, step: int | None = None, config=None, data_iter=None):
        """The train loop's restore: step `step`, or the newest step that is not corrupt.

        Without `step`, corrupt newer steps are moved to `checkpoints/corrupt/` (one warning
        line) once an older one restores; with `step`, steps newer than it are moved to
        `checkpoints/superseded/` (one warning line), so the run can save them again.
        Either way nothing is deleted and retention only sees the steps left.

        Returns:
          (state, meta, step), or None when there is no checkpoint.
        Raises:
          CheckpointError / CorruptCheckpointError as `restore` (for `step`), or when no
          step can be restored (each one's reason; nothing is moved).
        """
        if step is not None:
            state, meta = self.restore(step, target, config=config, data_iter=data_iter)
            newer = [s for s in self.steps() if s > step]
            if newer:
                moved = self._set_aside(newer, SUPERSEDED_DIR)
                logging.warning(
                    "resuming from step %d: moved the newer checkpoints %s to %s (not deleted)",
                    step,
                    newer,
                    moved,
                )
            return state, meta, step
        corrupt: list[tuple[int, CorruptCheckpointError]] = []
        for s in reversed(self.steps()):
            try:
                state, meta = self.restore(s, target, config=config, data_iter=data_iter)
            except CorruptCheckpointError as e:
                corrupt.append((s, e))
                continue
            if corrupt:
                moved = self._set_aside([c for c, _ in corrupt], CORRUPT_DIR)
                logging.warning(
                    "%s; resuming from step %d, the newest good one (moved %s to %s)",
                    str(corrupt[0][1]).split(". Nothing was deleted")[0],
                    s,
                    [c for c, _ in corrupt],
                    moved,
                )
            return state, meta, s
        if corrupt:
            raise CheckpointError(
                f"no checkpoint in {self.directory} can be restored: "
                + " | ".join(str(e) for _, e in corrupt)
            )
        return None

    def _set_aside(self, steps: list[int], kind: str) -> str:
        """Moves step directories to `<directory>/<kind>/<step>` (`<step>.<n>` if taken);
        returns that folder. Process 0 moves; every process sees the result."""
        dest = os.path.join(self.directory, kind)
        self._mgr.wait_until_finished()
        if jax.process_index() == 0:
            os.makedirs(dest, exist_ok=True)
            for s in steps:
                name, n = str(s), 0
                while os.path.exists(os.path.join(dest, name)):
                    n += 1
                    name = f"{s}.{n}"
                os.replace(self.step_dir(s), os.path.join(dest, name))
        _sync_processes(f"checkpoints set aside to {kind}")
        self._mgr.reload()
        return dest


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
    steps = sorted(
        int(d)
        for d in os.listdir(ckdir)
        if d.isdigit() and os.path.isdir(os.path.join(ckdir, d, META))
    )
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
        return ocp.CheckpointManager(
            ckdir,
            options=ocp.CheckpointManagerOptions(
                create=False, read_only=True, save_interval_steps=0
            ),
            item_handlers=_item_handlers(),
        )


def load_meta(path: str, step: int | None = None) -> dict:
    ckdir, step = resolve(path, step)
    with _reader(ckdir) as mgr:
        try:
            return mgr.restore(step, args=ocp.args.Composite(**{META: ocp.args.JsonRestore()}))[
                META
            ]
        except Exception as e:
            raise CheckpointError(f"{ckdir}/{step}: meta unreadable ({e})") from e


def load_for_inference(
    path: str, step: int | None = None, shardings: Any = None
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
    Raises:
      CorruptCheckpointError: a model, optimizer or meta file differs from the step's
        checksums, is missing or unreadable (one line naming the step and the file).
    """
    ckdir, step = resolve(path, step)
    step_dir = os.path.join(ckdir, str(step))
    sums = read_checksums(step_dir)  # None for converted weights (`save_params`)
    # Orbax's metadata read opens the optimizer's arrays too, so they are verified as well.
    bad = changed_files(step_dir, sums, items=(MODEL, OPT, META)) if sums else []
    if bad:
        raise CorruptCheckpointError(
            f"checkpoint step {step} is corrupt: file {bad[0]}"
            + (f" (and {len(bad) - 1} more)" if bad[1:] else "")
            + f" differs from its checksum or is missing. Nothing was deleted; other steps "
            f"may be in {ckdir}"
        )
    with _reader(ckdir) as mgr:
        try:
            md = mgr.item_metadata(step)[MODEL].tree
            args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), md)
            out = mgr.restore(
                step,
                args=ocp.args.Composite(
                    **{
                        MODEL: ocp.args.PyTreeRestore(restore_args=args),
                        META: ocp.args.JsonRestore(),
                    }
                ),
            )
        except Exception as e:
            raise CorruptCheckpointError(
                f"checkpoint {step_dir} could not be read ({_one_line(e)})"
            ) from e
    m, meta = out[MODEL], out[META]
    variables = _deep_merge(
        *(_strip_values(m.get(k) or {}) for k in ("params", "frozen", "mutable"))
    )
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


def _numpy_handler(th):
    """Orbax's numpy handler without its defensive copy where this Orbax offers the switch
    (older releases have no `deepcopy_host_arrays` and do not copy)."""
    try:
        return th.NumpyHandler(deepcopy_host_arrays=False)
    except TypeError:
        return th.NumpyHandler()


def save_params(
    path: str,
    variables: Mapping,
    config,
    *,
    norm_stats: NormStats | None = None,
    tokenizer_bytes: bytes | None = None,
    tokenizer_kind: str | None = None,
    step: int = 0,
    extra: Mapping | None = None,
) -> str:
    """Writes converted / pretrained weights as a model-only checkpoint that
    `load_for_inference` and `config.train.init_from` read. `variables` is a pure dict.

    The save is synchronous, so host arrays are written without Orbax's defensive deep copy
    (a 15 GB import would otherwise peak at twice its size in RAM)."""
    path = os.path.abspath(path)
    th = ocp.type_handlers
    registry = th.create_type_handler_registry(
        (int, th.ScalarHandler()),
        (float, th.ScalarHandler()),
        (np.number, th.ScalarHandler()),
        (np.ndarray, _numpy_handler(th)),
    )
    # Host numpy leaves only (a view for arrays already on the CPU).
    variables = jax.tree.map(np.asarray, dict(variables))
    handlers = {
        MODEL: ocp.PyTreeCheckpointHandler(type_handler_registry=registry),
        META: ocp.JsonCheckpointHandler(),
    }
    with ocp.CheckpointManager(
        path,
        options=ocp.CheckpointManagerOptions(create=True, enable_async_checkpointing=False),
        item_handlers=handlers,
    ) as mgr:
        mgr.save(
            step,
            args=ocp.args.Composite(
                **{
                    MODEL: ocp.args.PyTreeSave({"params": dict(variables)}),
                    META: ocp.args.JsonSave(
                        _meta_dict(
                            config,
                            norm_stats,
                            tokenizer_bytes,
                            tokenizer_kind,
                            {"step": step, **(extra or {})},
                        )
                    ),
                }
            ),
        )
    return os.path.join(path, str(step))


def load_pretrained(state: Any, path: str, allow_missing: tuple[str, ...]) -> Any:
    """Overwrites a `train.state.TrainState`'s model variables (params, frozen, mutable) with
    a converted / pretrained checkpoint's (by path); shardings and dtypes stay the state's.

    Variables absent from the checkpoint keep their initialisation only if they are LoRA
    factors or under an `allow_missing` prefix; anything else missing, any extra checkpoint
    variable and any shape mismatch is an error that lists them.
    """
    from flax.nnx import traversals

    variables, _, _ = load_for_inference(path)
    flat = {"/".join(map(str, k)): v for k, v in traversals.flatten_mapping(variables).items()}
    used, missing, bad = set(), [], []

    def fill(tree):
        def one(keypath, var):
            key = keypath_str(keypath)
            if key not in flat:
                if not (
                    key.split("/")[-1].startswith("lora_")
                    or any(key.startswith(a) for a in allow_missing)
                ):
                    missing.append(key)
                return var
            used.add(key)
            new = np.asarray(flat[key])
            if new.shape != var.shape:
                bad.append(f"{key}: {new.shape} (checkpoint) vs {var.shape} (model)")
                return var
            return jax.device_put(new.astype(var.dtype), var.sharding)

        return jax.tree_util.tree_map_with_path(one, tree)

    state = state.replace(
        params=fill(state.params), frozen=fill(state.frozen), mutable=fill(state.mutable)
    )
    extra = sorted(set(flat) - used)
    if missing or bad or extra:
        raise CheckpointError(
            f"init_from {path} does not fit the model: missing {missing[:10]}, extra "
            f"{extra[:10]}, shape mismatches {bad[:10]}"
        )
    return state
