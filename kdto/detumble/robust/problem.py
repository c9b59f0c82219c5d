r"""One detumbling trajectory for K target models: the robust OCP, its planner, its gradients.

**The decision is the trajectory.**  As in the paper, only the target's motion is optimized;
the OCP's state $s$ and control $u$ are those of `kdto.detumble.problem` (Euler or quaternion
state, optionally the joints), and $u$ is the arms' wrench that moves the *nominal* model
along $s$ (eq. 22).  A sampled model $k$ (`TargetSamples`: mass $m_k$, inertia $I_k$ about its
own centre of mass, centre of mass $c_k$ from the nominal one) needs another wrench to follow
the same $s$.  With the reference motion $(a, \omega, \dot\omega)$ of the nominal centre of
mass $P$ (from eq. 22 with $u$), $c = R\,{}^tc_k$ and ${}^0I = R\,{}^tI R^T$, Newton-Euler
about $P$ gives the sample's wrench $W_k = (f_k, \tau_k)$:

$$f_k = m_k\big(a + \dot\omega\times c + \omega\times(\omega\times c)\big), \qquad
\tau_k = {}^0I_k\dot\omega + \omega\times{}^0I_k\omega + c\times f_k,$$

and the nominal's is $W_0 = G u$.  The arms' wrench of sample k is the minimum-norm
correction (no squeeze, as `kdto.detumble.problem` resolves it)

$$F_k = u + G^T(GG^T)^{-1}\Delta_k, \qquad \Delta_k = W_k - W_0,$$

with $\Delta_k$ written as differences of the model terms ($(m_k - m_0)a$, $({}^0I_k -
{}^0I_0)\dot\omega$, ...), so that it is exactly 0 for the nominal model: K = 1 with the nominal
sample is the nominal problem, bit for bit in the cost.

**Objective**: the expected eq.-31 cost over the samples,

$$J = w_1 T + \frac1K\sum_k\int_0^T F_{dis}(F_k)^T W F_{dis}(F_k) w_2
 + (w_F + \rho)|F_k|^2 + w_3 M_{J_g}\,dt,$$

$F_{dis}(F_k)$ eq. 20 from the arm wrenches at the (fixed) grasp points.  The singularity term
does not depend on the model (the joints follow the trajectory).  Evaluated by `jax.vmap` over
the samples inside the running cost.

**Constraints for every sample**: the wrench limits of eq. 28 on each $F_k$ (path
inequalities, `vmap` over the samples; the nominal sample's are the control bounds), plus the
nominal problem's boxes, reach and boundary states.  The detumbling constraint holds for every
sample by construction: each model driven by its own $F_k$ follows $s$ and so ends at
$s_{fin}$; what can fail for a sample is its wrench limit, and that is imposed.

CVaR / worst-case objectives need one integral state per sample (an epigraph); not built.
"""

from __future__ import annotations

import functools
import logging
import math
import time
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import kdto
from kdto.detumble import analysis as an
from kdto.detumble import plan as pl
from kdto.detumble import problem as dt
from kdto.detumble import target as tgt
from kdto.detumble.robust.samples import TargetSamples, check_samples, nominal_samples

__all__ = [
    "RobustParams",
    "RobustPlan",
    "robust_params",
    "robust_ocp",
    "sample_wrenches",
    "sample_costs",
    "plan_robust",
    "cost_sensitivity",
]

log = logging.getLogger(__name__)


class RobustParams(eqx.Module):
    """Traced parameters of the robust OCP: the nominal `DetumbleParams` (bounds, weights,
    boundary states, the nominal target that drives the dynamics) and the K `TargetSamples`."""

    nominal: dt.DetumbleParams
    samples: TargetSamples


def robust_params(nominal: dt.DetumbleParams, samples: TargetSamples | None = None):
    """`RobustParams`, checked (`ValueError` naming the field); `samples=None`: the nominal
    model alone (K = 1)."""
    pl.validate_params(nominal)
    samples = samples if samples is not None else nominal_samples(nominal.robot.target)
    check_samples(samples)
    dtype = nominal.robot.target.mass.dtype
    samples = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), samples)
    return RobustParams(nominal, samples)


def _motion(config, p: dt.DetumbleParams, x, u):
    """(pos, R, omega, a, alpha) of the nominal centre of mass under u (eq. 22)."""
    pos, R, _, omega, a, alpha = an.target_motion(config, p, x, u)
    return pos, R, omega, a, alpha


def _delta(t0: tgt.TargetParams, s: TargetSamples, R, omega, a, alpha):
    """$\\Delta_k = W_k - W_0$ of the module docstring for one sample (exactly 0 for s = t0)."""
    c = R @ s.com
    dI = R @ (s.inertia - t0.inertia) @ R.T
    f = (s.mass - t0.mass) * a + s.mass * (
        jnp.cross(alpha, c) + jnp.cross(omega, jnp.cross(omega, c))
    )
    f_k = s.mass * a + s.mass * (jnp.cross(alpha, c) + jnp.cross(omega, jnp.cross(omega, c)))
    tau = dI @ alpha + jnp.cross(omega, dI @ omega) + jnp.cross(c, f_k)
    return jnp.concatenate([f, tau])


