"""Llama-2-style decoder in Flax NNX, with a static-shape KV cache.

The model consumes *embeddings* `(B, L, D)` rather than ids, because the VLA splices visual
tokens into the embedding sequence; `embed(ids)` gives the text embeddings. Numerics follow
HF `LlamaForCausalLM`: RMSNorm in float32, rotate-half RoPE, GQA, SwiGLU, untied or tied
head. Module and parameter names mirror HF's (`embed_tokens`, `layers`, `self_attn.q_proj`,
`mlp.gate_proj`, `input_layernorm`, ...), so the converter's key table reads one-to-one and
LoRA targets use peft's names.

Layouts:
  positions `(B, L) int32`: RoPE positions. Left-padded rows use `positions_from_mask`
    (`cumsum(mask) - 1`), which makes padding invisible to every real token.
  attn_mask `(B, L) bool`: True at real tokens. `None` means all real; then attention is
    plain causal (`is_causal=True`, no mask tensor: the cuDNN kernel's fast causal mode).
    Right-padded training rows may also pass `None`: causality already keeps real tokens
    from seeing trailing pads, and their logits are identical.
  KV cache: `k`, `v` `(num_layers, B, S, Hkv, hd)`, `valid (B, S) bool` (slot holds a real
    token) and one write index shared by the batch: every row writes the same slots, left
    padding is expressed through `valid` and `positions`.

Attention is `jax.nn.dot_product_attention`, which groups query heads over kv heads itself
(GQA without repeating k/v). In jax 0.10.2 `implementation=None` always takes the XLA path;
set `attention_impl='cudnn'` on GPU for cuDNN flash attention.

`scan_layers=True` stacks the blocks on a leading layer axis (`nnx.vmap` at construction,
`jax.lax.scan` over the split block state in the forward and in cached decoding); parameter
leaves then have shape `(num_layers, ...)`. `remat` wraps each block in `jax.checkpoint`
('full': save nothing; 'dots': save matmul outputs without batch dims, i.e. the projections).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from oat_jax.models import quant, variants

REMAT_POLICIES = {
    "none": None,
    "full": jax.checkpoint_policies.nothing_saveable,
    "dots": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
}
ATTENTION_IMPLS = (None, "xla", "cudnn")
_INIT = nnx.initializers.normal(0.02)  # HF LlamaPreTrainedModel's initializer_range


@dataclasses.dataclass(frozen=True)
class LlamaConfig:
    """Architecture and execution options. `dtype` computes, `param_dtype` stores."""

    vocab_size: int
    hidden_size: int
    num_layers: int
    num_heads: int
    num_kv_heads: int
    intermediate_size: int
    head_dim: int | None = None  # None: hidden_size // num_heads
    rope_theta: float = 10000.0
    rms_norm_eps: float = 1e-5
    max_positions: int = 2048
    tie_embeddings: bool = False
    dtype: Any = "bfloat16"
    param_dtype: Any = "float32"
    scan_layers: bool = False
    remat: str = "none"
    attention_impl: str | None = None  # dot_product_attention `implementation`; None = XLA

    def __post_init__(self):
        if self.num_heads % self.num_kv_heads:
            raise ValueError(
                f"num_heads {self.num_heads} is not a multiple of num_kv_heads {self.num_kv_heads}"
            )
        if self.head_dim is None and self.hidden_size % self.num_heads:
            raise ValueError(
                f"hidden_size {self.hidden_size} is not divisible by num_heads "
                f"{self.num_heads}; set head_dim"
            )
        if self.remat not in REMAT_POLICIES:
            raise ValueError(f"remat {self.remat!r} not in {sorted(REMAT_POLICIES)}")
        if self.attention_impl not in ATTENTION_IMPLS:
            raise ValueError(f"attention_impl {self.attention_impl!r} not in {ATTENTION_IMPLS}")
        if self.hd % 2:
            raise ValueError(f"head_dim {self.hd} must be even for RoPE")

    @property
    def hd(self) -> int:
        return self.head_dim or self.hidden_size // self.num_heads

    @property
    def compute_dtype(self) -> jnp.dtype:
        return jnp.dtype(self.dtype)

    @property
    def params_dtype(self) -> jnp.dtype:
        return jnp.dtype(self.param_dtype)


# llama-mini below: the CPU-scale LLM, which its size variant changes.
_MINI = LlamaConfig(
    vocab_size=32064,
    hidden_size=128,
    num_layers=4,
    num_heads=4,
    num_kv_heads=4,
    intermediate_size=384,
    max_positions=512,
)

VARIANTS: dict[str, LlamaConfig] = {
    # Llama-2-7B as OpenVLA uses it: vocab 32000 padded to a multiple of 64 (32064).
    # Llama-2-7b-hf has rms_norm_eps 1e-5; max_positions is OpenVLA's llm_max_length.
    "llama2-7b": LlamaConfig(
        vocab_size=32064,
        hidden_size=4096,
        num_layers=32,
        num_heads=32,
        num_kv_heads=32,
        intermediate_size=11008,
    ),
    # TinyLlama-1.1B's shapes exactly, so its HF checkpoint converts as is.
    "llama-1b": LlamaConfig(
        vocab_size=32000,
        hidden_size=2048,
        num_layers=22,
        num_heads=32,
        num_kv_heads=4,
        intermediate_size=5632,
    ),
    # Simulator experiments; set vocab_size to the tokenizer's.
    "llama-small": LlamaConfig(
        vocab_size=32064,
        hidden_size=512,
        num_layers=8,
        num_heads=8,
        num_kv_heads=8,
        intermediate_size=1408,
        max_positions=1024,
    ),
    # GPU claims experiment (configs/sim_256.py): ~85M parameters beside vit-ti8's 5.5M, the
    # LLM dominating the step as Llama-2-7B does beside OpenVLA's ViTs.
    "llama-base": LlamaConfig(
        vocab_size=32064,
        hidden_size=768,
        num_layers=12,
        num_heads=12,
        num_kv_heads=12,
        intermediate_size=2048,
        max_positions=1024,
    ),
    # CPU-scale claims experiment: the LLM dominates the step, as Llama-2-7B does in OpenVLA.
    "llama-mini": _MINI,
    # The model-size factor at CPU scale: llama-mini twice as wide.
    "llama-mini-wide": dataclasses.replace(_MINI, hidden_size=256, intermediate_size=768),
    "llama-tiny-test": LlamaConfig(
        vocab_size=256,
        hidden_size=32,
        num_layers=2,
        num_heads=4,
        num_kv_heads=2,
        intermediate_size=64,
        max_positions=128,
        dtype="float32",
    ),
}


def llama_config(name: str, **overrides) -> LlamaConfig:
    """`VARIANTS[name]` with fields replaced by `overrides` (e.g. `scan_layers=True`)."""
    return variants.variant(VARIANTS, name, "Llama", **overrides)


def positions_from_mask(attn_mask: jax.Array) -> jax.Array:
    """`(B, L) bool -> (B, L) int32` RoPE positions `cumsum(mask) - 1`, pads clipped to 0."""
    return jnp.maximum(jnp.cumsum(attn_mask.astype(jnp.int32), axis=-1) - 1, 0)


# ---------------------------------------------------------------------------------------
# Pure ops


def rope_cos_sin(positions: jax.Array, head_dim: int, theta: float) -> tuple[jax.Array, jax.Array]:
    """`(B, L) int -> cos, sin (B, L, head_dim) float32`, HF rotate-half layout.

    Frequencies `theta^(-2i/hd)` for i < hd/2, repeated across both halves.
    """
    inv_freq = 1.0 / (theta ** (np.arange(0, head_dim, 2, dtype=np.float64) / head_dim))
    angles = positions.astype(jnp.float32)[..., None] * jnp.asarray(inv_freq, jnp.float32)
    angles = jnp.concatenate([angles, angles], axis=-1)
    return jnp.cos(angles), jnp.sin(angles)


def apply_rope(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """Rotates `x (B, L, N, hd)` by `cos, sin (B, L, hd)`: `x cos + rotate_half(x) sin`."""
    x32 = x.astype(jnp.float32)
    x1, x2 = jnp.split(x32, 2, axis=-1)
    rotated = jnp.concatenate([-x2, x1], axis=-1)
    out = x32 * cos[:, :, None, :] + rotated * sin[:, :, None, :]
    return out.astype(x.dtype)


def _attention_mask(key_valid: jax.Array, query_slot: jax.Array) -> jax.Array:
    """Boolean `(B, 1, T, S)`: key slot s is visible to a query at slot q iff s <= q and s is
    valid. A query always sees itself, so pad queries get a finite (unused) output."""
    s = jnp.arange(key_valid.shape[-1])
    causal = s[None, None, :] <= query_slot[:, :, None]  # (B, T, S)
    own = s[None, None, :] == query_slot[:, :, None]
    return ((causal & key_valid[:, None, :]) | own)[:, None]


# ---------------------------------------------------------------------------------------
# Modules


class RMSNorm(nnx.Module):
    """`x / rms(x) * scale`, computed in float32 like HF's LlamaRMSNorm."""

    def __init__(self, dim: int, eps: float, *, dtype, param_dtype):
        self.scale = nnx.Param(jnp.ones((dim,), param_dtype))
        self.eps = eps
        self.dtype = dtype

    def __call__(self, x: jax.Array) -> jax.Array:
        x32 = x.astype(jnp.float32)
        x32 = x32 * jax.lax.rsqrt(jnp.mean(x32 * x32, axis=-1, keepdims=True) + self.eps)
        return (x32 * self.scale[...].astype(jnp.float32)).astype(self.dtype)


