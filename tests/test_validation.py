r"""Reliability of the generic layer at its edges: the gradient policy for solves that did not
converge, `throw=`, the checks at `solve` entry (user functions' output shapes and dtypes by
`jax.eval_shape`, finite and real inputs, sizes, the `num_segments` bound) and float32.

The reference problem is the README's block move with a weight, $\min w\int u^2$, $\ddot x = u$,
rest to rest over a unit distance in $T = 1$: $J^* = 12w$, so $dJ^*/dw = 12$ (Hermite-Simpson
represents the cubic optimum exactly).  `BLOCK_P` (tests/problems.py) has $J^* = 12x_f^2$ while
$6x_f \le u_{max}$ and is infeasible for $x_f > u_{max}/4$.  The solves use 10 segments (50 for
float32, the issue's case) and few option sets, so the file compiles a handful of small solvers;
the validation tests compile nothing (they raise before `jit`).
"""

import dataclasses
import math
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from problems import BLOCK, BLOCK_P, SOLVERS, block

import kdto
from kdto import RESULTS, Guess
from kdto._solution import DEFAULT_TOLERANCES
from kdto.ocp import validate_parameters

NEWTON = SOLVERS["al-newton"]
ONE_OUTER = kdto.AugmentedLagrangian(inner=kdto.BarrierNewton(), max_steps=1)  # max_iterations
N = 10


def _weighted_effort(t, x, u, p):
    return p["w"] * u[0] ** 2


W_BLOCK = block(running_cost=_weighted_effort)


def cost_and_status(ocp, solver, num_segments=N):
    def f(p):
        sol = kdto.solve(ocp, p, num_segments=num_segments, solver=solver)
        return sol.cost, sol.status

    return jax.value_and_grad(f, has_aux=True)


# ---------------------------------------------------------------- gradient policy


def test_converged_gradient_is_the_closed_form_and_carries_its_status():
    (J, status), g = cost_and_status(W_BLOCK, NEWTON)({"w": 1.5})
    assert int(status) == RESULTS.converged
    assert abs(float(J) - 12.0 * 1.5) < 1e-5
    assert abs(float(g["w"]) - 12.0) < 1e-5


def test_gradient_of_a_solve_stopped_at_max_iterations_is_nan():
    (J, status), g = cost_and_status(W_BLOCK, ONE_OUTER)({"w": 1.0})
    assert int(status) == RESULTS.max_iterations
    assert np.isfinite(float(J))  # the value is still reported
    assert math.isnan(float(g["w"]))


def test_gradient_of_an_infeasible_solve_is_nan():
    p = {"xf": 3.0, "umax": 10.0}  # 3 > umax / 4: no control within the bound gets there
    (J, status), g = cost_and_status(BLOCK_P, NEWTON)(p)
    assert int(status) != RESULTS.converged
    assert np.isfinite(float(J))
    assert math.isnan(float(g["xf"])) and math.isnan(float(g["umax"]))
    # Every output of the solve follows the policy, not only the cost.
    gx = jax.grad(lambda q: kdto.solve(BLOCK_P, q, num_segments=N, solver=NEWTON).x[3, 0])(p)
    assert math.isnan(float(gx["xf"]))


def test_nan_gradients_only_for_the_members_that_did_not_converge():
    xf = jnp.array([0.5, 1.0, 3.0, 0.8])  # member 2 is infeasible

    def f(p):
        sol = kdto.solve_batch(BLOCK_P, p, num_segments=N, solver=NEWTON)
        return jnp.sum(sol.cost), sol.status

    (_, status), g = jax.value_and_grad(f, has_aux=True)({"xf": xf, "umax": jnp.full(4, 10.0)})
    status = np.asarray(status)
    assert status[2] != RESULTS.converged
    good = np.array([0, 1, 3])
    assert np.all(status[good] == RESULTS.converged)
    np.testing.assert_allclose(np.asarray(g["xf"])[good], 24.0 * np.asarray(xf)[good], atol=1e-5)
    np.testing.assert_allclose(np.asarray(g["umax"])[good], 0.0, atol=1e-6)  # bound inactive
    assert math.isnan(float(g["xf"][2])) and math.isnan(float(g["umax"][2]))


