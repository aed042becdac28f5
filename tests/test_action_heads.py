"""Chunked action heads against hand-built / numpy float64 references: the action block's
attention mask, parallel decoding against an independently assembled full forward, the L1
head's forward, loss and de-normalisation."""

import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from oat_jax import actions as A
from oat_jax.models import action_heads as H
from oat_jax.models.llama import Llama, llama_config

V_TEXT = 300  # action ids 44 .. 299 of a 320-row embedding
K, AD = 2, 7


def _mask_by_hand(prefix_valid, n_block):
    b, t = prefix_valid.shape
    n = t + n_block
    m = np.zeros((b, n, n), bool)
    for r in range(b):
        for q in range(n):
            for s in range(n):
                key_real = s >= t or prefix_valid[r, s]
                if q == s:
                    m[r, q, s] = True
                elif key_real and (s <= q or (q >= t and s >= t)):
                    m[r, q, s] = True
    return m


def test_action_block_mask_against_hand_built():
    valid = np.array([[0, 0, 1, 1, 1], [1, 1, 1, 1, 1], [0, 0, 0, 0, 1]], bool)
    got = np.asarray(H.action_block_mask(jnp.asarray(valid), 3))
    assert got.shape == (3, 1, 8, 8)
    np.testing.assert_array_equal(got[:, 0], _mask_by_hand(valid, 3))
    # spot checks written out: the first action query sees the last one (bidirectional),
    # a prompt token does not see the block, nobody sees a pad but the pad itself.
    assert got[0, 0, 5, 7] and not got[0, 0, 4, 5] and not got[0, 0, 6, 1] and got[0, 0, 1, 1]


def _tiny():
    cfg = llama_config("llama-tiny-test", vocab_size=320, dtype="float32")
    llm = Llama(cfg, rngs=nnx.Rngs(0))
    tok = A.ActionTokenizer(V_TEXT, 256)
    return llm, tok


def _prefix(llm, b=2, t=6, pads=(2, 0), seed=1):
    rng = np.random.default_rng(seed)
    emb = rng.normal(size=(b, t, llm.cfg.hidden_size)).astype(np.float32)
    valid = np.ones((b, t), bool)
    for r, p in enumerate(pads):
        valid[r, :p] = False
    return emb, valid


@pytest.mark.parametrize("proprio", [False, True])
def test_parallel_decoding_equals_a_full_forward_assembled_independently(proprio):
    llm, tok = _tiny()
    d = llm.cfg.hidden_size
    head = H.ChunkHead("parallel", K, AD, d, proprio_dim=5 if proprio else 0, rngs=nnx.Rngs(3))
    emb, valid = _prefix(llm)
    p = np.random.default_rng(2).normal(size=(2, 5)).astype(np.float32) if proprio else None
    got = np.asarray(
        head.predict(
            llm,
            head.hidden(
                llm, jnp.asarray(emb), jnp.asarray(valid), None if p is None else jnp.asarray(p)
            ),
            tok,
        )
    )
    assert got.shape == (2, K, AD)

    # Reference: the sequence, positions and mask built here in numpy, one plain forward.
    q = np.asarray(head.queries.embedding[...])
    block = [np.broadcast_to(q, (2,) + q.shape)]
    if proprio:
        block.insert(0, np.asarray(head.proprio(jnp.asarray(p)))[:, None])
    block = np.concatenate(block, 1)
    n = block.shape[1]
    seq = np.concatenate([emb, block], 1)
    full_valid = np.concatenate([valid, np.ones((2, n), bool)], 1)
    pos = np.maximum(np.cumsum(full_valid, 1) - 1, 0).astype(np.int32)
    mask = _mask_by_hand(valid, n)[:, None]
    logits = np.asarray(llm(jnp.asarray(seq), jnp.asarray(pos), mask=jnp.asarray(mask)))
    ids = np.argmax(logits[:, -K * AD :, tok.first_id : tok.vocab_size], -1) + tok.first_id
    want = tok.decode(ids).reshape(2, K, AD)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)


