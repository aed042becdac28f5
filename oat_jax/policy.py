"""The jit-compiled VLA policy: observations + instructions -> chunks of unnormalised 7-d
actions `(B, K, 7)` (K = `model.action_chunk`; 1 for OpenVLA's tokens).

Two layers:

- `Policy.apply(state, obs)`: a pure function of an `Observation` with its prompt tokens
  (jit it, or call it inside a bigger jit such as the eval loop's fused render -> policy ->
  physics step). Inside: the annotator pre-pass if any, the ViT, the visual tokenizer,
  projector, prefill, greedy decoding of the 7 action tokens with the KV cache (constrained
  to action ids) or, for a chunked head (`models/action_heads.py`), one forward pass over
  the K*7 action positions, de-tokenisation / regression and un-normalisation with the
  checkpoint's statistics. A model with a proprio token normalises the observation's
  `proprio (B, P)` (raw ee_pos + gripper state) with the checkpoint's proprio statistics.
  The annotator fills the masks / keypoint the observation lacks, inside the same jit: an
  `annotate` function (object model + gripper detector on their own encoders) runs on the
  images before the VLA; an `annotate_features` function (the shared backbone: heads trained
  on this VLA's own ViT features) runs on `VLA.features(images)`, which the VLA then
  tokenizes, so the ViT runs once. Otherwise the caller's observation carries them
  (simulator oracle labels, or a separate annotator).
- `Policy.__call__(obs, instructions)` / `Policy.act(obs, instruction)`: host-side wrappers
  that tokenise (cached per instruction), pad, and call the jitted `apply`. One compile per
  (batch size, prompt length).

A model trained with `scan_layers` (stacked blocks) is run in the loop layout: the policy
unstacks its weights once (`oat_jax.models.layout`), since stacked decoding measured 2.3x
slower per action. `unroll_layers=False` keeps the stack (faster to compile).
The policy decodes with a copy of the LLM laid out for it (`inference_model`): LoRA
adapters merged into the kernels, each block's q/k/v and gate/up projections fused into one
matmul each (`llama.fuse_projections`; `fuse_projections=False` keeps them apart), and with
`quantize='int8'` (or `'int8-gemv'`: the batch-1 decode's matmuls as one multiply-reduce
each; or `'w8a8'`: activations quantised per token too, int8 x int8 matmuls) the linears on
int8 weights (`oat_jax.models.quant`: half the bytes each decode step reads).

`load_policy(workdir)` restores a `train.py` checkpoint: weights, config, norm statistics and
the tokenizer stored with it. A checkpoint without norm statistics, of another stage, or
whose model config differs from an expected one, is refused with the differences named.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from oat_jax import checkpoint as ckpt_lib
from oat_jax.actions import NormStats, normalize, unnormalize
from oat_jax.models import layout, quant
from oat_jax.models import llama as llama_lib
from oat_jax.models import lora as lora_lib
from oat_jax.models.vla import VLA, VLAConfig, build_vla
from oat_jax.observation import Observation
from oat_jax.preprocess import Preprocess, preprocess_from_config
from oat_jax.text import Tokenizer

# Observation -> the same with the object_masks / gripper_kp + gripper_valid it lacked
# filled from its images (`annotate.Annotator.policy_fn`)
AnnotateFn = Callable[[Observation], Observation]
# (features (B, Hp, Wp, D) of the VLA's ViT, Observation) -> the same, filled from the
# features (the shared backbone: `annotate.shared_backbone`)
FeatureAnnotateFn = Callable[[jax.Array, Observation], Observation]


class Policy:
    """A VLA with its tokenizer and action statistics. See the module docstring."""

    def __init__(
        self,
        model: VLA,
        tokenizer: Tokenizer,
        norm_stats: NormStats,
        *,
        annotate: AnnotateFn | None = None,
        preprocess: Preprocess | None = None,
        annotate_features: FeatureAnnotateFn | None = None,
        prompt_len: int = 64,
        unroll_layers: bool = True,
        unroll_decode: bool = False,
        proprio_stats: NormStats | None = None,
        quantize: str | None = None,
        fuse_projections: bool = True,
    ):
        if annotate is not None and annotate_features is not None:
            raise ValueError(
                "pass one of annotate (own encoders) and annotate_features "
                "(the VLA's ViT features), not both"
            )
        if norm_stats is None:
            raise ValueError("a policy needs the action norm statistics of its training data")
        if norm_stats.dim != model.cfg.action_dim:
            raise ValueError(
                f"norm stats are {norm_stats.dim}-d, the model predicts "
                f"{model.cfg.action_dim}-d actions"
            )
        if tokenizer.vocab_size > model.llm.cfg.vocab_size:
            raise ValueError(
                f"tokenizer needs {tokenizer.vocab_size} ids, the LLM embeds "
                f"{model.llm.cfg.vocab_size}"
            )
        if model.cfg.proprio and (
            proprio_stats is None or proprio_stats.dim != model.cfg.proprio_dim
        ):
            raise ValueError(
                f"the model takes a {model.cfg.proprio_dim}-d proprio token: it "
                "needs the proprio statistics of its training data; got "
                f"{None if proprio_stats is None else proprio_stats.dim}-d ones"
            )
        if unroll_layers and model.cfg.scan_layers:
            model = unrolled(model)
        model = inference_model(model, fuse=fuse_projections, quantize=quantize)
        self.cfg: VLAConfig = model.cfg
        self.proprio_stats = proprio_stats
        self.graphdef, state = nnx.split(model)
        # Weights onto the device once: numpy leaves (a restored checkpoint holds them) would
        # be copied there again on every call of the jitted apply. jax.Arrays stay as they
        # are, sharding included.
        self.state = jax.device_put(state)
        self.tokenizer = tokenizer
        self.action_tokenizer = tokenizer.action_tokenizer
        self.norm_stats = norm_stats
        self.annotate = annotate
        self.annotate_features = annotate_features
        self.prompt_len = prompt_len
        self.unroll_decode = unroll_decode  # VLA.generate's: the scan compiles ~2x faster
        self.image_hw = model.cfg.featurizer.image_hw
        # what `act` does to a camera frame (training's resize and eval crop); plain resize
        # unless given (`load_policy` reads it from the training config)
        self.preprocess = preprocess or Preprocess(self.image_hw[0], model.cfg.featurizer.grid)
        self._prompts: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._jit = jax.jit(self.apply)

    @property
    def chunk(self) -> int:
        """K, the actions of one forward pass."""
        return self.cfg.action_chunk

    @property
    def needs_masks(self) -> bool:
        return self.cfg.visual_tokenizer in ("oat", "objects", "oat_attnpool")

    @property
    def needs_gripper(self) -> bool:
        return self.cfg.visual_tokenizer in ("oat", "oat_attnpool")

    @property
    def needs_wrist(self) -> bool:
        """The model reads a second (wrist) camera image (`model.wrist_tokens`)."""
        return getattr(self.cfg, "wrist_tokens", "none") != "none"

    # ------------------------------------------------------------------ pure
    def apply(self, state: nnx.State, obs: Observation) -> jax.Array:
        """Pure policy: an `Observation` with images `(B, H, W, 3) uint8` and left-padded
        prompts `ids`, `attn_mask` `(B, L)` (and raw `proprio (B, P)` for a model with a
        proprio token) -> action chunks `(B, K, 7) float32`."""
        if self.annotate is not None:
            obs = self.annotate(obs)
        model = nnx.merge(self.graphdef, state)
        features = None
        if self.annotate_features is not None:
            features = model.features(obs.images)
            obs = self.annotate_features(features, obs)
        if self.cfg.action_head == "tokens":
            action_ids = model.generate(
                obs, self.action_tokenizer, features=features, unroll_decode=self.unroll_decode
            )
            normalized = self.action_tokenizer.decode_jnp(action_ids)[:, None]
        else:
            if self.cfg.proprio:
                obs = obs.replace(proprio=normalize(obs.proprio, self.proprio_stats, xp=jnp))
            normalized = model.predict_chunk(obs, self.action_tokenizer, features=features)
        return unnormalize(normalized, self.norm_stats, xp=jnp)

    # ------------------------------------------------------------------ host side
    def prompt_tokens(self, instructions: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """Left-padded `(B, prompt_len)` ids and mask, tokenised once per instruction."""
        rows = []
        for s in instructions:
            if s not in self._prompts:
                t = self.tokenizer.inference_tokens([s], self.prompt_len)
                self._prompts[s] = (t["ids"][0], t["attn_mask"][0])
            rows.append(self._prompts[s])
        return np.stack([r[0] for r in rows]), np.stack([r[1] for r in rows])

    def __call__(self, obs: Observation, instructions: Sequence[str] | str) -> np.ndarray:
        """Batched action chunks `(B, K, 7)` for an observation of B robots (uint8 images
        `(B, H, W, 3)`, and the masks / keypoint the tokenizer reads unless the policy has an
        annotator) and B instructions (or one for all)."""
        images = np.asarray(obs.images)
        if images.ndim != 4 or images.shape[1:] != (*self.image_hw, 3) or images.dtype != np.uint8:
            raise ValueError(
                f"images must be uint8 (B, {self.image_hw[0]}, {self.image_hw[1]}, 3);"
                f" got {images.dtype} {images.shape}"
            )
        if isinstance(instructions, str):
            instructions = [instructions] * images.shape[0]
        if len(instructions) != images.shape[0]:
            raise ValueError(f"{len(instructions)} instructions for {images.shape[0]} images")
        if self.annotate is None and self.annotate_features is None:
            if self.needs_masks and obs.object_masks is None:
                raise ValueError(
                    f"visual_tokenizer {self.cfg.visual_tokenizer!r} needs object "
                    "masks: pass them or build the policy with an annotator"
                )
            if self.needs_gripper and obs.gripper_kp is None:
                raise ValueError(
                    f"visual_tokenizer {self.cfg.visual_tokenizer!r} needs a gripper "
                    "keypoint: pass it or build the policy with an annotator"
                )
        if self.cfg.proprio and obs.proprio is None:
            raise ValueError(
                f"the model takes a proprio token: pass the observation's proprio "
                f"(B, {self.cfg.proprio_dim}) (ee_pos + gripper state)"
            )
        if self.needs_wrist and obs.wrist_images is None:
            raise ValueError(
                f"model.wrist_tokens={self.cfg.wrist_tokens!r} reads the wrist "
                "camera: pass the observation's wrist_images"
            )
        ids, mask = self.prompt_tokens(instructions)
        obs = obs.replace(images=images, ids=ids, attn_mask=mask, loss_mask=None).check()
        return np.asarray(self._jit(self.state, obs))

    def act(self, obs: Observation, instruction: str) -> np.ndarray:
        """One robot: an observation without the batch axis (image `(H, W, 3) uint8`, ...)
        whose camera frame, of any size, becomes the model's input as training's pipeline
        made it (`self.preprocess`: resize, eval crop; masks / keypoint given on the frame
        move with it)
        -> its `(K, 7)` action chunk."""
        batched = jax.tree.map(lambda v: np.asarray(v)[None], obs)
        return self(self.preprocess.observation(batched), [instruction])[0]


def inference_model(model: VLA, *, fuse: bool = True, quantize: str | None = None) -> VLA:
    """A copy of `model` laid out for decoding: its LLM's LoRA adapters merged, q/k/v and
    gate/up fused (`fuse`), linears quantised (`quantize`). The same products (up to float
    rounding); `model` is untouched, and returned itself when neither option is on."""
    quant.check_quantize(quantize)
    if not fuse and quantize is None:
        return model
    copy = nnx.clone(model)
    lora_lib.merge_lora(copy.llm)
    if fuse:
        llama_lib.fuse_projections(copy.llm)
    if quantize:
        quant.quantize_linears(copy.llm, quantize=quantize)
    return copy


def model_from_variables(model_cfg: Mapping[str, Any] | VLAConfig, variables: Mapping) -> VLA:
    """A VLA holding `variables` (a pure dict, e.g. from `load_for_inference`), built
    abstractly so no random initialisation is spent."""
    abstract = nnx.eval_shape(lambda: build_vla(model_cfg))
    graphdef, state = nnx.split(abstract)
    try:
        nnx.replace_by_pure_dict(state, variables)
    except (KeyError, ValueError) as e:
        raise ckpt_lib.CheckpointError(
            f"checkpoint variables do not fit the model config ({e})"
        ) from e
    return nnx.merge(graphdef, state)


def unrolled(model: VLA) -> VLA:
    """The same VLA in the loop layout (`scan_layers=False`); its weights are the stacked
    model's, sliced per layer."""
    variables = layout.unstack_layers(nnx.to_pure_dict(nnx.state(model)))
    return model_from_variables(dataclasses.replace(model.cfg, scan_layers=False), variables)


