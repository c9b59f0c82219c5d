"""Minimal reproducer of the XLA:CPU wedge behind issue 17 (jaxlib 0.10.2, 2 CPU cores).

    python benchmarks/hang_reproducer.py            # NPROC unset: XLA pools of 2 -> hangs
    NPROC=1 python benchmarks/hang_reproducer.py    # pools of one (what kdto.setup() sets): runs

Two independent batched Cholesky factorizations in one jitted program.  XLA's thunk executor
runs independent thunks concurrently on its intra-op pool (one worker per core); jaxlib's LAPACK
FFI kernel (`lapack_dpotrf_ffi`) then splits its batch over that same pool
(`jax::ParallelBatchMap`) and blocks in `BlockingCounter::Wait` for the pieces.  With both
workers inside such a kernel, no worker is left to run the pieces: every thread parks on a futex
and `block_until_ready` never returns.  A pool of one runs the batch inline and cannot wedge.
Exits 0 after `--calls` calls, or 3 (kdto's watchdog; `--native` adds the C++ stacks) when wedged.
"""

import argparse
import importlib.util
import os
import time
from pathlib import Path

os.environ["JAX_ENABLE_X64"] = "1"

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

# kdto's watchdog alone (importing kdto would size the pools and hide the bug; it also runs where
# only jax is installed, e.g. the GPU image's jax 0.11 on its CPU backend).
_spec = importlib.util.spec_from_file_location(
    "_watchdog", Path(__file__).resolve().parents[1] / "kdto" / "_watchdog.py"
)
_wd = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_wd)

ap = argparse.ArgumentParser()
ap.add_argument("--calls", type=int, default=1000)
ap.add_argument("--batch", type=int, default=64)
ap.add_argument("--stall", type=float, default=20.0)
ap.add_argument("--native", action="store_true", help="also print the C++ stacks (gdb) on a wedge")
a = ap.parse_args()


@jax.jit
def two_choleskys(A, B):
    return jnp.linalg.cholesky(A + 1.0).sum() + jnp.linalg.cholesky(B + 2.0).sum()


n = 48
M = jax.random.normal(jax.random.key(0), (a.batch, n, n))
A = M @ jnp.swapaxes(M, 1, 2) + n * jnp.eye(n)
ncpu = len(os.sched_getaffinity(0))
print(f"jax {jax.__version__}, {ncpu} CPUs usable, NPROC={os.environ.get('NPROC')}", flush=True)
t0 = time.perf_counter()
with _wd.Watchdog(a.stall, native=a.native):
    for _ in range(a.calls):
        two_choleskys(A, A * 1.5).block_until_ready()
print(f"{a.calls} calls in {time.perf_counter() - t0:.1f} s, no wedge")