def test_throw_raises_on_a_non_converged_solve_and_is_silent_otherwise():
    with pytest.raises(eqx.EquinoxRuntimeError, match="did not converge.*max_iterations"):
        kdto.solve(W_BLOCK, {"w": 1.0}, num_segments=N, solver=ONE_OUTER, throw=True)
    sol = kdto.solve(W_BLOCK, {"w": 1.0}, num_segments=N, solver=NEWTON, throw=True)
    assert int(sol.status) == RESULTS.converged
    assert abs(float(sol.cost) - 12.0) < 1e-5


# ---------------------------------------------------------------- user functions (eval_shape)


def _solve(ocp, p=None, **kw):
    return kdto.solve(ocp, p, num_segments=N, solver=NEWTON, **kw)


@pytest.mark.parametrize(
    "dynamics, shape",
    [
        (lambda t, x, u, p: jnp.stack([u[0]]), r"\(1,\)"),  # broadcast silently before
        (lambda t, x, u, p: jnp.stack([x[1], u[0], 0.0]), r"\(3,\)"),
        (lambda t, x, u, p: u[0], r"\(\)"),
    ],
)
def test_dynamics_of_the_wrong_shape_raise_naming_the_field(dynamics, shape):
    with pytest.raises(
        ValueError, match=rf"'dynamics' must return .*shape \(2,\); got shape {shape}"
    ):
        _solve(block(dynamics=dynamics))


def test_costs_and_constraints_of_the_wrong_shape_raise_naming_the_field():
    with pytest.raises(ValueError, match=r"'running_cost' must return a scalar.*got shape \(1,\)"):
        _solve(block(running_cost=lambda t, x, u, p: u**2))
    with pytest.raises(ValueError, match=r"'terminal_cost' must return a scalar.*got shape \(2,\)"):
        _solve(block(terminal_cost=lambda T, x0, xT, p: xT))
    with pytest.raises(ValueError, match=r"'path_constraints' must return .*got shape \(2, 2\)"):
        _solve(block(path_constraints=lambda t, x, u, p: jnp.outer(x, x)))
    with pytest.raises(ValueError, match="'boundary_constraints' must return .* one array"):
        _solve(block(boundary_constraints=lambda T, x0, xT, p: [xT[0], xT[1]]))


def test_user_functions_must_return_real_arrays_of_the_solve_dtype():
    with pytest.raises(ValueError, match="'running_cost' must return a real array.*complex"):
        _solve(block(running_cost=lambda t, x, u, p: (1 + 1j) * u[0] ** 2))
    wide = block(dynamics=lambda t, x, u, p: jnp.stack([x[1], u[0]]).astype(jnp.float64))
    with pytest.raises(ValueError, match="'dynamics' returns float64 in a float32 solve"):
        kdto.solve(wide, num_segments=N, dtype="float32")


def test_a_missing_parameter_key_is_named():
    with pytest.raises(
        ValueError, match=r"'running_cost' reads the key 'w', which p does not have"
    ):
        _solve(W_BLOCK, {"v": 1.0})
    with pytest.raises(ValueError, match="reads the key 'xf'"):
        kdto.solve_batch(BLOCK_P, {"umax": jnp.ones(3)}, num_segments=N, solver=NEWTON)


def test_an_exception_in_a_user_function_names_the_field_and_the_call():
    def branching(t, x, u, p):  # Python control flow on a traced value
        return jnp.stack([x[1], u[0]]) if x[0] > 0 else jnp.stack([x[1], -u[0]])

    with pytest.raises(
        ValueError, match=r"'dynamics' raised TracerBoolConversionError when called as dynamics"
    ):
        _solve(block(dynamics=branching))


def test_user_functions_are_checked_for_traced_parameters_too():
    bad = block(running_cost=lambda t, x, u, p: p["w"] * u**2)
    with pytest.raises(ValueError, match="'running_cost' must return a scalar"):
        jax.jit(lambda p: _solve(bad, p).cost)({"w": 1.0})
    with pytest.raises(ValueError, match="'running_cost' must return a scalar"):
        kdto.solve_batch(bad, {"w": jnp.ones(3)}, num_segments=N, solver=NEWTON)


def test_callable_fields_are_shape_checked_with_eval_shape():
    with pytest.raises(ValueError, match=r"'xT' evaluated at p has shape \(1,\), expected \(2,\)"):
        validate_parameters(block(xT=lambda p: p["xf"][None]), {"xf": jnp.ones(())})
    with pytest.raises(ValueError, match="'time_bounds' evaluated at p: upper bound has shape"):
        validate_parameters(block(time_bounds=lambda p: (0.5, jnp.ones(2))), {})


