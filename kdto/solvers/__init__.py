"""The NLP solvers of `kdto.solve`, one protocol (`kdto.solvers.base.AbstractSolver`:
`init / step / terminate / postprocess`, run by `kdto.solvers.driver`).

- `InteriorPoint` (the default): primal-dual, IPOPT's filter line search, one Newton step on
  the barrier KKT conditions per iteration.
- `AugmentedLagrangian(inner=LBFGS())` (the design card's solver),
  `AugmentedLagrangian(inner=LBFGSB())` or `AugmentedLagrangian(inner=BarrierNewton())`: PHR
  outer loop, the subproblem by L-BFGS (bounds in the merit), by bound-constrained L-BFGS-B or
  by structured barrier Newton.
- Linear solvers for the stage-structured Newton systems: `BlockCholesky` (default),
  `CyclicReduction` (`init` factors, `compute` solves); `Riccati`, the interior point's
  stage-wise factorization of the augmented KKT system with the defects exact.
"""

from kdto.solvers.auglag import AugmentedLagrangian
from kdto.solvers.base import AbstractNLP, AbstractSolver, FlatNLP, KKTMultipliers, SolverResult
from kdto.solvers.interior_point import InteriorPoint
from kdto.solvers.lbfgs import LBFGS
from kdto.solvers.lbfgsb import LBFGSB
from kdto.solvers.linear import AbstractLinearSolver, BlockCholesky, CyclicReduction
from kdto.solvers.newton import BarrierNewton
from kdto.solvers.riccati import Riccati

#: The solver `kdto.solve` uses when none is given.
DEFAULT_SOLVER = InteriorPoint()
