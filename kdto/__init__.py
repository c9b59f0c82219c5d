"""kdto: a JAX-native, differentiable trajectory optimizer.

Its flagship client plans how a free-floating dual-arm space robot brings a grasped, tumbling
target to rest with the least disturbance to its base (Yan, Yuan, Xu, Hu, Liang).
"""

from . import models, robot, rotations, target
from .robot import RobotModel
from .target import TargetParams

__version__ = "0.1.0"
