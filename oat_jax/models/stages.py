"""What each training stage builds and optimises, from its config.

    stage = vla_stage(config, tokenizer, norm_stats)   # or objects_stage / gripper_stage
    model = stage.model_fn(nnx.Rngs(0)); loss, metrics = stage.loss_fn(model, batch, rng)

Stages (`config.stage`):
- 'vla': the VLA (`models/vla.py`) on action tokens; LoRA when `model.lora_rank > 0`;
- 'objects': a ViT featurizer + the object-mask model (`models/slots.py`);
- 'gripper': [a ViT featurizer +] the gripper detector (`models/gripper.py`).

Each loss reads an `observation.Batch`. `annotator_model(config)` is the module an 'objects'
or 'gripper' checkpoint restores into (`annotate.load_helper`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from oat_jax import actions as actions_lib
from oat_jax.models import gripper as gripper_lib
from oat_jax.models import slots
from oat_jax.models import vla as vla_lib
from oat_jax.models.featurizer import (
    Featurizer,
    FeaturizerConfig,
    check_patch_size,
    featurizer_config,
)
from oat_jax.observation import Batch

STAGES = ("vla", "objects", "gripper")
# (model, batch, rng) -> (scalar loss, dict of scalar metrics)
LossFn = Callable[[nnx.Module, Batch, jax.Array], tuple[jax.Array, dict[str, jax.Array]]]


@dataclasses.dataclass
class Stage:
    """What one stage trains.

    model_fn: rngs -> nnx.Module.
    loss_fn: (model, `Batch`, rng) -> (loss, scalar metrics).
    trainable: nnx filter of the parameters optimised when `train.trainable='auto'` (before
      `train.freeze`).
    tokens_per_sample: LLM tokens per sample (for tokens/s), or patches for vision stages.
    vla_config: the VLA's config ('vla' stage), for its analytic FLOPs.
    encoder_config: the ViT featurizer's config of a vision stage (None: the stage has none).
    num_visual_tokens: V of the VLA ('vla' stage).
    """

    model_fn: Callable[[nnx.Rngs], nnx.Module]
    loss_fn: LossFn
    trainable: Any
    tokens_per_sample: int
    vla_config: vla_lib.VLAConfig | None = None
    encoder_config: FeaturizerConfig | None = None
    num_visual_tokens: int = 0


class EncoderHead(nnx.Module):
    """A ViT featurizer feeding one head (object model or gripper detector)."""

    def __init__(self, encoder: nnx.Module | None, head: nnx.Module):
        self.encoder = encoder
        self.head = head


# ----------------------------------------------------------------------------- vla
def vla_config(config) -> vla_lib.VLAConfig:
    """`VLAConfig` of `config.model` ('' sentinels become None)."""
    d = config.model.to_dict()
    d["attention_impl"] = d.get("attention_impl") or None
    return vla_lib.VLAConfig.from_config(d)


def vla_model(config) -> tuple[vla_lib.VLAConfig, Callable[[nnx.Rngs], nnx.Module], Any]:
    """(VLAConfig, model_fn, trainable filter) of the VLA stage."""
    vcfg = vla_config(config)

    def model_fn(rngs):
        del rngs  # build_vla seeds itself from config.seed
        return vla_lib.build_vla(vcfg, seed=config.seed)

    return vcfg, model_fn, vla_lib.trainable_filter(vcfg)


def vla_stage(config, tokenizer, norm_stats: actions_lib.NormStats) -> Stage:
    """The 'vla' stage: action-token cross-entropy, with `l1_unnorm` (the decoded argmax
    actions in robot units against the raw `Batch.actions`); for a chunked head
    (`model.action_head`) its loss on the `(B, K, A)` chunk (`VLA.chunk_loss`)."""
    vcfg, model_fn, trainable = vla_model(config)
    loads_wrist = bool(config.data.get("wrist", False))
    if (vcfg.wrist_tokens != "none") != loads_wrist:
        raise ValueError(
            f"model.wrist_tokens={vcfg.wrist_tokens!r} with data.wrist={loads_wrist}: "
            "a model with wrist tokens needs data.wrist=True (the wrist camera's "
            "images), and data.wrist=True needs wrist tokens to read them"
        )
    vocab = vcfg.llm_config.vocab_size
    if tokenizer.vocab_size > vocab:
        raise ValueError(
            f"the tokenizer has {tokenizer.vocab_size} ids but the LLM embeds "
            f"{vocab}; raise model.vocab_size"
        )
    action_tok = tokenizer.action_tokenizer

    def chunk_loss_fn(model, batch: Batch, rng):
        # Targets: the raw (B, K, A) chunk normalised as the tokens head's targets are.
        target = actions_lib.normalize(batch.actions, norm_stats, xp=jnp)
        loss, m = model.chunk_loss(batch.obs, target, action_tok, rng)  # rng: 'flow' noise
        pred = jnp.clip(m.pop("pred_actions"), -1.0, 1.0)  # as the policy de-normalises
        m.pop("loss", None)
        m["l1_unnorm"] = jnp.abs(
            actions_lib.unnormalize(pred, norm_stats, xp=jnp) - batch.actions
        ).mean()
        return loss, m

    def loss_fn(model, batch: Batch, rng):
        del rng  # the VLA has no stochastic layers
        loss, m = model.loss(batch.obs, action_tok)
        pred_ids = m.pop("pred_action_ids")
        m.pop("target_action_ids", None)
        m.pop("loss", None)
        # L1 in the robot's action units: decoded bins, unnormalised, vs the raw actions.
        pred = actions_lib.unnormalize(action_tok.decode_jnp(pred_ids), norm_stats, xp=jnp)
        m["l1_unnorm"] = jnp.abs(pred - batch.actions).mean()
        return loss, m

    v = nnx.eval_shape(lambda: vla_lib.VLA(vcfg, rngs=nnx.Rngs(0))).num_visual_tokens
    tokens = config.tokenizer.max_len + v
    if vcfg.action_head != "tokens":  # the query block (+ the proprio token)
        tokens += vcfg.num_action_positions + int(vcfg.proprio)
        loss_fn = chunk_loss_fn
    return Stage(model_fn, loss_fn, trainable, tokens, vla_config=vcfg, num_visual_tokens=v)


# ----------------------------------------------------------------------------- vision
def encoder_config(config) -> FeaturizerConfig:
    """The ViT featurizer of a vision stage's `config.model`."""
    m = config.model
    fcfg = featurizer_config(
        m.vision,
        layer=m.vision_layer,
        image_size=m.image_size,
        dtype=m.dtype,
        param_dtype=m.param_dtype,
        remat=m.remat,
    )
    check_patch_size(fcfg, m.patch_size, m.vision)
    return fcfg


