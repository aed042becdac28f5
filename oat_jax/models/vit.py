"""Vision Transformer (Flax NNX) covering OpenVLA's DINOv2-reg and SigLIP backbones.

Numerically follows timm's `VisionTransformer` (timm is what OpenVLA runs):

- patch embedding: conv (stride = kernel = patch, with bias) -> (B, Hp*Wp, D);
- prefix tokens: an optional class token then `reg_tokens` register tokens;
- position embedding over the patches only when `pos_embed_prefix` is False (timm
  `no_embed_class=True`: DINOv2-reg; added before the prefix is concatenated), else over
  prefix + patches (classic ViT: added after);
- pre-LN blocks `x + ls1(attn(norm1(x)))`, `x + ls2(mlp(norm2(x)))` with fused qkv, optional
  LayerScale, LayerNorm eps 1e-6;
- `__call__(images, layer=-2)` returns the patch tokens after block `layer` (prefix tokens
  dropped) as `(B, Hp, Wp, D)` — OpenVLA's `get_intermediate_layers(n={depth - 2})`, which
  applies no final norm (timm `norm=False`); `norm=True` applies the final LayerNorm.

Activation: OpenVLA builds both backbones with timm's default `nn.GELU` (exact erf;
`timm_override_act_layers = [None, None]` for `dinosiglip-vit-so-224px`), so SigLIP here uses
exact GELU too, not big_vision's tanh approximation; `act='gelu_tanh'` is available.

Images enter as uint8 `(B, H, W, 3)` (or float in [0, 1]); each variant normalises with its
own mean/std, as OpenVLA's transforms do.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import jax
import jax.numpy as jnp
from flax import nnx

from oat_jax.models import variants

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
HALF = (0.5, 0.5, 0.5)

RematPolicy = Literal["none", "full", "dots"]


@dataclasses.dataclass(frozen=True)
class ViTConfig:
    """Architecture + numerics of one ViT. Build with `vit_config(name, **overrides)`."""

    width: int
    depth: int
    num_heads: int
    mlp_dim: int
    patch_size: int = 14
    image_size: int | tuple[int, int] = 224
    class_token: bool = True
    reg_tokens: int = 0
    pos_embed_prefix: bool = True  # pos_embed also covers prefix tokens (timm not no_embed_class)
    layerscale_init: float | None = None  # None: no LayerScale
    act: Literal["gelu", "gelu_tanh"] = "gelu"
    ln_eps: float = 1e-6
    qkv_bias: bool = True
    final_norm: bool = True
    mean: tuple[float, float, float] = HALF
    std: tuple[float, float, float] = HALF
    dtype: str = "float32"  # compute dtype
    param_dtype: str = "float32"
    scan_blocks: bool = False  # stack block params (leading `depth` axis) and lax.scan them
    remat: RematPolicy = "none"
    attn_impl: Literal["xla", "cudnn"] | None = None  # jax.nn.dot_product_attention backend

    def __post_init__(self):
        if self.width % self.num_heads:
            raise ValueError(f"width {self.width} not divisible by num_heads {self.num_heads}")
        h, w = self.image_hw
        if h % self.patch_size or w % self.patch_size:
            raise ValueError(
                f"image_size {self.image_size} not divisible by patch {self.patch_size}"
            )
        if self.remat not in ("none", "full", "dots"):
            raise ValueError(f"remat must be 'none'|'full'|'dots', got {self.remat!r}")
        if self.act not in ("gelu", "gelu_tanh"):
            raise ValueError(f"act must be 'gelu'|'gelu_tanh', got {self.act!r}")

    @property
    def image_hw(self) -> tuple[int, int]:
        s = self.image_size
        return (s, s) if isinstance(s, int) else tuple(s)

    @property
    def grid(self) -> tuple[int, int]:
        """(Hp, Wp) patch grid."""
        h, w = self.image_hw
        return h // self.patch_size, w // self.patch_size

    @property
    def num_prefix_tokens(self) -> int:
        return int(self.class_token) + self.reg_tokens


# vit-nano4 below: the CPU-scale ViT, which its resolution and size variants change.
_NANO4 = ViTConfig(width=32, depth=2, num_heads=2, mlp_dim=128, patch_size=4, image_size=64)

VARIANTS: dict[str, ViTConfig] = {
    # timm vit_large_patch14_reg4_dinov2 (OpenVLA `featurizer`).
    "dinov2-l14-reg4": ViTConfig(
        width=1024,
        depth=24,
        num_heads=16,
        mlp_dim=4096,
        patch_size=14,
        image_size=224,
        class_token=True,
        reg_tokens=4,
        pos_embed_prefix=False,
        layerscale_init=1e-5,
        mean=IMAGENET_MEAN,
        std=IMAGENET_STD,
    ),
    # timm vit_so400m_patch14_siglip_224 (OpenVLA `fused_featurizer`); int(1152*3.7362)=4304.
    "siglip-so400m-14": ViTConfig(
        width=1152,
        depth=27,
        num_heads=16,
        mlp_dim=4304,
        patch_size=14,
        image_size=224,
        class_token=False,
        mean=HALF,
        std=HALF,
    ),
    # Small models trained from scratch (timm vit_small/tiny_patch16_224 shapes).
    "vit-s16": ViTConfig(width=384, depth=12, num_heads=6, mlp_dim=1536, patch_size=16),
    "vit-ti16": ViTConfig(width=192, depth=12, num_heads=3, mlp_dim=768, patch_size=16),
    # GPU claims experiment (configs/sim_256.py): ViT-Ti on 8 px patches, so 128 px gives the
    # paper's 256 patches (16x16) at a cost small beside the LLM's.
    "vit-ti8": ViTConfig(
        width=192, depth=12, num_heads=3, mlp_dim=768, patch_size=8, image_size=128
    ),
    # Helper encoder at CPU scale: 8 px patches (16x16 grid at 128 px), 4 blocks, 64 wide.
    "vit-mini8": ViTConfig(
        width=64, depth=4, num_heads=2, mlp_dim=256, patch_size=8, image_size=128
    ),
    # CPU-scale claims experiment: 4 px patches, so 64 px gives the paper's 256 patches
    # (16x16) at a cost small beside the LLM's, as DINOv2+SigLIP is beside Llama-2-7B.
    "vit-nano4": _NANO4,
    # The same at 96 px: 6 px patches keep the 16x16 grid (the tokenizers' inputs), so only
    # the pixels per patch change (the image-resolution factor at CPU scale).
    "vit-nano6": dataclasses.replace(_NANO4, patch_size=6, image_size=96),
    # The model-size factor at CPU scale: vit-nano4 twice as wide and twice as deep.
    "vit-micro4": dataclasses.replace(_NANO4, width=64, depth=4, mlp_dim=256),
    # CPU tests: 8x8 grid of 8 px patches, with registers and LayerScale to exercise both.
    "vit-tiny-test": ViTConfig(
        width=32,
        depth=2,
        num_heads=2,
        mlp_dim=64,
        patch_size=8,
        image_size=64,
        class_token=True,
        reg_tokens=2,
        pos_embed_prefix=False,
        layerscale_init=1e-5,
        mean=IMAGENET_MEAN,
        std=IMAGENET_STD,
    ),
    # CPU tests of the fused OpenVLA layout ('dinosiglip-tiny-test'): the two backbones'
    # architectures at widths 32 / 48 on a shared 4x4 grid of 14 px patches.
    "dinov2-tiny-test": ViTConfig(
        width=32,
        depth=3,
        num_heads=2,
        mlp_dim=128,
        patch_size=14,
        image_size=56,
        class_token=True,
        reg_tokens=4,
        pos_embed_prefix=False,
        layerscale_init=1e-5,
        mean=IMAGENET_MEAN,
        std=IMAGENET_STD,
    ),
    "siglip-tiny-test": ViTConfig(  # int(48 * 3.7362) = 179, SigLIP's MLP ratio
        width=48,
        depth=3,
        num_heads=2,
        mlp_dim=179,
        patch_size=14,
        image_size=56,
        class_token=False,
        mean=HALF,
        std=HALF,
    ),
}


def vit_config(name: str, **overrides) -> ViTConfig:
    """Variant `name` from `VARIANTS` with fields replaced by `overrides`."""
    return variants.variant(VARIANTS, name, "ViT", **overrides)


def _remat_policy(remat: RematPolicy):
    return {"full": None, "dots": jax.checkpoint_policies.dots_with_no_batch_dims_saveable}[remat]


_trunc02 = nnx.initializers.truncated_normal(0.02)


class LayerScale(nnx.Module):
    """Per-channel scale `x * gamma` (timm `LayerScale`; OpenVLA renames gamma scale_factor)."""

    def __init__(self, dim: int, init: float, param_dtype):
        self.gamma = nnx.Param(jnp.full((dim,), init, param_dtype))

    def __call__(self, x: jax.Array) -> jax.Array:
        return x * self.gamma[...].astype(x.dtype)


# jax's cuDNN flash attention trains only on even sequence lengths, and DINOv2-reg has
# 1 + 4 + 256 = 261 tokens (ViT-S/16 at 224 px 197): pad the tokens to this multiple there.
CUDNN_TOKEN_MULTIPLE = 8


def self_attention(
    q: jax.Array, k: jax.Array, v: jax.Array, impl: str | None = None, pad_to: int = 1
) -> jax.Array:
    """Unmasked attention over `(B, N, H, hd)` tokens -> `(B, N, H, hd)`.

    With `pad_to > 1` and N not a multiple of it, the tokens are zero-padded to one; the
    padding keys are masked out by length (`key_value_seq_lengths`, no bias array) and the
    padding rows dropped, so the result equals the unpadded attention.
    """
    n = q.shape[1]
    pad = -n % pad_to
    if not pad:
        return jax.nn.dot_product_attention(q, k, v, implementation=impl)
    widths = ((0, 0), (0, pad), (0, 0), (0, 0))
    q, k, v = (jnp.pad(t, widths) for t in (q, k, v))
    lengths = jnp.full((q.shape[0],), n, jnp.int32)
    out = jax.nn.dot_product_attention(q, k, v, key_value_seq_lengths=lengths, implementation=impl)
    return out[:, :n]


class Attention(nnx.Module):
    """Multi-head self-attention with a fused qkv projection laid out as timm's."""

    def __init__(self, cfg: ViTConfig, *, rngs: nnx.Rngs):
        d, kw = cfg.width, _linear_kwargs(cfg)
        self.num_heads = cfg.num_heads
        self.attn_impl = cfg.attn_impl
        self.qkv = nnx.Linear(d, 3 * d, use_bias=cfg.qkv_bias, rngs=rngs, **kw)
        self.proj = nnx.Linear(d, d, rngs=rngs, **kw)

    def __call__(self, x: jax.Array) -> jax.Array:
        """(B, N, D) -> (B, N, D)."""
        b, n, d = x.shape
        # timm: qkv(x).reshape(B, N, 3, heads, head_dim)
        qkv = self.qkv(x).reshape(b, n, 3, self.num_heads, d // self.num_heads)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]  # (B, N, H, hd)
        pad_to = CUDNN_TOKEN_MULTIPLE if self.attn_impl == "cudnn" else 1
        out = self_attention(q, k, v, self.attn_impl, pad_to)
        return self.proj(out.reshape(b, n, d))


class Mlp(nnx.Module):
    def __init__(self, cfg: ViTConfig, *, rngs: nnx.Rngs):
        kw = _linear_kwargs(cfg)
        self.fc1 = nnx.Linear(cfg.width, cfg.mlp_dim, rngs=rngs, **kw)
        self.fc2 = nnx.Linear(cfg.mlp_dim, cfg.width, rngs=rngs, **kw)
        self.approximate = cfg.act == "gelu_tanh"

    def __call__(self, x: jax.Array) -> jax.Array:
        return self.fc2(jax.nn.gelu(self.fc1(x), approximate=self.approximate))


class Block(nnx.Module):
    """Pre-LN transformer block: x + ls1(attn(norm1 x)); x + ls2(mlp(norm2 x))."""

    def __init__(self, cfg: ViTConfig, *, rngs: nnx.Rngs):
        ln = dict(epsilon=cfg.ln_eps, dtype=cfg.dtype, param_dtype=cfg.param_dtype, rngs=rngs)
        self.norm1 = nnx.LayerNorm(cfg.width, **ln)
        self.attn = Attention(cfg, rngs=rngs)
        self.norm2 = nnx.LayerNorm(cfg.width, **ln)
        self.mlp = Mlp(cfg, rngs=rngs)
        if cfg.layerscale_init is not None:
            self.ls1 = LayerScale(cfg.width, cfg.layerscale_init, cfg.param_dtype)
            self.ls2 = LayerScale(cfg.width, cfg.layerscale_init, cfg.param_dtype)
        else:
            self.ls1 = self.ls2 = None

    def __call__(self, x: jax.Array) -> jax.Array:
        y = self.attn(self.norm1(x))
        x = x + (self.ls1(y) if self.ls1 is not None else y)
        y = self.mlp(self.norm2(x))
        return x + (self.ls2(y) if self.ls2 is not None else y)


def _linear_kwargs(cfg: ViTConfig) -> dict:
    return dict(dtype=cfg.dtype, param_dtype=cfg.param_dtype, kernel_init=_trunc02)


class ViT(nnx.Module):
    """ViT returning patch features of one block. Params: `nnx.Param`, in `param_dtype`.

    With `scan_blocks`, `blocks` is one `Block` whose params carry a leading `depth` axis
    (run by `lax.scan`); otherwise `blocks` is an `nnx.List` of `depth` Blocks.
    """

    def __init__(self, cfg: ViTConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        d, pd = cfg.width, cfg.param_dtype
        p = cfg.patch_size
        self.patch_embed = nnx.Conv(
            3,
            d,
            (p, p),
            strides=(p, p),
            padding="VALID",
            dtype=cfg.dtype,
            param_dtype=pd,
            rngs=rngs,
        )
        hp, wp = cfg.grid
        n_pos = hp * wp + (cfg.num_prefix_tokens if cfg.pos_embed_prefix else 0)
        self.pos_embed = nnx.Param(_trunc02(rngs.params(), (n_pos, d), pd))
        tiny = nnx.initializers.normal(1e-6)
        self.cls_token = nnx.Param(tiny(rngs.params(), (1, d), pd)) if cfg.class_token else None
        self.reg_token = (
            nnx.Param(tiny(rngs.params(), (cfg.reg_tokens, d), pd)) if cfg.reg_tokens else None
        )
        if cfg.scan_blocks:

            @nnx.split_rngs(splits=cfg.depth)
            @nnx.vmap(in_axes=(0,), out_axes=0)
            def make_blocks(r: nnx.Rngs) -> Block:
                return Block(cfg, rngs=r)

            self.blocks = make_blocks(rngs)
        else:
            self.blocks = nnx.List([Block(cfg, rngs=rngs) for _ in range(cfg.depth)])
        self.norm = (
            nnx.LayerNorm(d, epsilon=cfg.ln_eps, dtype=cfg.dtype, param_dtype=pd, rngs=rngs)
            if cfg.final_norm
            else None
        )

    def check_images(self, images: jax.Array) -> None:
        """Raises ValueError unless images are (B, H, W, 3) with (H, W) == cfg.image_hw."""
        h, w = self.cfg.image_hw
        if images.ndim != 4 or images.shape[-1] != 3 or tuple(images.shape[1:3]) != (h, w):
            raise ValueError(
                f"ViT expects images (B, {h}, {w}, 3), got shape "
                f"{tuple(images.shape)} {images.dtype}"
            )

    def normalize(self, images: jax.Array) -> jax.Array:
        """(B, H, W, 3) uint8 (or float in [0, 1]) -> float32 normalised by cfg mean/std."""
        x = images.astype(jnp.float32)
        if images.dtype == jnp.uint8:
            x = x / 255.0
        mean = jnp.asarray(self.cfg.mean, jnp.float32)
        std = jnp.asarray(self.cfg.std, jnp.float32)
        return (x - mean) / std

    def embed(self, images: jax.Array) -> jax.Array:
        """(B, H, W, 3) -> tokens (B, prefix + Hp*Wp, D) in compute dtype, pos-embedded."""
        self.check_images(images)
        cfg = self.cfg
        x = self.patch_embed(self.normalize(images).astype(cfg.dtype))  # (B, Hp, Wp, D)
        b = x.shape[0]
        x = x.reshape(b, -1, cfg.width)
        prefix = [t[...] for t in (self.cls_token, self.reg_token) if t is not None]
        prefix = [jnp.broadcast_to(t.astype(x.dtype), (b, *t.shape)) for t in prefix]
        pos = self.pos_embed[...].astype(x.dtype)
        if cfg.pos_embed_prefix:
            return jnp.concatenate(prefix + [x], axis=1) + pos
        return jnp.concatenate(prefix + [x + pos], axis=1)

    def resolve_layer(self, layer: int) -> int:
        """Block index in [0, depth) for `layer` (negative counts from the end)."""
        depth = self.cfg.depth
        idx = layer + depth if layer < 0 else layer
        if not 0 <= idx < depth:
            raise ValueError(f"layer {layer} out of range for a ViT with {depth} blocks")
        return idx

    def run_blocks(self, x: jax.Array, n: int) -> jax.Array:
        """Applies the first `n` blocks to tokens (B, N, D)."""
        policy = self.cfg.remat

        def apply(graphdef, state, x):
            return nnx.merge(graphdef, state)(x)

        if self.cfg.scan_blocks:
            graphdef, state = nnx.split(self.blocks)
            if n < self.cfg.depth:  # trailing blocks (e.g. the last, for layer=-2) never run
                state = jax.tree.map(lambda a: a[:n], state)
            step = (
                apply
                if policy == "none"
                else jax.checkpoint(
                    apply, policy=_remat_policy(policy), prevent_cse=False, static_argnums=(0,)
                )
            )

            def body(x, s):
                return step(graphdef, s, x), None

            x, _ = jax.lax.scan(body, x, state)
            return x
        for blk in self.blocks[:n]:
            graphdef, state = nnx.split(blk)
            step = (
                apply
                if policy == "none"
                else jax.checkpoint(apply, policy=_remat_policy(policy), static_argnums=(0,))
            )
            x = step(graphdef, state, x)
        return x

    def __call__(self, images: jax.Array, layer: int = -2, norm: bool = False) -> jax.Array:
        """Patch features of block `layer`.

        Args:
          images: (B, H, W, 3) uint8, or float in [0, 1]; (H, W) must equal cfg.image_hw.
          layer: block index (static); -2 = second-to-last, as OpenVLA.
          norm: apply the final LayerNorm (timm get_intermediate_layers norm=True).
        Returns:
          (B, Hp, Wp, D) in the compute dtype, prefix (class/register) tokens dropped.
        """
        x = self.run_blocks(self.embed(images), self.resolve_layer(layer) + 1)
        if norm:
            if self.norm is None:
                raise ValueError("norm=True but this ViT has final_norm=False")
            x = self.norm(x)
        hp, wp = self.cfg.grid
        return x[:, self.cfg.num_prefix_tokens :].reshape(x.shape[0], hp, wp, self.cfg.width)


def count_params(cfg: ViTConfig) -> int:
    """Number of parameters of `ViT(cfg)`, computed abstractly (no allocation).

    Traced with stacked blocks (same count as the loop layout, ~20x faster to trace).
    """
    stacked = dataclasses.replace(cfg, scan_blocks=True)
    model = nnx.eval_shape(lambda: ViT(stacked, rngs=nnx.Rngs(0)))
    return sum(math.prod(x.shape) for x in jax.tree.leaves(nnx.state(model, nnx.Param)))


def param_shapes(cfg: ViTConfig) -> dict:
    """Nested pure dict of parameter ShapeDtypeStructs, as `nnx.state(...).to_pure_dict()`."""
    model = nnx.eval_shape(lambda: ViT(cfg, rngs=nnx.Rngs(0)))
    return nnx.to_pure_dict(nnx.state(model, nnx.Param))
