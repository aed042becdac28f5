"""Analytic model FLOPs of a training step, for MFU.

Forward FLOPs of a component = 2 x (matmul parameters) x (tokens it processes) + attention
(`4 * layers * T^2 * width`: QK^T and AV, counted without the causal half, as PaLM's MFU).
Embedding lookups, norms and elementwise ops are not counted.

Training FLOPs = forward x (2 + trainable share): the backward pass costs one forward for the
activation gradients and one more, scaled by the share of the component's parameters that
train, for the weight gradients (full FT: the classic 3x forward = 6 N T; LoRA: ~2x).
Components before any trainable one need no activation gradients (1x forward).

MFU = training FLOPs per step / step time / (devices x peak FLOP/s of one device).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import jax
import numpy as np

from oat_jax.checkpoint import keypath_str
from oat_jax.models.layout import STACKED, stacked_prefix_len


@dataclasses.dataclass(frozen=True)
class Component:
    """One stage of the forward pass, in execution order.

    prefix: parameter path prefix ('llm', 'featurizer', ...).
    tokens: rows each matmul of the component processes per sample.
    attn: (layers, tokens, width) for the attention term, or None.
    """

    prefix: str
    tokens: int
    attn: tuple[int, int, int] | None = None
    exclude: tuple[str, ...] = ()  # path prefixes of parameters never run (unused blocks)

    def owns(self, path: str) -> bool:
        inside = lambda pre: path == pre or path.startswith(pre + "/")
        return inside(self.prefix) and not any(inside(e) for e in self.exclude)


TABLES = ("embed_tokens", "pos_embed", "cls_token", "reg_token")


def unrolled_shapes(state, stacked: Sequence[str] = STACKED) -> dict[str, jax.ShapeDtypeStruct]:
    """`{path: ShapeDtypeStruct}` of a state in the unrolled (loop) layout.

    The FLOP rules read matmul weights by rank (>= 2) and unused ViT blocks by their path
    index (`.../blocks/<j>`), i.e. the loop layout. Under `scan_layers` a stacked leaf
    `(layers, ...)` would count its norms and biases as matmuls and its unused last block as
    run; splitting it into per-layer entries `<container>/<i>/<rest>` keeps the rules exact.
    """
    out = {}
    for p, x in jax.tree_util.tree_flatten_with_path(state)[0]:
        if not hasattr(x, "shape"):
            continue
        path = keypath_str(p)
        parts = path.split("/")
        n = stacked_prefix_len(parts, stacked)
        if n is None:
            out[path] = jax.ShapeDtypeStruct(x.shape, x.dtype)
            continue
        pre, rest = "/".join(parts[:n]), "/".join(parts[n:])
        for i in range(x.shape[0]):
            out[f"{pre}/{i}/{rest}"] = jax.ShapeDtypeStruct(x.shape[1:], x.dtype)
    return out


def matmul_params(state, skip: Sequence[str] = TABLES, scan: bool = False) -> dict[str, int]:
    """{path: size} of the parameters used as matmul weights (rank >= 2, not lookup
    tables), paths as `checkpoint.keypath_str` writes them, in the unrolled layout
    (`scan`: the state stacks its layers, see `unrolled_shapes`)."""
    leaves = (
        unrolled_shapes(state).items()
        if scan
        else ((keypath_str(p), x) for p, x in jax.tree_util.tree_flatten_with_path(state)[0])
    )
    return {
        s: int(np.prod(x.shape))
        for s, x in leaves
        if getattr(x, "ndim", 0) >= 2 and not set(s.split("/")) & set(skip)
    }


def train_flops_per_sample(
    components: Sequence[Component],
    all_params: Mapping[str, int],
    trainable: Mapping[str, int],
    overrides: Mapping[str, int] | None = None,
) -> float:
    """Training FLOPs of one sample.

    all_params / trainable: `matmul_params` of the whole model / of the trained state
      (paths may carry a trailing '/value').
    overrides: {path prefix: tokens} for parameters that see a different number of rows than
      their component (e.g. the LM head, applied only at the predicted positions).
    """
    overrides = dict(overrides or {})
    total = 0.0
    upstream_trains = False
    for c in components:

        def tokens_of(path):
            for pre, t in overrides.items():
                if path.startswith(pre):
                    return t
            return c.tokens

        paths = [p for p in all_params if c.owns(p)]
        fwd = sum(2.0 * all_params[p] * tokens_of(p) for p in paths)
        if c.attn is not None:
            layers, t, width = c.attn
            fwd += 4.0 * layers * t * t * width
        n_all = sum(all_params[p] for p in paths)
        n_tr = sum(v for p, v in trainable.items() if c.owns(p))
        share = n_tr / n_all if n_all else 0.0
        upstream_trains = upstream_trains or share > 0
        total += fwd * ((2.0 + share) if upstream_trains else 1.0)
    return total


def featurizer_components(fc, prefix: str) -> tuple[list[Component], dict[str, int]]:
    """Components of a (fused) ViT featurizer under `prefix` and its overrides: each ViT's
    patch embedding sees the patches only (not the prefix tokens)."""
    comps, over = [], {}
    for i, v in enumerate(fc.vits):
        t = v.grid[0] * v.grid[1] + v.num_prefix_tokens
        # The featurizer stops at `layer`: later blocks and the final norm never run.
        depth = v.depth + fc.layer + 1 if fc.layer < 0 else fc.layer + 1
        pre = f"{prefix}/vits/{i}"
        unused = tuple(f"{pre}/blocks/{j}" for j in range(depth, v.depth))
        comps.append(Component(pre, t, (depth, t, v.width), exclude=unused))
        over[f"{pre}/patch_embed"] = v.grid[0] * v.grid[1]
    return comps, over


def vla_components(
    vla_cfg, text_len: int, num_visual_tokens: int
) -> tuple[list[Component], dict[str, int]]:
    """Components of `oat_jax.models.vla.VLA` and its overrides (patch embeddings, the LM
    head at the A + 1 predicted positions). A chunked head (`action_heads`) adds its
    query positions (K*A, or K with 'per_step'; + the proprio token) to the LLM's sequence;
    the LM head then runs at the K*A positions ('parallel') or not at all ('l1', whose MLP
    sees K rows).

    num_visual_tokens: V, the wrist camera's tokens included (`VLA.num_visual_tokens`). With
    `wrist_tokens` the featurizer runs a second time per sample (its components appear
    twice: the same weights, twice the FLOPs); the visual tokenizer sees only the main
    image's V - V_wrist tokens, the projector all V."""
    comps, over = featurizer_components(vla_cfg.featurizer, "featurizer")
    n_wrist = getattr(vla_cfg, "num_wrist_tokens", 0)
    if n_wrist:
        comps = comps + comps
    lc = vla_cfg.llm_config
    chunked = vla_cfg.action_head != "tokens"
    n_act = vla_cfg.num_action_positions
    seq = text_len + num_visual_tokens + (n_act + int(vla_cfg.proprio) if chunked else 0)
    comps += [
        Component("visual_tokenizer", num_visual_tokens - n_wrist),
        Component("projector", num_visual_tokens),
        Component("llm", seq, (lc.num_layers, seq, lc.hidden_size)),
    ]
    over["llm/lm_head"] = vla_cfg.action_dim + 1
    if chunked:
        over["llm/lm_head"] = n_act if vla_cfg.action_head == "parallel" else 0
        comps.append(Component("action_head", vla_cfg.action_chunk))
        over["action_head/proprio"] = 1
    return comps, over
