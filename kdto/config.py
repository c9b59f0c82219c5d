"""Process-wide JAX set-up that kdto's entry points share (the CLI, notebooks, benchmarks)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = [
    "setup",
    "default_cache_dir",
    "avoid_cpu_pool_deadlock",
    "cpu_pool_size",
    "cpu_codegen_flags",
    "spare_cores",
]

# The XLA:CPU wedge (issue 17; reproducer `benchmarks/hang_reproducer.py`, native stacks in
# docs/decisions/cpu-thread-pool.md).  XLA's thunk executor runs independent thunks
# concurrently on its intra-op pool, one worker per usable core.  jaxlib's batched LAPACK FFI
# kernels (`lapack_dpotrf_ffi` & co., what a vmapped `jnp.linalg.cholesky` / `solve` becomes)
# then split their batch over that same pool (`jax::ParallelBatchMap`) and block until the pieces
# are done.  When every worker is inside such a kernel, no worker is left to run the pieces:
# every thread parks on a futex, forever (jaxlib 0.10.2, 2 cores: 20 of 20 runs of the
# reproducer).  `--xla_cpu_multi_thread_eigen=false` does not touch that pool, and
# `--xla_cpu_use_thunk_runtime=false` is ignored by jaxlib 0.10 (the legacy runtime is gone).
# A pool of one worker runs the batch inline and cannot wedge; XLA sizes its pools from `NPROC`
# when set (abseil's CPU count), else from the process's CPU affinity (`taskset -c 0` worked for
# that reason, pinning the whole process to one core).  kdto sets `NPROC=1`: one XLA worker
# thread, free to run on any core; the other threads (Python, compilation) are unaffected.
# The cost (no intra-op parallelism) was not measured separately; kdto's kernels are small, and
# work that wants both cores should parallelize over processes.
_EIGEN_FLAG = "--xla_cpu_multi_thread_eigen=false"

# XLA:CPU's loop-fusion code generator.  jaxlib 0.10 emits fusions through its MLIR "fusion
# emitters" by default; the older elemental emitter (`--xla_cpu_use_fusion_emitters=false`)
# compiles kdto's programs ~20 % faster, and they run as fast or faster
# (docs/decisions/cpu-codegen.md; `benchmarks/compile_time.py --flags`): paper-4.1's solver
# 20.3-21.8 -> 16.5-17.2 s to compile, 13.5-14.4 -> 12.3-13.6 ms per iteration; a two-state
# problem's solver 4.1 -> 2.9 s; `make test` 20m30s -> 15m04s.  The same mathematics, but not
# the same optimized HLO: this pipeline expands scatters into loops (why
# `benchmarks/hlo_depth.py` compiles with the flag undone).  XLA aborts on a flag it does not
# know, so it is set only for the jaxlib line it was measured on.
_FUSION_FLAG = "--xla_cpu_use_fusion_emitters=false"
_FUSION_FLAG_JAXLIB = ("0.10.",)


def cpu_pool_size() -> str:
    """What `avoid_cpu_pool_deadlock` sets `NPROC` to: `$KDTO_NPROC` if given (`auto` = leave
    XLA's default, one worker per core, which can wedge), else 1."""
    return os.environ.get("KDTO_NPROC", "1").strip() or "1"


def avoid_cpu_pool_deadlock() -> bool:
    """Size XLA:CPU's thread pools so they cannot wedge (see above): `NPROC=1` unless `NPROC` is
    already set or `$KDTO_NPROC=auto`; and `--xla_cpu_multi_thread_eigen=false` in `XLA_FLAGS`
    unless set either way, with `cpu_codegen_flags()` likewise; and `OPENBLAS_NUM_THREADS=1`
    unless set.  Effective only before JAX's CPU backend starts (the first computation);
    `import kdto` calls it.  Returns False when the backend had already started (then a
    warning says the pools keep their size)."""
    # One OpenBLAS thread (unless set): jaxlib's CPU LAPACK kernels (the factorizations of every
    # solver step) run on scipy's OpenBLAS, whose worker threads spin while they wait.  Two kdto
    # processes on 2 cores then slowed each other ~4x (paper-4.1: 0.74 s alone, 3.3 s side by
    # side; 0.75 s with one thread; benchmarks/contention.py).  Read when OpenBLAS loads: an
    # `import scipy.linalg` before `import kdto` keeps OpenBLAS's default.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_multi_thread_eigen" not in flags:
        flags = f"{flags} {_EIGEN_FLAG}".strip()
    for flag in cpu_codegen_flags():
        if flag.split("=")[0] not in flags:
            flags = f"{flags} {flag}".strip()
    os.environ["XLA_FLAGS"] = flags
    size = cpu_pool_size()
    if size.lower() == "auto" or "NPROC" in os.environ:
        return True
    if _backend_started():
        import warnings

        warnings.warn(
            "kdto: JAX's CPU backend started before kdto was imported, so XLA:CPU keeps one "
            "worker per core, which can wedge on batched linear algebra (kdto/config.py). "
            "Import kdto (or set NPROC=1) before the first JAX computation.",
            RuntimeWarning,
            stacklevel=3,
        )
        return False
    os.environ["NPROC"] = size
    return True


def cpu_codegen_flags() -> tuple[str, ...]:
    """The XLA:CPU code generation flags kdto adds to `XLA_FLAGS` (unless `XLA_FLAGS` names them
    either way, or `$KDTO_XLA_DEFAULTS=1` keeps XLA's): `--xla_cpu_use_fusion_emitters=false` on
    the jaxlib line it was measured on (see above), else none."""
    if os.environ.get("KDTO_XLA_DEFAULTS", "0") == "1":
        return ()
    from importlib import metadata

    try:
        version = metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        return ()
    return (_FUSION_FLAG,) if version.startswith(_FUSION_FLAG_JAXLIB) else ()


def _backend_started() -> bool:
    import sys

    xb = sys.modules.get("jax._src.xla_bridge")
    return bool(getattr(xb, "_backends", None))


def default_cache_dir() -> Path:
    """`$KDTO_CACHE_DIR`, else `~/.cache/kdto/jax`."""
    return Path(os.environ.get("KDTO_CACHE_DIR", str(Path.home() / ".cache" / "kdto" / "jax")))


def setup(x64: bool = True, cache_dir: str | os.PathLike | None = None) -> Path | None:
    """Enable float64 (the reference precision; pass `x64=False` to measure float32) and JAX's
    persistent compilation cache, so a second process reuses compiled solvers.

    Also applies `avoid_cpu_pool_deadlock()` (XLA:CPU pools that cannot wedge; see there).  Call it before the first JAX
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


def spare_cores() -> int:
    """The cores this process may run on beyond one (0 on a single core: nothing to gain from
    compiling beside the main thread there, and the main thread's timings would suffer)."""
    try:
        n = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        n = os.cpu_count() or 1
    return max(n - 1, 0)
