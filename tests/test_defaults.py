"""What a user hits first: the default solver (the interior point) on every problem of the
catalogue, float32 with every inner solver on a free final time, and the verbose / compile
logging.

Small meshes (`problems.CATALOGUE`), so each test compiles one small solver."""

import logging

import jax.numpy as jnp
import numpy as np
import pytest
from problems import (
    BLOCK,
    CATALOGUE,
    CATALOGUE_RTOL,
    MIN_TIME,
    MIN_TIME_T,
    SOLVERS,
    double_integrator,
)

import kdto
from kdto import OCP, RESULTS
from kdto._solve import _make_setup, _Setup


def test_the_default_solver_is_the_interior_point():
    assert kdto.solvers.DEFAULT_SOLVER == kdto.InteriorPoint()
    # What `solve(solver=None)` runs.
    assert _make_setup(BLOCK, None, None, None).solver == kdto.InteriorPoint()


@pytest.mark.parametrize("name", list(CATALOGUE))
def test_default_solver_converges_on_every_catalogue_problem(name, caplog):
    ocp, p, segments, optimum = CATALOGUE[name]
    caplog.set_level(logging.INFO, logger="kdto")
    sol = kdto.solve(ocp, p, num_segments=segments)
    assert int(sol.status) == RESULTS.converged, sol.message()
    # verbose is off by default: no iteration lines.
    assert not [r for r in caplog.records if r.getMessage().startswith("kdto ipm")]
    assert abs(float(sol.cost) - optimum) <= CATALOGUE_RTOL * abs(optimum)
    assert float(sol.max_defect) <= kdto.InteriorPoint().tolerances(jnp.float64)[0]


@pytest.mark.parametrize("solver", [SOLVERS["al-newton"], SOLVERS["ipm"]], ids=["al-newton", "ipm"])
def test_float32_free_final_time_runs_in_float32(solver):
    """The bug: float32 + Newton + a free final time died in tracing (a float64 `jnp.ones(())`
    in `regularized_step` under x64).  Both Newton-based solvers now run in float32."""
    sol = kdto.solve(MIN_TIME, num_segments=8, solver=solver, dtype="float32")
    for leaf in (sol.x, sol.u, sol.T, sol.cost, sol.multipliers.defects):
        assert leaf.dtype == jnp.float32
    assert np.isfinite(float(sol.T)) and float(sol.max_defect) < 1e-4
    if isinstance(solver, kdto.InteriorPoint):
        # The default converges in float32 too (measured T = 2.00016 at 8 segments).
        assert int(sol.status) == RESULTS.converged
        assert abs(float(sol.T) - MIN_TIME_T) < 1e-3
    else:
        # The augmented Lagrangian with Newton does not reach float32's tolerances here (its
        # penalty of 1e5-1e6 magnifies rounding in the merit gradient; measured: max_steps,
        # T = 2.67): a status, not a crash.
        assert int(sol.status) in (RESULTS.converged, RESULTS.max_iterations)


def _fresh_ocp():
    """A block move no other test poses (its own dynamics), so its first solve compiles."""

    def dynamics(t, x, u, p):
        return double_integrator(t, x, u, p)

    return OCP(
        dynamics=dynamics,
        running_cost=BLOCK.running_cost,
        x0=[0.0, 0.0],
        xT=[1.0, 0.0],
        time_bounds=(1.0, 1.0),
        num_controls=1,
    )


def test_verbose_logs_one_line_per_iteration_and_compiles_are_logged_once(caplog):
    ocp = _fresh_ocp()
    solver = kdto.InteriorPoint(verbose=True)
    caplog.set_level(logging.INFO, logger="kdto")
    sol = kdto.solve(ocp, num_segments=4, solver=solver)
    assert int(sol.status) == RESULTS.converged
    lines = [r.getMessage() for r in caplog.records if r.name == "kdto"]
    its = [m for m in lines if m.startswith("kdto ipm")]
    # One line per Newton step, and one for the final convergence test (step 0).
    assert len(its) == int(sol.iterations.outer) + 1
    for k, m in enumerate(its):
        fields = m.split()
        assert int(fields[2]) == k
        for key in ("viol", "opt", "barrier", "step"):
            assert np.isfinite(float(fields[fields.index(key) + 1]))
    compiles = [m for m in lines if m.startswith("compiling the solver (first call for this shape")]
    assert len(compiles) == 1 and " s (trace " in compiles[0]

    # Same shapes again: no compile, the same iteration lines.
    caplog.clear()
    kdto.solve(ocp, num_segments=4, solver=solver)
    lines = [r.getMessage() for r in caplog.records if r.name == "kdto"]
    assert not [m for m in lines if m.startswith("compiling")]
    assert [m for m in lines if m.startswith("kdto ipm")] == its


def test_compile_log_only_when_something_compiles_and_info_is_on(caplog):
    """`_compile_log` (around every `solve` / `solve_batch` call) on a tiny jitted function:
    a compile is logged at INFO, a cached call is not, and with INFO off nothing is watched."""
    import jax

    from kdto._solve import _compile_log

    f = jax.jit(lambda a: jnp.sin(a) * 3.0 + 1.0)
    a3, a4 = jnp.ones(3), jnp.ones(4)
    caplog.set_level(logging.WARNING, logger="kdto")
    with _compile_log("tiny", _Setup(kdto.InteriorPoint())) as c:
        f(a3)
    assert not c.on and not caplog.records
    caplog.set_level(logging.INFO, logger="kdto")
    with _compile_log("tiny", _Setup(kdto.InteriorPoint())):
        f(a4)
    with _compile_log("tiny", _Setup(kdto.InteriorPoint())):
        f(a4)
    msgs = [r.getMessage() for r in caplog.records if r.name == "kdto"]
    assert len(msgs) == 1 and msgs[0].startswith(
        "compiling the solver (first call for this shape; tiny)"
    )
