"""Batches past one device: shard `solve_batch` across every device JAX sees, on one host or many.

This uses JAX's own machinery, not a scheduler of ours: a 1-d `jax.sharding.Mesh` over the
devices with the batch axis sharded (`NamedSharding(mesh, P("batch"))`); the jitted, vmapped
solve then runs each device's slice where its data lives.  The batch is padded to a multiple of
the device count (with copies of its first member) and unpadded after; every member keeps its
own status.

For several hosts, call `initialize()` (a thin wrapper of `jax.distributed.initialize`) in every
process first; each process passes the same full `p_batch`, builds its addressable shards from
it, and gets the full gathered result back.

Chunking (`chunk_size`) bounds the device memory a sweep needs; with `workdir`, each finished
chunk is written atomically (`.npz`, temp file + rename) and a rerun loads finished chunks instead
of recomputing them, so an interrupted sweep restarts where it stopped; a chunk that cannot be
read (truncated, corrupt) is recomputed with a warning, and a resume logs what it reused.
"""

from __future__ import annotations

import hashlib
import logging
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from kdto._solution import Solution
from kdto._solve import _batch_inputs, _batched_solve, _cast
from kdto.batching import store
from kdto.ocp import OCP

__all__ = ["initialize", "resolve_devices", "solve_sharded", "pad_batch"]

log = logging.getLogger("kdto")


def initialize(**kwargs) -> None:
    """Join a multi-host JAX job (`jax.distributed.initialize(**kwargs)`; on managed clusters
    the coordinator address and process ids come from the environment)."""
    jax.distributed.initialize(**kwargs)


def resolve_devices(devices) -> list:
    if devices is None:
        return [jax.devices()[0]]
    if isinstance(devices, str):
        if devices != "all":
            raise ValueError(f"devices must be None, 'all' or a list of devices; got {devices!r}")
        return list(jax.devices())
    devices = list(devices)
    if not devices:
        raise ValueError("devices: empty list")
    return devices


def _batch_size(tree) -> int:
    sizes = {np.shape(x)[0] for x in jax.tree_util.tree_leaves(tree) if np.ndim(x) > 0}
    if len(sizes) != 1:
        raise ValueError(
            f"batched parameters must share one leading axis; got sizes {sorted(sizes)}"
        )
    return sizes.pop()


def pad_batch(tree, multiple: int):
    """Pad the leading axis to a multiple of `multiple` with copies of the first member."""
    b = _batch_size(tree)
    padded = int(math.ceil(b / multiple) * multiple)
    if padded == b:
        return tree, b

    def pad(x):
        x = np.asarray(x)
        return np.concatenate([x, np.repeat(x[:1], padded - b, axis=0)], axis=0)

    return jax.tree_util.tree_map(pad, tree), b


def _sharded_fn(ocp, tr, setup, guess, guess_batched, mesh, batch):
    shard = NamedSharding(mesh, P("batch"))

    def run(p, g):
        return _batched_solve(ocp, p, g, tr, setup, guess_batched, batch)

    return eqx.filter_jit(run), shard


def _to_global(tree, shard: NamedSharding):
    """Host arrays -> global arrays sharded over the batch axis (multi-host safe: every process
    holds the full batch and hands each of its devices its slice)."""

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, shard, lambda idx: x[idx])

    return jax.tree_util.tree_map(put, tree)


