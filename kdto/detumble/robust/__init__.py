"""Detumbling plans for an uncertain target (issue 23), beyond the paper.

The paper plans for a target whose mass and inertia are exactly known (Sec. 4.1 replays the
nominal plan on heavier targets, Table 4 / Fig. 9, and suggests planning for the largest
values).  Here:

- `samples`: the target-model distribution (`Uncertainty`: mass, principal moments, principal
  axes, i.e. products of inertia, and centre-of-mass offset), seeded `sample_targets`, the
  paper's `conservative_target`;
- `problem`: one trajectory for K models (`robust_ocp`, `plan_robust`: the expected eq.-31
  cost and every sample's wrench limits, `jax.vmap` over the samples inside the OCP's
  functions), and `cost_sensitivity`, the gradient of the planned cost with respect to the
  target's mass properties through the optimum;
- `evaluate`: execution of plans in MJX (batched) on true targets they were not planned for,
  and the distribution of residual velocity, base attitude disturbance and joint torque;
- `study`: nominal vs conservative vs robust, the work behind `kdto robust` and
  `benchmarks/robust.py`;
- `replan`: receding-horizon replanning (`replan.replan`, exported as `receding_horizon`:
  execute in MJX on the true target, measure the target's state every `dt_replan` s, re-solve
  from it with the remaining time free, warm-started from the previous plan shifted onto the
  same mesh, `shift`), and `replan.compare` (exported as `compare_replanning`), open loop vs
  replanned, the work behind `kdto robust --replan DT` and `benchmarks/replan.py`;
- `sensitivity`: the residual velocity that a plan's wrenches leave on a rigid target of other
  mass properties (`rigid_residual`, an open-loop proxy of the MJX residual) and its gradient
  with respect to mass, inertia and centre of mass (`residual_sensitivity`: which parameter
  the plan is most sensitive to, checked against central finite differences).
"""

from kdto.detumble.robust.problem import RobustParams as RobustParams
from kdto.detumble.robust.problem import RobustPlan as RobustPlan
from kdto.detumble.robust.problem import cost_sensitivity as cost_sensitivity
from kdto.detumble.robust.problem import plan_robust as plan_robust
from kdto.detumble.robust.problem import robust_ocp as robust_ocp
from kdto.detumble.robust.problem import robust_params as robust_params
from kdto.detumble.robust.problem import sample_costs as sample_costs
from kdto.detumble.robust.problem import sample_wrenches as sample_wrenches
from kdto.detumble.robust.replan import ReplanResult as ReplanResult
from kdto.detumble.robust.replan import compare as compare_replanning
from kdto.detumble.robust.replan import replan as receding_horizon
from kdto.detumble.robust.replan import shift as shift
from kdto.detumble.robust.samples import TargetSamples as TargetSamples
from kdto.detumble.robust.samples import Uncertainty as Uncertainty
from kdto.detumble.robust.samples import conservative_target as conservative_target
from kdto.detumble.robust.samples import nominal_samples as nominal_samples
from kdto.detumble.robust.samples import sample_targets as sample_targets
from kdto.detumble.robust.sensitivity import PARAMETERS as SENSITIVITY_PARAMETERS
from kdto.detumble.robust.sensitivity import Sensitivity as Sensitivity
from kdto.detumble.robust.sensitivity import residual_sensitivity as residual_sensitivity
from kdto.detumble.robust.sensitivity import rigid_residual as rigid_residual
