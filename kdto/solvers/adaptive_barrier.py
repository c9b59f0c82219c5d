r"""IPOPT's adaptive barrier update (Nocedal, Wächter & Waltz 2009, "Adaptive barrier update
strategies for nonlinear interior methods"; IPOPT's `mu_strategy adaptive` with its default
`mu_oracle quality-function`), for `InteriorPoint(barrier_update="adaptive")`.

**The oracle.**  The primal-dual step is affine in the barrier weight: with the matrix fixed,
$d(\mu) = d_{aff} + \mu\,d_1$, $d_{aff}$ the affine-scaling step ($\mu = 0$).  Each step picks
$\mu = \sigma\bar\xi$, $\bar\xi$ the mean complementarity $s_i\nu_i$, with the centering
parameter $\sigma$ that minimizes the linear model of the KKT error after the step,

$$q(\sigma) = (1-\alpha_d)^2\frac{|r_d|^2}{n_d} + (1-\alpha_p)^2\frac{|r_p|^2}{n_p} +
\frac{|(s + \alpha_p d_s)\circ(\nu + \alpha_d d_\nu)|^2}{n_c},$$

$\alpha_p$, $\alpha_d$ the fraction-to-boundary step lengths of $d(\sigma\bar\xi)$ (IPOPT's
`CalculateQualityFunction`, 2-norm-squared), by IPOPT's golden-section search: over $[1,
\sigma_{max}]$ when $q(1 - 0.01) > q(1)$, else over $[\sigma_{min}, 0.99]$, 8 sections at
most (`golden_sigma`).  The weight is capped at `InteriorPoint.barrier_init` (IPOPT's cap,
$10^3$ times the first mean complementarity, let random-64's member 58 raise it to 61 and
crawl to the step limit in the fixed mode at 1.1; `benchmarks/RESULTS.md`).

**The globalization** (IPOPT's default `adaptive_mu_globalization obj-constr-filter`): the
oracle's free mode lasts while each iterate lowers the objective or the constraint violation
against every earlier free-mode iterate (a filter, `mode`); else the monotone rule takes over
from $\mu = 0.8\bar\xi$ until an iterate is acceptable to that filter again.  (A full filter,
64 rows, keeps its rows: the newest is not added.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

# IPOPT's defaults: filter_margin_fact (filter_max_margin 1), adaptive_mu_monotone_init_factor,
# sigma_min / sigma_max, quality_function_section_sigma_tol / _max_section_steps.
REFS = 64
FILTER_MARGIN = 1e-5
FIXED_INIT = 0.8
SIGMA_MIN = 1e-6
SIGMA_MAX = 1e2
SIGMA_TOL = 1e-2
SECTIONS = 8
_GOLD = (3.0 - 5.0**0.5) / 2.0


def mode(free, refs, f, theta, err, mean, beta_monotone, beta_min, mu_max):
    r"""The globalization (IPOPT's default `obj-constr-filter`): (free mode now, the filter of
    free-mode points, the barrier weight to use if not in free mode).  `refs`: rows $(f_i,
    \theta_i)$ of earlier free-mode iterates, +inf where none; the iterate makes progress when,
    against each, its objective or its violation, plus a margin $10^{-5}\min(1, E)$ ($E$ the
    KKT error), is not larger."""
    margin = FILTER_MARGIN * jnp.minimum(1.0, err)
    progress = jnp.all((f + margin <= refs[:, 0]) | (theta + margin <= refs[:, 1]))
    to_fixed = free & ~progress
    fixed = jnp.where(to_fixed, jnp.clip(FIXED_INIT * mean, beta_min, mu_max), beta_monotone)
    # Entries the new one dominates leave; it takes the first free row.
    dominated = (refs[:, 0] >= f) & (refs[:, 1] >= theta)
    kept = jnp.where(dominated[:, None], jnp.inf, refs)
    slot = jnp.argmax(kept[:, 0] == jnp.inf)
    added = kept.at[slot].set(jnp.stack([f, theta]))
    return progress, jnp.where(progress, added, refs), fixed


def golden_sigma(q, sigma_lo_min, sigma_up_max):
    r"""IPOPT's section search for the centering parameter (`PerformGoldenSection`): `q` the
    quality function of $\sigma$; $\sigma$ in [`sigma_lo_min`, `sigma_up_max`] (the
    barrier weight's bounds over the mean complementarity, within [1e-6, 100])."""
    lo_min = jnp.maximum(SIGMA_MIN, sigma_lo_min)
    up_max = jnp.minimum(SIGMA_MAX, sigma_up_max)
    one_minus = 1.0 - SIGMA_TOL
    q1, q1m = q(jnp.ones_like(lo_min)), q(one_minus * jnp.ones_like(lo_min))
    upward = q1m > q1
    lo = jnp.where(upward, 1.0, lo_min)
    up = jnp.where(upward, up_max, jnp.minimum(jnp.maximum(lo_min, one_minus), up_max))
    # -1: the end's value is not known yet (IPOPT's -100).
    q_lo = jnp.where(upward, q1, -1.0)
    q_up = jnp.where(upward, -1.0, q1m)
    lo0, up0 = lo, up
    m1, m2 = lo + _GOLD * (up - lo), lo + (1 - _GOLD) * (up - lo)
    qm1, qm2 = q(m1), q(m2)

    def body(_, t):
        lo, up, m1, m2, q_lo, q_up, qm1, qm2 = t
        go = (up - lo) >= SIGMA_TOL * up
        right = qm1 > qm2
        n_lo = jnp.where(right, m1, lo)
        n_up = jnp.where(right, up, m2)
        n_m1 = jnp.where(right, m2, n_lo + _GOLD * (n_up - n_lo))
        n_m2 = jnp.where(right, n_lo + (1 - _GOLD) * (n_up - n_lo), m1)
        q_new = q(jnp.where(right, n_m2, n_m1))
        new = (
            n_lo, n_up, n_m1, n_m2,
            jnp.where(right, qm1, q_lo), jnp.where(right, q_up, qm2),
            jnp.where(right, qm2, q_new), jnp.where(right, q_new, qm1),
        )  # fmt: skip
        return jax.tree_util.tree_map(lambda a, b: jnp.where(go, a, b), new, t)

    lo, up, m1, m2, q_lo, q_up, qm1, qm2 = jax.lax.fori_loop(
        0, SECTIONS, body, (lo, up, m1, m2, q_lo, q_up, qm1, qm2)
    )
    sigma = jnp.where(qm1 < qm2, m1, m2)
    qs = jnp.minimum(qm1, qm2)
    # An end that never moved is a candidate too.
    end = jnp.where(up == up0, up, lo)
    q_end = jnp.where(up == up0, q_up, q_lo)
    q_end = jnp.where(q_end < 0, q(end), q_end)
    kept = (up == up0) | (lo == lo0)
    sigma = jnp.where(kept & (q_end < qs), end, sigma)
    return jnp.where(lo0 >= up0, jnp.where(upward, up0, lo0), sigma)
