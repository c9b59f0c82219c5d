"""IPOPT's adaptive barrier update (`kdto.solvers.adaptive_barrier`): the section search
against closed-form minimizers, and the free mode's filter."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kdto.solvers import adaptive_barrier as ab


@pytest.mark.parametrize("best", [1e-3, 0.05, 0.4, 0.9, 3.0, 40.0])
def test_the_section_search_finds_the_minimizer_of_a_unimodal_quality_function(best):
    """q(sigma) = (sigma - best)^2: the search keeps to the side of 1 that q falls towards
    ([1e-6, 0.99] or [1, 100]) and ends within half its finer grid's spacing of `best`
    (2 / GRID^2 of the interval; IPOPT's 8 golden sections: 0.618^8)."""
    sigma = jax.jit(lambda: ab.grid_sigma(lambda s: (s - best) ** 2, 1e-12, 1e12))()
    width = (0.99 - 1e-6) if best < 1 else (100.0 - 1.0)
    assert abs(float(sigma) - best) <= width / ab.GRID**2 * (1 + 1e-9)


def test_the_section_search_keeps_to_the_barrier_bounds_and_to_an_end_that_is_best():
    # The minimizer outside [sigma_lo_min, sigma_up_max]: an end of the interval.
    assert float(ab.grid_sigma(lambda s: (s - 50.0) ** 2, 1e-12, 5.0)) == pytest.approx(
        5.0, rel=1e-12
    )
    # q increasing everywhere: the lower end itself (never a grid point above it).
    lo = float(ab.grid_sigma(lambda s: s, 1e-3, 1e12))
    assert lo == pytest.approx(1e-3, rel=1e-12)
    # An interval that is empty (lower bound above 0.99): the lower bound.
    assert float(ab.grid_sigma(lambda s: (s - 0.5) ** 2, 2.0, 1e12)) == pytest.approx(2.0)


def test_the_free_mode_filter_asks_each_iterate_to_improve_the_objective_or_the_violation():
    """IPOPT's obj-constr-filter: an iterate that improves neither the objective nor the
    violation of an earlier free-mode one by a margin ends the free mode, which then starts the monotone rule at 0.8 of
    the mean complementarity; an accepted iterate enters the filter and removes the rows it
    dominates."""
    empty = jnp.full((ab.REFS, 2), jnp.inf)
    args = dict(mean=jnp.float64(1e-2), beta_monotone=jnp.float64(5e-3), beta_min=1e-9,
                mu_max=jnp.float64(10.0))  # fmt: skip
    free, refs, _ = ab.mode(jnp.bool_(True), empty, 1.0, 1.0, 1.0, **args)
    assert bool(free) and refs[0].tolist() == [1.0, 1.0] and np.all(np.isinf(refs[1:]))
    # Better objective, worse violation: acceptable; both rows stay.
    free, refs, _ = ab.mode(free, refs, 0.5, 2.0, 1.0, **args)
    assert bool(free) and refs[1].tolist() == [0.5, 2.0]
    # Dominating the first row only: it leaves, the new row takes its place.
    free, refs, _ = ab.mode(free, refs, 0.9, 0.9, 1.0, **args)
    assert bool(free) and refs[0].tolist() == [0.9, 0.9] and refs[1].tolist() == [0.5, 2.0]
    # Worse in both than row 0: fixed mode from 0.8 x mean.
    fixed, same, beta = ab.mode(free, refs, 0.95, 0.95, 1.0, **args)
    assert not bool(fixed) and float(beta) == pytest.approx(0.8e-2)
    np.testing.assert_array_equal(np.asarray(same), np.asarray(refs))
    # An improvement must exceed the margin, 1e-5 x min(1, KKT error).
    short, _, _ = ab.mode(free, refs, 0.9 - 5e-6, 0.95, 1.0, **args)
    enough, _, _ = ab.mode(free, refs, 0.9 - 2e-5, 0.95, 1.0, **args)
    assert not bool(short) and bool(enough)
    # Still fixed: the monotone rule's weight.
    _, _, beta = ab.mode(jnp.bool_(False), refs, 0.95, 0.95, 1.0, **args)
    assert float(beta) == 5e-3
