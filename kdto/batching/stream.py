"""A stream of problems through a fixed number of batch slots (`kdto.solve_stream`).

A vmapped `solve_batch` runs until its slowest member is done: on random detumbling states
the iteration counts spread from ~15 to ~230 (docs/archive/results-history.md, "Iteration counts of a batch"), so most of a large batch's
member-iterations are spent on members that have already finished.  Here `slots` problems are in
flight at once; every `chunk` iterations the finished ones leave and waiting problems take their
slots (a fresh `init` there), so the batch stays full of unfinished work.  Once every problem
has been loaded, the slots drain; with `tail_slots`, as soon as at most that many members are
still running they move to a stream of `tail_slots` slots (the step compiled once more, at that
size), so the last stragglers, often a few members that run to the iteration limit, no longer
step at the full slot count (as `solve_batch(..., batch="compact")` does inside one loop).
Measured (benchmarks/RESULTS.md): 4,096 random detumbling problems in `slots=1024, chunk=10,
tail_slots=128` at 55.5 solves/s on an H200, 1.54x `batch="compact"` on the same card (60.3 with the
adaptive barrier).

Each member takes the steps it takes in `solve` (its iteration counter travels with its state,
so `max_iterations` and the status codes mean the same thing); only the grouping of members into
vmapped calls differs.  Differently sized vmapped programs round differently, and on
ill-conditioned problems (random detumbling states) that can change a member's iteration count
or, rarely, its local optimum, as it does between `solve_batch` sizes.  The loop runs on the host between jitted calls, so the stream is not
traceable: for gradients through the optimum use `solve` / `solve_batch`.

`fallbacks`: solvers tried in turn on the members that did not converge, each pass another
stream of the failed members only (`kdto.batching.fallbacks`, shared with `solve_batch`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from kdto._solution import Solution
from kdto._solve import _batch_inputs, _build_nlp, _finish, _prepare, _warm_multipliers
from kdto.batching.fallbacks import Restart, checked_fallbacks, with_fallbacks
from kdto.batching.store import progress_bar
from kdto.ocp import OCP
from kdto.solvers import driver, members
from kdto.solvers.base import AbstractSolver

__all__ = ["solve_stream"]

log = logging.getLogger("kdto")


def _init_one(ocp, p, guess, tr, setup):
    scaling, z0 = _prepare(ocp, p, guess, tr, setup)
    nlp = _build_nlp(ocp, tr, p, scaling, setup.solver.linear_solver)
    # A `Solution` as the guess also brings its multipliers, as in `solve` (`_solve_impl`).
    warm = _warm_multipliers(ocp, guess, scaling, z0, nlp) if setup.warm_multipliers else None
    st = setup.solver.init(nlp, z0) if warm is None else setup.solver.init(nlp, z0, warm)
    return scaling, st


def _run_one(ocp, p, scaling, st, tr, setup, k):
    """At most `k` more steps of one member's solver (none once it has terminated), and
    whether it has terminated."""
    nlp = _build_nlp(ocp, tr, p, scaling, setup.solver.linear_solver)
    st = driver.advance(setup.solver, nlp, st, k)
    return st, setup.solver.terminate(nlp, st)


def _result_one(ocp, p, scaling, st, tr, setup):
    nlp = _build_nlp(ocp, tr, p, scaling, setup.solver.linear_solver)
    return _finish(ocp, p, tr, scaling, setup.solver.postprocess(nlp, st))


def _init_slots(ocp, p, guess, tr, setup, guess_batched):
    return eqx.filter_vmap(
        lambda pp, g: _init_one(ocp, pp, g, tr, setup), in_axes=(0, 0 if guess_batched else None)
    )(p, guess)


# Every host-side step below is one jitted program of fixed shapes, so a refill of any number of
# slots reuses the same compiled code (eager indexing with index arrays of varying length would
# compile new gathers and scatters for every leaf at every new size).  The programs that run the
# solver's code (`_start`, `_refill`, `_run_slots`, `_results`) see only slot-sized arrays:
# a stream of another number of problems compiles only `_take`, `_collect` and `_concat`
# (gathers, scatters and a concatenation), so a warm-up at one size serves every size.


@eqx.filter_jit
def _start(ocp, p_s, g_s, tr, setup, guess_batched):
    return _init_slots(ocp, p_s, g_s, tr, setup, guess_batched)


@eqx.filter_jit
def _run_slots(ocp, p, scaling, st, tr, setup, k):
    return eqx.filter_vmap(lambda pp, sc, s: _run_one(ocp, pp, sc, s, tr, setup, k))(p, scaling, st)


@eqx.filter_jit
def _refill(ocp, tr, setup, guess_batched, p_s, g_s, scaling, st, load, p_new, g_new):
    """Slots where `load` take the member in `p_new` (and `g_new`, the slots' rows of the
    batch) and start afresh; the others keep their state."""
    p_s = members.select(load, p_new, p_s)
    if guess_batched:
        g_s = members.select(load, g_new, g_s)
    fresh = _init_slots(ocp, p_s, g_s, tr, setup, guess_batched)
    scaling, st = members.select(load, fresh, (scaling, st))
    return p_s, g_s, scaling, st


@eqx.filter_jit
def _take(tree, idx):
    return jax.tree_util.tree_map(lambda a: a[idx], tree)


@eqx.filter_jit
def _collect(buf, scaling, st, done_now, member):
    """Write the slots finished in this chunk into their members' rows of `buf` (the others
    into its spare last row)."""
    spare = jax.tree_util.tree_leaves(buf)[0].shape[0] - 1
    idx = jnp.where(done_now, member, spare)
    return jax.tree_util.tree_map(lambda b, a: b.at[idx].set(a), buf, (scaling, st))


@eqx.filter_jit
def _results(ocp, p, scaling, st, tr, setup):
    return eqx.filter_vmap(lambda pp, sc, s: _result_one(ocp, pp, sc, s, tr, setup))(p, scaling, st)


@eqx.filter_jit
def _concat(parts, n):
    return jax.tree_util.tree_map(lambda *a: jnp.concatenate(a)[:n], *parts)


def _finish_all(ocp, p_batch, buf, tr, setup, size):
    """The members' `Solution`s, `size` at a time (the last group padded with the last
    member), so the result program is the one compiled at the slot count."""
    n = int(jax.tree_util.tree_leaves(p_batch)[0].shape[0])
    parts = []
    for lo in range(0, n, size):
        idx = np.minimum(np.arange(lo, lo + size), n - 1)
        p, (scaling, st) = _take((p_batch, buf), idx)
        parts.append(_results(ocp, p, scaling, st, tr, setup))
    return parts[0] if n == size else _concat(parts, n)


def solve_stream(
    ocp: OCP,
    p_batch,
    *,
    slots: int = 64,
    chunk: int = 20,
    tail_slots: int | None = None,
    num_segments: int = 50,
    method: str = "hermite_simpson",
    guess=None,
    guess_batched: bool = False,
    mesh=None,
    solver=None,
    dtype: str = "float64",
    state_scale=None,
    control_scale=None,
    progress: bool | Callable[[int, int], None] | None = None,
    fallbacks: Sequence[AbstractSolver | Restart] = (),
) -> Solution:
    """Solve every member of `p_batch` (leading axis of every leaf) with at most `slots` in
    flight, refilling finished slots every `chunk` iterations (module docstring).

    Arguments as `solve_batch`, plus `slots` (the vmapped batch size), `chunk` (iterations
    between refills), `tail_slots` (default `None`: off; else once nothing is left to load and
    at most `tail_slots` members are running, they go on in that many slots, at the cost of
    compiling the step at that size too) and `progress`: `True` shows a tqdm bar of the
    finished members on stderr, a callable `progress(finished, total)` is called after each chunk (default `None`:
    silent; the results do not depend on it), and `fallbacks` (solvers, or `Restart`s, tried in
    turn on the members that did not converge; module docstring).  Returns the batched
    `Solution` in member order, as `solve_batch` does (the same member-by-member computation, up to rounding).  Not
    traceable (no `jit` / `grad` around it)."""
    if slots < 1 or chunk < 1:
        raise ValueError(f"slots and chunk must be >= 1; got slots={slots}, chunk={chunk}")
    if tail_slots is not None and (
        isinstance(tail_slots, bool) or not isinstance(tail_slots, int) or tail_slots < 1
    ):
        raise ValueError(f"tail_slots must be None or an integer >= 1; got {tail_slots!r}")
    if any(isinstance(a, jax.core.Tracer) for a in jax.tree_util.tree_leaves((p_batch, guess))):
        raise ValueError(
            "solve_stream runs a host-side loop and cannot be traced (jit, grad, vmap); "
            "use solve_batch"
        )
    fallbacks = checked_fallbacks(fallbacks, "kdto.solve_stream", (p_batch, guess))
    if fallbacks:
        kw = dict(
            slots=slots, chunk=chunk, tail_slots=tail_slots, num_segments=num_segments,
            method=method, mesh=mesh, dtype=dtype, state_scale=state_scale,
            control_scale=control_scale, progress=progress,
        )  # fmt: skip
        run = lambda p, g, batched, s: solve_stream(
            ocp, p, guess=g, guess_batched=batched, solver=s, **kw
        )
        return with_fallbacks(run, p_batch, guess, guess_batched, solver, fallbacks,
                              "kdto.solve_stream")  # fmt: skip
    ocp, p_batch, guess, tr, setup = _batch_inputs(
        ocp, p_batch, guess, guess_batched, num_segments, method, mesh, solver, dtype,
        state_scale, control_scale,
    )  # fmt: skip
    n = int(jax.tree_util.tree_leaves(p_batch)[0].shape[0])
    slots = min(slots, n)
    member = np.arange(slots)  # the member in each slot; -1: finished, nothing left to load
    pending = slots
    size = slots  # the result program's batch (`_finish_all`)
    p_s = _take(p_batch, member)
    g_s = _take(guess, member) if guess_batched else guess
    scaling, st = _start(ocp, p_s, g_s, tr, setup, guess_batched)
    buf = jax.tree_util.tree_map(
        lambda a: jnp.zeros((n + 1,) + a.shape[1:], a.dtype), (scaling, st)
    )
    finished = 0
    with progress_bar(progress, n, desc="kdto.solve_stream", unit="problem") as report:
        while True:
            st, terminated = _run_slots(ocp, p_s, scaling, st, tr, setup, chunk)
            done = np.asarray(terminated) & (member >= 0)
            if done.any():
                buf = _collect(buf, scaling, st, done, np.maximum(member, 0))
                finished += int(done.sum())
                member[done] = -1
                load = np.flatnonzero(done)[: max(0, n - pending)]
                if load.size:
                    member[load] = np.arange(pending, pending + load.size)
                    pending += load.size
                    mask = np.zeros(slots, bool)
                    mask[load] = True
                    rows = np.maximum(member, 0)
                    g_new = _take(guess, rows) if guess_batched else None
                    p_s, g_s, scaling, st = _refill(
                        ocp, tr, setup, guess_batched, p_s, g_s, scaling, st, mask,
                        _take(p_batch, rows), g_new,
                    )  # fmt: skip
            if report is not None:
                report(finished, n)
            running = np.flatnonzero(member >= 0)
            if running.size == 0:
                break
            if pending == n and tail_slots is not None and running.size <= tail_slots < slots:
                # The running slots first, then finished ones (terminated: they stay as they
                # are, and `member < 0` keeps them out of `_collect`) to fill the smaller batch.
                idx = np.concatenate([running, np.flatnonzero(member < 0)])[:tail_slots]
                p_s, scaling, st = _take((p_s, scaling, st), idx)
                member, slots = member[idx], tail_slots
                log.info("kdto.solve_stream: the last %d running go on in %d slots",
                         running.size, slots)  # fmt: skip
    return _finish_all(ocp, p_batch, buf, tr, setup, size)
