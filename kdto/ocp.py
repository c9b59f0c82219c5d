r"""The optimal-control problem: what a user writes down to pose a trajectory optimization.

$$\min_{T, x(\cdot), u(\cdot)} \; \phi(T, x(0), x(T), p) + \int_0^T L(t, x, u, p)\,dt$$

subject to

$$\dot x = f(t, x, u, p), \quad g(t, x, u, p) \le 0, \quad h(T, x(0), x(T), p) = 0,$$
$$x_{lo} \le x(t) \le x_{hi}, \quad u_{lo} \le u(t) \le u_{hi}, \quad T_{min} \le T \le T_{max},$$

and the fixed components of $x(0)$ and $x(T)$.  The initial time is 0.

This layer knows nothing about robots: the detumbling problem (`kdto.detumble`) is one client.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = ["OCP", "validate_parameters"]


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _as_vector(value, size: int | None, field: str) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim == 0:
        a = np.full((size if size is not None else 1,), float(a))
    if a.ndim != 1:
        raise ValueError(
            f"OCP field '{field}' must be a scalar or a 1-d array; got shape {a.shape}"
        )
    if size is not None and a.shape != (size,):
        raise ValueError(f"OCP field '{field}' must have shape ({size},); got {a.shape}")
    return a


def _check_bounds(lo, hi, field: str) -> None:
    lo, hi = np.asarray(lo), np.asarray(hi)
    if lo.shape != hi.shape:
        raise ValueError(f"OCP field '{field}': lower and upper bounds differ in shape")
    for name, a in (("lower", lo), ("upper", hi)):
        if np.isnan(a).any():
            raise ValueError(
                f"OCP field '{field}': {name} bound has NaN at index {np.flatnonzero(np.isnan(a)).tolist()}"
            )
    bad = np.flatnonzero(lo > hi)
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"OCP field '{field}': lower bound > upper bound at index {i} ({lo[i]} > {hi[i]})"
        )


def _check_within(x, lo, hi, field: str, bounds_field: str) -> None:
    x = np.asarray(x)
    fixed = ~np.isnan(x)
    bad = np.flatnonzero(fixed & ((x < lo) | (x > hi)))
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"OCP field '{field}': component {i} = {x[i]} lies outside '{bounds_field}' [{lo[i]}, {hi[i]}]"
        )


class OCP(eqx.Module):
    r"""An optimal-control problem (OptimTraj's problem struct, as a pytree).

    Build it with keyword arguments of exactly these names:

    - `dynamics(t, x, u, p) -> xdot`: shape (n,).
    - `running_cost(t, x, u, p) -> scalar` (optional): integrated over $[0, T]$.
    - `terminal_cost(T, x0, xT, p) -> scalar` (optional), e.g. `w1 * T`.
    - `path_constraints(t, x, u, p) -> g` (optional): meaning $g \le 0$ at every collocation
      point.
    - `boundary_constraints(T, x0, xT, p) -> h` (optional): meaning $h = 0$.
    - `x0`, `xT`: boundary states, shape (n,); NaN marks a free component; `None` leaves all
      free.  Either may also be a callable `p -> (n,)` whose value is traced, so one compiled
      solver serves every initial state; then `x0_fixed` / `xT_fixed` (static boolean masks,
      default all True) say which components are fixed.
    - `state_bounds`, `control_bounds`: `(lo, hi)` pairs of shape (n,) / (m,) or scalars;
      ±inf allowed.  Either may be a callable `p -> (lo, hi)`.
    - `time_bounds`: `(T_min, T_max)`, $0 \le T_{min} \le T_{max}$; equal values fix the final
      time.  May be a callable `p -> (T_min, T_max)` (the time is then free within them).
    - `num_states`, `num_controls` (optional): only needed when the sizes cannot be read off
      the arrays above.

    Conventions: $g \le 0$, $h = 0$; units are the user's; `p` is any pytree of arrays (`{}`
    when there are none), traced, so `jax.vmap` over `p` batches problems.  Bounds and
    boundary values may be Python floats, numpy or jax arrays.  Everything is checked here
    (shapes, NaN bounds, lo > hi, fixed boundary values outside the bounds) and raises a
    `ValueError` naming the field.
    """

    dynamics: Callable = eqx.field(static=True)
    running_cost: Callable | None = eqx.field(static=True)
    terminal_cost: Callable | None = eqx.field(static=True)
    path_constraints: Callable | None = eqx.field(static=True)
    boundary_constraints: Callable | None = eqx.field(static=True)
    x0: Any
    xT: Any
    state_bounds: Any
    control_bounds: Any
    time_bounds: Any
    num_states: int = eqx.field(static=True)
    num_controls: int = eqx.field(static=True)
    x0_fixed: tuple[bool, ...] = eqx.field(static=True)
    xT_fixed: tuple[bool, ...] = eqx.field(static=True)
    fixed_time: bool = eqx.field(static=True)

    def __init__(
        self,
        *,
        dynamics: Callable,
        running_cost: Callable | None = None,
        terminal_cost: Callable | None = None,
        path_constraints: Callable | None = None,
        boundary_constraints: Callable | None = None,
        x0=None,
        xT=None,
        state_bounds=None,
        control_bounds=None,
        time_bounds=(0.0, math.inf),
        num_states: int | None = None,
        num_controls: int | None = None,
        x0_fixed=None,
        xT_fixed=None,
    ):
        for name, fn in (
            ("dynamics", dynamics),
            ("running_cost", running_cost),
            ("terminal_cost", terminal_cost),
            ("path_constraints", path_constraints),
            ("boundary_constraints", boundary_constraints),
        ):
            if fn is not None and not callable(fn):
                raise ValueError(f"OCP field '{name}' must be callable; got {type(fn).__name__}")
        if dynamics is None:
            raise ValueError("OCP field 'dynamics' is required")

        n = num_states
        for v in (x0, xT):
            if v is not None and not callable(v) and np.ndim(v) == 1:
                n = n or np.shape(v)[0]
        if n is None and state_bounds is not None and not callable(state_bounds):
            for b in state_bounds:
                if np.ndim(b) == 1:
                    n = np.shape(b)[0]
        if n is None:
            raise ValueError("OCP: cannot infer the number of states; pass 'num_states'")
        m = num_controls
        if m is None and control_bounds is not None and not callable(control_bounds):
            for b in control_bounds:
                if np.ndim(b) == 1:
                    m = np.shape(b)[0]
        if m is None:
            if control_bounds is None or callable(control_bounds):
                raise ValueError("OCP: cannot infer the number of controls; pass 'num_controls'")
            m = 1

        def boundary(v, field, mask):
            if mask is not None and not callable(v):
                raise ValueError(f"OCP: '{field}_fixed' is only for a callable '{field}'")
            if v is None:
                return np.full(n, np.nan), (False,) * n
            if callable(v):
                mask = (
                    (True,) * n
                    if mask is None
                    else tuple(bool(b) for b in np.asarray(mask).ravel())
                )
                if len(mask) != n:
                    raise ValueError(f"OCP field '{field}_fixed' must have {n} entries")
                return v, mask
            a = _as_vector(v, n, field)
            return a, tuple(bool(b) for b in ~np.isnan(a))

        def bounds(v, size, field):
            if v is None:
                return (np.full(size, -np.inf), np.full(size, np.inf))
            if callable(v):
                return v
            if not isinstance(v, tuple | list) or len(v) != 2:
                raise ValueError(f"OCP field '{field}' must be a pair (lo, hi)")
            lo, hi = _as_vector(v[0], size, field), _as_vector(v[1], size, field)
            _check_bounds(lo, hi, field)
            return (lo, hi)

        x0v, x0_fixed = boundary(x0, "x0", x0_fixed)
        xTv, xT_fixed = boundary(xT, "xT", xT_fixed)
        sb = bounds(state_bounds, n, "state_bounds")
        cb = bounds(control_bounds, m, "control_bounds")
        if callable(time_bounds):
            tb, fixed_time = time_bounds, False
        else:
            if not isinstance(time_bounds, tuple | list) or len(time_bounds) != 2:
                raise ValueError("OCP field 'time_bounds' must be a pair (T_min, T_max)")
            t_lo, t_hi = (float(np.asarray(t)) for t in time_bounds)
            if math.isnan(t_lo) or math.isnan(t_hi):
                raise ValueError("OCP field 'time_bounds' has NaN")
            if t_lo < 0:
                raise ValueError(f"OCP field 'time_bounds': T_min must be >= 0; got {t_lo}")
            if t_lo > t_hi:
                raise ValueError(f"OCP field 'time_bounds': T_min > T_max ({t_lo} > {t_hi})")
            if t_hi <= 0:
                raise ValueError(f"OCP field 'time_bounds': T_max must be > 0; got {t_hi}")
            fixed_time = t_lo == t_hi
            tb = (np.float64(t_lo), np.float64(t_hi))
        if not callable(sb):
            for v, field in ((x0v, "x0"), (xTv, "xT")):
                if not callable(v):
                    _check_within(v, sb[0], sb[1], field, "state_bounds")

        self.dynamics = dynamics
        self.running_cost = running_cost
        self.terminal_cost = terminal_cost
        self.path_constraints = path_constraints
        self.boundary_constraints = boundary_constraints
        self.x0 = x0v
        self.xT = xTv
        self.state_bounds = sb
        self.control_bounds = cb
        self.time_bounds = tb
        self.num_states = int(n)
        self.num_controls = int(m)
        self.x0_fixed = x0_fixed
        self.xT_fixed = xT_fixed
        self.fixed_time = bool(fixed_time)

    # -- values, evaluated with the parameters (callables resolved) --------------------------
    def resolve(self, p, dtype=None) -> ResolvedOCP:
        """Evaluate every callable field at `p` and return arrays of `dtype`."""
        dtype = dtype or jnp.asarray(1.0).dtype
        call = lambda v: v(p) if callable(v) else v
        arr = lambda v: jnp.asarray(v, dtype)
        x0 = jnp.where(jnp.asarray(self.x0_fixed), arr(call(self.x0)), jnp.nan)
        xT = jnp.where(jnp.asarray(self.xT_fixed), arr(call(self.xT)), jnp.nan)
        slo, shi = call(self.state_bounds)
        clo, chi = call(self.control_bounds)
        tlo, thi = call(self.time_bounds)
        return ResolvedOCP(
            x0=x0,
            xT=xT,
            state_lo=jnp.broadcast_to(arr(slo), (self.num_states,)),
            state_hi=jnp.broadcast_to(arr(shi), (self.num_states,)),
            control_lo=jnp.broadcast_to(arr(clo), (self.num_controls,)),
            control_hi=jnp.broadcast_to(arr(chi), (self.num_controls,)),
            T_min=arr(tlo),
            T_max=arr(thi),
        )


class ResolvedOCP(eqx.Module):
    """The numeric fields of an `OCP` at one parameter value (all arrays)."""

    x0: Float[Array, " n"]
    xT: Float[Array, " n"]
    state_lo: Float[Array, " n"]
    state_hi: Float[Array, " n"]
    control_lo: Float[Array, " m"]
    control_hi: Float[Array, " m"]
    T_min: Float[Array, ""]
    T_max: Float[Array, ""]


def _leaf_paths(p):
    leaves, _ = jax.tree_util.tree_flatten_with_path(p)
    return [(jax.tree_util.keystr(k) or "p", v) for k, v in leaves]


def validate_parameters(ocp: OCP, p, batched: bool = False) -> None:
    """Python-side checks before jit: NaN parameters, and the callable fields' values (shapes,
    lo > hi, fixed boundary states outside the bounds).  Skipped for traced values.

    With `batched=True` every leaf has a leading batch axis and each element is checked.
    """
    paths = _leaf_paths(p)
    for name, v in paths:
        if not _is_concrete(v):
            return
        a = np.asarray(v)
        if a.dtype.kind in "fc" and np.isnan(a).any():
            idx = np.argwhere(np.isnan(a))[0].tolist()
            raise ValueError(f"parameter {name} contains NaN (at index {idx})")
    if batched:
        sizes = {np.shape(v)[0] for _, v in paths if np.ndim(v) > 0}
        if len(sizes) > 1:
            raise ValueError(
                f"batched parameters must share the leading axis; got sizes {sorted(sizes)}"
            )
        if not sizes:
            return
        (b,) = sizes
        for i in range(b):
            validate_parameters(ocp, jax.tree_util.tree_map(lambda v: v[i], p), batched=False)
        return
    if not any(
        callable(v) for v in (ocp.x0, ocp.xT, ocp.state_bounds, ocp.control_bounds, ocp.time_bounds)
    ):
        return
    n, m = ocp.num_states, ocp.num_controls
    # Check the raw values: `resolve` broadcasts them (a wrong size fails there with a bare
    # broadcasting error, and a (1,) one would pass silently).
    for field, size in (("x0", n), ("xT", n)):
        if callable(getattr(ocp, field)):
            shape = np.shape(getattr(ocp, field)(p))
            if shape != (size,):
                raise ValueError(
                    f"OCP field '{field}' evaluated at p has shape {shape}, expected ({size},)"
                )
    for field, size in (("state_bounds", n), ("control_bounds", m)):
        if callable(getattr(ocp, field)):
            for side, b in zip(("lower", "upper"), getattr(ocp, field)(p), strict=True):
                if np.ndim(b) != 0 and np.shape(b) != (size,):
                    raise ValueError(
                        f"OCP field '{field}' evaluated at p: {side} bound has shape {np.shape(b)}, "
                        f"expected () or ({size},)"
                    )
    r = ocp.resolve(p, jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    slo, shi = np.asarray(r.state_lo), np.asarray(r.state_hi)
    _check_bounds(slo, shi, "state_bounds")
    _check_bounds(np.asarray(r.control_lo), np.asarray(r.control_hi), "control_bounds")
    tlo, thi = float(r.T_min), float(r.T_max)
    if not (0 <= tlo <= thi) or thi <= 0:
        raise ValueError(f"OCP field 'time_bounds' evaluated at p is invalid: ({tlo}, {thi})")
    for field, v in (("x0", r.x0), ("xT", r.xT)):
        a = np.asarray(v)
        fixed = np.asarray(getattr(ocp, f"{field}_fixed"))
        if callable(getattr(ocp, field)) and np.isnan(a[fixed]).any():
            raise ValueError(f"OCP field '{field}' evaluated at p has NaN in a fixed component")
        _check_within(a, slo, shi, field, "state_bounds")