def test_action_block_attends_bidirectionally_and_ignores_padding():
    llm, _ = _tiny()
    head = H.ChunkHead("l1", K, AD, llm.cfg.hidden_size, rngs=nnx.Rngs(3))
    emb, valid = _prefix(llm, pads=(0, 0))
    h0 = np.asarray(head.hidden(llm, jnp.asarray(emb), jnp.asarray(valid)))
    # more left padding (pads hold junk): the same hidden states
    junk = np.random.default_rng(5).normal(size=(2, 3, emb.shape[2])).astype(np.float32)
    emb_p = np.concatenate([junk, emb], 1)
    valid_p = np.concatenate([np.zeros((2, 3), bool), valid], 1)
    h1 = np.asarray(head.hidden(llm, jnp.asarray(emb_p), jnp.asarray(valid_p)))
    np.testing.assert_allclose(h1, h0, atol=1e-5)
    # the last query's embedding reaches the first action position (bidirectional block)
    e = head.queries.embedding[...]
    head.queries.embedding[...] = e.at[-1].add(1.0)
    h2 = np.asarray(head.hidden(llm, jnp.asarray(emb), jnp.asarray(valid)))
    assert np.abs(h2[:, 0] - h0[:, 0]).max() > 1e-4


def _layer_norm(x, scale, bias, eps=1e-6):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * scale + bias


def test_l1_head_forward_loss_and_denormalisation_against_numpy_float64():
    d = 8
    head = H.L1Head(d, AD, 16, blocks=2, rngs=nnx.Rngs(0))
    rng = np.random.default_rng(0)
    hidden = rng.normal(size=(3, K * AD, d)).astype(np.float32)
    target = rng.uniform(-1, 1, size=(3, K, AD)).astype(np.float32)
    got = np.asarray(head(jnp.asarray(hidden)))

    f64 = lambda v: np.asarray(v[...], np.float64)
    lin = lambda x, m: x @ f64(m.kernel) + f64(m.bias)
    x = hidden.astype(np.float64).reshape(3, K, AD * d)
    x = np.maximum(
        lin(_layer_norm(x, f64(head.norm_in.scale), f64(head.norm_in.bias)), head.fc_in), 0
    )
    for blk in head.blocks:
        x = x + np.maximum(lin(_layer_norm(x, f64(blk.norm.scale), f64(blk.norm.bias)), blk.fc), 0)
    want = lin(_layer_norm(x, f64(head.norm_out.scale), f64(head.norm_out.bias)), head.fc_out)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(
        float(H.l1_loss(jnp.asarray(got), jnp.asarray(target))),
        np.abs(want - target).mean(),
        rtol=1e-5,
    )

    # de-normalisation: clip to [-1, 1], then BOUNDS_Q99's inverse where masked
    raw = rng.normal(size=(500, AD)) * np.arange(1, AD + 1)
    raw[:, -1] = np.sign(raw[:, -1])
    stats = A.compute_norm_stats(raw)
    y = np.clip(want * 3, -1, 1)
    lo, hi = np.quantile(raw, 0.01, 0), np.quantile(raw, 0.99, 0)
    ref = np.where(np.arange(AD) < AD - 1, 0.5 * (y + 1) * (hi - lo) + lo, y)
    got_raw = np.asarray(
        A.unnormalize(jnp.clip(jnp.asarray(want * 3, jnp.float32), -1, 1), stats, xp=jnp)
    )
    np.testing.assert_allclose(got_raw, ref, rtol=1e-5, atol=1e-5)


