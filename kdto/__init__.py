"""kdto: a JAX-native, differentiable trajectory optimizer.

Its flagship client plans how a free-floating dual-arm space robot brings a grasped, tumbling
target to rest with the least disturbance to its base (Yan, Yuan, Xu, Hu, Liang).
"""

from . import models, robot, rotations, target
from ._solution import RESULTS, Solution, SolverOptions
from ._solve import Guess, solve, solve_batch, solve_refined
from .ocp import OCP
from .robot import RobotModel
from .target import TargetParams

__version__ = "0.1.0"
