"""Process-wide JAX set-up that kdto's entry points share (the CLI, notebooks, benchmarks)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["setup", "default_cache_dir"]


def default_cache_dir() -> Path:
    """`$KDTO_CACHE_DIR`, else `~/.cache/kdto/jax`."""
    return Path(os.environ.get("KDTO_CACHE_DIR", str(Path.home() / ".cache" / "kdto" / "jax")))


def setup(x64: bool = True, cache_dir: str | os.PathLike | None = None) -> Path | None:
    """Enable float64 (the reference precision; pass `x64=False` to measure float32) and JAX's
    persistent compilation cache, so a second process reuses compiled solvers.

    Call it before the first JAX computation.  Returns the cache directory, or None when it
    cannot be created (the cache is then simply off)."""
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
