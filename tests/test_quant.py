"""The decoding layout of the weights: int8 weight-only quantisation (oat_jax/models/quant.py)
against a float64 numpy reference of the same quantisation, the tokens of a quantised tiny
VLA against its bf16 tokens, and the fused q/k/v and gate/up projections
(`llama.fuse_projections`, `policy.inference_model`) against the separate ones."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from oat_jax import text
from oat_jax.models import lora as lora_lib
from oat_jax.models import quant
from oat_jax.models import vla as vla_lib
from oat_jax.observation import Observation


def np_quantize(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The definition in float64: per output column s = max|w| / 127, q = round(w / s)."""
    w = w.astype(np.float64)
    amax = np.abs(w).max(axis=-2)
    s = np.where(amax > 0, amax / 127.0, 1.0)
    return np.clip(np.round(w / s[..., None, :]), -127, 127), s


def test_quantize_and_matmul_equal_float64_reference():
    rng = np.random.default_rng(0)
    w = rng.normal(0, 0.02, (48, 40)).astype(np.float32)
    w[:, 3] = 0.0  # an all-zero output channel
    x = rng.normal(size=(5, 48)).astype(np.float32)
    q, s = quant.quantize_int8(jnp.asarray(w))
    assert q.dtype == jnp.int8 and s.dtype == jnp.float32 and s.shape == (40,)
    want_q, want_s = np_quantize(w)
    np.testing.assert_array_equal(np.asarray(q), want_q)
    np.testing.assert_allclose(np.asarray(s), want_s, rtol=1e-7)
    assert np.abs(np.asarray(q)).max(axis=0)[[0, 1, 2, 4]].tolist() == [127] * 4
    assert float(s[3]) == 1.0 and not np.asarray(q)[:, 3].any()
    ref = x.astype(np.float64) @ (want_q * want_s)
    layer = quant.Int8Linear(q, s, dtype="float32")
    np.testing.assert_allclose(np.asarray(layer(jnp.asarray(x))), ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        np.asarray(layer.columns(jnp.asarray(x), 5, 17)), ref[:, 5:17], rtol=1e-5, atol=1e-6
    )
    # bf16 compute: q is exact in bf16, only x's rounding and the output's remain.
    y16 = quant.Int8Linear(q, s, dtype="bfloat16")(jnp.asarray(x))
    assert y16.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(y16, np.float64), ref, rtol=2e-2, atol=2e-3)
    # Quantisation error bound: |w - q s| <= s / 2 per element.
    assert np.all(np.abs(w - want_q * want_s) <= want_s / 2 + 1e-12)


def test_int8_gemv_is_a_multiply_reduce_equal_to_the_reference():
    """int8-gemv: up to GEMV_MAX_ROWS rows the product is a float32 multiply-reduce (no
    dot_general in the program, so no bf16 copy of the kernel), equal to the float64
    reference of the quantised weights as closely as the matmul is; more rows take a matmul
    on the transposed kernel, equal to the reference as closely."""
    rng = np.random.default_rng(3)
    w = rng.normal(0, 0.02, (64, 24)).astype(np.float32)
    q, s = quant.quantize_int8(jnp.asarray(w))
    want_q, want_s = np_quantize(w)
    gemv = quant.Int8Linear(q, s, dtype="bfloat16", gemv=True)
    dot = quant.Int8Linear(q, s, dtype="bfloat16")
    # Stored (out, in): the sum over `in` runs along contiguous memory.
    np.testing.assert_array_equal(np.asarray(gemv.kernel[...]), want_q.T)
    np.testing.assert_array_equal(np.asarray(gemv.kernel_in_out()), want_q)
    n = quant.GEMV_MAX_ROWS
    for shape in [(1, 64), (2, 1, 64), (n, 64)]:  # a decode step's rows: one per batch row
        x = jnp.asarray(rng.normal(size=shape), jnp.bfloat16)
        prims = {e.primitive.name for e in jax.make_jaxpr(gemv)(x).jaxpr.eqns}
        assert "dot_general" not in prims and "reduce_sum" in prims, prims
        ref = np.asarray(x, np.float64) @ (want_q * want_s)  # x as the layer sees it (bf16)
        y = gemv(x)
        assert y.dtype == jnp.bfloat16 and y.shape == shape[:-1] + (24,)
        # Products exact in float32, summed in float32, then one bf16 rounding of the output.
        np.testing.assert_allclose(np.asarray(y, np.float64), ref, rtol=8e-3, atol=1e-5)
        np.testing.assert_allclose(
            np.asarray(y, np.float32), np.asarray(dot(x), np.float32), rtol=8e-3, atol=1e-5
        )
        np.testing.assert_allclose(
            np.asarray(gemv.columns(x, 4, 9), np.float64), ref[..., 4:9], rtol=8e-3, atol=1e-5
        )
    x = jnp.asarray(rng.normal(size=(n + 1, 64)), jnp.bfloat16)
    assert "dot_general" in {e.primitive.name for e in jax.make_jaxpr(gemv)(x).jaxpr.eqns}
    np.testing.assert_allclose(
        np.asarray(gemv(x), np.float32), np.asarray(dot(x), np.float32), rtol=8e-3, atol=1e-5
    )
    np.testing.assert_allclose(
        np.asarray(gemv(x), np.float64),
        np.asarray(x, np.float64) @ (want_q * want_s),
        rtol=8e-3,
        atol=1e-5,
    )