def test_closed_over_values_under_grad_get_a_hint_to_use_p():
    def traced_field(xf):
        return _solve(block(xT=jnp.stack([xf, 0.0]))).cost

    with pytest.raises(ValueError, match=r"'xT' is a traced array.*pass the value through"):
        jax.grad(traced_field)(1.0)

    def traced_closure(w):
        ocp = block(running_cost=lambda t, x, u, p: w * u[0] ** 2)
        return _solve(ocp).cost

    with pytest.raises(ValueError, match=r"'running_cost' close over a traced array.*through p"):
        jax.grad(traced_closure)(1.0)


# ---------------------------------------------------------------- values and sizes


def test_a_wrong_length_x0_is_named_x0():
    with pytest.raises(ValueError, match=r"'x0' must have shape \(2,\); got \(3,\)"):
        block(x0=[0.0, 0.0, 0.0], state_bounds=([-5.0, -5.0], [5.0, 5.0]))
    with pytest.raises(
        ValueError, match=r"'x0' and 'xT' disagree in length: 'x0' has shape \(3,\)"
    ):
        block(x0=[0.0, 0.0, 0.0])


def test_complex_and_infinite_boundary_values_raise():
    with pytest.raises(ValueError, match="'x0' must be real; got a complex array"):
        block(x0=np.array([1j, 0.0]))
    with pytest.raises(ValueError, match=r"'x0': component 0 = inf is not finite"):
        block(x0=[math.inf, 0.0])
    with pytest.raises(ValueError, match=r"'xT': component 1 = -inf is not finite"):
        block(xT=[1.0, -math.inf])
    with pytest.raises(ValueError, match="'state_bounds' must be real"):
        block(state_bounds=(np.array([-1j, -1.0]), 1.0))
    block(xT=[1.0, math.nan])  # NaN still marks a free component
    inf_at_p = block(x0=lambda p: jnp.stack([p["a"], 0.0]))
    with pytest.raises(ValueError, match="'x0' evaluated at p: component 0 = inf is not finite"):
        validate_parameters(inf_at_p, {"a": math.inf})


def test_batched_values_are_checked_per_member_and_name_it():
    """A batch is checked member by member (one vmapped evaluation of the callable fields):
    the error names the field and the first bad member; a good batch passes."""
    inf_at_p = block(x0=lambda p: jnp.stack([p["a"], 0.0]))
    validate_parameters(inf_at_p, {"a": jnp.zeros(5)}, batched=True)
    a = jnp.zeros(5).at[3].set(math.inf).at[4].set(math.inf)
    with pytest.raises(ValueError, match=r"'x0' evaluated at p: component 0 = inf.*member 3\)"):
        validate_parameters(inf_at_p, {"a": a}, batched=True)
    timed = block(time_bounds=lambda p: (p["T"], p["T"] + 1.0))
    validate_parameters(timed, {"T": jnp.ones(4)}, batched=True)
    with pytest.raises(ValueError, match=r"'time_bounds' evaluated at p is invalid.*member 2\)"):
        validate_parameters(timed, {"T": jnp.ones(4).at[2].set(-1.0)}, batched=True)


def test_infinite_bounds_only_where_they_mean_unbounded():
    block(state_bounds=(-math.inf, math.inf), control_bounds=(-math.inf, 2.0))
    with pytest.raises(ValueError, match=r"'control_bounds': lower bound is inf at index \[0\]"):
        block(control_bounds=(math.inf, math.inf))
    with pytest.raises(ValueError, match=r"'state_bounds': upper bound is -inf at index \[1\]"):
        block(state_bounds=([-2.0, -math.inf], [2.0, -math.inf]), x0=[0.0, math.nan],
              xT=[1.0, math.nan])  # fmt: skip
    with pytest.raises(ValueError, match="'time_bounds': T_min must be finite; got inf"):
        block(time_bounds=(math.inf, math.inf))
    with pytest.raises(ValueError, match="'time_bounds' must be real"):
        block(time_bounds=(1.0, 1.0 + 1j))
    with pytest.raises(ValueError, match="'time_bounds' evaluated at p is invalid"):
        validate_parameters(block(time_bounds=lambda p: (p["T"], p["T"])), {"T": math.inf})


