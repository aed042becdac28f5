"""What the policy server adds to a policy call, and what its dynamic batching buys.

    python -m bench.serve_latency                      # a tiny random model, CPU
    python -m bench.serve_latency --checkpoint=runs/sim_small --frame=224 --out=serve.jsonl

Starts `python -m oat_jax.serve` as its own process on loopback (127.0.0.1, a port from the
OS) and measures, with openpi's protocol (`oat_jax.serve.packb` / `unpackb`, one websocket
connection per client):

- in-process: `serve.policy_actions` at batch 1 on an already prepared image, `--requests`
  calls in this process (the server idle): p50 / p99, and the serial calls per second;
  then calls at `--max_batch`: their samples per second bound what batching can buy here;
- server, batch 1: one client sending `--requests` requests one after another
  (`--frame` px camera frames, which the server resizes): p50 / p99 round trip, and the
  latency added over the in-process call (p50 - p50, p99 - p99);
- throughput: `--clients` clients, each a thread with its own connection sending requests
  back to back for `--seconds`: requests per second, and that over the serial in-process
  calls' rate and over one client's serial round trips through the server (what the
  server's batching adds); and the CPU it took: CPU ms per request in the server and in
  the client threads, and the cores both kept busy (near the core count: CPU-bound).

Without --checkpoint the model is configs/<--config>.py (default tiny) with 'patches' tokens
(no helper models) and random weights (`random_checkpoint`). Prints one table; --out appends
the row.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import queue
import re
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from bench import common

# This process and the server's share one device: JAX's default preallocation (75 % of the
# device's memory per process) would leave the second of them short, so both allocate as
# they go (after the warm-up calls neither allocates again).
SHARED_DEVICE_ENV = {"XLA_PYTHON_CLIENT_PREALLOCATE": "false"}

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

INSTRUCTIONS = ("put the red block on the plate", "push the blue cube to the left")
READY = re.compile(r"serving .* on ws://([\d.]+):(\d+)")


def random_checkpoint(path: str, config: str = "tiny", seed: int = 1) -> str:
    """A servable VLA checkpoint of configs/<config>.py's model (`name:variant` picks a
    variant, e.g. 'tiny:l1', a chunked head with a proprio token) with 'patches' tokens
    (nothing for a robot to label), random weights, a local tokenizer of INSTRUCTIONS, and
    norm statistics of random actions (and proprio); returns `path`."""
    import importlib

    from flax import nnx

    from oat_jax import actions as A
    from oat_jax import checkpoint as ckpt_lib
    from oat_jax import text
    from oat_jax.models import vla as vla_lib

    name, _, variant = config.partition(":")
    c = importlib.import_module(f"configs.{name}").get_config(variant)
    tok = text.Tokenizer.train_local(list(INSTRUCTIONS))
    c.stage = "vla"
    c.model.visual_tokenizer = "patches"
    c.model.vocab_size = tok.padded_vocab_size
    c.tokenizer.max_len = 32  # 64 patch tokens + 32 + 7 actions fit the test LLM's 128
    model = vla_lib.build_vla(c.model, seed=seed)
    r = np.random.default_rng(seed)
    stats = A.compute_norm_stats(r.normal(size=(256, 7)))
    extra = {"stage": "vla"}
    if c.model.proprio:
        extra["proprio_stats"] = A.proprio_stats(
            r.normal(size=(256, c.model.proprio_dim))
        ).to_dict()
    ckpt_lib.save_params(
        path,
        nnx.to_pure_dict(nnx.state(model)),
        c,
        norm_stats=stats,
        tokenizer_bytes=tok.to_bytes(),
        tokenizer_kind=tok.kind,
        extra=extra,
    )
    return path


def start_server(
    checkpoint: str,
    *args: str,
    timeout_s: float = 300.0,
    env: dict | None = None,
    log_path: str | None = None,
) -> tuple[subprocess.Popen, int]:
    """`python -m oat_jax.serve` on 127.0.0.1 and a port from the OS; returns the process
    and its port once it listens (its stderr goes to `log_path`). Raises RuntimeError with
    the log's tail if it exits or does not listen within `timeout_s`."""
    log = open(log_path or os.devnull, "w")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "oat_jax.serve",
            f"--checkpoint={checkpoint}",
            "--host=127.0.0.1",
            "--port=0",
            *args,
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=log,
        text=True,
        env=dict(os.environ, **SHARED_DEVICE_ENV, **(env or {})),
    )
    log.close()
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [lines.put(l) for l in proc.stdout], daemon=True).start()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=1.0)
        except queue.Empty:
            if proc.poll() is not None:
                break
            continue
        m = READY.search(line)
        if m:
            return proc, int(m.group(2))
    proc.kill()
    proc.wait()
    tail = open(log_path).read()[-2000:] if log_path else ""
    raise RuntimeError(f"server did not start (rc {proc.returncode}):\n{tail}")