def num_patches(config) -> int:
    g = config.model.image_size // config.model.patch_size
    return g * g


def objects_stage(config) -> Stage:
    """The 'objects' stage: reconstruction (+ `objects.mask_loss` x label-mask loss)."""
    oc = config.objects
    ocfg = slots.object_model_config(
        oc.preset,
        n_slots=config.model.n_slots,
        target=oc.target,
        slot_init=oc.get("slot_init", "random"),
        mask_source=oc.get("mask_source", "decoder"),
    )
    mask_weight = float(oc.get("mask_loss", 0.0))
    if mask_weight and config.data.masks == "none":
        raise ValueError(
            "objects.mask_loss > 0 supervises the masks with labels: set "
            "data.masks='oracle' (the simulator's segmentation)"
        )
    fcfg = encoder_config(config)

    def model_fn(rngs):
        enc = Featurizer(fcfg, rngs=rngs)
        tdim = slots.target_dim(ocfg.target, fcfg.width, fcfg.patch_size)
        head = slots.ObjectModel(
            ocfg,
            feature_dim=fcfg.width,
            target_dim=tdim,
            num_patches=fcfg.grid[0] * fcfg.grid[1],
            rngs=rngs,
        )
        return EncoderHead(enc, head)

    def loss_fn(model, batch: Batch, rng):
        images = batch.obs.images
        feats = model.encoder(images)
        target = slots.reconstruction_target(
            ocfg.target, features=feats, images=images, patch_size=config.model.patch_size
        )
        return slots.loss_fn(
            model.head,
            {"features": feats, "target": target, "target_masks": batch.obs.object_masks},
            rng,
            mask_weight=mask_weight,
        )

    return Stage(model_fn, loss_fn, nnx.Param, num_patches(config), encoder_config=fcfg)


def gripper_stage(config) -> Stage:
    """The 'gripper' stage: the detector's patch cross-entropy + offset L1."""
    gcfg = gripper_lib.gripper_config(config.gripper.preset)
    fcfg = encoder_config(config) if gcfg.use_features else None

    def model_fn(rngs):
        enc = Featurizer(fcfg, rngs=rngs) if fcfg is not None else None
        head = gripper_lib.GripperDetector(
            gcfg,
            patch_size=config.model.patch_size,
            feature_dim=fcfg.width if fcfg else None,
            rngs=rngs,
        )
        return EncoderHead(enc, head)

    def loss_fn(model, batch: Batch, rng):
        obs = batch.obs
        feats = model.encoder(obs.images) if model.encoder is not None else None
        return gripper_lib.loss_fn(
            model.head,
            {
                "features": feats,
                "images": obs.images,
                "gripper_kp": obs.gripper_kp,
                "gripper_valid": obs.gripper_valid,
                "gripper_weight": batch.gripper_weight,
            },
            rng,
        )

    return Stage(model_fn, loss_fn, nnx.Param, num_patches(config), encoder_config=fcfg)


# ----------------------------------------------------------------------------- by name
def stage_model(config) -> tuple[Callable[[nnx.Rngs], nnx.Module], Any]:
    """(model_fn, default trainable filter) of `config.stage` without its data (a VLA keeps
    `model.vocab_size`, whose 0 means the LLM variant's vocabulary, not a local tokenizer's)."""
    if config.stage == "vla":
        return vla_model(config)[1:]
    make = {"objects": objects_stage, "gripper": gripper_stage}.get(config.stage)
    if make is None:
        raise ValueError(f"config.stage must be one of {STAGES}; got {config.stage!r}")
    stage = make(config)
    return stage.model_fn, stage.trainable


def annotator_model(config) -> nnx.Module:
    """The abstract (`nnx.eval_shape`) encoder + head of an 'objects' or 'gripper' stage
    config: the module a checkpoint of that stage restores into."""
    make = {"objects": objects_stage, "gripper": gripper_stage}.get(config.get("stage"))
    if make is None:
        raise ValueError(
            f"annotator_model needs an 'objects' or 'gripper' config; got stage "
            f"{config.get('stage')!r}"
        )
    model_fn = make(config).model_fn
    return nnx.eval_shape(lambda: model_fn(nnx.Rngs(0)))


__all__ = [
    "STAGES",
    "LossFn",
    "Stage",
    "EncoderHead",
    "vla_config",
    "vla_model",
    "vla_stage",
    "encoder_config",
    "num_patches",
    "objects_stage",
    "gripper_stage",
    "stage_model",
    "annotator_model",
]
