"""The inertia correction's shift search (`kdto.solvers.shift_search`): under `vmap`, with the
later attempts on a compacted sub-batch, every member gets what it gets alone."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kdto.solvers.shift_search import search

TRIES = 8
# The smallest shift each member accepts: found at the first attempt (0), after a few, and
# at the last (20), never within TRIES (1e9: the search gives up with ok = False).
THRESHOLDS = jnp.array([0.0, 1e-4, 3e-3, 2.0, 1e9, 0.0, 5e-1, 1e-4, 0.0, 20.0, 0.0, 0.0])


def attempt(ops, delta):
    thr, x = ops
    return delta >= thr, {"x": x * (1.0 + delta), "delta": delta}


def schedule(ops, delta):
    thr, x = ops
    # A schedule that reads the operands (as the interior point's reads delta_last).
    return jnp.where(delta == 0, 1e-4 * (1.0 + 0.0 * x[0]), 8.0 * delta)


def alone(i, x, chunk):
    return search(attempt, schedule, (THRESHOLDS[i], x[i]), jnp.zeros(()), TRIES, chunk)


@pytest.mark.parametrize("chunk", [1 / 12, 0.25, 1.0])
def test_batched_search_gives_each_member_its_own_answer(chunk):
    x = jnp.arange(12.0 * 3).reshape(12, 3)
    batched = jax.jit(
        jax.vmap(lambda t, xi: search(attempt, schedule, (t, xi), jnp.zeros(()), TRIES, chunk))
    )(THRESHOLDS, x)
    delta, out, ok, k = batched
    # Independent answer: the schedule written out by hand (0, 1e-4, 8e-4, ..., 26.2).
    want_k = np.array([1, 2, 4, 7, TRIES, 1, 7, 2, 1, TRIES, 1, 1])
    np.testing.assert_array_equal(np.asarray(k), want_k)
    np.testing.assert_array_equal(np.asarray(ok), np.asarray(THRESHOLDS) < 1e9)
    for i in range(12):
        d1, out1, ok1, k1 = alone(i, x, chunk)
        assert float(delta[i]) == float(d1) and bool(ok[i]) == bool(ok1) and int(k[i]) == int(k1)
        np.testing.assert_array_equal(np.asarray(out["x"][i]), np.asarray(out1["x"]))
        # The output is the successful attempt's (the last one's when none succeeded).
        assert float(out["delta"][i]) == float(out1["delta"])
        if bool(ok1):
            assert float(out1["delta"]) == float(d1) >= float(THRESHOLDS[i])


def test_unbatched_operands_and_nested_vmap():
    """Operands shared by the batch are broadcast; a vmap around the vmap batches the rule."""
    x = jnp.ones(3)
    one = jax.vmap(lambda t: search(attempt, schedule, (t, x), jnp.zeros(()), TRIES, 0.25))
    shared = one(THRESHOLDS)
    two = jnp.stack([THRESHOLDS, THRESHOLDS[::-1]])
    nested = jax.vmap(one)(two)
    for i in range(12):
        _, _, _, k1 = search(attempt, schedule, (THRESHOLDS[i], x), jnp.zeros(()), TRIES)
        assert int(shared[3][i]) == int(k1)
        assert int(nested[3][0, i]) == int(k1) and int(nested[3][1, 11 - i]) == int(k1)


@pytest.mark.parametrize("chunk", [1 / 12, 1.0])
def test_inactive_members_stop_after_the_batch_wide_first_attempt(chunk):
    """A member marked inactive (done, its step discarded) makes only the first attempt, which
    the whole batch makes; the others get what they get alone."""
    x = jnp.ones((12, 3))
    active = jnp.arange(12) % 3 != 0  # members 0, 3, 6, 9 inactive (3 and 9 need many)
    _, _, ok, k = jax.vmap(
        lambda t, xi, a: search(attempt, schedule, (t, xi), jnp.zeros(()), TRIES, chunk, a)
    )(THRESHOLDS, x, active)
    for i in range(12):
        _, _, ok1, k1 = alone(i, x, chunk)
        if bool(active[i]):
            assert int(k[i]) == int(k1) and bool(ok[i]) == bool(ok1)
        else:
            assert int(k[i]) == 1
    # Alone, an inactive search makes no attempt.
    _, _, ok0, k0 = search(attempt, schedule, (THRESHOLDS[3], x[3]), jnp.zeros(()), TRIES,
                           active=False)  # fmt: skip
    assert int(k0) == 0 and not bool(ok0)