def _linear(cfg: LlamaConfig, din: int, dout: int, rngs: nnx.Rngs) -> nnx.Linear:
    return nnx.Linear(
        din,
        dout,
        use_bias=False,
        dtype=cfg.compute_dtype,
        param_dtype=cfg.params_dtype,
        kernel_init=_INIT,
        rngs=rngs,
    )


class Attention(nnx.Module):
    """GQA self-attention with RoPE; optional static-shape KV cache."""

    def __init__(self, cfg: LlamaConfig, *, rngs: nnx.Rngs):
        d, hd = cfg.hidden_size, cfg.hd
        self.q_proj = _linear(cfg, d, cfg.num_heads * hd, rngs)
        self.k_proj = _linear(cfg, d, cfg.num_kv_heads * hd, rngs)
        self.v_proj = _linear(cfg, d, cfg.num_kv_heads * hd, rngs)
        self.o_proj = _linear(cfg, cfg.num_heads * hd, d, rngs)
        self.num_heads, self.num_kv_heads, self.head_dim = cfg.num_heads, cfg.num_kv_heads, hd
        self.impl = cfg.attention_impl

    def __call__(self, x, cos, sin, mask, kv=None):
        """x `(B, T, D)`; cos/sin `(B, T, hd)`; mask `(B, 1, T, S)` bool or None (causal).

        kv: None, or `(k_cache, v_cache, layer, index)` with caches `(N, B, S, Hkv, hd)` of
        every layer; this layer's new keys and values are written at `[layer, :, index:
        index + T]` and its attention spans `cache[layer]`. Writing into the stacked cache
        touches T slots; updating a `cache[layer]` copy and storing it back would rewrite the
        layer's whole cache at every step (at batch 64 a patches decode step would write
        more cache than it reads weights).
        Returns `(out (B, T, D), (k_cache, v_cache) or None)`.
        """
        b, t, _ = x.shape
        if hasattr(self, "qkv_proj"):  # `fuse_projections`: one matmul, split after
            nq, nkv = self.num_heads * self.head_dim, self.num_kv_heads * self.head_dim
            q, k, v = jnp.split(self.qkv_proj(x), [nq, nq + nkv], axis=-1)
        else:
            q, k, v = self.q_proj(x), self.k_proj(x), self.v_proj(x)
        q = q.reshape(b, t, self.num_heads, self.head_dim)
        k = k.reshape(b, t, self.num_kv_heads, self.head_dim)
        v = v.reshape(b, t, self.num_kv_heads, self.head_dim)
        q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        new_kv = None
        if kv is not None:
            k_cache, v_cache, layer, index = kv
            zero = jnp.zeros((), jnp.int32)
            at = (jnp.asarray(layer, jnp.int32), zero, jnp.asarray(index, jnp.int32), zero, zero)
            put = lambda cache, new: jax.lax.dynamic_update_slice(
                cache, new[None].astype(cache.dtype), at
            )
            k_cache, v_cache = put(k_cache, k), put(v_cache, v)
            k, v = k_cache[layer].astype(q.dtype), v_cache[layer].astype(q.dtype)
            new_kv = (k_cache, v_cache)
        # dot_product_attention groups the q heads over the kv heads itself (no repeat).
        # One query per row (a decode step) is a small matrix-vector product: XLA's path,
        # rather than a flash kernel built for long query blocks.
        impl = None if (kv is not None and t == 1) else self.impl
        out = jax.nn.dot_product_attention(
            q, k, v, mask=mask, is_causal=mask is None, implementation=impl
        )
        return self.o_proj(out.reshape(b, t, self.num_heads * self.head_dim)), new_kv


