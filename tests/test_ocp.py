"""Tests of `kdto.OCP` and the Python-side checks of `solve`: bad input raises a `ValueError`
that names the offending field before anything is traced; good input in any array flavour
(Python floats, lists, numpy, jax) poses the same problem."""

import math
import re
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from problems import BLOCK, BLOCK_COST, BLOCK_P, block, double_integrator, effort

import kdto
from kdto import OCP, Guess
from kdto.ocp import validate_parameters

NEWTON_TIGHT = kdto.AugmentedLagrangian(
    inner=kdto.BarrierNewton(), constraint_tol=1e-10, optimality_tol=1e-9
)


# ---------------------------------------------------------------- bounds


@pytest.mark.parametrize("field", ["state_bounds", "control_bounds"])
def test_lower_above_upper_raises_naming_the_field(field):
    lo, hi = ([0.0, 2.0], [1.0, 1.0]) if field == "state_bounds" else ([0.5], [-0.5])
    with pytest.raises(ValueError, match=rf"'{field}'.*lower bound > upper bound at index"):
        block(**{field: (lo, hi)}, x0=[0.5, 1.5] if field == "state_bounds" else [0.0, 0.0])


@pytest.mark.parametrize("field", ["state_bounds", "control_bounds"])
@pytest.mark.parametrize("side", ["lower", "upper"])
def test_nan_bound_raises(field, side):
    size = 2 if field == "state_bounds" else 1
    good_lo, good_hi = np.full(size, -5.0), np.full(size, 5.0)
    bad = np.full(size, np.nan)
    pair = (bad, good_hi) if side == "lower" else (good_lo, bad)
    with pytest.raises(ValueError, match=rf"'{field}': {side} bound has NaN"):
        block(**{field: pair})


@pytest.mark.parametrize("field", ["x0", "xT"])
def test_fixed_boundary_state_outside_state_bounds_raises(field):
    with pytest.raises(ValueError, match=rf"'{field}': component 0 = .* outside 'state_bounds'"):
        block(**{field: [2.0, 0.0]}, state_bounds=([-1.0, -1.0], [1.5, 1.0]))
    # A free (NaN) component is not checked.
    block(xT=[np.nan, 0.0], state_bounds=([-1.0, -1.0], [1.5, 1.0]))


def test_bounds_must_be_pairs():
    with pytest.raises(ValueError, match="'state_bounds' must be a pair"):
        block(state_bounds=(0.0, 1.0, 2.0))
    with pytest.raises(ValueError, match="'control_bounds' must be a pair"):
        block(control_bounds=1.0)


# ---------------------------------------------------------------- shapes