def sample_wrenches(config: dt.DetumbleConfig, rp: RobustParams, x, u):
    """(K, 12): the arm wrenches $F_k$ that move each sample along the trajectory at (x, u)."""
    p = rp.nominal
    t0 = p.robot.target
    pos, R, omega, a, alpha = _motion(config, p, x, u)
    G = tgt.grasp_matrices(t0, R)
    GGt = G @ G.T

    def one(s):
        d = _delta(t0, s, R, omega, a, alpha)
        return u + G.T @ jnp.linalg.solve(GGt, d)

    return jax.vmap(one)(rp.samples)


def _sample_integrands(config, rp: RobustParams, x, u):
    """(K,) running integrands of eq. 31 per sample (weights included, regularization too)."""
    p = rp.nominal
    pos, R, _, _, q = dt.split_state(config, x)
    Fk = sample_wrenches(config, rp, x, u)

    def one(F):
        Fd = tgt.disturbance_wrench(pos, tgt.total_wrench(p.robot.target, R, F))
        dis = p.wf * jnp.dot(Fd[:3], Fd[:3]) + p.wt * jnp.dot(Fd[3:], Fd[3:])
        return p.w2 * dis + (p.w_force + p.rho) * jnp.dot(F, F)

    vals = jax.vmap(one)(Fk)
    if config.joints:
        from kdto.detumble import robot as rb

        vals = vals + p.w3 * (-rb.manipulability(p.robot, q) / p.manip_scale)
    return vals


def robust_ocp(config: dt.DetumbleConfig | None = None, nominal_first: bool = True) -> kdto.OCP:
    """The robust OCP of the module docstring for `RobustParams` (memoized per arguments).

    `nominal_first`: the first sample is the nominal model (`sample_targets`'
    `include_nominal`), whose wrench limits are already the control bounds; its limits are then
    not repeated (a duplicated constraint would make the KKT system degenerate)."""
    return _robust_ocp(config or dt.DetumbleConfig(), bool(nominal_first))


@functools.cache
def _robust_ocp(config: dt.DetumbleConfig, nominal_first: bool) -> kdto.OCP:
    base = dt.detumble_ocp(config)
    nom = lambda f: lambda *a: f(*a[:-1], a[-1].nominal)  # noqa: E731

    def running_cost(t, x, u, p: RobustParams):
        return jnp.mean(_sample_integrands(config, p, x, u))

    def path_constraints(t, x, u, p: RobustParams):
        parts = []
        if base.path_constraints is not None:
            parts.append(base.path_constraints(t, x, u, p.nominal))
        Fk = sample_wrenches(config, p, x, u)
        if nominal_first:
            Fk = Fk[1:]
        if Fk.shape[0] > 0:
            q = p.nominal
            hi = jnp.concatenate([q.f_max, q.tau_max, q.f_max, q.tau_max])
            parts.append(jnp.concatenate([Fk - hi, -Fk - hi], axis=1).ravel())
        return jnp.concatenate(parts)

    return kdto.OCP(
        dynamics=nom(base.dynamics),
        running_cost=running_cost,
        terminal_cost=nom(base.terminal_cost),
        x0=lambda p: base.x0(p.nominal),
        xT=lambda p: base.xT(p.nominal),
        xT_fixed=base.xT_fixed,
        state_bounds=lambda p: base.state_bounds(p.nominal),
        control_bounds=lambda p: base.control_bounds(p.nominal),
        path_constraints=path_constraints,
        time_bounds=lambda p: base.time_bounds(p.nominal),
        num_states=base.num_states,
        num_controls=base.num_controls,
    )


def sample_costs(config: dt.DetumbleConfig, rp: RobustParams, sol: kdto.Solution):
    """(K,) the eq.-31 cost (regularization included, as minimized) of each sample along `sol`
    by the collocation quadrature; their mean is the robust objective."""
    w = sol.transcription.quadrature_weights()
    vals = jax.vmap(lambda x, u: _sample_integrands(config, rp, x, u))(sol.x, sol.u)  # (N, K)
    return rp.nominal.w1 * sol.T + sol.T * (w @ vals)


@dataclass
class RobustPlan:
    """A robust plan: `plan` (a `kdto.detumble.plan.Plan` whose analysis and checks are those
    of the nominal model along the robust trajectory, so `plan.record` hands it to the
    simulator), the `samples` it was planned for, each sample's cost, and the feedforward
    wrench handed to the controller (`feedforward`: the sample mean of $F_k$ on the dense
    grid, the single wrench with the least expected squared error over the samples)."""

    plan: pl.Plan
    samples: TargetSamples
    sample_costs: np.ndarray
    expected_cost: float
    nominal_cost: float
    feedforward: np.ndarray
    solve_time_s: float

    def record(self, scenario: str | None = None):
        rec = pl.record(self.plan, scenario)
        return eqx.tree_at(lambda r: r.controls, rec, np.asarray(self.feedforward))