def stop_server(proc: subprocess.Popen, timeout_s: float = 60.0) -> int:
    """SIGTERM, then the exit status (killed after `timeout_s`)."""
    proc.terminate()
    try:
        return proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def connect(stack: contextlib.ExitStack, port: int):
    """(connection, metadata) as openpi's WebsocketClientPolicy opens them; `stack`
    closes the connection."""
    from websockets.sync.client import connect as ws_connect

    from oat_jax.serve import unpackb

    ws = stack.enter_context(ws_connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None))
    return ws, unpackb(ws.recv())


def request(frame: int, seed: int = 0, state_dim: int = 0) -> dict:
    """A LIBERO-example request: a random `frame` px camera frame, a prompt, and a random
    robot state of `state_dim` (for a model with a proprio token)."""
    r = np.random.default_rng(seed)
    out = {
        "observation/image": r.integers(0, 256, (frame, frame, 3)).astype(np.uint8),
        "prompt": INSTRUCTIONS[seed % len(INSTRUCTIONS)],
    }
    if state_dim:
        out["observation/state"] = r.normal(size=state_dim).astype(np.float32)
    return out


def infer(ws, payload: bytes) -> dict:
    from oat_jax.serve import unpackb

    ws.send(payload)
    reply = ws.recv()
    if isinstance(reply, str):
        raise RuntimeError(f"server error: {reply}")
    return unpackb(reply)


def percentiles(seconds: list[float]) -> tuple[float, float]:
    ms = np.asarray(seconds) * 1000
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 99))