class MLP(nnx.Module):
    """SwiGLU: `down(silu(gate(x)) * up(x))`."""

    def __init__(self, cfg: LlamaConfig, *, rngs: nnx.Rngs):
        self.gate_proj = _linear(cfg, cfg.hidden_size, cfg.intermediate_size, rngs)
        self.up_proj = _linear(cfg, cfg.hidden_size, cfg.intermediate_size, rngs)
        self.down_proj = _linear(cfg, cfg.intermediate_size, cfg.hidden_size, rngs)

    def __call__(self, x: jax.Array) -> jax.Array:
        if hasattr(self, "gate_up_proj"):  # `fuse_projections`
            gate, up = jnp.split(self.gate_up_proj(x), 2, axis=-1)
            return self.down_proj(jax.nn.silu(gate) * up)
        return self.down_proj(jax.nn.silu(self.gate_proj(x)) * self.up_proj(x))


class Block(nnx.Module):
    """Pre-norm decoder block: x + attn(norm(x)), then x + mlp(norm(x))."""

    def __init__(self, cfg: LlamaConfig, *, rngs: nnx.Rngs):
        norm = functools.partial(
            RMSNorm,
            cfg.hidden_size,
            cfg.rms_norm_eps,
            dtype=cfg.compute_dtype,
            param_dtype=cfg.params_dtype,
        )
        self.input_layernorm = norm()
        self.self_attn = Attention(cfg, rngs=rngs)
        self.post_attention_layernorm = norm()
        self.mlp = MLP(cfg, rngs=rngs)

    def __call__(self, x, cos, sin, mask, kv=None):
        h, new_kv = self.self_attn(self.input_layernorm(x), cos, sin, mask, kv)
        x = x + h
        x = x + self.mlp(self.post_attention_layernorm(x))
        return x, new_kv


