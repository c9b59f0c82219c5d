r"""A catalogue of optimal-control problems with closed-form optima (optimistix's `helpers.py`
for OCPs), shared by the tests of the generic layer.

Every `OCP` is built once, here, at import: `kdto.solve` compiles per OCP *structure* (its
callables' identity and its static fields), so module-level objects let every test that poses
the same problem reuse one compiled solver.

Problems (state $x$, control $u$, final time $T$):

- `BLOCK`: double integrator $\ddot x = u$, $x: 0 \to 1$ at rest in $T = 1$,
  $\min\int u^2$.  $u = 6 - 12t$, $x = 3t^2 - 2t^3$, $J^* = 12$.  The states are cubic and the
  control linear, so Hermite-Simpson represents the optimum exactly.
- `MIN_TIME`: $\ddot x = u$, $|u| \le 1$, $(0, 0) \to (1, 0)$, $\min T$.  Bang-bang,
  $u = +1$ on $[0, 1)$ and $-1$ on $(1, 2]$, $T^* = 2$.
- `BLOCK_PATH`: `BLOCK` with the path constraint $v \le 1.2$ (the free optimum peaks at 1.5).
  Accelerate with $u = 38.4(1/4 - t)$ on $[0, 1/4]$, coast at $v = 1.2$ on $[1/4, 3/4]$,
  decelerate symmetrically: $J^* = 2\int_0^{1/4}(38.4(1/4 - t))^2 dt = 15.36$.  (On an
  unconstrained arc $u$ is linear; continuity of $u$ at the junction, $u(t_1) = 0$, and
  $v(t_1) = V = 1.2$, $x(1) = 1$ give $t_1 = 3(V - 1)/(2V) = 1/4$.)
  The multipliers' total: $J^*(V) = 16V^3/(9(V - 1))$ for a limit $V$, so
  $dJ^*/dV = -38.4$ at $V = 1.2$; relaxing $g \le 0$ to $g \le \epsilon$ raises $V$ by
  $\epsilon$, hence $\sum_j \nu_j \approx 38.4$.
- `LQ`: $\dot x = u$, $x(0) = 1$, $x(1)$ free, $\min\int(x^2 + u^2)$.  Euler-Lagrange:
  $\ddot x = x$ with $\dot x(1) = 0$, so $x = \cosh(1 - t)/\cosh 1$,
  $u = -x\tanh(1 - t)$ and $J^* = [x\dot x]_0^1 = \tanh 1$.  Not polynomial: the
  discretization error is visible and has the method's order.
- `BLOCK_P`: `BLOCK` with the target position `p["xf"]` (callable `xT`) and the control bound
  `p["umax"]` (callable `control_bounds`).  While $6|x_f| \le u_{max}$ the bound is inactive and
  $J^* = 12 x_f^2$; a bang-bang move covers at most $u_{max}/4$ in $T = 1$, so
  $|x_f| > u_{max}/4$ is infeasible.
- `CIRCLE` (a path equality): $\dot r = v$ in the plane, from (1, 0) to (0, 1) in $T = 1$,
  $\min\int |v|^2$ subject to $r \cdot v = 0$ (the velocity stays tangent, so $|r| = 1$):
  constant angular speed $\pi/2$ on the unit circle, $J^* = \pi^2/4$.
- `LQ_X0` (bounds on the initial state): `LQ` with $x(0)$ free in $[1, 2]$: the cost
  $\tanh(1)\,x_0^2$ grows with $x_0$, so $x_0^* = 1$ (the bound, active) and $J^* = \tanh 1$.
- `BLOCK_XT` (bounds on the final state): the block move with the final position free in
  $[1, 2]$ (at rest): $J = 12 x_f^2$ is least at the bound, $x_f^* = 1$, $J^* = 12$.
- `BALL` (a boundary inequality): a planar double integrator (position $r$, velocity $v$,
  $\dot v = u$) from rest at the origin, at rest at $T = 1$ inside the ball
  $|r(T) - c| \le \rho$, $c = (3, 4)$, $\rho = 3$, $\min\int|u|^2$.  It lands on the ball's
  nearest point, $r(T) = c(1 - \rho/|c|) = (1.2, 1.6)$, a rest-to-rest move of length
  $d = |c| - \rho = 2$ along one line: $J^* = 12 d^2 = 48$.
- `MASS` (a decision parameter): the block move with a mass $m \in [0.5, 2]$ to choose,
  $\ddot x = u/m$, $\min\int u^2 + w/m$ (a lighter block costs more to build): the move
  costs $12m^2$, so $J(m) = 12m^2 + w/m$, $m^* = (w/24)^{1/3}$ and, at $w = 24$, $m^* = 1$,
  $J^* = 36$; by the envelope theorem $dJ^*/dw = 1/m^*$.
- `FREE_T0` (a free initial time): $\dot x = u$ from $x(t_0) = 0$ to $x(t_f) = 1$ with both
  times free ($t_0 \in [0, 0.9]$, $t_f \in [1, 3]$), $\min\int_{t_0}^{t_f} u^2 + (t - 1)^2 dt$.
  With $D = t_f - t_0$: $J = 1/D + ((t_f - 1)^3 - (t_0 - 1)^3)/3$; stationarity gives
  $t_f - 1 = 1 - t_0 = 1/D$, so $t_0^* = 1 - 1/\sqrt2$, $t_f^* = 1 + 1/\sqrt2$ and
  $J^* = 1/\sqrt2 + 2(1/\sqrt2)^3/3 = (4/3)/\sqrt 2$.  Both time-bound rows are inactive;
  `FREE_T0_FIXED` fixes $t_f = 2$: $(2 - t_0)(1 - t_0) = 1$, $t_0^* = (3 - \sqrt5)/2$,
  $J^* = 1/\varphi + (1 + \varphi^{-3})/3$ with $\varphi$ the golden ratio.
- `PULSE`: $\dot x = u + b(t)$ with $b$ a narrow unit-area Gaussian at $t = 1/2$, $x(0) =
  x(1) = 0$, $\min\int u^2$: $u \equiv -\int b = -1$, $J^* = 1$; the state has a sharp step, a
  localized feature for mesh refinement.
"""

