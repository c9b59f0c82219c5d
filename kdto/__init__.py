"""kdto: a JAX-native, differentiable trajectory optimizer.

Its flagship client plans how a free-floating dual-arm space robot brings a grasped, tumbling
target to rest with the least disturbance to its base (Yan, Yuan, Xu, Hu, Liang).

The public surface:

- the generic optimal-control layer: `OCP`, `solve`, `solve_batch`, `solve_stream`,
  `solve_refined`, `Guess`, `Solution` (`Solution.save` / `load`), `SolverOptions`, `RESULTS`,
  `evaluate_continuous`;
- the space robot: `models` (MJCF loader), `rotations`, `target`, `robot`;
- the detumbling client: `detumble` (the OCP of eq. 31), `analysis`, `plan`, `scenarios`;
- `setup()` (float64, the persistent compilation cache and XLA:CPU thread pools that cannot
  wedge, for notebooks and scripts); `watchdog()` (a stalled process exits loudly with stacks);
- `distributed` (sharding a batch over devices) and `simulate` (MuJoCo MJX cross-check, imported
  on first use).
"""

import importlib as _importlib

from .config import avoid_cpu_pool_deadlock as _avoid_cpu_pool_deadlock

# Before anything can start JAX's CPU backend: its thread pools are sized once (kdto/config.py).
_avoid_cpu_pool_deadlock()

from . import (
    analysis,
    config,
    detumble,
    distributed,
    models,
    plan,
    robot,
    rotations,
    scenarios,
    target,
)
from ._continuous import ContinuousEvaluation, evaluate_continuous
from ._serialize import load_solution as load
from ._solution import RESULTS, Solution, SolverOptions
from ._solve import Guess, solve, solve_batch, solve_refined
from ._stream import solve_stream
from ._watchdog import watchdog
from .config import setup
from .ocp import OCP
from .robot import RobotModel
from .target import TargetParams

__version__ = "0.1.0"


def __getattr__(name):
    # MJX is heavy to import (and prints warp notices), so `kdto.simulate` loads on first use.
    if name == "simulate":
        from .cli import quiet_mjx_import

        quiet_mjx_import()
        return _importlib.import_module(".simulate", __name__)
    raise AttributeError(f"module 'kdto' has no attribute {name!r}")
