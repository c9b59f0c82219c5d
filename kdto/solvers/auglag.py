r"""Augmented Lagrangian (PHR) with an L-BFGS inner solver, all inside `lax.while_loop`.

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
at the updated ones, so the inner residual is the KKT stationarity residual.

Each batch element carries its own status (`RESULTS`); `vmap` of the whole loop runs every
element until all are done, and finished elements are frozen (the batching rule of
`while_loop` selects), so one element never changes another's answer.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import optax
import optax.tree_utils as otu
from jaxtyping import Array, Bool, Float, Int

from kdto._solution import RESULTS, SolverOptions

#: Where `SolverOptions(verbose=True)` writes its per-iteration lines (INFO) and `kdto.solve`
#: its compile times.
logger = logging.getLogger("kdto")


def _log_line(fmt: str, done, *values) -> None:
    """The host side of a verbose iteration line (`jax.debug.callback`); a batch member that
    is already done (still stepped, and discarded, by a vmapped `while_loop`) prints nothing."""
    if not bool(done):
        logger.info(fmt, *(v.item() for v in values))


def log_iteration(fmt: str, done, *values) -> None:
    """One verbose line from inside the compiled solver (`SolverOptions(verbose=True)`)."""
    jax.debug.callback(lambda d, *v: _log_line(fmt, d, *v), done, *values)


class NLP(eqx.Module):
    """A flat NLP: `evaluate(z) -> (f, c, g)` and box bounds (±inf allowed)."""

    evaluate: Callable = eqx.field(static=True)
    lower: Float[Array, " nz"]
    upper: Float[Array, " nz"]


def _clip(z, lo, hi):
    # `where` rather than `clip`: at z == bound the gradient passes through unhalved.
    return jnp.where(z > hi, hi, jnp.where(z < lo, lo, z))


def _bound_gaps(nlp: NLP, z):
    """(l - z, z - u) with zeros where the bound is infinite (those terms never activate)."""
    flo, fhi = jnp.isfinite(nlp.lower), jnp.isfinite(nlp.upper)
    lo = jnp.where(flo, jnp.where(flo, nlp.lower, 0.0) - z, -jnp.inf)
    hi = jnp.where(fhi, z - jnp.where(fhi, nlp.upper, 0.0), -jnp.inf)
    return lo, hi


def _phr_inequality(nu, gap, mu):
    return jnp.sum(jnp.square(jnp.maximum(0.0, nu + mu * gap)) - jnp.square(nu)) / (2 * mu)


class Multipliers(eqx.Module):
    lam: Float[Array, " ne"]
    nu: Float[Array, " ni"]
    nu_lo: Float[Array, " nz"]
    nu_hi: Float[Array, " nz"]


def merit(nlp: NLP, z, mult: Multipliers, mu, bound_terms: bool = True):
    """The PHR augmented Lagrangian $\\Phi$ (without the bound terms when the inner solver keeps
    the iterates in the box itself)."""
    f, c, g = nlp.evaluate(_clip(z, nlp.lower, nlp.upper))
    out = f + jnp.dot(mult.lam, c) + 0.5 * mu * jnp.dot(c, c) + _phr_inequality(mult.nu, g, mu)
    if bound_terms:
        lo, hi = _bound_gaps(nlp, z)
        out = out + _phr_inequality(mult.nu_lo, lo, mu) + _phr_inequality(mult.nu_hi, hi, mu)
    return out


class Violation(eqx.Module):
    equality: Float[Array, ""]
    inequality: Float[Array, ""]
    bounds: Float[Array, ""]

    @property
    def total(self):
        return jnp.maximum(jnp.maximum(self.equality, self.inequality), self.bounds)


def _maxabs(a):
    return jnp.max(jnp.abs(a), initial=0.0)


def violation(nlp: NLP, z) -> tuple[Violation, tuple]:
    f, c, g = nlp.evaluate(_clip(z, nlp.lower, nlp.upper))
    lo, hi = _bound_gaps(nlp, z)
    v = Violation(
        equality=_maxabs(c),
        inequality=jnp.max(jnp.maximum(g, 0.0), initial=0.0),
        bounds=jnp.maximum(
            jnp.max(jnp.maximum(lo, 0.0), initial=0.0), jnp.max(jnp.maximum(hi, 0.0), initial=0.0)
        ),
    )
    return v, (f, c, g)


# -- inner solver ---------------------------------------------------------------------------


class InnerResult(eqx.Module):
    z: Float[Array, " nz"]
    value: Float[Array, ""]
    grad_norm: Float[Array, ""]
    iterations: Int[Array, ""]
    finite: Bool[Array, ""]
    grad: Float[Array, " nz"] | None = None
    nu: tuple | None = None


class _LBFGSCarry(eqx.Module):
    z: Array
    opt_state: optax.OptState
    value: Array
    grad: Array
    it: Array
    stop: Array


def lbfgs_minimize(fun, z0, tol, options: SolverOptions) -> InnerResult:
    """Minimize `fun` from `z0` with optax's L-BFGS and zoom line search until
    `max|grad| <= tol`, the iteration limit, or a step that fails to decrease `fun`."""
    opt = optax.lbfgs(
        memory_size=options.memory,
        linesearch=optax.scale_by_zoom_linesearch(
            max_linesearch_steps=options.max_linesearch, initial_guess_strategy="one"
        ),
    )
    v0, g0 = jax.value_and_grad(fun)(z0)

    def cond(c: _LBFGSCarry):
        return (c.it < options.max_inner) & (_maxabs(c.grad) > tol) & ~c.stop

    def body(c: _LBFGSCarry):
        updates, st = opt.update(c.grad, c.opt_state, c.z, value=c.value, grad=c.grad, value_fn=fun)
        z1 = c.z + updates
        v1 = otu.tree_get(st, "value")
        g1 = otu.tree_get(st, "grad")
        ok = jnp.isfinite(v1) & jnp.all(jnp.isfinite(g1)) & (v1 <= c.value)
        # A step that does not decrease the merit ends this inner solve (the line search found
        # nothing better): keep the last good point.
        z1 = jnp.where(ok, z1, c.z)
        v1 = jnp.where(ok, v1, c.value)
        g1 = jnp.where(ok, g1, c.grad)
        return _LBFGSCarry(z1, st, v1, g1, c.it + 1, ~ok)

    init = _LBFGSCarry(z0, opt.init(z0), v0, g0, jnp.zeros((), jnp.int32), ~jnp.isfinite(v0))
    out = jax.lax.while_loop(cond, body, init)
    return InnerResult(
        z=out.z,
        value=out.value,
        grad_norm=_maxabs(out.grad),
        iterations=out.it,
        finite=jnp.isfinite(out.value) & jnp.all(jnp.isfinite(out.grad)),
        grad=out.grad,
    )


# -- outer loop -----------------------------------------------------------------------------


class ALState(eqx.Module):
    """The augmented-Lagrangian loop state (grouped, typed fields)."""

    z: Float[Array, " nz"]
    mult: Multipliers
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


class AugmentedLagrangian(eqx.Module):
    """PHR augmented Lagrangian with `init / step / terminate`."""

    options: SolverOptions

    def init(self, nlp: NLP, z0) -> ALState:
        o = self.options
        dtype = z0.dtype
        if o.inner == "newton":
            from kdto.solvers.newton import interior_point

            z0 = interior_point(z0, nlp.lower, nlp.upper)
        viol, (f, c, g) = violation(nlp, z0)
        mult = Multipliers(
            lam=jnp.zeros_like(c),
            nu=jnp.zeros_like(g),
            nu_lo=jnp.zeros_like(z0),
            nu_hi=jnp.zeros_like(z0),
        )
        finite = jnp.isfinite(f) & jnp.all(jnp.isfinite(c)) & jnp.all(jnp.isfinite(g))
        return ALState(
            z=z0,
            mult=mult,
            mu=jnp.asarray(o.initial_penalty, dtype),
            omega=jnp.asarray(max(o.inner_tol_init, o.optimality_tol), dtype),
            viol=viol,
            best_viol=viol.total,
            stall=jnp.zeros((), jnp.int32),
            outer=jnp.zeros((), jnp.int32),
            inner=jnp.zeros((), jnp.int32),
            kkt=jnp.asarray(jnp.inf, dtype),
            status=jnp.where(finite, RESULTS.max_iterations, RESULTS.diverged).astype(jnp.int32),
            done=~finite,
            frozen=jnp.asarray(o.time_continuation > 0 and getattr(nlp, "free_time", False)),
            barrier=jnp.asarray(o.barrier_init if o.inner == "newton" else 0.0, dtype),
        )

    def step(self, nlp: NLP, st: ALState) -> ALState:
        o = self.options
        mu = st.mu
        # Time continuation: while `frozen`, the variables of `nlp.continuation_mask()` (the
        # final time) stay at their current values, so the first subproblems, whose penalty is
        # still weak, cannot trade feasibility for a shorter time.
        keep = nlp.continuation_mask() & st.frozen if hasattr(nlp, "continuation_mask") else False
        newton = o.inner == "newton"
        fun = lambda z: merit(nlp, jnp.where(keep, st.z, z), st.mult, mu, bound_terms=not newton)
        if newton:
            from kdto.solvers.newton import barrier_newton

            res = barrier_newton(
                nlp, fun, st.z, st.omega, st.mult, mu, st.barrier, o.max_newton, keep,
                nu0=(st.mult.nu_lo, st.mult.nu_hi),
            )  # fmt: skip
        else:
            res = lbfgs_minimize(fun, st.z, st.omega, o)
        z = res.z
        viol, (f, c, g) = violation(nlp, z)
        lo, hi = _bound_gaps(nlp, z)
        if newton:
            nu_lo, nu_hi = res.nu
        else:
            nu_lo = jnp.maximum(0.0, st.mult.nu_lo + mu * lo)
            nu_hi = jnp.maximum(0.0, st.mult.nu_hi + mu * hi)
        mult = Multipliers(
            lam=st.mult.lam + mu * c,
            nu=jnp.maximum(0.0, st.mult.nu + mu * g),
            nu_lo=nu_lo,
            nu_hi=nu_hi,
        )
        v = viol.total
        finite = res.finite & jnp.isfinite(v)
        feasible = v <= o.constraint_tol
        inner_done = res.grad_norm <= st.omega
        stationary = res.grad_norm <= o.optimality_tol
        barrier_small = st.barrier <= o.barrier_min if newton else True
        converged = feasible & stationary & finite & barrier_small
        # Raise the penalty when a solved subproblem did not halve the violation (ALGENCAN's rule,
        # Birgin & Martinez 2014, tau = 1/2), or when one cut off at its iteration limit left the
        # violation almost unchanged.
        grow = ((inner_done & (v > 0.5 * st.viol.total)) | (v > 0.9 * st.viol.total)) & ~feasible
        mu_new = jnp.where(grow, jnp.minimum(mu * o.penalty_growth, o.max_penalty), mu)
        improved = v < 0.9 * st.best_viol
        stall = jnp.where(improved, 0, st.stall + 1)
        # At the largest penalty, eight outer iterations without a 10 % fall of the violation mean
        # no feasible point is within reach (a local infeasibility certificate, not a proof).
        infeasible = (mu >= o.max_penalty) & (stall >= 8) & ~feasible
        omega = jnp.where(inner_done, jnp.maximum(st.omega * 0.1, o.optimality_tol), st.omega)
        # Superlinear barrier decrease after each solved subproblem (IPOPT's rule).
        barrier = jnp.where(
            inner_done,
            jnp.maximum(o.barrier_min, jnp.minimum(0.2 * st.barrier, st.barrier**1.5)),
            st.barrier,
        )
        outer = st.outer + 1
        frozen = st.frozen & (outer < o.time_continuation) & (v > o.time_release_violation)
        converged = converged & ~st.frozen
        infeasible = infeasible & ~st.frozen
        status = jnp.select(
            [~finite, converged, infeasible],
            [RESULTS.diverged, RESULTS.converged, RESULTS.infeasible],
            RESULTS.max_iterations,
        ).astype(jnp.int32)
        done = ~finite | converged | infeasible | (outer >= o.max_outer)
        if o.verbose:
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

    def terminate(self, nlp: NLP, st: ALState) -> Bool[Array, ""]:
        return st.done

    def run(self, nlp: NLP, z0) -> ALState:
        st = self.init(nlp, z0)
        return jax.lax.while_loop(
            lambda s: ~self.terminate(nlp, s), lambda s: self.step(nlp, s), st
        )
