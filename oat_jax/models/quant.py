"""8-bit quantisation of linear layers (weight-only, or weights and activations), for
memory-bound decoding.

A batch-1 action reads every LLM weight once per decode step, so its latency is the weight
bytes over the memory bandwidth; int8 weights halve those bytes against bf16. Each kernel
`W (..., in, out)` becomes

    q = round(W / s) in [-127, 127] (int8),   s = max_i |W[..., i, o]| / 127   (float32, per
                                                                                output channel)

symmetric and per output channel, and a layer computes `x @ (q * s)` as `(x @ q) * s`: the
same product (s is constant along the contracted axis), with q converted to the compute
dtype inside the matmul (exact: |q| <= 127 fits bf16's 8-bit mantissa) and the scale applied
to the float32 accumulator.

Two formats, the same weights: `int8` leaves that matmul to XLA, whose GPU GEMMs may convert
the whole int8 kernel to bf16 in memory first (then the layer reads more bytes than in bf16);
`int8-gemv` computes a matmul of at most `GEMV_MAX_ROWS` rows (a batch-1 decode step) as an
elementwise product and a sum over the input axis, one reduction fusion that reads each int8
weight once, and larger ones as a matmul. `int8-gemv` keeps its kernel transposed, `(out,
in)`, so that sum runs along contiguous memory (a row reduction: each thread reads a run of
bytes; over the `(in, out)` layout a GPU thread reads one byte per row). The products are
exact in float32 (bf16 x int8 has at most 16 significant bits), so both formats sum the same
terms, in different orders.

A third format, `w8a8`, quantises the activations as well: each row of `x` (a token) gets
its own symmetric scale `sx = max_i |x_i| / 127` at run time, and the layer computes

    y = (round(x / sx) @ q) * sx * s      (int8 x int8, accumulated exactly in int32)

so the matmul runs on the integer tensor cores (cuBLASLt's int8 GEMM reads the int8 kernel
as it is: no bf16 copy) with the kernel stored `(out, in)`, the "TN" layout those GEMMs
take. It adds the activations' rounding (at most `sx / 2` per element) to the weights'.

Inference only: `quantize_linears(module)` swaps the `nnx.Linear`s of a module tree for
`Int8Linear`s in place; `quantized(vla)` gives a copy of a VLA whose LLM runs int8 weights
(what `bench/latency.py --quantize=int8` times). Nothing trains through them: the quantised
weights are `Int8Weight` variables, not `nnx.Param`s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from flax import nnx

QUANTIZE = (None, "int8", "int8-gemv", "w8a8")
# int8-gemv's multiply-reduce runs on the vector units: at a few rows it is bound by the
# weight bytes like the matmul, at a batch's rows by arithmetic the tensor cores do faster.
GEMV_MAX_ROWS = 8
# The LM head is excluded by default: decoding reads only its 256 action-id columns
# (`Llama.logits(vocab=...)`), and a quantised head would shift the logits it compares.
DEFAULT_EXCLUDE: tuple[str, ...] = ("lm_head",)


class Int8Weight(nnx.Variable):
    """A quantised weight or its scale (not an `nnx.Param`: never trained)."""


def _symmetric_int8(x: jax.Array, axis: int) -> tuple[jax.Array, jax.Array]:
    """`x` float -> `(q int8, scale float32)`: `scale = max |x| / 127` over `axis` (1 where
    that is all zero: q is 0 either way), `q = round(x / scale)` (half to even) clipped to
    [-127, 127]; `scale` has `axis` removed."""
    x32 = x.astype(jnp.float32)
    amax = jnp.max(jnp.abs(x32), axis=axis)
    scale = jnp.where(amax > 0, amax / 127.0, 1.0)
    q = jnp.round(x32 / jnp.expand_dims(scale, axis))
    return jnp.clip(q, -127, 127).astype(jnp.int8), scale


def quantize_int8(w: jax.Array) -> tuple[jax.Array, jax.Array]:
    """`w (..., in, out)` float -> `q (..., in, out) int8`, `scale (..., out) float32`:
    symmetric per output channel (the max over the input axis)."""
    if w.ndim < 2:
        raise ValueError(f"quantize_int8 needs a (..., in, out) kernel; got shape {w.shape}")
    return _symmetric_int8(w, axis=-2)


def quantize_rows(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """`x (..., in)` float -> `xq (..., in) int8`, `sx (...,) float32`: symmetric, one scale
    per row (a token's activations)."""
    return _symmetric_int8(x, axis=-1)


def int8_matmul(
    x: jax.Array,
    q: jax.Array,
    scale: jax.Array,
    dtype,
    out_dtype=None,
    gemv: bool = False,
    a8: bool = False,
) -> jax.Array:
    """`x (..., in) @ (q (in, out) * scale (out,))` computed as `(x @ q) * scale`; with
    `gemv` or `a8`, q is the transposed `(out, in)` kernel.

    The matmul runs in `dtype` (q converted inside it) with a float32 accumulator; the
    result is cast to `out_dtype` (default `dtype`). With `gemv` and at most
    `GEMV_MAX_ROWS` rows in x, `x @ q` is a float32 multiply-reduce over the input axis.
    With `a8` (the `w8a8` format), x is quantised per row (`quantize_rows`) and `xq @ q`
    is an int8 matmul accumulated in int32, rescaled by `sx * scale` in float32.
    """
    dtype = jnp.dtype(dtype)
    if a8:
        xq, sx = quantize_rows(x.astype(dtype))
        y = jnp.einsum("...i,oi->...o", xq, q, preferred_element_type=jnp.int32)
        y = y.astype(jnp.float32) * sx[..., None] * scale.astype(jnp.float32)
        return y.astype(out_dtype or dtype)
    xd = x.astype(dtype)
    if gemv and math.prod(x.shape[:-1]) <= GEMV_MAX_ROWS:
        prod = xd.astype(jnp.float32)[..., None, :] * q.astype(jnp.float32)
        y = jnp.sum(prod, axis=-1)
    else:
        spec = "...i,oi->...o" if gemv else "...i,io->...o"
        y = jnp.einsum(spec, xd, q.astype(dtype), preferred_element_type=jnp.float32)
    return (y * scale.astype(jnp.float32)).astype(out_dtype or dtype)


class Int8Linear(nnx.Module):
    """A bias-free `nnx.Linear` with int8 weights: `kernel (in, out) int8` and `scale
    (out,) float32` (with a leading layer axis when stacked by `scan_layers`); `gemv`: few-row
    matmuls as `int8_matmul`'s multiply-reduce (the `int8-gemv` format); `a8`: activations
    quantised per row and an int8 x int8 matmul (the `w8a8` format). Both store the kernel
    transposed, `(out, in)`; the constructor takes `(in, out)` either way."""

    def __init__(
        self,
        kernel: jax.Array,
        scale: jax.Array,
        *,
        dtype,
        preferred_element_type=None,
        gemv: bool = False,
        a8: bool = False,
    ):
        if gemv and a8:
            raise ValueError("Int8Linear: gemv and a8 are two formats; pick one")
        self.in_features, self.out_features = kernel.shape[-2], kernel.shape[-1]
        self.gemv, self.a8 = gemv, a8
        self.kernel = Int8Weight(jnp.swapaxes(kernel, -1, -2) if self.transposed else kernel)
        self.scale = Int8Weight(scale)
        self.dtype = jnp.dtype(dtype)
        self.out_dtype = preferred_element_type

    @property
    def transposed(self) -> bool:
        """Whether the kernel is stored `(out, in)`."""
        return self.gemv or self.a8

    @property
    def format(self) -> str:
        """The `quantize` name of this layer's format."""
        return "w8a8" if self.a8 else "int8-gemv" if self.gemv else "int8"

    @classmethod
    def from_linear(cls, linear: nnx.Linear, fmt: str = "int8") -> Int8Linear:
        """`linear` quantised, in the format named `fmt` (the inverse of `format`)."""
        if fmt not in QUANTIZE[1:]:
            raise ValueError(f"Int8Linear format must be one of {QUANTIZE[1:]}; got {fmt!r}")
        if linear.bias is not None:
            raise ValueError(
                f"Int8Linear has no bias; the layer {linear.in_features} -> "
                f"{linear.out_features} has one"
            )
        q, scale = quantize_int8(linear.kernel[...])
        return cls(
            q,
            scale,
            dtype=linear.dtype or linear.kernel[...].dtype,
            preferred_element_type=linear.preferred_element_type,
            gemv=fmt == "int8-gemv",
            a8=fmt == "w8a8",
        )

    def __call__(self, x: jax.Array) -> jax.Array:
        return int8_matmul(
            x, self.kernel[...], self.scale[...], self.dtype, self.out_dtype, self.gemv, self.a8
        )

    def kernel_in_out(self) -> jax.Array:
        """The int8 kernel as `(..., in, out)`, whatever its stored layout."""
        k = self.kernel[...]
        return jnp.swapaxes(k, -1, -2) if self.transposed else k

    def columns(self, x: jax.Array, lo: int, hi: int) -> jax.Array:
        """The output columns `[lo, hi)` only (reads those weight columns only)."""
        k = self.kernel[..., lo:hi, :] if self.transposed else self.kernel[..., lo:hi]
        s = self.scale[..., lo:hi]
        return int8_matmul(x, k, s, self.dtype, self.out_dtype, self.gemv, self.a8)

    @classmethod
    def concat(cls, layers: Sequence[Int8Linear]) -> Int8Linear:
        """One layer computing `layers`' outputs side by side (their output axes joined), in
        the first one's format; the per-output-channel scales join as well."""
        first = layers[0]
        if any(m.format != first.format or m.in_features != first.in_features for m in layers):
            raise ValueError(
                "Int8Linear.concat needs one format and input size; got "
                f"{[(m.in_features, m.format) for m in layers]}"
            )
        return cls(
            jnp.concatenate([m.kernel_in_out() for m in layers], axis=-1),
            jnp.concatenate([m.scale[...] for m in layers], axis=-1),
            dtype=first.dtype,
            preferred_element_type=first.out_dtype,
            gemv=first.gemv,
            a8=first.a8,
        )


def linear_columns(layer: nnx.Module, x: jax.Array, lo: int, hi: int) -> jax.Array:
    """`layer(x)[..., lo:hi]` computed from the kernel's columns `[lo, hi)` alone, for a
    bias-free `nnx.Linear`, `LoRALinear` (its B's columns too) or `Int8Linear`."""
    if isinstance(layer, Int8Linear):
        return layer.columns(x, lo, hi)
    from oat_jax.models.lora import LoRALinear  # lora imports nothing from here

    if not isinstance(layer, nnx.Linear):
        raise ValueError(
            f"linear_columns takes an nnx.Linear or Int8Linear; got {type(layer).__name__}"
        )
    if layer.bias is not None:
        raise ValueError("linear_columns takes a bias-free nnx.Linear")
    kernel = layer.kernel[..., lo:hi]
    dtype = layer.dtype or kernel.dtype
    xd = x.astype(dtype)
    y = jnp.einsum(
        "...i,io->...o",
        xd,
        kernel.astype(dtype),
        preferred_element_type=layer.preferred_element_type,
    )
    if isinstance(layer, LoRALinear):  # as LoRALinear.__call__, on the B columns [lo, hi)
        delta = jnp.einsum("...i,ir->...r", xd, layer.lora_a[...].astype(dtype))
        delta = jnp.einsum("...r,ro->...o", delta, layer.lora_b[..., lo:hi].astype(dtype))
        y = y + (layer.scaling * delta).astype(y.dtype)
    return y


def quantize_linears(
    module: nnx.Module, exclude: Sequence[str] = DEFAULT_EXCLUDE, quantize: str = "int8"
) -> nnx.Module:
    """Replaces every `nnx.Linear` of `module` whose name is not in `exclude` by its
    `Int8Linear` in the format `quantize` ('int8', 'int8-gemv' or 'w8a8'), in place; returns
    `module`. Refuses LoRA layers (merge them first: the adapters would otherwise be
    dropped) and a tree with nothing to quantise."""
    from oat_jax.models.lora import LoRALinear

    check_quantize(quantize)
    if quantize is None:
        raise ValueError(f"quantize_linears needs one of {QUANTIZE[1:]}; got None")
    found = [
        (path, m)
        for path, m in nnx.iter_modules(module)
        if isinstance(m, nnx.Linear) and path and str(path[-1]) not in exclude
    ]
    lora = [".".join(map(str, p)) for p, m in found if isinstance(m, LoRALinear)]
    if lora:
        raise ValueError(
            f"quantize_linears: {len(lora)} LoRA layers (first {lora[0]}); "
            "merge the adapters first (lora.merge_lora)"
        )
    if not found:
        raise ValueError(f"quantize_linears found no nnx.Linear in {type(module).__name__}")
    for path, linear in found:
        parent = module
        for p in path[:-1]:
            parent = parent[p] if isinstance(p, int) else getattr(parent, p)
        new = Int8Linear.from_linear(linear, quantize)
        if isinstance(path[-1], int):
            parent[path[-1]] = new
        else:
            setattr(parent, path[-1], new)
    return module


def check_quantize(quantize: str | None) -> None:
    if quantize not in QUANTIZE:
        raise ValueError(f"quantize must be one of {QUANTIZE}; got {quantize!r}")


def quantized(model: nnx.Module, quantize: str | None = "int8") -> nnx.Module:
    """A copy of `model` whose LLM (`model.llm` when it has one, else the whole tree) runs
    int8 weights: LoRA adapters merged, every linear but the LM head quantised. The copy
    shares nothing mutable with `model`; `quantize=None` returns `model` itself."""
    check_quantize(quantize)
    if quantize is None:
        return model
    from oat_jax.models.lora import merge_lora

    copy = nnx.clone(model)
    target = getattr(copy, "llm", copy)
    merge_lora(target)
    quantize_linears(target, quantize=quantize)
    return copy


__all__ = [
    "QUANTIZE",
    "GEMV_MAX_ROWS",
    "DEFAULT_EXCLUDE",
    "Int8Weight",
    "Int8Linear",
    "quantize_int8",
    "quantize_rows",
    "int8_matmul",
    "linear_columns",
    "quantize_linears",
    "check_quantize",
    "quantized",
]
