"""The bench scripts at tiny sizes on CPU, and bench/common.py's rows, tables and OOM test.

Runs bench.train_throughput's and bench.peer_torch's `main` in-process (their
`--preset=cpu-smoke`), checks the rows and the table, and checks the training FLOPs behind
the MFU against a hand count of the tiny architecture written here from the documented
convention (2 x matmul params x tokens per component + 4 L T^2 D attention; x (2 + trained
share) for backward).
"""

import dataclasses
import json
import math
import os
import sys

import jax
import numpy as np
import pytest
import torch

from oat_jax.models.llama import llama_config
from oat_jax.models.vit import vit_config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:  # the bench package lives at the repository root, beside oat_jax
    sys.path.insert(0, ROOT)

from bench import common  # noqa: E402
from bench import peer_torch as peer  # noqa: E402
from bench import trace_summary as ts  # noqa: E402
from bench import train_throughput as tt  # noqa: E402


def _bench(module: str, *args: str) -> list[str]:
    """The command line of `python -m bench.<module> args...` (run from the root)."""
    return [sys.executable, "-m", f"bench.{module}", *args]


def hand_flops(
    tokenizer: str, lora: bool, vocab: int, text_len: int, rank: int = 32, lora_vision: bool = True
) -> float:
    """Training FLOPs of one sample of the 'tiny' size (vit-tiny-test + llama-tiny-test).
    `lora_vision=False`: the ViT and the projector have no adapters and, with nothing before
    them training, run their forward only."""
    v, c = vit_config("vit-tiny-test"), llama_config("llama-tiny-test")
    hp = v.image_size // v.patch_size
    patches, prefix = hp * hp, 1 + v.reg_tokens
    run_blocks = v.depth - 1  # layer -2: the last block never runs
    visual = 7 + 3 * 3 if tokenizer == "oat" else patches
    seq = text_len + visual
    hd = c.hidden_size // c.num_heads
    lin = lambda i, o: (i * o, rank * (i + o) if lora else 0)  # (base, LoRA) params

    def component(linears, tokens, attn=0.0, conv=None, head=None):
        """(forward FLOPs, trained share of the component's matmul params)."""
        base, ad = sum(x[0] for x in linears), sum(x[1] for x in linears)
        fwd = 2.0 * (base + ad) * tokens + attn
        n_all, n_tr = base + ad, ad
        if conv is not None:  # the patch embedding sees the patches only
            fwd += 2.0 * conv * patches
            n_all += conv
        if head is not None:  # the LM head runs at the A + 1 predicted positions
            fwd += 2.0 * (head[0] + head[1]) * 8
            n_all += head[0] + head[1]
            n_tr += head[1]
        return fwd, (n_tr / n_all if lora else 1.0)

    w, m = v.width, v.mlp_dim
    vlin = lin if lora_vision else (lambda i, o: (i * o, 0))
    vit_lin = [vlin(w, 3 * w), vlin(w, w), vlin(w, m), vlin(m, w)] * run_blocks
    d, f, kv = c.hidden_size, c.intermediate_size, c.num_kv_heads * hd
    llm_lin = [
        lin(d, d),
        lin(d, kv),
        lin(d, kv),
        lin(d, d),
        lin(d, f),
        lin(d, f),
        lin(f, d),
    ] * c.num_layers
    parts = [
        component(
            vit_lin,
            patches + prefix,
            4.0 * run_blocks * (patches + prefix) ** 2 * w,
            conv=v.patch_size**2 * 3 * w,
        ),
        component([vlin(w, d), vlin(d, d)], visual),  # projector
        component(llm_lin, seq, 4.0 * c.num_layers * seq**2 * d, head=lin(d, vocab)),
    ]
    frozen_front = 2 if (lora and not lora_vision) else 0  # ViT, projector: forward only
    return sum(
        fwd * (1.0 if i < frozen_front else 2.0 + share) for i, (fwd, share) in enumerate(parts)
    )