def test_chunk_head_losses_against_numpy():
    llm, tok = _tiny()
    rng = np.random.default_rng(4)
    hidden = jnp.asarray(rng.normal(size=(2, K * AD, llm.cfg.hidden_size)).astype(np.float32))
    target = rng.uniform(-1, 1, size=(2, K, AD)).astype(np.float32)
    par = H.ChunkHead("parallel", K, AD, llm.cfg.hidden_size, rngs=nnx.Rngs(1))
    loss, m = par.loss(llm, hidden, jnp.asarray(target), tok)
    logits = np.asarray(llm.logits(hidden), np.float64)
    ids = tok.encode(target).reshape(2, -1)
    lse = np.log(np.exp(logits - logits.max(-1, keepdims=True)).sum(-1)) + logits.max(-1)
    nll = lse - np.take_along_axis(logits, ids[..., None], -1)[..., 0]
    np.testing.assert_allclose(float(loss), nll.mean(), rtol=1e-5)
    pred = np.argmax(logits[..., tok.first_id : tok.vocab_size], -1) + tok.first_id
    np.testing.assert_allclose(float(m["action_accuracy"]), (pred == ids).mean())
    np.testing.assert_allclose(
        float(m["l1"]), np.abs(tok.decode(pred) - tok.decode(ids)).mean(), rtol=1e-5
    )
    l1 = H.ChunkHead("l1", K, AD, llm.cfg.hidden_size, rngs=nnx.Rngs(1))
    loss, m = l1.loss(llm, hidden, jnp.asarray(target), tok)
    np.testing.assert_allclose(
        float(loss), np.abs(np.asarray(l1.l1(hidden)) - target).mean(), rtol=1e-5
    )


def _mlp64(net, x):
    """L1Head's forward in numpy float64 on per-timestep inputs x (B, K, F)."""
    f64 = lambda v: np.asarray(v[...], np.float64)
    lin = lambda x, m: x @ f64(m.kernel) + f64(m.bias)
    x = np.maximum(lin(_layer_norm(x, f64(net.norm_in.scale), f64(net.norm_in.bias)), net.fc_in), 0)
    for blk in net.blocks:
        x = x + np.maximum(lin(_layer_norm(x, f64(blk.norm.scale), f64(blk.norm.bias)), blk.fc), 0)
    return lin(_layer_norm(x, f64(net.norm_out.scale), f64(net.norm_out.bias)), net.fc_out)


