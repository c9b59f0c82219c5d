"""`benchmarks/gpu_profile.py`'s reading of a profile (issue 19: where a batch step's time goes),
on a CPU trace of a small program whose kernels are known: a loop of `k` Cholesky
factorizations runs `k` Cholesky kernels, and the summed kernel time lies within the call."""

import glob
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import gpu_profile  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402


def test_kinds_of_kernel_names():
    trsm = "void batch_trsm_left_kernel<double, 64, 4>(cublasTrsmBatchParams2<double>)"
    assert gpu_profile.kind_of(trsm) == "triangular"
    assert gpu_profile.kind_of("void potrf_cta_lower_batch<double>") == "factor"
    assert gpu_profile.kind_of("cholesky.3") == "factor"
    assert gpu_profile.kind_of("gemm_fusion_dot_393") == "product"
    assert gpu_profile.kind_of("MemcpyD2D") == "copy"
    assert gpu_profile.kind_of("loop_add_fusion_26") == "fusion"
    assert gpu_profile.kind_of("while.7") == "other"


def test_summary_counts_the_kernels_of_a_known_program(tmp_path):
    k = 7

    @jax.jit
    def f(a):
        def body(_, x):
            return jnp.linalg.cholesky(x @ x.T + 40.0 * jnp.eye(40)) / 10.0

        return jax.lax.fori_loop(0, k, body, a)

    a = jnp.eye(40)
    f(a).block_until_ready()
    with jax.profiler.trace(str(tmp_path)):
        t0 = time.perf_counter()
        f(a).block_until_ready()
        wall = time.perf_counter() - t0
    path = glob.glob(os.path.join(tmp_path, "**", "*.xplane.pb"), recursive=True)[-1]
    s = gpu_profile.summarize(path, k, wall)
    chol = [t for t in s["top"] if t["name"].startswith("cholesky")]
    assert sum(t["count"] for t in chol) == k
    assert s["by_kind_s"]["factor"] > 0
    assert 0 < s["busy_s"] <= s["kernel_s"] + 1e-9
    assert s["busy_s"] <= wall
    assert s["kernels"] >= k and s["kernels_per_step"] == s["kernels"] / k
