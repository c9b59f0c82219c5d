"""L-BFGS inner solver of the augmented Lagrangian (`AugmentedLagrangian(inner=LBFGS())`):
optax's L-BFGS with its zoom line search on each PHR subproblem, the bounds inside the merit
(no barrier, no linear algebra: the solver of the original design card)."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import optax
import optax.tree_utils as otu
from jaxtyping import Array

from kdto.solvers.base import InnerResult, check_positive
from kdto.solvers.base import maxabs as _maxabs


class _LBFGSCarry(eqx.Module):
    z: Array
    opt_state: optax.OptState
    value: Array
    grad: Array
    it: Array
    stop: Array


def lbfgs_minimize(fun, z0, tol, memory: int, max_steps: int, max_linesearch: int) -> InnerResult:
    """Minimize `fun` from `z0` with optax's L-BFGS and zoom line search until
    `max|grad| <= tol`, `max_steps`, or a step that fails to decrease `fun`."""
    opt = optax.lbfgs(
        memory_size=memory,
        linesearch=optax.scale_by_zoom_linesearch(
            max_linesearch_steps=max_linesearch, initial_guess_strategy="one"
        ),
    )
    v0, g0 = jax.value_and_grad(fun)(z0)

    def cond(c: _LBFGSCarry):
        return (c.it < max_steps) & (_maxabs(c.grad) > tol) & ~c.stop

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


class LBFGS(eqx.Module):
    """L-BFGS on each augmented-Lagrangian subproblem.

    - `memory`: history length; `max_steps`: iterations per subproblem; `max_linesearch`:
      zoom line-search steps per iteration.

    The penalty defaults it brings to `AugmentedLagrangian`: a weak start (10) and a large cap
    (1e8): a first-order method needs the multipliers to do most of the work."""

    memory: int = eqx.field(static=True, default=20)
    max_steps: int = eqx.field(static=True, default=3000)
    max_linesearch: int = eqx.field(static=True, default=25)

    uses_barrier: ClassVar[bool] = False
    penalty_defaults: ClassVar[tuple[float, float]] = (10.0, 1e8)

    def __check_init__(self):
        check_positive(self, "memory", "max_steps", "max_linesearch", integer=True)

    def prepare(self, nlp, z0):
        return z0

    def minimize(self, nlp, fun, z, tol, mult, mu, barrier, hold) -> InnerResult:
        return lbfgs_minimize(fun, z, tol, self.memory, self.max_steps, self.max_linesearch)