def _apply_block(graphdef: nnx.GraphDef, state: nnx.State, x, cos, sin, mask, kv):
    """One block as a pure function of its state (stateless: nothing to write back)."""
    return nnx.merge(graphdef, state)(x, cos, sin, mask, kv)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class KVCache:
    """Static-shape decoding state (a pytree).

    k, v: `(num_layers, B, S, Hkv, hd)`; valid: `(B, S) bool`, slot holds a real token;
    index: `() int32`, the next slot to write (shared by all rows).
    """

    k: jax.Array
    v: jax.Array
    valid: jax.Array
    index: jax.Array

    @property
    def max_len(self) -> int:
        return self.k.shape[2]


class Llama(nnx.Module):
    """Llama decoder over input embeddings. See the module docstring for layouts."""

    def __init__(self, cfg: LlamaConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.embed_tokens = nnx.Embed(
            cfg.vocab_size,
            cfg.hidden_size,
            dtype=cfg.compute_dtype,
            param_dtype=cfg.params_dtype,
            embedding_init=_INIT,
            rngs=rngs,
        )
        if cfg.scan_layers:

            @nnx.split_rngs(splits=cfg.num_layers)
            @nnx.vmap(in_axes=(0,), out_axes=0)
            def stacked(r: nnx.Rngs) -> Block:
                return Block(cfg, rngs=r)

            self.layers = stacked(rngs)
        else:
            self.layers = nnx.List([Block(cfg, rngs=rngs) for _ in range(cfg.num_layers)])
        self.norm = RMSNorm(
            cfg.hidden_size, cfg.rms_norm_eps, dtype=cfg.compute_dtype, param_dtype=cfg.params_dtype
        )
        if not cfg.tie_embeddings:
            # float32 logits from compute-dtype operands (the loss wants full precision).
            self.lm_head = nnx.Linear(
                cfg.hidden_size,
                cfg.vocab_size,
                use_bias=False,
                dtype=cfg.compute_dtype,
                param_dtype=cfg.params_dtype,
                preferred_element_type=jnp.float32,
                kernel_init=_INIT,
                rngs=rngs,
            )

    # -- public API -------------------------------------------------------------------

    def embed(self, ids: jax.Array) -> jax.Array:
        """`(B, L) int32 -> (B, L, D)` in the compute dtype."""
        return self.embed_tokens(ids)

    def logits(self, hidden: jax.Array, vocab: tuple[int, int] | None = None) -> jax.Array:
        """Final-normed hidden `(..., D)` -> `(..., V) float32` (apply where needed only).

        vocab: `(lo, hi)` gives the logits of ids `[lo, hi)` only, `(..., hi - lo)`, from
          those rows of the head alone: a decode step constrained to the 256 action ids
          reads 2 MB of a 7B's 263 MB head.
        """
        lo, hi = vocab if vocab is not None else (0, self.cfg.vocab_size)
        if not 0 <= lo < hi <= self.cfg.vocab_size:
            raise ValueError(f"vocab range {vocab} is not within [0, {self.cfg.vocab_size})")
        if self.cfg.tie_embeddings:
            table = self.embed_tokens.embedding[lo:hi].astype(self.cfg.compute_dtype)
            return jnp.einsum(
                "...d,vd->...v",
                hidden.astype(table.dtype),
                table,
                preferred_element_type=jnp.float32,
            )
        if vocab is None:
            return self.lm_head(hidden).astype(jnp.float32)
        return quant.linear_columns(self.lm_head, hidden, lo, hi).astype(jnp.float32)

    def __call__(
        self,
        embeds: jax.Array,
        positions: jax.Array | None = None,
        attn_mask: jax.Array | None = None,
        *,
        mask: jax.Array | None = None,
        return_hidden: bool = False,
    ) -> jax.Array:
        """Uncached forward.

        Args:
          embeds: `(B, L, D)` input embeddings.
          positions: `(B, L) int32` RoPE positions; None means `arange(L)`.
          attn_mask: `(B, L) bool` real tokens, or None (all real: plain causal attention).
          mask: `(B, 1, L, L) bool` full attention mask (query, key) instead of the causal
            one built from `attn_mask` (e.g. `action_heads.action_block_mask`: a
            bidirectional block after a causal prefix); excludes `attn_mask`.
          return_hidden: return final-normed hidden `(B, L, D)` instead of logits.

        Returns:
          logits `(B, L, V) float32`, or hidden states in the compute dtype.
        """
        b, l, _ = self._check_embeds(embeds)
        if positions is None:
            positions = jnp.broadcast_to(jnp.arange(l, dtype=jnp.int32), (b, l))
        self._check(positions, (b, l), "positions")
        if mask is not None:
            if attn_mask is not None:
                raise ValueError("pass attn_mask (causal + padding) or mask (full), not both")
            self._check(mask, (b, 1, l, l), "mask")
            mask = mask.astype(bool)
        elif attn_mask is not None:
            self._check(attn_mask, (b, l), "attn_mask")
            slots = jnp.broadcast_to(jnp.arange(l), (b, l))
            mask = _attention_mask(attn_mask.astype(bool), slots)
        cos, sin = rope_cos_sin(positions, self.cfg.hd, self.cfg.rope_theta)
        x = embeds.astype(self.cfg.compute_dtype)
        x, _ = self._blocks(x, cos, sin, mask, None)
        hidden = self.norm(x)
        return hidden if return_hidden else self.logits(hidden)

    def init_cache(self, batch: int, max_len: int, dtype: Any = None) -> KVCache:
        """Empty cache for `batch` rows of up to `max_len` tokens (default compute dtype)."""
        if max_len > self.cfg.max_positions:
            raise ValueError(
                f"cache max_len {max_len} exceeds max_positions {self.cfg.max_positions}"
            )
        c = self.cfg
        shape = (c.num_layers, batch, max_len, c.num_kv_heads, c.hd)
        dtype = jnp.dtype(dtype or c.compute_dtype)
        return KVCache(
            k=jnp.zeros(shape, dtype),
            v=jnp.zeros(shape, dtype),
            valid=jnp.zeros((batch, max_len), bool),
            index=jnp.zeros((), jnp.int32),
        )

    def prefill(
        self,
        embeds: jax.Array,
        positions: jax.Array,
        attn_mask: jax.Array,
        cache: KVCache,
        *,
        return_hidden: bool = False,
    ) -> tuple[jax.Array, KVCache]:
        """Runs a (left-padded) prompt `(B, T, D)` into the cache from its write index.

        Returns `(logits (B, T, V) float32, cache)` with `cache.index` advanced by T; with
        `return_hidden`, the final-normed hidden `(B, T, D)` instead of logits (the caller
        applies `logits` where and over the ids it needs).
        """
        b, t, _ = self._check_embeds(embeds)
        self._check(positions, (b, t), "positions")
        self._check(attn_mask, (b, t), "attn_mask")
        return self._cached(embeds, positions, attn_mask.astype(bool), cache, return_hidden)

    def decode_step(
        self,
        embeds: jax.Array,
        positions: jax.Array,
        cache: KVCache,
        *,
        return_hidden: bool = False,
    ) -> tuple[jax.Array, KVCache]:
        """One new (real) token per row: embeds `(B, 1, D)`, positions `(B, 1)`.

        Returns `(logits (B, 1, V) float32, cache)`, or hidden `(B, 1, D)` (see `prefill`).
        """
        b, t, _ = self._check_embeds(embeds)
        if t != 1:
            raise ValueError(f"decode_step takes one token per row; embeds {embeds.shape}")
        self._check(positions, (b, 1), "positions")
        return self._cached(embeds, positions, jnp.ones((b, 1), bool), cache, return_hidden)

    # -- internals --------------------------------------------------------------------

    def _cached(self, embeds, positions, attn_mask, cache: KVCache, return_hidden=False):
        b, t, _ = embeds.shape
        if cache.k.shape[1] != b:
            raise ValueError(f"cache is for batch {cache.k.shape[1]}, embeds {embeds.shape}")
        if t > cache.max_len:
            raise ValueError(f"{t} tokens do not fit a cache of {cache.max_len} slots")
        # Callers keep index + t <= max_len (dynamic_update_slice would clamp silently).
        valid = jax.lax.dynamic_update_slice_in_dim(cache.valid, attn_mask, cache.index, 1)
        slots = cache.index + jnp.broadcast_to(jnp.arange(t, dtype=jnp.int32), (b, t))
        mask = _attention_mask(valid, slots)
        cos, sin = rope_cos_sin(positions, self.cfg.hd, self.cfg.rope_theta)
        x = embeds.astype(self.cfg.compute_dtype)
        x, (k, v) = self._blocks(x, cos, sin, mask, (cache.k, cache.v, cache.index))
        hidden = self.norm(x)
        out = hidden if return_hidden else self.logits(hidden)
        return out, KVCache(k=k, v=v, valid=valid, index=cache.index + t)

    def _blocks(self, x, cos, sin, mask, kv):
        """All decoder blocks. kv: None or (k (Lyr,B,S,K,hd), v, index) -> (x, (k, v)|None).

        Blocks run as pure functions of their split state (`nnx.merge` inside `lax.scan` /
        `jax.checkpoint`), not through `nnx.scan` / `nnx.remat`: those refuse Variables
        created at another trace level, which is what a train step has when only some
        parameters (LoRA factors) are differentiated and the frozen rest is closed over.
        """
        policy = REMAT_POLICIES[self.cfg.remat]
        run = (
            _apply_block
            if self.cfg.remat == "none"
            else jax.checkpoint(
                _apply_block,
                policy=policy,
                prevent_cse=not self.cfg.scan_layers,
                static_argnums=(0,),
            )
        )
        if self.cfg.scan_layers:
            graphdef, state = nnx.split(self.layers)
            if kv is None:

                def body(h, layer_state):
                    return run(graphdef, layer_state, h, cos, sin, mask, None)[0], None

                return jax.lax.scan(body, x, state)[0], None

            k_all, v_all, index = kv

            def body_kv(h, xs):
                layer_state, k, v = xs  # this layer's (B, S, Hkv, hd): a stack of one
                h, (k, v) = run(
                    graphdef, layer_state, h, cos, sin, mask, (k[None], v[None], 0, index)
                )
                return h, (k[0], v[0])

            x, (k_all, v_all) = jax.lax.scan(body_kv, x, (state, k_all, v_all))
            return x, (k_all, v_all)

        if kv is None:
            for block in self.layers:
                x, _ = run(*nnx.split(block), x, cos, sin, mask, None)
            return x, None
        k_all, v_all, index = kv
        for i, block in enumerate(self.layers):
            # Each block writes its new tokens into the stacked cache in place (Attention).
            x, (k_all, v_all) = run(*nnx.split(block), x, cos, sin, mask, (k_all, v_all, i, index))
        return x, (k_all, v_all)

    def _check_embeds(self, embeds) -> tuple[int, int, int]:
        if embeds.ndim != 3 or embeds.shape[-1] != self.cfg.hidden_size:
            raise ValueError(f"embeds must be (B, L, {self.cfg.hidden_size}); got {embeds.shape}")
        if embeds.shape[1] > self.cfg.max_positions:
            raise ValueError(
                f"sequence of {embeds.shape[1]} exceeds max_positions {self.cfg.max_positions}"
            )
        return embeds.shape

    @staticmethod
    def _check(x, shape, name):
        if tuple(x.shape) != tuple(shape):
            raise ValueError(f"{name} must have shape {tuple(shape)}; got {tuple(x.shape)}")


FUSED = {
    "self_attn": ("qkv_proj", ("q_proj", "k_proj", "v_proj")),
    "mlp": ("gate_up_proj", ("gate_proj", "up_proj")),
}


def fuse_projections(llm: Llama) -> Llama:
    """Concatenates each block's q/k/v kernels into one `qkv_proj` and gate/up into one
    `gate_up_proj` (output axis), in place; returns `llm`. Inference only: a decode step at
    batch 1 is a matrix-vector product per linear, and 4 larger ones per block instead of 7
    keep the memory system streaming between fewer kernels; the products are the same.
    Training keeps the separate, HF-named linears (checkpoints, LoRA targets). Takes bf16 or
    int8 (`quant.Int8Linear`) layers; refuses LoRA layers (merge them first) and an already
    fused model."""
    from oat_jax.models.lora import LoRALinear

    blocks = [llm.layers] if llm.cfg.scan_layers else list(llm.layers)
    for block in blocks:
        for part, (fused, names) in FUSED.items():
            holder = getattr(block, part)
            if hasattr(holder, fused):
                raise ValueError(f"{part} already has {fused}: the model is fused")
            layers = [getattr(holder, n) for n in names]
            kinds = {type(m) for m in layers}
            if kinds not in ({nnx.Linear}, {quant.Int8Linear}) or any(
                isinstance(m, LoRALinear) for m in layers
            ):
                raise ValueError(
                    f"fuse_projections takes plain nnx.Linear or Int8Linear layers; "
                    f"{part} has {[type(m).__name__ for m in layers]} (merge LoRA "
                    "first)"
                )
            first = layers[0]
            if kinds == {quant.Int8Linear}:
                linear = quant.Int8Linear.concat(layers)
            else:
                kernel = jnp.concatenate([m.kernel[...] for m in layers], axis=-1)
                linear = nnx.eval_shape(
                    lambda f=first, k=kernel: nnx.Linear(
                        f.in_features,
                        k.shape[-1],
                        use_bias=False,
                        dtype=f.dtype,
                        param_dtype=f.param_dtype,
                        precision=f.precision,
                        dot_general=f.dot_general,
                        preferred_element_type=f.preferred_element_type,
                        rngs=nnx.Rngs(0),
                    )
                )
                linear.kernel = nnx.Param(kernel)
            for n in names:
                delattr(holder, n)
            setattr(holder, fused, linear)
    return llm


def param_count(cfg: LlamaConfig) -> int:
    """Parameter count from `jax.eval_shape` of the model (no memory allocated)."""
    abstract = nnx.eval_shape(lambda: Llama(cfg, rngs=nnx.Rngs(0)))
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(nnx.state(abstract, nnx.Param)))
