"""`solve`: transcribe an `OCP`, scale it, run a solver (`kdto.solvers`).

Scaling (automatic, from the bounds): each state or control component with two finite bounds
is mapped affinely onto [-1, 1]; one with an infinite bound is divided by its typical size (the
largest of its boundary values, guess and finite bound; 1 if all are zero).  The final time is
divided by its guess, defects by their state's scale, and the objective by
max(1, |objective at the guess|).  Forces of 30 N, positions of 0.1 m and times of 5 s all become
O(1) numbers.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import warnings
from collections.abc import Mapping

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from kdto._nlp import CollocationNLP, Scaling
from kdto._solution import FLOAT32_REACH, RESULTS, Iterations, Multipliers, Solution, status_code
from kdto._transcription import Transcription, refine_mesh, uniform_mesh
from kdto.ocp import OCP, ResolvedOCP, validate_parameters
from kdto.solvers import driver
from kdto.solvers.base import AbstractSolver, SolverResult, logger
from kdto.solvers.base import clip as _clip
from kdto.solvers.interior_point import InteriorPoint
from kdto.solvers.linear import AbstractLinearSolver, BlockCholesky

__all__ = ["solve", "solve_refined", "Guess"]


class Guess(eqx.Module):
    """An initial guess: the final time and states/controls at times `t` (linearly
    interpolated onto the collocation points).  With `t`, `x`, `u` left `None`, only the final
    time is given and the default guess (boundary states interpolated linearly, zero controls)
    is used with it."""

    T: object
    t: object = None
    x: object = None
    u: object = None


_DEFAULT_LINEAR = BlockCholesky()


class _Setup(eqx.Module):
    """What a compiled solve is specialized on besides shapes (all static): the solver object
    and the scale overrides."""

    solver: AbstractSolver = eqx.field(static=True)
    state_scale: tuple | None = eqx.field(static=True, default=None)
    control_scale: tuple | None = eqx.field(static=True, default=None)


def _dtype(dtype: str):
    if dtype not in ("float64", "float32"):
        raise ValueError(f"dtype must be 'float64' or 'float32'; got {dtype!r}")
    if dtype == "float64":
        if not jax.config.jax_enable_x64:
            raise ValueError(
                "kdto's reference path is float64: call jax.config.update('jax_enable_x64', True) "
                "before creating arrays (or pass dtype='float32')"
            )
        return jnp.float64
    return jnp.float32


def _cast(tree, dtype):
    def c(v):
        if eqx.is_array_like(v) and jnp.issubdtype(jnp.asarray(v).dtype, jnp.floating):
            return jnp.asarray(v, dtype)
        return v

    return jax.tree_util.tree_map(c, tree)


def _component_scales(lo, hi, typical, override):
    """Center and scale of each component: two finite bounds map onto [-1, 1] unless the
    component's typical size (boundary values, guess) is far smaller than the box, in which case
    that size is the scale (a box of +-1000 around values of order 1 must not make a scaled
    tolerance of 1e-8 mean 1e-5); otherwise the typical size, or 1."""
    finite = jnp.isfinite(lo) & jnp.isfinite(hi) & (hi > lo)
    lo_s, hi_s = jnp.where(finite, lo, 0.0), jnp.where(finite, hi, 0.0)
    half = 0.5 * (hi_s - lo_s)
    # A magnitude far below the vector's largest one carries no scale information (a zero rate
    # in the guess, say): fall back to 1.
    tiny = typical <= 1e-6 * jnp.maximum(
        1.0, jnp.max(jnp.where(jnp.isfinite(typical), typical, 0.0))
    )
    typ = jnp.where(tiny, 1.0, typical)
    informative = ~tiny & (typ < 1e-2 * half)
    center = jnp.where(finite & ~informative, 0.5 * (lo_s + hi_s), 0.0)
    scale = jnp.where(finite, jnp.where(informative, typ, half), typ)
    if override is not None:
        scale = jnp.broadcast_to(jnp.asarray(override, lo.dtype), lo.shape)
        center = jnp.zeros_like(lo)
    return center, scale


def _finite_abs(a):
    return jnp.where(jnp.isfinite(a), jnp.abs(a), 0.0)


def _default_T(r: ResolvedOCP):
    finite_hi = jnp.isfinite(r.T_max)
    mid = 0.5 * (r.T_min + jnp.where(finite_hi, r.T_max, 0.0))
    return jnp.where(finite_hi, mid, jnp.maximum(r.T_min, 1.0))


def _initial_guess(ocp: OCP, r: ResolvedOCP, tr: Transcription, guess):
    """States (M, n), controls (M, m) and T for the collocation points."""
    tau = tr.point_tau()
    if guess is None or (isinstance(guess, Guess) and guess.t is None):
        if ocp.fixed_time:
            T = r.T_min
        else:
            T = _default_T(r) if guess is None else jnp.asarray(guess.T, r.x0.dtype)
        mid = jnp.where(
            jnp.isfinite(r.state_lo) & jnp.isfinite(r.state_hi),
            0.5
            * (
                jnp.where(jnp.isfinite(r.state_lo), r.state_lo, 0)
                + jnp.where(jnp.isfinite(r.state_hi), r.state_hi, 0)
            ),
            jnp.clip(0.0, r.state_lo, r.state_hi),
        )
        a = jnp.where(jnp.isnan(r.x0), jnp.where(jnp.isnan(r.xT), mid, r.xT), r.x0)
        b = jnp.where(jnp.isnan(r.xT), a, r.xT)
        # Free boundary components start inside their own bounds.
        a = jnp.where(jnp.isnan(r.x0), jnp.clip(a, r.x0_lo, r.x0_hi), a)
        b = jnp.where(jnp.isnan(r.xT), jnp.clip(b, r.xT_lo, r.xT_hi), b)
        X = a[None] + tau[:, None] * (b - a)[None]
        U = jnp.broadcast_to(
            jnp.clip(0.0, r.control_lo, r.control_hi), (tr.num_points, ocp.num_controls)
        )
        return X, U, jnp.asarray(T, X.dtype)
    if isinstance(guess, Solution):
        T = jnp.asarray(r.T_min if ocp.fixed_time else guess.T, r.x0.dtype)
        X, U = guess.transcription.interpolate(guess.x, guess.u, guess.xdot, guess.T, tau * guess.T)
        return X, U, T
    T = jnp.asarray(r.T_min if ocp.fixed_time else guess.T, r.x0.dtype)
    tg = jnp.asarray(guess.t, r.x0.dtype)
    tq = tau * T
    xg, ug = jnp.asarray(guess.x, r.x0.dtype), jnp.asarray(guess.u, r.x0.dtype)
    X = jax.vmap(lambda col: jnp.interp(tq, tg * (T / tg[-1]), col), in_axes=1, out_axes=1)(xg)
    U = jax.vmap(lambda col: jnp.interp(tq, tg * (T / tg[-1]), col), in_axes=1, out_axes=1)(ug)
    return X, U, T


def _evaluate_points(ocp: OCP, tr: Transcription, X, U, T, p):
    t = T * tr.point_tau()
    F = jax.vmap(lambda ti, xi, ui: ocp.dynamics(ti, xi, ui, p))(t, X, U)
    if ocp.running_cost is not None:
        L = jax.vmap(lambda ti, xi, ui: ocp.running_cost(ti, xi, ui, p))(t, X, U)
        running = T * jnp.dot(tr.quadrature_weights(), L)
    else:
        running = jnp.zeros((), X.dtype)
    terminal = ocp.terminal_cost(T, X[0], X[-1], p) if ocp.terminal_cost is not None else 0.0
    if ocp.path_constraints is not None:
        g = jax.vmap(lambda ti, xi, ui: jnp.atleast_1d(ocp.path_constraints(ti, xi, ui, p)))(
            t, X, U
        )
    else:
        g = jnp.zeros((tr.num_points, 0), X.dtype)
    if ocp.path_equalities is not None:
        e = jax.vmap(lambda ti, xi, ui: jnp.atleast_1d(ocp.path_equalities(ti, xi, ui, p)))(t, X, U)
    else:
        e = jnp.zeros((tr.num_points, 0), X.dtype)
    if ocp.boundary_constraints is not None:
        h = jnp.atleast_1d(ocp.boundary_constraints(T, X[0], X[-1], p))
    else:
        h = jnp.zeros((0,), X.dtype)
    return t, F, terminal + running, g, h, e


def _scaling(ocp: OCP, r, tr: Transcription, X0, U0, T0, p, setup: _Setup) -> Scaling:
    typical_x = jnp.maximum(
        jnp.maximum(_finite_abs(r.x0), _finite_abs(r.xT)), jnp.max(jnp.abs(X0), axis=0)
    )
    typical_x = jnp.maximum(
        typical_x, jnp.maximum(_finite_abs(r.state_lo), _finite_abs(r.state_hi))
    )
    xc, xs = _component_scales(r.state_lo, r.state_hi, typical_x, setup.state_scale)
    uc, us = _component_scales(
        r.control_lo, r.control_hi, jnp.max(jnp.abs(U0), axis=0), setup.control_scale
    )
    Ts = jnp.where(T0 > 0, T0, 1.0)
    _, _, f0, _, _, _ = _evaluate_points(ocp, tr, X0, U0, T0, p)
    f_scale = jnp.maximum(1.0, jnp.where(jnp.isfinite(f0), jnp.abs(f0), 1.0))
    # The scaling only conditions the NLP; it is held fixed under differentiation.
    return jax.lax.stop_gradient(Scaling(xc, xs, uc, us, Ts, f_scale))


def _build_nlp(
    ocp: OCP,
    tr: Transcription,
    p,
    scaling: Scaling,
    linear_solver: AbstractLinearSolver = _DEFAULT_LINEAR,
) -> CollocationNLP:
    dtype = tr.mesh.dtype
    r = ocp.resolve(p, dtype)
    z0 = jnp.zeros(0, dtype)
    nlp = CollocationNLP(ocp, tr, r, scaling, p, z0, z0, linear_solver=linear_solver)
    lo, hi = _bounds(nlp)
    return eqx.tree_at(lambda a: (a.lower, a.upper), nlp, (lo, hi))


@eqx.filter_custom_vjp
def _optimize(p, ocp, tr, setup: _Setup, scaling, z0) -> SolverResult:
    """Run the solver; differentiable in `p` by the implicit function theorem."""
    nlp = _build_nlp(ocp, tr, p, scaling, setup.solver.linear_solver)
    return driver.run(setup.solver, nlp, z0)


@_optimize.def_fwd
def _optimize_fwd(perturbed, p, ocp, tr, setup, scaling, z0):
    st = _optimize.fn(p, ocp, tr, setup, scaling, z0)
    return st, st


@_optimize.def_bwd
def _optimize_bwd(st: SolverResult, grad_obj, perturbed, p, ocp, tr, setup, scaling, z0):
    from kdto._implicit import kkt_vjp

    zbar = grad_obj.z if grad_obj.z is not None else jnp.zeros_like(st.z)
    tol = jnp.maximum(1e-7, 1e3 * st.barrier)
    pbar = kkt_vjp(
        lambda pp: _build_nlp(ocp, tr, pp, scaling, setup.solver.linear_solver),
        p,
        st.z,
        st.multipliers,
        zbar,
        tol,
    )
    # The gradient policy: the implicit function theorem holds at a converged KKT point only,
    # so every member that did not converge gets a NaN gradient (see `_nan_unless`).
    pbar = _nan_unless(st.status == RESULTS.converged, pbar)
    return jax.tree_util.tree_map(lambda g, d: g if d else None, pbar, perturbed)


def _nan_unless(ok, tree):
    """`tree` where `ok`, NaN elsewhere (floating leaves; `ok` is per batch member)."""

    def one(g):
        if g is None or not jnp.issubdtype(jnp.result_type(g), jnp.inexact):
            return g
        return g * jnp.where(ok, 1.0, jnp.nan).astype(jnp.result_type(g))

    return jax.tree_util.tree_map(one, tree)


@jax.custom_jvp
def _gate(ok, x):
    """Identity whose derivative is NaN unless `ok`: the direct dependence of a `Solution` on
    `p` (the cost's explicit `p`, fixed boundary values) follows the gradient policy of
    `_optimize_bwd`."""
    return x


@_gate.defjvp
def _gate_jvp(primals, tangents):
    ok, x = primals
    _, tx = tangents
    return x, tx * jnp.where(ok, 1.0, jnp.nan).astype(tx.dtype)


def _gate_parameters(ok, p):
    def one(v):
        if eqx.is_array_like(v) and jnp.issubdtype(jnp.result_type(v), jnp.inexact):
            return _gate(ok, v)
        return v

    return jax.tree_util.tree_map(one, p)


def _prepare(ocp: OCP, p, guess, tr: Transcription, setup: _Setup):
    """The NLP's scaling and starting point for parameters `p` (held fixed under
    differentiation)."""
    dtype = tr.mesh.dtype
    r0 = ocp.resolve(jax.lax.stop_gradient(p), dtype)
    X0, U0, T0 = jax.lax.stop_gradient(_initial_guess(ocp, r0, tr, guess))
    T0 = jnp.clip(T0, r0.T_min, r0.T_max)
    scaling = _scaling(ocp, r0, tr, X0, U0, T0, jax.lax.stop_gradient(p), setup)
    nlp0 = _build_nlp(ocp, tr, jax.lax.stop_gradient(p), scaling)
    z0 = jax.lax.stop_gradient(nlp0.pack(X0, U0, T0))
    return scaling, z0


def _solve_impl(ocp: OCP, p, guess, tr: Transcription, setup: _Setup) -> Solution:
    scaling, z0 = _prepare(ocp, p, guess, tr, setup)
    st = _optimize(p, ocp, tr, setup, scaling, z0)
    return _finish(ocp, p, tr, scaling, st)


def _finish(ocp: OCP, p, tr: Transcription, scaling: Scaling, st: SolverResult) -> Solution:
    """The `Solution` of a solver's result `st` (unscaled trajectory, multipliers, checks).

    Two policies are applied here for every solver: `infeasible` needs a stalled violation
    above the dtype's rounding level (`_rounding_violation`; below it the status is
    `max_iterations`), and every derivative of the `Solution` with respect to `p` is NaN unless
    the status is `converged`."""
    dtype = tr.mesh.dtype
    status = jnp.where(
        (st.status == RESULTS.infeasible) & (st.violation.total <= _rounding_violation(dtype)),
        RESULTS.max_iterations,
        st.status,
    )
    p = _gate_parameters(status == RESULTS.converged, p)
    nlp = _build_nlp(ocp, tr, p, scaling)
    lo, hi = nlp.lower, nlp.upper
    xs, f_scale = scaling.x_scale, scaling.f_scale
    zc = _clip(st.z, lo, hi)
    X, U, T = nlp.unpack(zc)
    t, F, cost, g, h, e = _evaluate_points(ocp, tr, X, U, T, p)
    d = tr.defects(X, F, T) / xs
    nd = d.size
    lam = st.multipliers.lam
    nh = h.size
    mult = Multipliers(
        defects=lam[:nd].reshape(d.shape) * f_scale,
        boundary=lam[nd : nd + nh] * f_scale,
        path_equality=lam[nd + nh :].reshape(e.shape) * f_scale,
        path=st.multipliers.nu.reshape(g.shape) * f_scale,
        lower=st.multipliers.nu_lo * f_scale,
        upper=st.multipliers.nu_hi * f_scale,
    )
    seg_err = tr.segment_errors(ocp.dynamics, X, U, F, T, p)
    zero = jnp.zeros((), dtype)
    return Solution(
        t=t,
        x=X,
        u=U,
        xdot=F,
        T=jnp.asarray(T, dtype),
        cost=cost,
        status=status_code(status),
        converged=status == RESULTS.converged,
        max_defect=jnp.max(jnp.abs(d), initial=zero),
        max_bound_violation=st.violation.bounds,
        max_path_violation=jnp.max(jnp.maximum(g, 0.0), initial=zero),
        max_boundary_violation=jnp.max(jnp.abs(h), initial=zero),
        max_path_equality_violation=jnp.max(jnp.abs(e), initial=zero),
        iterations=Iterations(outer=st.steps, inner=st.inner_steps),
        kkt_residual=st.kkt,
        multipliers=jax.lax.stop_gradient(mult),
        penalty=st.penalty,
        z=st.z,
        segment_error=jax.lax.stop_gradient(seg_err / xs),
        transcription=tr,
    )


def _rounding_violation(dtype) -> float:
    """The scaled constraint violation rounding alone can leave: 10 sqrt(eps), 1.5e-7 in
    float64 and 3.5e-3 in float32.  A violation that stalls below it is no evidence of an
    infeasible problem (float32 defects of an exact optimum stall at ~1e-6)."""
    return 10.0 * math.sqrt(float(jnp.finfo(dtype).eps))


def _bounds(nlp: CollocationNLP):
    s, r = nlp.s, nlp.r
    free = ~jnp.asarray(nlp.fixed_mask())
    # State bounds at every point; the first and last points also meet x0_bounds / xT_bounds.
    lo = jnp.broadcast_to(r.state_lo, (nlp.M, nlp.n))
    hi = jnp.broadcast_to(r.state_hi, (nlp.M, nlp.n))
    lo = lo.at[0].max(r.x0_lo).at[-1].max(r.xT_lo)
    hi = hi.at[0].min(r.x0_hi).at[-1].min(r.xT_hi)
    xl = jnp.where(free, (lo - s.x_center) / s.x_scale, -jnp.inf)
    xh = jnp.where(free, (hi - s.x_center) / s.x_scale, jnp.inf)
    ul = jnp.broadcast_to((r.control_lo - s.u_center) / s.u_scale, (nlp.M, nlp.m))
    uh = jnp.broadcast_to((r.control_hi - s.u_center) / s.u_scale, (nlp.M, nlp.m))
    lo = [xl.ravel(), ul.ravel()]
    hi = [xh.ravel(), uh.ravel()]
    if nlp.free_time:
        lo.append(jnp.atleast_1d(r.T_min / s.T_scale))
        hi.append(jnp.atleast_1d(r.T_max / s.T_scale))
    return jnp.concatenate(lo), jnp.concatenate(hi)


def _solve_one(ocp: OCP, p, guess, tr: Transcription, setup: _Setup, throw: bool):
    sol = _solve_impl(ocp, p, guess, tr, setup)
    if throw:
        # The optimistix way: a runtime error from inside the compiled solve (EQX_ON_ERROR).
        messages = [
            f"kdto.solve did not converge: {RESULTS(i).message} (status {RESULTS(i).name}; "
            "pass throw=False to get the Solution and inspect sol.status)"
            for i in range(len(RESULTS))
        ]
        sol = eqx.branched_error_if(sol, ~sol.converged, sol.status, messages)
    return sol


_solve_jit = eqx.filter_jit(_solve_one)


def _check_guess(ocp: OCP, guess):
    if guess is None or isinstance(guess, Solution):
        return guess
    if isinstance(guess, Mapping):
        guess = Guess(**{k: guess.get(k) for k in ("T", "t", "x", "u")})
    if not isinstance(guess, Guess):
        raise ValueError(
            "guess must be None, a Solution, a Guess or a mapping with keys T, t, x, u"
        )
    if guess.t is None:
        if guess.x is not None or guess.u is not None:
            raise ValueError("guess: give t, x and u together (or only T)")
        _check_guess_T(guess.T)
        return guess
    t, x, u = (np.asarray(v) for v in (guess.t, guess.x, guess.u))
    if t.ndim != 1 or x.shape != (t.size, ocp.num_states) or u.shape != (t.size, ocp.num_controls):
        raise ValueError(
            f"guess shapes must be t (K,), x (K, {ocp.num_states}), u (K, {ocp.num_controls}); "
            f"got {t.shape}, {x.shape}, {u.shape}"
        )
    for name, a in (("t", t), ("x", x), ("u", u)):
        if a.dtype.kind == "c":
            raise ValueError(f"guess.{name} must be real; got a complex array")
        if a.dtype.kind in "f" and not np.all(np.isfinite(a)):
            idx = np.argwhere(~np.isfinite(a))[0].tolist()
            raise ValueError(
                f"guess.{name} has a non-finite value ({a[tuple(idx)]} at index {idx})"
            )
    if np.any(np.diff(t) <= 0) or t[0] != 0:
        raise ValueError("guess.t must start at 0 and increase strictly")
    _check_guess_T(guess.T)
    return guess


def _check_batched_guess(guess, p_batch):
    if guess is None:
        raise ValueError("guess_batched=True needs a guess")
    b = jax.tree_util.tree_leaves(p_batch)[0].shape[0]
    leaves = jax.tree_util.tree_leaves(guess)
    bad = [np.shape(v) for v in leaves if np.ndim(v) == 0 or np.shape(v)[0] != b]
    if bad:
        raise ValueError(
            f"guess_batched=True: every leaf of guess needs the batch axis of size {b} first; "
            f"got shapes {bad}"
        )


def _check_guess_T(T):
    if np.ndim(T) != 0:
        raise ValueError(
            f"guess.T must be a scalar; got shape {np.shape(T)} (a guess with a batch axis "
            "needs solve_batch(..., guess_batched=True))"
        )
    # Traced values (a guess built inside the caller's jit) cannot be checked here.
    if not isinstance(T, jax.core.Tracer):
        a = np.asarray(T)
        if a.dtype.kind == "c":
            raise ValueError("guess.T must be real; got a complex value")
        if not (np.isfinite(a) and a > 0):
            raise ValueError(f"guess.T must be positive and finite; got {T}")


#: The most mesh segments `solve` accepts (a bound checked before anything is built or compiled).
MAX_SEGMENTS = 100_000


def _memory_estimate(num_segments: int, method: str, ocp: OCP | None, dtype) -> str:
    """A rough size of the solver's working arrays (and of the dense KKT matrix a gradient
    through the solve factors) for `num_segments`, as text for an error message."""
    n, m = (ocp.num_states, ocp.num_controls) if ocp is not None else (1, 1)
    points = num_segments * (2 if method == "hermite_simpson" else 1) + 1
    nz = points * (n + m) + 1
    item = np.dtype(dtype).itemsize
    # Decision vector and its gradients, L-BFGS history (2 x 20 vectors), per-point Hessian
    # blocks and their factors (stage blocks (n+m)^2 with coupling blocks, about 6 of them).
    solve = item * (nz * 50 + points * 6 * (n + m) ** 2)
    kkt = item * float(nz + points * n) ** 2
    return (
        f"about {solve / 2**30:.3g} GiB of solver arrays for {points} collocation points x "
        f"{n + m} variables ({n} states + {m} controls), and {kkt / 2**30:.3g} GiB for the dense "
        "KKT matrix of a gradient through the solve"
    )


def _check_segments(num_segments: int, method: str, ocp: OCP | None, dtype) -> None:
    if num_segments > MAX_SEGMENTS:
        raise ValueError(
            f"num_segments = {num_segments} exceeds the limit of {MAX_SEGMENTS} "
            f"(kdto._solve.MAX_SEGMENTS): it would need {_memory_estimate(num_segments, method, ocp, dtype)}; "
            "refine only where needed with solve_refined instead"
        )


def _transcription(num_segments, method, mesh, dtype, ocp: OCP | None = None) -> Transcription:
    if mesh is not None:
        mesh = np.asarray(mesh, dtype=np.float64)
        if (
            mesh.ndim != 1
            or mesh.size < 2
            or mesh[0] != 0
            or mesh[-1] != 1
            or np.any(np.diff(mesh) <= 0)
        ):
            raise ValueError("mesh must increase strictly from 0 to 1")
        num_segments = mesh.size - 1
        _check_segments(num_segments, method, ocp, dtype)
        mesh = jnp.asarray(mesh, dtype)
    else:
        if (
            isinstance(num_segments, bool)
            or not isinstance(num_segments, int | np.integer)
            or num_segments < 1
        ):
            raise ValueError(f"num_segments must be a positive integer; got {num_segments!r}")
        _check_segments(int(num_segments), method, ocp, dtype)
        mesh = uniform_mesh(int(num_segments), dtype)
    return Transcription(method=method, num_segments=int(num_segments), mesh=mesh)


def _check_ocp(ocp):
    if not isinstance(ocp, OCP):
        raise ValueError(f"expected a kdto.OCP; got {type(ocp).__name__}")


def solve(
    ocp: OCP,
    p=None,
    *,
    num_segments: int = 50,
    method: str = "hermite_simpson",
    guess=None,
    mesh=None,
    solver: AbstractSolver | None = None,
    dtype: str = "float64",
    state_scale=None,
    control_scale=None,
    throw: bool = False,
) -> Solution:
    """Solve an `OCP` by direct collocation (by default with the primal-dual interior point,
    `kdto.InteriorPoint()`).

    **Arguments:**

    - `ocp`: the problem; `p`: its parameters (a pytree, `{}` or `None` for none).
    - `num_segments`: mesh segments (uniform unless `mesh` is given).
    - `method`: `"hermite_simpson"` (default) or `"trapezoidal"`.
    - `guess`: `None` (boundary states interpolated linearly, zero controls), a `Solution` (a
      warm start, interpolated onto this mesh by its own method), or a `Guess`.
    - `mesh`: optional breakpoints in [0, 1] (overrides `num_segments`).
    - `solver`: a `kdto.solvers` solver with its options, e.g. `kdto.InteriorPoint(max_steps=
      200)` (the default, `InteriorPoint()`), `kdto.AugmentedLagrangian(inner=kdto.LBFGS())`.
    - `dtype`: `"float64"` (the reference path; needs `jax_enable_x64`) or `"float32"`.
    - `state_scale`, `control_scale`: one positive number per state / control to override the
      automatic scaling (module docstring).
    - `throw`: `False` (default): a `Solution` whatever the outcome, with its `status`.  `True`:
      a solve that does not converge raises (`equinox.EquinoxRuntimeError`, from inside the
      compiled solve via `eqx.branched_error_if`, so also under an outer `jit`; under `vmap`
      any member raises), naming the status.

    **Returns:** a `Solution`; check `status` / `converged`.

    **Gradients** (`jax.grad` through the solve, by implicit differentiation of the KKT
    conditions) are defined at a converged solve only: every derivative of a `Solution` whose
    `status` is not `converged` is NaN (per member under `vmap` / `solve_batch`).  Take the
    status out next to the value: `jax.value_and_grad(f, has_aux=True)` with an `f` that
    returns `(sol.cost, sol.status)`.

    Bad input raises a `ValueError` naming the field before anything is compiled: the
    `OCP`'s own checks, `p` (real, no NaN), every user function's output shape and dtype at
    the shapes of `p` (`jax.eval_shape`), the guess (finite), `num_segments` (at most
    `MAX_SEGMENTS`, with a memory estimate).

    The whole solve is one jitted function of `(ocp arrays, p, guess)`; calling it again with new
    values reuses the compiled code.
    """
    _check_ocp(ocp)
    setup = _make_setup(ocp, solver, state_scale, control_scale)
    dtype = _dtype(dtype)
    _check_reach(setup.solver, dtype)
    p = {} if p is None else p
    validate_parameters(ocp, p, dtype=dtype)
    guess = _check_guess(ocp, guess)
    tr = _transcription(num_segments, method, mesh, dtype, ocp)
    args = (_cast(ocp, dtype), _cast(p, dtype), _cast(guess, dtype), tr, setup, bool(throw))
    with _closure_hint(ocp), _compile_log(f"kdto.solve, {tr.num_segments} segments", setup):
        return _solve_jit(*args)


_COMPILE_EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
    "/jax/core/compile/backend_compile_duration": "xla",
}
_watch = threading.local()
_listening = []


def _on_compile_event(event, duration, **kwargs):
    acc = getattr(_watch, "acc", None)
    if acc is not None and event in _COMPILE_EVENTS:
        acc[_COMPILE_EVENTS[event]] += duration
        acc["count"] += event.endswith("backend_compile_duration")


class _compile_log:
    """Log "compiling the solver" with its time at INFO on the "kdto" logger when the solve
    inside the block compiles (JAX's compile events of this thread: tracing, lowering and the
    XLA compile or its persistent-cache read).  Nothing is watched while INFO is off."""

    def __init__(self, what: str, setup: _Setup):
        self.what = what
        if setup.solver.verbose:
            _ensure_handler()

    def __enter__(self):
        self.on = logger.isEnabledFor(logging.INFO) and getattr(_watch, "acc", None) is None
        if self.on:
            if not _listening:
                jax.monitoring.register_event_duration_secs_listener(_on_compile_event)
                _listening.append(True)
            _watch.acc = {"trace": 0.0, "lower": 0.0, "xla": 0.0, "count": 0}
            self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        if not self.on:
            return False
        acc, _watch.acc = _watch.acc, None
        if acc["count"]:
            total = acc["trace"] + acc["lower"] + acc["xla"]
            logger.info(
                "compiling the solver (first call for this shape; %s) took %.2f s (trace %.2f s, "
                "lower %.2f s, XLA %.2f s)", self.what, total, acc["trace"], acc["lower"],
                acc["xla"],
            )  # fmt: skip
        return False


_handler = []


def _ensure_handler():
    """`verbose=True` prints even where logging is not configured: a stderr handler on the
    "kdto" logger (once), and INFO on it unless its level was set."""
    if not logger.hasHandlers() and not _handler:
        h = logging.StreamHandler()
        h.setFormatter(logging.Formatter("%(message)s"))
        logger.addHandler(h)
        _handler.append(h)
    if logger.level == logging.NOTSET and not logger.isEnabledFor(logging.INFO):
        logger.setLevel(logging.INFO)


def _make_setup(ocp: OCP, solver, state_scale, control_scale) -> _Setup:
    """The checked solver (the default when `None`) and scale overrides."""
    if solver is None:
        solver = InteriorPoint()
    if not isinstance(solver, AbstractSolver):
        raise ValueError(
            "solver must be a kdto solver (kdto.InteriorPoint(), kdto.AugmentedLagrangian(...)); "
            f"got {type(solver).__name__}"
        )
    scales = []
    for name, value, size in (
        ("state_scale", state_scale, ocp.num_states),
        ("control_scale", control_scale, ocp.num_controls),
    ):
        if value is not None:
            a = np.asarray(value, dtype=np.float64)
            if a.shape != (size,) or not np.all(np.isfinite(a) & (a > 0)):
                raise ValueError(
                    f"{name} must hold {size} positive finite numbers (one per "
                    f"{name.split('_')[0]}); got {value!r}"
                )
            value = tuple(float(v) for v in a)
        scales.append(value)
    return _Setup(solver, *scales)


def _check_reach(solver: AbstractSolver, dtype) -> None:
    if jnp.dtype(dtype) != jnp.float32:
        return
    for name, reach in zip(("constraint_tol", "optimality_tol"), FLOAT32_REACH, strict=True):
        value = getattr(solver, name)
        if value is not None and value < reach:
            warnings.warn(
                f"{type(solver).__name__}.{name} = {value:g} is below what float32 reaches "
                f"(~{reach:g}): the "
                "solve will end at max_iterations, not converged (leave it unset for the float32 "
                "default)",
                stacklevel=3,
            )


def _traced_closures(ocp: OCP) -> list[str]:
    """The OCP's functions that close over a traced array (a value of an outer transformation),
    found in closure cells, defaults, partial arguments and bound instances."""

    def has_tracer(obj, depth=0):
        if depth > 3:
            return False
        if any(isinstance(v, jax.core.Tracer) for v in jax.tree_util.tree_leaves(obj)):
            return True
        inner = []
        if callable(obj):
            inner += [c.cell_contents for c in (getattr(obj, "__closure__", None) or ())
                      if _cell_filled(c)]  # fmt: skip
            inner += list(getattr(obj, "__defaults__", None) or ())
            inner += list(getattr(obj, "args", ()) or ()) + [getattr(obj, "func", None)]
            inner += [getattr(obj, "__self__", None)]
        return any(has_tracer(v, depth + 1) for v in inner if v is not None and v is not obj)

    fields = ("dynamics", "running_cost", "terminal_cost", "path_constraints", "path_equalities",
              "boundary_constraints", "x0", "xT", "state_bounds", "control_bounds", "time_bounds")  # fmt: skip
    return [f for f in fields if callable(getattr(ocp, f)) and has_tracer(getattr(ocp, f))]


def _cell_filled(cell) -> bool:
    try:
        cell.cell_contents  # noqa: B018
    except ValueError:
        return False
    return True


class _closure_hint:
    """Re-raise a failure of a solve whose OCP functions close over traced arrays (e.g. a
    weight closed over under `jax.grad`, which the custom VJP cannot differentiate) as a
    `ValueError` that says to pass the value through `p`."""

    def __init__(self, ocp):
        self.ocp = ocp

    def __enter__(self):
        return self

    def __exit__(self, kind, err, tb):
        # Closing over a tracer works under jit and vmap; differentiating with respect to it
        # is what the custom VJP of the solve cannot do.
        if err is None or not (
            type(err).__name__ in ("CustomVJPException", "UnexpectedTracerError")
            or "closed-over" in str(err)
        ):
            return False
        fields = _traced_closures(self.ocp)
        if not fields:
            return False
        raise ValueError(
            f"OCP field(s) {', '.join(repr(f) for f in fields)} close over a traced array (a "
            "value of a jax.grad / jit / vmap around kdto.solve); kdto.solve differentiates "
            "with respect to p only: pass the value through p and read it there, e.g. "
            "dynamics=lambda t, x, u, p: ... p['w'] ... with solve(ocp, {'w': w})"
        ) from err


def _batched_solve(ocp, p_batch, guess, tr, setup: _Setup, guess_batched, batch: str = "vmap"):
    if batch == "map":
        # The Solution's static fields ride outside lax.map's carry (only arrays are scanned).
        static = {}

        def one(args):
            p, g = args if guess_batched else (args, guess)
            sol = _solve_impl(ocp, p, g, tr, setup)
            dyn, static["tree"] = eqx.partition(sol, eqx.is_array)
            return dyn

        dyn = jax.lax.map(one, (p_batch, guess) if guess_batched else p_batch)
        return eqx.combine(dyn, static["tree"])
    fn = eqx.filter_vmap(
        lambda p, g: _solve_impl(ocp, p, g, tr, setup), in_axes=(0, 0 if guess_batched else None)
    )
    return fn(p_batch, guess)


def _batch_inputs(
    ocp, p_batch, guess, guess_batched, num_segments, method, mesh, solver, dtype, state_scale,
    control_scale, batch="vmap",
):  # fmt: skip
    """Checked and cast (ocp, p_batch, guess, transcription, setup) of a batched solve."""
    _check_ocp(ocp)
    setup = _make_setup(ocp, solver, state_scale, control_scale)
    if batch not in ("vmap", "map"):
        raise ValueError(f"batch must be 'vmap' or 'map'; got {batch!r}")
    dtype = _dtype(dtype)
    _check_reach(setup.solver, dtype)
    validate_parameters(ocp, p_batch, batched=True, dtype=dtype)
    if not jax.tree_util.tree_leaves(p_batch):
        raise ValueError("p_batch has no arrays to batch over")
    if guess_batched:
        _check_batched_guess(guess, p_batch)
    else:
        guess = _check_guess(ocp, guess)
    tr = _transcription(num_segments, method, mesh, dtype, ocp)
    return _cast(ocp, dtype), _cast(p_batch, dtype), _cast(guess, dtype), tr, setup


def solve_refined(
    ocp: OCP,
    p=None,
    *,
    num_segments: int = 25,
    method: str = "hermite_simpson",
    error_tol: float = 1e-6,
    max_rounds: int = 4,
    max_segments: int = 400,
    guess=None,
    **solve_kwargs,
) -> tuple[Solution, list[Solution]]:
    """Solve, then bisect every segment whose error estimate (`Solution.segment_error`, in
    scaled units) exceeds `error_tol` and re-solve warm-started, up to `max_rounds` times.

    Returns the last solution and the history.  Each new mesh size compiles anew.
    `solve_kwargs` (`solver`, `dtype`, ...) go to every `solve`.
    """
    sol = solve(ocp, p, num_segments=num_segments, method=method, guess=guess, **solve_kwargs)
    history = [sol]
    for _ in range(max_rounds):
        err = np.asarray(jnp.max(sol.segment_error, axis=1))
        if err.max() <= error_tol or sol.num_segments >= max_segments:
            break
        mesh = refine_mesh(np.asarray(sol.transcription.mesh), err, error_tol, max_segments)
        if mesh.size - 1 == sol.num_segments:
            break
        sol = solve(ocp, p, method=method, guess=sol, mesh=mesh, **solve_kwargs)
        history.append(sol)
    return sol, history
