"""The VLA: featurizer -> visual tokenizer -> projector -> Llama, per `config.model`.

Sequence layout (docs/architecture.md): the text row from `oat_jax.text` is
`[BOS] prompt actions(7) [EOS] [PAD]...` (training, right-padded) or
`[PAD]... [BOS] prompt` (inference, left-padded); the V visual embeddings are spliced in right
after the BOS, as OpenVLA does. RoPE positions are `cumsum(attn_mask) - 1` in both layouts, so
a prompt gives the same logits either way.

Loss: cross-entropy on the tokens the `loss_mask` marks (the action tokens and EOS), each
predicted from the position before it. Only those `A + 1` positions go through the LM head
(`(B, A+1, V)` logits instead of `(B, L, V)`), which is exact and, for a 32k vocabulary,
saves most of the head's FLOPs. Accuracy and L1 are computed over the action tokens (not the
EOS), wherever they sit in the row: nothing assumes 256 visual tokens (OpenVLA's metric code
does).

A second camera (`model.wrist_tokens`, `Observation.wrist_images`): the wrist image goes
through the same featurizer (shared weights, as OpenVLA-OFT's second image does) and its
patch features, all of them ('patches') or adaptive-average-pooled to a g x g grid
('pool<g>', `visual_tokens.adaptive_avg_pool`), through the same projector; they follow the
main image's visual tokens (before the prompt), and `num_visual_tokens` counts them.
'none' (the default) adds no parameter and no token: the model is the one-camera VLA.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from oat_jax.actions import ACTION_DIM, ActionTokenizer
from oat_jax.models import action_heads as heads_lib
from oat_jax.models import lora as lora_lib
from oat_jax.models.featurizer import Featurizer, Projector, check_patch_size, featurizer_config
from oat_jax.models.llama import Llama, llama_config
from oat_jax.models.visual_tokenizer import VisualTokenizer
from oat_jax.observation import Observation
from oat_jax.visual_tokens import adaptive_avg_pool


def wrist_grid(wrist_tokens: str, grid: tuple[int, int]) -> tuple[int, int] | None:
    """The wrist image's token grid for `model.wrist_tokens` over a `grid` of patches:
    None for 'none', `grid` for 'patches', `(g, g)` for 'pool<g>' (1 <= g <= the grid).
    Raises ValueError naming the value otherwise."""
    if wrist_tokens == "none":
        return None
    if wrist_tokens == "patches":
        return tuple(grid)
    g = wrist_tokens[4:]
    if wrist_tokens.startswith("pool") and g.isdigit() and 1 <= int(g) <= min(grid):
        return int(g), int(g)
    raise ValueError(
        f"model.wrist_tokens must be 'none', 'patches' or 'pool<g>' with 1 <= g <= "
        f"{min(grid)} (the patch grid {grid[0]}x{grid[1]}); got {wrist_tokens!r}"
    )


@dataclasses.dataclass(frozen=True)
class VLAConfig:
    """What `config.model` holds (configs/*.py). See docs/architecture.md."""

    vision: str = "dinosiglip"  # featurizer name (oat_jax.models.featurizer.FEATURIZERS)
    vision_layer: int = -2  # block whose patch features are used
    image_size: int = 224
    llm: str = "llama2-7b"  # oat_jax.models.llama.VARIANTS
    vocab_size: int = 0  # 0: the variant's
    visual_tokenizer: str = "oat"
    n_slots: int = 7
    grid_size: int = 3
    pool_heads: int = 8  # attention-pooling tokenizers only
    action_dim: int = ACTION_DIM
    dtype: str = "bfloat16"  # compute
    param_dtype: str = "float32"  # master weights
    scan_layers: bool = False
    remat: str = "none"  # 'none' | 'full' | 'dots'
    attention_impl: str | None = None  # jax.nn.dot_product_attention implementation
    lora_rank: int = 0  # 0: full fine-tuning
    lora_alpha: float = 16.0
    lora_targets: str = "all-linear"
    lora_vision: bool = True  # OpenVLA's all-linear LoRA covers the ViTs too
    action_head: str = "tokens"  # 'tokens' (OpenVLA) | 'parallel' | 'l1' | 'flow'
    action_chunk: int = 1  # K actions per forward pass (chunked heads)
    action_positions: str = "per_dim"  # 'per_dim' (K*A queries, OFT) | 'per_step' (K)
    proprio: bool = False  # a projected proprio token (chunked heads)
    proprio_dim: int = heads_lib.PROPRIO_DIM
    wrist_tokens: str = "none"  # 'none' | 'patches' | 'pool<g>': the wrist camera's tokens

    def __post_init__(self):
        heads_lib.check_head(
            self.action_head, self.action_chunk, self.proprio, self.action_positions
        )

    @property
    def num_action_positions(self) -> int:
        """LLM positions of a chunked head's query block (0 for 'tokens'), without the
        proprio token."""
        if self.action_head not in heads_lib.CHUNKED_HEADS:
            return 0
        per = heads_lib.positions_per_step(self.action_positions, self.action_dim)
        return self.action_chunk * per

    @property
    def num_wrist_tokens(self) -> int:
        """Visual tokens of the wrist image (0 for 'none')."""
        g = wrist_grid(self.wrist_tokens, self.featurizer.grid)
        return 0 if g is None else g[0] * g[1]

    @classmethod
    def from_config(cls, model_cfg: Mapping[str, Any]) -> VLAConfig:
        """From `config.model` (a ConfigDict or dict); unknown keys are an error."""
        d = dict(model_cfg.items()) if hasattr(model_cfg, "items") else dict(model_cfg)
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - fields - {"patch_size"})
        if unknown:
            raise ValueError(f"unknown config.model key(s) {unknown}; known: {sorted(fields)}")
        patch = d.pop("patch_size", None)
        # ConfigDicts cannot hold None for a str field: '' stands for "unset" there.
        if d.get("attention_impl") == "":
            d["attention_impl"] = None
        cfg = cls(**d)
        check_patch_size(cfg.featurizer, patch, cfg.vision)
        wrist_grid(cfg.wrist_tokens, cfg.featurizer.grid)
        return cfg

    @property
    def featurizer(self):
        return featurizer_config(
            self.vision,
            layer=self.vision_layer,
            image_size=self.image_size,
            dtype=self.dtype,
            param_dtype=self.param_dtype,
            scan_blocks=self.scan_layers,
            remat=self.remat,
            attn_impl=self.attention_impl,
        )

    @property
    def llm_config(self):
        over = dict(
            dtype=self.dtype,
            param_dtype=self.param_dtype,
            scan_layers=self.scan_layers,
            remat=self.remat,
            attention_impl=self.attention_impl,
        )
        if self.vocab_size:
            over["vocab_size"] = self.vocab_size
        return llama_config(self.llm, **over)


class VLA(nnx.Module):
    """OpenVLA / Oat-VLA. Its input is an `Observation` (fixed shapes): images
    `(B, H, W, 3) uint8`; object_masks `(B, N, Hp*Wp)` (for mask tokenizers); gripper_kp
    `(B, 2)` px and gripper_valid `(B,)` (for grid tokenizers); ids, attn_mask, loss_mask
    `(B, L)` from `oat_jax.text`.

    An annotator that reads this VLA's own ViT features (the shared backbone) runs between
    `features(images)` and `visual_embeddings(obs, features)`: the caller fills the
    observation's masks / keypoint from the features, and the ViT runs once.
    """

    def __init__(self, cfg: VLAConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        fcfg, lcfg = cfg.featurizer, cfg.llm_config
        self.featurizer = Featurizer(fcfg, rngs=rngs)
        self.visual_tokenizer = VisualTokenizer(
            cfg.visual_tokenizer,
            fcfg.width,
            patch_size=fcfg.patch_size,
            n_slots=cfg.n_slots,
            grid_size=cfg.grid_size,
            pool_heads=cfg.pool_heads,
            dtype=cfg.dtype,
            param_dtype=cfg.param_dtype,
            rngs=rngs,
        )
        self.projector = Projector(
            fcfg.width,
            lcfg.hidden_size,
            fused=fcfg.fused,
            dtype=cfg.dtype,
            param_dtype=cfg.param_dtype,
            rngs=rngs,
        )
        self.llm = Llama(lcfg, rngs=rngs)
        self.grid = fcfg.grid
        self.wrist_grid = wrist_grid(cfg.wrist_tokens, fcfg.grid)
        self.num_visual_tokens = self.visual_tokenizer.num_tokens(fcfg.grid) + cfg.num_wrist_tokens
        # Only the chunked heads own parameters: a 'tokens' VLA keeps OpenVLA's tree.
        self.action_head = (
            heads_lib.ChunkHead(
                cfg.action_head,
                cfg.action_chunk,
                cfg.action_dim,
                lcfg.hidden_size,
                proprio_dim=cfg.proprio_dim if cfg.proprio else 0,
                positions=cfg.action_positions,
                dtype=cfg.dtype,
                param_dtype=cfg.param_dtype,
                rngs=rngs,
            )
            if cfg.action_head in heads_lib.CHUNKED_HEADS
            else None
        )

    # ------------------------------------------------------------------ pieces
    def features(self, images: jax.Array) -> jax.Array:
        """`(B, H, W, 3) uint8` -> `(B, Hp, Wp, D)` patch features of the featurizer."""
        self._check_images(images)
        return self.featurizer(images)

    def wrist_features(self, wrist_images: jax.Array) -> jax.Array:
        """`(B, H, W, 3) uint8` wrist images -> `(B, n, D)` their tokens before the projector:
        the featurizer's patch features (the main image's weights), adaptive-average-pooled
        to `wrist_grid` for 'pool<g>', row-major."""
        if wrist_images is None:
            raise ValueError(
                f"model.wrist_tokens={self.cfg.wrist_tokens!r} reads the wrist "
                "camera: the observation has no wrist_images"
            )
        h, w = self.cfg.featurizer.image_hw
        if wrist_images.ndim != 4 or tuple(wrist_images.shape[1:]) != (h, w, 3):
            raise ValueError(
                f"wrist_images must be (B, {h}, {w}, 3) (the main image's size); "
                f"got {tuple(wrist_images.shape)}"
            )
        feats = self.features(wrist_images)  # (B, Hp, Wp, D)
        if self.wrist_grid != tuple(feats.shape[1:3]):
            feats = adaptive_avg_pool(feats, self.wrist_grid)
        return feats.reshape(feats.shape[0], -1, feats.shape[-1])

    def visual_embeddings(self, obs: Observation, features: jax.Array | None = None) -> jax.Array:
        """`(B, V, D_llm)` projected visual tokens of `obs` (its images, masks, keypoint;
        then its wrist images' tokens when `model.wrist_tokens` is not 'none').

        features: `features(obs.images)` when the caller already has them (the
          shared-backbone annotator read them to fill `obs`); None computes them.
        """
        feats = self.features(obs.images) if features is None else features
        tokens = self.visual_tokenizer(feats, obs.object_masks, obs.gripper_kp, obs.gripper_valid)
        if self.wrist_grid is not None:
            wrist = self.wrist_features(obs.wrist_images)
            tokens = jnp.concatenate([tokens, wrist.astype(tokens.dtype)], axis=1)
        return self.projector(tokens).astype(self.llm.cfg.compute_dtype)

    def _splice(self, ids, attn_mask, visual):
        """Insert visual embeddings after each row's BOS. Returns embeds, mask, bos index.

        ids/attn_mask `(B, L)`; visual `(B, V, D)` -> embeds `(B, L+V, D)`, mask `(B, L+V)`.
        Works for right- and left-padded rows: the BOS is each row's first real token.
        """
        b, l = ids.shape
        v = visual.shape[1]
        text = self.llm.embed(ids)
        bos = jnp.argmax(attn_mask, axis=1)  # (B,)
        j = jnp.arange(l + v)[None, :]  # output slot
        is_vis = (j > bos[:, None]) & (j <= bos[:, None] + v)
        text_idx = jnp.where(j <= bos[:, None], j, j - v).clip(0, l - 1)
        vis_idx = (j - bos[:, None] - 1).clip(0, v - 1)
        take = lambda x, i: jnp.take_along_axis(x, i[..., None], axis=1)
        embeds = jnp.where(is_vis[..., None], take(visual, vis_idx), take(text, text_idx))
        mask = jnp.where(is_vis, True, jnp.take_along_axis(attn_mask, text_idx, 1))
        return embeds, mask, bos, is_vis, text_idx

    # ------------------------------------------------------------------ training
    def __call__(self, obs: Observation) -> dict[str, jax.Array]:
        """Logits of the predicted tokens of a training observation (with `loss_mask`).

        Returns dict: `logits (B, A+1, Vocab) float32` at the positions predicting the
        `loss_mask` tokens, `targets (B, A+1) int32` those tokens (actions then EOS).
        """
        obs.check()
        if obs.ids is None or obs.loss_mask is None:
            raise ValueError(
                "VLA(obs) trains on tokens: the observation needs ids, attn_mask "
                "and loss_mask (text.training_tokens)"
            )
        ids, attn, loss_mask = obs.ids, obs.attn_mask.astype(bool), obs.loss_mask
        visual = self.visual_embeddings(obs)
        embeds, mask, bos, is_vis, text_idx = self._splice(ids, attn, visual)
        positions = (jnp.cumsum(mask, axis=1) - 1).astype(jnp.int32)
        # Training rows are right-padded: causality alone keeps every real token from seeing
        # the trailing pads, so no padding mask is needed (and cuDNN's causal kernel applies).
        hidden = self.llm(embeds, positions, None, return_hidden=True)
        n = self.cfg.action_dim + 1
        # Token t (text index) sits at output slot t (+V after BOS); it is predicted by the
        # slot before it. Rows carry exactly A+1 loss tokens (text.training_tokens).
        k = jnp.argsort(~loss_mask.astype(bool), axis=1, stable=True)[:, :n]  # (B, A+1)
        slot = k + jnp.where(k > bos[:, None], self.num_visual_tokens, 0)
        pred_h = jnp.take_along_axis(hidden, (slot - 1)[..., None], axis=1)
        targets = jnp.take_along_axis(ids, k, axis=1)
        return {"logits": self.llm.logits(pred_h), "targets": targets.astype(jnp.int32)}

    def loss(
        self, obs: Observation, action_tokenizer: ActionTokenizer
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """Mean cross-entropy over action tokens + EOS; metrics over the action tokens.

        Returns `(loss, metrics)`; metrics: `action_accuracy`, `l1` (normalised-action L1
        between decoded argmax and target bins), `pred_action_ids`/`target_action_ids`
        `(B, A)` for callers that unnormalise, `eos_accuracy`.
        """
        out = self(obs)
        logits, targets = out["logits"], out["targets"]
        logp = jax.nn.log_softmax(logits, axis=-1)
        nll = -jnp.take_along_axis(logp, targets[..., None], axis=-1)[..., 0]  # (B, A+1)
        pred = jnp.argmax(logits, axis=-1).astype(jnp.int32)
        a = self.cfg.action_dim
        pa, ta = pred[:, :a], targets[:, :a]
        l1 = jnp.abs(action_tokenizer.decode_jnp(pa) - action_tokenizer.decode_jnp(ta)).mean()
        metrics = {
            "loss": nll.mean(),
            "action_accuracy": (pa == ta).mean(),
            "eos_accuracy": (pred[:, a] == targets[:, a]).mean(),
            "l1": l1,
            "pred_action_ids": pa,
            "target_action_ids": ta,
        }
        return nll.mean(), metrics

    # ------------------------------------------------------------------ chunked heads
    def chunk_hidden(self, obs: Observation, features: jax.Array | None = None) -> jax.Array:
        """`(B, K*A, D)` hidden states of the action positions (`action_heads` layout:
        the left-padded prompt row with its visual tokens, the proprio token, the queries)."""
        if self.action_head is None:
            raise ValueError(
                "model.action_head='tokens' has no action positions; chunk_hidden "
                "is for 'parallel' / 'l1' / 'flow'"
            )
        obs.check()
        if obs.ids is None:
            raise ValueError(
                "the chunked heads need the prompt: the observation's ids and "
                "attn_mask (Tokenizer.inference_tokens, left-padded)"
            )
        proprio = obs.proprio
        if (proprio is None) == (self.action_head.proprio is not None):
            raise ValueError(
                f"model.proprio={self.cfg.proprio} but the observation "
                f"{'lacks' if proprio is None else 'has'} proprio"
            )
        if proprio is not None and proprio.shape[-1] != self.cfg.proprio_dim:
            raise ValueError(
                f"proprio is {proprio.shape[-1]}-d; model.proprio_dim is {self.cfg.proprio_dim}"
            )
        visual = self.visual_embeddings(obs, features)
        embeds, mask, _, _, _ = self._splice(obs.ids, obs.attn_mask.astype(bool), visual)
        return self.action_head.hidden(self.llm, embeds, mask, proprio)

    def chunk_loss(
        self,
        obs: Observation,
        target: jax.Array,
        action_tokenizer: ActionTokenizer,
        rng: jax.Array | None = None,
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """The chunked head's loss against `target (B, K, A)` normalised actions
        (`ChunkHead.loss`: metrics `l1`, `pred_actions`, and for 'parallel'
        `action_accuracy` over all K*A tokens; 'flow' draws its noise from `rng`)."""
        return self.action_head.loss(
            self.llm, self.chunk_hidden(obs), target, action_tokenizer, rng
        )

    def predict_chunk(
        self,
        obs: Observation,
        action_tokenizer: ActionTokenizer,
        *,
        features: jax.Array | None = None,
    ) -> jax.Array:
        """`(B, K, A)` normalised actions in [-1, 1] in one forward pass (chunked heads)."""
        hidden = self.chunk_hidden(obs, features)
        return self.action_head.predict(self.llm, hidden, action_tokenizer)

    # ------------------------------------------------------------------ inference
    def generate(
        self,
        obs: Observation,
        action_tokenizer: ActionTokenizer,
        *,
        features: jax.Array | None = None,
        unroll_decode: bool = False,
    ) -> jax.Array:
        """Greedy decoding of `action_dim` action tokens with the KV cache.

        Args:
          obs: images (and the masks / keypoint its tokenizer reads), with ids, attn_mask
            `(B, L)` left-padded prompts (`Tokenizer.inference_tokens`).
          action_tokenizer: the ids that may be emitted (decoding is constrained to them).
          features: see `visual_embeddings`.
          unroll_decode: the 6 decode steps as 6 copies of the LLM in the program instead of
            one `lax.scan` body; same tokens. The scan compiles about 2x faster
            (`sim_small`'s policy on CPU: 6.2 against 13.8 s), which counts in every
            evaluation's rollout compile.

        Returns:
          `(B, action_dim) int32` action token ids.
        """
        obs.check()
        if obs.ids is None:
            raise ValueError(
                "VLA.generate needs the prompt: the observation's ids and "
                "attn_mask (Tokenizer.inference_tokens)"
            )
        b = obs.ids.shape[0]
        visual = self.visual_embeddings(obs, features)
        embeds, mask, _, _, _ = self._splice(obs.ids, obs.attn_mask.astype(bool), visual)
        t = embeds.shape[1]
        positions = (jnp.cumsum(mask, axis=1) - 1).astype(jnp.int32)
        cache = self.llm.init_cache(b, t + self.cfg.action_dim)
        hidden, cache = self.llm.prefill(embeds, positions, mask, cache, return_hidden=True)
        lo, hi = action_tokenizer.first_id, action_tokenizer.vocab_size

        def pick(last_hidden):  # constrained argmax: only the action ids' head rows are read
            logits = self.llm.logits(last_hidden, vocab=(lo, hi))
            return (jnp.argmax(logits, axis=-1) + lo).astype(jnp.int32)

        tok = pick(hidden[:, -1])
        pos = positions[:, -1] + 1

        def step(carry, _):
            tok, pos, cache = carry
            step_hidden, cache = self.llm.decode_step(
                self.llm.embed(tok[:, None]), pos[:, None], cache, return_hidden=True
            )
            nxt = pick(step_hidden[:, 0])
            return (nxt, pos + 1, cache), nxt

        _, rest = jax.lax.scan(
            step,
            (tok, pos, cache),
            None,
            length=self.cfg.action_dim - 1,
            unroll=bool(unroll_decode),
        )
        return jnp.concatenate([tok[:, None], rest.T], axis=1)

    def _check_images(self, images):
        h, w = self.cfg.featurizer.image_hw
        if images.ndim != 4 or tuple(images.shape[1:]) != (h, w, 3):
            raise ValueError(f"images must be (B, {h}, {w}, 3); got {tuple(images.shape)}")


def build_vla(model_cfg: Mapping[str, Any] | VLAConfig, *, seed: int = 0) -> VLA:
    """`VLA` from `config.model`, with LoRA adapters when `lora_rank > 0`."""
    cfg = model_cfg if isinstance(model_cfg, VLAConfig) else VLAConfig.from_config(model_cfg)
    rngs = nnx.Rngs(seed)
    model = VLA(cfg, rngs=rngs)
    if cfg.lora_rank > 0:
        add_lora(model, cfg, rngs)
    return model


def add_lora(model: VLA, cfg: VLAConfig, rngs: nnx.Rngs) -> VLA:
    """OpenVLA's LoRA: every linear of the LLM (lm_head included: peft's all-linear misses
    it inside OpenVLA's nested model, and OpenVLA's adapter configs list it), the ViTs and the
    projector."""
    lora_lib.apply_lora(
        model.llm, cfg.lora_rank, cfg.lora_alpha, targets=cfg.lora_targets, rngs=rngs
    )
    if cfg.lora_vision:
        lora_lib.apply_lora(
            model.featurizer, cfg.lora_rank, cfg.lora_alpha, targets=cfg.lora_targets, rngs=rngs
        )
        lora_lib.apply_lora(
            model.projector, cfg.lora_rank, cfg.lora_alpha, targets=cfg.lora_targets, rngs=rngs
        )
    return model


def trainable_filter(cfg: VLAConfig):
    """What trains: full FT -> every `nnx.Param`; LoRA -> the adapters plus the visual
    tokenizer's own (new, randomly initialised) pooling layers and the chunked head's queries,
    proprio projector and MLP, which have no base weights."""
    if cfg.lora_rank > 0:
        return nnx.Any(
            nnx.LoRAParam,
            nnx.All(nnx.Param, nnx.PathContains("visual_tokenizer")),
            nnx.All(nnx.Param, nnx.PathContains("action_head")),
        )
    return nnx.Param


def param_count(cfg: VLAConfig) -> int:
    """Parameters of the VLA from `nnx.eval_shape` (nothing allocated)."""
    abstract = nnx.eval_shape(lambda: VLA(cfg, rngs=nnx.Rngs(0)))
    import numpy as np

    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(nnx.state(abstract, nnx.Param)))
