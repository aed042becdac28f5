"""Action latency of the jitted policy, patches (OpenVLA) vs oat, per action head and weight
format, against the memory floor.

    python -m bench.latency --llm=llama2-7b --vision=dinosiglip --batches=1,2,4,8,16,32,64
    python -m bench.latency --action_head=tokens,parallel --action_chunk=1,8 --quantize=none,int8

Times `Policy.apply` on random bf16 weights, inputs already on the device, median of
`--iters` calls after warm-up (the policy's decoding layout: q/k/v and gate/up fused, or
apart with `--fuse_projections=false`): ViT(s) + visual tokens + projector, then

- `tokens` (OpenVLA): prefill + 6 cached greedy decode steps (constrained to the 256 action
  ids) + de-tokenisation: one action per call;
- `parallel` / `l1` / `flow` (`models/action_heads.py`, OpenVLA-OFT's and pi0's): one forward
  pass over the prompt and K*7 action queries (K with `--action_positions=per_step`, l1 and
  flow only), then the LM head's argmax (or the L1 MLP, or the flow MLP's Euler steps): K
  actions per call, one row per `--action_chunk` K.

`--quantize=int8` (or `int8-gemv`, `w8a8`) runs the LLM's linears on int8 weights
(`models/quant.py`); its rows follow the bf16 rows of the same configuration, in the same
process, and carry `agree_bf16`: the fraction of action tokens equal to bf16's on the
same inputs (free-running decoding, so one flipped token also changes the later ones'
context; on random weights the logits are near-flat and flip easily), or for `l1` / `flow`
`mean_abs_diff_bf16` of their actions.

Masks and keypoints are given (the object model and detector are timed by their own
benchmark). The memory floor is the bytes one call must read over the device's measured
read bandwidth: the ViTs, projector and head once, and per LLM pass (the prefill, each decode
step) every block weight, the final norm and the 256 action-id columns of the LM head (the
embedding table is gathered, not read). `tokens` makes 7 passes, the chunked heads one.

A tokenizer's programs (one per variant and batch) are lowered in turn and compiled
together in `--parallel_compile` threads, then timed one by one. Rows carry the card, the
date and the command; `--out=*.jsonl` appends each row as it finishes (a killed run keeps
them), another suffix writes one JSON list at the end. Prints one table.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import datetime
import json
import os
import shlex
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from bench import common, trace_summary
from oat_jax import actions as A
from oat_jax import fileio, text
from oat_jax.models import action_heads as heads_lib
from oat_jax.models import quant
from oat_jax.models import vla as vla_lib
from oat_jax.observation import Observation
from oat_jax.policy import Policy

PROMPT = "pick up the red cube and place it in the tray"


def read_bandwidth(nbytes: int = 4 << 30, iters: int = 10) -> float:
    """Bytes per second the device reads in a reduction over `nbytes` of bf16 (how a
    memory-bound decode reads its weights): the fastest of `iters` calls, so the floor it
    gives is a lower bound. A median `a + 1` copy (read + write) measures 1.7-1.9 TB/s on an
    H100 whose batch-1 oat policy reads its 96 GB at 2.0 TB/s (spec: 3.35): a copy's
    "floor" would sit above the latency it is to bound."""
    x = jnp.ones((nbytes // 2,), jnp.bfloat16)
    f = jax.jit(lambda a: jnp.sum(a, dtype=jnp.float32))
    f(x).block_until_ready()
    best = float("inf")
    for _ in range(iters):
        t = time.perf_counter()
        f(x).block_until_ready()
        best = min(best, time.perf_counter() - t)
    return nbytes / best


def random_state(cfg: vla_lib.VLAConfig, seed: int = 0):
    """Random weights made on the device leaf by leaf: one tiny jitted fill per distinct
    (shape, dtype), so a 7B model costs seconds (a jitted init of the whole unrolled model
    compiles for minutes). N(0, 0.02) everywhere: fine for timing, not for outputs."""
    abstract = nnx.eval_shape(lambda: vla_lib.build_vla(cfg))
    state = nnx.state(abstract)
    fill = jax.jit(
        lambda k, shape, dtype: (0.02 * jax.random.normal(k, shape)).astype(dtype),
        static_argnums=(1, 2),
    )
    leaves, treedef = jax.tree.flatten(state)
    keys = jax.random.split(jax.random.key(seed), len(leaves))
    filled = [fill(k, tuple(x.shape), jnp.dtype(x.dtype)) for k, x in zip(keys, leaves)]
    return jax.tree.unflatten(treedef, filled)


def weight_bytes(state, prefix: str) -> int:
    """Bytes of the leaves under the top-level attribute `prefix` (e.g. 'llm')."""
    flat = nnx.to_flat_state(state)
    return sum(v[...].nbytes for p, v in flat if str(p[0]) == prefix)


def llm_pass_bytes(state, action_ids: int) -> int:
    """Bytes one LLM pass must read: every LLM leaf but the embedding table (gathered), the
    LM head only for its `action_ids` columns."""
    total = 0
    for p, v in nnx.to_flat_state(state):
        if str(p[0]) != "llm" or "embed_tokens" in map(str, p):
            continue
        nbytes = v[...].nbytes
        if "lm_head" in map(str, p):
            nbytes = nbytes * action_ids // v[...].shape[-1]
        total += nbytes
    return total


def floor_bytes(state, head: str, action_dim: int, action_ids: int) -> int:
    """Bytes a call must read at least (see the module docstring)."""
    other = sum(
        weight_bytes(state, p)
        for p in ("featurizer", "projector", "visual_tokenizer", "action_head")
    )
    passes = action_dim if head == "tokens" else 1
    return other + passes * llm_pass_bytes(state, action_ids)


@dataclasses.dataclass(frozen=True)
class Variant:
    """One timed configuration (besides tokenizer and batch)."""

    head: str = "tokens"
    chunk: int = 1
    quantize: str | None = None

    @property
    def name(self) -> str:
        q = f" {self.quantize}" if self.quantize else ""
        return f"{self.head} K={self.chunk}{q}"


def variants(heads: str, chunks: str, quantize: str) -> list[Variant]:
    """Every (head, chunk, quantize) the flags name; `tokens` takes K = 1 only, and each
    int8 variant follows its bf16 one (for `agree_bf16`)."""
    qs = [None if q in ("none", "") else q for q in quantize.split(",")]
    for q in qs:
        quant.check_quantize(q)
    out = []
    for head in heads.split(","):
        heads_lib.check_head(head, 1, False)
        ks = [1] if head == "tokens" else [int(k) for k in chunks.split(",")]
        for k in ks:
            heads_lib.check_head(head, k, False)
            out += [Variant(head, k, q) for q in qs]
    return out


def observation(cfg: vla_lib.VLAConfig, policy: Policy, b: int) -> Observation:
    """A batch of b random observations (fixed by b) with the prompt tokens."""
    rng = np.random.default_rng(b)
    h, w = cfg.featurizer.image_hw
    k = cfg.featurizer.grid[0] * cfg.featurizer.grid[1]
    ids, mask = policy.prompt_tokens([PROMPT] * b)
    return Observation(
        images=jnp.asarray(rng.integers(0, 256, (b, h, w, 3)), jnp.uint8),
        ids=jnp.asarray(ids),
        attn_mask=jnp.asarray(mask),
        object_masks=jnp.asarray(
            rng.dirichlet(np.ones(cfg.n_slots), (b, k)).transpose(0, 2, 1), jnp.float32
        ),
        gripper_kp=jnp.asarray(rng.uniform(0, w, (b, 2)), jnp.float32),
        gripper_valid=jnp.ones((b,), bool),
    )


@dataclasses.dataclass
class Prepared:
    """One (tokenizer, variant): its policy, inputs, row fields and programs per batch
    (`jax.stages.Lowered`, then `(compiled, seconds)`; an exception where one failed)."""

    name: str
    variant: Variant
    policy: Policy
    obs: dict
    base: dict
    programs: dict


def prepare(
    name: str,
    cfg: vla_lib.VLAConfig,
    tok: text.Tokenizer,
    batches,
    bw: float,
    variant: Variant,
    state,
    *,
    unroll_decode: bool = False,
    fuse_projections: bool = True,
    stamp: dict | None = None,
) -> Prepared:
    """The policy of `variant` on the bf16 weights `state`, its inputs and lowered programs
    (tracing stays on this thread: it is not thread-safe)."""
    model_abs = nnx.eval_shape(lambda: vla_lib.build_vla(cfg))
    model = nnx.merge(nnx.split(model_abs)[0], state)
    stats = A.compute_norm_stats(np.random.default_rng(0).normal(size=(100, cfg.action_dim)))
    # --scan_layers times the stacked layout itself (the policy would unstack it by default).
    policy = Policy(
        model,
        tok,
        stats,
        prompt_len=32,
        unroll_layers=not cfg.scan_layers,
        unroll_decode=unroll_decode,
        quantize=variant.quantize,
        fuse_projections=fuse_projections,
    )
    del model
    n_ids = tok.action_tokenizer.vocab_size - tok.action_tokenizer.first_id
    floor = floor_bytes(policy.state, variant.head, cfg.action_dim, n_ids) / bw
    base = dict(
        tokenizer=name,
        action_head=variant.head,
        chunk=variant.chunk,
        positions=cfg.action_positions,
        quantize=variant.quantize or "bf16",
        visual_tokens=model_abs.num_visual_tokens,
        decode=("unrolled" if unroll_decode else "scan") if variant.head == "tokens" else "-",
        fused=fuse_projections,
        floor_ms=1e3 * floor,
        read_tb_s=bw / 1e12,
        **(stamp or {}),
    )
    fn = jax.jit(policy.apply)
    obs = {b: observation(cfg, policy, b) for b in batches}
    programs = {}
    for b, o in obs.items():
        try:
            programs[b] = fn.lower(policy.state, o)
        except Exception as e:  # noqa: BLE001  (e.g. a sequence past max_positions)
            programs[b] = e
    return Prepared(name, variant, policy, obs, base, programs)


def compile_all(preps: list[Prepared], threads: int) -> None:
    """Compiles every lowered program of `preps` in `threads` threads, in place:
    `programs[batch]` becomes `(compiled or exception, seconds)`."""

    def one(lowered):
        t = time.perf_counter()
        return lowered.compile(), time.perf_counter() - t

    jobs = [(p, b) for p in preps for b, x in p.programs.items() if not isinstance(x, Exception)]
    with concurrent.futures.ThreadPoolExecutor(max(1, min(threads, len(jobs) or 1))) as pool:
        futures = [(p, b, pool.submit(one, p.programs[b])) for p, b in jobs]
        for p, b, f in futures:
            try:
                p.programs[b] = f.result()
            except Exception as e:  # noqa: BLE001  (an OOM or error row, the rest still run)
                p.programs[b] = e
    for p in preps:
        for b, x in p.programs.items():
            if isinstance(x, Exception):
                p.programs[b] = (x, 0.0)


def time_calls(call, iters: int) -> list[float]:
    """Seconds of `iters` calls after 3 warm-up calls, each synchronised."""
    for _ in range(3):
        jax.block_until_ready(call())
    ts = []
    for _ in range(iters):
        t = time.perf_counter()
        jax.block_until_ready(call())
        ts.append(time.perf_counter() - t)
    return ts


def run(
    prep: Prepared,
    iters: int,
    *,
    profile_calls: int = 0,
    profile_dir: str = "/tmp/oat_jax_trace",
    emit=None,
    outputs: dict | None = None,
    reference: dict | None = None,
) -> list[dict]:
    """Times each batch's compiled program: one row per batch, passed to `emit` as it
    lands. outputs: `{batch: actions}` is filled in; reference: another variant's
    `outputs`, against which each row gets `agree_bf16`."""
    name, variant, policy = prep.name, prep.variant, prep.policy
    rows = []
    for b, (exe, compile_s) in prep.programs.items():
        row = dict(prep.base, batch=b, compile_s=compile_s)
        obs = prep.obs[b]
        try:
            if isinstance(exe, Exception):
                raise exe
            ts = time_calls(lambda: exe(policy.state, obs), iters)
            ms = 1e3 * float(np.median(ts))
            acts = np.asarray(exe(policy.state, obs))
            if outputs is not None:
                outputs[b] = acts
            if reference is not None and b in reference and variant.head in ("l1", "flow"):
                # Continuous actions have no tokens: how far they moved.
                row["mean_abs_diff_bf16"] = float(np.abs(reference[b] - acts).mean())
            elif reference is not None and b in reference:
                row["agree_bf16"] = agreement(reference[b], acts)
                print(
                    f"[{name} {variant.name} b{b}] tokens equal to bf16's: "
                    f"{100 * row['agree_bf16']:.2f} %",
                    flush=True,
                )
            row.update(
                status="ok",
                ms=ms,
                ms_p90=1e3 * float(np.percentile(ts, 90)),
                actions_per_s=b * variant.chunk / ms * 1e3,
            )
            if profile_calls:  # where the device time of a call goes (bench/trace_summary.py)
                out = os.path.join(
                    profile_dir, f"latency_{name}_{variant.name}_b{b}".replace(" ", "_")
                )
                try:
                    row["profile"] = trace_summary.trace_calls(
                        lambda: exe(policy.state, obs), profile_calls, out
                    )
                    print(
                        f"[{name} {variant.name} b{b}] profile of {profile_calls} calls "
                        f"({out}):\n{trace_summary.table(row['profile'], profile_calls)}",
                        flush=True,
                    )
                except Exception as e:  # noqa: BLE001  (no CUPTI, say: the row keeps its timing)
                    row["profile"] = {"error": common.error_status(e)}
        except Exception as e:  # noqa: BLE001
            row["status"] = "OOM" if common.is_oom(e) else common.error_status(e)
        rows.append(row)
        if emit:
            emit(row)
        print(json.dumps(row), flush=True)
    return rows


def agreement(ref: np.ndarray, got: np.ndarray) -> float:
    """Fraction of equal action tokens between two policies' actions on the same inputs:
    equal tokens give equal bin centres, so equal actions up to float rounding."""
    return float(np.isclose(ref, got, rtol=1e-5, atol=1e-6).mean())


def plot(rows: list[dict], path: str, title: str = "") -> None:
    """The paper's appendix figure: ms per call and actions/s against batch, per tokenizer
    (and head), with each one's memory floor dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in rows if r.get("status", "ok") == "ok"]
    fig, (ax_ms, ax_rate) = plt.subplots(1, 2, figsize=(10, 4))
    key = lambda r: (
        r["tokenizer"],
        r.get("action_head", "tokens"),
        r.get("chunk", 1),
        r.get("quantize", "bf16"),
    )
    for i, k in enumerate(dict.fromkeys(key(r) for r in rows)):
        rs = sorted((r for r in rows if key(r) == k), key=lambda r: r["batch"])
        b = [r["batch"] for r in rs]
        color = f"C{i}"
        head = "" if k[1] == "tokens" and k[3] == "bf16" else f" {k[1]} K={k[2]} {k[3]}"
        label = f"{k[0]}{head} ({rs[0]['visual_tokens']} visual tokens)"
        ax_ms.plot(b, [r["ms"] for r in rs], "o-", color=color, label=label)
        ax_ms.axhline(rs[0]["floor_ms"], color=color, ls="--", lw=0.8)
        ax_rate.plot(b, [r["actions_per_s"] for r in rs], "o-", color=color, label=label)
    batches = sorted({r["batch"] for r in rows})
    for ax, ylabel in ((ax_ms, "ms per call (dashed: memory floor)"), (ax_rate, "actions / s")):
        ax.set_xscale("log", base=2)
        ax.set_xticks(batches, [str(b) for b in batches])
        ax.set_xlabel("batch")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    ax_ms.legend(fontsize=7)
    fig.suptitle(title or "action latency vs batch")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def table(rows: list[dict]) -> str:
    head = [
        "tokenizer",
        "head",
        "K",
        "weights",
        "batch",
        "ms",
        "p90 ms",
        "actions/s",
        "floor ms",
        "agree bf16",
        "fused",
        "status",
    ]
    return common.markdown_table(
        head,
        [
            [
                r["tokenizer"],
                r.get("action_head", "tokens")
                + ("/per_step" if r.get("positions") == "per_step" else ""),
                r.get("chunk", 1),
                r.get("quantize", "bf16"),
                r["batch"],
                common.fmt(r.get("ms"), ".2f"),
                common.fmt(r.get("ms_p90"), ".2f"),
                common.fmt(r.get("actions_per_s"), ".1f"),
                common.fmt(r.get("floor_ms"), ".2f"),
                common.fmt(r.get("agree_bf16"), ".4f"),
                {True: "yes", False: "no"}.get(r.get("fused"), "-"),
                r.get("status", "ok"),
            ]
            for r in rows
        ],
    )


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    p.add_argument("--llm", default="llama2-7b")
    p.add_argument("--vision", default="dinosiglip")
    p.add_argument("--image_size", type=int, default=224)
    p.add_argument("--tokenizers", default="patches,oat")
    p.add_argument("--batches", default="1,2,4,8,16,32,64")
    p.add_argument("--iters", type=int, default=20)
    p.add_argument(
        "--action_head",
        default="tokens",
        help="comma list of tokens (7 greedy decode steps), parallel, l1, flow "
        "(one forward pass over K*7 action queries)",
    )
    p.add_argument(
        "--action_chunk",
        default="8",
        help="comma list of K for the chunked heads (tokens is always K=1)",
    )
    p.add_argument(
        "--action_positions",
        default="per_dim",
        choices=heads_lib.ACTION_POSITIONS,
        help=f"the {' / '.join(heads_lib.PER_STEP_HEADS)} heads' query positions: K*7 "
        "(per_dim, OFT's) or K (per_step); the other heads keep per_dim",
    )
    p.add_argument(
        "--quantize",
        default="none",
        help="comma list of none, int8 (LLM linears on int8 weights; each int8 row after "
        "its bf16 row, with their token agreement)",
    )
    p.add_argument(
        "--fuse_projections",
        default="true",
        choices=["true", "false"],
        help="the policy's decoding layout: q/k/v and gate/up as one matmul each (true, "
        "the default) or apart (false: the A/B)",
    )
    p.add_argument(
        "--scan_layers",
        action="store_true",
        help="run the stacked (lax.scan) layout: 2.3x slower per action on an "
        "H100, 5x faster to compile",
    )
    p.add_argument(
        "--unroll_decode",
        action="store_true",
        help="the 6 decode steps unrolled instead of "
        "one lax.scan body (the policy's default: ~2x faster to compile)",
    )
    p.add_argument(
        "--profile_calls",
        type=int,
        default=0,
        help="trace this many more calls per batch; the row's 'profile' says where "
        "the device time went (bench/trace_summary.py)",
    )
    p.add_argument("--profile_dir", default="/tmp/oat_jax_trace")
    p.add_argument(
        "--parallel_compile",
        type=int,
        default=4,
        help="threads compiling a tokenizer's programs (every variant and batch)",
    )
    p.add_argument("--out", default="", help="*.jsonl: a row per line as it lands; else JSON")
    p.add_argument("--plot", default="", help="PNG of ms and actions/s against batch")
    return p.parse_args(argv)