@pytest.mark.parametrize("field", ["num_controls", "num_states"])
@pytest.mark.parametrize("value", [0, -1, 1.5, True])
def test_sizes_must_be_positive_integers(field, value):
    with pytest.raises(ValueError, match=rf"'{field}' must be an integer >= 1; got {value!r}"):
        block(**{field: value})


def test_complex_parameters_and_non_finite_guesses_raise():
    with pytest.raises(ValueError, match=r"parameter \['w'\] is complex"):
        _solve(W_BLOCK, {"w": 1.0 + 0j})
    t = np.linspace(0.0, 1.0, 3)
    x = np.zeros((3, 2))
    x[1, 0] = np.nan
    with pytest.raises(
        ValueError, match=r"guess.x has a non-finite value \(nan at index \[1, 0\]\)"
    ):
        _solve(BLOCK, guess=Guess(T=1.0, t=t, x=x, u=np.zeros((3, 1))))
    with pytest.raises(ValueError, match="guess.u has a non-finite value"):
        _solve(BLOCK, guess=Guess(T=1.0, t=t, x=np.zeros((3, 2)), u=np.full((3, 1), np.inf)))
    with pytest.raises(ValueError, match="guess.T must be positive and finite"):
        _solve(BLOCK, guess=Guess(T=math.inf))


def test_num_segments_has_an_upper_bound_with_a_memory_estimate():
    big = 10**7
    with pytest.raises(ValueError, match=r"num_segments = 10000000 exceeds the limit") as info:
        kdto.solve(BLOCK, num_segments=big, solver=NEWTON)
    message = str(info.value)
    # 2 * 10^7 + 1 Hermite-Simpson points x 3 variables, 8-byte floats: > 20 GiB of solver arrays.
    assert "20000001 collocation points x 3 variables" in message
    solver_gib = float(message.split("about ")[1].split(" GiB")[0])
    assert solver_gib > (2 * big + 1) * 3 * 8 * 50 / 2**30 * 0.99
    with pytest.raises(ValueError, match="exceeds the limit"):
        kdto.solve_batch(BLOCK_P, {"xf": jnp.ones(2), "umax": jnp.ones(2)}, num_segments=big)
    with pytest.raises(ValueError, match="exceeds the limit"):
        kdto.solve(BLOCK, mesh=np.linspace(0.0, 1.0, kdto._solve.MAX_SEGMENTS + 2))


# ---------------------------------------------------------------- float32


@pytest.mark.parametrize("solver", list(SOLVERS.values()), ids=list(SOLVERS))
def test_float32_tolerances_default_to_what_float32_reaches(solver):
    assert solver.tolerances(jnp.float64) == DEFAULT_TOLERANCES["float64"] == (1e-7, 1e-6)
    assert solver.tolerances(jnp.float32) == DEFAULT_TOLERANCES["float32"]
    explicit = dataclasses.replace(solver, constraint_tol=1e-7, optimality_tol=1e-6)
    assert explicit.tolerances(jnp.float32) == (1e-7, 1e-6)


def test_float32_interior_point_converges_on_the_block_move_with_its_defaults():
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the defaults are reachable: no warning
        sol = kdto.solve(
            W_BLOCK, {"w": 1.0}, num_segments=50, solver=kdto.InteriorPoint(), dtype="float32"
        )
    assert sol.cost.dtype == jnp.float32
    assert int(sol.status) == RESULTS.converged
    assert abs(float(sol.cost) - 12.0) < 12.0 * 1e-4


def test_float32_exact_optimum_is_never_reported_infeasible():
    # The issue's case: Newton inner solver, float32, float64's tolerances (now explicit).  The
    # solve reaches the optimum up to rounding but not the tolerances: max_iterations, with a
    # warning at entry, never `infeasible`.
    solver = kdto.AugmentedLagrangian(
        inner=kdto.BarrierNewton(), constraint_tol=1e-7, optimality_tol=1e-6
    )
    with pytest.warns(UserWarning, match="below what float32 reaches"):
        sol = kdto.solve(W_BLOCK, {"w": 1.0}, num_segments=50, solver=solver, dtype="float32")
    assert int(sol.status) != RESULTS.infeasible
    assert abs(float(sol.cost) - 12.0) < 12.0 * 1e-4
    assert float(sol.max_defect) < 1e-5
