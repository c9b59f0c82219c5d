"""The detumbling client of kdto: a free-floating dual-arm space robot that has grasped a
tumbling target brings it to rest with the least disturbance to its base (Yan, Yuan, Xu, Hu,
Liang).  It uses the generic library (`kdto`) through its public API only.

- the robot (`models`, the MJCF file read once by the JAX kinematics and by MJX; `robot`,
  `target`, `rotations`);
- the problem of the paper's eq. 31 (`problem`), its analysis (`analysis`), the planner
  (`plan`), the named scenarios (`scenarios`), figures (`plotting`);
- what the planner hands the simulator (`record`: `PlanRecord` and its one JSON reader and
  writer);
- plans for an uncertain target (`robust`: K sampled target models in one OCP, the paper's
  conservative plan, MJX evaluation on fresh samples, gradients of the planned cost);
- the MuJoCo MJX cross-check (`sim`, imported on first use: MJX is heavy to import);
- the pipeline, scenario -> plans -> files (`pipeline`), and the command line on top of it
  (`cli`, the `kdto` command).
"""

import importlib as _importlib

from kdto.detumble import (
    analysis,
    models,
    plan,
    problem,
    record,
    robot,
    robust,
    rotations,
    scenarios,
    target,
)
from kdto.detumble._mjx import quiet_mjx_import as quiet_mjx_import
from kdto.detumble.robot import RobotModel
from kdto.detumble.target import TargetParams


def __getattr__(name):
    # MJX is heavy to import (and prints warp notices), so `kdto.detumble.sim` loads on first use.
    if name == "sim":
        quiet_mjx_import()
        return _importlib.import_module(".sim", __name__)
    raise AttributeError(f"module 'kdto.detumble' has no attribute {name!r}")
