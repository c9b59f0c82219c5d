"""`solve_batch`: `kdto.solve` vmapped over a batch of parameters (or `lax.map`-ed, or sharded
over devices in resumable chunks by `kdto.batching.sharded`)."""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx

from kdto._solution import Solution
from kdto._solve import (  # noqa: F401 (BATCH_MODES, check_batch_mode: re-exported)
    BATCH_MODES,
    _batch_inputs,
    _batched_solve,
    _closure_hint,
    _compile_log,
    _no_unknown_keywords,
    check_batch_mode,
)
from kdto.batching.fallbacks import Restart, checked_fallbacks, with_fallbacks
from kdto.batching.sharded import solve_sharded
from kdto.ocp import OCP
from kdto.solvers.base import AbstractSolver

__all__ = ["solve_batch", "BATCH_MODES", "check_batch_mode"]

_solve_batch_jit = eqx.filter_jit(_batched_solve)


def solve_batch(
    ocp: OCP,
    p_batch,
    *,
    num_segments: int = 50,
    method: str = "hermite_simpson",
    guess=None,
    guess_batched: bool = False,
    mesh=None,
    solver: AbstractSolver | None = None,
    dtype: str = "float64",
    state_scale=None,
    control_scale=None,
    batch: str = "vmap",
    devices=None,
    chunk_size: int | None = None,
    workdir=None,
    progress=None,
    fallbacks: Sequence[AbstractSolver | Restart] = (),
    **unknown,
) -> Solution:
    """`vmap` of `solve` over the leading axis of every leaf of `p_batch`.

    Each element carries its own `status`; an infeasible or diverging element does not change the
    others' answers.  `guess` is shared unless `guess_batched=True` (then it has a batch axis).

    `batch`: `"vmap"` (default; every member steps together until the slowest is done, the fast
    path on a GPU), `"compact"` (vmap, and once at most 1/8 of the batch is still running those
    members go on as a batch of that size: the stragglers no longer step the whole batch; the
    solver is compiled twice, `kdto.solvers.compacted_loop`) or `"map"` (`lax.map`: one member
    after the other, each stopping at its own iteration count; on a CPU, where vmap brings no
    parallelism, a batch then costs the sum of its single solves, not B times its slowest).

    `devices` ("all" or a list) shards the batch over several devices, `chunk_size` bounds the
    members per call, `workdir` makes the chunks resumable and `progress(k, n)` is called after
    each chunk (`True`: a tqdm bar on stderr; see `kdto.batching.sharded`).

    `fallbacks`: solvers (or `kdto.Restart(solver)`s) tried in turn on the members that did not
    converge, each pass a batch of those members only (`kdto.batching.fallbacks`; not
    traceable; a `workdir` is used for the primary pass only).  Other arguments as `solve`.
    """
    _no_unknown_keywords("kdto.solve_batch", unknown)
    fallbacks = checked_fallbacks(fallbacks, "kdto.solve_batch", (p_batch, guess))
    if fallbacks:
        kw = dict(
            num_segments=num_segments, method=method, mesh=mesh, dtype=dtype,
            state_scale=state_scale, control_scale=control_scale, batch=batch, devices=devices,
            chunk_size=chunk_size, progress=progress,
        )  # fmt: skip
        # The passes after the first are other batches: a resumable store is for the first.
        run = lambda p, g, batched, s: solve_batch(
            ocp, p, guess=g, guess_batched=batched, solver=s,
            workdir=workdir if s is solver and p is p_batch else None, **kw,
        )  # fmt: skip
        return with_fallbacks(run, p_batch, guess, guess_batched, solver, fallbacks,
                              "kdto.solve_batch")  # fmt: skip
    if devices is not None or chunk_size is not None or workdir is not None or progress:
        return solve_sharded(
            ocp, p_batch, devices=devices, chunk_size=chunk_size, workdir=workdir, progress=progress,
            num_segments=num_segments, method=method, guess=guess, guess_batched=guess_batched,
            mesh=mesh, solver=solver, dtype=dtype, state_scale=state_scale,
            control_scale=control_scale, batch=batch,
        )  # fmt: skip
    ocp, p_batch, guess, tr, setup = _batch_inputs(
        ocp, p_batch, guess, guess_batched, num_segments, method, mesh, solver, dtype,
        state_scale, control_scale, batch,
    )  # fmt: skip
    what = f"kdto.solve_batch, {tr.num_segments} segments"
    with _closure_hint(ocp), _compile_log(what, setup):
        return _solve_batch_jit(ocp, p_batch, guess, tr, setup, guess_batched, batch)