def test_w8a8_is_an_integer_matmul_equal_to_the_reference():
    """w8a8: each row of x quantised with its own scale max|x| / 127, an int8 x int8 matmul
    accumulated in int32 (exact: the float64 sum of the same integers), rescaled by the row's
    and the output channel's scales; an all-zero row gives zeros. The kernel is stored
    (out, in)."""
    rng = np.random.default_rng(5)
    w = rng.normal(0, 0.02, (64, 24)).astype(np.float32)
    x = rng.normal(size=(3, 64)).astype(np.float32) * np.array([[1.0], [30.0], [0.0]])
    q, s = quant.quantize_int8(jnp.asarray(w))
    want_q, want_s = np_quantize(w)
    amax = np.abs(x.astype(np.float64)).max(-1)
    sx = np.where(amax > 0, amax / 127.0, 1.0)
    xq = np.clip(np.round(x / sx[:, None]), -127, 127)
    got_xq, got_sx = quant.quantize_rows(jnp.asarray(x))
    assert got_xq.dtype == jnp.int8 and got_sx.shape == (3,)
    np.testing.assert_array_equal(np.asarray(got_xq), xq)
    np.testing.assert_allclose(np.asarray(got_sx), sx, rtol=1e-7)
    layer = quant.Int8Linear(q, s, dtype="float32", a8=True)
    assert layer.format == "w8a8" and layer.transposed
    np.testing.assert_array_equal(np.asarray(layer.kernel[...]), want_q.T)
    prims = {e.primitive.name for e in jax.make_jaxpr(layer)(jnp.asarray(x)).jaxpr.eqns}
    assert "dot_general" in prims
    ref = (xq @ want_q) * sx[:, None] * want_s
    y = layer(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(y, np.float64), ref, rtol=1e-6, atol=1e-7)
    assert not np.asarray(y)[2].any()
    np.testing.assert_allclose(
        np.asarray(layer.columns(jnp.asarray(x), 4, 9), np.float64), ref[:, 4:9], rtol=1e-6
    )
    # Against the unquantised product: each activation is off by at most sx / 2.
    bound = sx[:, None] / 2 * np.abs(want_q * want_s).sum(0) + 1e-9
    assert np.all(np.abs(ref - x.astype(np.float64) @ (want_q * want_s)) <= bound)
    with pytest.raises(ValueError, match="pick one"):
        quant.Int8Linear(q, s, dtype="float32", gemv=True, a8=True)