def load_policy(
    path: str,
    *,
    step: int | None = None,
    expect_model: Mapping | None = None,
    annotate: AnnotateFn | None = None,
    prompt_len: int = 64,
    unroll_layers: bool = True,
    quantize: str | None = None,
) -> Policy:
    """`Policy` from a VLA checkpoint written by `train.py` (or the OpenVLA importer).

    Args:
      path: workdir, its checkpoints dir, or one step's dir.
      expect_model: if given, `config.model` the caller expects; any difference is an error.
    """
    variables, config, stats = ckpt_lib.load_for_inference(path, step)
    stage = config.get("stage", "vla")
    if stage != "vla":
        raise ckpt_lib.CheckpointError(f"{path} is a {stage!r} checkpoint, not a VLA policy")
    if stats is None:
        raise ckpt_lib.CheckpointError(
            f"{path} holds no action norm statistics; a policy "
            "cannot unnormalise its actions without them"
        )
    if expect_model is not None:
        # whole-config keys, so keys added since the checkpoint read as their defaults
        diff = ckpt_lib.config_diff(
            {"model": ckpt_lib.config_to_dict(config.model)},
            {"model": ckpt_lib.config_to_dict(expect_model)},
        )
        if diff:
            raise ckpt_lib.CheckpointError(f"{path} was trained with another model config: {diff}")
    tok = ckpt_lib.load_tokenizer_proto(path, step)
    if tok is None:
        raise ckpt_lib.CheckpointError(f"{path} holds no tokenizer")
    tokenizer = Tokenizer.from_bytes(*tok)
    model = model_from_variables(config.model, variables)
    proprio = ckpt_lib.load_meta(path, step).get("proprio_stats")
    return Policy(
        model,
        tokenizer,
        stats,
        annotate=annotate,
        prompt_len=prompt_len,
        preprocess=preprocess_from_config(config),
        unroll_layers=unroll_layers,
        quantize=quantize,
        proprio_stats=NormStats.from_dict(proprio) if proprio else None,
    )
