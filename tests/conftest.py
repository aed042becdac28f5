"""Test-wide settings. XLA and JAX flags must be set before jax is first imported."""

import os
import signal
import tempfile

# jaxlib's batched Cholesky deadlocks on 2-core CPUs under the concurrency-optimised
# scheduler (docs/environment.md); this flag made every measured run pass.
_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
if _FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _FLAG).strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")
# Several test files compile the same programs (MJX's step takes ~15-90 s on 2 cores): a
# persistent compilation cache for this test run lets later files reuse them. Fresh per
# run, so no run depends on another's leftovers.
# Under pytest-xdist the workers inherit the controller's directory and share it. A size
# limit turns on jax's file lock (the filelock package, a torch dependency) around cache
# reads and writes: an unlocked write is not atomic, and another worker could read it half
# written.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="oat_jax_xla_")
os.environ.setdefault("JAX_COMPILATION_CACHE_MAX_SIZE", str(32 << 30))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

# A shell starts background jobs (`cmd &`, nohup) with SIGINT ignored, and an ignored signal
# stays ignored across exec: Python then installs no KeyboardInterrupt handler, and the
# Ctrl-C tests (in this process and in the processes they start) would see nothing. The
# tests need the interactive default, whatever launched them.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