def main(argv=None) -> list[dict]:
    a = parse_args(argv)
    plan = variants(a.action_head, a.action_chunk, a.quantize)
    batches = [int(b) for b in a.batches.split(",")]
    print("devices:", jax.devices(), flush=True)
    stamp = dict(
        card=jax.devices()[0].device_kind,
        date=datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        command=shlex.join(
            ["python", "-m", "bench.latency", *(sys.argv[1:] if argv is None else argv)]
        ),
    )
    tok = text.Tokenizer.train_local([PROMPT])
    bw = read_bandwidth() if jax.default_backend() == "gpu" else 20e9
    print(f"read bandwidth {bw / 1e12:.2f} TB/s", flush=True)
    jsonl = a.out.endswith(".jsonl")
    emit = (lambda row: common.append_row(a.out, row)) if jsonl else None
    from oat_jax.models.llama import llama_config

    vocab = max(llama_config(a.llm).vocab_size, tok.padded_vocab_size)
    rows = []
    for name in a.tokenizers.split(","):
        # Every program of this tokenizer is compiled at once; the weights of its (head, K)
        # configurations are held together meanwhile, the int8 variants' beside theirs.
        preps = []
        for head, chunk in dict.fromkeys((v.head, v.chunk) for v in plan):
            cfg = vla_lib.VLAConfig(
                vision=a.vision,
                image_size=a.image_size,
                llm=a.llm,
                vocab_size=vocab,
                visual_tokenizer=name,
                dtype="bfloat16",
                param_dtype="bfloat16",
                scan_layers=a.scan_layers,
                action_head=head,
                action_chunk=chunk,
                action_positions=(
                    a.action_positions if head in heads_lib.PER_STEP_HEADS else "per_dim"
                ),
            )
            t0 = time.perf_counter()
            state = random_state(cfg)
            jax.block_until_ready(state)
            print(
                f"{name} {head} K={chunk}: random weights in {time.perf_counter() - t0:.1f}s",
                flush=True,
            )
            for v in (v for v in plan if (v.head, v.chunk) == (head, chunk)):
                preps.append(
                    prepare(
                        name,
                        cfg,
                        tok,
                        batches,
                        bw,
                        v,
                        state,
                        unroll_decode=a.unroll_decode,
                        fuse_projections=a.fuse_projections == "true",
                        stamp=stamp,
                    )
                )
            del state
        t0 = time.perf_counter()
        compile_all(preps, a.parallel_compile)
        print(
            f"{name}: {sum(len(p.programs) for p in preps)} programs compiled in "
            f"{time.perf_counter() - t0:.1f}s",
            flush=True,
        )
        bf16: dict = {}  # {(head, K): the bf16 variant's actions}, the int8 rows' reference
        for p in preps:
            key = (p.variant.head, p.variant.chunk)
            rows += run(
                p,
                a.iters,
                profile_calls=a.profile_calls,
                profile_dir=a.profile_dir,
                emit=emit,
                outputs=bf16.setdefault(key, {}) if p.variant.quantize is None else None,
                reference=bf16.get(key) if p.variant.quantize else None,
            )
        del preps, bf16
    print("\n" + table(rows), flush=True)
    if a.out and not jsonl:
        fileio.write_json(a.out, rows, indent=1)
    if a.plot:
        layout = "stacked" if a.scan_layers else "per-layer"
        plot(rows, a.plot, f"{a.llm} + {a.vision}, {layout}, {jax.devices()[0].device_kind}")
    return rows


if __name__ == "__main__":
    main()
