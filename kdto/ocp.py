r"""The optimal-control problem: what a user writes down to pose a trajectory optimization.

$$\min_{T, x(\cdot), u(\cdot)} \; \phi(T, x(0), x(T), p) + \int_0^T L(t, x, u, p)\,dt$$

subject to

$$\dot x = f(t, x, u, p), \quad g(t, x, u, p) \le 0, \quad e(t, x, u, p) = 0, \quad
h(T, x(0), x(T), p) = 0, \quad b(T, x(0), x(T), p) \le 0,$$
$$x_{lo} \le x(t) \le x_{hi}, \quad u_{lo} \le u(t) \le u_{hi}, \quad T_{min} \le T \le T_{max},
\quad x^0_{lo} \le x(0) \le x^0_{hi}, \quad x^T_{lo} \le x(T) \le x^T_{hi},$$

and the fixed components of $x(0)$ and $x(T)$.  The initial time is 0 unless `t0_bounds`
frees it; static `decision_parameters` are optimized with the trajectory (both by
`kdto._augment`, as constant states).

This layer knows nothing about robots: the detumbling problem (`kdto.detumble.problem`) is one client.
"""

from __future__ import annotations

import collections
import collections.abc
import math
from collections.abc import Callable, Mapping
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = ["OCP", "validate_functions", "validate_parameters"]


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _traced_hint(field: str) -> str:
    return (
        f"OCP field '{field}' is a traced array (the OCP was built inside jax.grad / jit / vmap "
        "from a traced value). The OCP's arrays are fixed problem data; pass the value through "
        f"the parameters instead: {field}=lambda p: p['{field}'] and solve(ocp, {{'{field}': ...}})"
    )


def _real_array(value, field: str) -> np.ndarray:
    """`value` as a float64 numpy array; complex values and traced arrays raise a `ValueError`
    naming the field (numpy would cut the first to their real part and fail on the second)."""
    if isinstance(value, jax.core.Tracer) or any(
        isinstance(v, jax.core.Tracer) for v in jax.tree_util.tree_leaves(value)
    ):
        raise ValueError(_traced_hint(field))
    try:
        a = np.asarray(value)
    except (TypeError, ValueError) as e:
        raise ValueError(f"OCP field '{field}' is not a numeric array: {e}") from e
    if a.dtype.kind == "c":
        raise ValueError(f"OCP field '{field}' must be real; got a complex array")
    if a.dtype.kind not in "biuf":
        raise ValueError(f"OCP field '{field}' must be a real numeric array; got dtype {a.dtype}")
    return a.astype(np.float64)


def _as_vector(value, size: int | None, field: str) -> np.ndarray:
    a = _real_array(value, field)
    if a.ndim == 0:
        a = np.full((size if size is not None else 1,), float(a))
    if a.ndim != 1:
        raise ValueError(
            f"OCP field '{field}' must be a scalar or a 1-d array; got shape {a.shape}"
        )
    if size is not None and a.shape != (size,):
        raise ValueError(f"OCP field '{field}' must have shape ({size},); got {a.shape}")
    return a


def _check_boundary_finite(a, field: str, where: str = "") -> None:
    """Boundary values: finite, or NaN for a free component (inf means nothing here)."""
    a = np.asarray(a)
    bad = np.flatnonzero(np.isinf(a))
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"OCP field '{field}'{where}: component {i} = {a[i]} is not finite (boundary values "
            "must be finite; NaN marks a free component)"
        )