def plan_robust(
    params: dt.DetumbleParams,
    samples: TargetSamples,
    config: dt.DetumbleConfig | None = None,
    *,
    label: str = "robust",
    num_segments: int = 50,
    method: str = "hermite_simpson",
    solver=None,
    guess=None,
    nominal_first: bool = True,
    per_segment: int = 20,
) -> RobustPlan:
    """Solve the robust OCP for `params` (the nominal problem) and `samples`, then analyze it
    on the nominal model (`kdto.detumble.analysis`) and check it like `kdto.detumble.plan`.

    `guess`: a warm start (e.g. the nominal plan's `Solution`; default: the nominal default
    guess).  `nominal_first` as in `robust_ocp` (the default matches `sample_targets`).
    No mesh refinement: a failed check is reported in `plan.checks`."""
    config = config or dt.DetumbleConfig()
    rp = robust_params(params, samples)
    if nominal_first and not (
        float(rp.samples.mass[0]) == float(params.robot.target.mass)
        and np.array_equal(
            np.asarray(rp.samples.inertia[0]), np.asarray(params.robot.target.inertia)
        )
        and not np.any(np.asarray(rp.samples.com[0]))
    ):
        raise ValueError(
            "robust 'samples': nominal_first=True needs the nominal model as sample 0 "
            "(sample_targets(..., include_nominal=True)); pass nominal_first=False otherwise"
        )
    ocp = robust_ocp(config, nominal_first)
    solver = solver or pl.DEFAULT_SOLVER
    guess = guess if guess is not None else dt.default_guess(params)
    t0 = time.perf_counter()
    sol = kdto.solve(ocp, rp, num_segments=num_segments, method=method, guess=guess, solver=solver)
    jax.block_until_ready(sol)
    elapsed = time.perf_counter() - t0
    log.info("  robust solve (K = %d): %s, %.1f s", rp.samples.size, pl._outcome(sol), elapsed)
    ocp_nom = dt.detumble_ocp(config)
    A = an.analyze_jit(config, ocp_nom, params, sol, per_segment)
    checks = pl.make_checks(params, sol, A, config=config)
    plan_ = pl.Plan(label, params, config, sol, A, checks, [], elapsed, math.nan)
    costs = np.asarray(sample_costs(config, rp, sol))
    X, U = sol.interpolate(A.t)
    Fk = jax.vmap(lambda x, u: sample_wrenches(config, rp, x, u))(X, U)  # (dense, K, 12)
    nominal_rp = robust_params(params, None)
    nominal_cost = float(sample_costs(config, nominal_rp, sol)[0])
    return RobustPlan(plan_, rp.samples, costs, float(sol.cost), nominal_cost,
                      np.asarray(jnp.mean(Fk, axis=1)), elapsed)  # fmt: skip


def cost_sensitivity(
    params: dt.DetumbleParams,
    config: dt.DetumbleConfig | None = None,
    *,
    num_segments: int = 50,
    method: str = "hermite_simpson",
    solver=None,
    guess=None,
):
    r"""The gradient of the planned (optimal) eq.-31 cost $J^*$ with respect to the target's
    mass properties, through the optimum (kdto's implicit differentiation; NaN where the solve
    did not converge, kdto's policy).

    **Returns:** `(J*, status, grads)` with `grads` a dict: `mass` (dJ*/dm, per kg),
    `inertia` (3, 3; the gradient with respect to each entry of ${}^tI$; symmetric, so
    a symmetric perturbation $\delta I$ changes $J^*$ by $\sum_{ij} g_{ij}\delta I_{ij}$), and
    `com` (3,), dJ*/dc for a centre-of-mass offset (the robust OCP with one displaced
    sample, evaluated at c = 0)."""
    config = config or dt.DetumbleConfig()
    pl.validate_params(params)
    # K = 1, the sample being the model that drives the dynamics: its wrench correction is a
    # function of (sample - model) only, so d/dm and d/dI move both and give the nominal
    # problem's dJ*/d(model); the offset c enters the sample alone.
    ocp = robust_ocp(config, nominal_first=True)
    solver = solver or pl.DEFAULT_SOLVER
    guess = guess if guess is not None else dt.default_guess(params)

    def J(m, I, c):
        robot = params.robot.with_target(mass=m, inertia=I)
        p = eqx.tree_at(lambda q: q.robot, params, robot)
        s = TargetSamples(m[None], I[None], c[None])
        sol = kdto.solve(ocp, RobustParams(p, s), num_segments=num_segments, method=method,
                         guess=guess, solver=solver)  # fmt: skip
        return sol.cost, sol.status

    t = params.robot.target
    c0 = jnp.zeros(3, t.mass.dtype)
    (cost, status), g = jax.value_and_grad(J, argnums=(0, 1, 2), has_aux=True)(
        t.mass, t.inertia, c0
    )
    return float(cost), int(status), {"mass": float(g[0]), "inertia": np.asarray(g[1]),
                                      "com": np.asarray(g[2])}  # fmt: skip
