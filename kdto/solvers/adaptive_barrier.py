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
`CalculateQualityFunction`, 2-norm-squared), over $[1, \sigma_{max}]$ when $q(1 - 0.01) >
q(1)$, else over $[\sigma_{min}, 0.99]$ (IPOPT's sides), by a two-level grid search where
IPOPT takes 8 sequential golden sections (`grid_sigma`).  The weight is capped at `InteriorPoint.barrier_init` (IPOPT's cap,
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
GRID = 8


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


def grid_sigma(q, sigma_lo_min, sigma_up_max):
    r"""The centering parameter that minimizes the quality function `q` of $\sigma$, in
    [`sigma_lo_min`, `sigma_up_max`] (the barrier weight's bounds over the mean
    complementarity, within [1e-6, 100]).  IPOPT's rule for the side (`PerformGoldenSection`):
    $[1, \sigma_{max}]$ when $q(0.99) > q(1)$, else $[\sigma_{min}, 0.99]$; on that side, two
    levels of a grid instead of IPOPT's 8 sequential golden sections: `GRID` + 1 points
    over the interval, then `GRID` + 1 over the two cells beside the best of them (spacing
    $2/$`GRID`$^2$ of the interval, 1/32, against the sections' $0.618^8 \approx 1/47$).
    Both sides' first grids and the two points at 1 are evaluated at once, so the search is
    two evaluations of `q` deep instead of 11: paper-4.1's step 129 kernels shallower
    (`benchmarks/hlo_depth.py`), for 29 evaluations instead of 13 (+6.5 % of the step's
    flops) and about as many steps per solve (`benchmarks/RESULTS.md`; `GRID` = 16 gave no
    fewer)."""
    lo_min = jnp.maximum(SIGMA_MIN, sigma_lo_min)
    up_max = jnp.minimum(SIGMA_MAX, sigma_up_max)
    one_minus = 1.0 - SIGMA_TOL
    t = jnp.linspace(0.0, 1.0, GRID + 1, dtype=jnp.result_type(lo_min))
    # The two candidate intervals, as IPOPT bounds them (an empty one is its lower end).
    down_lo, down_up = lo_min, jnp.minimum(jnp.maximum(lo_min, one_minus), up_max)
    up_lo, up_up = jnp.ones_like(lo_min), jnp.maximum(up_max, 1.0)
    ends = jnp.stack([jnp.ones_like(lo_min), one_minus * jnp.ones_like(lo_min)])
    points = jnp.concatenate([ends, down_lo + t * (down_up - down_lo), up_lo + t * (up_up - up_lo)])
    values = jax.vmap(q)(points)
    upward = values[1] > values[0]
    grid = jnp.where(upward, points[2 + GRID + 1 :], points[2 : 2 + GRID + 1])
    q_grid = jnp.where(upward, values[2 + GRID + 1 :], values[2 : 2 + GRID + 1])
    best = jnp.argmin(q_grid)
    a = grid[jnp.maximum(best - 1, 0)]
    b = grid[jnp.minimum(best + 1, GRID)]
    fine = a + t * (b - a)
    q_fine = jax.vmap(q)(fine)
    sigma = fine[jnp.argmin(q_fine)]
    # No room above 1 (sigma_up_max < 1): the upper bound, as IPOPT.
    return jnp.where(upward & (up_max <= 1.0), up_max, sigma)
