r"""Decision parameters and a free initial time, as constant states (the classic reformulation,
done here so users need not).

A static decision parameter $\theta$ (`OCP(decision_parameters=...)`) and a free initial time
$t_0$ (`OCP(t0_bounds=...)`) become extra states with $\dot\theta = 0$, $\dot t_0 = 0$, free at
both ends and bounded at the first point only (`x0_bounds`): the defects hold them constant, so
one value serves the whole trajectory.  The time is generalized to $t = t_0 + D\tau$, $\tau \in
[0, 1]$: the core problem's final time is the duration $D$, every user function is called with
the absolute time $t_0 + t$, the end functions with the final time $t_f = t_0 + D$, and
`time_bounds` bound $t_f$ (one boundary equality $t_0 + D = t_f$ for a fixed final time, two
boundary inequalities $T_{min} \le t_0 + D \le T_{max}$ for a range).

Why constant states rather than a border of the KKT matrix: the stage-banded structure that
`kdto.solvers.linear` factors stays exactly as it is (each stage block grows by the number of
parameters), so every solver, both transcriptions, `solve_batch` and the implicit gradients work
unchanged; the cost is $O(n_\theta)$ more entries per stage, small for the few scalars these
problems have.

The user's functions read the parameters from `p` under their names (`p["mass"]`) and the
initial time as `p["t0"]`, so their signatures stay as they are; `p` must then be a dict.
`lower(ocp)` builds the core `OCP` (with `layout` set), `Layout.solution` maps its `Solution`
back: the user's states only, `sol.parameters`, `sol.t0`, absolute times.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax.numpy as jnp
import numpy as np

from kdto._guess import Guess
from kdto._solution import Solution
from kdto.ocp import OCP, T0_KEY, needs_lowering

__all__ = ["Layout", "lower"]


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where the decision parameters and the initial time sit in the core problem's state
    (static: hashable, part of the compiled structure)."""

    num_states: int
    names: tuple[str, ...]
    shapes: tuple[tuple[int, ...], ...]
    guesses: tuple[float, ...]
    free_t0: bool
    t0_guess: float
    #: boundary rows the lowering appends after the user's own: equality (a fixed final time
    #: with a free t0) and inequality (a final-time range with a free t0).
    extra_equalities: int
    extra_inequalities: int

    @property
    def num_parameters(self) -> int:
        return sum(math.prod(s) for s in self.shapes)

    @property
    def num_extra(self) -> int:
        return self.num_parameters + int(self.free_t0)

    def parameters(self, xc) -> dict:
        """The parameters as a dict of arrays, from a core state (..., n_core)."""
        out, k = {}, self.num_states
        for name, shape in zip(self.names, self.shapes, strict=True):
            size = math.prod(shape)
            out[name] = xc[..., k : k + size].reshape(xc.shape[:-1] + shape)
            k += size
        return out

    def t0(self, xc):
        if not self.free_t0:
            return jnp.zeros(xc.shape[:-1], xc.dtype)
        return xc[..., self.num_states + self.num_parameters]

    def merge(self, xc, p):
        """(user state, p with the parameters and t0 under their names, t0)."""
        t0 = self.t0(xc)
        extra = self.parameters(xc)
        if self.free_t0:
            extra[T0_KEY] = t0
        return xc[..., : self.num_states], {**p, **extra}, t0

    def pad(self, x, dtype=None):
        """A user state array (..., n) with the guessed constant columns appended."""
        x = jnp.asarray(x, dtype)
        values = list(self.guesses) + ([self.t0_guess] if self.free_t0 else [])
        cols = jnp.broadcast_to(jnp.asarray(values, x.dtype), x.shape[:-1] + (len(values),))
        return jnp.concatenate([x, cols], axis=-1)

    # -- the user-level Solution of a core Solution -----------------------------------------
    def solution(self, sol, h_rows: int, b_rows: int):
        """`sol` (of the core problem) with the user's states, `parameters`, `t0` and absolute
        times; `h_rows` / `b_rows` are the core's boundary equality / inequality rows."""
        n = self.num_states
        x0c = sol.x[..., 0, :]
        t0 = self.t0(x0c)
        mult = sol.multipliers
        nh, nb = h_rows - self.extra_equalities, b_rows - self.extra_inequalities
        mult = dataclasses.replace(
            mult,
            defects=mult.defects[..., :n],
            boundary=mult.boundary[..., :nh],
            boundary_inequality=mult.boundary_inequality[..., :nb],
        )
        return dataclasses.replace(
            sol,
            t=sol.t + t0[..., None],
            x=sol.x[..., :n],
            xdot=sol.xdot[..., :n],
            T=sol.T + t0,
            t0=t0,
            parameters=self.parameters(x0c),
            multipliers=mult,
            segment_error=sol.segment_error[..., :n],
        )

    def guess(self, guess, dtype):
        """A user-level guess (None, `Guess`, user-level `Solution`) for the core problem."""
        if guess is None:
            return None
        if isinstance(guess, Solution):
            n = self.num_states
            if guess.x.shape[-1] != n:
                raise ValueError(f"guess: a Solution with {guess.x.shape[-1]} states; expected {n}")
            cols = [jnp.asarray(guess.x, dtype)]
            for name, shape in zip(self.names, self.shapes, strict=True):
                v = jnp.asarray(guess.parameters[name], dtype)
                v = v.reshape(v.shape[: v.ndim - len(shape)] + (-1,))
                cols.append(jnp.broadcast_to(v[..., None, :], guess.x.shape[:-1] + v.shape[-1:]))
            if self.free_t0:
                cols.append(jnp.broadcast_to(guess.t0[..., None, None], guess.x.shape[:-1] + (1,)))
            xc = jnp.concatenate(cols, axis=-1)
            t = guess.t - guess.t0[..., None]
            return Guess(T=guess.T - guess.t0, t=t, x=xc, u=guess.u)
        T = guess.T
        if self.free_t0:
            T = jnp.asarray(T, dtype) - self.t0_guess
        if guess.t is None:
            return Guess(T=T)
        return Guess(T=T, t=guess.t, x=self.pad(guess.x, dtype), u=guess.u)