def _check_bounds(lo, hi, field: str) -> None:
    lo, hi = np.asarray(lo), np.asarray(hi)
    if lo.shape != hi.shape:
        raise ValueError(f"OCP field '{field}': lower and upper bounds differ in shape")
    for name, a in (("lower", lo), ("upper", hi)):
        if np.isnan(a).any():
            raise ValueError(
                f"OCP field '{field}': {name} bound has NaN at index {np.flatnonzero(np.isnan(a)).tolist()}"
            )
    # inf only where it means "unbounded": -inf below, +inf above.
    for name, a, wrong in (("lower", lo, np.inf), ("upper", hi, -np.inf)):
        bad = np.flatnonzero(a == wrong)
        if bad.size:
            raise ValueError(
                f"OCP field '{field}': {name} bound is {wrong} at index {bad.tolist()} (use "
                f"{-wrong} for an unbounded side)"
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
    - `path_equalities(t, x, u, p) -> e` (optional): meaning $e = 0$ at every collocation
      point (e.g. motion on a surface); at most as many rows as there are controls make sense.
    - `boundary_constraints(T, x0, xT, p) -> h` (optional): meaning $h = 0$.
    - `boundary_inequalities(T, x0, xT, p) -> b` (optional): meaning $b \le 0$ (e.g. land
      inside a ball, $|x(T) - c|^2 - r^2 \le 0$).
    - `x0`, `xT`: boundary states, shape (n,); NaN marks a free component; `None` leaves all
      free.  Either may also be a callable `p -> (n,)` whose value is traced, so one compiled
      solver serves every initial state; then `x0_fixed` / `xT_fixed` (static boolean masks,
      default all True) say which components are fixed.
    - `state_bounds`, `control_bounds`: `(lo, hi)` pairs of shape (n,) / (m,) or scalars;
      ±inf allowed.  Either may be a callable `p -> (lo, hi)`.
    - `x0_bounds`, `xT_bounds` (optional): `(lo, hi)` pairs of shape (n,) bounding the initial
      and final states (the free components; a fixed component must lie inside); NaN or ±inf
      marks an unbounded side.  They add to `state_bounds` at the first and last point.
    - `time_bounds`: `(T_min, T_max)`, $0 \le T_{min} \le T_{max}$; equal values fix the final
      time.  May be a callable `p -> (T_min, T_max)` (the time is then free within them).
    - `decision_parameters` (optional): `{"name": (lower, upper, guess)}`, static parameters
      optimized with the trajectory (scalars or 1-d arrays; ±inf bounds allowed).  The
      functions read them from `p` under their names (`p["mass"]`), so `p` must be a dict; the
      callable fields (`x0`, bounds) do not see them.  The solution reports them as
      `sol.parameters["name"]`.
    - `t0_bounds` (optional): `(lo, hi)` or `(lo, hi, guess)`: a free initial time in
      $[lo, hi]$ (finite).  Then `time_bounds` bound the *final* time, the functions get
      absolute times, the initial time is `p["t0"]` to them and `sol.t0` after the solve, and a
      `Guess`'s `T` is the final time (its `t` counted from the initial time).
    - `num_states`, `num_controls` (optional): only needed when the sizes cannot be read off
      the arrays above.

    Conventions: $g \le 0$, $h = 0$; units are the user's; `p` is any pytree of arrays (`{}`
    when there are none), traced, so `jax.vmap` over `p` batches problems.  Bounds and
    boundary values may be Python floats, numpy or jax arrays.  Everything is checked here
    (shapes, real values, NaN bounds, inf only on the unbounded side of a bound, finite
    boundary values and T_min, lo > hi, fixed boundary values outside the bounds, sizes >= 1)
    and raises a `ValueError` naming the field.  The functions are checked by `kdto.solve`
    before it compiles anything (`validate_functions`: output shapes and dtypes with
    `jax.eval_shape` at the shapes of `p`, missing keys of `p`).  Values that should change
    under `jax.grad` / `vmap` go in `p`, not in the OCP's arrays or closures.
    """

    dynamics: Callable = eqx.field(static=True)
    running_cost: Callable | None = eqx.field(static=True)
    terminal_cost: Callable | None = eqx.field(static=True)
    path_constraints: Callable | None = eqx.field(static=True)
    path_equalities: Callable | None = eqx.field(static=True)
    boundary_constraints: Callable | None = eqx.field(static=True)
    boundary_inequalities: Callable | None = eqx.field(static=True)
    x0: Any
    xT: Any
    state_bounds: Any
    control_bounds: Any
    time_bounds: Any
    x0_bounds: Any
    xT_bounds: Any
    num_states: int = eqx.field(static=True)
    num_controls: int = eqx.field(static=True)
    x0_fixed: tuple[bool, ...] = eqx.field(static=True)
    xT_fixed: tuple[bool, ...] = eqx.field(static=True)
    fixed_time: bool = eqx.field(static=True)
    decision_parameters: dict
    t0_bounds: tuple[float, float, float] | None = eqx.field(static=True)
    layout: Any = eqx.field(static=True)

    def __init__(
        self,
        *,
        dynamics: Callable,
        running_cost: Callable | None = None,
        terminal_cost: Callable | None = None,
        path_constraints: Callable | None = None,
        path_equalities: Callable | None = None,
        boundary_constraints: Callable | None = None,
        boundary_inequalities: Callable | None = None,
        x0=None,
        xT=None,
        state_bounds=None,
        control_bounds=None,
        time_bounds=(0.0, math.inf),
        x0_bounds=None,
        xT_bounds=None,
        num_states: int | None = None,
        num_controls: int | None = None,
        x0_fixed=None,
        xT_fixed=None,
        decision_parameters=None,
        t0_bounds=None,
        _layout=None,
    ):
        for name, fn in (
            ("dynamics", dynamics),
            ("running_cost", running_cost),
            ("terminal_cost", terminal_cost),
            ("path_constraints", path_constraints),
            ("path_equalities", path_equalities),
            ("boundary_constraints", boundary_constraints),
            ("boundary_inequalities", boundary_inequalities),
        ):
            if fn is not None and not callable(fn):
                raise ValueError(f"OCP field '{name}' must be callable; got {type(fn).__name__}")
        if dynamics is None:
            raise ValueError("OCP field 'dynamics' is required")

        for name, v in (("num_states", num_states), ("num_controls", num_controls)):
            if v is not None and (
                isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1
            ):
                raise ValueError(f"OCP field '{name}' must be an integer >= 1; got {v!r}")
        # The number of states: `num_states`, else the length most array fields agree on (so
        # the odd one out is the field an error names).
        lengths = [
            (field, np.shape(v)[0])
            for field, v in (("x0", x0), ("xT", xT))
            if v is not None and not callable(v) and np.ndim(v) == 1
        ]
        for field, v in (
            ("state_bounds", state_bounds),
            ("x0_bounds", x0_bounds),
            ("xT_bounds", xT_bounds),
        ):
            if isinstance(v, tuple | list):
                sides = [np.shape(b)[0] for b in v if np.ndim(b) == 1]
                lengths += [(field, sides[0])] if sides else []
        n = num_states
        if n is None and lengths:
            votes = collections.Counter(size for _, size in lengths)
            best = max(votes.values())
            # Ties go to the first field in the order x0, xT, state_bounds.
            tied = [size for size in dict.fromkeys(s for _, s in lengths) if votes[size] == best]
            given = dict(lengths)
            if len(tied) > 1 and {given.get("x0"), given.get("xT")} == set(tied):
                a, b = given["x0"], given["xT"]
                raise ValueError(
                    f"OCP fields 'x0' and 'xT' disagree in length: 'x0' has shape ({a},), so "
                    f"'xT' must have shape ({a},); got ({b},) (pass 'num_states' to say which "
                    "is right)"
                )
            n = tied[0]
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
            _check_boundary_finite(a, field)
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
            t_lo, t_hi = (_real_array(t, "time_bounds") for t in time_bounds)
            if t_lo.ndim or t_hi.ndim:
                raise ValueError(
                    f"OCP field 'time_bounds' must hold two scalars; got shapes {t_lo.shape}, "
                    f"{t_hi.shape}"
                )
            t_lo, t_hi = float(t_lo), float(t_hi)
            if math.isnan(t_lo) or math.isnan(t_hi):
                raise ValueError("OCP field 'time_bounds' has NaN")
            if not math.isfinite(t_lo):
                raise ValueError(f"OCP field 'time_bounds': T_min must be finite; got {t_lo}")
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
        end_bounds = {}
        for field, v, xv in (("x0_bounds", x0_bounds, x0v), ("xT_bounds", xT_bounds, xTv)):
            if v is None:
                end_bounds[field] = None
                continue
            if not isinstance(v, tuple | list) or len(v) != 2:
                raise ValueError(f"OCP field '{field}' must be a pair (lo, hi)")
            lo, hi = _as_vector(v[0], n, field), _as_vector(v[1], n, field)
            # NaN (or the infinity of the unbounded side) means unbounded.
            lo = np.where(np.isnan(lo), -np.inf, lo)
            hi = np.where(np.isnan(hi), np.inf, hi)
            _check_bounds(lo, hi, field)
            if not callable(xv):
                _check_within(xv, lo, hi, field[:2], field)
            end_bounds[field] = (lo, hi)

        self.dynamics = dynamics
        self.running_cost = running_cost
        self.terminal_cost = terminal_cost
        self.path_constraints = path_constraints
        self.path_equalities = path_equalities
        self.boundary_constraints = boundary_constraints
        self.boundary_inequalities = boundary_inequalities
        self.x0 = x0v
        self.xT = xTv
        self.state_bounds = sb
        self.control_bounds = cb
        self.time_bounds = tb
        self.x0_bounds = end_bounds["x0_bounds"]
        self.xT_bounds = end_bounds["xT_bounds"]
        self.num_states = int(n)
        self.num_controls = int(m)
        self.x0_fixed = x0_fixed
        self.xT_fixed = xT_fixed
        self.fixed_time = bool(fixed_time)
        self.decision_parameters = _decision_parameters(decision_parameters)
        self.t0_bounds = _t0_bounds(t0_bounds, tb, self.decision_parameters)
        self.layout = _layout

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
        n = self.num_states
        ends = {}
        for name, b in (("x0", self.x0_bounds), ("xT", self.xT_bounds)):
            lo, hi = b if b is not None else (-jnp.inf, jnp.inf)
            ends[name] = (jnp.broadcast_to(arr(lo), (n,)), jnp.broadcast_to(arr(hi), (n,)))
        return ResolvedOCP(
            x0=x0,
            xT=xT,
            state_lo=jnp.broadcast_to(arr(slo), (self.num_states,)),
            state_hi=jnp.broadcast_to(arr(shi), (self.num_states,)),
            control_lo=jnp.broadcast_to(arr(clo), (self.num_controls,)),
            control_hi=jnp.broadcast_to(arr(chi), (self.num_controls,)),
            T_min=arr(tlo),
            T_max=arr(thi),
            x0_lo=ends["x0"][0],
            x0_hi=ends["x0"][1],
            xT_lo=ends["xT"][0],
            xT_hi=ends["xT"][1],
        )


def _decision_parameters(spec) -> dict:
    """`{name: (lower, upper, guess)}` checked, as numpy arrays of one shape per name."""
    if spec is None:
        return {}
    field = "decision_parameters"
    if not isinstance(spec, collections.abc.Mapping):
        raise ValueError(f"OCP field '{field}' must be a dict name -> (lower, upper, guess)")
    out = {}
    for name, v in spec.items():
        where = f"OCP field '{field}' entry {name!r}"
        if not isinstance(name, str) or not name.isidentifier():
            raise ValueError(f"OCP field '{field}': names must be identifiers; got {name!r}")
        if not isinstance(v, tuple | list) or len(v) != 3:
            raise ValueError(f"{where} must be a triple (lower, upper, guess)")
        lo, hi, guess = (_real_array(a, f"{field}[{name!r}]") for a in v)
        try:
            shape = np.broadcast_shapes(lo.shape, hi.shape, guess.shape)
        except ValueError:
            raise ValueError(f"{where}: lower, upper and guess differ in shape") from None
        if len(shape) > 1:
            raise ValueError(f"{where}: a scalar or a 1-d array, got shape {shape}")
        lo, hi, guess = (np.broadcast_to(a, shape).copy() for a in (lo, hi, guess))
        _check_bounds(lo.ravel(), hi.ravel(), f"{field}[{name!r}]")
        if not np.all(np.isfinite(guess)):
            raise ValueError(f"{where}: the guess must be finite; got {guess}")
        if np.any((guess < lo) | (guess > hi)):
            raise ValueError(f"{where}: the guess {guess} lies outside [{lo}, {hi}]")
        out[name] = (lo, hi, guess)
    return out


def _t0_bounds(spec, time_bounds, params):
    """`(lo, hi, guess)` of a free initial time, checked against the final-time bounds."""
    if spec is None:
        return None
    field = "t0_bounds"
    if not isinstance(spec, tuple | list) or len(spec) not in (2, 3):
        raise ValueError(f"OCP field '{field}' must be a pair (lo, hi) or a triple (lo, hi, guess)")
    vals = [_real_array(a, field) for a in spec]
    if any(v.ndim for v in vals):
        raise ValueError(f"OCP field '{field}' must hold scalars")
    lo, hi = float(vals[0]), float(vals[1])
    guess = float(vals[2]) if len(vals) == 3 else 0.5 * (lo + hi)
    if not (math.isfinite(lo) and math.isfinite(hi) and math.isfinite(guess)):
        raise ValueError(f"OCP field '{field}' must be finite; got {tuple(spec)}")
    if lo > hi or not lo <= guess <= hi:
        raise ValueError(f"OCP field '{field}': need lo <= guess <= hi; got {(lo, hi, guess)}")
    if "t0" in params:
        raise ValueError("OCP field 'decision_parameters': the name 't0' is the initial time's")
    if not callable(time_bounds) and lo >= float(time_bounds[1]):
        raise ValueError(
            f"OCP field '{field}': the initial time's lower bound {lo} must lie below the final "
            f"time's upper bound (time_bounds[1] = {float(time_bounds[1])})"
        )
    return (lo, hi, guess)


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
    x0_lo: Float[Array, " n"]
    x0_hi: Float[Array, " n"]
    xT_lo: Float[Array, " n"]
    xT_hi: Float[Array, " n"]


# -- decision parameters and a free initial time (lowered to constant states by kdto._augment) --

#: The key under which the user's functions find a free initial time in `p`.
T0_KEY = "t0"


def needs_lowering(ocp) -> bool:
    return ocp.layout is None and (bool(ocp.decision_parameters) or ocp.t0_bounds is not None)


def check_parameters(ocp, p) -> None:
    """`p` of an OCP with decision parameters or a free t0: a dict without those names."""
    if not needs_lowering(ocp):
        return
    if not isinstance(p, Mapping):
        raise ValueError(
            "an OCP with decision_parameters or t0_bounds needs p to be a dict (the parameters "
            f"are passed to its functions under their names); got {type(p).__name__}"
        )
    taken = set(ocp.decision_parameters) | ({T0_KEY} if ocp.t0_bounds is not None else set())
    clash = sorted(taken & set(p))
    if clash:
        raise ValueError(
            f"p has the key(s) {clash}, which the OCP optimizes (decision_parameters / t0_bounds); "
            "remove them from p"
        )


def parameter_specs(ocp, dtype) -> dict:
    """ShapeDtypeStructs of what `lower` adds to `p` (for `validate_functions`)."""
    out = {
        name: jax.ShapeDtypeStruct(np.shape(lo), dtype)
        for name, (lo, _, _) in ocp.decision_parameters.items()
    }
    if ocp.t0_bounds is not None:
        out[T0_KEY] = jax.ShapeDtypeStruct((), dtype)
    return out


def _leaf_paths(p):
    leaves, _ = jax.tree_util.tree_flatten_with_path(p)
    return [(jax.tree_util.keystr(k) or "p", v) for k, v in leaves]


def _leaf_kind(v) -> str:
    try:
        return jnp.result_type(v).kind
    except TypeError:
        return "O"


def validate_parameters(ocp: OCP, p, batched: bool = False, dtype=None) -> None:
    """Python-side checks before jit, each raising a `ValueError` that names the field: real
    parameters without NaN, the user functions' output shapes and dtypes (`validate_functions`,
    with `jax.eval_shape`, so also for traced `p`), and the callable fields' values at `p`
    (lo > hi, non-finite boundary values, fixed boundary states outside the bounds; skipped
    for traced values).

    With `batched=True` every leaf has a leading batch axis and each element is checked.
    `dtype` is the solve's floating dtype (default: float64 under x64, else float32).
    """
    paths = _leaf_paths(p)
    for name, v in paths:
        if _leaf_kind(v) == "c":
            raise ValueError(
                f"parameter {name} is complex ({jnp.result_type(v)}); kdto needs real parameters"
            )
    concrete = all(_is_concrete(v) for _, v in paths)
    if concrete:
        for name, v in paths:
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
        member = jax.tree_util.tree_map(
            lambda v: (
                jax.ShapeDtypeStruct(np.shape(v)[1:], jnp.result_type(v)) if np.ndim(v) > 0 else v
            ),
            p,
        )
        validate_functions(ocp, member, dtype)
        if concrete and _has_callable_fields(ocp):
            # One vmapped evaluation, then numpy per member: evaluating each member eagerly
            # dispatched ~100 small ops per member (~50 s for 4,096 members on the CPU, ~100
            # s on a GPU, before the solve started).
            axes = jax.tree_util.tree_map(lambda v: 0 if np.ndim(v) > 0 else None, p)
            rb = jax.device_get(jax.vmap(lambda q: ocp.resolve(q, _float()), in_axes=(axes,))(p))
            (b,) = sizes
            for i in range(b):
                try:
                    _check_resolved(ocp, jax.tree_util.tree_map(lambda a: a[i], rb))
                except ValueError as e:
                    raise ValueError(f"{e} (batch member {i})") from None
        return
    validate_functions(ocp, p, dtype)
    if concrete:
        _check_values(ocp, p)


def _has_callable_fields(ocp: OCP) -> bool:
    fields = (ocp.x0, ocp.xT, ocp.state_bounds, ocp.control_bounds, ocp.time_bounds)
    return any(callable(v) for v in fields)


def _float():
    return jnp.float64 if jax.config.jax_enable_x64 else jnp.float32


def _check_values(ocp: OCP, p) -> None:
    """The callable fields' values at a concrete `p` (shapes are `validate_functions`' job)."""
    if _has_callable_fields(ocp):
        _check_resolved(ocp, jax.device_get(ocp.resolve(p, _float())))


def _check_resolved(ocp: OCP, r: ResolvedOCP) -> None:
    """`_check_values` on the resolved fields (host arrays)."""
    slo, shi = np.asarray(r.state_lo), np.asarray(r.state_hi)
    _check_bounds(slo, shi, "state_bounds")
    _check_bounds(np.asarray(r.control_lo), np.asarray(r.control_hi), "control_bounds")
    tlo, thi = float(r.T_min), float(r.T_max)
    if not (0 <= tlo <= thi) or thi <= 0 or not math.isfinite(tlo):
        raise ValueError(f"OCP field 'time_bounds' evaluated at p is invalid: ({tlo}, {thi})")
    for field, v in (("x0", r.x0), ("xT", r.xT)):
        a = np.asarray(v)
        fixed = np.asarray(getattr(ocp, f"{field}_fixed"))
        if callable(getattr(ocp, field)):
            if np.isnan(a[fixed]).any():
                raise ValueError(f"OCP field '{field}' evaluated at p has NaN in a fixed component")
            _check_boundary_finite(a, field, " evaluated at p")
        _check_within(a, slo, shi, field, "state_bounds")


# -- the user functions, checked once per problem structure with jax.eval_shape ---------------

_VALIDATED: collections.OrderedDict = collections.OrderedDict()
_VALIDATED_MAX = 256

_SIGNATURES = {
    "dynamics": "dynamics(t, x, u, p)",
    "running_cost": "running_cost(t, x, u, p)",
    "path_constraints": "path_constraints(t, x, u, p)",
    "path_equalities": "path_equalities(t, x, u, p)",
    "terminal_cost": "terminal_cost(T, x0, xT, p)",
    "boundary_constraints": "boundary_constraints(T, x0, xT, p)",
    "boundary_inequalities": "boundary_inequalities(T, x0, xT, p)",
}


def _spec_of(v, dtype):
    """A leaf of p as the solve sees it: floating leaves cast to the solve's dtype and traced;
    Python ints and bools stay static values, as under the solve's `eqx.filter_jit`."""
    if isinstance(v, bool | int):
        return v
    if isinstance(v, jax.ShapeDtypeStruct) or eqx.is_array_like(v):
        dt = jnp.result_type(v)
        return jax.ShapeDtypeStruct(np.shape(v), dtype if jnp.issubdtype(dt, jnp.floating) else dt)
    return v


