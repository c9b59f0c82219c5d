"""Every solver crossed with every catalogue problem (the optimistix way: pytest parametrize
over solvers and problems), each against the problem's closed-form optimum.

The default solver's row runs in `make test` (tests/test_defaults.py); the full cross compiles
one solver per pair (48 pairs: four solvers, twelve problems) and is marked slow.  Where a
solver is known not to reach its convergence test on a problem, the pair is a strict xfail: it
fails loudly the day it starts to converge (benchmarks/catalogue_iterations.py prints the same
table)."""

import pytest
from problems import CATALOGUE, CATALOGUE_RTOL, SOLVERS

import kdto
from kdto import RESULTS

#: (solver, problem) pairs that stop short of convergence today (benchmarks/RESULTS.md, the
#: catalogue table): the augmented Lagrangian with L-BFGS (the bounds in its merit) on the
#: minimum-time and bounded-end problems, and with barrier Newton on the bounded final state.
#: (L-BFGS on the path-constrained block move converges now, at its 40th and last outer
#: iteration: its strict xfail passed on 2026-12-25, also at `c126dc0`, before that day's
#: solver changes, so it left the list; the change that made it converge was not traced.)  With L-BFGS-B (`al-lbfgsb`, the bounds kept by the inner solver) it
#: converges on all twelve.
KNOWN = {
    ("al-lbfgs", "min_time"): "AL + L-BFGS stops at its outer limit (max_iterations)",
    ("al-lbfgs", "lq_x0"): "AL + L-BFGS stalls at an active initial-state bound",
    ("al-lbfgs", "block_xT"): "AL + L-BFGS stalls at an active final-state bound",
    ("al-newton", "block_xT"): "AL + barrier Newton reaches the optimum, not its test",
}

CASES = [
    pytest.param(
        s, name,
        marks=[pytest.mark.xfail(strict=True, reason=KNOWN[(s, name)])] if (s, name) in KNOWN else [],
        id=f"{s}-{name}",
    )
    for s in SOLVERS
    for name in CATALOGUE
]  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("solver_name, problem", CASES)
def test_every_solver_on_every_catalogue_problem(solver_name, problem):
    ocp, p, segments, optimum = CATALOGUE[problem]
    sol = kdto.solve(ocp, p, num_segments=segments, solver=SOLVERS[solver_name])
    value = float(sol.T) if problem == "min_time" else float(sol.cost)
    assert abs(value - optimum) <= CATALOGUE_RTOL * abs(optimum)
    assert int(sol.status) == RESULTS.converged, sol.message()