def test_boundary_state_length_mismatch_raises():
    with pytest.raises(ValueError, match=r"'xT' must have shape \(2,\); got \(3,\)"):
        block(xT=[1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"'x0' must have shape \(2,\); got \(3,\)"):
        block(x0=[0.0, 0.0, 0.0], num_states=2)
    with pytest.raises(ValueError, match="'x0' must be a scalar or a 1-d array"):
        block(x0=np.zeros((2, 1)), num_states=2)


def test_bounds_of_the_wrong_size_raise():
    with pytest.raises(ValueError, match=r"'state_bounds' must have shape \(2,\); got \(3,\)"):
        block(state_bounds=([-1.0] * 3, [1.0] * 3))
    with pytest.raises(ValueError, match=r"'control_bounds' must have shape \(1,\); got \(2,\)"):
        block(control_bounds=([-1.0, -1.0], [1.0, 1.0]))
    with pytest.raises(ValueError, match="'state_bounds' must be a scalar or a 1-d array"):
        block(state_bounds=(np.zeros((2, 2)), np.ones((2, 2))))


def test_sizes_inferred_or_required():
    # From x0 and from vector control bounds.
    ocp = OCP(dynamics=double_integrator, x0=[0.0, 0.0], control_bounds=([-1.0], [1.0]))
    assert (ocp.num_states, ocp.num_controls) == (2, 1)
    ocp = OCP(dynamics=double_integrator, state_bounds=([0.0] * 3, [1.0] * 3), num_controls=2)
    assert (ocp.num_states, ocp.num_controls) == (3, 2)
    # Scalar control bounds say nothing about the size: one control.
    assert (
        OCP(dynamics=double_integrator, x0=[0.0, 0.0], control_bounds=(-1.0, 1.0)).num_controls == 1
    )
    with pytest.raises(
        ValueError, match="cannot infer the number of controls; pass 'num_controls'"
    ):
        OCP(dynamics=double_integrator, x0=[0.0, 0.0], xT=[1.0, 0.0])
    with pytest.raises(ValueError, match="cannot infer the number of states; pass 'num_states'"):
        OCP(dynamics=double_integrator, num_controls=1)


# ---------------------------------------------------------------- time bounds


@pytest.mark.parametrize(
    "time_bounds, message",
    [
        ((-1.0, 2.0), r"T_min must be >= 0; got -1.0"),
        ((3.0, 2.0), r"T_min > T_max \(3.0 > 2.0\)"),
        ((0.0, 0.0), r"T_max must be > 0"),
        ((math.nan, 2.0), r"'time_bounds' has NaN"),
        ((1.0,), r"'time_bounds' must be a pair"),
    ],
)
def test_invalid_time_bounds_raise(time_bounds, message):
    with pytest.raises(ValueError, match=message):
        block(time_bounds=time_bounds)


def test_time_bounds_fix_or_free_the_final_time():
    assert block().fixed_time
    assert not block(time_bounds=(0.5, 2.0)).fixed_time
    assert not block(time_bounds=(0.0, math.inf)).fixed_time


# ---------------------------------------------------------------- callables


def test_non_callable_functions_raise():
    with pytest.raises(ValueError, match="'dynamics' must be callable; got str"):
        block(dynamics="x' = u")
    with pytest.raises(ValueError, match="'dynamics' is required"):
        block(dynamics=None)
    for field in ("running_cost", "terminal_cost", "path_constraints", "boundary_constraints"):
        with pytest.raises(ValueError, match=rf"'{field}' must be callable; got float"):
            block(**{field: 1.0})


def test_fixed_masks_only_for_callable_boundary_states():
    with pytest.raises(ValueError, match="'x0_fixed' is only for a callable 'x0'"):
        block(x0_fixed=(True, True))
    with pytest.raises(ValueError, match="'xT_fixed' must have 2 entries"):
        block(xT=lambda p: jnp.zeros(2), xT_fixed=(True,))


def test_callable_fields_are_validated_at_p():
    # BLOCK_P's control bound is p["umax"]: a negative one inverts the bounds.
    with pytest.raises(ValueError, match="'control_bounds'.*lower bound > upper bound"):
        validate_parameters(BLOCK_P, {"xf": 1.0, "umax": -1.0})
    validate_parameters(BLOCK_P, {"xf": 1.0, "umax": 10.0})
    for size in (3, 1):  # (1,) would otherwise broadcast silently
        wrong_shape = block(x0=lambda p, size=size: jnp.zeros(size))
        with pytest.raises(
            ValueError, match=rf"'x0' evaluated at p has shape \({size},\), expected \(2,\)"
        ):
            validate_parameters(wrong_shape, {})
    wrong_bounds = block(control_bounds=lambda p: (-jnp.ones(3), jnp.ones(3)))
    with pytest.raises(
        ValueError, match=r"'control_bounds' evaluated at p: lower bound has shape \(3,\)"
    ):
        validate_parameters(wrong_bounds, {})
    validate_parameters(block(control_bounds=lambda p: (-1.0, jnp.ones(1))), {})  # scalar ok
    nan_fixed = block(x0=lambda p: jnp.stack([jnp.sqrt(p["a"]), 0.0]))
    with pytest.raises(ValueError, match="'x0' evaluated at p has NaN in a fixed component"):
        validate_parameters(nan_fixed, {"a": -1.0})
    outside = block(state_bounds=lambda p: (-p["r"] * jnp.ones(2), p["r"] * jnp.ones(2)))
    with pytest.raises(ValueError, match="'xT': component 0 = 1.0 lies outside 'state_bounds'"):
        validate_parameters(outside, {"r": 0.5})
    with pytest.raises(ValueError, match="'time_bounds' evaluated at p is invalid"):
        validate_parameters(block(time_bounds=lambda p: (2.0, 1.0)), {})


# ---------------------------------------------------------------- parameters and guesses


def test_nan_parameter_raises_naming_the_leaf():
    with pytest.raises(ValueError, match=r"parameter \['xf'\] contains NaN \(at index \[\]\)"):
        kdto.solve(BLOCK_P, {"xf": math.nan, "umax": 10.0})
    nested = {"gains": {"k": np.array([1.0, np.nan, 2.0])}}
    with pytest.raises(
        ValueError, match=r"parameter \['gains'\]\['k'\] contains NaN \(at index \[1\]\)"
    ):
        kdto.solve(BLOCK, nested)
    with pytest.raises(ValueError, match=r"parameter \['umax'\] contains NaN \(at index \[3\]\)"):
        kdto.solve_batch(BLOCK_P, {"xf": np.ones(5), "umax": np.array([10.0] * 3 + [np.nan, 10.0])})
    with pytest.raises(ValueError, match="share the leading axis"):
        kdto.solve_batch(BLOCK_P, {"xf": np.ones(5), "umax": np.ones(4)})
    with pytest.raises(ValueError, match="no arrays to batch over"):
        kdto.solve_batch(BLOCK, {})


def test_bad_guesses_raise():
    t = np.linspace(0.0, 1.0, 5)
    with pytest.raises(ValueError, match=r"guess shapes must be t \(K,\), x \(K, 2\), u \(K, 1\)"):
        kdto.solve(BLOCK, guess=Guess(T=1.0, t=t, x=np.zeros((5, 3)), u=np.zeros((5, 1))))
    with pytest.raises(ValueError, match="guess shapes"):
        kdto.solve(BLOCK, guess={"T": 1.0, "t": t, "x": np.zeros((5, 2)), "u": np.zeros(5)})
    with pytest.raises(ValueError, match="guess.t must start at 0 and increase strictly"):
        kdto.solve(BLOCK, guess=Guess(T=1.0, t=t + 0.1, x=np.zeros((5, 2)), u=np.zeros((5, 1))))
    with pytest.raises(ValueError, match="guess.t must start at 0 and increase strictly"):
        kdto.solve(BLOCK, guess=Guess(T=1.0, t=t[::-1], x=np.zeros((5, 2)), u=np.zeros((5, 1))))
    with pytest.raises(ValueError, match="give t, x and u together"):
        kdto.solve(BLOCK, guess=Guess(T=1.0, x=np.zeros((5, 2))))
    with pytest.raises(ValueError, match="guess.T must be positive"):
        kdto.solve(BLOCK, guess=Guess(T=-1.0))
    with pytest.raises(ValueError, match="guess must be None, a Solution, a Guess or a mapping"):
        kdto.solve(BLOCK, guess=[1.0])


@pytest.fixture
def no_compile(monkeypatch):
    """Fail loudly if a solve gets as far as its compiled function."""

    def boom(*a, **k):
        raise AssertionError("the solve reached its compiled function before checking its input")

    # The compiled functions of `solve` and `solve_batch`, wherever they live.
    patched = set()
    for fn in (kdto.solve, kdto.solve_batch):
        module = sys.modules[fn.__module__]
        for name in ("_solve_jit", "_solve_batch_jit"):
            if hasattr(module, name):
                monkeypatch.setattr(module, name, boom)
                patched.add(name)
    assert patched == {"_solve_jit", "_solve_batch_jit"}


def test_bad_solve_arguments_raise(no_compile):
    with pytest.raises(ValueError, match="expected a kdto.OCP; got dict"):
        kdto.solve({"dynamics": double_integrator})
    with pytest.raises(ValueError, match="num_segments must be a positive integer"):
        kdto.solve(BLOCK, num_segments=0)
    with pytest.raises(ValueError, match="num_segments must be a positive integer"):
        kdto.solve(BLOCK, num_segments=2.5)
    with pytest.raises(ValueError, match="mesh must increase strictly from 0 to 1"):
        kdto.solve(BLOCK, mesh=[0.0, 0.6, 0.4, 1.0])
    with pytest.raises(ValueError, match="method must be one of"):
        kdto.solve(BLOCK, method="euler")
    with pytest.raises(ValueError, match="solver must be a kdto solver"):
        kdto.solve(BLOCK, solver="ipm")
    with pytest.raises(ValueError, match="AugmentedLagrangian.inner must be kdto.LBFGS"):
        kdto.AugmentedLagrangian(inner="gauss-newton")
    with pytest.raises(ValueError, match="dtype must be 'float64' or 'float32'; got 'float16'"):
        kdto.solve(BLOCK, dtype="float16")
    with pytest.raises(ValueError, match="InteriorPoint.constraint_tol must be positive"):
        kdto.InteriorPoint(constraint_tol=0.0)
    with pytest.raises(ValueError, match="AugmentedLagrangian.constraint_tol must be positive"):
        kdto.AugmentedLagrangian(constraint_tol=0.0)
    with pytest.raises(ValueError, match="AugmentedLagrangian.penalty_growth must be > 1"):
        kdto.AugmentedLagrangian(penalty_growth=1.0)


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: kdto.InteriorPoint(max_steps=0),
         "InteriorPoint.max_steps must be a positive integer; got 0"),
        (lambda: kdto.InteriorPoint(max_steps=2.5), "InteriorPoint.max_steps must be a positive"),
        (lambda: kdto.InteriorPoint(stall_limit=True), "InteriorPoint.stall_limit must be a"),
        (lambda: kdto.InteriorPoint(max_linesearch=-1), "InteriorPoint.max_linesearch must be"),
        (lambda: kdto.InteriorPoint(barrier_init=0.0), "InteriorPoint.barrier_init must be positive"),
        (lambda: kdto.InteriorPoint(barrier_min=-1e-9), "InteriorPoint.barrier_min must be positive"),
        (lambda: kdto.InteriorPoint(dual_penalty=0), "InteriorPoint.dual_penalty must be positive"),
        (lambda: kdto.InteriorPoint(optimality_tol=-1.0), "InteriorPoint.optimality_tol must be"),
        (lambda: kdto.InteriorPoint(linear_solver="cyclic"), "InteriorPoint.linear_solver must be"),
        (lambda: kdto.InteriorPoint(inertia_chunk=0.0),
         "InteriorPoint.inertia_chunk must be in (0, 1]; got 0.0"),
        (lambda: kdto.InteriorPoint(inertia_chunk=1.5), "InteriorPoint.inertia_chunk must be in"),
        (lambda: kdto.AugmentedLagrangian(max_steps=0), "AugmentedLagrangian.max_steps must be a"),
        (lambda: kdto.AugmentedLagrangian(penalty_init=0.0), "AugmentedLagrangian.penalty_init"),
        (lambda: kdto.AugmentedLagrangian(inner_tol_init=0.0), "AugmentedLagrangian.inner_tol_init"),
        (lambda: kdto.AugmentedLagrangian(optimality_tol=0.0), "AugmentedLagrangian.optimality_tol"),
        (lambda: kdto.BarrierNewton(max_steps=0), "BarrierNewton.max_steps must be a positive"),
        (lambda: kdto.BarrierNewton(barrier_min=0.0), "BarrierNewton.barrier_min must be positive"),
        (lambda: kdto.BarrierNewton(linear_solver="scan"), "BarrierNewton.linear_solver must be"),
        (lambda: kdto.LBFGS(memory=0), "LBFGS.memory must be a positive integer; got 0"),
        (lambda: kdto.LBFGS(max_steps=1.5), "LBFGS.max_steps must be a positive integer"),
        (lambda: kdto.LBFGS(max_linesearch=0), "LBFGS.max_linesearch must be a positive"),
        (lambda: kdto.AugmentedLagrangian(penalty_max=-1.0), "AugmentedLagrangian.penalty_max"),
        (lambda: kdto.AugmentedLagrangian(penalty_init=10.0, penalty_max=1.0),
         "AugmentedLagrangian.penalty_max (1) must be >= the initial penalty (10)"),
        (lambda: kdto.AugmentedLagrangian(time_continuation=-1),
         "AugmentedLagrangian.time_continuation must be an integer >= 0; got -1"),
        (lambda: kdto.InteriorPoint(time_hold=1.5), "InteriorPoint.time_hold must be an integer"),
        (lambda: kdto.InteriorPoint(time_release_violation=-1.0),
         "InteriorPoint.time_release_violation must be positive"),
    ],
)  # fmt: skip
def test_bad_solver_options_raise_at_construction_naming_the_field(make, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        make()


def test_bad_problem_level_settings_raise_naming_the_field_before_any_compile(no_compile):
    p = {"xf": np.ones(3), "umax": np.full(3, 10.0)}
    with pytest.raises(ValueError, match="solver must be a kdto solver.*got str"):
        kdto.solve(BLOCK, solver="newton")
    with pytest.raises(ValueError, match="solver must be a kdto solver.*got BarrierNewton"):
        kdto.solve_batch(BLOCK_P, p, solver=kdto.BarrierNewton())
    with pytest.raises(ValueError, match="dtype must be 'float64' or 'float32'; got 'float16'"):
        kdto.solve_batch(BLOCK_P, p, dtype="float16")
    with pytest.raises(ValueError, match="batch must be 'vmap', 'map' or 'compact'; got 'x'"):
        kdto.solve_batch(BLOCK_P, p, batch="x")
    with pytest.raises(ValueError, match=r"state_scale must hold 2 positive finite numbers"):
        kdto.solve(BLOCK, state_scale=(1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match=r"state_scale must hold 2 positive finite numbers"):
        kdto.solve(BLOCK, state_scale=(1.0, 0.0))
    with pytest.raises(ValueError, match=r"control_scale must hold 1 positive finite numbers"):
        kdto.solve_batch(BLOCK_P, p, control_scale=(1.0, 2.0))
    with pytest.raises(ValueError, match=r"control_scale must hold 1 positive finite numbers"):
        kdto.solve(BLOCK, control_scale=(math.inf,))


def test_float64_without_x64_raises():
    """The reference path needs x64; the check runs before any array is created."""
    with jax.enable_x64(False):
        with pytest.raises(ValueError, match="jax_enable_x64"):
            kdto.solve(BLOCK)


# ---------------------------------------------------------------- array flavours


def test_scalar_bounds_broadcast_and_array_flavours_agree():
    ocp = block(state_bounds=(-5.0, 5.0), control_bounds=(-20, 20))
    np.testing.assert_array_equal(ocp.state_bounds[0], [-5.0, -5.0])
    np.testing.assert_array_equal(ocp.state_bounds[1], [5.0, 5.0])
    np.testing.assert_array_equal(ocp.control_bounds[0], [-20.0])
    assert ocp.state_bounds[0].dtype == np.float64
    flavours = [
        block(x0=[0.0, 0.0], xT=[1.0, 0.0], state_bounds=(-5.0, 5.0)),
        block(x0=np.zeros(2), xT=np.array([1.0, 0.0]), state_bounds=(np.full(2, -5.0), 5)),
        block(
            x0=jnp.zeros(2),
            xT=jnp.array([1.0, 0.0]),
            state_bounds=(jnp.full(2, -5.0), jnp.full(2, 5.0)),
            time_bounds=(jnp.asarray(1.0), np.float32(1.0)),
        ),
    ]
    for ocp in flavours[1:]:
        for a, b in zip(
            jax.tree_util.tree_leaves(ocp), jax.tree_util.tree_leaves(flavours[0]), strict=True
        ):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert jax.tree_util.tree_structure(ocp) == jax.tree_util.tree_structure(flavours[0])
    # The block move with inactive state bounds; one compiled solver serves all three.  The
    # bounds set the states' scale (5 instead of ~1), so the same scaled defect tolerance admits
    # 5x larger defects, and the cost error is sum(lambda * defect): measured J - 12 = -4.7e-7,
    # where BLOCK without bounds reaches 3e-11 (looser bounds are worse: +-50 leaves 5e-3 at
    # the default tolerances).
    sols = [kdto.solve(ocp, num_segments=40, solver=NEWTON_TIGHT) for ocp in flavours]
    for sol in sols:
        assert bool(sol.converged)
        assert abs(float(sol.cost) - BLOCK_COST) < 1e-6
    for sol in sols[1:]:
        np.testing.assert_allclose(np.asarray(sol.x), np.asarray(sols[0].x), atol=1e-12)
        np.testing.assert_allclose(float(sol.cost), float(sols[0].cost), rtol=1e-13)


# ---------------------------------------------------------------- callable x0 with a mask


def _x0_with_free_velocity(p):
    return jnp.stack([p["a"], jnp.asarray(123.0)])  # the 123 is ignored: not fixed


FREE_V0 = OCP(
    dynamics=double_integrator,
    running_cost=effort,
    x0=_x0_with_free_velocity,
    x0_fixed=(True, False),
    xT=[1.0, 0.0],
    time_bounds=(1.0, 1.0),
    num_controls=1,
)


def test_callable_x0_with_mask():
    """x(0) = a, v(0) free, to (1, 0) in T = 1, min int u^2.  The free initial velocity gives
    u(0) = 0, so x = a + b t + d t^3 with b = -3d, d = (a - 1)/2: u = 6 d t, J* = 12 d^2 =
    3 (1 - a)^2 and v(0) = -3d."""
    assert FREE_V0.x0_fixed == (True, False)
    a = 0.25
    d = 0.5 * (a - 1.0)
    sol = kdto.solve(FREE_V0, {"a": a}, num_segments=20, solver=NEWTON_TIGHT)
    assert bool(sol.converged)
    np.testing.assert_allclose(float(sol.cost), 3.0 * (1.0 - a) ** 2, atol=1e-8)
    np.testing.assert_allclose(np.asarray(sol.x)[0], [a, -3.0 * d], atol=1e-8)
    t = np.linspace(0.0, 1.0, 41)
    _, u = sol.interpolate(jnp.asarray(t))
    np.testing.assert_allclose(np.asarray(u)[:, 0], 6.0 * d * t, atol=1e-7)
