"""Test configuration: float64 everywhere, a persistent compilation cache, shared fixtures."""

import os
import pathlib

os.environ.setdefault("JAX_ENABLE_X64", "1")
# XLA:CPU pools of one worker (kdto/config.py, issue 17), before any test starts JAX's backend
# (a module may compute before it imports kdto, which would set it too).
os.environ.setdefault("NPROC", "1")
# XLA:CPU's multi-threaded Eigen pool can deadlock (see kdto.config); subprocesses inherit it.
if "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false"
    ).strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
_cache = pathlib.Path(__file__).resolve().parents[1] / ".jax_cache"
jax.config.update("jax_compilation_cache_dir", str(_cache))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _release_executables():
    """Free the compiled executables after each test module: on XLA:CPU every compiled
    detumbling solver holds thousands of memory mappings, and one worker process that runs many
    modules otherwise reaches the kernel's vm.max_map_count (65,530) and aborts.  What a later
    module needs again comes back from the persistent cache."""
    yield
    jax.clear_caches()


@pytest.fixture(scope="session")
def model():
    import kdto.detumble

    return kdto.detumble.models.load()


@pytest.fixture(scope="session")
def mj_model():
    import kdto.detumble

    return kdto.detumble.models.load_mujoco()
