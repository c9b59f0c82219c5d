r"""kdto's former hand-written Dormand-Prince 5(4) integrator in `lax.while_loop` (jit/vmap-safe),
kept as the reference `benchmarks/ode_diffrax.py` compares diffrax against (kdto now uses
diffrax, `kdto/_continuous.py`).

It re-simulated plans in continuous time (Dormand & Prince 1980; Hairer, Norsett & Wanner,
*Solving ODEs I*, II.4-5).  The step size is controlled on the embedded 4th-order error in the
mixed norm $\mathrm{rms}(e_i / (a_{tol} + r_{tol}\max(|y_i|, |y^{new}_i|)))$.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

_C = (0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0, 1.0)
_A = (
    (),
    (1 / 5,),
    (3 / 40, 9 / 40),
    (44 / 45, -56 / 15, 32 / 9),
    (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
    (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
    (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84),
)
_B5 = (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84, 0.0)
_B4 = (5179 / 57600, 0.0, 7571 / 16695, 393 / 640, -92097 / 339200, 187 / 2100, 1 / 40)


class ODEResult(eqx.Module):
    y: Float[Array, " n"]
    steps: Int[Array, ""]
    success: Bool[Array, ""]


def _dopri_step(f, t, y, h):
    ks = []
    for i in range(7):
        yi = y
        for a, k in zip(_A[i], ks, strict=False):
            yi = yi + h * a * k
        ks.append(f(t + _C[i] * h, yi))
    y5 = y + h * sum(b * k for b, k in zip(_B5, ks, strict=True))
    err = h * sum((b5 - b4) * k for b5, b4, k in zip(_B5, _B4, ks, strict=True))
    return y5, err


def integrate(
    f: Callable,
    y0: Float[Array, " n"],
    t0,
    t1,
    rtol: float = 1e-10,
    atol: float = 1e-12,
    max_steps: int = 4096,
    h0=None,
) -> ODEResult:
    """Integrate `dy/dt = f(t, y)` from `t0` to `t1` (t1 >= t0), landing exactly on `t1`."""
    dtype = y0.dtype
    t0 = jnp.asarray(t0, dtype)
    t1 = jnp.asarray(t1, dtype)
    span = t1 - t0
    h0 = span / 16 if h0 is None else jnp.asarray(h0, dtype)

    def cond(c):
        t, y, h, n, ok = c
        return (t < t1) & (n < max_steps) & ok & (span > 0)

    def body(c):
        t, y, h, n, ok = c
        h = jnp.minimum(h, t1 - t)
        y_new, err = _dopri_step(f, t, y, h)
        scale = atol + rtol * jnp.maximum(jnp.abs(y), jnp.abs(y_new))
        en = jnp.sqrt(jnp.mean(jnp.square(err / scale)))
        en = jnp.where(jnp.isfinite(en), en, jnp.inf)
        accept = en <= 1.0
        factor = jnp.clip(0.9 * jnp.where(en > 0, en, 1e-10) ** -0.2, 0.2, 5.0)
        last = accept & (h >= t1 - t)
        t = jnp.where(last, t1, jnp.where(accept, t + h, t))
        y = jnp.where(accept, y_new, y)
        ok = jnp.all(jnp.isfinite(y)) & (h > 1e-14 * jnp.maximum(1.0, jnp.abs(t1)))
        return t, y, h * factor, n + 1, ok

    t, y, _, n, ok = jax.lax.while_loop(
        cond, body, (t0, y0, h0, jnp.zeros((), jnp.int32), jnp.bool_(True))
    )
    return ODEResult(y=y, steps=n, success=ok & ((t >= t1) | (span <= 0)))


def integrate_piecewise(
    f: Callable, y0, breakpoints: Float[Array, " K"], rtol=1e-10, atol=1e-12, max_steps=4096
) -> tuple[Float[Array, "K n"], Int[Array, ""], Bool[Array, ""]]:
    """Integrate through consecutive breakpoints, restarting the step control at each (the
    right-hand side may have kinks there).  Returns the states at every breakpoint."""

    def seg(y, ab):
        a, b = ab
        r = integrate(f, y, a, b, rtol, atol, max_steps)
        return r.y, (r.y, r.steps, r.success)

    _, (ys, steps, ok) = jax.lax.scan(seg, y0, (breakpoints[:-1], breakpoints[1:]))
    ys = jnp.concatenate([y0[None], ys], axis=0)
    return ys, jnp.sum(steps), jnp.all(ok)
