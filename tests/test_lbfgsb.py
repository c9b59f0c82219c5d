"""The bound-constrained L-BFGS-B inner solver (`kdto.solvers.lbfgsb`): a box-constrained convex
quadratic with a closed-form optimum and multipliers, a bounded Rosenbrock function against
scipy's L-BFGS-B (the Fortran code of Byrd, Lu, Nocedal & Zhu), vmap against a loop, jit against
eager, float32, and the augmented Lagrangian's bound multipliers with it.  (The catalogue cross
with `AugmentedLagrangian(inner=LBFGSB())` is tests/test_catalogue_cross.py, slow.)"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

import kdto
from kdto import RESULTS
from kdto.solvers import driver
from kdto.solvers.base import FlatNLP
from kdto.solvers.lbfgsb import lbfgsb_minimize, projected_gradient

N = 12


def _quadratic(dtype=jnp.float64):
    """0.5 x'Ax - b'x on a box, A dense SPD, with the optimum x* and its active set chosen first
    and b = A x* - g* set from them (g*: zero on the free coordinates, positive at an active
    lower bound, negative at an active upper bound): x* is the optimum by the KKT conditions,
    and g* are the bound multipliers."""
    rng = np.random.default_rng(0)
    Q = rng.standard_normal((N, N))
    A = Q @ Q.T / N + np.diag(np.linspace(0.5, 5.0, N))
    lo, hi = -np.ones(N), np.ones(N)
    x = rng.uniform(-0.8, 0.8, N)
    g = np.zeros(N)
    x[:3], g[:3] = -1.0, [0.5, 2.0, 1.0]  # at the lower bound, pushed against it
    x[3:5], g[3:5] = 1.0, [-1.5, -0.3]  # at the upper bound
    b = A @ x - g
    cast = lambda a: jnp.asarray(a, dtype)
    return (lambda z: 0.5 * z @ cast(A) @ z - cast(b) @ z), cast(lo), cast(hi), x, g


def test_box_quadratic_reaches_its_closed_form_optimum_and_multipliers():
    f, lo, hi, xstar, gstar = _quadratic()
    res = jax.jit(lambda z0: lbfgsb_minimize(f, z0, lo, hi, 1e-10, 10, 500, 30))(jnp.zeros(N))
    assert float(res.grad_norm) <= 1e-10
    np.testing.assert_allclose(np.asarray(res.z), xstar, rtol=0, atol=1e-9)
    # The active coordinates end exactly on their bounds (the Cauchy point sets them there).
    assert np.all(np.asarray(res.z)[:3] == -1.0) and np.all(np.asarray(res.z)[3:5] == 1.0)
    nu_lo, nu_hi = (np.asarray(a) for a in res.nu)
    np.testing.assert_allclose(nu_lo, np.maximum(gstar, 0.0), rtol=0, atol=1e-9)
    np.testing.assert_allclose(nu_hi, np.maximum(-gstar, 0.0), rtol=0, atol=1e-9)
    # The merit gradient minus the bound multipliers is stationary.
    grad = np.asarray(res.grad)
    np.testing.assert_allclose(grad - nu_lo + nu_hi, 0.0, atol=1e-9)


def _rosenbrock(x):
    return jnp.sum(100.0 * (x[1:] - x[:-1] ** 2) ** 2 + (1.0 - x[:-1]) ** 2)


def _rosenbrock_box():
    lo = np.full(N, -2.0)
    hi = np.full(N, 2.0)
    lo[::3] = 1.2  # pushes x0, x3, ... above the unconstrained optimum 1
    hi[1::4] = 0.5  # and x1, x5, ... below it
    lo = np.minimum(lo, hi)
    return lo, hi


def test_bounded_rosenbrock_matches_scipy_lbfgsb():
    lo, hi = _rosenbrock_box()
    x0 = np.clip(np.linspace(-1.0, 1.0, N), lo, hi)
    res = jax.jit(
        lambda z0: lbfgsb_minimize(
            _rosenbrock, z0, jnp.asarray(lo), jnp.asarray(hi), 1e-9, 10, 2000, 30
        )
    )(jnp.asarray(x0))
    grad = jax.jit(jax.grad(_rosenbrock))
    ref = scipy.optimize.minimize(
        lambda x: float(_rosenbrock(jnp.asarray(x))),
        x0,
        jac=lambda x: np.asarray(grad(jnp.asarray(x))),
        bounds=list(zip(lo, hi, strict=True)),
        method="L-BFGS-B",
        options={"gtol": 1e-12, "ftol": 1e-15, "maxiter": 10_000},
    )
    assert ref.success
    assert float(res.grad_norm) <= 1e-9
    pg_ref = np.max(np.abs(np.clip(ref.x - ref.jac, lo, hi) - ref.x))
    assert pg_ref <= 1e-7  # scipy's answer is itself a first-order point
    np.testing.assert_allclose(np.asarray(res.z), ref.x, rtol=0, atol=1e-7)
    np.testing.assert_allclose(float(res.value), ref.fun, rtol=1e-12)
    # Some bounds are active at the optimum (the test is about the box).
    z = np.asarray(res.z)
    assert np.sum((z == lo) | (z == hi)) >= 3


def _batch_solve(z0, lo, hi):
    f, _, _, _, _ = _quadratic()
    return lbfgsb_minimize(f, z0, lo, hi, 1e-10, 5, 500, 30)


_batch_solve_jit = jax.jit(_batch_solve)


def _members(B=4):
    rng = np.random.default_rng(1)
    z0 = jnp.asarray(rng.uniform(-1, 1, (B, N)))
    # Each member its own box: different active sets, iteration counts and line searches.
    width = jnp.asarray(rng.uniform(0.3, 1.5, (B, 1)))
    return z0, -width * jnp.ones((B, N)), width * jnp.ones((B, N))


def test_vmap_equals_a_loop():
    z0, lo, hi = _members()
    batched = jax.jit(jax.vmap(_batch_solve))(z0, lo, hi)
    its = set()
    for k in range(z0.shape[0]):
        r = _batch_solve_jit(z0[k], lo[k], hi[k])
        its.add(int(r.iterations))
        assert int(batched.iterations[k]) == int(r.iterations)
        np.testing.assert_allclose(np.asarray(batched.z[k]), np.asarray(r.z), rtol=0, atol=1e-12)
        assert float(r.grad_norm) <= 1e-10
    assert len(its) > 1  # the members stop at different iterations


def test_jit_equals_eager():
    z0, lo, hi = _members()
    eager = _batch_solve(z0[0], lo[0], hi[0])
    jitted = _batch_solve_jit(z0[0], lo[0], hi[0])
    assert int(eager.iterations) == int(jitted.iterations)
    np.testing.assert_allclose(np.asarray(eager.z), np.asarray(jitted.z), rtol=0, atol=1e-12)
    np.testing.assert_allclose(float(eager.value), float(jitted.value), rtol=1e-14)


def test_float32_converges_to_float32_accuracy():
    f, lo, hi, xstar, _ = _quadratic(jnp.float32)
    res = jax.jit(lambda z0: lbfgsb_minimize(f, z0, lo, hi, 1e-5, 10, 500, 30))(
        jnp.zeros(N, jnp.float32)
    )
    assert res.z.dtype == jnp.float32 and res.value.dtype == jnp.float32
    assert bool(res.finite) and float(res.grad_norm) <= 1e-5
    np.testing.assert_allclose(np.asarray(res.z), xstar, rtol=0, atol=1e-4)


def test_hold_keeps_coordinates_at_their_start():
    f, lo, hi, _, _ = _quadratic()
    hold = jnp.zeros(N, bool).at[5].set(True)
    z0 = jnp.full(N, 0.25)
    res = jax.jit(lambda z: lbfgsb_minimize(f, z, lo, hi, 1e-10, 10, 500, 30, hold=hold))(z0)
    assert float(res.z[5]) == 0.25
    pg = projected_gradient(res.z, res.grad, lo, hi)
    assert float(jnp.max(jnp.abs(pg))) <= 1e-10


def test_augmented_lagrangian_with_lbfgsb_returns_the_bound_multipliers():
    """min x0^2 + x1^2 s.t. x0 + x1 = 1, x0 <= 0.2: x* = (0.2, 0.8); stationarity
    2 x + lam (1, 1) + nu_hi e0 = 0 gives lam = -1.6 and nu_hi = 1.2 on x0."""

    def evaluate(z):
        return jnp.sum(z**2), jnp.atleast_1d(z[0] + z[1] - 1.0), jnp.zeros(0, z.dtype)

    nlp = FlatNLP(evaluate, jnp.array([-5.0, -5.0]), jnp.array([0.2, 5.0]))
    solver = kdto.AugmentedLagrangian(inner=kdto.LBFGSB())
    res = eqx.filter_jit(driver.run)(solver, nlp, jnp.array([0.0, 0.0]))
    assert int(res.status) == RESULTS.converged
    np.testing.assert_allclose(np.asarray(res.z), [0.2, 0.8], atol=1e-6)
    m = res.multipliers
    np.testing.assert_allclose(np.asarray(m.lam), [-1.6], atol=1e-5)
    np.testing.assert_allclose(np.asarray(m.nu_hi), [1.2, 0.0], atol=1e-5)
    np.testing.assert_allclose(np.asarray(m.nu_lo), [0.0, 0.0], atol=1e-12)
    assert float(res.violation.bounds) == 0.0  # the iterates never leave the box


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: kdto.LBFGSB(memory=0), "LBFGSB.memory must be a positive integer; got 0"),
        (lambda: kdto.LBFGSB(max_steps=1.5), "LBFGSB.max_steps must be a positive integer"),
        (lambda: kdto.LBFGSB(max_linesearch=0), "LBFGSB.max_linesearch must be a positive"),
        (lambda: kdto.LBFGSB(scaling_floor=0.0), "LBFGSB.scaling_floor must be positive"),
        (lambda: kdto.LBFGSB(scaling=1), "LBFGSB.scaling must be True or False"),
    ],
)
def test_options_are_validated(make, match):
    with pytest.raises(ValueError, match=match):
        make()
