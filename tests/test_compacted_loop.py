"""`kdto.solvers.compacted_loop`: a vmapped loop whose last running members go on as a smaller
batch returns, member by member, the plain loop's answer, and computes fewer member-steps
(counted, so a rule never used could not pass).  `solve_batch(..., batch="compact")` against
the plain batch: `test_interior_point.py`'s batch test."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kdto.solvers import compacted_loop


def _toy(calls):
    """x <- a x + b, n times (n, a per member; b shared, an unbatched operand)."""

    def body(ops, c):
        k, x = c
        # One call per member computed (debug callbacks are unbatched member by member).
        jax.debug.callback(lambda kk: calls.append(np.size(kk)), k)
        return k + 1, x * ops["a"] + ops["b"]

    def run(n, a, fraction):
        ops = {"n": n, "a": a, "b": jnp.asarray(0.5)}
        init = (jnp.zeros((), jnp.int32), jnp.asarray(1.0))
        return compacted_loop.while_loop(lambda o, c: c[0] < o["n"], body, ops, init, fraction)

    return run


def _closed_form(n, a):
    # x_n = a^n + b (a^n - 1) / (a - 1) with x_0 = 1, b = 0.5
    n, a = np.asarray(n, float), np.asarray(a, float)
    return a**n + 0.5 * (a**n - 1) / (a - 1)


N = jnp.array([1, 2, 3, 20, 4, 5, 6, 30])
A = jnp.linspace(0.5, 1.2, 8)


@pytest.mark.parametrize("fraction", [1.0, 0.25, 1 / 8])
def test_batched_loop_gives_each_member_its_own_answer(fraction):
    calls = []
    run = _toy(calls)
    k, x = jax.jit(jax.vmap(lambda n, a: run(n, a, fraction)))(N, A)
    np.testing.assert_array_equal(np.asarray(k), np.asarray(N))
    np.testing.assert_allclose(np.asarray(x), _closed_form(N, A), rtol=1e-13)
    # Member-steps computed: the whole batch until at most m are running, then m members.
    m = max(1, int(np.ceil(fraction * 8)))
    assert sum(calls) == _member_steps(np.asarray(N), m)
    assert sum(calls) < 8 * 30 or fraction == 1.0
    for i in range(8):
        ki, xi = run(N[i], A[i], fraction)
        assert int(ki) == int(N[i]) and float(xi) == float(x[i])


def _member_steps(n, m):
    """Steps computed by the compacted rule, counted by hand (B = 8 for steps 0..s-1 while
    more than m run, m after)."""
    top = int(n.max())
    if m >= n.size:
        return n.size * top
    s = next(s for s in range(top + 1) if np.sum(n > s) <= m)
    return n.size * s + m * (top - s)


def test_nested_vmap_and_shared_loop_operands():
    run = _toy([])
    k, x = jax.vmap(jax.vmap(lambda n, a: run(n, a, 0.25)))(N.reshape(2, 4), A.reshape(2, 4))
    np.testing.assert_array_equal(np.asarray(k).ravel(), np.asarray(N))
    np.testing.assert_allclose(np.asarray(x).ravel(), _closed_form(N, A), rtol=1e-13)
    # A batched operand with an unbatched initial carry, and an unbatched count.
    k2, x2 = jax.vmap(lambda a: run(jnp.int32(7), a, 0.25))(A)
    np.testing.assert_allclose(np.asarray(x2), _closed_form(np.full(8, 7), A), rtol=1e-13)


def test_fraction_is_validated():
    with pytest.raises(ValueError, match=r"fraction must be in \(0, 1\]; got 0"):
        _toy([])(N[0], A[0], 0.0)