def _describe(tree) -> str:
    def one(v):
        if isinstance(v, jax.ShapeDtypeStruct):
            return f"{v.dtype}{list(v.shape)}"
        return type(v).__name__

    return str(jax.tree_util.tree_map(one, tree)).replace("'", "")


def _all_keys(tree) -> set:
    keys = set()

    def visit(t):
        if isinstance(t, dict):
            keys.update(t.keys())
            for v in t.values():
                visit(v)
        elif isinstance(t, list | tuple):
            for v in t:
                visit(v)

    visit(tree)
    return keys


def _eval(field: str, fn, args, p_spec, call: str):
    try:
        return eqx.filter_eval_shape(fn, *args)
    except KeyError as e:
        key = e.args[0] if e.args else None
        if not _is_hashable(key) or key not in _all_keys(p_spec):
            have = sorted(map(repr, _all_keys(p_spec)))
            raise ValueError(
                f"OCP field '{field}' reads the key {key!r}, which p does not have (p's keys: "
                f"{', '.join(have) or 'none'}); pass it in p, e.g. solve(ocp, {{{key!r}: ...}})"
            ) from e
        raise _call_error(field, call, args, e) from e
    except Exception as e:
        raise _call_error(field, call, args, e) from e


def _is_hashable(x) -> bool:
    try:
        hash(x)
    except TypeError:
        return False
    return True


