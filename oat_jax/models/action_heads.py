"""Action chunking heads (OpenVLA-OFT's parallel decoding), the proprio token, and the
receding-horizon executor.

`config.model.action_head` picks how the VLA turns its LLM into actions:

- 'tokens': OpenVLA's autoregressive decoding of one action's 7 tokens (`VLA.generate`);
  `action_chunk` must be 1.
- 'parallel': K x A action tokens in ONE forward pass, as OpenVLA-OFT. The action positions
  take learned query embeddings (not the previous action tokens), attend to each other
  bidirectionally and causally to the prefix (`action_block_mask`); the LM head's argmax over
  the 256 action ids at each position is its token; cross-entropy on all K*A tokens.
- 'l1': the same action positions; an MLP (`L1Head`, OFT's `L1RegressionActionHead`: a
  residual MLP on each timestep's A hidden states concatenated) regresses the K x A
  normalised actions, trained with L1 on BOUNDS_Q99-normalised targets and de-normalised with
  the checkpoint's statistics.
- 'flow': flow matching on the same positions (pi0's objective, Black et al. 2024, with its
  10 Euler steps; a residual MLP on each timestep's hidden states, the noisy action and the
  flow time predicts the velocity, rather than pi0's action expert attending to the
  prefix). Training: `x_tau = (1 - tau) eps + tau a`, target velocity `a - eps`, tau ~ U(0, 1);
  inference integrates tau 0 -> 1 from `x_0 = 0`, the noise's mode: deterministic, as the
  greedy heads are, so an episode does not depend on its batch.

Sequence of the chunked heads (one fixed layout for training and inference, so the action
block sits at the same slots in both)::

    [PAD]... [BOS] visual(V) prompt | proprio (optional, 1) | queries (K*A, or K)

`action_positions` sets the queries: 'per_dim' (OpenVLA-OFT's), one per action dimension,
K*A; 'per_step' (pi0's layout), one per timestep, K, whose hidden state the 'l1' / 'flow'
MLP reads alone: K*(A-1) fewer LLM positions (48 of 56 for K = 8), and the LLM's cost per
sample falls with them. 'parallel' needs a token per dimension, so 'per_dim' only.

The prompt is the left-padded inference row (`Tokenizer.inference_tokens`); the proprio
token is `ProprioProjector` of the normalised `(ee_pos, gripper_state)` vector.

The executor (`ChunkBuffer`, `push_chunk`, `chunk_action`) runs a policy's chunks
receding-horizon inside a jitted rollout: re-plan every `execute` steps and apply the newest
chunk's action for the current step, or, with temporal ensembling (ACT, Zhao et al. 2023),
the weighted mean of every stored chunk's prediction for this step with weights
`exp(-m * i)`, i = 0 for the oldest chunk (ACT's `k = 0.01` is `m`).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

ACTION_HEADS = ("tokens", "parallel", "l1", "flow")
CHUNKED_HEADS = ("parallel", "l1", "flow")
ACTION_POSITIONS = ("per_dim", "per_step")
PER_STEP_HEADS = ("l1", "flow")  # the heads that read an MLP, not a token, per position
FLOW_STEPS = 10  # Euler steps of the flow head's sampler (pi0's)
TIME_DIM = 32  # sinusoidal features of the flow time
PROPRIO_DIM = 5  # ee_pos (3) + gripper_state (2 finger positions): sim/env.State, obs/*
_INIT = nnx.initializers.normal(0.02)


def check_head(head: str, chunk: int, proprio: bool, positions: str = "per_dim") -> None:
    """Raises ValueError (one line, naming the value) for an unsupported combination."""
    if head not in ACTION_HEADS:
        raise ValueError(f"model.action_head must be one of {ACTION_HEADS}; got {head!r}")
    if positions not in ACTION_POSITIONS:
        raise ValueError(
            f"model.action_positions must be one of {ACTION_POSITIONS}; got {positions!r}"
        )
    if positions == "per_step" and head not in PER_STEP_HEADS:
        raise ValueError(
            f"model.action_positions='per_step' is for the "
            f"{' and '.join(repr(h) for h in PER_STEP_HEADS)} heads; "
            f"'{head}' reads one token per action dimension ('per_dim')"
        )
    if chunk < 1:
        raise ValueError(f"model.action_chunk must be >= 1; got {chunk}")
    if head == "tokens" and chunk != 1:
        raise ValueError(
            f"model.action_head='tokens' decodes one action (action_chunk=1); "
            f"got action_chunk={chunk}: use 'parallel', 'l1' or 'flow' for chunks"
        )
    if head == "tokens" and proprio:
        raise ValueError(
            "model.proprio=True needs a chunked head (action_head='parallel', "
            "'l1' or 'flow'); OpenVLA's token layout has no proprio slot"
        )


def positions_per_step(positions: str, action_dim: int) -> int:
    """Query positions per action timestep: A for 'per_dim', 1 for 'per_step'."""
    return action_dim if positions == "per_dim" else 1


# ---------------------------------------------------------------------------- the mask
def action_block_mask(prefix_valid: jax.Array, n_block: int) -> jax.Array:
    """Attention mask of a prefix followed by a block of `n_block` always-real positions.

    Args:
      prefix_valid: `(B, T) bool`, True at real prefix tokens (left padding False).
      n_block: positions appended after the prefix (proprio token + action queries).
    Returns:
      `(B, 1, T + n, T + n) bool`: query q sees key s iff s is real and either s <= q
      (causal) or both sit in the block (bidirectional); every query sees itself, so a pad
      query's (unused) output stays finite. The proprio token, being in the block, sees the
      queries too: harmless, and the block stays one rectangle.
    """
    b, t = prefix_valid.shape
    n = t + n_block
    valid = jnp.concatenate([prefix_valid.astype(bool), jnp.ones((b, n_block), bool)], 1)
    s = jnp.arange(n)
    causal = s[None, :] <= s[:, None]  # (q, s)
    in_block = s >= t
    both = in_block[:, None] & in_block[None, :]
    own = s[None, :] == s[:, None]
    mask = ((causal | both)[None] & valid[:, None, :]) | own[None]
    return mask[:, None]


# ---------------------------------------------------------------------------- modules
class QueryEmbeddings(nnx.Module):
    """Learned input embeddings of the K*A action positions, `(n, D)`."""

    def __init__(self, n: int, dim: int, *, param_dtype="float32", rngs: nnx.Rngs):
        self.embedding = nnx.Param(_INIT(rngs.params(), (n, dim), jnp.dtype(param_dtype)))

    def __call__(self, batch: int, dtype) -> jax.Array:
        """`(batch, n, D)` in `dtype`."""
        e = self.embedding[...].astype(dtype)
        return jnp.broadcast_to(e[None], (batch,) + e.shape)


class ProprioProjector(nnx.Module):
    """OFT's proprio projector: `(B, P)` normalised state -> `(B, D)`: Linear, GELU, Linear."""

    def __init__(
        self, in_dim: int, dim: int, *, dtype="float32", param_dtype="float32", rngs: nnx.Rngs
    ):
        kw = dict(dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.fc1 = nnx.Linear(in_dim, dim, **kw)
        self.fc2 = nnx.Linear(dim, dim, **kw)

    def __call__(self, proprio: jax.Array) -> jax.Array:
        return self.fc2(jax.nn.gelu(self.fc1(proprio.astype(jnp.float32)), approximate=False))


class _ResBlock(nnx.Module):
    def __init__(self, dim: int, **kw):
        self.norm = nnx.LayerNorm(
            dim, dtype=kw["dtype"], param_dtype=kw["param_dtype"], rngs=kw["rngs"]
        )
        self.fc = nnx.Linear(dim, dim, **kw)

    def __call__(self, x):
        return x + jax.nn.relu(self.fc(self.norm(x)))


class L1Head(nnx.Module):
    """OFT's `L1RegressionActionHead` (an `MLPResNet`): each timestep's `per_step` hidden
    states (A by default), concatenated `(B, K, per_step*D)` -> LayerNorm, Linear, ReLU,
    `blocks` residual blocks, LayerNorm, Linear -> `(B, K, A)` normalised actions
    (float32)."""

    def __init__(
        self,
        dim: int,
        action_dim: int,
        hidden: int,
        blocks: int = 2,
        *,
        per_step: int | None = None,
        extra: int = 0,
        dtype="float32",
        param_dtype="float32",
        rngs: nnx.Rngs,
    ):
        kw = dict(dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.action_dim = action_dim
        self.per_step = per_step or action_dim
        n_in = dim * self.per_step + extra
        self.norm_in = nnx.LayerNorm(n_in, dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.fc_in = nnx.Linear(n_in, hidden, **kw)
        self.blocks = nnx.List([_ResBlock(hidden, **kw) for _ in range(blocks)])
        self.norm_out = nnx.LayerNorm(hidden, dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.fc_out = nnx.Linear(hidden, action_dim, **kw)

    def __call__(self, hidden: jax.Array, extra: jax.Array | None = None) -> jax.Array:
        """`(B, K*per_step, D)` hidden states of the action positions (+ `extra (B, K, E)`
        per timestep, the `extra` inputs it was built for) -> `(B, K, A)` float32."""
        b, n, d = hidden.shape
        if n % self.per_step:
            raise ValueError(f"{n} action positions do not split into timesteps of {self.per_step}")
        x = hidden.reshape(b, n // self.per_step, self.per_step * d)
        if extra is not None:
            x = jnp.concatenate([x, extra.astype(x.dtype)], axis=-1)
        x = jax.nn.relu(self.fc_in(self.norm_in(x)))
        for block in self.blocks:
            x = block(x)
        return self.fc_out(self.norm_out(x)).astype(jnp.float32)


def time_frequencies(dim: int = TIME_DIM) -> np.ndarray:
    """`(dim / 2,)` float32 angular frequencies `2 pi / period`, periods geometric from
    4e-3 to 4 (pi0's `posemb_sincos` range for the flow time)."""
    period = 4e-3 * (4.0 / 4e-3) ** np.linspace(0.0, 1.0, dim // 2)
    return (2 * np.pi / period).astype(np.float32)


def time_features(tau: jax.Array, dim: int = TIME_DIM) -> jax.Array:
    """`(B,)` flow times in [0, 1] -> `(B, dim)` `[sin(tau w), cos(tau w)]`, w =
    `time_frequencies(dim)`, the angles in float32."""
    angles = tau.astype(jnp.float32)[:, None] * jnp.asarray(time_frequencies(dim))
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)


class FlowHead(nnx.Module):
    """Flow matching over `(B, K, A)` normalised actions (module docstring): an `L1Head`-
    shaped residual MLP on each timestep's hidden states, noisy action and time features."""

    def __init__(
        self,
        dim: int,
        action_dim: int,
        hidden: int,
        steps: int = FLOW_STEPS,
        *,
        per_step: int | None = None,
        dtype="float32",
        param_dtype="float32",
        rngs: nnx.Rngs,
    ):
        self.net = L1Head(
            dim,
            action_dim,
            hidden,
            per_step=per_step,
            extra=action_dim + TIME_DIM,
            dtype=dtype,
            param_dtype=param_dtype,
            rngs=rngs,
        )
        self.steps = steps

    def velocity(self, hidden: jax.Array, x: jax.Array, tau: jax.Array) -> jax.Array:
        """`v(x, tau)` `(B, K, A)` for actions x `(B, K, A)` at times tau `(B,)`."""
        t = jnp.broadcast_to(time_features(tau)[:, None], x.shape[:2] + (TIME_DIM,))
        return self.net(hidden, jnp.concatenate([x.astype(jnp.float32), t], axis=-1))

    def loss(
        self, hidden: jax.Array, target: jax.Array, eps: jax.Array, tau: jax.Array
    ) -> jax.Array:
        """Mean squared error of the velocity at `x_tau = (1 - tau) eps + tau target`
        against `target - eps`; eps `(B, K, A)` noise, tau `(B,)`."""
        x = (1.0 - tau)[:, None, None] * eps + tau[:, None, None] * target
        return jnp.mean((self.velocity(hidden, x, tau) - (target - eps)) ** 2)

    def sample(self, hidden: jax.Array, x0: jax.Array) -> jax.Array:
        """Euler integration of `dx/dtau = v` from `x0 (B, K, A)` at tau 0 to tau 1."""
        b = x0.shape[0]

        def step(x, i):
            tau = jnp.full((b,), i / self.steps, jnp.float32)
            return x + self.velocity(hidden, x, tau) / self.steps, None

        return jax.lax.scan(step, x0.astype(jnp.float32), jnp.arange(self.steps))[0]


def l1_loss(pred: jax.Array, target: jax.Array) -> jax.Array:
    """Mean absolute error over every element of `(B, K, A)` normalised actions."""
    return jnp.abs(pred.astype(jnp.float32) - target.astype(jnp.float32)).mean()


def block_positions(prefix_valid: jax.Array, n_block: int) -> jax.Array:
    """`(B, T + n) int32` RoPE positions `cumsum(valid) - 1` of prefix + block (pads 0)."""
    b = prefix_valid.shape[0]
    valid = jnp.concatenate([prefix_valid.astype(jnp.int32), jnp.ones((b, n_block), jnp.int32)], 1)
    return jnp.maximum(jnp.cumsum(valid, axis=1) - 1, 0).astype(jnp.int32)


class ChunkHead(nnx.Module):
    """The chunked heads' own parameters and their forward over an LLM.

    queries: K*A (or, 'per_step', K) learned query embeddings; proprio: `ProprioProjector`
    (model.proprio); l1: `L1Head` ('l1' only); flow: `FlowHead` ('flow' only). 'parallel'
    reads the LLM's own LM head.
    """

    def __init__(
        self,
        head: str,
        chunk: int,
        action_dim: int,
        dim: int,
        *,
        proprio_dim: int = 0,
        positions: str = "per_dim",
        dtype="float32",
        param_dtype="float32",
        rngs: nnx.Rngs,
    ):
        check_head(head, chunk, proprio_dim > 0, positions)
        if head not in CHUNKED_HEADS:
            raise ValueError(f"ChunkHead is for {CHUNKED_HEADS}; got {head!r}")
        self.head, self.chunk, self.action_dim = head, chunk, action_dim
        self.per_step = positions_per_step(positions, action_dim)
        self.queries = QueryEmbeddings(
            chunk * self.per_step, dim, param_dtype=param_dtype, rngs=rngs
        )
        self.proprio = (
            ProprioProjector(proprio_dim, dim, dtype=dtype, param_dtype=param_dtype, rngs=rngs)
            if proprio_dim
            else None
        )
        kw = dict(per_step=self.per_step, dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        self.l1 = L1Head(dim, action_dim, dim, **kw) if head == "l1" else None
        self.flow = FlowHead(dim, action_dim, dim, **kw) if head == "flow" else None

    @property
    def n_queries(self) -> int:
        return self.chunk * self.per_step

    def hidden(
        self, llm, prefix: jax.Array, prefix_valid: jax.Array, proprio: jax.Array | None = None
    ) -> jax.Array:
        """Final-normed hidden states `(B, n_queries, D)` of the action positions.

        prefix `(B, T, D)` embeddings ([PAD]... [BOS] visual prompt), prefix_valid `(B, T)`;
        proprio `(B, P)` normalised (needed iff the head has a projector).
        """
        b = prefix.shape[0]
        block = [self.queries(b, prefix.dtype)]
        if self.proprio is not None:
            if proprio is None:
                raise ValueError(
                    "this model takes a proprio token (model.proprio=True): pass proprio (B, P)"
                )
            block.insert(0, self.proprio(proprio)[:, None].astype(prefix.dtype))
        block = jnp.concatenate(block, axis=1)
        n = block.shape[1]
        embeds = jnp.concatenate([prefix, block], axis=1)
        out = llm(
            embeds,
            block_positions(prefix_valid, n),
            mask=action_block_mask(prefix_valid, n),
            return_hidden=True,
        )
        return out[:, -self.n_queries :]

    def predict(self, llm, hidden: jax.Array, action_tokenizer) -> jax.Array:
        """`(B, K, A)` normalised actions in [-1, 1] from the action positions' hidden states:
        'parallel' the constrained argmax's bin centres, 'l1' the regression, 'flow' the
        sampler from x_0 = 0; the last two clipped to the range BOUNDS_Q99 targets span."""
        b = hidden.shape[0]
        if self.head == "parallel":
            ids = self.action_ids(llm, hidden, action_tokenizer)
            return action_tokenizer.decode_jnp(ids).reshape(b, self.chunk, self.action_dim)
        if self.head == "flow":
            x0 = jnp.zeros((b, self.chunk, self.action_dim), jnp.float32)
            return jnp.clip(self.flow.sample(hidden, x0), -1.0, 1.0)
        return jnp.clip(self.l1(hidden), -1.0, 1.0)

    @staticmethod
    def action_ids(llm, hidden: jax.Array, action_tokenizer) -> jax.Array:
        """`(B, n) int32` argmax over the action id range of the LM head at each position."""
        lo, hi = action_tokenizer.first_id, action_tokenizer.vocab_size
        logits = llm.logits(hidden, vocab=(lo, hi))  # reads only those rows of the head
        return (jnp.argmax(logits, axis=-1) + lo).astype(jnp.int32)

    def loss(
        self,
        llm,
        hidden: jax.Array,
        target: jax.Array,
        action_tokenizer,
        rng: jax.Array | None = None,
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """Loss and metrics against `target (B, K, A)` normalised actions.

        'parallel': mean cross-entropy (full vocabulary, as OpenVLA) of the K*A target
        tokens; metrics `action_accuracy` over all of them and `l1` between decoded
        prediction and target bins. 'l1': the L1 of the regression (`l1_loss`), `l1` too.
        'flow': `FlowHead.loss` with noise and times drawn from `rng`; `l1` of the sampler's
        actions. All give `pred_actions (B, K, A)` normalised, for callers that unnormalise.
        """
        b = hidden.shape[0]
        target = target.reshape(b, self.chunk, self.action_dim).astype(jnp.float32)
        if self.head == "flow":
            if rng is None:
                raise ValueError("the flow head's loss draws noise: pass rng")
            k_eps, k_tau = jax.random.split(rng)
            loss = self.flow.loss(
                hidden,
                target,
                jax.random.normal(k_eps, target.shape),
                jax.random.uniform(k_tau, (b,)),
            )
            pred = self.predict(llm, hidden, action_tokenizer)
            return loss, {"loss": loss, "l1": l1_loss(pred, target), "pred_actions": pred}
        if self.head == "l1":
            pred = self.l1(hidden)
            loss = l1_loss(pred, target)
            return loss, {"loss": loss, "l1": loss, "pred_actions": pred}
        tgt_ids = action_tokenizer.encode_jnp(target).reshape(b, -1)  # (B, K*A)
        logits = llm.logits(hidden)
        logp = jax.nn.log_softmax(logits, axis=-1)
        nll = -jnp.take_along_axis(logp, tgt_ids[..., None], axis=-1)[..., 0]
        lo, hi = action_tokenizer.first_id, action_tokenizer.vocab_size
        pred_ids = (jnp.argmax(logits[..., lo:hi], axis=-1) + lo).astype(jnp.int32)  # as action_ids
        pred = action_tokenizer.decode_jnp(pred_ids)
        l1 = jnp.abs(pred - action_tokenizer.decode_jnp(tgt_ids)).mean()
        return nll.mean(), {
            "loss": nll.mean(),
            "action_accuracy": (pred_ids == tgt_ids).mean(),
            "l1": l1,
            "pred_actions": pred.reshape(b, self.chunk, self.action_dim),
        }


# ---------------------------------------------------------------------------- executor
@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ChunkBuffer:
    """The chunks a batch of envs executes (a pytree carried by the rollout's loop).

    chunks: `(N, B, K, A) float32`, ring buffer of the last N planned chunks.
    plan_t: `(N,) int32`, the step each was planned at (-1: empty). All envs of a rollout
      step in lockstep, so one plan time serves the batch.
    """

    chunks: jax.Array
    plan_t: jax.Array


def buffer_slots(chunk: int, execute: int, ensemble: bool) -> int:
    """Chunks to keep: every chunk still covering the current step when ensembling
    (`ceil(K / execute)`), else just the newest."""
    return math.ceil(chunk / execute) if ensemble else 1


def check_execute(chunk: int, execute: int) -> None:
    if not 1 <= execute <= chunk:
        raise ValueError(f"--execute must be in [1, action_chunk={chunk}]; got {execute}")


def init_buffer(slots: int, batch: int, chunk: int, action_dim: int) -> ChunkBuffer:
    return ChunkBuffer(
        jnp.zeros((slots, batch, chunk, action_dim), jnp.float32), jnp.full((slots,), -1, jnp.int32)
    )


def push_chunk(buf: ChunkBuffer, chunk: jax.Array, t: jax.Array, execute: int) -> ChunkBuffer:
    """Stores `chunk (B, K, A)` planned at step `t` (a multiple of `execute`) in slot
    `(t / execute) mod N`, overwriting the oldest."""
    slot = (t // execute) % buf.plan_t.shape[0]
    return ChunkBuffer(
        buf.chunks.at[slot].set(chunk.astype(jnp.float32)),
        buf.plan_t.at[slot].set(jnp.asarray(t, jnp.int32)),
    )


def chunk_action(
    buf: ChunkBuffer, t: jax.Array, execute: int, ensemble_coef: float | None = None
) -> jax.Array:
    """The action `(B, A)` for step `t`.

    Without ensembling: the newest chunk's entry `t - plan_t`. With `ensemble_coef` m:
    ACT's temporal ensemble over the chunks whose window `[plan_t, plan_t + K)` covers t,
    weights `exp(-m * i)` normalised, i = 0 for the oldest (chunks are planned `execute`
    steps apart, so i = (plan_t - oldest plan_t) / execute).
    """
    k = buf.chunks.shape[2]
    age = t - buf.plan_t  # (N,)
    covers = (buf.plan_t >= 0) & (age >= 0) & (age < k)
    if ensemble_coef is None:
        newest = jnp.argmax(jnp.where(covers, buf.plan_t, -1))
        w = (jnp.arange(buf.plan_t.shape[0]) == newest).astype(jnp.float32)
    else:
        # exp(-m i) up to a common factor: exp(m * age / execute), older = heavier. The
        # exponent is at most m (K - 1) / execute: no overflow.
        w = jnp.where(covers, jnp.exp(ensemble_coef * age.astype(jnp.float32) / execute), 0.0)
    entry = jnp.clip(age, 0, k - 1)
    picked = jnp.take_along_axis(buf.chunks, entry[:, None, None, None], axis=2)[:, :, 0]
    return jnp.einsum("n,nba->ba", w, picked) / jnp.sum(w)


def snap_gripper(actions: jax.Array, levels: tuple[float, ...]) -> jax.Array:
    """actions `(..., A)` with the last dimension (the gripper command) replaced by the
    nearest of `levels` (ties: the first). Where ensembled chunks disagree the executed
    command lies between open and closed; the levels decide when the jaws close fully.
    OpenVLA-OFT binarises LIBERO's gripper (-1, 1); the simulator's expert commands -1, 0.3
    (pushing) and 1. No levels: unchanged."""
    if not levels:
        return actions
    lv = jnp.asarray(levels, actions.dtype)
    g = actions[..., -1:]
    nearest = lv[jnp.argmin(jnp.abs(g - lv), axis=-1)]
    return actions.at[..., -1].set(nearest)


__all__ = [
    "ACTION_HEADS",
    "CHUNKED_HEADS",
    "ACTION_POSITIONS",
    "PER_STEP_HEADS",
    "positions_per_step",
    "PROPRIO_DIM",
    "check_head",
    "action_block_mask",
    "block_positions",
    "ChunkHead",
    "QueryEmbeddings",
    "ProprioProjector",
    "L1Head",
    "FlowHead",
    "time_frequencies",
    "time_features",
    "l1_loss",
    "ChunkBuffer",
    "buffer_slots",
    "check_execute",
    "init_buffer",
    "push_chunk",
    "chunk_action",
    "snap_gripper",
]