import math

import jax.numpy as jnp
import numpy as np

import kdto
from kdto import OCP

#: The solvers of `kdto.solve` with their default options, by a readable name (test ids):
#: the interior point (the default, IPOPT's monotone barrier; with IPOPT's adaptive barrier;
#: and with the augmented KKT system's stage-wise factorization, `Riccati()`) and the
#: augmented Lagrangian with each inner solver.
SOLVERS = {
    "ipm": kdto.InteriorPoint(),
    "ipm-adaptive": kdto.InteriorPoint(barrier_update="adaptive"),
    "ipm-riccati": kdto.InteriorPoint(linear_solver=kdto.Riccati(refinement_steps=1)),
    "al-newton": kdto.AugmentedLagrangian(inner=kdto.BarrierNewton()),
    "al-lbfgs": kdto.AugmentedLagrangian(inner=kdto.LBFGS()),
    "al-lbfgsb": kdto.AugmentedLagrangian(inner=kdto.LBFGSB()),
}


def double_integrator(t, x, u, p):
    return jnp.stack([x[1], u[0]])


def effort(t, x, u, p):
    return u[0] ** 2


def final_time(T, x0, xT, p):
    return T


def speed_limit(t, x, u, p):
    return x[1] - 1.2


def integrator(t, x, u, p):
    return u


def lq_cost(t, x, u, p):
    return x[0] ** 2 + u[0] ** 2


def block(**overrides):
    """The block move with some fields replaced (for tests of one field at a time)."""
    kw = dict(
        dynamics=double_integrator,
        running_cost=effort,
        x0=[0.0, 0.0],
        xT=[1.0, 0.0],
        time_bounds=(1.0, 1.0),
        num_controls=1,
    )
    kw.update(overrides)
    return OCP(**kw)


BLOCK = block()
BLOCK_COST = 12.0


def block_u(t):
    return 6.0 - 12.0 * t


def block_x(t):
    return np.stack([3 * t**2 - 2 * t**3, 6 * t - 6 * t**2], axis=-1)


MIN_TIME = OCP(
    dynamics=double_integrator,
    terminal_cost=final_time,
    x0=[0.0, 0.0],
    xT=[1.0, 0.0],
    control_bounds=(-1.0, 1.0),
    time_bounds=(0.5, 10.0),
)
MIN_TIME_T = 2.0

BLOCK_PATH = OCP(
    dynamics=double_integrator,
    running_cost=effort,
    path_constraints=speed_limit,
    x0=[0.0, 0.0],
    xT=[1.0, 0.0],
    time_bounds=(1.0, 1.0),
    num_controls=1,
)
BLOCK_PATH_COST = 15.36

LQ = OCP(
    dynamics=integrator,
    running_cost=lq_cost,
    x0=[1.0],
    xT=None,
    time_bounds=(1.0, 1.0),
    num_controls=1,
)
LQ_COST = math.tanh(1.0)


def lq_x(t):
    return np.cosh(1.0 - t) / np.cosh(1.0)


def _block_p_target(p):
    return jnp.stack([p["xf"], jnp.zeros_like(p["xf"])])


def _block_p_bounds(p):
    return (-p["umax"], p["umax"])


BLOCK_P = OCP(
    dynamics=double_integrator,
    running_cost=effort,
    x0=[0.0, 0.0],
    xT=_block_p_target,
    control_bounds=_block_p_bounds,
    time_bounds=(1.0, 1.0),
    num_controls=1,
)


def tangent(t, x, u, p):
    return jnp.atleast_1d(x[0] * u[0] + x[1] * u[1])


def speed_squared(t, x, u, p):
    return u[0] ** 2 + u[1] ** 2


CIRCLE = OCP(
    dynamics=integrator,
    running_cost=speed_squared,
    path_equalities=tangent,
    x0=[1.0, 0.0],
    xT=[0.0, 1.0],
    time_bounds=(1.0, 1.0),
    num_controls=2,
)
CIRCLE_COST = math.pi**2 / 4

