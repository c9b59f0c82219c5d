r"""Barrier Newton inner solver for the augmented-Lagrangian subproblem (the fast option).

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

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from kdto.solvers.auglag import InnerResult, _maxabs

_DELTA_MIN = 1e-10
_TRIES = 20
_TAU = 0.995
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


def _barrier_masks(lo, hi, hold):
    """Which bounds get a barrier; variables with coinciding bounds are held instead."""
    pinned = (
        jnp.isfinite(lo) & jnp.isfinite(hi) & (hi - lo <= 1e-12 * jnp.maximum(1.0, jnp.abs(hi)))
    )
    flo = jnp.isfinite(lo) & ~pinned
    fhi = jnp.isfinite(hi) & ~pinned
    return flo, fhi, hold | pinned


def interior_point(z, lo, hi, push=1e-2):
    """Move z strictly inside its bounds (IPOPT's bound push, relative to the box)."""
    width = jnp.where(jnp.isfinite(hi - lo), hi - lo, 2.0)
    margin = push * jnp.minimum(width, 2.0) * 0.5
    z = jnp.where(jnp.isfinite(lo), jnp.maximum(z, lo + margin), z)
    z = jnp.where(jnp.isfinite(hi), jnp.minimum(z, hi - margin), z)
    pinned = (
        jnp.isfinite(lo) & jnp.isfinite(hi) & (hi - lo <= 1e-12 * jnp.maximum(1.0, jnp.abs(hi)))
    )
    return jnp.where(pinned, 0.5 * (jnp.where(pinned, lo, 0) + jnp.where(pinned, hi, 0)), z)


def barrier_terms(z, lo, hi, beta, flo, fhi):
    """(value, gradient, Hessian diagonal) of the log barrier."""
    slo = jnp.where(flo, z - jnp.where(flo, lo, 0.0), 1.0)
    shi = jnp.where(fhi, jnp.where(fhi, hi, 0.0) - z, 1.0)
    value = -beta * (
        jnp.sum(jnp.where(flo, jnp.log(slo), 0.0)) + jnp.sum(jnp.where(fhi, jnp.log(shi), 0.0))
    )
    grad = beta * (jnp.where(fhi, 1.0 / shi, 0.0) - jnp.where(flo, 1.0 / slo, 0.0))
    hdiag = beta * (jnp.where(flo, 1.0 / slo**2, 0.0) + jnp.where(fhi, 1.0 / shi**2, 0.0))
    return value, grad, hdiag


def bound_multipliers(z, lo, hi, beta, hold):
    """Primal estimates of the bound multipliers, beta / (z - l) and beta / (u - z)."""
    flo, fhi, _ = _barrier_masks(lo, hi, hold)
    nu_lo = jnp.where(flo, beta / jnp.where(flo, z - jnp.where(flo, lo, 0.0), 1.0), 0.0)
    nu_hi = jnp.where(fhi, beta / jnp.where(fhi, jnp.where(fhi, hi, 0.0) - z, 1.0), 0.0)
    return nu_lo, nu_hi


def _max_step(z, d, lo, hi, flo, fhi):
    """Largest alpha in (0, 1] keeping tau of the distance to each bound."""
    a_lo = jnp.where(
        flo & (d < 0), -_TAU * (z - jnp.where(flo, lo, 0.0)) / jnp.where(d < 0, d, -1.0), jnp.inf
    )
    a_hi = jnp.where(
        fhi & (d > 0), _TAU * (jnp.where(fhi, hi, 0.0) - z) / jnp.where(d > 0, d, 1.0), jnp.inf
    )
    return jnp.minimum(
        1.0, jnp.minimum(jnp.min(a_lo, initial=jnp.inf), jnp.min(a_hi, initial=jnp.inf))
    )


def _slacks(z, lo, hi, flo, fhi):
    slo = jnp.where(flo, z - jnp.where(flo, lo, 0.0), 1.0)
    shi = jnp.where(fhi, jnp.where(fhi, hi, 0.0) - z, 1.0)
    return slo, shi


def _safeguard(nu, s, mask, beta, kappa=1e10):
    """Keep each bound multiplier within [beta / (kappa s), kappa beta / s] (IPOPT eq. 16)."""
    return jnp.where(mask, jnp.clip(nu, beta / (kappa * s), kappa * beta / s), 0.0)


def multiplier_step(slo, shi, d, nu_lo, nu_hi, beta, flo, fhi):
    """The primal-dual step of the bound multipliers for a primal step `d` (IPOPT eq. 11),
    and the largest step length in (0, 1] keeping tau of each multiplier's distance to zero."""
    dnu_lo = jnp.where(flo, beta / slo - nu_lo - (nu_lo / slo) * d, 0.0)
    dnu_hi = jnp.where(fhi, beta / shi - nu_hi + (nu_hi / shi) * d, 0.0)

    def cap(nu, dnu):
        return jnp.min(
            jnp.where(dnu < 0, -_TAU * nu / jnp.where(dnu < 0, dnu, -1.0), jnp.inf), initial=jnp.inf
        )

    return dnu_lo, dnu_hi, jnp.minimum(1.0, jnp.minimum(cap(nu_lo, dnu_lo), cap(nu_hi, dnu_hi)))


def regularized_step(nlp, system, sigma, hold, g, delta_prev, return_factor=False):
    r"""Solve $(H + \Sigma + \delta I) d = -g$ on the stage-structured `system` with the smallest
    shift $\delta$ (tried upwards eightfold from a third of `delta_prev`) for which the factor is
    finite and $d$ a descent direction; `hold` marks variables kept fixed ($d = 0$ there).
    Returns (d, delta, ok); with `ok` false, d is the steepest-descent direction $-g$.  With
    `return_factor`, also a function solving the same regularized system for another vector."""
    bZ, bT = nlp.split(sigma)
    hZ, hT = nlp.split(hold)
    system = eqx.tree_at(
        lambda s: (s.P, s.D),
        system,
        (system.P + jax.vmap(jnp.diag)(bZ), system.D + (bT if nlp.free_time else 0.0)),
    )
    # The time block's unit diagonal in the problem's dtype (a bare `jnp.ones(())` is float64
    # under x64 and promoted a float32 solve's step to float64).
    one = jnp.ones((), bZ.dtype)
    system = system.restricted(hZ, hT if nlp.free_time else True, jnp.ones_like(bZ), one)
    gZ, gT = nlp.split(g)

    def body(t):
        delta, _, _, k, _ = t
        fac = system.factor(delta)
        dZ, dT = fac.solve(-gZ, -gT)
        d = jnp.where(hold, 0.0, nlp.join(dZ, dT))
        ok = jnp.all(jnp.isfinite(d)) & (jnp.dot(g, d) < 0)
        return jnp.where(ok, delta, jnp.maximum(8.0 * delta, _DELTA_MIN)), d, ok, k + 1, fac

    delta0 = jnp.where(delta_prev > _DELTA_MIN, delta_prev / 3.0, 0.0)
    fac0 = jax.tree_util.tree_map(
        lambda a: jnp.zeros(a.shape, a.dtype), jax.eval_shape(system.factor, delta0)
    )
    delta, d, ok, _, fac = jax.lax.while_loop(
        lambda t: ~t[2] & (t[3] < _TRIES),
        body,
        (delta0, jnp.zeros_like(g), jnp.bool_(False), jnp.zeros((), jnp.int32), fac0),
    )

    def resolve(r):
        """Solve the same regularized system for another right-hand side: returns -K^-1 r."""
        rZ, rT = nlp.split(r)
        xZ, xT = fac.solve(-rZ, -rT)
        return jnp.where(hold, 0.0, nlp.join(xZ, xT))

    if return_factor:
        return jnp.where(ok, d, -g), delta, ok, resolve
    return jnp.where(ok, d, -g), delta, ok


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
    flo, fhi, hold = _barrier_masks(lo, hi, hold)
    z0 = jnp.where(hold, z0, interior_point(z0, lo, hi))
    vg = jax.value_and_grad(fun)
    eps = jnp.finfo(z0.dtype).eps

    def psi(z):
        v, g = vg(z)
        bv, bg, _ = barrier_terms(z, lo, hi, beta, flo, fhi)
        return v + bv, jnp.where(hold, 0.0, g + bg)

    v0, g0 = psi(z0)
    slo0, shi0 = _slacks(z0, lo, hi, flo, fhi)
    if nu0 is None:
        nu_lo0, nu_hi0 = beta / slo0, beta / shi0
    else:
        nu_lo0, nu_hi0 = nu0
    nu_lo0 = _safeguard(nu_lo0, slo0, flo, beta)
    nu_hi0 = _safeguard(nu_hi0, shi0, fhi, beta)

    def cond(c: _Carry):
        return (c.it < max_iter) & (_maxabs(c.grad) > tol) & ~c.stop

    def body(c: _Carry):
        g = c.grad
        slo, shi = _slacks(c.z, lo, hi, flo, fhi)
        sigma = jnp.where(flo, c.nu_lo / slo, 0.0) + jnp.where(fhi, c.nu_hi / shi, 0.0)
        system = nlp.newton_system(c.z, mult, mu, bound_terms=False)
        d, delta, ok_dir = regularized_step(nlp, system, sigma, hold, g, c.delta)
        d = jnp.where(ok_dir, d, -g)
        amax = _max_step(c.z, d, lo, hi, flo, fhi)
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
        slo1, shi1 = _slacks(z1, lo, hi, flo, fhi)
        nu_lo1 = _safeguard(jnp.where(ok, c.nu_lo + a_nu * dnu_lo, c.nu_lo), slo1, flo, beta)
        nu_hi1 = _safeguard(jnp.where(ok, c.nu_hi + a_nu * dnu_hi, c.nu_hi), shi1, fhi, beta)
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
