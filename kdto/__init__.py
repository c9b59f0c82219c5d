"""kdto: a JAX-native, differentiable trajectory optimizer (the generic library).

- Problems: `OCP` (dynamics, costs, constraints, bounds; `ocp.py`), solved by direct
  collocation (`method="hermite_simpson"` or `"trapezoidal"`).
- Solving: `solve`, `solve_batch` (vmap, or sharded / chunked / resumable over devices),
  `solve_stream` (a stream of problems through fixed batch slots), `solve_refined` (mesh
  refinement); `Guess`, `Solution` (`Solution.save` / `load`), `RESULTS`.
- Solvers (`kdto.solvers`, one protocol: `init / step / terminate / postprocess`):
  `InteriorPoint` (the default), `AugmentedLagrangian` with an `LBFGS` or `BarrierNewton`
  inner solver; linear solvers `BlockCholesky`, `CyclicReduction`.
- Gradients through the optimum (`jax.grad` of anything computed from a `Solution`), by the
  implicit function theorem; `evaluate_continuous` re-checks a solution between the nodes.
- `setup()`, `watchdog()`: float64, the compilation cache, a stalled process exits loudly.

The detumbling client (the space robot, the paper's problem, the planner, the CLI and the MJX
cross-check) is `kdto.detumble`; `import kdto` loads none of it, and no MuJoCo.
"""

from kdto.config import avoid_cpu_pool_deadlock as _avoid_cpu_pool_deadlock

# Before anything can start JAX's CPU backend: its thread pools are sized once (kdto/config.py).
_avoid_cpu_pool_deadlock()

from kdto import config
from kdto._continuous import ContinuousEvaluation, evaluate_continuous
from kdto._serialize import load_solution as load
from kdto._solution import RESULTS, Solution, SolverOptions
from kdto._solve import Guess, solve, solve_batch, solve_refined
from kdto._watchdog import watchdog
from kdto.batching.stream import solve_stream
from kdto.config import setup
from kdto.ocp import OCP

__version__ = "0.1.0"
