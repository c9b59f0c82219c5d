"""The solver protocol (`kdto.solvers.base.AbstractSolver`: `init / step / terminate /
postprocess`, run by `kdto.solvers.driver`): every solver object of `tests/problems.py`, run on
the block move's collocation NLP by `driver.run`, ends where `kdto.solve` ends; a subclass that
leaves a method of the protocol out cannot be instantiated."""

import logging

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from problems import BLOCK, BLOCK_COST, SOLVERS

import kdto
from kdto import RESULTS
from kdto._solve import _build_nlp, _cast, _prepare, _Setup, _transcription
from kdto.solvers import driver
from kdto.solvers.base import AbstractSolver, SolverResult

N = 10


def _block_nlp(solver):
    """The scaled collocation NLP of the block move and its starting point, as `kdto.solve`
    builds them."""
    dtype = jnp.float64
    ocp, p = _cast(BLOCK, dtype), {}
    tr = _transcription(N, "hermite_simpson", None, dtype, ocp)
    scaling, z0 = _prepare(ocp, p, None, tr, _Setup(solver))
    return _build_nlp(ocp, tr, p, scaling, solver.linear_solver), z0


# The default solver in the fast suite; the augmented Lagrangian's two inner solvers in the slow
# one (each compiles its own solver twice: suite time).
@pytest.mark.parametrize(
    "solver",
    [
        pytest.param(s, marks=[pytest.mark.slow] if name != "ipm" else [])
        for name, s in SOLVERS.items()
    ],
    ids=list(SOLVERS),
)
def test_driver_run_of_every_solver_equals_kdto_solve(solver):
    assert isinstance(solver, AbstractSolver)
    nlp, z0 = _block_nlp(solver)
    res = eqx.filter_jit(driver.run)(solver, nlp, z0)
    assert isinstance(res, SolverResult)
    sol = kdto.solve(BLOCK, num_segments=N, solver=solver)
    assert int(sol.status) == int(res.status) == RESULTS.converged
    assert abs(float(sol.cost) - BLOCK_COST) < 1e-4
    assert res.z.shape == sol.z.shape == z0.shape
    np.testing.assert_allclose(np.asarray(res.z), np.asarray(sol.z), rtol=0, atol=1e-9)
    assert int(res.steps) == int(sol.iterations.outer)
    assert int(res.inner_steps) == int(sol.iterations.inner)
    np.testing.assert_allclose(float(res.kkt), float(sol.kkt_residual), rtol=1e-6, atol=1e-12)


# The augmented Lagrangian in the slow suite (its solve is a program of its own: suite time).
@pytest.mark.parametrize(
    "cls, tight_tol",
    [
        pytest.param(kdto.InteriorPoint, 1e-12, id="ipm"),
        pytest.param(kdto.AugmentedLagrangian, 1e-10, marks=pytest.mark.slow, id="al"),
    ],
)
def test_runtime_options_reuse_the_compiled_solve_and_mean_what_they_say(caplog, cls, tight_tol):
    """A solver's tolerances and step limit enter the compiled solve as arrays
    (`as_runtime`): new values compile nothing, a step limit of 1 (the defaults take more)
    ends where `driver.run` of the same solver with the limit as a Python number (static: its
    own program) ends, and tighter tolerances bring the cost closer to the closed form."""
    base = kdto.solve(BLOCK, num_segments=N, solver=cls())
    short = cls(max_steps=1)
    tight = cls(constraint_tol=tight_tol, optimality_tol=tight_tol)
    with jax.log_compiles(True), caplog.at_level(logging.WARNING, logger="jax"):
        s3 = kdto.solve(BLOCK, num_segments=N, solver=short, throw=False)
        st = kdto.solve(BLOCK, num_segments=N, solver=tight)
        jax.jit(lambda x: x + 1)(jnp.ones(3))  # the log's positive control
    compiled = [r.getMessage() for r in caplog.records if "Compiling" in r.getMessage()]
    assert any("jit(<lambda>)" in m for m in compiled), compiled
    assert not any("_solve_one" in m for m in compiled), compiled
    assert int(s3.status) == RESULTS.max_iterations and int(s3.iterations.outer) == 1
    nlp, z0 = _block_nlp(short)
    ref = eqx.filter_jit(driver.run)(short, nlp, z0)
    assert int(ref.steps) == 1
    np.testing.assert_allclose(np.asarray(s3.z), np.asarray(ref.z), rtol=0, atol=1e-12)
    assert int(st.status) == RESULTS.converged and float(st.kkt_residual) <= tight_tol
    assert abs(float(st.cost) - BLOCK_COST) <= abs(float(base.cost) - BLOCK_COST)
    assert int(st.iterations.outer) > int(base.iterations.outer)