@pytest.mark.parametrize("fmt", ["int8", "int8-gemv", "w8a8"])
def test_int8_concat_is_the_layers_side_by_side(fmt):
    """`Int8Linear.concat` (fused q/k/v, gate/up): the joined kernel and scales are the
    layers' own along the output axis, in the first layer's format, and its output is their
    outputs concatenated (for w8a8, of the same per-row quantised x: the row scale does not
    depend on the output columns); mixed formats or input sizes are refused."""
    rng = np.random.default_rng(4)
    ws = [rng.normal(0, 0.02, (32, n)).astype(np.float32) for n in (8, 4, 12)]
    kw = {"gemv": fmt == "int8-gemv", "a8": fmt == "w8a8"}
    layers = [
        quant.Int8Linear(*quant.quantize_int8(jnp.asarray(w)), dtype="float32", **kw) for w in ws
    ]
    joined = quant.Int8Linear.concat(layers)
    assert joined.format == fmt and (joined.in_features, joined.out_features) == (32, 24)
    want = [np_quantize(w) for w in ws]
    np.testing.assert_array_equal(
        np.asarray(joined.kernel_in_out()), np.concatenate([q for q, _ in want], -1)
    )
    np.testing.assert_allclose(
        np.asarray(joined.scale[...]), np.concatenate([s for _, s in want]), rtol=1e-7
    )
    x = jnp.asarray(rng.normal(size=(3, 32)), jnp.float32)
    xs = np.asarray(x, np.float64)
    if fmt == "w8a8":
        sx = np.abs(xs).max(-1, keepdims=True) / 127.0
        xs = np.clip(np.round(xs / sx), -127, 127) * sx
    ref = xs @ np.concatenate([q * s for q, s in want], -1)
    np.testing.assert_allclose(np.asarray(joined(x)), ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        np.asarray(joined(x)),
        np.concatenate([np.asarray(m(x)) for m in layers], -1),
        rtol=1e-5,
        atol=1e-6,
    )
    other_fmt = "int8" if fmt != "int8" else "w8a8"
    other = quant.Int8Linear(
        *quant.quantize_int8(jnp.asarray(ws[0])),
        dtype="float32",
        gemv=other_fmt == "int8-gemv",
        a8=other_fmt == "w8a8",
    )
    with pytest.raises(ValueError, match="one format and input size"):
        quant.Int8Linear.concat([layers[0], other])


def test_stacked_kernels_get_per_layer_scales():
    rng = np.random.default_rng(1)
    w = rng.normal(size=(3, 16, 8)).astype(np.float32) * np.array([1.0, 5.0, 0.1])[:, None, None]
    q, s = quant.quantize_int8(jnp.asarray(w))
    want_q, want_s = np_quantize(w)
    assert q.shape == (3, 16, 8) and s.shape == (3, 8)
    np.testing.assert_array_equal(np.asarray(q), want_q)
    np.testing.assert_allclose(np.asarray(s), want_s, rtol=1e-7)
    with pytest.raises(ValueError, match="needs a .* kernel; got shape"):
        quant.quantize_int8(jnp.ones(4))


@pytest.fixture(scope="module")
def tok():
    return text.Tokenizer.train_local(
        ["pick up the red cube", "put the ball in the tray", "stack the cube on the block"]
    )


