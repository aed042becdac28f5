"""The policy server as robots use it: real processes on loopback, openpi's protocol.

Protocol reference: openpi's `src/openpi/serving/websocket_policy_server.py` and
`packages/openpi-client` (`websocket_client_policy.py`: metadata first, then one binary
msgpack reply per request, a text message for an error, `/healthz`; `msgpack_numpy.py`: the
ndarray map). Reference actions come from the same checkpoint's `Policy` called in this
process on the frame through `preprocess` (itself tested against the training pipeline).
"""

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import urllib.error
import urllib.request

import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from oat_jax import serve

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)
from bench import serve_latency as bench  # noqa: E402

INSTR = bench.INSTRUCTIONS
OPENPI_CLIENT = ("openpi-client==0.1.2", "typing_extensions==4.16.0")  # 0.1.2 omits the latter


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return bench.random_checkpoint(str(tmp_path_factory.mktemp("serve") / "tiny"))


@pytest.fixture(scope="module")
def server(checkpoint, tmp_path_factory):
    log = str(tmp_path_factory.mktemp("serve_log") / "server.log")
    proc, port = bench.start_server(checkpoint, "--max_batch=8", "--max_wait_ms=50", log_path=log)
    yield port
    bench.stop_server(proc)


def in_process(checkpoint):
    """Actions `(K, 7)` of the in-process policy for a request dict."""
    runner, _ = serve.load_runner(checkpoint)
    assert runner.policy.preprocess == runner.preprocess  # Policy.act's is the server's

    def actions(obs):
        return runner([runner.prepare(serve.parse_request(obs))], 1)[0]

    return actions


@pytest.fixture(scope="module")
def reference(checkpoint):
    return in_process(checkpoint)


@pytest.fixture(scope="module")
def chunked(tmp_path_factory):
    """(port, reference) of a server of a chunked head (tiny:l1: 4 x 7 regression, a 5-d
    proprio token)."""
    tmp = tmp_path_factory.mktemp("serve_l1")
    ckpt = bench.random_checkpoint(str(tmp / "l1"), "tiny:l1")
    proc, port = bench.start_server(ckpt, "--max_batch=2", log_path=str(tmp / "server.log"))
    yield port, in_process(ckpt)
    bench.stop_server(proc)


def frame(seed, hw=(224, 224)):
    return np.random.default_rng(seed).integers(0, 256, (*hw, 3)).astype(np.uint8)


@contextlib.contextmanager
def client(port):
    """(connection, metadata) as openpi's WebsocketClientPolicy opens them."""
    with connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None, open_timeout=30) as ws:
        yield ws, serve.unpackb(ws.recv(timeout=30))


def infer(ws, obs):
    ws.send(serve.packb(obs))
    reply = ws.recv(timeout=60)
    return reply if isinstance(reply, str) else serve.unpackb(reply)


# ----------------------------------------------------------------- wire format
def test_wire_format_is_openpi_msgpack_numpy():
    """The ndarray map of openpi_client.msgpack_numpy, read back by plain msgpack."""
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    raw = msgpack.unpackb(serve.packb({"actions": a, "n": np.int64(3)}))
    assert raw["actions"] == {
        b"__ndarray__": True,
        b"data": a.tobytes(),
        b"dtype": "<f4",
        b"shape": [2, 3],
    }
    assert raw["n"] == {b"__npgeneric__": True, b"data": 3, b"dtype": "<i8"}
    back = serve.unpackb(serve.packb({"x": a, "u": np.uint8(7)}))
    np.testing.assert_array_equal(back["x"], a)
    assert back["u"] == 7 and back["u"].dtype == np.uint8
    with pytest.raises(TypeError, match="unsupported dtype"):
        serve.packb(np.array([object()]))


def test_batch_sizes_are_powers_of_two_up_to_max():
    assert serve.batch_sizes(8) == (1, 2, 4, 8)
    assert serve.batch_sizes(6) == (1, 2, 4, 6)
    assert serve.batch_sizes(1) == (1,)
    assert [serve.padded_size(n, (1, 2, 4, 8)) for n in range(1, 9)] == [1, 2, 4, 4, 8, 8, 8, 8]


# ----------------------------------------------------------------- the server
def test_metadata_on_connect_and_health_check(server):
    with client(server) as (_, meta):
        pass
    assert meta["action_dim"] == 7 and meta["action_chunk"] == 1
    assert meta["image_size"] == [64, 64] and meta["crop_scale"] == 1.0
    assert meta["batch_sizes"] == [1, 2, 4, 8] and meta["max_batch"] == 8
    assert meta["model"]["visual_tokenizer"] == "patches"
    assert meta["keys"]["required"] == ["observation/image", "prompt"]
    with urllib.request.urlopen(f"http://127.0.0.1:{server}/healthz", timeout=30) as r:
        assert r.status == 200 and r.read() == b"OK\n"


