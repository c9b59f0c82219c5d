"""`kdto.compile_ahead` and `kdto.solution_shape`: a program compiled on another thread is the
one the first call uses, and a solve's shapes come without solving."""

import logging
import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import problems as P
import pytest

import kdto

_XLA_COMPILES = []


def _count(event, duration, **kwargs):
    if event == "/jax/core/compile/backend_compile_duration":
        _XLA_COMPILES.append(duration)


jax.monitoring.register_event_duration_secs_listener(_count)


def _compiles(fn, *args):
    before = len(_XLA_COMPILES)
    out = fn(*args)
    jax.block_until_ready(out)
    return out, len(_XLA_COMPILES) - before


@eqx.filter_jit
def _program(data, n, scale):
    x = data["x"]
    for _ in range(n):
        x = jnp.tanh(x @ x.T) * scale + data["b"]
    return x.sum()


def test_compile_ahead_fills_the_cache_that_the_first_call_uses():
    x = np.arange(20.0).reshape(4, 5) / 20
    b = jnp.asarray(0.5)  # a weak-typed scalar: the weak type is part of the signature
    assert b.aval.weak_type
    shapes = {
        "x": jax.ShapeDtypeStruct(x.shape, x.dtype),
        "b": jax.ShapeDtypeStruct((), b.dtype, weak_type=True),
    }
    ahead = kdto.compile_ahead(_program, shapes, 3, jnp.float64(2.0), what="test program")
    assert ahead.wait() and ahead.error is None
    got, n = _compiles(_program, {"x": x, "b": b}, 3, jnp.float64(2.0))
    assert n == 0
    # The control: a new shape does compile, so the count above could have failed.
    _, n_new = _compiles(_program, {"x": x[:3], "b": b}, 3, jnp.float64(2.0))
    assert n_new == 1
    # And the value is the program's, eagerly.
    with jax.disable_jit():
        want = _program({"x": x, "b": b}, 3, jnp.float64(2.0))
    np.testing.assert_allclose(got, want, rtol=1e-12)


@eqx.filter_jit
def _picky(x):
    if x.shape[0] == 2:
        raise ValueError("two rows: no")
    return x.sum()


def test_compile_ahead_keeps_an_error_for_the_first_call_to_raise():
    ahead = kdto.compile_ahead(_picky, jax.ShapeDtypeStruct((2, 3), np.float64))
    assert not ahead.wait()
    assert isinstance(ahead.error, ValueError) and "two rows" in str(ahead.error)
    with pytest.raises(ValueError, match="two rows"):
        _picky(np.zeros((2, 3)))


def _compiled_programs(caplog, fn):
    """(fn's result, the names of the jitted programs XLA compiled during it)."""
    caplog.clear()
    with jax.log_compiles(True), caplog.at_level(logging.WARNING):
        out = jax.block_until_ready(fn())
    names = set()
    for r in caplog.records:
        m = re.search(r"XLA compilation of (\S+)", r.getMessage())
        if m:
            names.add(m.group(1))
    return out, names


def test_solution_shape_is_what_solve_returns_without_compiling_the_solve(caplog):
    kw = dict(num_segments=6, pad_to=8)  # padded: the shape is the real mesh's
    shape, at_shape = _compiled_programs(caplog, lambda: kdto.solution_shape(P.BLOCK, **kw))
    sol, at_solve = _compiled_programs(caplog, lambda: kdto.solve(P.BLOCK, **kw))
    # The solve's program compiles at `solve`, not at `solution_shape` (the small eager
    # programs of the input checks may compile at either).
    assert "jit(_solve_one)" in at_solve and "jit(_solve_one)" not in at_shape
    assert jax.tree_util.tree_structure(shape) == jax.tree_util.tree_structure(sol)
    for s, a in zip(jax.tree_util.tree_leaves(shape), jax.tree_util.tree_leaves(sol), strict=True):
        assert (s.shape, s.dtype) == (a.shape, a.dtype)
    assert sol.x.shape == (2 * 6 + 1, 2)


def test_solution_shape_checks_its_input_as_solve_does():
    with pytest.raises(ValueError, match="num_segments"):
        kdto.solution_shape(P.BLOCK, num_segments=0)
    with pytest.raises(TypeError, match="num_segment"):
        kdto.solution_shape(P.BLOCK, num_segment=5)
    with pytest.raises(ValueError, match="MultiPhaseOCP"):
        kdto.solution_shape(kdto.MultiPhaseOCP.__new__(kdto.MultiPhaseOCP))


def test_a_member_shape_with_a_batch_axis_is_what_solve_batch_returns():
    # What `kdto.detumble.plan.plan_batch` compiles its batch analysis at, ahead of the solve.
    pb = {"xf": np.array([0.5, 0.8]), "umax": np.array([10.0, 10.0])}
    one = kdto.solution_shape(P.BLOCK_P, {"xf": pb["xf"][0], "umax": pb["umax"][0]}, num_segments=6)
    batch = kdto.solve_batch(P.BLOCK_P, pb, num_segments=6)
    assert jax.tree_util.tree_structure(one) == jax.tree_util.tree_structure(batch)
    for s, a in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(batch), strict=True):
        assert ((2, *s.shape), s.dtype, s.weak_type) == (a.shape, a.dtype, a.aval.weak_type)
