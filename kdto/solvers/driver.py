"""The one driver loop of every solver: `init`, `step` until `terminate`, `postprocess`.

`kdto.solve` and `solve_batch` run `run` (under `vmap` each member is stepped until the last
is done; a finished member is frozen by the batching rule of `while_loop`, which selects the
old state where the member's condition is false, so one member never changes another's
answer); `solve_batch(..., batch="compact")` passes `compact`, which continues the members
still running in a smaller batch once few are left (`kdto.solvers.compacted_loop`);
`solve_stream` runs `advance` a few steps at a time and refills finished slots.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from kdto.solvers import compacted_loop
from kdto.solvers.base import AbstractNLP, AbstractSolver, SolverResult


def advance(
    solver: AbstractSolver,
    nlp: AbstractNLP,
    state,
    max_steps: int | None = None,
    compact: float | None = None,
):
    """Step `state` until `solver.terminate` (at most `max_steps` more steps when given).

    `compact` (a fraction in (0, 1]; with `max_steps=None` only): under `vmap`, once at most
    `ceil(compact * B)` members are still running, they go on as a batch of that size."""
    if max_steps is None and compact is not None:
        # The NLP's arrays are the loop's operands (a batching rule sees no closed-over values).
        dyn, static = eqx.partition(nlp, eqx.is_array)
        return compacted_loop.while_loop(
            lambda d, s: ~solver.terminate(eqx.combine(d, static), s),
            lambda d, s: solver.step(eqx.combine(d, static), s),
            dyn,
            state,
            compact,
        )
    if max_steps is None:
        return jax.lax.while_loop(
            lambda s: ~solver.terminate(nlp, s), lambda s: solver.step(nlp, s), state
        )

    def cond(carry):
        s, k = carry
        return ~solver.terminate(nlp, s) & (k < max_steps)

    def body(carry):
        s, k = carry
        return solver.step(nlp, s), k + 1

    return jax.lax.while_loop(cond, body, (state, jnp.zeros((), jnp.int32)))[0]


def run(
    solver: AbstractSolver, nlp: AbstractNLP, z0, warm=None, compact: float | None = None
) -> SolverResult:
    """Solve `nlp` from `z0` (and the multipliers `warm`, if given): the `SolverResult` of the
    final state.  `compact`: see `advance`."""
    state = solver.init(nlp, z0) if warm is None else solver.init(nlp, z0, warm)
    return solver.postprocess(nlp, advance(solver, nlp, state, compact=compact))