# -- the core problem's functions: hashable wrappers, so equal OCPs share one compiled solve ----


@dataclasses.dataclass(frozen=True)
class _PointFn:
    fn: Callable
    layout: Layout
    pad: bool = False  # the dynamics: zero rates for the constant states

    def __call__(self, t, xc, u, p):
        x, pp, t0 = self.layout.merge(xc, p)
        out = self.fn(t0 + t, x, u, pp)
        if self.pad:
            out = jnp.asarray(out)
            out = jnp.concatenate([out, jnp.zeros((self.layout.num_extra,), out.dtype)])
        return out


@dataclasses.dataclass(frozen=True)
class _EndFn:
    fn: Callable | None
    layout: Layout
    #: "cost", "equality" (appends t0 + D - t_f), "inequality" (appends the final-time range)
    kind: str
    time_bounds: object = None

    def __call__(self, T, x0c, xTc, p):
        L = self.layout
        x0, pp, t0 = L.merge(x0c, p)
        xT = xTc[: L.num_states]
        tf = t0 + T
        if self.kind == "cost":
            return self.fn(tf, x0, xT, pp)
        rows = [jnp.atleast_1d(self.fn(tf, x0, xT, pp))] if self.fn is not None else []
        extra = L.extra_equalities if self.kind == "equality" else L.extra_inequalities
        if extra:
            tb = self.time_bounds(p) if callable(self.time_bounds) else self.time_bounds
            lo, hi = (jnp.asarray(b, tf.dtype) for b in tb)
            if self.kind == "equality":
                rows.append(jnp.atleast_1d(tf - lo))
            else:
                # An infinite side is a row that always holds (static shapes under jit).
                rows.append(jnp.stack([jnp.where(jnp.isfinite(lo), lo - tf, -1.0),
                                       jnp.where(jnp.isfinite(hi), tf - hi, -1.0)]))  # fmt: skip
        return jnp.concatenate([r.astype(tf.dtype) for r in rows]) if rows else None


@dataclasses.dataclass(frozen=True)
class _Padded:
    """A callable field `p -> value` (x0, xT, state bounds) padded for the constant states."""

    fn: Callable
    extra: int
    kind: str  # "state" (pads zeros: the entry is free) or "bounds" (pads -inf, +inf)

    def __call__(self, p):
        if self.kind == "state":
            v = jnp.asarray(self.fn(p))
            return jnp.concatenate([v, jnp.zeros((self.extra,), v.dtype)])
        lo, hi = self.fn(p)
        lo, hi = jnp.atleast_1d(jnp.asarray(lo)), jnp.atleast_1d(jnp.asarray(hi))
        return (jnp.concatenate([lo, jnp.full((self.extra,), -jnp.inf, lo.dtype)]),
                jnp.concatenate([hi, jnp.full((self.extra,), jnp.inf, hi.dtype)]))  # fmt: skip