def _call_error(field, call, args, e) -> ValueError:
    return ValueError(
        f"OCP field '{field}' raised {type(e).__name__} when called as {call} with arguments "
        f"{', '.join(_describe(a) for a in args)}: {e}"
    )


def _as_spec(field, out, what: str, dtype):
    """The output of a user function as a ShapeDtypeStruct, or a ValueError naming the field:
    one real array, no wider than the solve's dtype (a float64 value in a float32 solve would
    break the solver loops' fixed carry types)."""
    if isinstance(out, int | float) and not isinstance(out, bool):
        out = jax.ShapeDtypeStruct((), dtype or jnp.float32)  # a Python number: weakly typed
    elif isinstance(out, np.number | np.ndarray):
        out = jax.ShapeDtypeStruct(np.shape(out), np.result_type(out))
    if not isinstance(out, jax.ShapeDtypeStruct):
        raise ValueError(
            f"OCP field '{field}' must return {what} as one array; got {type(out).__name__}"
        )
    if out.dtype.kind not in "fiu":
        raise ValueError(
            f"OCP field '{field}' must return a real array ({what}); got dtype {out.dtype}"
        )
    if (
        dtype is not None
        and out.dtype.kind == "f"
        and out.dtype.itemsize > jnp.dtype(dtype).itemsize
        and not getattr(out, "weak_type", False)
    ):
        raise ValueError(
            f"OCP field '{field}' returns {out.dtype} in a {jnp.dtype(dtype)} solve; build its "
            f"value in the dtype of its inputs (e.g. jnp.asarray(c, x.dtype))"
        )
    return out


