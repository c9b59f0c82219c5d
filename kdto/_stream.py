"""A stream of problems through a fixed number of batch slots (`kdto.solve_stream`).

A vmapped `solve_batch` runs until its slowest member is done: on random detumbling states
the iteration counts spread from ~15 to ~230 (benchmarks/RESULTS.md), so most of a large batch's
member-iterations are spent on members that have already finished.  Here `slots` problems are in
flight at once; every `chunk` iterations the finished ones leave and waiting problems take their
slots (a fresh `init` there), so the batch stays full of unfinished work.

Each member takes the steps it takes in `solve` (its iteration counter travels with its state,
so `max_iterations` and the status codes mean the same thing); only the grouping of members into
vmapped calls differs.  Differently sized vmapped programs round differently, and on
ill-conditioned problems (random detumbling states) that can change a member's iteration count
or, rarely, its local optimum, as it does between `solve_batch` sizes.  The loop runs on the host between jitted calls, so the stream is not
traceable: for gradients through the optimum use `solve` / `solve_batch`.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._solution import Solution, SolverOptions
from ._solve import _batch_inputs, _build_nlp, _finish, _prepare, _solver
from .ocp import OCP

__all__ = ["solve_stream"]


def _init_one(ocp, p, guess, tr, options):
    scaling, z0 = _prepare(ocp, p, guess, tr, options)
    nlp = _build_nlp(ocp, tr, p, scaling, options.linear_solver)
    return scaling, _solver(options).init(nlp, z0)


def _run_one(ocp, p, scaling, st, tr, options, k):
    """At most `k` more steps of one member's solver (none once it has terminated)."""
    nlp = _build_nlp(ocp, tr, p, scaling, options.linear_solver)
    solver = _solver(options)

    def cond(c):
        return ~solver.terminate(nlp, c[0]) & (c[1] < k)

    def body(c):
        return solver.step(nlp, c[0]), c[1] + 1

    return jax.lax.while_loop(cond, body, (st, jnp.zeros((), jnp.int32)))[0]


@eqx.filter_jit
def _init_slots(ocp, p, guess, tr, options, guess_batched):
    return eqx.filter_vmap(
        lambda pp, g: _init_one(ocp, pp, g, tr, options), in_axes=(0, 0 if guess_batched else None)
    )(p, guess)


@eqx.filter_jit
def _run_slots(ocp, p, scaling, st, tr, options, k):
    return eqx.filter_vmap(lambda pp, sc, s: _run_one(ocp, pp, sc, s, tr, options, k))(
        p, scaling, st
    )


@eqx.filter_jit
def _finish_all(ocp, p, scaling, st, tr):
    return eqx.filter_vmap(lambda pp, sc, s: _finish(ocp, pp, tr, sc, s))(p, scaling, st)


def _take(tree, idx):
    return jax.tree_util.tree_map(lambda a: a[idx], tree)


def _put(tree, idx, new):
    return jax.tree_util.tree_map(lambda a, b: a.at[idx].set(b), tree, new)


def solve_stream(
    ocp: OCP,
    p_batch,
    *,
    slots: int = 64,
    chunk: int = 20,
    num_segments: int = 50,
    method: str = "hermite_simpson",
    guess=None,
    guess_batched: bool = False,
    mesh=None,
    options: SolverOptions | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Solution:
    """Solve every member of `p_batch` (leading axis of every leaf) with at most `slots` in
    flight, refilling finished slots every `chunk` iterations (module docstring).

    Arguments as `solve_batch`, plus `slots` (the vmapped batch size), `chunk` (iterations
    between refills) and `progress(finished, total)`, called after each chunk.  Returns the
    batched `Solution` in member order, as `solve_batch` does (the same member-by-member
    computation, up to rounding).  Not traceable (no `jit` / `grad` around it)."""
    if slots < 1 or chunk < 1:
        raise ValueError(f"slots and chunk must be >= 1; got slots={slots}, chunk={chunk}")
    if any(isinstance(a, jax.core.Tracer) for a in jax.tree_util.tree_leaves((p_batch, guess))):
        raise ValueError(
            "solve_stream runs a host-side loop and cannot be traced (jit, grad, vmap); "
            "use solve_batch"
        )
    ocp, p_batch, guess, tr, options = _batch_inputs(
        ocp, p_batch, guess, guess_batched, num_segments, method, mesh, options
    )
    n = int(jax.tree_util.tree_leaves(p_batch)[0].shape[0])
    slots = min(slots, n)
    member = np.arange(slots)  # the member in each slot; -1: finished, nothing left to load
    pending = slots
    p_s = _take(p_batch, member)
    g_s = _take(guess, member) if guess_batched else guess
    scaling, st = _init_slots(ocp, p_s, g_s, tr, options, guess_batched)
    finished_members, finished = [], []
    while True:
        st = _run_slots(ocp, p_s, scaling, st, tr, options, chunk)
        done = np.asarray(st.done) & (member >= 0)
        free = np.flatnonzero(done)
        if free.size:
            finished_members.append(member[free])
            finished.append(_take((scaling, st), free))
            member[free] = -1
            load = free[: max(0, n - pending)]
            if load.size:
                new = np.arange(pending, pending + load.size)
                pending += load.size
                member[load] = new
                p_s = _put(p_s, load, _take(p_batch, new))
                if guess_batched:
                    g_s = _put(g_s, load, _take(guess, new))
                # A fresh start in every slot, kept only where a new member was loaded (fixed
                # shapes: one compiled init whatever the number of refills).
                sc_new, st_new = _init_slots(ocp, p_s, g_s, tr, options, guess_batched)
                scaling, st = _put((scaling, st), load, _take((sc_new, st_new), load))
        if progress is not None:
            progress(int(sum(m.size for m in finished_members)), n)
        if np.all(member < 0):
            break
    order = np.argsort(np.concatenate(finished_members))
    sc_all, st_all = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a)[order], *finished)
    return _finish_all(ocp, p_batch, sc_all, st_all, tr)
