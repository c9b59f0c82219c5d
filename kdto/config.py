"""Process-wide JAX set-up that kdto's entry points share (the CLI, notebooks, benchmarks)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["setup", "default_cache_dir", "avoid_cpu_pool_deadlock"]

# XLA:CPU's multi-threaded Eigen pool can wedge: every XLA thread parks on a futex and
# `block_until_ready` never returns (seen here three times on a loaded 2-core machine, in the
# solver's and the analysis' nested while loops; also reported upstream, e.g.
# PyAutoLabs/PyAutoFit#1528, where this flag removed the hangs).  Single-threaded Eigen costs
# little for kdto: its work is many small matrices, and batches parallelize through vmap.
_EIGEN_FLAG = "--xla_cpu_multi_thread_eigen=false"


def avoid_cpu_pool_deadlock() -> None:
    """Add `--xla_cpu_multi_thread_eigen=false` to `XLA_FLAGS` unless it is set either way.
    Effective only before JAX's CPU backend starts (before the first computation)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_multi_thread_eigen" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {_EIGEN_FLAG}".strip()


def default_cache_dir() -> Path:
    """`$KDTO_CACHE_DIR`, else `~/.cache/kdto/jax`."""
    return Path(os.environ.get("KDTO_CACHE_DIR", str(Path.home() / ".cache" / "kdto" / "jax")))


def setup(x64: bool = True, cache_dir: str | os.PathLike | None = None) -> Path | None:
    """Enable float64 (the reference precision; pass `x64=False` to measure float32) and JAX's
    persistent compilation cache, so a second process reuses compiled solvers.

    Also applies `avoid_cpu_pool_deadlock()` (see there).  Call it before the first JAX
    computation.  Returns the cache directory, or None when it cannot be created (the cache is
    then simply off)."""
    avoid_cpu_pool_deadlock()
    import jax

    os.environ["JAX_ENABLE_X64"] = "1" if x64 else "0"
    jax.config.update("jax_enable_x64", bool(x64))
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return cache
