"""The full config schema with defaults; every `configs/*.py` starts from `base()`.

Sections (docs/architecture.md): `stage`, `seed`, `resume`, `model.*` (the models' contract:
`oat_jax.models.vla.VLAConfig` fields + `patch_size`), `objects.*` / `gripper.*` (the
helper models of those stages), `data.*`, `train.*`, `tokenizer.*`.

A flag cannot override a plain None, so optional values are typed placeholders
(`config_dict.placeholder(str)`: None until set) or sentinels: '' = unset string, 0 =
resolved from the data (`tokenizer.max_len`, `model.vocab_size` for the local tokenizer),
-1 = latest / all remaining (`train.resume_step`, `train.mesh.*`).
"""

import ml_collections
from ml_collections import config_dict


def base() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.stage = "vla"  # 'vla' | 'objects' | 'gripper'
    c.seed = 0
    c.resume = True  # continue from the workdir's newest checkpoint

    c.model = m = ml_collections.ConfigDict()
    m.vision = "dinosiglip"  # featurizer: 'dinosiglip' or a ViT variant name
    m.vision_layer = -2  # block whose patch features are used
    m.image_size = 224
    m.patch_size = 14
    m.llm = "llama2-7b"
    m.vocab_size = 0  # 0: the LLM variant's (or the local tokenizer's)
    m.visual_tokenizer = "oat"  # 'patches' | 'oat' | 'objects' | 'single' | 'oat_attnpool'
    m.n_slots = 7
    m.grid_size = 3
    m.pool_heads = 8
    m.action_dim = 7
    m.dtype = "bfloat16"  # compute
    m.param_dtype = "float32"  # master weights
    m.scan_layers = False
    m.remat = "none"  # 'none' | 'full' | 'dots'
    m.attention_impl = config_dict.placeholder(str)  # None = XLA's choice; 'cudnn' on GPUs
    m.lora_rank = 0  # 0 = full fine-tuning
    m.lora_alpha = 16.0
    m.lora_targets = "all-linear"
    m.lora_vision = True
    m.action_head = "tokens"  # 'tokens' (OpenVLA's 7 autoregressive tokens) | 'parallel'
    # (K x 7 tokens, one pass) | 'l1' (regression) | 'flow'
    # (flow matching): HEADS
    m.action_chunk = 1  # K actions per forward pass (1 for 'tokens')
    # query positions of a chunked head: 'per_dim' (K x 7, OFT's) | 'per_step' (K: 'l1' and
    # 'flow' only, 48 fewer LLM positions at K = 8)
    m.action_positions = "per_dim"
    m.proprio = False  # a projected proprio token (ee_pos + gripper state)
    m.proprio_dim = 5  # its width: the simulator's 3 + 2 (LIBERO's OFT state: 8)
    m.wrist_tokens = "none"  # the wrist camera's tokens: 'none' | 'patches' (all of its
    # patches) | 'pool<g>' (g x g adaptive-pooled); needs
    # data.wrist

    c.objects = o = ml_collections.ConfigDict()  # stage 'objects'
    o.preset = "sim"  # oat_jax.models.slots.object_model_config name
    o.target = "pixels_patch"  # 'features' (FT-Dinosaur) | 'pixels_patch' | 'pixels_mean'
    o.slot_init = "random"  # 'random' (DINOSAUR) | 'learned' (one query per slot)
    o.mask_source = "decoder"  # masks it exports: 'decoder' alphas | 'attention'
    o.mask_loss = 0.0  # weight of the label-mask loss (slots.co_membership_loss;
    # needs data.masks='oracle'); 0 = unsupervised

    c.gripper = g = ml_collections.ConfigDict()  # stage 'gripper'
    g.preset = "sim"  # oat_jax.models.gripper.gripper_config name

    c.data = d = ml_collections.ConfigDict()
    d.paths = ("data/sim",)  # directories (searched recursively) or .hdf5 files
    d.orientation = "upright"  # how the files store frames: 'rot180' for LIBERO's
    d.resize = False  # resize dataset images to model.image_size
    d.image_aug = False  # OpenVLA's random crop (eval then center-crops)
    d.crop_scale = 0.9
    d.crop_shared_offset = True  # dlimp's equal x/y crop offsets (OpenVLA's quirk)
    d.device_transforms = False  # the crop (image, stored masks), the oracle masks in the
    # step (data/device_transforms.py): a cheaper loader
    d.masks = "oracle"  # 'dataset' | 'oracle' | 'none'
    d.wrist = False  # load obs/eye_in_hand_rgb (the wrist camera) as well
    d.keypoints = "oracle"  # 'dataset' | 'oracle' | 'none'
    d.proprio_keys = "auto"  # model.proprio's vector: 'auto' = obs/proprio, else OFT's
    #   8-d ee_pos + ee_ori + gripper_states where a file has obs/ee_ori (LIBERO), else the
    #   simulator's 5-d ee_pos + gripper_states; or comma-separated obs/... keys
    d.num_workers = 0  # Grain worker processes (0: threads only; -1: auto)
    d.read_threads = 2
    d.prefetch = 4
    d.generate = gen = ml_collections.ConfigDict()  # train.py makes this dataset if absent
    gen.enabled = False
    gen.suites = ("spatial",)
    gen.demos_per_task = 4
    gen.seed = 0
    gen.resolution = 0  # px; 0 = model.image_size (else set data.resize)
    gen.batch_size = 8
    gen.videos = True  # one mp4 per task beside the task files (needs ffmpeg)
    gen.wrist = False  # also render the gripper's wrist camera
    gen.drop_rate = 0.0  # fraction of demos that recover from a drop (sim.generate)
    gen.into_existing = False  # True: generate into an existing folder of your own

    c.tokenizer = t = ml_collections.ConfigDict()
    t.kind = "local"  # 'local' (trained from the instructions) | 'llama2'
    t.path = ""  # tokenizer.model for 'llama2'
    t.vocab_size = 512  # soft size of the local tokenizer's text pieces
    t.max_len = 0  # token row length; 0 = longest prompt + 8, rounded up

    c.train = tr = ml_collections.ConfigDict()
    tr.batch_size = 16  # global, over all devices and processes
    tr.steps = 1000
    tr.lr = 2e-5
    tr.schedule = "constant"  # 'constant' | 'cosine'
    tr.warmup = 0
    tr.end_lr_ratio = 0.0  # cosine: final lr / peak lr
    tr.b1, tr.b2, tr.eps = 0.9, 0.999, 1e-8
    tr.weight_decay = 0.0
    tr.clip = 1.0  # global-norm clipping; <= 0 disables
    tr.accum = 1  # gradient accumulation microbatches
    tr.mesh = ml_collections.ConfigDict({"data": -1, "fsdp": 1})
    tr.fsdp_min_size_mb = 4.0  # smaller arrays are replicated
    tr.trainable = "auto"  # 'auto' (LoRA if lora_rank > 0) | 'all' | 'lora'
    tr.freeze = ()  # parameter path prefixes kept frozen, e.g. ('featurizer',)
    tr.frozen_dtype = ""  # e.g. 'bfloat16': store frozen weights narrower
    tr.init_from = ""  # converted / pretrained checkpoint to start from
    tr.init_allow_missing = ("visual_tokenizer", "action_head")  # new modules absent from
    # init_from
    tr.log_every = 50  # steps per host sync / metrics row
    tr.ckpt_every = 1000
    tr.keep = 3  # newest checkpoints kept
    tr.keep_every = 0  # > 0: multiples of it are kept too (sim_claims' evals)
    tr.async_ckpt = True
    tr.resume_step = -1  # -1: the newest checkpoint
    tr.compile_fast = False  # unoptimised XLA: ~2x faster compile, ~2x slower steps
    tr.tqdm = True
    tr.plot = True
    return c


