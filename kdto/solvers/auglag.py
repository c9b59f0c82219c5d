r"""Augmented Lagrangian (PHR), with an L-BFGS (`kdto.solvers.lbfgs`), bound-constrained L-BFGS-B
(`kdto.solvers.lbfgsb`) or barrier-Newton (`kdto.solvers.newton`) inner solver, all inside
`lax.while_loop`.

For the NLP

$$\min_z f(z) \quad \text{s.t.} \quad c(z) = 0,\; g(z) \le 0,\; l \le z \le u,$$

one outer iteration (Nocedal & Wright 2006, Framework 17.3 / Algorithm 17.4; Conn, Gould &
Toint's LANCELOT for the tolerance schedule) minimizes the Powell-Hestenes-Rockafellar merit

$$\Phi(z) = f(\bar z) + \lambda^T c(\bar z) + \tfrac{\mu}{2}|c(\bar z)|^2 + \tfrac{1}{2\mu}\sum_i
\left(\max(0, \nu_i + \mu g_i(\bar z))^2 - \nu_i^2\right) + (\text{same for } l - z,\; z - u)$$

to a gradient tolerance $\omega_k$, then sets $\lambda \leftarrow \lambda + \mu c$,
$\nu \leftarrow \max(0, \nu + \mu g)$ and raises $\mu$ when the violation did not fall to a
quarter.  $\bar z = \min(\max(z, l), u)$: the problem functions are only ever evaluated inside the
box (so e.g. a final time never goes below its lower bound), while the bound terms pull $z$ back
into it.  With this merit, $\nabla\Phi(z)$ at the old multipliers equals the Lagrangian gradient
at the updated ones, so the inner residual is the KKT stationarity residual.  An inner solver
that keeps the iterates in the box itself (barrier Newton, L-BFGS-B) minimizes $\Phi$ without the
bound terms and returns the bound multipliers.

Each batch element carries its own status (`RESULTS`); `vmap` of the whole loop runs every
element until all are done, and finished elements are frozen (the batching rule of
`while_loop` selects), so one element never changes another's answer.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from kdto._solution import RESULTS
from kdto.solvers.base import (
    AbstractNLP,
    AbstractSolver,
    KKTMultipliers,
    SolverResult,
    Violation,
    bound_gaps,
    check_count,
    check_positive,
    clip,
    log_iteration,
    phr_inequality,
    violation,
)
from kdto.solvers.lbfgs import LBFGS
from kdto.solvers.lbfgsb import LBFGSB
from kdto.solvers.newton import BarrierNewton

_bound_gaps = bound_gaps


def merit(nlp: AbstractNLP, z, mult: KKTMultipliers, mu, bound_terms: bool = True):
    """The PHR augmented Lagrangian $\\Phi$ (without the bound terms when the inner solver keeps
    the iterates in the box itself)."""
    f, c, g = nlp.evaluate(clip(z, nlp.lower, nlp.upper))
    out = f + jnp.dot(mult.lam, c) + 0.5 * mu * jnp.dot(c, c) + phr_inequality(mult.nu, g, mu)
    if bound_terms:
        lo, hi = bound_gaps(nlp, z)
        out = out + phr_inequality(mult.nu_lo, lo, mu) + phr_inequality(mult.nu_hi, hi, mu)
    return out


class ALState(eqx.Module):
    """The augmented-Lagrangian loop state (grouped, typed fields)."""

    z: Float[Array, " nz"]
    mult: KKTMultipliers
    mu: Float[Array, ""]
    omega: Float[Array, ""]
    viol: Violation
    best_viol: Float[Array, ""]
    stall: Int[Array, ""]
    outer: Int[Array, ""]
    inner: Int[Array, ""]
    kkt: Float[Array, ""]
    status: Int[Array, ""]
    done: Bool[Array, ""]
    frozen: Bool[Array, ""]
    barrier: Float[Array, ""]


class AugmentedLagrangian(AbstractSolver):
    """PHR augmented Lagrangian (module docstring), the design card's solver.

    - `inner`: the subproblem solver, `LBFGSB()` (default: bound-constrained L-BFGS-B, which
      converges on every problem of the test catalogue), `LBFGS()` (optax's L-BFGS, the bounds
      in the merit) or `BarrierNewton()` (each with its own options);
    - `constraint_tol`, `optimality_tol`: scaled constraint violation and max-norm of the
      scaled Lagrangian gradient at convergence (`None`: the dtype's default);
    - `max_steps`: outer iterations (these three are runtime options: another value reuses
      the compiled solve, `as_runtime`; every other field is part of its cache key);
    - `penalty_init`, `penalty_growth`, `penalty_max`: the penalty $\\mu$ schedule in scaled
      units (`None`: the inner solver's defaults: 10 / 1e8 for L-BFGS(-B), 1e5 / 1e6 for
      Newton);
    - `inner_tol_init`: the first subproblem tolerance; it falls tenfold per outer iteration
      down to `optimality_tol`;
    - `time_continuation`: for a free final time, hold T at its guess for up to this many outer
      iterations, until the scaled violation is below `time_release_violation` (0 disables);
    - `verbose`: one line per outer iteration at INFO on the "kdto" logger.
    """

    inner: LBFGS | LBFGSB | BarrierNewton = eqx.field(static=True, default=LBFGSB())
    # Runtime options, as InteriorPoint's: `kdto.solve` passes them as arrays (`as_runtime`),
    # so another tolerance or outer-step limit reuses the compiled solve.
    constraint_tol: float | None = None
    optimality_tol: float | None = None
    max_steps: int = 40
    penalty_init: float | None = eqx.field(static=True, default=None)
    penalty_growth: float = eqx.field(static=True, default=10.0)
    penalty_max: float | None = eqx.field(static=True, default=None)
    inner_tol_init: float = eqx.field(static=True, default=1e-2)
    time_continuation: int = eqx.field(static=True, default=3)
    time_release_violation: float = eqx.field(static=True, default=1e-3)
    verbose: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        self._check_common()
        if not isinstance(self.inner, LBFGS | LBFGSB | BarrierNewton):
            raise ValueError(
                "AugmentedLagrangian.inner must be kdto.LBFGS(), kdto.LBFGSB() or "
                "kdto.BarrierNewton(); got "
                f"{self.inner!r}"
            )
        check_positive(self, "max_steps", integer=True)
        check_positive(self, "inner_tol_init", "penalty_growth")
        if self.penalty_growth <= 1:
            raise ValueError("AugmentedLagrangian.penalty_growth must be > 1")
        if not self.initial_penalty > 0:
            raise ValueError(
                f"AugmentedLagrangian.penalty_init must be positive; got {self.penalty_init!r}"
            )
        if not self.max_penalty >= self.initial_penalty:
            raise ValueError(
                f"AugmentedLagrangian.penalty_max ({self.max_penalty:g}) must be >= the initial "
                f"penalty ({self.initial_penalty:g})"
            )
        check_count(self, "time_continuation")
        check_positive(self, "time_release_violation")

    def as_runtime(self, dtype) -> AugmentedLagrangian:
        """`constraint_tol` and `optimality_tol` (their defaults in `dtype` where `None`) as
        arrays of `dtype`, `max_steps` as an int32 array (`AbstractSolver.as_runtime`)."""
        return self._runtime_tolerances(dtype)

    @property
    def initial_penalty(self) -> float:
        if self.penalty_init is not None:
            return float(self.penalty_init)
        return self.inner.penalty_defaults[0]

    @property
    def max_penalty(self) -> float:
        if self.penalty_max is not None:
            return float(self.penalty_max)
        return self.inner.penalty_defaults[1]

    @property
    def linear_solver(self):
        if isinstance(self.inner, BarrierNewton):
            return self.inner.linear_solver
        return super().linear_solver

    @property
    def _barrier_min(self):
        return self.inner.barrier_min if self.inner.uses_barrier else 0.0

    def init(self, nlp: AbstractNLP, z0, warm: KKTMultipliers | None = None) -> ALState:
        dtype = z0.dtype
        _, otol = self.tolerances(dtype)
        z0 = self.inner.prepare(nlp, z0)
        viol, (f, c, g) = violation(nlp, z0)
        mult = KKTMultipliers(
            lam=jnp.zeros_like(c) if warm is None else warm.lam,
            nu=jnp.zeros_like(g) if warm is None else jnp.maximum(warm.nu, 0.0),
            nu_lo=jnp.zeros_like(z0),
            nu_hi=jnp.zeros_like(z0),
        )
        finite = jnp.isfinite(f) & jnp.all(jnp.isfinite(c)) & jnp.all(jnp.isfinite(g))
        return ALState(
            z=z0,
            mult=mult,
            mu=jnp.asarray(self.initial_penalty, dtype),
            omega=jnp.maximum(jnp.asarray(self.inner_tol_init, dtype), otol).astype(dtype),
            viol=viol,
            best_viol=viol.total,
            stall=jnp.zeros((), jnp.int32),
            outer=jnp.zeros((), jnp.int32),
            inner=jnp.zeros((), jnp.int32),
            kkt=jnp.asarray(jnp.inf, dtype),
            status=jnp.where(finite, RESULTS.max_iterations, RESULTS.diverged).astype(jnp.int32),
            done=~finite,
            frozen=jnp.asarray(self.time_continuation > 0 and nlp.free_time),
            barrier=jnp.asarray(self.inner.barrier_init if self.inner.uses_barrier else 0.0, dtype),
        )

    def step(self, nlp: AbstractNLP, st: ALState) -> ALState:
        ctol, otol = self.tolerances(st.z.dtype)
        penalty_max = self.max_penalty
        mu = st.mu
        # Time continuation: while `frozen`, the variables of `nlp.continuation_mask()` (the
        # final time) stay at their current values, so the first subproblems, whose penalty is
        # still weak, cannot trade feasibility for a shorter time.
        keep = nlp.continuation_mask() & st.frozen
        newton = self.inner.uses_barrier
        # Barrier Newton and L-BFGS-B keep the box themselves and return its multipliers.
        in_box = newton or getattr(self.inner, "keeps_bounds", False)
        fun = lambda z: merit(nlp, jnp.where(keep, st.z, z), st.mult, mu, bound_terms=not in_box)
        res = self.inner.minimize(nlp, fun, st.z, st.omega, st.mult, mu, st.barrier, keep)
        z = res.z
        viol, (f, c, g) = violation(nlp, z)
        lo, hi = _bound_gaps(nlp, z)
        if in_box:
            nu_lo, nu_hi = res.nu
        else:
            nu_lo = jnp.maximum(0.0, st.mult.nu_lo + mu * lo)
            nu_hi = jnp.maximum(0.0, st.mult.nu_hi + mu * hi)
        mult = KKTMultipliers(
            lam=st.mult.lam + mu * c,
            nu=jnp.maximum(0.0, st.mult.nu + mu * g),
            nu_lo=nu_lo,
            nu_hi=nu_hi,
        )
        v = viol.total
        finite = res.finite & jnp.isfinite(v)
        feasible = v <= ctol
        inner_done = res.grad_norm <= st.omega
        stationary = res.grad_norm <= otol
        barrier_small = st.barrier <= self.inner.barrier_min if newton else True
        converged = feasible & stationary & finite & barrier_small
        # Raise the penalty when a solved subproblem did not halve the violation (ALGENCAN's rule,
        # Birgin & Martinez 2014, tau = 1/2), or when one cut off at its iteration limit left the
        # violation almost unchanged.
        grow = ((inner_done & (v > 0.5 * st.viol.total)) | (v > 0.9 * st.viol.total)) & ~feasible
        mu_new = jnp.where(grow, jnp.minimum(mu * self.penalty_growth, penalty_max), mu)
        improved = v < 0.9 * st.best_viol
        stall = jnp.where(improved, 0, st.stall + 1)
        # At the largest penalty, eight outer iterations without a 10 % fall of the violation mean
        # no feasible point is within reach (a local infeasibility certificate, not a proof).
        infeasible = (mu >= penalty_max) & (stall >= 8) & ~feasible
        omega = jnp.where(inner_done, jnp.maximum(st.omega * 0.1, otol), st.omega)
        # Superlinear barrier decrease after each solved subproblem (IPOPT's rule).
        barrier = jnp.where(
            inner_done,
            jnp.maximum(self._barrier_min, jnp.minimum(0.2 * st.barrier, st.barrier**1.5)),
            st.barrier,
        )
        outer = st.outer + 1
        frozen = st.frozen & (outer < self.time_continuation) & (v > self.time_release_violation)
        converged = converged & ~st.frozen
        infeasible = infeasible & ~st.frozen
        status = jnp.select(
            [~finite, converged, infeasible],
            [RESULTS.diverged, RESULTS.converged, RESULTS.infeasible],
            RESULTS.max_iterations,
        ).astype(jnp.int32)
        done = ~finite | converged | infeasible | (outer >= self.max_steps)
        if self.verbose:
            log_iteration(
                "kdto al %4d  f %+.8e  viol %.2e  opt %.2e  penalty %.1e  barrier %.1e  "
                "inner %d", st.done, outer, f, v, res.grad_norm, mu, st.barrier, res.iterations,
            )  # fmt: skip
        new = ALState(
            z=z,
            mult=mult,
            mu=mu_new,
            omega=omega,
            viol=viol,
            best_viol=jnp.minimum(st.best_viol, v),
            stall=stall,
            outer=outer,
            inner=st.inner + res.iterations,
            kkt=res.grad_norm,
            status=status,
            done=done,
            frozen=frozen,
            barrier=barrier if newton else st.barrier,
        )
        # A non-finite inner result keeps the last finite iterate for inspection.
        return jax.tree_util.tree_map(
            lambda a, b: jnp.where(finite, a, b),
            new,
            eqx.tree_at(
                lambda s: (s.status, s.done, s.outer, s.inner), st, (status, done, outer, new.inner)
            ),
        )

    def terminate(self, nlp: AbstractNLP, st: ALState) -> Bool[Array, ""]:
        return st.done

    def postprocess(self, nlp: AbstractNLP, st: ALState) -> SolverResult:
        return SolverResult(
            z=st.z,
            multipliers=st.mult,
            status=st.status,
            violation=st.viol,
            steps=st.outer,
            inner_steps=st.inner,
            kkt=st.kkt,
            penalty=st.mu,
            barrier=st.barrier,
        )