def test_eight_concurrent_clients_get_their_own_actions(server, reference):
    """8 clients at once, each its own frames (several sizes) and prompts: every reply is
    the in-process policy's actions for that request, and replies came from batches."""
    sizes = [(224, 224), (64, 64), (100, 75), (48, 48)]
    reqs = {
        (c, i): {
            "observation/image": frame(10 * c + i, sizes[(c + i) % 4]),
            "prompt": INSTR[(c + i) % 2],
        }
        for c in range(8)
        for i in range(3)
    }
    got, errors = {}, []
    start = threading.Barrier(8)

    def robot(c):
        try:
            with client(server) as (ws, _):
                start.wait(timeout=60)
                for i in range(3):
                    got[c, i] = infer(ws, reqs[c, i])
        except Exception as e:  # reported below, in the test's thread
            errors.append(f"client {c}: {type(e).__name__}: {e}")

    threads = [threading.Thread(target=robot, args=(c,)) for c in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    assert not errors, errors
    assert sorted(got) == sorted(reqs)
    for key, reply in got.items():
        assert not isinstance(reply, str), reply
        assert reply["actions"].shape == (1, 7) and reply["actions"].dtype == np.float32
        np.testing.assert_allclose(
            reply["actions"], reference(reqs[key]), rtol=1e-5, atol=1e-6, err_msg=str(key)
        )
    assert max(r["server_timing"]["batch"] for r in got.values()) > 1


def good(seed=0):
    return {"observation/image": frame(seed), "prompt": INSTR[0]}


def ndarray_map(shape, dtype, nbytes):
    return {b"__ndarray__": True, b"data": b"\0" * nbytes, b"dtype": dtype, b"shape": shape}


BAD = [  # (message, the error's words)
    ({"prompt": INSTR[0]}, "missing key 'observation/image'"),
    ({"observation/image": frame(0)}, "missing key 'prompt'"),
    (
        {"observation/image": np.zeros((32, 32, 2), np.uint8), "prompt": INSTR[0]},
        "observation/image: expected an (H, W, 3) uint8 image; got uint8 (32, 32, 2)",
    ),
    (
        {"observation/image": np.zeros((32, 32, 3), np.float32), "prompt": INSTR[0]},
        "got float32 (32, 32, 3)",
    ),
    (
        {"observation/image": [[1, 2, 3]], "prompt": INSTR[0]},
        "observation/image: expected an (H, W, 3) uint8 ndarray; got list",
    ),
    ({"observation/image": frame(0), "prompt": 7}, "prompt: expected str; got int"),
    ({"observation/image": frame(0), "prompt": b"bytes"}, "prompt: expected str; got bytes"),
    (
        {
            "observation/image": frame(0),
            "prompt": INSTR[0],
            "observation/wrist_image": np.zeros((8, 8), np.uint8),
        },
        "observation/wrist_image: expected an (H, W, 3) uint8 image; got uint8 (8, 8)",
    ),
    (
        {"observation/image": frame(0), "prompt": INSTR[0], "observation/state": np.zeros((2, 4))},
        "observation/state: expected a 1-d numeric",
    ),
    (
        {"observation/image": frame(0), "prompt": " ".join(["cube"] * 200)},
        "prompt tokens; max_len is 32",
    ),
    ([1, 2, 3], "a request is a map of observation keys; got list"),
]


def test_malformed_requests_get_their_error_and_the_server_keeps_serving(server, reference):
    """Each malformed request gets one line naming the problem; the same connection then
    gets correct actions, and another client is served all along."""
    stop, other, other_errors = threading.Event(), [], []

    def other_client():
        try:
            with client(server) as (ws, _):
                while not stop.is_set():
                    other.append(infer(ws, good(1)))
        except Exception as e:
            other_errors.append(f"{type(e).__name__}: {e}")

    t = threading.Thread(target=other_client)
    t.start()
    try:
        with client(server) as (ws, _):
            raw = [(serve.packb(m), want) for m, want in BAD] + [
                (b"\xc1not msgpack", "not a msgpack message"),
                (
                    msgpack.packb(
                        {"observation/image": ndarray_map([2, 2, 3], "|u1", 5), "prompt": "x"}
                    ),
                    "needs 12 bytes; got 5",
                ),
                (
                    msgpack.packb({"observation/image": ndarray_map([1], "|O", 8), "prompt": "x"}),
                    "unsupported ndarray: dtype |O",
                ),
                ("a text frame", "expected a binary msgpack request"),
            ]
            for payload, want in raw:
                ws.send(payload)
                reply = ws.recv(timeout=60)
                assert isinstance(reply, str), f"no error for {want!r}"
                assert reply.startswith("bad request: ") and want in reply, reply
                assert "\n" not in reply
                np.testing.assert_allclose(
                    infer(ws, good(2))["actions"], reference(good(2)), rtol=1e-5, atol=1e-6
                )
    finally:
        stop.set()
        t.join(timeout=120)
    assert not other_errors, other_errors
    assert other and all(not isinstance(r, str) for r in other)
    np.testing.assert_allclose(other[-1]["actions"], reference(good(1)), rtol=1e-5, atol=1e-6)


def test_sigterm_answers_what_it_received_then_exits_0(checkpoint, tmp_path):
    """SIGTERM with a request in flight: that request is answered (actions, or the
    shutdown notice if the signal came first), then the connection closes with 1001 (going
    away) and the process exits 0; the health check stops answering."""
    proc, port = bench.start_server(
        checkpoint, "--max_batch=1", log_path=str(tmp_path / "server.log")
    )
    try:
        with client(port) as (ws, _):
            assert "actions" in infer(ws, good(3))
            ws.send(serve.packb(good(4)))
            proc.send_signal(signal.SIGTERM)
            replies = [ws.recv(timeout=60)]
            with pytest.raises(ConnectionClosed) as closed:
                for _ in range(100):  # until the server closes; sent after the signal
                    replies.append(infer(ws, good(5)))
            assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001
            for r in replies:  # each answered: actions, or the refusal once stopping
                if isinstance(r, str):
                    assert r == serve.SHUTTING_DOWN
                else:
                    r = r if isinstance(r, dict) else serve.unpackb(r)
                    assert r["actions"].shape == (1, 7)
        assert proc.wait(timeout=60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    with pytest.raises(urllib.error.URLError):
        urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5)


# ----------------------------------------------------------------- openpi's own client
CLIENT = r"""
import json, sys
import numpy as np
from openpi_client import action_chunk_broker, websocket_client_policy
port = int(sys.argv[1])
policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
meta = policy.get_server_metadata()
rng = np.random.default_rng(int(sys.argv[2]))
obs = {"observation/image": rng.integers(0, 256, (224, 224, 3)).astype(np.uint8),
       "observation/state": rng.normal(size=meta["state_dim"] or 8),
       "observation/wrist_image": rng.integers(0, 256, (224, 224, 3)).astype(np.uint8),
       "prompt": sys.argv[3]}
chunk = policy.infer(obs)["actions"]
broker = action_chunk_broker.ActionChunkBroker(policy, action_horizon=meta["action_chunk"])
steps = [broker.infer(obs)["actions"] for _ in range(meta["action_chunk"])]
try:
    policy.infer({"observation/image": np.zeros((8, 8, 2), np.uint8), "prompt": "x"})
    error = None
except RuntimeError as e:
    error = str(e)
print(json.dumps({"meta": meta, "chunk": chunk.tolist(), "steps": np.stack(steps).tolist(),
                  "error": error, "numpy": np.__version__}))
"""


def openpi_client_python() -> str:
    """The python of a venv holding openpi-client, as a robot's machine would have it
    (numpy < 2: not this project's environment). Built once under ~/.cache/oat_jax."""
    venv = os.path.join(os.path.expanduser("~"), ".cache", "oat_jax", "openpi_client_venv")
    python = os.path.join(venv, "bin", "python")
    check = [python, "-c", "import openpi_client.websocket_client_policy"]
    if os.path.exists(python) and subprocess.run(check, capture_output=True).returncode == 0:
        return python
    tmp = f"{venv}.tmp{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    base = getattr(sys, "_base_executable", None) or shutil.which("python3")
    try:
        subprocess.run([base, "-m", "venv", tmp], check=True, capture_output=True, timeout=300)
        r = subprocess.run(
            [os.path.join(tmp, "bin", "pip"), "install", "-q", *OPENPI_CLIENT],
            capture_output=True,
            text=True,
            timeout=600,
        )
    except (subprocess.SubprocessError, OSError) as e:
        shutil.rmtree(tmp, ignore_errors=True)
        pytest.skip(f"cannot build a venv for openpi-client ({type(e).__name__}: {e})")
    if r.returncode != 0:
        shutil.rmtree(tmp, ignore_errors=True)
        pytest.skip(
            f"pip could not install {' '.join(OPENPI_CLIENT)} (no package index?): "
            f"{r.stderr.strip().splitlines()[-1:]}"
        )
    shutil.rmtree(venv, ignore_errors=True)
    os.replace(tmp, venv)  # whole or not at all; its python finds its packages when moved
    return python


@pytest.mark.parametrize("head", ["tokens", "chunked"])
def test_openpi_client_talks_to_the_server_unchanged(head, request):
    """openpi-client 0.1.2's WebsocketClientPolicy in its own venv, sending openpi's LIBERO
    example keys, gets the in-process policy's actions: OpenVLA's single action, or a
    chunked head's whole (4, 7) chunk, which its ActionChunkBroker hands out step by step."""
    if head == "tokens":
        port, reference = request.getfixturevalue("server"), request.getfixturevalue("reference")
    else:
        port, reference = request.getfixturevalue("chunked")
    python = openpi_client_python()
    out = subprocess.run(
        [python, "-c", CLIENT, str(port), "7", INSTR[1]],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["numpy"].startswith("1.")
    k = 1 if head == "tokens" else 4
    assert res["meta"]["action_chunk"] == k and res["meta"]["action_dim"] == 7
    rng = np.random.default_rng(7)
    obs = {
        "observation/image": rng.integers(0, 256, (224, 224, 3)).astype(np.uint8),
        "observation/state": rng.normal(size=res["meta"]["state_dim"] or 8),
        "prompt": INSTR[1],
    }
    want = reference(obs)
    assert want.shape == (k, 7)
    np.testing.assert_allclose(res["chunk"], want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(res["steps"], want, rtol=1e-5, atol=1e-6)
    assert res["error"] == (
        "Error in inference server:\nbad request: observation/image: "
        "expected an (H, W, 3) uint8 image; got uint8 (8, 8, 2)"
    )


def test_chunked_server_needs_the_robot_state(chunked):
    """A model with a proprio token lists observation/state as required and refuses a
    request without it, or of another size, naming the size it reads."""
    port, reference = chunked
    with client(port) as (ws, meta):
        assert meta["action_chunk"] == 4 and meta["state_dim"] == 5
        assert "observation/state" in meta["keys"]["required"]
        for state, got in ((None, "none"), (np.zeros(8), "shape (8,)")):
            obs = good(6) if state is None else {**good(6), "observation/state": state}
            reply = infer(ws, obs)
            assert reply == (
                "bad request: observation/state: this model reads a (5,) robot "
                f"state (ee_pos + gripper state); got {got}"
            )
        obs = {**good(6), "observation/state": np.linspace(-1, 1, 5)}
        np.testing.assert_allclose(infer(ws, obs)["actions"], reference(obs), rtol=1e-5, atol=1e-6)


def test_serve_latency_bench_row(checkpoint, tmp_path):
    """bench.serve_latency end to end on the tiny model: one row with every timing, the
    server's own split of a batch-1 request inside its round trip, and replies counted by
    the rows of the batch they ran in (every request of the throughput run answered)."""
    out = str(tmp_path / "serve.jsonl")
    row = bench.main(
        [
            f"--checkpoint={checkpoint}",
            "--requests=8",
            "--seconds=0.5",
            "--clients=3",
            "--max_batch=4",
            f"--out={out}",
        ]
    )
    with open(out) as f:
        assert [json.loads(line) for line in f] == [json.loads(json.dumps(row))]
    assert row["server_rc"] == 0
    assert 0 < row["server_infer_p50_ms"] <= row["server_total_p50_ms"] <= row["server_p50_ms"]
    assert row["in_process_p50_ms"] > 0 and row["batched_sps"] > 0
    assert row["batched_ratio"] == pytest.approx(row["batched_sps"] / row["serial_rps"])
    # one client's rate is the mean round trip's inverse: within the p50 / p99 it brackets
    assert 1e3 / row["server_p99_ms"] <= row["one_client_rps"] <= 1e3 / row["server_p50_ms"] * 2
    assert row["over_one_client"] == pytest.approx(row["clients_rps"] / row["one_client_rps"])
    assert set(row["batches"]) <= {1, 2, 3} and sum(row["batches"].values()) > 0
    # the CPU split: both sides spend CPU on every request, and the two processes together
    # keep busy no more cores than exist (measured over the same wall time as the rate)
    assert row["server_cpu_ms_per_request"] > 0 and row["client_cpu_ms_per_request"] > 0
    cpu_per_request_s = (row["server_cpu_ms_per_request"] + row["client_cpu_ms_per_request"]) / 1e3
    assert row["cores_busy"] == pytest.approx(cpu_per_request_s * row["clients_rps"], rel=0.02)
    assert 0 < row["cores_busy"] <= row["cpu_count"] * 1.05
