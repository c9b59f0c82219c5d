"""Boundary inequalities, static decision parameters and a free initial time (issue 22), each
against its closed form (`tests/problems.py`: `BALL`, `MASS`, `FREE_T0`, `FREE_T0_FIXED`), its
multipliers against the closed-form sensitivity, gradients against finite differences and the
envelope theorem, batches against single solves."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from problems import (
    BALL,
    BALL_COST,
    BALL_END,
    BALL_RADIUS,
    BLOCK,
    FREE_T0,
    FREE_T0_COST,
    FREE_T0_FIXED,
    FREE_T0_FIXED_COST,
    FREE_T0_FIXED_START,
    FREE_T0_START,
    MASS,
    MASS_COST,
    SOLVERS,
    block,
    mass_block,
)

import kdto
from kdto import OCP, RESULTS

N = 8


def test_a_boundary_inequality_lands_on_the_ball_with_the_closed_form_multiplier():
    sol = kdto.solve(BALL, num_segments=N)
    assert int(sol.status) == RESULTS.converged, sol.message()
    # Hermite-Simpson is exact on the cubic states of a rest-to-rest move.
    assert abs(float(sol.cost) - BALL_COST) < 1e-7 * BALL_COST
    np.testing.assert_allclose(np.asarray(sol.x[-1, :2]), BALL_END, atol=1e-7)
    assert float(sol.max_boundary_inequality_violation) < 1e-8
    # dJ*/d(eps) for |r - c|^2 - rho^2 <= eps: the radius grows by eps / (2 rho), the distance
    # d = |c| - rho shrinks by as much, and J* = 12 d^2, so the multiplier is 24 d / (2 rho).
    d = 5.0 - BALL_RADIUS
    assert sol.multipliers.boundary_inequality.shape == (1,)
    assert abs(float(sol.multipliers.boundary_inequality[0]) - 24 * d / (2 * BALL_RADIUS)) < 1e-5


def test_a_decision_parameter_is_optimized_and_its_gradient_is_the_envelope_theorem():
    sol = kdto.solve(MASS, {"w": 24.0}, num_segments=N)
    assert int(sol.status) == RESULTS.converged, sol.message()
    assert abs(float(sol.cost) - MASS_COST) < 1e-7 * MASS_COST
    assert set(sol.parameters) == {"mass"}
    assert abs(float(sol.parameters["mass"]) - 1.0) < 1e-6
    # The user's states only: the mass is not a column of x.
    assert sol.x.shape == (2 * N + 1, 2) and sol.multipliers.defects.shape[-1] == 2
    # J*(w) = 12 m*^2 + w / m* with m* = (w / 24)^(1/3): dJ*/dw = 1 / m* (envelope theorem),
    # and against central differences of the solve.
    # At w = 81, m* = 1.5 (interior); at w = 1.5 the unconstrained (1/16)^(1/3) = 0.40 is
    # below the bound, so m* = 0.5 with the bound strictly active.
    cost = lambda w: kdto.solve(MASS, {"w": w}, num_segments=N).cost
    grad = jax.grad(cost)
    for w, m in ((81.0, 1.5), (1.5, 0.5)):
        g = float(grad(w))
        h = 1e-4
        fd = (float(cost(w + h)) - float(cost(w - h))) / (2 * h)
        assert abs(g - fd) < 1e-6 * abs(fd), (w, g, fd)
        assert abs(g - 1.0 / m) < 1e-6, (w, g)


def test_a_free_initial_time_with_a_free_final_time_meets_the_closed_form():
    sol = kdto.solve(FREE_T0, num_segments=N)
    assert int(sol.status) == RESULTS.converged, sol.message()
    assert abs(float(sol.cost) - FREE_T0_COST) < 1e-7 * FREE_T0_COST
    assert abs(float(sol.t0) - FREE_T0_START) < 1e-6
    assert abs(float(sol.T) - (2.0 - FREE_T0_START)) < 1e-6
    # Absolute times: the first point at t0, the last at the final time.
    assert float(sol.t[0]) == pytest.approx(float(sol.t0)) and float(sol.t[-1]) == pytest.approx(
        float(sol.T)
    )
    # The interpolant reads absolute times too: x is linear, 0 at t0 and 1 at T.
    x_mid, _ = sol.interpolate(0.5 * (sol.t0 + sol.T))
    assert abs(float(x_mid[0]) - 0.5) < 1e-8
    # Both final-time rows are inactive, so their multipliers are not reported as the user's.
    assert sol.multipliers.boundary_inequality.shape == (0,)


def test_parameters_and_initial_time_survive_save_and_load(tmp_path):
    sol = kdto.solve(FREE_T0, num_segments=N)
    back = kdto.load(sol.save(tmp_path / "t0.npz"))
    assert float(back.t0) == float(sol.t0) and back.parameters == {}
    np.testing.assert_array_equal(np.asarray(back.t), np.asarray(sol.t))
    sol = kdto.solve(MASS, {"w": 24.0}, num_segments=N)
    back = kdto.load(sol.save(tmp_path / "mass.npz"))
    assert float(back.parameters["mass"]) == float(sol.parameters["mass"])


@pytest.mark.slow
@pytest.mark.parametrize("method", ["hermite_simpson", "trapezoidal"])
def test_a_free_initial_time_before_a_fixed_final_time(method):
    sol = kdto.solve(FREE_T0_FIXED, num_segments=N, method=method)
    assert int(sol.status) == RESULTS.converged, sol.message()
    assert abs(float(sol.T) - 2.0) < 1e-8
    # The trapezoid is not exact on the (t - 1)^2 integrand: it adds D h^2 / 6 = D^3 / (6 N^2),
    # about 1.1 % of J* at N = 8.
    tol = 1e-7 if method == "hermite_simpson" else 1.5e-2
    assert abs(float(sol.cost) - FREE_T0_FIXED_COST) < tol * FREE_T0_FIXED_COST
    assert abs(float(sol.t0) - FREE_T0_FIXED_START) < (1e-6 if tol < 1e-6 else 2e-2)


@pytest.mark.slow
@pytest.mark.parametrize("solver", list(SOLVERS.values()), ids=list(SOLVERS))
def test_every_solver_and_both_transcriptions_on_the_new_kinds(solver):
    for method in ("hermite_simpson", "trapezoidal"):
        sol = kdto.solve(BALL, num_segments=N, method=method, solver=solver)
        assert int(sol.status) == RESULTS.converged, (method, sol.message())
        np.testing.assert_allclose(np.asarray(sol.x[-1, :2]), BALL_END, atol=1e-5)
        sol = kdto.solve(MASS, {"w": 24.0}, num_segments=N, method=method, solver=solver)
        assert int(sol.status) == RESULTS.converged, (method, sol.message())
        # The discrete move costs c m^2 in either transcription (u scales with m), c the cost
        # of the unit-mass block move in that transcription (12 for Hermite-Simpson, more for
        # the trapezoid): m* = (w / (2 c))^(1/3).
        c = float(kdto.solve(BLOCK, num_segments=N, method=method).cost)
        assert abs(float(sol.parameters["mass"]) - (24.0 / (2 * c)) ** (1 / 3)) < 1e-5


@pytest.mark.slow
def test_a_batch_of_decision_parameter_problems_equals_the_single_solves_and_warm_starts():
    ws = jnp.array([24.0, 1.5, 81.0])  # m* = 1, 0.5 (at its bound), 1.5
    batch = kdto.solve_batch(MASS, {"w": ws}, num_segments=N)
    assert np.all(np.asarray(batch.status) == RESULTS.converged)
    np.testing.assert_allclose(np.asarray(batch.parameters["mass"]), [1.0, 0.5, 1.5], atol=1e-6)
    for i, w in enumerate(ws):
        one = kdto.solve(MASS, {"w": w}, num_segments=N)
        assert abs(float(one.cost) - float(batch.cost[i])) < 1e-9 * float(one.cost)
    # A warm start from a Solution carries the parameters: the same optimum, fewer steps.
    cold = kdto.solve(MASS, {"w": 81.0}, num_segments=N)
    warm = kdto.solve(MASS, {"w": 81.0}, num_segments=N, guess=cold)
    assert int(warm.status) == RESULTS.converged
    assert abs(float(warm.parameters["mass"]) - 1.5) < 1e-6
    assert int(warm.iterations.outer) < int(cold.iterations.outer)
    # ... and so does a warm start across a free initial time.
    cold = kdto.solve(FREE_T0, num_segments=N)
    warm = kdto.solve(FREE_T0, num_segments=N, guess=cold)
    assert abs(float(warm.t0) - FREE_T0_START) < 1e-6


def _mass(**kw):
    return mass_block(**kw)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(decision_parameters={"mass": (0.5, 2.0)}), "entry 'mass' must be a triple"),
        (dict(decision_parameters={"mass": (2.0, 0.5, 1.0)}),
         r"decision_parameters\['mass'\]': lower bound > upper bound"),
        (dict(decision_parameters={"mass": (0.5, 2.0, 3.0)}), "the guess 3.0 lies outside"),
        (dict(decision_parameters={"mass": (0.5, 2.0, math.nan)}), "the guess must be finite"),
        (dict(decision_parameters={"2x": (0.5, 2.0, 1.0)}), "names must be identifiers"),
        (dict(decision_parameters=[0.5]), "must be a dict"),
        (dict(t0_bounds=(0.0, math.inf)), "OCP field 't0_bounds' must be finite"),
        (dict(t0_bounds=(1.0, 0.0)), "need lo <= guess <= hi"),
        (dict(t0_bounds=(1.0, 2.0)), "must lie below the final time's upper bound"),
        (dict(boundary_inequalities=np.zeros(1)),
         "OCP field 'boundary_inequalities' must be callable"),
    ],
)  # fmt: skip
def test_bad_new_fields_raise_naming_the_field(kwargs, message):
    with pytest.raises(ValueError, match=message):
        _mass(**kwargs)


def test_parameters_reach_the_functions_through_a_dict_p_checked_before_compiling():
    ocp = _mass(decision_parameters={"mass": (0.5, 2.0, 1.0)})
    with pytest.raises(ValueError, match="needs p to be a dict"):
        kdto.solve(ocp, [24.0])
    with pytest.raises(ValueError, match=r"p has the key\(s\) \['mass'\]"):
        kdto.solve(ocp, {"w": 24.0, "mass": 1.0})
    with pytest.raises(ValueError, match="reads the key 'w', which p does not have"):
        kdto.solve(ocp, {})
    # A user function that reads a parameter of the wrong name is named, too.
    bad = _mass(decision_parameters={"m": (0.5, 2.0, 1.0)})
    with pytest.raises(ValueError, match="OCP field 'dynamics' reads the key 'mass'"):
        kdto.solve(bad, {"w": 24.0})


def test_a_boundary_inequality_of_the_wrong_shape_is_refused_before_compiling():
    ocp = block(boundary_inequalities=lambda T, x0, xT, p: jnp.zeros((2, 2)))
    with pytest.raises(ValueError, match="'boundary_inequalities' must return .* 1-d array"):
        kdto.solve(ocp, num_segments=N)


@pytest.mark.slow
def test_gradients_and_batches_through_a_boundary_inequality_and_a_free_initial_time():
    """Envelope theorem: J*(rho) = 12 (|c| - rho)^2 for the ball, dJ*/drho = -24 (|c| - rho);
    J*(a) with the time term weighted by a has dJ*/da = ((tf - 1)^3 - (t0 - 1)^3) / 3 at the
    optimum, 2 (1/sqrt 2)^3 / 3 at a = 1.  Each against the closed form and under vmap."""
    from problems import inside_ball, planar_double_integrator, speed_squared

    ball = OCP(
        dynamics=planar_double_integrator,
        running_cost=speed_squared,
        boundary_inequalities=lambda T, x0, xT, p: (
            inside_ball(T, x0, xT, p) + BALL_RADIUS**2 - p["radius"] ** 2
        ),
        x0=[0.0, 0.0, 0.0, 0.0],
        xT=[math.nan, math.nan, 0.0, 0.0],
        time_bounds=(1.0, 1.0),
        num_controls=2,
    )
    g = jax.grad(lambda r: kdto.solve(ball, {"radius": r}, num_segments=N).cost)(3.0)
    assert abs(float(g) + 24.0 * 2.0) < 1e-5 * 48.0
    rs = jnp.array([2.0, 3.0, 4.0])
    batch = kdto.solve_batch(ball, {"radius": rs}, num_segments=N)
    np.testing.assert_allclose(np.asarray(batch.cost), 12.0 * (5.0 - rs) ** 2, rtol=1e-7)

    weighted = OCP(
        dynamics=lambda t, x, u, p: u,
        running_cost=lambda t, x, u, p: u[0] ** 2 + p["a"] * (t - 1.0) ** 2,
        x0=[0.0],
        xT=[1.0],
        time_bounds=(1.0, 3.0),
        t0_bounds=(0.0, 0.9),
        num_controls=1,
    )
    g = jax.grad(lambda a: kdto.solve(weighted, {"a": a}, num_segments=N).cost)(1.0)
    assert abs(float(g) - 2 * 2**-1.5 / 3) < 1e-6
    batch = kdto.solve_batch(weighted, {"a": jnp.array([0.5, 1.0, 2.0])}, num_segments=N)
    assert np.all(np.asarray(batch.status) == RESULTS.converged)
    assert abs(float(batch.t0[1]) - FREE_T0_START) < 1e-6
    # A heavier time term pulls both ends towards t = 1: t0 rises with a.
    assert float(batch.t0[0]) < float(batch.t0[1]) < float(batch.t0[2])
