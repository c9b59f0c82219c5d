r"""Barrier Newton inner solver of the augmented Lagrangian
(`AugmentedLagrangian(inner=BarrierNewton())`).

The bounds are handled by a logarithmic barrier (interior-point; Wächter & Biegler 2006, the
IPOPT paper, for the fraction-to-boundary rule, the inertia correction and the barrier update),
the equality and path constraints by the PHR merit $\Phi$ of `kdto.solvers.auglag`.  The subproblem at
fixed multipliers, penalty $\mu$ and barrier parameter $\beta$ is

$$\min_z\; \Psi(z) = \Phi(z) - \beta\sum_{i: l_i > -\infty}\log(z_i - l_i) - \beta\sum_{i: u_i <
\infty}\log(u_i - z_i).$$

Each Newton iteration assembles the stage-structured Hessian of $\Phi$
(`CollocationNLP.newton_system`: block-banded plus a border for the final time), adds the barrier
curvature $\beta/(z-l)^2 + \beta/(u-z)^2$ on the diagonal, and solves
$(\nabla^2\Psi + \delta E)\,d = -\nabla\Psi$ by the block-tridiagonal Cholesky recursion of
`kdto.solvers.linear` (O(N (n+m)^3)).  $\delta$ is the smallest shift, tried upwards eightfold from a
third of the last one, for which the factor is finite (the matrix positive definite).  The step
is cut to keep $\tau = 0.995$ of the distance to every bound, then backtracked (Armijo) on
$\Psi$.  Once the predicted decrease is below the rounding level of $\Psi$'s value, a step is
accepted when it reduces the gradient instead.  The barrier makes the reduced Hessian positive
definite even for linear objectives (minimum-time problems), and there is no active set to
oscillate.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from kdto.solvers.barrier import (
    barrier_masks,
    barrier_terms,
    interior_point,
    max_step,
    multiplier_step,
    regularized_step,
    safeguard,
    slacks,
)
from kdto.solvers.base import InnerResult, check_positive
from kdto.solvers.base import maxabs as _maxabs
from kdto.solvers.linear import AbstractLinearSolver, BlockCholesky

_SIGMA = 1e-4


class _Carry(eqx.Module):
    z: Array
    nu_lo: Array
    nu_hi: Array
    value: Array
    grad: Array
    delta: Array
    it: Array
    stop: Array


def barrier_newton(
    nlp, fun, z0, tol, mult, mu, beta, max_iter: int, hold=False, nu0=None
) -> InnerResult:
    """Minimize `fun` (the merit without bound terms) plus the log barrier of weight `beta` over
    `nlp`'s box, primal-dual: the bound multipliers $\nu$ are iterated with $z$ and the barrier
    curvature is $\nu_l/(z-l) + \nu_u/(u-z)$.  `hold` marks variables kept fixed (time
    continuation); `nu0` = (nu_lo, nu_hi) warm-starts the multipliers.  Stops when the max-norm
    of the barrier-merit gradient is below `tol`."""
    lo, hi = nlp.lower, nlp.upper
    hold = jnp.broadcast_to(jnp.asarray(hold), z0.shape)
    flo, fhi, hold = barrier_masks(lo, hi, hold)
    z0 = jnp.where(hold, z0, interior_point(z0, lo, hi))
    vg = jax.value_and_grad(fun)
    eps = jnp.finfo(z0.dtype).eps

    def psi(z):
        v, g = vg(z)
        bv, bg, _ = barrier_terms(z, lo, hi, beta, flo, fhi)
        return v + bv, jnp.where(hold, 0.0, g + bg)

    v0, g0 = psi(z0)
    slo0, shi0 = slacks(z0, lo, hi, flo, fhi)
    if nu0 is None:
        nu_lo0, nu_hi0 = beta / slo0, beta / shi0
    else:
        nu_lo0, nu_hi0 = nu0
    nu_lo0 = safeguard(nu_lo0, slo0, flo, beta)
    nu_hi0 = safeguard(nu_hi0, shi0, fhi, beta)

    def cond(c: _Carry):
        return (c.it < max_iter) & (_maxabs(c.grad) > tol) & ~c.stop

    def body(c: _Carry):
        g = c.grad
        slo, shi = slacks(c.z, lo, hi, flo, fhi)
        sigma = jnp.where(flo, c.nu_lo / slo, 0.0) + jnp.where(fhi, c.nu_hi / shi, 0.0)
        system = nlp.newton_system(c.z, mult, mu, bound_terms=False)
        d, delta, ok_dir = regularized_step(nlp, system, sigma, hold, g, c.delta)
        d = jnp.where(ok_dir, d, -g)
        amax = max_step(c.z, d, lo, hi, flo, fhi)
        slope = jnp.dot(g, d)

        def ls_body(t):
            alpha, _, _, k, _ = t
            alpha = jnp.where(k == 0, amax, 0.5 * alpha)
            zt = c.z + alpha * d
            vt = fun(zt) + barrier_terms(zt, lo, hi, beta, flo, fhi)[0]
            ok = jnp.isfinite(vt) & (vt <= c.value + _SIGMA * alpha * slope)
            return alpha, zt, vt, k + 1, ok

        alpha, zt, _, _, ok_ls = jax.lax.while_loop(
            lambda t: ~t[4] & (t[3] < 40),
            ls_body,
            (amax, c.z, c.value, jnp.zeros((), jnp.int32), jnp.bool_(False)),
        )
        v1, g1 = psi(zt)
        # Below the rounding level of the value, the gradient judges the step.
        tiny = jnp.abs(alpha * slope) < 1e3 * eps * jnp.maximum(1.0, jnp.abs(c.value))
        ok = (ok_ls | (tiny & (_maxabs(g1) < 0.9 * _maxabs(g)))) & jnp.isfinite(v1)
        dnu_lo, dnu_hi, a_nu = multiplier_step(slo, shi, d, c.nu_lo, c.nu_hi, beta, flo, fhi)
        z1 = jnp.where(ok, zt, c.z)
        slo1, shi1 = slacks(z1, lo, hi, flo, fhi)
        nu_lo1 = safeguard(jnp.where(ok, c.nu_lo + a_nu * dnu_lo, c.nu_lo), slo1, flo, beta)
        nu_hi1 = safeguard(jnp.where(ok, c.nu_hi + a_nu * dnu_hi, c.nu_hi), shi1, fhi, beta)
        v1 = jnp.where(ok, v1, c.value)
        g1 = jnp.where(ok, g1, c.grad)
        return _Carry(z1, nu_lo1, nu_hi1, v1, g1, delta, c.it + 1, ~ok)

    init = _Carry(
        z0,
        nu_lo0,
        nu_hi0,
        v0,
        g0,
        jnp.zeros((), z0.dtype),
        jnp.zeros((), jnp.int32),
        ~jnp.isfinite(v0),
    )
    out = jax.lax.while_loop(cond, body, init)
    return InnerResult(
        z=out.z,
        value=out.value,
        grad_norm=_maxabs(out.grad),
        iterations=out.it,
        finite=jnp.isfinite(out.value) & jnp.all(jnp.isfinite(out.grad)),
        grad=out.grad,
        nu=(out.nu_lo, out.nu_hi),
    )


class BarrierNewton(eqx.Module):
    """Structured (barrier) Newton on each augmented-Lagrangian subproblem (module docstring).

    - `max_steps`: Newton iterations per subproblem;
    - `barrier_init`, `barrier_min`: the barrier weight starts at `barrier_init` and falls
      superlinearly after each solved subproblem, down to `barrier_min` (convergence needs it
      there);
    - `linear_solver`: `BlockCholesky()` (default) or `CyclicReduction()`.

    Its penalty defaults for `AugmentedLagrangian`: 1e5 at the start (Newton is insensitive to
    the conditioning a large penalty brings, and a weak first penalty lets the first
    subproblems trade feasibility for objective, e.g. by collapsing a free final time) and a
    cap of 1e6 (a larger one only narrows the valley Newton has to follow)."""

    max_steps: int = eqx.field(static=True, default=60)
    barrier_init: float = eqx.field(static=True, default=0.1)
    barrier_min: float = eqx.field(static=True, default=1e-9)
    linear_solver: AbstractLinearSolver = eqx.field(static=True, default=BlockCholesky())

    uses_barrier: ClassVar[bool] = True
    penalty_defaults: ClassVar[tuple[float, float]] = (1e5, 1e6)

    def __check_init__(self):
        check_positive(self, "max_steps", integer=True)
        check_positive(self, "barrier_init", "barrier_min")
        if not isinstance(self.linear_solver, AbstractLinearSolver):
            raise ValueError(
                "BarrierNewton.linear_solver must be a kdto linear solver (BlockCholesky() or "
                f"CyclicReduction()); got {self.linear_solver!r}"
            )

    def prepare(self, nlp, z0):
        return interior_point(z0, nlp.lower, nlp.upper)

    def minimize(self, nlp, fun, z, tol, mult, mu, barrier, hold) -> InnerResult:
        return barrier_newton(
            nlp, fun, z, tol, mult, mu, barrier, self.max_steps, hold,
            nu0=(mult.nu_lo, mult.nu_hi),
        )  # fmt: skip
