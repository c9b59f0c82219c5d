"""Fallback solvers for the members of a batch that did not converge (`solve_batch`'s and
`solve_stream`'s `fallbacks`).

After the primary pass, the failed members go through another pass with `fallbacks[0]`; those
it brings to convergence take its result, the rest go on to `fallbacks[1]`, and so on.  A plain
solver starts from the members' own guess; `Restart(solver)` starts from the last attempt's
solution (a fresh barrier sequence from where it stopped, as `kdto.detumble.plan` restarts a
plan stopped near feasibility).  A rescued member's fields are the fallback's solution, except
`iterations`, which counts the steps of every attempt (what the member cost); a member no
fallback rescues keeps the primary solver's result and status.  Each pass is a batch of the
failed members only: a new size, so a compile each, and time only for those members.

The passes run on the host (which members failed is known only after a pass), so a call with
fallbacks is not traceable.

On random detumbling states the primary's failures are mostly members that crawl near an
optimum until the iteration limit, a poor start of the bound multipliers, or a final time held
too short (benchmarks/RESULTS.md, "Does kdto need more iterations than IPOPT?"); the chain
`Restart(InteriorPoint())`, `InteriorPoint(bound_multiplier_init=1.0)`, the same with
`time_hold=0` is measured there.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from kdto._solution import Solution
from kdto.solvers.base import AbstractSolver

__all__ = ["Restart"]

log = logging.getLogger("kdto")


class Restart(eqx.Module):
    """A fallback that starts from the last attempt's own solution, not from the guess (module
    docstring): `solve_batch(..., fallbacks=(Restart(InteriorPoint()),))`."""

    solver: AbstractSolver

    def __check_init__(self):
        if not isinstance(self.solver, AbstractSolver):
            raise ValueError(
                f"Restart(solver): solver must be a kdto solver (e.g. kdto.InteriorPoint()); "
                f"got {type(self.solver).__name__}"
            )


def checked_fallbacks(fallbacks, who: str, traced_inputs) -> tuple:
    """`fallbacks` as a tuple, or a `ValueError` naming the bad entry (before any compile)."""
    if isinstance(fallbacks, AbstractSolver | Restart):
        raise ValueError(
            "fallbacks must be a sequence of solvers, e.g. fallbacks=(kdto.InteriorPoint(...),); "
            f"got one {type(fallbacks).__name__}"
        )
    fallbacks = tuple(fallbacks)
    for i, fb in enumerate(fallbacks):
        if not isinstance(fb, AbstractSolver | Restart):
            raise ValueError(
                f"fallbacks[{i}] must be a kdto solver (e.g. kdto.InteriorPoint(...)) or a "
                f"kdto.Restart(solver); got {type(fb).__name__}"
            )
    leaves = jax.tree_util.tree_leaves(traced_inputs)
    if fallbacks and any(isinstance(a, jax.core.Tracer) for a in leaves):
        raise ValueError(
            f"{who}: fallbacks run host-side passes over the failed members and cannot be "
            "traced (jit, grad, vmap); leave fallbacks empty inside a trace"
        )
    return fallbacks


def with_fallbacks(
    run: Callable[..., Solution],
    p_batch,
    guess,
    guess_batched: bool,
    solver,
    fallbacks: Sequence[AbstractSolver | Restart],
    who: str,
) -> Solution:
    """The primary pass `run(p_batch, guess, guess_batched, solver)`, then each fallback on
    the members still unconverged (module docstring)."""
    sol = run(p_batch, guess, guess_batched, solver)
    last = sol  # each member's latest attempt (what a Restart starts from)
    for i, fb in enumerate(fallbacks):
        failed = np.flatnonzero(~np.asarray(sol.converged))
        if failed.size == 0:
            break
        take = lambda tree, idx=failed: jax.tree_util.tree_map(lambda a: a[idx], tree)
        if isinstance(fb, Restart):
            start, batched, fb = take(last), True, fb.solver
        else:
            start, batched = (take(guess) if guess_batched else guess), guess_batched
        again = run(take(p_batch), start, batched, fb)
        sol = merge_rescued(sol, again, failed)
        last = jax.tree_util.tree_map(lambda a, b: a.at[failed].set(b), last, again)
        log.info(
            "%s: fallbacks[%d] rescued %d of %d failed members",
            who, i, int(np.sum(np.asarray(again.converged))), failed.size,
        )  # fmt: skip
    return sol


def merge_rescued(sol: Solution, again: Solution, idx) -> Solution:
    """`sol` with members `idx` replaced by `again`'s where `again` converged, and every
    member of `idx` charged `again`'s iterations as well (module docstring)."""
    ok = np.asarray(again.converged)
    rows, keep = jnp.asarray(idx[ok]), jnp.asarray(np.flatnonzero(ok))
    spent = jax.tree_util.tree_map(lambda a, b: a.at[idx].add(b), sol.iterations, again.iterations)
    merged = jax.tree_util.tree_map(lambda a, b: a.at[rows].set(b[keep]), sol, again)
    return eqx.tree_at(lambda s: s.iterations, merged, spent)