class _Complete(AbstractSolver):
    constraint_tol: float | None = None
    optimality_tol: float | None = None
    verbose: bool = False

    def init(self, nlp, z0):
        return z0

    def step(self, nlp, state):
        return state

    def terminate(self, nlp, state):
        return jnp.asarray(True)

    def postprocess(self, nlp, state):
        raise NotImplementedError


@pytest.mark.parametrize("missing", ["init", "step", "terminate", "postprocess"])
def test_a_solver_missing_a_protocol_method_cannot_be_instantiated(missing):
    _Complete()  # all four methods and the three options: fine
    body = {
        "__annotations__": {"constraint_tol": float | None, "optimality_tol": float | None,
                            "verbose": bool},
        "constraint_tol": None, "optimality_tol": None, "verbose": False,
        "__module__": __name__,
    }  # fmt: skip
    for name in ("init", "step", "terminate", "postprocess"):
        if name != missing:
            body[name] = getattr(_Complete, name)
    Incomplete = type(f"No_{missing}", (AbstractSolver,), body)
    with pytest.raises(TypeError, match=missing):
        Incomplete()


def test_a_warm_start_carries_the_multipliers_and_restarts_at_the_optimum():
    """A `Solution` as the guess hands its multipliers to the solver's `init` (the protocol's
    `warm`): the interior point restarts from its own optimum in at most two steps (from the
    primal point alone it took 6 of 9, issue 20), at the same optimum and multipliers."""
    from problems import BLOCK_PATH, BLOCK_PATH_COST

    cold = kdto.solve(BLOCK_PATH, num_segments=8)
    warm = kdto.solve(BLOCK_PATH, num_segments=8, guess=cold)
    assert int(cold.status) == int(warm.status) == RESULTS.converged
    assert int(warm.iterations.outer) <= 2 < int(cold.iterations.outer)
    assert abs(float(warm.cost) - BLOCK_PATH_COST) < 1e-6 * BLOCK_PATH_COST
    # The path constraint's multipliers total -dJ*/dV = 38.4 (tests/problems.py), both times.
    for sol in (cold, warm):
        assert abs(float(jnp.sum(sol.multipliers.path)) - 38.4) < 0.5
    np.testing.assert_allclose(
        np.asarray(warm.multipliers.path), np.asarray(cold.multipliers.path), atol=1e-3
    )


def test_a_solution_of_another_problem_on_the_same_mesh_is_a_primal_warm_start():
    """The guess's multipliers go to the solver only when their rows are this problem's: the
    block move without the speed limit, on the same 8 segments, starts the speed-limited one
    from its trajectory alone (it used to hand over multipliers of the wrong size, a
    broadcasting error inside the solve) and reaches the same optimum as a cold start."""
    from problems import BLOCK, BLOCK_PATH, BLOCK_PATH_COST

    free = kdto.solve(BLOCK, num_segments=8)
    warm = kdto.solve(BLOCK_PATH, num_segments=8, guess=free)
    assert int(warm.status) == RESULTS.converged
    assert abs(float(warm.cost) - BLOCK_PATH_COST) < 1e-6 * BLOCK_PATH_COST