def lower(ocp):
    """The core `OCP` of `ocp` (itself when there is nothing to lower)."""
    if not needs_lowering(ocp):
        return ocp
    n = ocp.num_states
    names = tuple(ocp.decision_parameters)
    specs = [ocp.decision_parameters[k] for k in names]
    shapes = tuple(tuple(np.shape(lo)) for lo, _, _ in specs)
    guesses = tuple(float(v) for _, _, g in specs for v in np.ravel(g))
    p_lo = [np.ravel(lo) for lo, _, _ in specs]
    p_hi = [np.ravel(hi) for _, hi, _ in specs]
    free_t0 = ocp.t0_bounds is not None
    t0_lo, t0_hi, t0_guess = ocp.t0_bounds if free_t0 else (0.0, 0.0, 0.0)
    tb = ocp.time_bounds
    fixed_final = free_t0 and ocp.fixed_time
    layout = Layout(
        num_states=n, names=names, shapes=shapes, guesses=guesses, free_t0=free_t0,
        t0_guess=float(t0_guess), extra_equalities=int(fixed_final),
        extra_inequalities=2 if free_t0 and not fixed_final else 0,
    )  # fmt: skip
    extra = layout.num_extra
    lo_x = np.concatenate(p_lo + ([np.array([t0_lo])] if free_t0 else []))
    hi_x = np.concatenate(p_hi + ([np.array([t0_hi])] if free_t0 else []))
    nan = np.full(extra, np.nan)

    def state(v, fixed):
        if callable(v):
            return _Padded(v, extra, "state"), tuple(fixed) + (False,) * extra
        return np.concatenate([np.asarray(v, float), nan]), None

    x0, x0_fixed = state(ocp.x0, ocp.x0_fixed)
    xT, xT_fixed = state(ocp.xT, ocp.xT_fixed)
    sb = ocp.state_bounds
    if callable(sb):
        sb = _Padded(sb, extra, "bounds")
    else:
        sb = (np.concatenate([sb[0], np.full(extra, -np.inf)]),
              np.concatenate([sb[1], np.full(extra, np.inf)]))  # fmt: skip
    x0b = ocp.x0_bounds or (np.full(n, -np.inf), np.full(n, np.inf))
    x0b = (np.concatenate([x0b[0], lo_x]), np.concatenate([x0b[1], hi_x]))
    xTb = ocp.xT_bounds
    if xTb is not None:
        xTb = (np.concatenate([xTb[0], nan]), np.concatenate([xTb[1], nan]))
    if not free_t0:
        time_bounds = tb
    elif callable(tb):
        time_bounds = (0.0, math.inf)
    else:
        time_bounds = (max(0.0, float(tb[0]) - t0_hi), float(tb[1]) - t0_lo)
    wrap = lambda fn: _PointFn(fn, layout) if fn is not None else None
    return OCP(
        dynamics=_PointFn(ocp.dynamics, layout, pad=True),
        running_cost=wrap(ocp.running_cost),
        terminal_cost=_EndFn(ocp.terminal_cost, layout, "cost")
        if ocp.terminal_cost is not None
        else None,
        path_constraints=wrap(ocp.path_constraints),
        path_equalities=wrap(ocp.path_equalities),
        boundary_constraints=_EndFn(ocp.boundary_constraints, layout, "equality", tb)
        if ocp.boundary_constraints is not None or layout.extra_equalities
        else None,
        boundary_inequalities=_EndFn(ocp.boundary_inequalities, layout, "inequality", tb)
        if ocp.boundary_inequalities is not None or layout.extra_inequalities
        else None,
        x0=x0,
        xT=xT,
        x0_fixed=x0_fixed,
        xT_fixed=xT_fixed,
        state_bounds=sb,
        control_bounds=ocp.control_bounds,
        time_bounds=time_bounds,
        x0_bounds=x0b,
        xT_bounds=xTb,
        num_states=n + extra,
        num_controls=ocp.num_controls,
        _layout=layout,
    )
