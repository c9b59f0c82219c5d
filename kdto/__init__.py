"""kdto: a JAX-native, differentiable trajectory optimizer (the generic library).

- Problems: `OCP` (dynamics, costs, constraints, bounds; `ocp.py`), solved by direct
  collocation (`method="hermite_simpson"` or `"trapezoidal"`).
- Solving: `solve`, `solve_batch` (vmap, or sharded / chunked / resumable over devices),
  `solve_stream` (a stream of problems through fixed batch slots; both take `fallbacks` for
  the members that fail, `Restart` among them), `solve_refined` (mesh refinement); `Guess`, `Solution` (`Solution.save` /
  `load`), `RESULTS`.
- Solvers (`kdto.solvers`, one protocol: `init / step / terminate / postprocess`):
  `InteriorPoint` (the default), `AugmentedLagrangian` with an `LBFGS`, `LBFGSB` or
  `BarrierNewton` inner solver; linear solvers `BlockCholesky`, `CyclicReduction`, `Riccati`.
- Gradients through the optimum (`jax.grad` of anything computed from a `Solution`), by the
  implicit function theorem; `evaluate_continuous` re-checks a solution between the nodes.
- `setup()`, `watchdog()` / `beat()`: float64, the compilation cache, a stalled process exits
  loudly; `io`: atomic files; `provenance()`: what wrote a result; `compile_ahead`: compile a
  jitted function on another thread while the main one works.

The detumbling client (the space robot, the paper's problem, the planner, the CLI and the MJX
cross-check) is `kdto.detumble`; `import kdto` loads none of it, and no MuJoCo.
"""

from kdto.config import avoid_cpu_pool_deadlock as _avoid_cpu_pool_deadlock

# Before anything can start JAX's CPU backend: its thread pools are sized once (kdto/config.py).
_avoid_cpu_pool_deadlock()

from kdto import config, io
from kdto._ahead import compile_ahead
from kdto._continuous import ContinuousEvaluation, evaluate_continuous
from kdto._serialize import provenance
from kdto._solution import RESULTS, Multipliers, Solution
from kdto._solution import load_solution as load
from kdto._solve import Guess, solution_shape, solve, solve_refined
from kdto._version import __version__
from kdto._watchdog import Watchdog, beat, watchdog
from kdto.batching.batch import solve_batch
from kdto.batching.fallbacks import Restart
from kdto.batching.stream import solve_stream
from kdto.config import setup
from kdto.multiphase import MultiPhaseOCP, MultiPhaseSolution
from kdto.ocp import OCP
from kdto.solvers import (
    LBFGS,
    LBFGSB,
    AbstractSolver,
    AugmentedLagrangian,
    BarrierNewton,
    BlockCholesky,
    CyclicReduction,
    InteriorPoint,
    Riccati,
)


def __getattr__(name):
    # The options bag of kdto <= 0.1's first API: say where its fields went.
    if name == "SolverOptions":
        raise AttributeError(
            "kdto.SolverOptions was replaced by solver objects that carry their own options: "
            "kdto.solve(ocp, p, solver=kdto.InteriorPoint(max_steps=...)) (or "
            "kdto.AugmentedLagrangian(inner=kdto.LBFGS() | kdto.BarrierNewton())); dtype, "
            "state_scale, control_scale are keywords of kdto.solve, batch= of kdto.solve_batch"
        )
    raise AttributeError(f"module 'kdto' has no attribute {name!r}")
