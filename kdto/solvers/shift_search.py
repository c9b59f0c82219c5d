r"""The inertia correction's search for a shift, and how a batch runs it.

The interior point's Newton matrix is factored at a shift $\delta$ taken from a schedule
($0$, $\delta_{last}/3$, then eightfold: IPOPT's IC-1 to IC-5, `kdto.solvers.barrier`) until
the factor exists (the matrix has the correct inertia).  One member's search is a
`lax.while_loop` over attempts.

Under `vmap` that loop runs until the member needing the most attempts is done, and every
attempt factors the whole batch: on an H200 at B = 1,024 the batch factored 6.6 times a step.
`search` therefore has its own batching rule (`jax.custom_batching.custom_vmap`): one attempt
for every member, then attempts on a compacted sub-batch of `ceil(chunk * B)` members still
searching (gathered, attempted, scattered back; more rounds when more are searching), so a
member that needs many shifts costs `chunk` of a batch factorization per attempt, not a whole
one.  Each member goes through the same attempts on the same data as alone, so the batched
answer is the member-by-member one.  Measured (benchmarks/RESULTS.md, "How fast is a single
solve / a batch"): with `chunk = 0.25` a batch step 1.34x faster on an H200 and random-1024's
batch 1.37x on an H100.  Without `vmap` (one solve, `batch="map"`) `search` is the plain loop.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp

from kdto.solvers import members


def _attempts(attempt: Callable, schedule: Callable, tries: int):
    """The loop's body and condition on the carry (delta, out, ok, k)."""

    def body(ops, carry):
        delta, _, _, k = carry
        ok, out = attempt(ops, delta)
        return jnp.where(ok, delta, schedule(ops, delta)), out, ok, k + 1

    def searching(carry):
        return ~carry[2] & (carry[3] < tries)

    return body, searching


def search(
    attempt: Callable,
    schedule: Callable,
    ops,
    delta0,
    tries: int,
    chunk: float = 1.0,
    active=None,
):
    r"""The first $\delta$ of the schedule `delta0`, `schedule(ops, delta0)`, ... for which
    `attempt(ops, delta) -> (ok, out)` succeeds, within `tries` attempts.

    Returns (delta, out, ok, attempts): the shift that succeeded (after a failed last attempt:
    the one after it), that attempt's `out`, whether one succeeded, and the number of attempts.
    `attempt` and `schedule` are pure functions of the operands `ops` (a pytree of arrays) and
    the shift; under `vmap`, attempts after the first run on `ceil(chunk * B)` members at a time
    (module docstring; the default 1 is the plain vmapped loop's work, and the policy is the
    caller's: `InteriorPoint.inertia_chunk`).

    `active` (a boolean; `None`: true): where false the search does not run on (a batch
    member that is already done, whose step a vmapped loop computes and discards, takes no
    place in the compacted rounds); its results are then not to be used (alone: no attempt;
    in a batch: the first one, which the whole batch makes)."""
    out_shape = jax.eval_shape(attempt, ops, delta0)[1]
    body, searching = _attempts(attempt, schedule, tries)

    def zeros():
        return jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), out_shape)

    @jax.custom_batching.custom_vmap
    def run(ops, delta0, active):
        init = (delta0, zeros(), jnp.bool_(False), jnp.zeros((), jnp.int32))
        return jax.lax.while_loop(lambda c: searching(c) & active, lambda c: body(ops, c), init)

    @run.def_vmap
    def run_batched(axis_size, in_batched, ops, delta0, active):
        def batch(a, b):
            return a if b else jnp.broadcast_to(a, (axis_size, *jnp.shape(a)))

        ops_b, d_b, a_b = in_batched
        ops = jax.tree_util.tree_map(batch, ops, ops_b)
        delta0, active = batch(delta0, d_b), batch(active, a_b)
        m = max(1, min(axis_size, math.ceil(chunk * axis_size)))
        init = (delta0, jax.vmap(lambda _: zeros())(delta0), jnp.zeros(axis_size, bool),
                jnp.zeros(axis_size, jnp.int32))  # fmt: skip

        def live_of(carry):
            return searching(carry) & active

        def step(carry):
            live = live_of(carry)
            if m == axis_size:
                return members.select(live, jax.vmap(body)(ops, carry), carry)
            # The members still searching first (a stable sort: distinct indices, so the
            # scatter below writes each member at most once).
            idx = jnp.argsort(~live, stable=True)[:m]
            take = jax.tree_util.tree_map(lambda a: a[idx], (ops, carry))
            new = members.select(live[idx], jax.vmap(body)(*take), take[1])
            return jax.tree_util.tree_map(lambda a, n: a.at[idx].set(n), carry, new)

        # The first attempt, for everyone; then the members still searching.
        carry = jax.vmap(body)(ops, init)
        out = jax.lax.while_loop(lambda c: jnp.any(live_of(c)), step, carry)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return run(ops, delta0, jnp.bool_(True) if active is None else jnp.asarray(active, bool))
