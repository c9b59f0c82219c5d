r"""A `while_loop` whose batch shrinks to the members still running (`solve_batch(...,
batch="compact")`).

Under `vmap`, `lax.while_loop` runs until the last member is done and steps every member each
time (a finished one is computed and discarded): on random detumbling states the median member
needs ~56 interior-point steps and the slowest 500 (benchmarks/RESULTS.md), so most of a large
batch's member-steps are discarded work.  `while_loop` here has its own batching rule
(`jax.custom_batching.custom_vmap`): the whole batch steps until at most
$m = \lceil f B \rceil$ members are still running; those $m$ are then gathered into a batch of
their own, which steps until the last is done, and scattered back.

Each member takes the same steps on the same data as in the plain loop (a member's step never
reads another's), so the compacted batch gives the member-by-member answer: the second phase
only groups the running members into a smaller vmapped program, which may round differently,
as any other batch size does (on ill-conditioned members that can change an iteration count).
The price is compile time: the step is compiled twice, at $B$ and at $m$.  Without `vmap` it
is the plain loop.

Measured (benchmarks/RESULTS.md, "How fast is a single solve / a batch"): random-1024 on an
H100 at 32.4 solves/s against the plain batch's 15.6 (the same members converge), for a
compile of 180 s against 93; on the CPU, random-16, 1.26x.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp

from kdto.solvers import members

#: `solve_batch(..., batch="compact")`'s fraction: the members still running go on as a batch
#: of ceil(B / 8) once at most that many are left.
DEFAULT_FRACTION = 0.125


def while_loop(cond: Callable, body: Callable, ops, init, fraction: float):
    """`lax.while_loop(lambda c: cond(ops, c), lambda c: body(ops, c), init)`; under `vmap`, once at
    most `ceil(fraction * B)` members are still running, they go on as a batch of that size
    (module docstring).

    `cond` and `body` are pure functions of the operands `ops` (a pytree of arrays: what the
    loop reads and does not change, passed explicitly because a batching rule cannot see batched
    values a function closes over) and the carry."""
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction must be in (0, 1]; got {fraction!r}")

    @jax.custom_batching.custom_vmap
    def run(ops, init):
        return jax.lax.while_loop(lambda c: cond(ops, c), lambda c: body(ops, c), init)

    @run.def_vmap
    def run_batched(axis_size, in_batched, ops, init):
        ops_b, init_b = in_batched
        # The carry is batched throughout (the members diverge at their first step); operands
        # the batch shares stay unbatched.
        init = jax.tree_util.tree_map(
            lambda a, b: a if b else jnp.broadcast_to(a, (axis_size, *jnp.shape(a))), init, init_b
        )
        ops_axes = jax.tree_util.tree_map(lambda b: 0 if b else None, ops_b)
        vcond = jax.vmap(cond, in_axes=(ops_axes, 0))
        vbody = jax.vmap(body, in_axes=(ops_axes, 0))

        def step(ops, carry):
            # The plain vmapped loop's rule: every member computes, the running ones keep it.
            live = vcond(ops, carry)
            new = vbody(ops, carry)
            return members.select(live, new, carry)

        m = max(1, min(axis_size, math.ceil(fraction * axis_size)))
        if m == axis_size:
            out = jax.lax.while_loop(lambda c: jnp.any(vcond(ops, c)), lambda c: step(ops, c), init)
            return out, jax.tree_util.tree_map(lambda _: True, out)

        carry = jax.lax.while_loop(
            lambda c: jnp.sum(vcond(ops, c)) > m, lambda c: step(ops, c), init
        )
        # The running members first (a stable sort gives distinct indices, so the scatter below
        # writes each member once); the others in the sub-batch are done and stay as they are.
        idx = jnp.argsort(~vcond(ops, carry), stable=True)[:m]
        sub_ops = jax.tree_util.tree_map(lambda a, b: a[idx] if b else a, ops, ops_b)
        sub = jax.tree_util.tree_map(lambda a: a[idx], carry)
        sub = jax.lax.while_loop(
            lambda c: jnp.any(vcond(sub_ops, c)), lambda c: step(sub_ops, c), sub
        )
        out = jax.tree_util.tree_map(lambda a, n: a.at[idx].set(n), carry, sub)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return run(ops, init)