def _head(head: str, chunk: int, proprio: bool):
    def apply(c):
        c.model.action_head, c.model.action_chunk, c.model.proprio = head, chunk, proprio

    return apply


# Action heads (oat_jax/models/action_heads.py): OpenVLA-OFT's chunked heads beside the
# paper's tokens. A later --config.model.action_chunk / proprio wins.
HEADS = {
    "tokens": _head("tokens", 1, False),  # the paper's (OpenVLA's) autoregressive tokens
    "parallel": _head("parallel", 8, True),  # 8 x 7 tokens in one pass, + proprio
    "l1": _head("l1", 8, True),  # L1 regression on 8 x 7, + proprio (OFT's)
    "flow": _head("flow", 8, True),  # flow matching on 8 x 7 (pi0's), + proprio
    "no_proprio": lambda c: setattr(c.model, "proprio", False),
    "per_step": lambda c: setattr(c.model, "action_positions", "per_step"),  # K queries
}


def wrist_data_path(path: str) -> str:
    """Where a generated dataset with the wrist camera lives, beside the one without."""
    return path.rstrip("/") + "_wrist"


def _wrist(c):
    c.model.wrist_tokens = "pool2"
    c.data.wrist = True
    if c.data.generate.enabled and not c.data.generate.wrist:
        c.data.generate.wrist = True
        c.data.paths = (wrist_data_path(c.data.paths[0]),) + tuple(c.data.paths[1:])


# Input variants. `:wrist`: a second camera on the gripper (OpenVLA-OFT's wrist image), its
# patch grid pooled to 2 x 2 tokens after the main image's; the simulator renders it into the
# generated data, in a folder of its own (`<data.paths[0]>_wrist`: a dataset generated without
# the wrist camera is refused). A later --config.model.wrist_tokens=patches wins.
INPUTS = {"wrist": _wrist}


def apply_variants(c: ml_collections.ConfigDict, arg: str, variants: dict) -> None:
    """Applies comma-separated named variants (`--config=file.py:lora,grid5`)."""
    for name in filter(None, (arg or "").split(",")):
        if name not in variants:
            raise ValueError(f"unknown config variant {name!r}; known: {sorted(variants)}")
        variants[name](c)


# Ablations of the paper (section "Ablations"), shared by the 7B and simulator configs.
ABLATIONS = {
    "objects_only": lambda c: setattr(c.model, "visual_tokenizer", "objects"),
    "single": lambda c: setattr(c.model, "visual_tokenizer", "single"),
    "attnpool": lambda c: setattr(c.model, "visual_tokenizer", "oat_attnpool"),
    "grid5": lambda c: setattr(c.model, "grid_size", 5),
    "slots15": lambda c: setattr(c.model, "n_slots", 15),
    # The paper's other lever: fewer tokens leave room for a larger batch. 3x is the ratio of
    # the per-sample activation memory of sim_256's patches (256 tokens) and oat (16): peak
    # 14.6 against 5.9 GB at batch 64 less the ~1.5 GB of fp32 weights, Adam and gradients
    # (H200, 2026-12-23, BENCHMARKS.md; the H100's 18.9 against 5.9 gives 3.9x), so a card that
    # fits the baseline's batch fits 3x oat's. The learning rate is not rescaled. A later
    # --config.train.batch_size wins.
    "batch3x": lambda c: setattr(c.train, "batch_size", 3 * c.train.batch_size),
    "patches": lambda c: (
        setattr(c.model, "visual_tokenizer", "patches"),
        setattr(c.data, "masks", "none"),
        setattr(c.data, "keypoints", "none"),
    ),
    **INPUTS,  # not an ablation of the paper: merged here so every config that takes the
    # ablations takes the input variants too
}