def _time64(tau, dim=H.TIME_DIM):
    # pi0's periods 4e-3 .. 4; the angle tau * w rounded to float32 as the model's is
    # (at w ~ 1600 a float64 angle would differ by 1e-4 rad from any float32 one)
    w = (2 * np.pi / (4e-3 * 1000.0 ** np.linspace(0, 1, dim // 2))).astype(np.float32)
    ang = (np.float32(tau)[:, None] * w).astype(np.float64)
    return np.concatenate([np.sin(ang), np.cos(ang)], -1)


def test_flow_head_loss_and_euler_sampler_against_numpy_float64():
    d, b = 8, 3
    head = H.FlowHead(d, AD, 16, steps=4, rngs=nnx.Rngs(0))
    rng = np.random.default_rng(1)
    hidden = rng.normal(size=(b, K * AD, d)).astype(np.float32)
    target = rng.uniform(-1, 1, size=(b, K, AD)).astype(np.float32)
    eps = rng.normal(size=(b, K, AD)).astype(np.float32)
    tau = np.array([0.0, 0.3, 0.9], np.float32)
    h64 = hidden.astype(np.float64).reshape(b, K, AD * d)

    def v64(x, t):
        feats = np.broadcast_to(_time64(t)[:, None], (b, K, H.TIME_DIM))
        return _mlp64(head.net, np.concatenate([h64, x, feats], -1))

    x = (1 - tau[:, None, None]) * eps + tau[:, None, None] * target
    want = np.mean((v64(x.astype(np.float64), tau) - (target - eps)) ** 2)
    got = float(
        head.loss(jnp.asarray(hidden), jnp.asarray(target), jnp.asarray(eps), jnp.asarray(tau))
    )
    np.testing.assert_allclose(got, want, rtol=1e-4)
    # Euler from x_0 = 0: x <- x + v(x, i / 4) / 4, i = 0..3
    xs = np.zeros((b, K, AD))
    for i in range(4):
        xs = xs + v64(xs, np.full(b, i / 4, np.float32)) / 4
    got = np.asarray(head.sample(jnp.asarray(hidden), jnp.zeros((b, K, AD))))
    np.testing.assert_allclose(got, xs, rtol=1e-4, atol=1e-5)


def test_bad_head_configs_are_named():
    with pytest.raises(ValueError, match="action_chunk"):
        H.check_head("tokens", 4, False)
    with pytest.raises(ValueError, match="action_head"):
        H.check_head("diffusion", 4, False)
    with pytest.raises(ValueError, match="proprio"):
        H.check_head("tokens", 1, True)
    with pytest.raises(ValueError, match="action_head"):
        H.check_head("mlp", 1, False)
    with pytest.raises(ValueError, match="action_positions must be one of"):
        H.check_head("l1", 4, False, "per_token")
    with pytest.raises(ValueError, match="'per_step' is for the 'l1' and 'flow' heads"):
        H.check_head("parallel", 4, False, "per_step")


@pytest.mark.parametrize("head", ["l1", "flow"])
def test_per_step_queries_are_one_position_per_timestep(head):
    """`action_positions='per_step'`: K query positions, each timestep's MLP input its one
    hidden state (the numpy float64 MLP on `hidden` as `(B, K, D)`), against 'per_dim''s
    K*A positions; the forward over the LLM gives K hidden states, the block after the
    prefix, in the same attention layout."""
    llm, tok = _tiny()
    d = llm.cfg.hidden_size
    step = H.ChunkHead(head, K, AD, d, positions="per_step", rngs=nnx.Rngs(2))
    dims = H.ChunkHead(head, K, AD, d, rngs=nnx.Rngs(2))
    assert (step.n_queries, dims.n_queries) == (K, K * AD)
    assert step.queries.embedding[...].shape == (K, d)
    net = step.l1 if head == "l1" else step.flow.net
    assert net.fc_in.kernel[...].shape[0] == d + (0 if head == "l1" else AD + H.TIME_DIM)
    rng = np.random.default_rng(5)
    prefix = jnp.asarray(rng.normal(size=(2, 6, d)).astype(np.float32))
    valid = jnp.asarray(np.array([[0, 1, 1, 1, 1, 1], [1] * 6], bool))
    hidden = step.hidden(llm, prefix, valid)
    assert hidden.shape == (2, K, d)
    # the same LLM call, assembled here: prefix + the K queries, block mask, positions
    embeds = jnp.concatenate([prefix, step.queries(2, prefix.dtype)], 1)
    full = llm(
        embeds,
        H.block_positions(valid, K),
        mask=H.action_block_mask(valid, K),
        return_hidden=True,
    )
    np.testing.assert_allclose(np.asarray(hidden), np.asarray(full[:, -K:]), rtol=1e-5, atol=1e-6)
    if head == "l1":
        want = _mlp64(step.l1, np.asarray(hidden, np.float64))
        np.testing.assert_allclose(np.asarray(step.l1(hidden)), want, rtol=1e-4, atol=1e-5)
        target = rng.uniform(-1, 1, size=(2, K, AD)).astype(np.float32)
        loss, _ = step.loss(llm, hidden, jnp.asarray(target), tok)
        np.testing.assert_allclose(float(loss), np.abs(want - target).mean(), rtol=1e-4)
    else:
        pred = step.predict(llm, hidden, tok)
        assert pred.shape == (2, K, AD) and np.all(np.abs(np.asarray(pred)) <= 1)


def test_flops_and_sequence_count_the_query_positions_of_each_layout():
    """The LLM's sequence in the FLOP table: text + visual + proprio + K*A queries
    ('per_dim') or K ('per_step'), K = 8, A = 7 by hand; `num_action_positions` is 0 for
    OpenVLA's tokens."""
    from oat_jax.models import vla as vla_lib
    from oat_jax.train import flops

    def cfg(**kw):
        return vla_lib.VLAConfig(
            vision="vit-tiny-test", image_size=64, llm="llama-tiny-test", vocab_size=320, **kw
        )

    dims = cfg(action_head="l1", action_chunk=8, proprio=True)
    step = cfg(action_head="l1", action_chunk=8, proprio=True, action_positions="per_step")
    assert (dims.num_action_positions, step.num_action_positions) == (56, 8)
    assert cfg().num_action_positions == 0
    for c, n in ((dims, 56), (step, 8)):
        comps, over = flops.vla_components(c, 20, 16)
        llm = next(x for x in comps if x.prefix == "llm")
        assert llm.tokens == 20 + 16 + 1 + n and over["llm/lm_head"] == 0
