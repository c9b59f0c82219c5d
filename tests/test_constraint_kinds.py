"""Path equalities and bounds on the initial and final states (issue 22), against closed forms
(`tests/problems.py`: `CIRCLE`, `LQ_X0`, `BLOCK_XT`) and against the same problem posed the old
way (a fixed boundary value at the optimum's bound: the other transcription of the answer)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from problems import (
    BLOCK,
    BLOCK_COST,
    BLOCK_XT,
    CIRCLE,
    CIRCLE_COST,
    LQ,
    LQ_COST,
    LQ_X0,
    SOLVERS,
    integrator,
    tangent,
)

import kdto
from kdto import OCP, RESULTS

N = 8


@pytest.mark.parametrize("solver", list(SOLVERS.values()), ids=list(SOLVERS))
def test_path_equality_keeps_the_motion_on_the_circle(solver):
    sol = kdto.solve(CIRCLE, num_segments=N, solver=solver)
    assert int(sol.status) == RESULTS.converged, sol.message()
    # Hermite-Simpson's error on the circular arc at 8 segments is ~6e-6 relative.
    assert abs(float(sol.cost) - CIRCLE_COST) < 2e-5 * CIRCLE_COST
    assert float(sol.max_path_equality_violation) < 1e-7
    e = jax.vmap(lambda x, u: tangent(0.0, x, u, None))(sol.x, sol.u)
    np.testing.assert_allclose(np.asarray(e), 0.0, atol=1e-7)
    # The tangent velocity keeps the radius: |r| = 1 at every collocation point.
    np.testing.assert_allclose(np.linalg.norm(np.asarray(sol.x), axis=1), 1.0, atol=1e-4)
    # One multiplier per point and equality row.
    assert sol.multipliers.path_equality.shape == (sol.x.shape[0], 1)


@pytest.mark.parametrize(
    "method", ["hermite_simpson", pytest.param("trapezoidal", marks=pytest.mark.slow)]
)
def test_bounds_on_the_initial_and_final_state_are_met_at_the_optimum(method):
    for ocp, fixed, exact, end in ((LQ_X0, LQ, LQ_COST, 0), (BLOCK_XT, BLOCK, BLOCK_COST, -1)):
        sol = kdto.solve(ocp, num_segments=N, method=method)
        assert int(sol.status) == RESULTS.converged, sol.message()
        # The bound (x = 1 at the bounded end) is active at the optimum.
        assert abs(float(sol.x[end, 0]) - 1.0) < 1e-6
        # The same transcription of the problem with that end fixed at the bound.
        ref = kdto.solve(fixed, num_segments=N, method=method)
        assert abs(float(sol.cost) - float(ref.cost)) < 1e-6 * float(ref.cost)
        if method == "hermite_simpson":
            assert abs(float(sol.cost) - exact) < 1e-5 * exact
        # The bound's multiplier is positive: it holds the end state back.
        assert float(jnp.max(sol.multipliers.lower)) > 1e-3


def _circle_w():
    return OCP(
        dynamics=integrator,
        running_cost=lambda t, x, u, p: p["w"] * (u[0] ** 2 + u[1] ** 2),
        path_equalities=tangent,
        x0=[1.0, 0.0],
        xT=[0.0, 1.0],
        time_bounds=(1.0, 1.0),
        num_controls=2,
    )


def test_gradient_and_batch_through_a_path_equality():
    ocp = _circle_w()
    cost = lambda w: kdto.solve(ocp, {"w": w}, num_segments=N).cost
    g = jax.grad(cost)(1.5)
    h = 1e-4
    fd = (cost(1.5 + h) - cost(1.5 - h)) / (2 * h)
    assert abs(float(g) - float(fd)) < 1e-6 * abs(float(fd))
    assert abs(float(g) - CIRCLE_COST) < 2e-5 * CIRCLE_COST  # J* = w pi^2 / 4
    ws = jnp.array([0.5, 1.0, 2.0])
    batch = kdto.solve_batch(ocp, {"w": ws}, num_segments=N)
    assert np.all(np.asarray(batch.status) == RESULTS.converged)
    np.testing.assert_allclose(np.asarray(batch.cost), np.asarray(ws) * float(cost(1.0)), rtol=1e-7)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(x0=None, x0_bounds=([0.0], [1.0])), "OCP field 'x0_bounds' must have shape (2,)"),
        (dict(x0=None, x0_bounds=[0.0, 1.0, 2.0]), "OCP field 'x0_bounds' must be a pair"),
        (dict(x0=None, x0_bounds=([0.0, 2.0], [1.0, 1.0])),
         "OCP field 'x0_bounds': lower bound > upper bound at index 1"),
        (dict(xT=[1.0, 0.0], xT_bounds=([2.0, math.nan], [3.0, math.nan])),
         "OCP field 'xT': component 0 = 1.0 lies outside 'xT_bounds'"),
        (dict(x0=None, x0_bounds=([0.0, 0.0], [math.inf * -1, 1.0])),
         "OCP field 'x0_bounds': upper bound is -inf"),
        (dict(path_equalities=np.zeros(2)), "OCP field 'path_equalities' must be callable"),
    ],
)  # fmt: skip
def test_bad_constraint_fields_raise_naming_the_field(kwargs, message):
    from problems import block

    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        block(**kwargs)


def test_a_path_equality_of_the_wrong_shape_is_refused_before_compiling():
    from problems import block

    ocp = block(path_equalities=lambda t, x, u, p: jnp.zeros((2, 2)))
    with pytest.raises(ValueError, match="OCP field 'path_equalities' must return"):
        kdto.solve(ocp, num_segments=N)