@pytest.fixture(scope="module")
def train_rows(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "rows.jsonl"
    rows = tt.main(
        [
            "--preset=cpu-smoke",
            f"--out={out}",
            "--peak_tflops=1",
            "--profile_steps=1",
            f"--profile_dir={out.parent / 'trace'}",
        ]
    )
    return rows, out


@pytest.mark.slow
def test_train_throughput_rows_and_table(train_rows):
    rows, out = train_rows
    assert [json.loads(line) for line in open(out)] == rows
    assert {(r["tokenizer"], r["mode"]) for r in rows} == {("oat", "lora"), ("patches", "full")}
    for r in rows:
        assert r["status"] == "ok", r
        assert r["step_ms"] > 0 and r["compile_s"] > 0 and r["plan_gb"] > 0
        assert r["samples_per_s"] == pytest.approx(r["batch"] / r["step_ms"] * 1e3)
        assert r["tokens_per_s"] == pytest.approx(r["samples_per_s"] * r["seq_len"])
        assert r["mfu"] == pytest.approx(r["flops_per_sample"] * r["samples_per_s"] / 1e12)
        assert math.isfinite(r["loss"]) and r["loss"] > 0
        prof = r["profile"]  # one traced step on the host's trace lines
        assert prof["steps"] == 1 and prof["processes"] == ["/host:CPU"]
        assert 0 < prof["busy_us"] and sum(prof["kinds"].values()) == pytest.approx(prof["busy_us"])
    table = tt.table(rows)
    lines = table.splitlines()
    assert len(lines) == 2 + len(rows) and lines[0].startswith("| size |")
    assert all(line.count("|") == lines[0].count("|") for line in lines)
    assert "2* |" in lines[2]  # the largest batch that ran is starred


@pytest.mark.slow
def test_train_flops_equal_hand_count(train_rows):
    rows, _ = train_rows
    for r in rows:
        lora = r["mode"] == "lora"
        if lora:
            assert r["params_frozen"] > r["params_trainable"] > 0
        vocab = -(-tt._local_tokenizer().vocab_size // 64) * 64
        want = hand_flops(r["tokenizer"], lora, vocab, r["text_len"], r["lora_rank"])
        assert r["flops_per_sample"] == pytest.approx(want, rel=1e-12), r


@pytest.mark.parametrize("lora_vision", [True, False])
def test_flops_same_in_unrolled_layout(lora_vision):
    """The count does not depend on scan_layers (stacked leaves are unrolled first); with
    frozen ViTs (`lora_vision=False`) they count a forward pass only."""
    g = dataclasses.replace(tt.CPU_SMOKE_GROUPS[0], scan=False, lora_vision=lora_vision)
    tok = tt._local_tokenizer()
    vocab = -(-tok.vocab_size // 64) * 64
    cfg = tt.vla_config(g, vocab, None)
    trainable = tt.vla_lib.trainable_filter(cfg)
    tx = tt.optim.make_optimizer(tt.optim.make_schedule(1e-3, 10))
    factory = tt.state_lib.StateFactory(
        tt.make_model_fn(cfg, trainable, g.param_dtype),
        tx,
        tt.mesh_lib.make_mesh(),
        trainable=trainable,
    )
    got = tt.train_flops_per_sample(cfg, factory, g.text_len, 16)
    assert got == pytest.approx(
        hand_flops("oat", True, vocab, g.text_len, lora_vision=lora_vision), rel=1e-12
    )
    # LoRA trains in float32 over bfloat16 base weights.
    assert {x.dtype for x in jax.tree.leaves(factory.abstract.params)} == {np.dtype("float32")}
    assert {x.dtype for x in jax.tree.leaves(factory.abstract.frozen)} == {np.dtype("bfloat16")}


def test_grid_plan_and_time_budget(tmp_path):
    g = tt.Group("7b", "oat", "lora", (16, 32, 48, 64), max_batch=128)
    assert g.candidates() == [16, 32, 48, 64, 128]
    assert tt.Group("tiny", "oat", "lora", (4, 2)).candidates() == [2, 4]
    # No time left: every configuration is reported skipped, nothing is compiled.
    a = tt.parse_args(["--preset=cpu-smoke", f"--out={tmp_path / 'r.jsonl'}"])
    a.time_budget_s = 1e-6
    rows = tt.run_grid([g], a)
    assert [r["batch"] for r in rows] == g.candidates()
    assert {r["status"] for r in rows} == {"skipped (time)"}
    # Command-line flags override the preset's groups.
    a = tt.parse_args(["--preset=h100", "--sizes=7b", "--remat=dots", "--batches=8"])
    groups = tt.groups_from_args(a)
    assert groups and all(
        x.size == "7b" and x.remat == "dots" and x.batches == (8,) for x in groups
    )
    assert a.isolate and a.time_budget_s == 480.0


def test_peer_torch_smoke(tmp_path):
    out = tmp_path / "peer.jsonl"
    rows = peer.main(["--preset=cpu-smoke", "--no_peft", f"--out={out}"])
    assert [json.loads(line) for line in open(out)] == rows
    lat, train = rows
    assert lat["status"] == "ok" and lat["latency_ms"] > 0
    assert train["status"] == "ok" and train["samples_per_s"] > 0 and train["lora"] == "manual"
    assert train["samples_per_s"] == pytest.approx(train["batch"] / train["step_ms"] * 1e3)
    assert math.isfinite(train["loss"])
    assert len(peer.table(rows).splitlines()) == 4


def test_peer_torch_given_oat_token_count(tmp_path):
    """--visual_tokens=N: both ViTs see every patch, the LLM N pooled tokens (each a
    weighted mean of the patch features, the weights summing to 1), in training and in the
    latency row."""
    out = tmp_path / "peer.jsonl"
    rows = peer.main(["--preset=cpu-smoke", "--no_peft", "--visual_tokens=5", f"--out={out}"])
    assert [json.loads(line) for line in open(out)] == rows
    assert [r["status"] for r in rows] == ["ok", "ok"]
    assert all(r["visual_tokens"] == 5 for r in rows) and math.isfinite(rows[1]["loss"])
    assert "| train LoRA | 5 | 2 |" in peer.table(rows)
    torch.manual_seed(0)
    size = peer.SIZES["tiny"]
    model = peer.PeerVLA(size, torch.float32, visual_tokens=5)
    pd, ps, ids, mask, _ = peer.synthetic_inputs(
        size, 2, 40, torch.device("cpu"), torch.float32, seed=0
    )
    with torch.no_grad():
        feats = model.patch_features(pd, ps).double()  # (2, 16, 80)
        got = model.visual_features(pd, ps).double()
        embeds, m = model.embed(pd, ps, ids, mask)
    w = model.pool.double().numpy()
    assert w.shape == (5, 16) and np.allclose(w.sum(1), 1.0) and (w >= 0).all()
    want = np.einsum("np,bpd->bnd", w, feats.numpy())
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-5, atol=1e-6)
    assert tuple(embeds.shape) == (2, 5 + 40, size.llama["hidden_size"]) and m.shape == (2, 45)
    with pytest.raises(ValueError, match=r"visual_tokens must be in \[0, 16\]"):
        peer.PeerVLA(size, torch.float32, visual_tokens=17)


def test_peer_lora_math():
    """The manual LoRA: B = 0 leaves the model's loss unchanged; with random A, B a layer
    equals W x + b + (alpha / r) B A x in float64."""
    torch.manual_seed(0)
    size = peer.SIZES["tiny"]
    model = peer.PeerVLA(size, torch.float32)
    inputs = peer.synthetic_inputs(size, 2, 40, torch.device("cpu"), torch.float32, seed=0)
    with torch.no_grad():
        before = model(*inputs)
        n_linear = len(peer.linear_names(model))
        assert peer.add_lora(model, 4, 16.0, use_peft=False) == "manual"
        after = model(*inputs)
    assert float(after) == pytest.approx(float(before), abs=1e-6)
    layers = [m for m in model.modules() if isinstance(m, peer.LoRALinear)]
    assert len(layers) == n_linear  # every Linear, lm_head included
    assert isinstance(model.llm.lm_head, peer.LoRALinear)
    trained = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trained and all("lora_" in n for n in trained)
    layer = model.projector[0]
    with torch.no_grad():
        layer.lora_B.normal_()
        x = torch.randn(3, layer.base_layer.in_features)
        got = layer(x).double()
        w, b = layer.base_layer.weight.double(), layer.base_layer.bias.double()
        a_, b_ = layer.lora_A.double(), layer.lora_B.double()
        want = x.double() @ w.T + b + (16.0 / 4) * (x.double() @ a_.T @ b_.T)
    np.testing.assert_allclose(got.numpy(), want.numpy(), rtol=1e-5, atol=1e-5)


def test_scaling_groups_and_efficiency():
    from bench import scaling as sc

    groups = sc.scaling_groups("7b", "full", ["oat"], [1, 4], [32, 64], remat="dots")
    assert [(g.devices, g.fsdp, g.batches) for g in groups] == [
        (1, -1, (32, 64)),
        (4, -1, (128, 256)),
    ]
    rows = [
        dict(tokenizer="oat", n_devices=1, batch=32, samples_per_s=40.0, status="ok"),
        dict(tokenizer="oat", n_devices=4, batch=128, samples_per_s=144.0, status="ok"),
        dict(tokenizer="oat", n_devices=4, batch=256, samples_per_s=150.0, status="ok"),
        dict(tokenizer="oat", n_devices=8, batch=256, status="OOM (run)"),
    ]
    eff = {(r["n_devices"], r["per_device_batch"]): r for r in sc.efficiency(rows)}
    assert eff[(4, 32)]["samples_per_s_per_device"] == 36.0
    assert eff[(4, 32)]["efficiency"] == pytest.approx(36.0 / 40.0)
    assert eff[(4, 64)]["efficiency"] is None  # no 1-device row at 64 per device
    assert (8, 32) not in eff
    assert "OOM (run)" in sc.table(rows)


def test_scaling_runs_on_fake_devices(tmp_path):
    """1 and 2 CPU devices on the fsdp axis: both run, the global batch is n x per-device."""
    import subprocess

    out = tmp_path / "scaling.jsonl"
    env = dict(
        os.environ,
        JAX_PLATFORMS="cpu",
        XLA_FLAGS=(
            "--xla_force_host_platform_device_count=2 "
            "--xla_cpu_enable_concurrency_optimized_scheduler=false"
        ),
    )
    subprocess.run(
        _bench(
            "scaling",
            "--size=tiny",
            "--tokenizers=oat",
            "--devices=1,2,4",
            "--per_device_batch=2",
            "--dtype=float32",
            "--param_dtype=float32",
            "--remat=none",
            "--isolate=0",
            "--warmup=1",
            "--iters=1",
            "--window=1",
            "--fast_compile=true",
            f"--out={out}",
        ),
        env=env,
        cwd=ROOT,
        check=True,
        timeout=300,
    )
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [(r["n_devices"], r["batch"], r["status"]) for r in rows] == [(1, 2, "ok"), (2, 4, "ok")]
    assert all(np.isfinite(r["loss"]) for r in rows)


def test_loader_throughput_runs_the_train_loader(tmp_path):
    """bench/loader_throughput.py on configs/tiny.py over a 2-task dataset: one row naming
    the dataset's frame count and the config's loader settings, with both timings."""
    import subprocess

    sys.path.insert(0, os.path.join(ROOT, "tests"))
    import train_testlib as tl

    data = tl.write_dataset(str(tmp_path / "data"), n_tasks=2, demos=2, length=8)
    out = tmp_path / "rows.jsonl"
    cmd = _bench(
        "loader_throughput",
        "--config=" + os.path.join(ROOT, "configs", "tiny.py"),
        f"--config.data.paths=('{data}',)",
        "--config.data.generate.enabled=False",
        "--config.train.batch_size=4",
        "--samples=10",
        "--repeats=1",
        "--workers=0",
        "--batches=2",
        "--warmup=1",
        f"--out={out}",
    )
    subprocess.run(
        cmd,
        check=True,
        capture_output=True,
        timeout=300,
        cwd=ROOT,
        env=dict(os.environ, JAX_PLATFORMS="cpu"),
    )
    (row,) = [json.loads(line) for line in open(out)]
    assert row["frames"] == 2 * 2 * 8 and row["batch"] == 4
    assert row["masks"] == "oracle" and row["image_size"] == 64
    assert row["us_per_sample"] > 0 and set(row["pipeline"]) == {"0"}
    assert row["pipeline"]["0"] > 0


def test_trace_summary_hand_built_trace(tmp_path):
    """Two GPU streams and a host thread; the host's and XLA Ops' events are not counted."""
    ev = [
        {"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
        {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/host:CPU"}},
        {"ph": "M", "name": "thread_name", "pid": 1, "tid": 7, "args": {"name": "Stream #7"}},
        {"ph": "M", "name": "thread_name", "pid": 1, "tid": 8, "args": {"name": "Stream #8"}},
        {"ph": "M", "name": "thread_name", "pid": 1, "tid": 9, "args": {"name": "XLA Ops"}},
    ]
    x = lambda pid, tid, name, ts_, dur: {
        "ph": "X",
        "pid": pid,
        "tid": tid,
        "name": name,
        "ts": ts_,
        "dur": dur,
    }
    ev += [
        x(1, 7, "sm90_xmma_gemm_bf16", 0, 30),
        x(1, 7, "sm90_xmma_gemm_bf16", 50, 30),
        x(1, 8, "cudnn_flash_fprop", 10, 20),
        x(1, 7, "loop_add_fusion", 90, 10),
        x(1, 8, "memcpy_DtoD", 100, 5),
        x(1, 7, "mystery_kernel", 110, 10),
        x(1, 8, "nvjet_sm90_tst_128x256_64x4_2x1_v_bz_coopA_NNN", 120, 4),
        x(1, 9, "fusion.3", 0, 500),
        x(2, 3, "PjitFunction", 0, 999),
    ]
    s = ts.summarize(ev, top=3)
    assert s["processes"] == ["/device:GPU:0"]
    assert s["busy_us"] == 30 + 30 + 20 + 10 + 5 + 10 + 4 and s["span_us"] == 124 - 0
    assert s["kinds"] == {"matmul": 64, "attention": 20, "fusion": 10, "other": 10, "copy": 5}
    assert [(t["name"], t["us"], t["count"]) for t in s["top"]] == [
        ("sm90_xmma_gemm_bf16", 60, 2),
        ("cudnn_flash_fprop", 20, 1),
        ("loop_add_fusion", 10, 1),
    ]
    assert s["top"][0]["frac"] == pytest.approx(60 / 109)
    lines = ts.table(s, steps=2).splitlines()
    assert "busy 0.05 ms per step of a 0.06 ms span (88 % busy)" in lines[0]
    assert "| matmul | 0.03 | 58.7 % |" in lines
    import gzip

    path = tmp_path / "plugins" / "profile" / "run1" / "perfetto_trace.json.gz"
    path.parent.mkdir(parents=True)
    with gzip.open(path, "wt") as f:
        json.dump({"traceEvents": ev}, f)
    assert ts.summarize(ts.load_events(ts.find_trace(str(tmp_path))))["busy_us"] == 109
    with pytest.raises(ValueError, match="no process named '/device:TPU'"):
        ts.summarize(ev, device="/device:TPU")
    with pytest.raises(FileNotFoundError, match="no perfetto_trace"):
        ts.find_trace(str(tmp_path / "plugins" / "nothing"))


def _tiny_latency_cfg(tokenizer: str, **kw):
    from oat_jax import text as text_lib
    from oat_jax.models import vla as vla_lib

    tok = text_lib.Tokenizer.train_local(["pick up the red cube and place it in the tray"])
    return tok, vla_lib.VLAConfig(
        vision="vit-tiny-test",
        image_size=64,
        llm="llama-tiny-test",
        vocab_size=max(256, tok.padded_vocab_size),
        visual_tokenizer=tokenizer,
        dtype="bfloat16",
        param_dtype="bfloat16",
        **kw,
    )


def _hand_floor_ms(cfg, tok, passes: int, llm_weight_bytes: int = 2) -> float:
    """The memory floor written out from the abstract model: every non-LLM weight once, and
    per LLM pass the block and final-norm weights (at `llm_weight_bytes` per matmul weight,
    int8 adding a float32 scale per output column) plus the 256 action-id columns of the LM
    head; the embedding table is gathered, not read. Over the CPU's assumed 20 GB/s."""
    from flax import nnx

    from oat_jax.models import vla as vla_lib

    flat = nnx.to_flat_state(nnx.state(nnx.eval_shape(lambda: vla_lib.build_vla(cfg))))
    other = llm_pass = 0
    n_ids = tok.action_tokenizer.vocab_size - tok.action_tokenizer.first_id
    for path, v in flat:
        names = [str(p) for p in path]
        n = math.prod(v.shape)
        if names[0] != "llm":
            other += 2 * n
        elif "lm_head" in names:
            llm_pass += 2 * n * n_ids // v.shape[-1]
        elif "embed_tokens" not in names:
            is_matmul = names[-1] == "kernel"
            llm_pass += (
                llm_weight_bytes * n + 4 * v.shape[-1] * (llm_weight_bytes == 1)
                if is_matmul
                else 2 * n
            )
    return 1e3 * (other + passes * llm_pass) / 20e9


def test_latency_tiny_rows_floor_and_plot(tmp_path):
    """bench/latency.py at tiny size on CPU: a row per (tokenizer, batch), the memory floor
    of the weights a call must read (`_hand_floor_ms`: 7 LLM passes), and the PNG."""
    import imageio.v2 as imageio

    from bench import latency as lat

    rows = lat.main(
        [
            "--llm=llama-tiny-test",
            "--vision=vit-tiny-test",
            "--image_size=64",
            "--tokenizers=oat",
            "--batches=1,2",
            "--iters=2",
            "--profile_calls=2",
            f"--profile_dir={tmp_path / 'traces'}",
            f"--out={tmp_path / 'l.json'}",
            f"--plot={tmp_path / 'l.png'}",
        ]
    )
    assert json.load(open(tmp_path / "l.json")) == rows
    assert [(r["tokenizer"], r["batch"]) for r in rows] == [("oat", 1), ("oat", 2)]
    tok, cfg = _tiny_latency_cfg("oat")
    for r in rows:
        assert r["status"] == "ok" and r["action_head"] == "tokens" and r["chunk"] == 1
        assert r["floor_ms"] == pytest.approx(_hand_floor_ms(cfg, tok, passes=7), rel=1e-9)
        assert r["ms"] > 0 and r["actions_per_s"] == pytest.approx(r["batch"] / r["ms"] * 1e3)
        assert r["visual_tokens"] == 7 + 9
        assert r["card"] == "cpu" and r["command"].startswith("python -m bench.latency --llm=")
        assert r["fused"] is True  # the policy's decoding layout
        assert r["profile"]["steps"] == 2 and r["profile"]["processes"] == ["/host:CPU"]
        assert os.path.isdir(tmp_path / "traces" / f"latency_oat_tokens_K=1_b{r['batch']}")
    png = imageio.imread(tmp_path / "l.png")
    assert png.shape[0] > 200 and png.shape[1] > 600


def test_latency_parallel_head_and_int8_rows(tmp_path):
    """--action_head=tokens,parallel --action_chunk=2 --quantize=none,int8: the chunked
    rows count K actions per call and one LLM pass in their floor, the int8 rows follow
    their bf16 rows with the token agreement and the int8 floor; rows land as JSON lines."""
    from bench import latency as lat

    out = tmp_path / "l.jsonl"
    rows = lat.main(
        [
            "--llm=llama-tiny-test",
            "--vision=vit-tiny-test",
            "--image_size=64",
            "--tokenizers=oat",
            "--batches=1",
            "--iters=1",
            "--action_head=tokens,parallel",
            "--action_chunk=2",
            "--quantize=none,int8",
            "--parallel_compile=1",
            f"--out={out}",
        ]
    )
    assert [json.loads(line) for line in open(out)] == rows
    assert [(r["action_head"], r["chunk"], r["quantize"]) for r in rows] == [
        ("tokens", 1, "bf16"),
        ("tokens", 1, "int8"),
        ("parallel", 2, "bf16"),
        ("parallel", 2, "int8"),
    ]
    for r in rows:
        assert r["status"] == "ok", r
        assert r["actions_per_s"] == pytest.approx(r["batch"] * r["chunk"] / r["ms"] * 1e3)
        tok, cfg = _tiny_latency_cfg("oat", action_head=r["action_head"], action_chunk=r["chunk"])
        passes = 7 if r["action_head"] == "tokens" else 1
        width = 1 if r["quantize"] == "int8" else 2
        assert r["floor_ms"] == pytest.approx(_hand_floor_ms(cfg, tok, passes, width), rel=1e-9), r
        if r["quantize"] == "int8":
            assert 0.0 <= r["agree_bf16"] <= 1.0
        else:
            assert "agree_bf16" not in r
    assert "| oat | parallel | 2 | int8 | 1 |" in lat.table(rows)
    assert lat.agreement(np.array([[0.5, -0.25]]), np.array([[0.5, 0.25]])) == 0.5
    assert lat.variants("tokens,l1", "1,8", "none") == [
        lat.Variant("tokens", 1),
        lat.Variant("l1", 1),
        lat.Variant("l1", 8),
    ]
    with pytest.raises(ValueError, match="action_head must be one of"):
        lat.variants("tokens,bogus", "8", "none")
    with pytest.raises(ValueError, match="quantize must be one of"):
        lat.variants("parallel", "8", "int4")


def test_profile_steps_and_a_profiler_that_cannot_start(tmp_path, monkeypatch):
    """`_profile` runs its steps under the trace and summarises it; when the profiler
    itself fails, the state is returned as it stood and the row only loses its profile."""
    import argparse

    import jax.numpy as jnp

    step = jax.jit(lambda s, b: (s + b, {"loss": s.sum()}))
    opts = argparse.Namespace(profile_dir=str(tmp_path), profile_steps=3)
    state, prof = tt._profile(step, jnp.zeros(4), jnp.ones(4), opts, "tiny/x b2")
    np.testing.assert_array_equal(state, 3.0)  # the three traced steps ran
    assert prof["steps"] == 3 and prof["processes"] == ["/host:CPU"]
    assert os.path.isdir(tmp_path / "tiny_x_b2")

    def broken(*a, **k):
        raise RuntimeError("CUPTI could not be loaded")

    monkeypatch.setattr(jax.profiler, "trace", broken)
    state, prof = tt._profile(step, state, jnp.ones(4), opts, "t")
    np.testing.assert_array_equal(state, 3.0)
    assert prof == {"error": "error: RuntimeError: CUPTI could not be loaded"}


def test_init_compile_rows_and_bit_comparison(tmp_path):
    """bench/init_compile.py on configs/tiny.py: a row per lowering with its times and the
    state's leaf count, both states compared bit for bit; `same_bits` on hand-built trees."""
    import subprocess

    out = tmp_path / "rows.jsonl"
    subprocess.run(
        _bench(
            "init_compile", "--config=" + os.path.join(ROOT, "configs", "tiny.py"), f"--out={out}"
        ),
        check=True,
        capture_output=True,
        timeout=300,
        cwd=ROOT,
        env=dict(os.environ, JAX_PLATFORMS="cpu"),
    )
    rows = [json.loads(line) for line in open(out)]
    assert [r["lowering"] for r in rows] == ["kernel", "default"]
    assert all(r["same_bits"] and r["backend"] == "cpu" and not r["auto"] for r in rows)
    assert all(r["compile_s"] > 0 and r["kernel_calls"] == 0 and r["leaves"] > 10 for r in rows)
    from bench import init_compile as ic

    nan = np.array([1.0, np.nan], np.float32)
    assert ic.same_bits({"a": nan, "b": np.arange(3)}, {"a": nan.copy(), "b": np.arange(3)})
    assert not ic.same_bits({"a": np.float32([0.0])}, {"a": np.float32([-0.0])})
    assert not ic.same_bits({"a": np.zeros(2)}, {"a": np.zeros(3)})


def test_common_rows_tables_and_oom(tmp_path):
    """Rows survive a torn last line; tables check their cell counts; OOM as XLA and torch
    word it; an error status is one line."""
    path = str(tmp_path / "rows.jsonl")
    assert common.read_rows(path) == [] and common.read_rows("") == []
    common.append_row(path, {"a": 1})
    common.append_row(path, {"b": [2, 3]})
    common.append_row("", {"ignored": True})
    with open(path, "a") as f:
        f.write('{"torn": ')  # a writer killed mid-line
    assert common.read_rows(path) == [{"a": 1}, {"b": [2, 3]}]
    rows = [[1, common.fmt(None, ".1f")], ["a", common.fmt(2.375, ".1f")]]
    assert common.markdown_table(["x", "y"], rows) == (
        "| x | y |\n|---|---|\n| 1 | - |\n| a | 2.4 |"
    )
    with pytest.raises(ValueError, match="table row 1 has 1 cells, the header 2"):
        common.markdown_table(["x", "y"], [[1, 2], [3]])
    assert common.is_oom(
        RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 1.00GiB")
    )
    assert common.is_oom(torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate"))
    assert not common.is_oom(ValueError("shape (2, 3) != (2, 4)"))
    assert common.error_status(ValueError("bad\n  shape (2, 3)")) == (
        "error: ValueError: bad shape (2, 3)"
    )