def _gather(tree):
    if jax.process_count() == 1:
        return jax.tree_util.tree_map(np.asarray, tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def setup_key(setup) -> str:
    """The setup as saved chunks are keyed on: its repr with the solver's runtime options
    (0-d arrays, `AbstractSolver.as_runtime`) written as their values, not their shapes."""
    return repr(jax.tree_util.tree_map(lambda x: x.item() if eqx.is_array(x) else x, setup))


def _fingerprint(obj) -> str:
    """A description of a pytree that is stable across processes: array bytes, and for callables
    their qualified name and bytecode (object addresses differ from run to run)."""
    h = hashlib.sha256()

    def visit(x):
        if callable(x) and hasattr(x, "__code__"):
            h.update(f"{getattr(x, '__module__', '')}.{getattr(x, '__qualname__', '')}".encode())
            h.update(x.__code__.co_code)
            h.update(repr(x.__code__.co_consts).encode())
        elif eqx.is_array_like(x) and not isinstance(x, str):
            a = np.asarray(x)
            h.update(
                str(a.dtype).encode() + str(a.shape).encode() + np.ascontiguousarray(a).tobytes()
            )
        else:
            h.update(repr(x).encode())

    leaves = jax.tree_util.tree_leaves(obj, is_leaf=callable)
    for leaf in leaves:
        visit(leaf)
    for name in (
        "dynamics",
        "running_cost",
        "terminal_cost",
        "path_constraints",
        "boundary_constraints",
    ):
        fn = getattr(obj, name, None)
        if fn is not None:
            visit(fn)
    return h.hexdigest()


def solve_sharded(
    ocp: OCP,
    p_batch,
    *,
    devices="all",
    chunk_size: int | None = None,
    workdir: str | Path | None = None,
    progress: Callable[[int, int], None] | bool | None = None,
    num_segments: int = 50,
    method: str = "hermite_simpson",
    guess=None,
    guess_batched: bool = False,
    mesh=None,
    solver=None,
    dtype: str = "float64",
    state_scale=None,
    control_scale=None,
    batch: str = "vmap",
) -> Solution:
    """`kdto.solve_batch` spread over `devices` (None: one device; "all": every device JAX sees,
    across hosts; or a list), in chunks of `chunk_size` members (rounded up to a multiple of the
    device count), resumable through `workdir`.  Returns the gathered `Solution` with the
    original batch size; per-member status is kept.  Other arguments as `kdto.solve_batch`."""
    # The same checks and casts as an unsharded batch (one function does both).
    ocp_c, _, guess, tr, setup = _batch_inputs(
        ocp, p_batch, guess, guess_batched, num_segments, method, mesh, solver, dtype,
        state_scale, control_scale, batch,
    )  # fmt: skip
    dtype = tr.mesh.dtype
    devs = resolve_devices(devices)
    nd = len(devs)
    dmesh = Mesh(np.asarray(devs), ("batch",))
    p_host = jax.tree_util.tree_map(np.asarray, p_batch)
    b = _batch_size(p_host)
    chunk = b if chunk_size is None else int(chunk_size)
    if chunk < 1:
        raise ValueError("chunk_size must be >= 1")
    chunk = int(math.ceil(min(chunk, b) / nd) * nd)
    fn, shard = _sharded_fn(ocp_c, tr, setup, guess, guess_batched, dmesh, batch)
    g_host = jax.tree_util.tree_map(np.asarray, guess) if guess is not None else None

    # The structure of one result, for loading saved chunks.
    template = jax.eval_shape(
        lambda p, g: _batched_solve(ocp_c, p, g, tr, setup, guess_batched, batch),
        _cast(jax.tree_util.tree_map(lambda x: x[:1], p_host), dtype),
        _cast(jax.tree_util.tree_map(lambda x: x[:1], g_host), dtype)
        if guess_batched
        else _cast(g_host, dtype),
    )
    leaves_t, treedef = jax.tree_util.tree_flatten(template)
    meta = {
        "segments": tr.num_segments,
        "method": method,
        "setup": setup_key(setup),
        "batch": batch,
        "dtype": str(jnp.dtype(dtype)),
        "ocp": _fingerprint(ocp),
        "p": hashlib.sha256(
            b"".join(np.ascontiguousarray(x).tobytes() for x in jax.tree_util.tree_leaves(p_host))
        ).hexdigest(),
    }

    def work(a, stop):
        sub = jax.tree_util.tree_map(lambda x: x[a:stop], p_host)
        sub, n_real = pad_batch(sub, nd)
        gsub = g_host
        if guess_batched:
            gsub, _ = pad_batch(jax.tree_util.tree_map(lambda x: x[a:stop], g_host), nd)
            gsub = _to_global(_cast(gsub, dtype), shard)
        elif gsub is not None:
            gsub = _cast(gsub, dtype)
        out = _gather(fn(_to_global(_cast(sub, dtype), shard), gsub))
        return [
            np.asarray(x)[:n_real] if np.ndim(x) > 0 else np.asarray(x)
            for x in jax.tree_util.tree_leaves(out)
        ]

    parts, _ = store.run_chunked(
        work, b, chunk, workdir, meta, progress, codec=store.NpzLeaves(leaves_t)
    )
    joined = [
        np.concatenate([pt[i] for pt in parts], axis=0) if np.ndim(parts[0][i]) > 0 else parts[0][i]
        for i in range(len(leaves_t))
    ]
    return jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x) for x in joined])


def device_count_summary(devices: Sequence | None = None) -> dict:
    devs = resolve_devices(devices or "all")
    return {"devices": len(devs), "platform": devs[0].platform, "processes": jax.process_count()}