LQ_X0 = OCP(
    dynamics=integrator,
    running_cost=lq_cost,
    x0=None,
    x0_bounds=([1.0], [2.0]),
    xT=None,
    time_bounds=(1.0, 1.0),
    num_controls=1,
)

BLOCK_XT = block(xT=[math.nan, 0.0], xT_bounds=([1.0, math.nan], [2.0, math.nan]))


BALL_CENTER = (3.0, 4.0)
BALL_RADIUS = 3.0
BALL_COST = 12.0 * (5.0 - BALL_RADIUS) ** 2
BALL_END = (1.2, 1.6)


def planar_double_integrator(t, x, u, p):
    return jnp.concatenate([x[2:], u])


def inside_ball(T, x0, xT, p):
    c = jnp.asarray(BALL_CENTER, xT.dtype)
    return jnp.atleast_1d(jnp.sum((xT[:2] - c) ** 2) - BALL_RADIUS**2)


BALL = OCP(
    dynamics=planar_double_integrator,
    running_cost=speed_squared,
    boundary_inequalities=inside_ball,
    x0=[0.0, 0.0, 0.0, 0.0],
    xT=[math.nan, math.nan, 0.0, 0.0],
    time_bounds=(1.0, 1.0),
    num_controls=2,
)


def massive_double_integrator(t, x, u, p):
    return jnp.stack([x[1], u[0] / p["mass"]])


def build_cost(T, x0, xT, p):
    return p["w"] / p["mass"]


def mass_block(**overrides):
    """The block move with a mass `p["mass"]` in its dynamics and a build cost `w / mass`."""
    return block(dynamics=massive_double_integrator, terminal_cost=build_cost, **overrides)


MASS = mass_block(decision_parameters={"mass": (0.5, 2.0, 1.5)})
MASS_COST = 36.0


def time_penalized_effort(t, x, u, p):
    return u[0] ** 2 + (t - 1.0) ** 2


def free_start(time_bounds, t0_bounds):
    """x' = u from x(t0) = 0 to x(tf) = 1 at least u^2 + (t - 1)^2, t0 free in `t0_bounds`."""
    return OCP(
        dynamics=integrator,
        running_cost=time_penalized_effort,
        x0=[0.0],
        xT=[1.0],
        time_bounds=time_bounds,
        t0_bounds=t0_bounds,
        num_controls=1,
    )


FREE_T0 = free_start((1.0, 3.0), (0.0, 0.9))
FREE_T0_START = 1.0 - 2**-0.5
FREE_T0_COST = (4.0 / 3.0) * 2**-0.5
FREE_T0_FIXED = free_start((2.0, 2.0), (0.0, 1.8))
_GOLDEN = (1.0 + 5**0.5) / 2
FREE_T0_FIXED_START = (3.0 - 5**0.5) / 2
FREE_T0_FIXED_COST = 1.0 / _GOLDEN + (1.0 + _GOLDEN**-3) / 3.0


_BUMP_WIDTH = 0.05


def bump_forcing(t):
    """A unit-area Gaussian pulse at t = 1/2 (area erf(10) = 1 to machine precision)."""
    return jnp.exp(-(((t - 0.5) / _BUMP_WIDTH) ** 2)) / (_BUMP_WIDTH * math.sqrt(math.pi))


def pulse_dynamics(t, x, u, p):
    return u + bump_forcing(t)


PULSE = OCP(
    dynamics=pulse_dynamics,
    running_cost=effort,
    x0=[0.0],
    xT=[0.0],
    time_bounds=(1.0, 1.0),
    num_controls=1,
)
PULSE_COST = 1.0


#: Every problem above at a feasible parameter value, with its known optimal cost and a mesh
#: small enough to compile quickly and fine enough for `CATALOGUE_RTOL`: name -> (ocp, p,
#: num_segments, optimal cost).  (`MIN_TIME`'s cost is its final time.)  Used by
#: tests/test_defaults.py and benchmarks/catalogue_iterations.py.
CATALOGUE = {
    "block": (BLOCK, None, 8, BLOCK_COST),
    "min_time": (MIN_TIME, None, 8, MIN_TIME_T),
    "block_path": (BLOCK_PATH, None, 8, BLOCK_PATH_COST),
    "lq": (LQ, None, 8, LQ_COST),
    "block_p": (BLOCK_P, {"xf": 0.5, "umax": 10.0}, 8, 12.0 * 0.5**2),
    "pulse": (PULSE, None, 20, PULSE_COST),
    "circle": (CIRCLE, None, 8, CIRCLE_COST),
    "lq_x0": (LQ_X0, None, 8, LQ_COST),
    "block_xT": (BLOCK_XT, None, 8, BLOCK_COST),
    "ball": (BALL, None, 8, BALL_COST),
    "mass": (MASS, {"w": 24.0}, 8, MASS_COST),
    "free_t0": (FREE_T0, None, 8, FREE_T0_COST),
}
#: The relative cost error every catalogue solve must reach at its coarse mesh (the
#: discretization error of `BLOCK_PATH`'s junctions and of `PULSE`'s narrow pulse dominates).
CATALOGUE_RTOL = 1e-2