def _cfg(tok, **kw):
    vocab = -(-tok.vocab_size // 64) * 64
    return vla_lib.VLAConfig(
        vision="vit-tiny-test",
        image_size=64,
        llm="llama-tiny-test",
        vocab_size=vocab,
        visual_tokenizer="oat",
        dtype="bfloat16",
        param_dtype="bfloat16",
        **kw,
    )


def _obs(tok, cfg, b, seed):
    """A batch of b observations with random prompts; returns it and the prompts."""
    rng = np.random.default_rng(seed)
    words = ["pick", "up", "the", "red", "cube", "put", "ball", "in", "tray", "stack", "on"]
    prompts = [" ".join(rng.choice(words, rng.integers(3, 8))) for _ in range(b)]
    t = tok.inference_tokens(prompts, 24)
    masks = rng.dirichlet(np.ones(cfg.n_slots), (b, 64)).transpose(0, 2, 1)
    obs = Observation(
        images=jnp.asarray(rng.integers(0, 256, (b, 64, 64, 3)), jnp.uint8),
        ids=jnp.asarray(t["ids"]),
        attn_mask=jnp.asarray(t["attn_mask"]),
        object_masks=jnp.asarray(masks, jnp.float32),
        gripper_kp=jnp.asarray(rng.uniform(0, 64, (b, 2)), jnp.float32),
        gripper_valid=jnp.ones((b,), bool),
    )
    return obs, prompts


def test_quantized_vla_tokens_agree_with_bf16(tok):
    """A held-out batch of 64 observations (not used to build anything): each of the 448
    action-token decisions, given the bf16 model's own tokens before it (teacher forcing),
    agrees with bf16's on >= 99 %. Free-running decoding is not the measure: one flipped
    token changes every later token's context, and on a random model's near-flat logits
    bf16's cached decoding and its own uncached forward already differ on up to 0.5 %."""
    cfg = _cfg(tok)
    model = vla_lib.build_vla(cfg, seed=0)
    q_model = quant.quantized(model)
    # Every LLM linear but the head is int8; the original model is untouched.
    linears = {
        ".".join(map(str, p)): type(m).__name__
        for p, m in nnx.iter_modules(q_model.llm)
        if isinstance(m, (nnx.Linear, quant.Int8Linear))
    }
    assert linears.pop("lm_head") == "Linear" and set(linears.values()) == {"Int8Linear"}
    assert len(linears) == 7 * cfg.llm_config.num_layers
    assert all(
        type(m) is nnx.Linear for p, m in nnx.iter_modules(model.llm) if isinstance(m, nnx.Linear)
    )
    at = tok.action_tokenizer
    lo, hi = at.first_id, at.vocab_size
    obs, prompts = _obs(tok, cfg, 64, seed=11)
    ref = np.asarray(nnx.jit(lambda m, o: m.generate(o, at))(model, obs))
    rows = tok.training_tokens(prompts, ref, max_len=40)
    forced = obs.replace(**{k: jnp.asarray(v) for k, v in rows.items()})
    decide = nnx.jit(lambda m, o: jnp.argmax(m(o)["logits"][:, :7, lo:hi], -1) + lo)
    want, got = np.asarray(decide(model, forced)), np.asarray(decide(q_model, forced))
    assert at.is_action_id(got).all()
    agree = float((want == got).mean())
    assert agree >= 0.99, agree
    # Its weights are what the LLM's forward reads: zeroing the quantised MLP kernels
    # moves the decisions past the 1 % (at this init the blocks add little to the residual
    # stream, which is why it is a floor for a correct quantisation, not a proof).
    for block in q_model.llm.layers:
        block.mlp.down_proj.kernel.set_value(jnp.zeros_like(block.mlp.down_proj.kernel[...]))
    assert float((np.asarray(decide(q_model, forced)) == want).mean()) < 0.97


def test_lora_is_merged_before_quantisation(tok):
    """A LoRA VLA quantises its merged kernels: the int8 copy equals quantising W + s A B."""
    cfg = _cfg(tok, lora_rank=4)
    model = vla_lib.build_vla(cfg, seed=0)
    layer = model.llm.layers[0].self_attn.q_proj
    layer.lora_b.set_value(
        jax.random.normal(jax.random.key(0), layer.lora_b.shape, layer.lora_b.dtype)
    )
    merged = np.asarray(layer.merged_kernel(), np.float32)
    q_model = quant.quantized(model)
    ql = q_model.llm.layers[0].self_attn.q_proj
    want_q, want_s = np_quantize(merged)
    np.testing.assert_array_equal(np.asarray(ql.kernel[...]), want_q)
    np.testing.assert_allclose(np.asarray(ql.scale[...]), want_s, rtol=1e-7)
    assert isinstance(model.llm.layers[0].self_attn.q_proj, lora_lib.LoRALinear)
    with pytest.raises(ValueError, match="merge the adapters first"):
        quant.quantize_linears(model.llm)
    with pytest.raises(ValueError, match="quantize must be one of"):
        quant.quantized(model, "int4")


@pytest.mark.parametrize("fmt", ["int8", "int8-gemv", "w8a8"])
def test_policy_quantize_option(tok, fmt):
    """Policy(quantize=fmt) holds int8 (fused) LLM kernels with their scales and gives
    the actions of the policy built from `quant.quantized(model, fmt)` (quantised, then
    fused)."""
    from oat_jax import actions as A
    from oat_jax.policy import Policy

    cfg = _cfg(tok)
    model = vla_lib.build_vla(cfg, seed=0)
    stats = A.compute_norm_stats(np.random.default_rng(0).normal(size=(50, 7)))
    pol = Policy(model, tok, stats, prompt_len=24, quantize=fmt)
    flat = dict(nnx.to_flat_state(pol.state))
    q = flat[("llm", "layers", 0, "mlp", "gate_up_proj", "kernel")][...]
    out = 2 * cfg.llm_config.intermediate_size
    assert q.dtype == jnp.int8 and q.shape == (
        (out, cfg.llm_config.hidden_size)
        if fmt in ("int8-gemv", "w8a8")
        else (cfg.llm_config.hidden_size, out)
    )
    assert flat[("llm", "layers", 0, "mlp", "gate_up_proj", "scale")][...].shape == (out,)
    assert all(
        m.format == fmt
        for _, m in nnx.iter_modules(nnx.merge(pol.graphdef, pol.state).llm)
        if isinstance(m, quant.Int8Linear)
    )
    ref = Policy(quant.quantized(model, fmt), tok, stats, prompt_len=24)
    obs, prompts = _obs(tok, cfg, 4, seed=5)
    obs = obs.replace(ids=None, attn_mask=None)
    np.testing.assert_array_equal(pol(obs, prompts), ref(obs, prompts))


@pytest.mark.parametrize("scan", [False, True])
def test_fused_projections_equal_separate(scan):
    """Fused q/k/v and gate/up: the kernels are the originals side by side, the logits of a
    forward and of cached decoding equal the separate layers' (float32)."""
    from oat_jax.models.llama import Llama, fuse_projections, llama_config

    model = Llama(llama_config("llama-tiny-test", scan_layers=scan), rngs=nnx.Rngs(0))
    fused = fuse_projections(nnx.clone(model))
    block, fblock = (model.layers, fused.layers) if scan else (model.layers[1], fused.layers[1])
    want = np.concatenate(
        [
            np.asarray(getattr(block.self_attn, n).kernel[...])
            for n in ("q_proj", "k_proj", "v_proj")
        ],
        -1,
    )
    np.testing.assert_array_equal(np.asarray(fblock.self_attn.qkv_proj.kernel[...]), want)
    assert not hasattr(fblock.self_attn, "q_proj") and not hasattr(fblock.mlp, "up_proj")
    emb = jax.random.normal(jax.random.key(1), (2, 9, 32))
    f = nnx.jit(lambda m, e: m(e))
    np.testing.assert_allclose(
        np.asarray(f(fused, emb)), np.asarray(f(model, emb)), rtol=1e-5, atol=1e-6
    )

    @nnx.jit
    def decode(m, e):
        cache = m.init_cache(2, 9)
        pos = jnp.broadcast_to(jnp.arange(9), (2, 9))
        out, cache = m.prefill(e[:, :6], pos[:, :6], jnp.ones((2, 6), bool), cache)
        outs = [out]
        for t in range(6, 9):
            out, cache = m.decode_step(e[:, t : t + 1], pos[:, t : t + 1], cache)
            outs.append(out)
        return jnp.concatenate(outs, 1)

    np.testing.assert_allclose(
        np.asarray(decode(fused, emb)), np.asarray(decode(model, emb)), rtol=1e-5, atol=1e-6
    )
    with pytest.raises(ValueError, match="already has qkv_proj"):
        fuse_projections(fused)


def test_inference_model_fuses_then_quantises(tok):
    """`inference_model`: LoRA merged, fused, int8; quantising the fused kernel is
    quantising each projection (per output channel); the policy's actions are those of the
    separate layers."""
    from oat_jax import actions as A
    from oat_jax.policy import Policy, inference_model

    cfg = _cfg(tok, lora_rank=4)
    model = vla_lib.build_vla(cfg, seed=2)
    both = inference_model(model, fuse=True, quantize="int8")
    sep = quant.quantized(model)
    attn, ref = both.llm.layers[0].self_attn, sep.llm.layers[0].self_attn
    assert isinstance(attn.qkv_proj, quant.Int8Linear)
    for what in ("kernel", "scale"):
        np.testing.assert_array_equal(
            np.asarray(getattr(attn.qkv_proj, what)[...]),
            np.concatenate(
                [
                    np.asarray(getattr(getattr(ref, n), what)[...])
                    for n in ("q_proj", "k_proj", "v_proj")
                ],
                -1,
            ),
        )
    assert inference_model(model, fuse=False) is model
    stats = A.compute_norm_stats(np.random.default_rng(0).normal(size=(50, 7)))
    cfg32 = _cfg(tok, lora_rank=4)
    m32 = vla_lib.build_vla(dataclasses_replace(cfg32), seed=2)
    fused = Policy(m32, tok, stats, prompt_len=24)
    plain = Policy(m32, tok, stats, prompt_len=24, fuse_projections=False)
    assert ("llm", "layers", 0, "mlp", "gate_up_proj", "kernel") in dict(
        nnx.to_flat_state(fused.state)
    )
    obs, prompts = _obs(tok, cfg32, 8, seed=7)
    obs = obs.replace(ids=None, attn_mask=None)
    np.testing.assert_allclose(fused(obs, prompts), plain(obs, prompts), rtol=1e-6, atol=1e-6)


def dataclasses_replace(cfg):
    """The float32 twin of a test config (equal tokens need no bf16 rounding differences)."""
    import dataclasses

    return dataclasses.replace(cfg, dtype="float32", param_dtype="float32")