def in_process(
    checkpoint: str, frame: int, n: int, max_batch: int = 1
) -> tuple[list[float], int, float]:
    """Seconds per batch-1 policy call on a prepared image (after one warm-up call), the
    robot state's size the model reads (0: none), and the samples per second of in-process
    calls at `max_batch`: what dynamic batching can reach at best on this device."""
    from oat_jax import serve

    runner, _ = serve.load_runner(checkpoint)
    req = serve.parse_request(request(frame, state_dim=runner.proprio_dim))
    item = runner.prepare(req)

    def timed(b: int, calls: int) -> list[float]:
        runner([item] * b, b)
        out = []
        for _ in range(calls):
            t = time.perf_counter()
            runner([item] * b, b)
            out.append(time.perf_counter() - t)
        return out

    times = timed(1, n)
    batched = timed(max_batch, max(n // max_batch, 10))
    return times, runner.proprio_dim, max_batch / float(np.mean(batched))


def serial_client(
    port: int, frame: int, n: int, state_dim: int = 0
) -> tuple[list[float], list[float], list[float]]:
    """Round-trip seconds of `n` requests sent one after another on one connection, and
    the server's own account of them (`server_timing`): milliseconds from handing the
    prepared request to the batcher to its actions (infer_ms), and from receiving the
    previous request to sending its reply (prev_total_ms). Round trip minus total is the
    network and the client; total minus infer is parsing, preprocessing and packing."""
    from oat_jax.serve import packb

    with contextlib.ExitStack() as stack:
        ws, _ = connect(stack, port)
        payload = packb(request(frame, state_dim=state_dim))
        infer(ws, payload)  # the first request after connect
        times, infer_ms, total_ms = [], [], []
        # a reply tells the previous request's total: one request more closes the last,
        # so the three lists pair request by request (infer <= total <= round trip)
        for i in range(n + 1):
            t = time.perf_counter()
            timing = infer(ws, payload)["server_timing"]
            if i:
                total_ms.append(timing["prev_total_ms"])
            if i < n:
                times.append(time.perf_counter() - t)
                infer_ms.append(timing["infer_ms"])
    return times, infer_ms, total_ms


def cpu_seconds(pid: int | None = None) -> float:
    """User + system CPU seconds of process `pid` (default: this one), all its threads."""
    import psutil

    t = psutil.Process(pid).cpu_times()
    return t.user + t.system


def concurrent_clients(
    port: int, frame: int, clients: int, seconds: float, state_dim: int = 0, server_pid=None
) -> tuple[float, dict[int, int], dict[str, float]]:
    """(requests per second over `clients` connections, replies by batch rows, CPU use):
    CPU use is the CPU milliseconds per request of the server process and of this one (the
    client threads), and the cores the two kept busy on average (their CPU seconds over the
    wall time). Cores busy near the machine's core count mean the run is CPU-bound: no
    batching can serve more requests than the cores can parse, resize and send."""
    from oat_jax.serve import packb

    stack = contextlib.ExitStack()
    conns = [connect(stack, port)[0] for _ in range(clients)]
    payloads = [packb(request(frame, seed=i, state_dim=state_dim)) for i in range(clients)]
    for ws, p in zip(conns, payloads):
        infer(ws, p)
    counts, batches = [0] * clients, [dict() for _ in range(clients)]
    start = threading.Barrier(clients + 1)
    stop_at = [0.0]

    def run(i):
        start.wait()
        while time.perf_counter() < stop_at[0]:
            rows = int(infer(conns[i], payloads[i])["server_timing"]["batch"])
            batches[i][rows] = batches[i].get(rows, 0) + 1
            counts[i] += 1

    threads = [threading.Thread(target=run, args=(i,)) for i in range(clients)]
    for t in threads:
        t.start()
    stop_at[0] = time.perf_counter() + seconds
    cpu0 = (cpu_seconds(server_pid), cpu_seconds())
    t0 = time.perf_counter()
    start.wait()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    cpu1 = (cpu_seconds(server_pid), cpu_seconds())
    stack.close()
    n = max(sum(counts), 1)
    server_cpu, client_cpu = cpu1[0] - cpu0[0], cpu1[1] - cpu0[1]
    cpu = {
        "server_cpu_ms_per_request": 1e3 * server_cpu / n,
        "client_cpu_ms_per_request": 1e3 * client_cpu / n,
        "cores_busy": (server_cpu + client_cpu) / wall,
    }
    merged: dict[int, int] = {}
    for b in batches:
        for k, v in b.items():
            merged[k] = merged.get(k, 0) + v
    return sum(counts) / wall, dict(sorted(merged.items())), cpu


def device_name() -> str:
    import jax

    d = jax.devices()[0]
    return f"CPU ({os.cpu_count()} cores)" if d.platform == "cpu" else d.device_kind


def main(argv=None) -> dict:
    for k, v in SHARED_DEVICE_ENV.items():  # read when JAX first starts its backend
        os.environ.setdefault(k, v)
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--checkpoint",
        default="",
        help="VLA checkpoint (default: --config's model with random weights)",
    )
    p.add_argument(
        "--config", default="tiny", help="configs/<name>.py[:variant] without --checkpoint"
    )
    p.add_argument("--frame", type=int, default=224, help="camera frame side sent (px)")
    p.add_argument("--requests", type=int, default=200, help="sequential calls timed")
    p.add_argument("--clients", type=int, default=8)
    p.add_argument("--seconds", type=float, default=10.0, help="throughput run length")
    p.add_argument("--max_batch", type=int, default=8)
    p.add_argument("--max_wait_ms", type=float, default=5.0)
    p.add_argument("--out", default="", help="append the row to this JSON-lines file")
    args = p.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="serve_bench_") as tmp:
        ckpt = args.checkpoint or random_checkpoint(os.path.join(tmp, "model"), args.config)
        local, state_dim, batched_sps = in_process(ckpt, args.frame, args.requests, args.max_batch)
        proc, port = start_server(
            ckpt,
            f"--max_batch={args.max_batch}",
            f"--max_wait_ms={args.max_wait_ms}",
            log_path=os.path.join(tmp, "server.log"),
        )
        try:
            remote, infer_ms, total_ms = serial_client(port, args.frame, args.requests, state_dim)
            rps, batches, cpu = concurrent_clients(
                port, args.frame, args.clients, args.seconds, state_dim, proc.pid
            )
        finally:
            rc = stop_server(proc)
    (l50, l99), (r50, r99) = percentiles(local), percentiles(remote)
    serial_rps = 1.0 / float(np.mean(local))
    one_client_rps = 1.0 / float(np.mean(remote))  # dynamic batching's own baseline
    row = {
        "bench": "serve_latency",
        "device": device_name(),
        "date": time.strftime("%Y-%m-%d", time.gmtime()),
        "command": "python -m bench.serve_latency "
        + " ".join(argv if argv is not None else sys.argv[1:]),
        "checkpoint": args.checkpoint or f"{args.config} (random, patches)",
        "frame": args.frame,
        "in_process_p50_ms": l50,
        "in_process_p99_ms": l99,
        "server_p50_ms": r50,
        "server_p99_ms": r99,
        "added_p50_ms": r50 - l50,
        "added_p99_ms": r99 - l99,
        "server_infer_p50_ms": float(np.percentile(infer_ms, 50)),
        "server_total_p50_ms": float(np.percentile(total_ms, 50)),
        "serial_rps": serial_rps,
        "batched_sps": batched_sps,
        "batched_ratio": batched_sps / serial_rps,
        "clients": args.clients,
        "clients_rps": rps,
        "throughput_ratio": rps / serial_rps,
        "one_client_rps": one_client_rps,
        "over_one_client": rps / one_client_rps,
        "batches": batches,
        **cpu,
        "cpu_count": os.cpu_count(),
        "server_rc": rc,
    }
    common.append_row(args.out, row)
    f = lambda v: common.fmt(v, ".2f")
    print(
        common.markdown_table(
            [
                "device",
                "in-process p50 / p99 ms",
                "server p50 / p99 ms",
                "added p50 / p99 ms",
                "serial req/s",
                f"batch-{args.max_batch} calls, samples/s",
                f"{args.clients} clients req/s",
                "over serial",
                "over 1 client",
            ],
            [
                [
                    row["device"],
                    f"{f(l50)} / {f(l99)}",
                    f"{f(r50)} / {f(r99)}",
                    f"{f(r50 - l50)} / {f(r99 - l99)}",
                    f"{serial_rps:.0f}",
                    f"{batched_sps:.0f} ({batched_sps / serial_rps:.2f}x)",
                    f"{rps:.0f}",
                    f"{rps / serial_rps:.2f}x",
                    f"{row['over_one_client']:.2f}x ({one_client_rps:.0f})",
                ]
            ],
        )
    )
    print(
        f"server's account at p50 (batch 1): {row['server_total_p50_ms']:.2f} ms from request "
        f"to reply, of which {row['server_infer_p50_ms']:.2f} ms in the batcher and the policy"
    )
    print(
        f"{args.clients} clients: {cpu['cores_busy']:.2f} of {os.cpu_count()} cores busy; CPU "
        f"per request {cpu['server_cpu_ms_per_request']:.2f} ms in the server, "
        f"{cpu['client_cpu_ms_per_request']:.2f} ms in the clients"
    )
    print(f"replies by batch rows: {batches}; server exit status {rc}")
    return row


if __name__ == "__main__":
    main()
