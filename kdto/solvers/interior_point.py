r"""Primal-dual interior point on the collocation NLP (`kdto.InteriorPoint`, the default solver).

For the NLP $\min f(z)$ s.t. $c(z) = 0$, $g(z) \le 0$, $l \le z \le u$, each iteration takes
one Newton step on the barrier KKT conditions (Wächter & Biegler 2006, the IPOPT paper,
eqs. 4-11) at barrier weight $\beta$.  Path inequalities get slacks, $g(z) + s = 0$, $s \ge 0$
(IPOPT's $d$-slacks, Sec. 3.1), with an equality multiplier $y$ and a bound multiplier $v$; the
slack step is eliminated point by point (below).  Without path inequalities the step is

$$\begin{pmatrix} W + \Sigma + \delta I & J^T \\ J & -\rho^{-1} I \end{pmatrix}
\begin{pmatrix} d_z \\ d_\lambda \end{pmatrix} =
-\begin{pmatrix} \nabla\varphi_\beta + J^T\lambda \\ c \end{pmatrix},$$

with $W = \nabla^2_{zz}(f + \lambda^T c)$ the Lagrangian Hessian, $\Sigma = \nu_l/(z-l) +
\nu_u/(u-z)$ the primal-dual barrier curvature and $\varphi_\beta$ the barrier objective.  The
small dual regularization $\rho^{-1}$ (IPOPT's $\delta_c$, here fixed) lets the multiplier block be
eliminated exactly:

$$(W + \Sigma + \delta I + \rho J^T J)\,d_z = -(\nabla\varphi_\beta + J^T(\lambda + \rho c)),
\qquad d_\lambda = \rho\,(c + J d_z),$$

a symmetric matrix with the stage structure of `CollocationNLP.newton_system` (`gauss_newton=
True`), factored by the block-banded Cholesky of `kdto.solvers.linear`.  With slacks ($\Sigma_s = v/s$,
$r_g = g + s$, $G = \partial g/\partial z$ block-diagonal over the collocation points), the slack
and multiplier rows eliminate to

$$(W + \Sigma + \delta I + \rho J^T J + G^T\Sigma_s G)\,d_z = -(\nabla\varphi_\beta +
J^T(\lambda + \rho c) + G^T(\Sigma_s r_g + \beta/s)),$$
$$d_s = -(r_g + G d_z), \qquad d_y = \Sigma_s (r_g + G d_z) + \beta/s - y, \qquad
d_v = \beta/s - v - \Sigma_s d_s,$$

where $W$ now includes $y^T\nabla^2 g$; $G^T\Sigma_s G$ adds to the point blocks only.  The KKT matrix has the correct
inertia exactly when this matrix is positive definite (Sylvester), so IPOPT's inertia correction
becomes: raise $\delta$ until the Cholesky factor is finite.  As in IPOPT (Sec. 3.1, IC-1 to
IC-5), each step first tries $\delta = 0$, then $\delta_{last}/3$ (the last nonzero shift) or
$10^{-4}$ without one, then raises it eightfold (hundredfold without a $\delta_{last}$); an
exact Newton step wherever the matrix allows it (`inertia_zero_first`).  Unlike the augmented-Lagrangian
loop, the multipliers move at every iteration and the penalty curvature $\rho\,c\,\nabla^2 c$
never enters the matrix, so no inner subproblem is solved to completion.

Globalization: IPOPT's filter line search (Sec. 2.3) on $\theta = |c|_1 + |g + s|_1$ and the
barrier objective $\varphi_\beta$ (its barrier includes $-\beta\sum\log s$), with one second-order correction (Sec. 2.4) when the full step is
rejected for its infeasibility (same factor, constraint term $\alpha_{max} c(z) + c(z +
\alpha_{max} d_z)$); a failed line search raises the regularization $\delta$ of the next step,
which then does not try $\delta = 0$.  IPOPT's watchdog
(Sec. 3.2, `watchdog_trigger`): after a run of shortened steps, a few full steps are taken on
trial and kept only if one of them is acceptable against where they started.  The step is first cut
by the fraction-to-boundary rule ($\tau = 0.995$).  The bound multipliers take
their own primal-dual step (IPOPT eq. 11) and safeguard (eq. 16).  The barrier weight
falls superlinearly, $\beta \leftarrow \max(\beta_{min}, \min(0.2\beta, \beta^{1.5}))$, once
the barrier problem's optimality error is below $10\beta$ (IPOPT's monotone rule, the
default); or, with `barrier_update="adaptive"` (`kdto.solvers.adaptive_barrier`), each step
solves with the previous weight's matrix for the affine-scaling step and the step's derivative
in $\beta$, and picks $\beta$ from a linear model of the KKT error after the step (IPOPT's
adaptive update; its fixed mode is the monotone rule).  Convergence: scaled dual
residual, complementarity and constraint violation below their tolerances (IPOPT eq. 5-6).

Restoration phase (IPOPT Sec. 3.3, simplified; `max_restorations`): a line search that fails
at an infeasible iterate adds that iterate to the filter and starts a phase whose steps
minimize the violation alone, at the same barrier weight: the objective, the multipliers and
the barrier gradients leave the right-hand side (near feasibility a barrier gradient
$\beta/s$ at an active bound outweighs the violation's, and the phase crept for hundreds of
steps) and the Lagrangian Hessian leaves the matrix, whose diagonal keeps the barrier
curvature and gets a proximal weight $\zeta = \sqrt\beta$ (IPOPT's restoration objective
$\frac\zeta2|z - z_R|^2$, here about the current iterate), so that each step is a
barrier-damped Gauss-Newton step of the violation, with the same factorization,

$$(\Sigma + \zeta I + \rho J^T J + G^T\Sigma_s G)\,d_z = -(\rho J^T c + G^T\Sigma_s r_g),$$

accepted by backtracking when it lowers $\theta$ (Armijo, the step's derivative of $\theta$
being about $-\theta$).  The phase ends at a point the filter accepts whose $\theta$ is at
most 0.9 of the entry's (IPOPT's $\kappa_{resto}$); the next step re-estimates the equality
multipliers by least squares, as a cold start does.  Unlike IPOPT's, the phase is not a
second interior-point solve of an $\ell_1$ feasibility problem with its own slacks $p, n$:
it reuses the one call site of the step's factorization, so it costs no compile time.

Each batch element carries its own status; a finished element is frozen.  Five failed line
searches in a row (in the restoration phase, or once `max_restorations` phases were used or
at a feasible iterate) end an element: `infeasible` if its scaled violation never fell below 1e-3,
else `stalled` (short of the tolerances, before the iteration limit; the iterate may still
be visibly infeasible, e.g. paper-4.1 at 50 segments from the default start: defect 0.05).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from kdto._solution import RESULTS
from kdto.solvers import adaptive_barrier
from kdto.solvers.barrier import (
    _TAU,
    barrier_masks,
    barrier_terms,
    interior_point,
    max_step,
    multiplier_step,
    regularized_step,
    safeguard,
    slacks,
)
from kdto.solvers.base import (
    AbstractNLP,
    AbstractSolver,
    KKTMultipliers,
    SolverResult,
    Violation,
    check_count,
    check_positive,
    log_iteration,
    violation,
    violation_of,
)
from kdto.solvers.base import maxabs as _maxabs
from kdto.solvers.linear import AbstractLinearSolver, BlockCholesky
from kdto.solvers.riccati import Riccati, regularized_kkt_step

_KAPPA_EPS = 10.0
_SLACK_PUSH = 1e-2
_FAR = 1e-3
_S_MAX = 100.0
# IPOPT's filter constants (Wächter & Biegler 2006, Sec. 2.3 and Table 1).
_FILTER_SIZE = 64
_GAMMA_THETA = 1e-5
_GAMMA_PHI = 1e-8
_S_THETA = 1.1
_S_PHI = 2.3
_ETA_PHI = 1e-8
# The restoration phase's exit: the violation at most this fraction of its entry's (IPOPT's
# kappa_resto).
_KAPPA_RESTO = 0.9


class _Watched(eqx.Module):
    """The iterate the line-search watchdog started from (IPOPT's $x^W$), with its filter
    and the reference values its trial points are tested against: $\theta$, $\varphi$,
    $\nabla\varphi^T d$ and whether it was a switching-condition candidate."""

    z: Float[Array, " nz"]
    mult: KKTMultipliers
    slack: Float[Array, " ng"]
    nu_s: Float[Array, " ng"]
    delta: Float[Array, ""]
    filter_theta: Float[Array, " K"]
    filter_phi: Float[Array, " K"]
    filter_count: Int[Array, ""]
    viol: Violation
    best_viol: Float[Array, ""]
    stall: Int[Array, ""]
    kkt: Float[Array, ""]
    theta: Float[Array, ""]
    phi: Float[Array, ""]
    gphi: Float[Array, ""]
    f_type: Bool[Array, ""]


# The fields of `IPState` that `_Watched` saves and the watchdog restores.
_SAVED = (
    "z", "mult", "slack", "nu_s", "delta", "filter_theta", "filter_phi", "filter_count", "viol",
    "best_viol", "stall", "kkt",
)  # fmt: skip


class IPState(eqx.Module):
    """The interior-point iterate and its bookkeeping (`rho`: the condensing weight;
    `pending`: a cold start's equality multipliers are still to be estimated, which the next
    `step` does instead of moving; `short`: consecutive steps the line search shortened;
    `trials`: steps the watchdog has taken tentatively, from `watched`; `free`, `refs`:
    the adaptive barrier update's mode and its filter of free-mode iterates, +inf where none;
    `resto`: in the restoration phase, entered at a violation of `resto_theta`;
    `restorations`: the phases entered so far)."""

    z: Float[Array, " nz"]
    mult: KKTMultipliers
    slack: Float[Array, " ng"]
    nu_s: Float[Array, " ng"]
    rho: Float[Array, ""]
    barrier: Float[Array, ""]
    delta: Float[Array, ""]
    step_size: Float[Array, ""]
    max_step: Float[Array, ""]
    filter_theta: Float[Array, " K"]
    filter_phi: Float[Array, " K"]
    filter_count: Int[Array, ""]
    theta_min: Float[Array, ""]
    theta_max: Float[Array, ""]
    viol: Violation
    best_viol: Float[Array, ""]
    stall: Int[Array, ""]
    fails: Int[Array, ""]
    outer: Int[Array, ""]
    inner: Int[Array, ""]
    kkt: Float[Array, ""]
    status: Int[Array, ""]
    done: Bool[Array, ""]
    frozen: Bool[Array, ""]
    pending: Bool[Array, ""]
    short: Int[Array, ""]
    trials: Int[Array, ""]
    watched: _Watched | None
    free: Bool[Array, ""]
    refs: Float[Array, "R 2"]
    resto: Bool[Array, ""]
    resto_theta: Float[Array, ""]
    restorations: Int[Array, ""]


class InteriorPoint(AbstractSolver):
    """Primal-dual interior point (module docstring): the default solver of `kdto.solve`.

    - `constraint_tol`, `optimality_tol`: scaled constraint violation, and scaled dual residual
      and complementarity, at convergence (IPOPT eq. 5-6; `None`: the dtype's default, 1e-7 /
      1e-6 in float64, 1e-5 / 1e-4 in float32);
    - `max_steps`: Newton steps at most (these three are runtime options: another value
      reuses the compiled solve, `as_runtime`; every other field is part of its cache key);
    - `barrier_init`, `barrier_min`: the barrier weight's start and floor;
    - `dual_penalty`: $\\rho$, the inverse of the dual regularization that lets the multiplier
      block be eliminated (`docs/decisions/interior-point.md`);
    - `stall_limit`: iterations without a 10 % fall of a violation above 1e-3 that declare the
      problem infeasible;
    - `time_hold`, `time_release_violation`: for a free final time, hold T at its guess for up
      to `time_hold` steps, until the scaled violation is below `time_release_violation`;
    - `max_linesearch`: backtracking steps of the filter line search;
    - `warm_barrier`: the barrier weight a warm start (a `Solution` as the guess, whose
      multipliers are carried over) begins with; near its own optimum a start at
      `barrier_init` would first pull the iterate away from its active bounds;
    - `inertia_zero_first`: each step first tries no inertia-correction shift ($\\delta = 0$,
      IPOPT's IC-1; module docstring); `False`: the step starts from a third of the last
      step's shift, so a shift once needed decays over several iterations;
    - `inertia_chunk`: in a batch (under `vmap`), the fraction of the batch that each
      inertia-correction attempt after a step's first one factors: the members still
      searching for a shift, compacted (`kdto.solvers.shift_search`); 1: every member at every
      attempt, as a vmapped `while_loop` does.  The answer is the same either way.  Default
      0.25: random-1024's batch 1.37x faster on an H100 than with 1 (on the CPU at B = 64, a
      step 1.5x; 0.0625 there 1.6x; `benchmarks/RESULTS.md`);
    - `bound_multiplier_init`: the bound multipliers (of $z$'s bounds and of the path
      slacks) of a cold start: a number is IPOPT's `bound_mult_init_val` (IPOPT's default 1);
      `None` centres each on the barrier weight, $\\nu = \\beta/(z - l)$, so the first
      barrier problem is solved at once (with the monotone barrier, $\\beta$ then falls in
      the first steps: paper-4.1 in 29 steps against 59 with 1.0); `"auto"` (default): 1.0
      with the adaptive barrier, `None` with the monotone one;
    - `watchdog_trigger`, `watchdog_trials`: IPOPT's watchdog (Wächter & Biegler 2006, Sec.
      3.2; its `watchdog_shortened_iter_trigger` and `watchdog_trial_iter_max`): after
      `watchdog_trigger` consecutive steps shortened by the line search, the full step is
      taken without the filter's test, and so for up to `watchdog_trials` steps, until a
      full step is acceptable against the iterate the watchdog started from; if none is,
      the solver goes back to that iterate and backtracks from it as before.  Default 5
      (IPOPT's is 10, which did worse on random detumbling states), 3 trials; 0: no
      watchdog.  With the monotone barrier, on random-1024's members 64-1023 it converges 946
      of 960 against 942, in 0.5 % fewer steps (`benchmarks/RESULTS.md`, "Does IPOPT's
      watchdog help?"); the adaptive barrier's free mode changes the weight every step, and a
      new barrier problem ends a watchdog, so there it acts in the fixed mode only;
    - `barrier_update`: `None` (default): `"monotone"` (`barrier_update_of`).  `"adaptive"`:
      IPOPT's `mu_strategy adaptive`
      (`kdto.solvers.adaptive_barrier`; Nocedal, Wächter & Waltz 2009): each step sets
      $\\beta = \\sigma\\bar\\xi$, $\\bar\\xi$ the mean complementarity and $\\sigma$ the
      minimizer of a linear model of the KKT error after the step (IPOPT's quality-function
      oracle; the matrix is factored once, the step is affine in $\\beta$), capped at
      `barrier_init`, while each iterate lowers the objective or the violation against the
      earlier ones; else the monotone rule from $0.8\\bar\\xi$ until one does.  `"monotone"`:
      the barrier weight falls once the barrier problem is solved to $10\\beta$ (IPOPT's
      monotone rule, module docstring).  The adaptive one (with the bound
      multipliers from 1, "auto") on random detumbling states: median 43.5 steps against the
      monotone rule's 56.5 and IPOPT's 49, paper-4.1 (50 segments, the planner's guess) in 27
      against 29; but from `kdto.solve`'s default start it fails paper-4.1 at 50 segments
      and takes 299 and 207 steps at 12 and 20 (the monotone rule: 117, 105 and 41), its solutions stop nearer the
      tolerances (gradients by finite differences of re-solves agree less), and in float32
      it converged 1 of 9 (`benchmarks/RESULTS.md`, "Does kdto need more iterations than
      IPOPT?");
    - `max_restorations`: restoration phases (module docstring) a solve may enter; 0: none,
      a failed line search only raises the next step's regularization.  Default 5.  With
      it, paper-4.1 at 50 segments from `kdto.solve`'s default start converges in 117 steps
      (without: `stalled` at step 96; `benchmarks/RESULTS.md`, "Does kdto need more
      iterations than IPOPT?");
    - `linear_solver`: the factorization of the step's KKT system: `BlockCholesky()` (default)
      or `CyclicReduction()` of the condensed matrix, or `Riccati()`, the stage-wise
      factorization of the augmented matrix with the defects exact (`kdto.solvers.riccati`);
    - `verbose`: one line per iteration at INFO on the "kdto" logger (iteration, scaled
      objective, violation, optimality error, barrier weight, step length: negative for a
      second-order correction, 0 for a rejected step; then the fraction-to-boundary step
      length, the bound multipliers' step length, the inertia-correction shift $\\delta$ and
      whether the step is a restoration step).
    """

    # Not static: `kdto.solve` passes these three into the compiled solve as values
    # (`kdto._solve._runtime_options`), so a new tolerance or step limit reuses the program.
    constraint_tol: float | None = None
    optimality_tol: float | None = None
    max_steps: int = 500
    barrier_init: float = eqx.field(static=True, default=0.1)
    barrier_min: float = eqx.field(static=True, default=1e-9)
    dual_penalty: float = eqx.field(static=True, default=1e6)
    stall_limit: int = eqx.field(static=True, default=200)
    time_hold: int = eqx.field(static=True, default=50)
    time_release_violation: float = eqx.field(static=True, default=1e-3)
    max_linesearch: int = eqx.field(static=True, default=25)
    warm_barrier: float = eqx.field(static=True, default=1e-6)
    inertia_zero_first: bool = eqx.field(static=True, default=True)
    inertia_chunk: float = eqx.field(static=True, default=0.25)
    bound_multiplier_init: float | None | str = eqx.field(static=True, default="auto")
    watchdog_trigger: int = eqx.field(static=True, default=5)
    watchdog_trials: int = eqx.field(static=True, default=3)
    barrier_update: str | None = eqx.field(static=True, default=None)
    max_restorations: int = eqx.field(static=True, default=5)
    linear_solver: AbstractLinearSolver | Riccati = eqx.field(static=True, default=BlockCholesky())
    verbose: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        self._check_common()
        check_positive(self, "max_steps", "stall_limit", "max_linesearch", integer=True)
        check_positive(
            self, "barrier_init", "barrier_min", "dual_penalty", "time_release_violation",
            "warm_barrier",
        )  # fmt: skip
        check_count(self, "time_hold", "watchdog_trigger", "max_restorations")
        check_positive(self, "watchdog_trials", integer=True)
        if self.bound_multiplier_init not in (None, "auto"):
            check_positive(self, "bound_multiplier_init")
        if not (isinstance(self.inertia_chunk, (int, float)) and 0 < self.inertia_chunk <= 1):
            raise ValueError(
                f"InteriorPoint.inertia_chunk must be in (0, 1]; got {self.inertia_chunk!r}"
            )
        if self.barrier_update not in (None, "monotone", "adaptive"):
            raise ValueError(
                "InteriorPoint.barrier_update must be None, 'monotone' or 'adaptive'; got "
                f"{self.barrier_update!r}"
            )
        if not isinstance(self.linear_solver, (AbstractLinearSolver, Riccati)):
            raise ValueError(
                "InteriorPoint.linear_solver must be a kdto linear solver (BlockCholesky(), "
                f"CyclicReduction() or Riccati()); got {self.linear_solver!r}"
            )

    def as_runtime(self, dtype) -> InteriorPoint:
        """`constraint_tol` and `optimality_tol` (their defaults in `dtype` where `None`) as
        arrays of `dtype`, `max_steps` as an int32 array: another value of one reuses the
        compiled solve (`AbstractSolver.as_runtime`)."""
        return self._runtime_tolerances(dtype)

    def barrier_update_of(self, dtype) -> str:
        """The barrier update in `dtype`: `barrier_update`, by default "monotone" in both
        dtypes (the adaptive one takes fewer steps on random states but reaches the step limit
        on paper-4.1 at 50 segments from `kdto.solve`'s default start, stops less far
        below its tolerances, and in float32 converged 1 of random-64's first 9 members;
        `benchmarks/RESULTS.md`, "Does kdto need more iterations than IPOPT?")."""
        del dtype  # one default for both, kept as a function of the dtype like the tolerances
        return "monotone" if self.barrier_update is None else self.barrier_update

    def bound_multiplier_init_of(self, dtype) -> float | None:
        """The bound multipliers' cold start in `dtype`: `bound_multiplier_init`, or by default
        ("auto") 1.0 with the adaptive barrier and `None` (centred) with the monotone one."""
        if self.bound_multiplier_init != "auto":
            return self.bound_multiplier_init
        return 1.0 if self.barrier_update_of(dtype) == "adaptive" else None

    def _masks(self, nlp: AbstractNLP, z):
        hold = jnp.zeros(z.shape, bool)
        # Eliminated boundary components: their entries of z are never read.
        fm = jnp.asarray(nlp.fixed_mask()).ravel()
        hold = hold.at[: fm.size].set(fm)
        return barrier_masks(nlp.lower, nlp.upper, hold)

    def init(self, nlp: AbstractNLP, z0, warm: KKTMultipliers | None = None) -> IPState:
        dtype = z0.dtype
        flo, fhi, hold = self._masks(nlp, z0)
        # A warm start keeps its point nearly where it is (IPOPT's warm_start_bound_push).
        push = 1e-2 if warm is None else 1e-8
        z0 = jnp.where(hold, z0, interior_point(z0, nlp.lower, nlp.upper, push))
        viol, (f, c, g) = violation(nlp, z0)
        beta = jnp.asarray(self.barrier_init if warm is None else self.warm_barrier, dtype)
        slo, shi = slacks(z0, nlp.lower, nlp.upper, flo, fhi)
        rho = jnp.asarray(self.dual_penalty, dtype)
        if warm is None:
            # Slacks start at the constraint values, pushed inside (IPOPT's bound push).
            s0 = jnp.maximum(-g, _SLACK_PUSH * jnp.maximum(1.0, jnp.abs(g)))
            b_init = self.bound_multiplier_init_of(dtype)
            if b_init is None:
                v_s, v_lo, v_hi = beta / s0, beta / slo, beta / shi
            else:
                v_s = v_lo = v_hi = jnp.asarray(b_init, dtype)
            mult = KKTMultipliers(
                lam=jnp.zeros_like(c),
                nu=v_s * jnp.ones_like(s0),
                nu_lo=jnp.where(flo, v_lo, 0.0),
                nu_hi=jnp.where(fhi, v_hi, 0.0),
            )
            # lam: IPOPT's least-squares estimate, computed by the first `step` (`pending`).
        else:
            # The earlier multipliers, each bound pair and slack centred on the barrier weight
            # (s nu = beta) so that the first step starts on the central path.
            nu = jnp.maximum(warm.nu, beta)
            s0 = jnp.maximum(-g, beta / nu)
            mult = KKTMultipliers(
                lam=warm.lam,
                nu=nu,
                nu_lo=jnp.where(flo, jnp.maximum(warm.nu_lo, beta / slo), 0.0),
                nu_hi=jnp.where(fhi, jnp.maximum(warm.nu_hi, beta / shi), 0.0),
            )
        finite = jnp.isfinite(f) & jnp.all(jnp.isfinite(c)) & jnp.all(jnp.isfinite(g))
        zero = jnp.zeros((), jnp.int32)
        theta0 = jnp.maximum(1.0, jnp.sum(jnp.abs(c)) + jnp.sum(jnp.abs(g + s0)))
        inf = jnp.asarray(jnp.inf, dtype)
        filter_theta = jnp.full((_FILTER_SIZE,), jnp.inf, dtype)
        watched = _Watched(  # the first watched iterate: a placeholder, never returned to
            z=z0, mult=mult, slack=s0, nu_s=mult.nu, delta=jnp.zeros((), dtype),
            filter_theta=filter_theta, filter_phi=filter_theta, filter_count=zero, viol=viol,
            best_viol=viol.total, stall=zero, kkt=inf, theta=inf, phi=inf, gphi=inf,
            f_type=jnp.bool_(False),
        )  # fmt: skip
        return IPState(
            z=z0,
            mult=mult,
            slack=s0,
            nu_s=mult.nu,
            rho=rho,
            barrier=beta,
            delta=jnp.zeros((), dtype),
            step_size=jnp.zeros((), dtype),
            max_step=jnp.zeros((), dtype),
            filter_theta=filter_theta,
            filter_phi=filter_theta,
            filter_count=zero,
            theta_min=1e-4 * theta0,
            theta_max=1e4 * theta0,
            viol=viol,
            best_viol=viol.total,
            stall=zero,
            fails=zero,
            outer=zero,
            inner=zero,
            kkt=inf,
            status=jnp.where(finite, RESULTS.max_iterations, RESULTS.diverged).astype(jnp.int32),
            done=~finite,
            # A warm start's final time is already an estimate of the optimum's: not held.
            frozen=jnp.asarray(self.time_hold > 0 and nlp.free_time and warm is None),
            pending=jnp.asarray(warm is None),
            short=zero,
            trials=zero,
            # Without a watchdog the state carries no copy of the iterate.
            watched=watched if self.watchdog_trigger else None,
            free=jnp.bool_(True),
            refs=jnp.full((adaptive_barrier.REFS, 2), jnp.inf, dtype),
            resto=jnp.bool_(False),
            resto_theta=inf,
            restorations=zero,
        )

    def _errors(self, nlp, z, mult, st, grad_lag, beta, flo, fhi, hold):
        """Scaled dual residual and complementarity of the barrier problem (IPOPT eq. 5);
        `grad_lag` includes the path term $G^T y$."""
        lam, nu_lo, nu_hi = mult.lam, mult.nu_lo, mult.nu_hi
        slo, shi = slacks(z, nlp.lower, nlp.upper, flo, fhi)
        rd = jnp.maximum(
            _maxabs(jnp.where(hold, 0.0, grad_lag - nu_lo + nu_hi)), _maxabs(mult.nu - st.nu_s)
        )
        n_mult = lam.size + 2 * mult.nu.size + jnp.sum(flo) + jnp.sum(fhi)
        total = (
            jnp.sum(jnp.abs(lam)) + jnp.sum(jnp.abs(mult.nu)) + jnp.sum(st.nu_s)
            + jnp.sum(nu_lo) + jnp.sum(nu_hi)
        )  # fmt: skip
        s_d = jnp.maximum(_S_MAX, total / jnp.maximum(n_mult, 1)) / _S_MAX
        comp = jnp.maximum(
            jnp.maximum(
                _maxabs(jnp.where(flo, nu_lo * slo - beta, 0.0)),
                _maxabs(jnp.where(fhi, nu_hi * shi - beta, 0.0)),
            ),
            _maxabs(st.nu_s * st.slack - beta),
        )
        return rd / s_d, comp / s_d

    def _rhs_per_barrier(self, nlp, vjp, z, s, f, c, held, flo, fhi):
        r"""The step's right-hand side's derivative in the barrier weight: the barrier gradients
        of the bounds and the slacks' $\beta / s$ term (`_adaptive_step`)."""
        _, bgrad1, _ = barrier_terms(z, nlp.lower, nlp.upper, jnp.ones((), z.dtype), flo, fhi)
        return jnp.where(held, 0.0, vjp((jnp.zeros_like(f), jnp.zeros_like(c), 1.0 / s)) + bgrad1)

    def _adaptive_step(
        self, nlp, lin, vjp, resolve, d1, rhs1, z, s, y, f, c, rg, grad_lag, rhs0, dz0, dy_def0,
        ok_dir, free, pending, held, hold, slo, shi, nu_lo, nu_hi, nu_s, mean_c, beta_fixed,
        beta_min, mu_max, flo, fhi, slack_step,
    ):  # fmt: skip
        r"""`barrier_update="adaptive"`: the step for the barrier weight of this iteration,
        $d(\mu) = d_{aff} + \mu d_1$ (`kdto.solvers.adaptive_barrier`), and that weight: the
        quality-function oracle's in free mode, else `beta_fixed`.  Returns (d_z, the defect
        multipliers' step or None, mu)."""
        lo, hi = nlp.lower, nlp.upper
        # `d1`: solved with the step's own right-hand side (the condensed factorization); the
        # augmented one solves it afterwards.
        d1, d1_def = (d1, None) if d1 is not None else resolve(rhs1, jnp.zeros_like(c))
        gd0, gd1 = lin.jvp(dz0)[2], lin.jvp(d1)[2]
        ones_s = jnp.ones(s.shape, bool)
        n_d = z.size + s.size
        n_p = max(c.size + s.size, 1)
        n_c = jnp.maximum(jnp.sum(flo) + jnp.sum(fhi) + s.size, 1)
        dual2 = jnp.sum(jnp.where(hold, 0.0, grad_lag - nu_lo + nu_hi) ** 2) + jnp.sum(
            (y - nu_s) ** 2
        )
        primal2 = jnp.sum(c**2) + jnp.sum(rg**2)

        def quality(sigma):
            mu = sigma * mean_c
            d = dz0 + mu * d1
            ds = -(rg + gd0 + mu * gd1)
            a_p = jnp.minimum(max_step(z, d, lo, hi, flo, fhi), slack_step(ds))
            dnu_lo, dnu_hi, a_nu = multiplier_step(slo, shi, d, nu_lo, nu_hi, mu, flo, fhi)
            dnu_s, _, a_s = multiplier_step(s, s, ds, nu_s, nu_s, mu, ones_s, ~ones_s)
            a_d = jnp.minimum(a_nu, a_s)
            comp = (
                jnp.sum(jnp.where(flo, ((slo + a_p * d) * (nu_lo + a_d * dnu_lo)) ** 2, 0.0))
                + jnp.sum(jnp.where(fhi, ((shi - a_p * d) * (nu_hi + a_d * dnu_hi)) ** 2, 0.0))
                + jnp.sum(((s + a_p * ds) * (nu_s + a_d * dnu_s)) ** 2)
            )  # fmt: skip
            return (1 - a_d) ** 2 * dual2 / n_d + (1 - a_p) ** 2 * primal2 / n_p + comp / n_c

        sigma = adaptive_barrier.grid_sigma(quality, beta_min / mean_c, mu_max / mean_c)
        oracle = jnp.clip(sigma * mean_c, beta_min, mu_max)
        mu = jnp.where(free & ok_dir & ~pending, oracle, beta_fixed)
        mu_step = jnp.where(pending, 0.0, mu)
        dz = jnp.where(ok_dir, dz0 + mu_step * d1, -(rhs0 + mu_step * rhs1))
        dy_def = None if dy_def0 is None else dy_def0 + mu_step * d1_def
        return dz, dy_def, mu

    def step(self, nlp: AbstractNLP, st: IPState) -> IPState:
        ctol, otol = self.tolerances(st.z.dtype)
        lo, hi = nlp.lower, nlp.upper
        z, lam, rho = st.z, st.mult.lam, st.rho
        y, s = st.mult.nu, st.slack
        flo, fhi, hold = self._masks(nlp, z)
        # The first step of a cold start only estimates the equality multipliers (IPOPT's
        # least-squares initialization), through this step's own linearization and
        # factorization: one call site of each in the compiled solver (a separate estimate in
        # `init` was a second copy; paper-4.1's `init` compiled in 9.4 s with it, 2.1 without).
        pending = st.pending
        # The restoration phase (module docstring): its steps minimize the violation alone.
        resto = st.resto
        # Time continuation: while `frozen`, the final time stays at its guess, so the first
        # steps (taken with rough multipliers) cannot buy a shorter time with infeasibility.
        held = hold | (nlp.continuation_mask() & st.frozen & ~pending)
        # One linearization serves every derivative of this iteration (`kdto._linearize`): the
        # values, the Lagrangian's Hessian blocks and the Jacobians behind every J^T w and J d
        # below, from one forward-over-reverse pass.  (With jax.vjp / jax.jvp of `evaluate`
        # each product was one more compiled pass through the user's functions: paper-4.1's
        # step had 18.0k jaxpr equations, now 10.6k, and compiles in ~37 s instead of ~59 s.)
        lin = nlp.linearize(z, st.mult)
        (f, c, g), vjp = lin.values, lin.vjp
        rg = g + s
        grad_lag = vjp((jnp.ones_like(f), lam, y))
        grad_lag = jnp.where(hold, 0.0, grad_lag)

        # Optimality tests before the step: of the NLP (convergence) and of the barrier problem
        # (barrier decrease).
        e_d, e_c = self._errors(nlp, z, st.mult, st, grad_lag, 0.0, flo, fhi, hold)
        e_p = jnp.maximum(st.viol.total, _maxabs(rg))
        feasible = e_p <= ctol
        converged = feasible & (e_d <= otol) & (e_c <= otol) & ~st.frozen
        e_bd, e_bc = self._errors(nlp, z, st.mult, st, grad_lag, st.barrier, flo, fhi, hold)
        e_b = jnp.maximum(jnp.maximum(e_bd, e_bc), jnp.maximum(st.viol.equality, _maxabs(rg)))
        # IPOPT's mu_min: below the tolerance, so complementarity can meet it.
        beta_min = jnp.minimum(self.barrier_min, otol / (_KAPPA_EPS + 1))
        beta = jnp.where(
            e_b <= _KAPPA_EPS * st.barrier,
            jnp.maximum(beta_min, jnp.minimum(0.2 * st.barrier, st.barrier**1.5)),
            st.barrier,
        )
        beta = jnp.where(resto, st.barrier, beta)  # one barrier problem for the whole phase
        slo, shi = slacks(z, lo, hi, flo, fhi)
        ones_s = jnp.ones(s.shape, bool)
        free, refs = st.free, st.refs
        adaptive = self.barrier_update_of(z.dtype) == "adaptive"
        if adaptive:
            # The mode is chosen here, the oracle's weight after the factorization (below); the
            # matrix is the previous weight's, so the step is affine in the new one.
            pairs = jnp.concatenate([
                jnp.where(flo, st.mult.nu_lo * slo, jnp.nan),
                jnp.where(fhi, st.mult.nu_hi * shi, jnp.nan), st.nu_s * s,
            ])  # fmt: skip
            mean_c = jnp.nanmean(pairs) if pairs.size else jnp.asarray(jnp.nan, z.dtype)
            mean_c = jnp.where(jnp.isfinite(mean_c) & (mean_c > 0), mean_c, beta_min)
            free, refs, beta = adaptive_barrier.mode(
                st.free, st.refs, f, jnp.sum(jnp.abs(c)) + jnp.sum(jnp.abs(rg)),
                jnp.maximum(jnp.maximum(e_d, e_c), e_p), mean_c, beta, beta_min, self.barrier_init,
            )  # fmt: skip
            beta_new, beta = jnp.where(resto, st.barrier, beta), st.barrier
            free, refs = jnp.where(resto, st.free, free), jnp.where(resto, st.refs, refs)

        # The condensed Newton step (module docstring).
        nu_lo = safeguard(st.mult.nu_lo, slo, flo, beta)
        nu_hi = safeguard(st.mult.nu_hi, shi, fhi, beta)
        nu_s = safeguard(st.nu_s, s, ones_s, beta)
        sig_s = nu_s / s
        if adaptive:
            beta = jnp.zeros_like(beta)  # the affine-scaling step first
        _, bgrad, _ = barrier_terms(z, lo, hi, beta, flo, fhi)
        bgrad = jnp.where(held, 0.0, bgrad)

        # With `Riccati()` the defect rows keep their multipliers (`kdto.solvers.riccati`):
        # only the other equality rows are condensed.
        exact = isinstance(self.linear_solver, Riccati)
        nd = nlp.num_defect_rows if exact else 0

        def condensed(c_vec):
            return c_vec.at[:nd].set(0.0) if nd else c_vec

        def defect_rows(c_vec):
            return c_vec[:nd].reshape(nlp.tr.num_segments, -1)

        def kkt_rhs(c_vec, rg_vec):
            # In the restoration phase: no objective, no multipliers (the violation's gradient),
            # and no barrier gradients, whose push towards the bounds' centre would outweigh a
            # small violation's gradient (the barrier curvature stays in the matrix).
            w_f, lam_r = jnp.where(resto, 0.0, 1.0), jnp.where(resto, 0.0, lam)
            beta_r = jnp.where(resto, 0.0, beta)
            r = vjp(
                (
                    w_f * jnp.ones_like(f),
                    lam_r + rho * condensed(c_vec),
                    sig_s * rg_vec + beta_r / s,
                )
            )
            return jnp.where(held, 0.0, r) + jnp.where(resto, 0.0, bgrad)

        sig = jnp.where(flo, nu_lo / slo, 0.0) + jnp.where(fhi, nu_hi / shi, 0.0)
        grad_f = vjp((jnp.ones_like(f), jnp.zeros_like(c), jnp.zeros_like(g)))
        # While `pending`: the least-squares multipliers $\lambda = \arg\min|\nabla f - \nu_l +
        # \nu_u + J^T\lambda|$ of the equality rows, from the same KKT system with the
        # Hessian, the slack curvature and the constraint values replaced by (I, 0, 0):
        # $\begin{pmatrix} I & J^T \\ J & -\rho^{-1} I\end{pmatrix}\begin{pmatrix} w \\
        # \lambda\end{pmatrix} = -\begin{pmatrix} r \\ 0 \end{pmatrix}$.
        c_k = jnp.where(pending, 0.0, c)
        # The restoration phase's step is Gauss-Newton on the violation (no Hessian) with a
        # proximal weight sqrt(beta) on every component (IPOPT's zeta, Sec. 3.3): the
        # condensed matrix $\Sigma + \zeta I + \rho J^T J$ is positive definite.
        no_hess = pending | resto
        lin_k = eqx.tree_at(
            lambda l: (l.H, l.HB), lin,
            (jnp.where(no_hess, 0.0, lin.H), jnp.where(no_hess, 0.0, lin.HB)),
        )  # fmt: skip
        sig = jnp.where(pending, 1.0, jnp.where(resto, sig + jnp.sqrt(st.barrier), sig))
        system = nlp.newton_system(
            z, eqx.tree_at(lambda m: m.lam, st.mult, lam), rho, bound_terms=False,
            gauss_newton=True, path_linear=True, lin=lin_k, exact_defects=exact,
            path_sigma=jnp.where(pending, 0.0, sig_s) if s.size else None,
        )  # fmt: skip
        r_ls = jnp.where(hold, 0.0, grad_f - st.mult.nu_lo + st.mult.nu_hi)
        rhs = jnp.where(pending, r_ls, kkt_rhs(c_k, rg))
        # The adaptive barrier's step is affine in the weight: its right-hand side's derivative.
        rhs1 = self._rhs_per_barrier(nlp, vjp, z, s, f, c, held, flo, fhi) if adaptive else None
        # IPOPT's inertia correction tries delta = 0 first (`regularized_step`); after a failed
        # line search the next step starts from the raised shift instead.  A member already
        # done (stepped and discarded by a vmapped loop) takes no place in the search's
        # compacted rounds (`active`, `kdto.solvers.shift_search`).
        try_zero = (st.fails == 0) if self.inertia_zero_first else None
        if exact:
            dz, dy_def, delta, ok_dir, resolve_kkt = regularized_kkt_step(
                nlp, system, sig, held, rhs, defect_rows(c_k), st.delta,
                jnp.bool_(False) if try_zero is None else try_zero, self.linear_solver,
                self.inertia_chunk, ~st.done,
            )  # fmt: skip

            def resolve(r, c_vec):
                return resolve_kkt(r, defect_rows(c_vec))
        else:
            # The adaptive barrier's second right-hand side rides in the same sweeps.
            d1 = regularized_step(
                nlp, system, sig, held, rhs, st.delta, return_factor=True, try_zero=try_zero,
                extra=rhs1, chunk=self.inertia_chunk, active=~st.done,
            )  # fmt: skip
            dz, delta, ok_dir, resolve_cond = d1[:4]
            d1 = d1[4] if adaptive else None
            dy_def = None

            def resolve(r, c_vec):
                return resolve_cond(r), None

        def duals(d, c_vec, rg_vec, d_def):
            """(d_lambda, d_s, d_y) of the primal step `d` (module docstring); `d_def`: the
            defect multipliers' step of the augmented solve (`Riccati()`)."""
            _, jd, gd = lin.jvp(d)
            lin_g = rg_vec + gd
            dl = rho * (c_vec + jd)
            if d_def is not None:
                dl = dl.at[:nd].set(d_def.ravel())
            return dl, -lin_g, sig_s * lin_g + beta / s - y

        def slack_step(ds):
            a = jnp.where(ds < 0, -_TAU * s / jnp.where(ds < 0, ds, -1.0), jnp.inf)
            return jnp.minimum(1.0, jnp.min(a, initial=jnp.inf))

        if adaptive:
            # A restoration step, like the least-squares estimate (`pending`), takes the
            # affine step alone: no barrier gradient (`kkt_rhs`), at the phase's fixed weight.
            dz, dy_def, beta = self._adaptive_step(
                nlp, lin, vjp, resolve, d1 if not exact else None, rhs1, z, s, y, f, c, rg,
                grad_lag, rhs, dz, dy_def, ok_dir,
                free, pending | resto, held, hold, slo, shi, nu_lo, nu_hi, nu_s, mean_c, beta_new,
                beta_min, self.barrier_init, flo, fhi, slack_step,
            )  # fmt: skip
            # The barrier gradient at the chosen weight (linear in it).
            bgrad = beta * jnp.where(held, 0.0, barrier_terms(z, lo, hi, 1.0, flo, fhi)[1])

        dlam, ds, dy = duals(dz, c_k, rg, dy_def)
        dlam = jnp.where(ok_dir, dlam, 0.0)
        # The estimate is discarded (zero) when larger than 1e3 (IPOPT's constr_mult_init_max).
        lam_ls = jnp.where((_maxabs(dlam) <= 1e3) & jnp.all(jnp.isfinite(dlam)), dlam, 0.0)

        # Filter line search (IPOPT Sec. 2.3) on theta = |c|_1 + |g + s|_1 and phi = barrier
        # objective.

        def phi_of(ft, zt, st_):
            return ft + barrier_terms(zt, lo, hi, beta, flo, fhi)[0] - beta * jnp.sum(jnp.log(st_))

        theta0 = jnp.sum(jnp.abs(c)) + jnp.sum(jnp.abs(rg))
        phi0 = phi_of(f, z, s)
        gphi = jnp.dot(jnp.where(held, 0.0, grad_f) + bgrad, dz) - beta * jnp.sum(ds / s)
        reset = beta != st.barrier
        f_theta = f_theta_in = jnp.where(reset, jnp.inf, st.filter_theta)
        f_phi = f_phi_in = jnp.where(reset, jnp.inf, st.filter_phi)
        f_type = (gphi < 0) & (theta0 <= st.theta_min)
        here = (theta0, phi0, gphi, f_type)
        # The watchdog (IPOPT Sec. 3.2): `watching`, its tentative steps are under way and
        # their full steps are tested against the iterate it started from (`st.watched`); a
        # change of the barrier problem (a new barrier weight, the final time released) ends
        # it where it is.  `start`: this step begins it.
        trials = self.watchdog_trials
        if self.watchdog_trigger:
            watching = (st.trials > 0) & ~reset & ~resto
            start = (st.short >= self.watchdog_trigger) & ~watching & ~pending & ~resto
            w = st.watched
            ref = jax.tree_util.tree_map(
                lambda a, b: jnp.where(watching, a, b), (w.theta, w.phi, w.gphi, w.f_type), here
            )
        else:
            watching = start = jnp.bool_(False)
            ref = here

        def acceptable(zt, st_, alpha, ref=here):
            theta_r, phi_r, gphi_r, f_type_r = ref
            ft, ct, gt = nlp.evaluate(zt)
            rgt = gt + st_
            th = jnp.sum(jnp.abs(ct)) + jnp.sum(jnp.abs(rgt))
            ph = phi_of(ft, zt, st_)
            blocked = jnp.any((th >= f_theta) & (ph >= f_phi)) | ~(th <= st.theta_max)
            switching = f_type_r & (alpha * (-gphi_r) ** _S_PHI > theta_r**_S_THETA)
            armijo = ph <= phi_r + _ETA_PHI * alpha * gphi_r
            progress = (th <= (1 - _GAMMA_THETA) * theta_r) | (ph <= phi_r - _GAMMA_PHI * theta_r)
            ok = jnp.isfinite(ph) & ~blocked & jnp.where(switching, armijo, progress)
            # The restoration phase accepts a fall of the violation (Armijo on theta: the
            # Gauss-Newton step's derivative of theta is about -theta) and ends at a point
            # the filter accepts, with the violation below kappa_resto of its entry's.
            ok = jnp.where(resto, jnp.isfinite(ph) & (th <= (1 - 1e-4 * alpha) * theta_r), ok)
            leave = resto & ok & ~blocked & (th <= _KAPPA_RESTO * st.resto_theta)
            return ok, switching, ct, rgt, th, (ft, ct, gt), leave

        amax = jnp.minimum(max_step(z, dz, lo, hi, flo, fhi), slack_step(ds))
        ok_full, sw_full, c_full, rg_full, th_full, v_full, leave_full = acceptable(
            z + amax * dz, s + amax * ds, amax, ref
        )
        # A full step the test rejects is taken anyway while the watchdog has trials left
        # (`force`); with none left it goes back to where it started (`back`).
        finite_full = jnp.all(jnp.array([jnp.all(jnp.isfinite(v)) for v in v_full]))
        force = (watching | start) & ~ok_full & finite_full & (st.trials < trials)
        back = watching & ~ok_full & ~force & ~converged
        # Second-order correction (IPOPT Sec. 2.4) when the full step is rejected for its
        # infeasibility: same matrix, constraint right-hand sides amax c(z) + c(z + amax dz)
        # (and likewise for g + s).
        c_soc = amax * c + c_full
        rg_soc = amax * rg + rg_full
        d_soc, dy_def_soc = resolve(kkt_rhs(c_soc, rg_soc), c_soc)
        dlam_soc, ds_soc, dy_soc = duals(d_soc, c_soc, rg_soc, dy_def_soc)
        a_soc = jnp.minimum(max_step(z, d_soc, lo, hi, flo, fhi), slack_step(ds_soc))
        try_soc = ~ok_full & (th_full >= theta0) & jnp.all(jnp.isfinite(d_soc)) & ~resto

        # The correction's trial (first, when `try_soc`) and the backtracking of dz share this
        # loop's call site of the NLP's functions (the full step's trial, above, is the other
        # one).  It carries the last trial's values (f, c,
        # g): those of the accepted point, so the new iterate needs no evaluation of its own.
        def ls_body(t):
            alpha, k = t[:2]
            soc = (k == 0) & try_soc
            alpha = jnp.where(soc, alpha, 0.5 * alpha)
            ok, sw, _, _, _, vals, lv = acceptable(
                jnp.where(soc, z + a_soc * d_soc, z + alpha * dz),
                jnp.where(soc, s + a_soc * ds_soc, s + alpha * ds),
                jnp.where(soc, amax, alpha),
            )  # fmt: skip
            return alpha, k + 1, ok, sw, vals, soc & ok, lv

        alpha, _, ok_ls, switched, v_trial, use_soc, leave = jax.lax.while_loop(
            lambda t: ~t[2] & (t[1] < self.max_linesearch + try_soc.astype(jnp.int32)),
            ls_body,
            (
                amax, jnp.zeros((), jnp.int32), ok_full | pending | force | back, sw_full,
                v_full, jnp.bool_(False), leave_full,
            ),
        )  # fmt: skip
        d_used = jnp.where(use_soc, d_soc, dz)
        ds_used = jnp.where(use_soc, ds_soc, ds)
        dy = jnp.where(use_soc, dy_soc, dy)
        alpha = jnp.where(use_soc, a_soc, alpha)
        dlam = jnp.where(use_soc, dlam_soc, dlam)
        ok = ok_ls & ~converged & ~back
        # A failed line search away from feasibility enters the restoration phase (IPOPT Sec.
        # 3.3; at most `max_restorations` times), which ends where the filter, with this
        # iterate added to it, accepts a point with a tenth less violation; the next step
        # then re-estimates the equality multipliers (`pending`).
        enter = (
            ~resto & ~ok_ls & ~converged & (e_p > ctol) & (st.restorations < self.max_restorations)
        )
        leave = resto & ok & leave
        # An h-type step (not a switching/Armijo one) enters the filter; a forced one does not,
        # nor does a restoration step; the iterate a restoration starts from does.
        grow = (ok & ~switched & ~force & ~resto) | enter
        slot = st.filter_count % _FILTER_SIZE
        f_theta = jnp.where(grow, f_theta.at[slot].set((1 - _GAMMA_THETA) * theta0), f_theta)
        f_phi = jnp.where(grow, f_phi.at[slot].set(phi0 - _GAMMA_PHI * theta0), f_phi)
        filter_count = jnp.where(reset, 0, st.filter_count) + grow.astype(jnp.int32)
        z1 = jnp.where(ok, z + alpha * d_used, z)
        s1 = jnp.where(ok, s + alpha * ds_used, s)
        # The restoration phase leaves the equality multipliers (re-estimated when it ends).
        lam1 = jnp.where(ok & ~resto, lam + alpha * dlam, lam)
        y1 = jnp.where(ok, y + alpha * dy, y)
        # Bound multipliers (of z and of the slacks): one step length (IPOPT eq. 15).
        dnu_lo, dnu_hi, a_nu = multiplier_step(slo, shi, d_used, nu_lo, nu_hi, beta, flo, fhi)
        dnu_s, _, a_s = multiplier_step(s, s, ds_used, nu_s, nu_s, beta, ones_s, ~ones_s)
        a_nu = jnp.minimum(a_nu, a_s)
        slo1, shi1 = slacks(z1, lo, hi, flo, fhi)
        nu_lo1 = safeguard(jnp.where(ok, nu_lo + a_nu * dnu_lo, nu_lo), slo1, flo, beta)
        nu_hi1 = safeguard(jnp.where(ok, nu_hi + a_nu * dnu_hi, nu_hi), shi1, fhi, beta)
        nu_s1 = safeguard(jnp.where(ok, nu_s + a_nu * dnu_s, nu_s), s1, ones_s, beta)

        f1, c1, g1 = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), v_trial, (f, c, g))
        viol = violation_of(nlp, z1, (f1, c1, g1))
        v = jnp.maximum(viol.total, _maxabs(g1 + s1))
        finite = (
            jnp.isfinite(f1) & jnp.all(jnp.isfinite(c1)) & jnp.all(jnp.isfinite(lam1))
            & jnp.all(jnp.isfinite(g1)) & jnp.all(jnp.isfinite(y1))
        )  # fmt: skip
        improved = v < 0.9 * st.best_viol
        stall = jnp.where(improved | (v <= ctol), 0, st.stall + 1)
        fails = jnp.where(ok | converged, 0, st.fails + 1)
        # A failed line search regularizes the next step towards steepest descent.
        # With `inertia_zero_first` the state keeps the last nonzero shift (IPOPT's delta_w^last).
        delta_used = jnp.where((delta > 0) | ~self.inertia_zero_first, delta, st.delta)
        delta1 = jnp.where(ok | converged, delta_used, jnp.maximum(1e2 * delta, 1e-4))
        outer = st.outer + jnp.where(converged, 0, 1)
        # Infeasible: stuck far from feasibility (no 10 % decrease of the violation for
        # `stall_limit` iterations, or five failed line searches, and never below 1e-3).  An
        # iterate that has been nearly feasible runs on (its objective is still improving);
        # five failed line searches there end the solve as `stalled`, not `max_iterations`:
        # the iteration limit was not what stopped it.
        far = jnp.minimum(st.best_viol, v) > jnp.maximum(ctol, _FAR)
        infeasible = ((stall >= self.stall_limit) | (fails >= 5)) & far
        stalled = fails >= 5
        status = jnp.select(
            [~finite, converged, infeasible, stalled],
            [RESULTS.diverged, RESULTS.converged, RESULTS.infeasible, RESULTS.stalled],
            RESULTS.max_iterations,
        ).astype(jnp.int32)
        done = ~finite | converged | infeasible | stalled | (outer >= self.max_steps)
        mult = KKTMultipliers(lam=lam1, nu=y1, nu_lo=nu_lo1, nu_hi=nu_hi1)
        frozen = st.frozen & (outer < self.time_hold) & (v > self.time_release_violation)
        # Releasing the final time changes the problem: the filter starts afresh.
        f_theta = jnp.where(frozen != st.frozen, jnp.inf, f_theta)
        f_phi = jnp.where(frozen != st.frozen, jnp.inf, f_phi)
        infeasible = infeasible & ~st.frozen
        if self.verbose:
            # IPOPT's columns: the iterate's objective (scaled), constraint violation and
            # optimality error, the barrier weight of this step and its length (negative: a
            # second-order correction; 0: rejected, or converged).
            log_iteration(
                "kdto ipm %4d  f %+.8e  viol %.2e  opt %.2e  barrier %.1e  step %+.2e  "
                "max %.2e  dual %.2e  reg %.1e  resto %d",
                st.done | pending, st.outer, f, e_p, jnp.maximum(e_d, e_c), beta,
                jnp.where(ok, jnp.where(use_soc, -alpha, alpha), 0.0), amax, a_nu, delta,
                resto.astype(jnp.int32),
            )  # fmt: skip
        new = IPState(
            z=z1,
            mult=mult,
            slack=s1,
            nu_s=nu_s1,
            rho=rho,
            barrier=beta,
            delta=delta1,
            step_size=jnp.where(ok, jnp.where(use_soc, -alpha, alpha), 0.0),
            max_step=amax,
            filter_theta=f_theta,
            filter_phi=f_phi,
            filter_count=filter_count,
            theta_min=st.theta_min,
            theta_max=st.theta_max,
            viol=viol,
            best_viol=jnp.minimum(st.best_viol, v),
            stall=stall,
            fails=fails,
            outer=outer,
            inner=outer,
            kkt=e_d,
            status=status,
            done=done,
            frozen=frozen,
            pending=leave,
            # Consecutive shortened steps (a second-order correction is a full step).
            short=jnp.where(ok & ~use_soc & (alpha < amax) & ~force & ~resto, st.short + 1, 0),
            trials=jnp.where(force & ~converged & (frozen == st.frozen), st.trials + 1, 0),
            watched=st.watched,
            free=free,
            # Releasing the final time changes the problem: no reference errors from before.
            refs=jnp.where(frozen != st.frozen, jnp.inf, refs),
            resto=(resto & ~leave) | enter,
            resto_theta=jnp.where(enter, theta0, st.resto_theta),
            restorations=st.restorations + enter.astype(jnp.int32),
        )
        if self.watchdog_trigger:
            began = force & (st.trials == 0)
            saved = {k: getattr(st, k) for k in _SAVED}
            saved.update(filter_theta=f_theta_in, filter_phi=f_phi_in)  # after a reset
            here_w = _Watched(**saved, theta=theta0, phi=phi0, gphi=gphi, f_type=f_type)
            new = eqx.tree_at(
                lambda n: n.watched, new,
                jax.tree_util.tree_map(lambda a, b: jnp.where(began, a, b), here_w, st.watched),
            )  # fmt: skip
            # Back to the watched iterate: its next step backtracks from there.
            w = st.watched
            returned = eqx.tree_at(
                lambda n: tuple(getattr(n, k) for k in _SAVED) + (n.step_size,), new,
                tuple(getattr(w, k) for k in _SAVED) + (jnp.zeros_like(new.step_size),),
            )  # fmt: skip
            returned = eqx.tree_at(
                lambda n: (n.status, n.done, n.fails), returned,
                (jnp.int32(RESULTS.max_iterations), outer >= self.max_steps, jnp.int32(0)),
            )  # fmt: skip
            new = jax.tree_util.tree_map(lambda a, b: jnp.where(back, a, b), returned, new)
        # A non-finite trial keeps the last finite iterate for inspection.
        keep = eqx.tree_at(
            lambda s: (s.status, s.done, s.outer, s.inner), st, (status, done, outer, outer)
        )
        new = jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), new, keep)
        estimated = eqx.tree_at(lambda s: (s.mult.lam, s.pending), st, (lam_ls, jnp.bool_(False)))
        return jax.tree_util.tree_map(lambda a, b: jnp.where(pending, a, b), estimated, new)

    def terminate(self, nlp: AbstractNLP, st: IPState) -> Bool[Array, ""]:
        return st.done

    def postprocess(self, nlp: AbstractNLP, st: IPState) -> SolverResult:
        return SolverResult(
            z=st.z,
            multipliers=st.mult,
            status=st.status,
            violation=st.viol,
            steps=st.outer,
            inner_steps=st.inner,
            kkt=st.kkt,
            penalty=st.rho,
            barrier=st.barrier,
        )