def _check_output(field, out, expected: tuple, what: str, dtype):
    out = _as_spec(field, out, what, dtype)
    if out.shape not in expected:
        want = " or ".join(str(e) for e in expected)
        raise ValueError(
            f"OCP field '{field}' must return {what} of shape {want}; got shape {out.shape} "
            f"({out.dtype})"
        )
    return out


def _structure_key(ocp: OCP, p_spec, dtype):
    fields = (
        ocp.dynamics,
        ocp.running_cost,
        ocp.terminal_cost,
        ocp.path_constraints,
        ocp.path_equalities,
        ocp.boundary_constraints,
        ocp.boundary_inequalities,
        *(
            v if callable(v) else None
            for v in (ocp.x0, ocp.xT, ocp.state_bounds, ocp.control_bounds, ocp.time_bounds)
        ),
        ocp.num_states,
        ocp.num_controls,
    )
    leaves, treedef = jax.tree_util.tree_flatten(p_spec)
    key = (fields, treedef, tuple(leaves), str(dtype))
    return key if _is_hashable(key) else None


def validate_functions(ocp: OCP, p, dtype=None) -> None:
    """Check every user function of `ocp` at the shapes of `p` with `jax.eval_shape` (nothing
    is computed or compiled): the output shape and a real dtype, a missing key of `p`, and any
    exception a function raises are reported as a `ValueError` that names the field, the
    expected and the actual shape.  Cached per problem structure (functions, sizes, shapes of
    `p`, dtype)."""
    dtype = jnp.dtype(dtype or (jnp.float64 if jax.config.jax_enable_x64 else jnp.float32))
    p_spec = jax.tree_util.tree_map(lambda v: _spec_of(v, dtype), p)
    if needs_lowering(ocp):
        # The decision parameters and the initial time reach the functions through p.
        check_parameters(ocp, p_spec)
        p_spec = {**p_spec, **parameter_specs(ocp, dtype)}
    key = _structure_key(ocp, p_spec, dtype)
    if key is not None and key in _VALIDATED:
        _VALIDATED.move_to_end(key)
        return
    n, m = ocp.num_states, ocp.num_controls
    scalar = jax.ShapeDtypeStruct((), dtype)
    state = jax.ShapeDtypeStruct((n,), dtype)
    control = jax.ShapeDtypeStruct((m,), dtype)
    point = (scalar, state, control, p_spec)
    ends = (scalar, state, state, p_spec)
    _check_output(
        "dynamics",
        _eval("dynamics", ocp.dynamics, point, p_spec, _SIGNATURES["dynamics"]),
        ((n,),),
        f"the state derivative (one entry per state, {n})",
        dtype,
    )
    for field, args, expected, what in (
        ("running_cost", point, ((),), "a scalar"),
        ("terminal_cost", ends, ((),), "a scalar"),
        ("path_constraints", point, None, "the constraint values g <= 0"),
        ("path_equalities", point, None, "the constraint values e = 0"),
        ("boundary_constraints", ends, None, "the constraint values h = 0"),
        ("boundary_inequalities", ends, None, "the constraint values b <= 0"),
    ):
        fn = getattr(ocp, field)
        if fn is None:
            continue
        out = _eval(field, fn, args, p_spec, _SIGNATURES[field])
        if expected is None:
            out = _as_spec(field, out, what, dtype)
            if out.ndim > 1:
                raise ValueError(
                    f"OCP field '{field}' must return {what} as a scalar or a 1-d array; got "
                    f"shape {out.shape}"
                )
        else:
            _check_output(field, out, expected, what, dtype)
    for field, size in (("x0", n), ("xT", n)):
        fn = getattr(ocp, field)
        if callable(fn):
            out = _eval(field, fn, (p_spec,), p_spec, f"{field}(p)")
            out = _as_spec(field, out, "a state", None)  # cast by `resolve`
            if out.shape != (size,):
                raise ValueError(
                    f"OCP field '{field}' evaluated at p has shape {out.shape}, expected ({size},)"
                )
    for field, size in (("state_bounds", n), ("control_bounds", m), ("time_bounds", None)):
        fn = getattr(ocp, field)
        if not callable(fn):
            continue
        out = _eval(field, fn, (p_spec,), p_spec, f"{field}(p)")
        if not isinstance(out, tuple | list) or len(out) != 2:
            raise ValueError(f"OCP field '{field}' must return a pair (lo, hi)")
        for side, b in zip(("lower", "upper"), out, strict=True):
            b = _as_spec(field, b, f"the {side} bound", None)
            allowed = ((),) if size is None else ((), (size,))
            if b.shape not in allowed:
                want = " or ".join(str(a) for a in allowed)
                raise ValueError(
                    f"OCP field '{field}' evaluated at p: {side} bound has shape {b.shape}, "
                    f"expected {want}"
                )
    if key is not None:
        _VALIDATED[key] = True
        while len(_VALIDATED) > _VALIDATED_MAX:
            _VALIDATED.popitem(last=False)
