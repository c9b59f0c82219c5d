r"""The log barrier of the bounds $l \le z \le u$ and the regularized Newton step, shared by
the interior point (`kdto.solvers.interior_point`) and the barrier-Newton inner solver of the
augmented Lagrangian (`kdto.solvers.newton`).

Wächter & Biegler 2006 (the IPOPT paper): the bound push (Sec. 3.6), the fraction-to-boundary
rule with $\tau = 0.995$ (eq. 15), the primal-dual step of the bound multipliers (eq. 11) and
their safeguard (eq. 16), and the inertia correction (Sec. 3.1) as the smallest shift $\delta$
for which the Cholesky factor of the stage-structured matrix is finite.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from kdto.solvers.shift_search import search

_DELTA_MIN = 1e-10
_TRIES = 20
_TAU = 0.995
# IPOPT's first shift without an earlier one (delta_w^0) and its growth then (kappa_w^+bar).
_DELTA_W0 = 1e-4
_KAPPA_W_BIG = 100.0


def barrier_masks(lo, hi, hold):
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
    flo, fhi, _ = barrier_masks(lo, hi, hold)
    nu_lo = jnp.where(flo, beta / jnp.where(flo, z - jnp.where(flo, lo, 0.0), 1.0), 0.0)
    nu_hi = jnp.where(fhi, beta / jnp.where(fhi, jnp.where(fhi, hi, 0.0) - z, 1.0), 0.0)
    return nu_lo, nu_hi


def max_step(z, d, lo, hi, flo, fhi):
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


def slacks(z, lo, hi, flo, fhi):
    slo = jnp.where(flo, z - jnp.where(flo, lo, 0.0), 1.0)
    shi = jnp.where(fhi, jnp.where(fhi, hi, 0.0) - z, 1.0)
    return slo, shi


def safeguard(nu, s, mask, beta, kappa=1e10):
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


def first_shift(delta_prev, try_zero=None):
    """The inertia correction's first shift (`regularized_step`): 0 where `try_zero`, else a
    third of the last one (0 without one)."""
    delta0 = jnp.where(delta_prev > _DELTA_MIN, delta_prev / 3.0, 0.0)
    return delta0 if try_zero is None else jnp.where(try_zero, 0.0, delta0)


def next_shift(delta, delta_prev, try_zero=None):
    """The shift to try after `delta` failed (`regularized_step`'s schedule): eightfold without
    `try_zero`; with it IPOPT's IC-1 to IC-5 (from 0: a third of `delta_prev` or 1e-4, then
    eightfold, hundredfold without a `delta_prev`)."""
    if try_zero is None:
        return jnp.maximum(8.0 * delta, _DELTA_MIN)
    has_last = delta_prev > _DELTA_MIN
    first = jnp.where(has_last, jnp.maximum(delta_prev / 3.0, _DELTA_MIN), _DELTA_W0)
    grow = jnp.where(try_zero & ~has_last, _KAPPA_W_BIG, 8.0) * delta
    return jnp.where(delta == 0, first, jnp.maximum(grow, _DELTA_MIN))


def regularized_step(
    nlp, system, sigma, hold, g, delta_prev, return_factor=False, try_zero=None, extra=None,
    chunk=1.0, active=None
):  # fmt: skip
    r"""Solve $(H + \Sigma + \delta I) d = -g$ on the stage-structured `system` with the smallest
    shift $\delta$ (tried upwards eightfold from a third of `delta_prev`) for which the factor is
    finite and $d$ a descent direction; `hold` marks variables kept fixed ($d = 0$ there).
    Returns (d, delta, ok); with `ok` false, d is the steepest-descent direction $-g$.  With
    `return_factor`, also a function solving the same regularized system for another vector.

    `try_zero` (a boolean scalar; `None`: off) follows IPOPT's inertia correction (Sec. 3.1,
    IC-1 to IC-5) instead: where true, $\delta = 0$ is tried first; then $\delta_{last}/3$
    ($\delta_{last}$ = `delta_prev`, the last nonzero shift), or $10^{-4}$ when there is none;
    then eightfold increases (hundredfold without a $\delta_{last}$).  Where false, the
    schedule above (a failed line search's forced shift).

    `extra`: a second right-hand side solved with the same factor in the same substitution
    sweeps (the adaptive barrier's derivative of the step, `kdto.solvers.adaptive_barrier`):
    then also returns $-(H + \Sigma + \delta I)^{-1}$ `extra` after `ok`, at no extra depth.

    `chunk`: under `vmap`, the fraction of the batch each attempt after the first factors;
    `active`: false for a member whose result will be discarded (`kdto.solvers.shift_search`)."""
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
    rhs = g if extra is None else jnp.stack([g, extra])
    gZ, gT = jax.vmap(nlp.split)(rhs) if extra is not None else nlp.split(g)

    def attempt(ops, delta):
        system, gZ, gT, g, hold, _, _ = ops
        fac = system.factor(delta)
        if extra is None:
            dZ, dT = fac.solve(-gZ, -gT)
        else:
            dZ, dT = jax.vmap(fac.solve)(-gZ, -gT)
        d = jnp.where(hold, 0.0, nlp.join(dZ, dT) if extra is None else jax.vmap(nlp.join)(dZ, dT))
        d_g = d if extra is None else d[0]
        return jnp.all(jnp.isfinite(d_g)) & (jnp.dot(g, d_g) < 0), (d, fac)

    def schedule(ops, delta):
        return next_shift(delta, ops[5], None if try_zero is None else ops[6])

    ops = (system, gZ, gT, g, hold, delta_prev, jnp.bool_(False) if try_zero is None else try_zero)
    delta, (d, fac), ok, _ = search(
        attempt, schedule, ops, first_shift(delta_prev, try_zero), _TRIES, chunk, active
    )
    if extra is not None:
        d, d_extra = d[0], d[1]

    def resolve(r):
        """Solve the same regularized system for another right-hand side: returns -K^-1 r."""
        rZ, rT = nlp.split(r)
        xZ, xT = fac.solve(-rZ, -rT)
        return jnp.where(hold, 0.0, nlp.join(xZ, xT))

    out = (jnp.where(ok, d, -g), delta, ok)
    if return_factor:
        out = out + (resolve,)
    if extra is not None:
        out = out + (d_extra,)
    return out
