"""`solve`: transcribe an `OCP`, scale it, run a solver (`kdto.solvers`), and the solver's
result as a `Solution` (unscaled, with multipliers and checks), differentiable by the implicit
function theorem (`kdto._implicit`).  The NLP, its scaling and bounds are built by `kdto._nlp`,
the starting point by `kdto._guess`.
"""

from __future__ import annotations

import dataclasses
import inspect
import logging
import math
import threading
import time
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from kdto._augment import lower
from kdto._guess import (  # noqa: F401 (re-exported: kdto.Guess, tests)
    Guess,
    _check_batched_guess,
    _check_guess,
    _initial_guess,
)
from kdto._nlp import (  # noqa: F401 (re-exported for tests and benchmarks)
    CollocationNLP,
    Scaling,
    _boundary_inequality_values,
    _bounds,
    _build_nlp,
    _evaluate_points,
    _scaling,
)
from kdto._solution import (
    FLOAT32_REACH,
    RESULTS,
    Iterations,
    Multipliers,
    Solution,
    pad_solution,
    status_code,
    strip_padding,
)
from kdto._transcription import Transcription, pad_mesh, refine_mesh, uniform_mesh
from kdto.multiphase import MultiPhaseOCP
from kdto.ocp import OCP, validate_parameters
from kdto.solvers import compacted_loop, driver
from kdto.solvers.base import AbstractSolver, KKTMultipliers, SolverResult, logger
from kdto.solvers.base import clip as _clip
from kdto.solvers.interior_point import InteriorPoint

__all__ = ["solve", "solve_refined", "solution_shape", "Guess"]


class _Setup(eqx.Module):
    """What a compiled solve is specialized on besides shapes: the solver object and the scale
    overrides, all static except the solver's runtime options (`AbstractSolver.as_runtime`:
    arrays, so that a new value of one reuses the compiled program)."""

    solver: AbstractSolver
    state_scale: tuple | None = eqx.field(static=True, default=None)
    control_scale: tuple | None = eqx.field(static=True, default=None)
    #: whether a `Solution` guess of the NLP's layout passes its multipliers (a padded guess of
    #: another real size has the layout, not the rows: `solve`'s `pad_to`)
    warm_multipliers: bool = eqx.field(static=True, default=True)
    #: `solve_batch(..., batch="compact")`: the fraction of the batch at which the members
    #: still running go on as a smaller batch (`kdto.solvers.compacted_loop`); None: plain loop
    compact: float | None = eqx.field(static=True, default=None)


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


@eqx.filter_custom_vjp
def _optimize(p, ocp, tr, setup: _Setup, scaling, start) -> SolverResult:
    """Run the solver from `start` = (z0, warm multipliers or None); differentiable in `p` by
    the implicit function theorem."""
    nlp = _build_nlp(ocp, tr, p, scaling, setup.solver.linear_solver)
    z0, warm = start
    return driver.run(setup.solver, nlp, z0, warm, compact=setup.compact)


@_optimize.def_fwd
def _optimize_fwd(perturbed, p, ocp, tr, setup, scaling, start):
    st = _optimize.fn(p, ocp, tr, setup, scaling, start)
    return st, st


@_optimize.def_bwd
def _optimize_bwd(st: SolverResult, grad_obj, perturbed, p, ocp, tr, setup, scaling, start):
    from kdto._implicit import kkt_vjp

    if tr.padded:
        # The implicit function theorem's KKT system is built on the static layout of the
        # eliminated entries; a padded mesh's are data (`kdto._nlp`).
        raise ValueError(
            "gradients through a padded solve (pad_to, or solve_refined's buckets) are not "
            "supported: solve the final mesh again without pad_to to differentiate"
        )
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
    z0 = jax.lax.stop_gradient(_pad_start(nlp0, nlp0.pack(X0, U0, T0)))
    return scaling, z0


def _pad_start(nlp: CollocationNLP, z0):
    """On a padded mesh, the start with zero padded controls: at the minimum of their
    regularization, where they stay (`kdto._nlp`).  (Padded states are never read.)"""
    pad = nlp.tr.point_pad()
    if pad is None:
        return z0
    Z, Tt = nlp.split(z0)
    Z = Z.at[:, nlp.n :].set(jnp.where(pad[:, None], 0.0, Z[:, nlp.n :]))
    return nlp.join(Z, Tt)


def _warm_multipliers(ocp: OCP, guess, scaling: Scaling, z0, nlp):
    """The scaled multipliers of a `Solution` used as the guess, when its NLP has this one's
    layout (the same numbers of variables, equality and inequality rows: same mesh size,
    method and constraints); else `None` (a primal warm start: a `Solution` of another problem
    on the same mesh, e.g. one with more path constraints, still gives its trajectory).

    `Solution.multipliers` are those of the NLP's scaled constraints times the objective
    scale; the constraint scales (state scales from the starting point) may differ a little
    between the two solves, so the transfer is a warm start, not an exact restart."""
    if not isinstance(guess, Solution) or ocp.layout is not None:
        return None
    m = guess.multipliers
    if m.lower.shape != z0.shape:
        return None
    lam = jnp.concatenate([m.defects.ravel(), m.boundary, m.path_equality.ravel()])
    nu = jnp.concatenate([m.path.ravel(), m.boundary_inequality])
    _, c, g = jax.eval_shape(nlp.evaluate, z0)  # shapes only: nothing enters the solve
    if lam.shape != c.shape or nu.shape != g.shape:
        return None
    f = scaling.f_scale
    warm = KKTMultipliers(lam=lam / f, nu=nu / f, nu_lo=m.lower / f, nu_hi=m.upper / f)
    return jax.lax.stop_gradient(warm)


def _solve_impl(ocp: OCP, p, guess, tr: Transcription, setup: _Setup) -> Solution:
    scaling, z0 = _prepare(ocp, p, guess, tr, setup)
    warm = None
    if setup.warm_multipliers:
        nlp0 = _build_nlp(ocp, tr, jax.lax.stop_gradient(p), scaling)
        warm = _warm_multipliers(ocp, guess, scaling, z0, nlp0)
    st = _optimize(p, ocp, tr, setup, scaling, (z0, warm))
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
    b = _boundary_inequality_values(ocp, X, T, p, tr.end_point())
    d = tr.defects(X, F, T) / xs
    seg_pad = tr.segment_pad()
    # Padded defect rows (x_{k+1} - x_k, zero at a solution) stay out of max_defect.
    d_real = d if seg_pad is None else jnp.where(jnp.repeat(seg_pad, tr.node_stride)[:, None], 0, d)
    nd = d.size
    lam = st.multipliers.lam
    nh = h.size
    mult = Multipliers(
        defects=lam[:nd].reshape(d.shape) * f_scale,
        boundary=lam[nd : nd + nh] * f_scale,
        path_equality=lam[nd + nh :].reshape(e.shape) * f_scale,
        path=st.multipliers.nu[: g.size].reshape(g.shape) * f_scale,
        boundary_inequality=st.multipliers.nu[g.size :] * f_scale,
        lower=st.multipliers.nu_lo * f_scale,
        upper=st.multipliers.nu_hi * f_scale,
    )
    seg_err = tr.segment_errors(ocp.dynamics, X, U, F, T, p)
    zero = jnp.zeros((), dtype)
    sol = Solution(
        t=t,
        x=X,
        u=U,
        xdot=F,
        T=jnp.asarray(T, dtype),
        cost=cost,
        status=status_code(status),
        converged=status == RESULTS.converged,
        max_defect=jnp.max(jnp.abs(d_real), initial=zero),
        max_bound_violation=st.violation.bounds,
        max_path_violation=jnp.max(jnp.maximum(g, 0.0), initial=zero),
        max_boundary_violation=jnp.max(jnp.abs(h), initial=zero),
        max_path_equality_violation=jnp.max(jnp.abs(e), initial=zero),
        max_boundary_inequality_violation=jnp.max(jnp.maximum(b, 0.0), initial=zero),
        iterations=Iterations(outer=st.steps, inner=st.inner_steps),
        kkt_residual=st.kkt,
        multipliers=jax.lax.stop_gradient(mult),
        penalty=st.penalty,
        z=st.z,
        segment_error=jax.lax.stop_gradient(seg_err / xs),
        transcription=tr,
        t0=zero,
        parameters={},
    )
    if ocp.layout is not None:
        # Decision parameters / a free initial time: back to the user's problem (kdto._augment).
        sol = ocp.layout.solution(sol, h.size, b.size)
    return sol


def _rounding_violation(dtype) -> float:
    """The scaled constraint violation rounding alone can leave: 10 sqrt(eps), 1.5e-7 in
    float64 and 3.5e-3 in float32.  A violation that stalls below it is no evidence of an
    infeasible problem (float32 defects of an exact optimum stall at ~1e-6)."""
    return 10.0 * math.sqrt(float(jnp.finfo(dtype).eps))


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


def _transcription(
    num_segments, method, mesh, dtype, ocp: OCP | None = None, pad_to: int | None = None
) -> Transcription:
    """The checked `Transcription` of a solve; with `pad_to`, its mesh padded with zero-width
    segments to `pad_to` segments (`kdto._transcription`)."""
    tr = _real_transcription(num_segments, method, mesh, dtype, ocp)
    if pad_to is None:
        return tr
    if isinstance(pad_to, bool) or not isinstance(pad_to, int | np.integer):
        raise ValueError(f"pad_to must be None or an integer; got {pad_to!r}")
    if pad_to < tr.num_segments:
        raise ValueError(
            f"pad_to = {pad_to} is smaller than the mesh ({tr.num_segments} segments): it must "
            "be at least the number of segments"
        )
    _check_segments(int(pad_to), method, ocp, dtype)
    padded = jnp.asarray(pad_mesh(np.asarray(tr.mesh), int(pad_to)), dtype)
    return Transcription(method=method, num_segments=int(pad_to), mesh=padded, padded=True)


def _real_transcription(num_segments, method, mesh, dtype, ocp: OCP | None = None):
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


#: Keywords of kdto's first API and where their settings went.
_MOVED = {
    "options": "solver options live on the solver object: solver=kdto.InteriorPoint(max_steps=...)"
    " (or kdto.AugmentedLagrangian(inner=kdto.LBFGS() | kdto.BarrierNewton()))",
    "inner": "the inner solver is a field of the AL: solver=kdto.AugmentedLagrangian("
    "inner=kdto.BarrierNewton()) (or kdto.LBFGS())",
    "max_steps": "it is a field of the solver: solver=kdto.InteriorPoint(max_steps=...)",
    "tol": "tolerances are fields of the solver: solver=kdto.InteriorPoint(constraint_tol=..., "
    "optimality_tol=...)",
}


def _no_unknown_keywords(where: str, unknown: dict) -> None:
    """A `TypeError` that says where a keyword of the old API went, or lists the valid ones."""
    if not unknown:
        return
    name = sorted(unknown)[0]
    hint = _MOVED.get(name, "see help(" + where + ") for its keywords")
    raise TypeError(f"{where}() got an unexpected keyword argument {name!r}: {hint}")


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
    pad_to: int | None = None,
    **unknown,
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
    - `pad_to`: solve on the mesh padded with zero-width segments to `pad_to` segments (at
      least the mesh's), so that every mesh of up to `pad_to` segments shares one compiled
      solver (`solve_refined`'s `buckets`).  The padded points are neutral (`kdto._nlp`): the
      optimum is the unpadded one, and the `Solution` is on the real mesh.  Gradients through
      a padded solve are not supported.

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
    _no_unknown_keywords("kdto.solve", unknown)
    if isinstance(ocp, MultiPhaseOCP):
        kw = dict(num_segments=num_segments, method=method, guess=guess, mesh=mesh)
        kw.update(solver=solver, dtype=dtype, state_scale=state_scale)
        kw.update(control_scale=control_scale, throw=throw, pad_to=pad_to)
        return ocp.split(solve(ocp.ocp, p, **kw))
    args, tr, real, core_states = _checked_arguments(
        ocp, p, num_segments, method, guess, mesh, solver, dtype, state_scale, control_scale,
        throw, pad_to,
    )  # fmt: skip
    what = f"kdto.solve, {real} segments" + (f" padded to {tr.num_segments}" if tr.padded else "")
    with _closure_hint(ocp), _compile_log(what, args[4]):
        sol = _solve_jit(*args)
    if tr.padded:
        sol = strip_padding(sol, real, core_states)
    return sol


def solution_shape(ocp: OCP, p=None, **solve_keywords) -> Solution:
    """The `Solution` that `kdto.solve(ocp, p, **solve_keywords)` returns, as
    `jax.ShapeDtypeStruct` leaves, without solving: the inputs are checked as `solve` checks
    them and the solve is traced, not compiled (its first call then reuses the trace).  For
    compiling what consumes a solution ahead of time (`kdto.compile_ahead`).  The keywords are
    `solve`'s (`num_segments`, `method`, `guess`, `mesh`, `solver`, `dtype`, ...)."""
    if isinstance(ocp, MultiPhaseOCP):
        raise ValueError("kdto.solution_shape: a MultiPhaseOCP is not supported; pass one phase")
    bound = inspect.signature(solve).bind(ocp, p, **solve_keywords)
    bound.apply_defaults()
    kw = dict(bound.arguments)
    _no_unknown_keywords("kdto.solution_shape", kw.pop("unknown"))
    args, tr, real, core_states = _checked_arguments(**kw)
    with _closure_hint(ocp):
        shape = eqx.filter_eval_shape(_solve_jit, *args)
    if tr.padded:
        shape = eqx.filter_eval_shape(lambda s: strip_padding(s, real, core_states), shape)
    return shape


def _checked_arguments(
    ocp,
    p,
    num_segments,
    method,
    guess,
    mesh,
    solver,
    dtype,
    state_scale,
    control_scale,
    throw,
    pad_to,
):
    """`solve`'s checks and the compiled solve's arguments: (args, transcription, real
    segment count, the solved core problem's state count)."""
    _check_ocp(ocp)
    setup = _make_setup(ocp, solver, state_scale, control_scale)
    dtype = _dtype(dtype)
    _check_reach(setup.solver, dtype)
    setup = _runtime_options(setup, dtype)
    p = {} if p is None else p
    validate_parameters(ocp, p, dtype=dtype)
    guess = _check_guess(ocp, guess)
    tr = _transcription(num_segments, method, mesh, dtype, ocp, pad_to)
    ocp, guess, setup = _lowered(ocp, guess, setup, dtype)
    real = int(tr.num_real_segments())
    if (
        tr.padded
        and isinstance(guess, Solution)
        and guess.T.ndim == 0
        and not guess.transcription.padded
        and guess.num_segments <= tr.num_segments
    ):
        # The guess padded to the same size, so that every solve of a bucket has one signature
        # (the guess's shapes are part of it); its multipliers pass only from a mesh of the
        # same real size, as they would unpadded (`_warm_multipliers` compares the sizes).
        setup = dataclasses.replace(setup, warm_multipliers=guess.num_segments == real)
        guess = pad_solution(guess, tr.num_segments)
    args = (_cast(ocp, dtype), _cast(p, dtype), _cast(guess, dtype), tr, setup, bool(throw))
    return args, tr, real, ocp.num_states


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


def _lowered(ocp: OCP, guess, setup: _Setup, dtype):
    """The core problem of an OCP with decision parameters or a free initial time
    (`kdto._augment`), with the guess and a state-scale override extended to it."""
    core = lower(ocp)
    if core is ocp:
        return ocp, guess, setup
    guess = core.layout.guess(guess, dtype)
    if setup.state_scale is not None:
        extra = (1.0,) * core.layout.num_extra
        setup = dataclasses.replace(setup, state_scale=setup.state_scale + extra)
    return core, guess, setup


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


def _runtime_options(setup: _Setup, dtype) -> _Setup:
    """The setup with the solver's runtime options as arrays of `dtype`
    (`AbstractSolver.as_runtime`), after every check has read them as numbers."""
    return dataclasses.replace(setup, solver=setup.solver.as_runtime(dtype))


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
    if batch == "compact":
        setup = dataclasses.replace(setup, compact=compacted_loop.DEFAULT_FRACTION)
    fn = eqx.filter_vmap(
        lambda p, g: _solve_impl(ocp, p, g, tr, setup), in_axes=(0, 0 if guess_batched else None)
    )
    return fn(p_batch, guess)


#: `solve_batch(..., batch=...)`'s modes (its docstring says what each does).
BATCH_MODES = ("vmap", "map", "compact")


def check_batch_mode(batch) -> None:
    """A clear error for a `batch=` that is not one of `BATCH_MODES` (before any compile)."""
    if batch not in BATCH_MODES:
        names = ", ".join(repr(m) for m in BATCH_MODES[:-1]) + f" or {BATCH_MODES[-1]!r}"
        raise ValueError(f"batch must be {names}; got {batch!r}")


def _batch_inputs(
    ocp, p_batch, guess, guess_batched, num_segments, method, mesh, solver, dtype, state_scale,
    control_scale, batch="vmap",
):  # fmt: skip
    """Checked and cast (ocp, p_batch, guess, transcription, setup) of a batched solve."""
    _check_ocp(ocp)
    setup = _make_setup(ocp, solver, state_scale, control_scale)
    check_batch_mode(batch)
    dtype = _dtype(dtype)
    _check_reach(setup.solver, dtype)
    setup = _runtime_options(setup, dtype)
    validate_parameters(ocp, p_batch, batched=True, dtype=dtype)
    if not jax.tree_util.tree_leaves(p_batch):
        raise ValueError("p_batch has no arrays to batch over")
    if guess_batched:
        _check_batched_guess(guess, p_batch)
    else:
        guess = _check_guess(ocp, guess)
    tr = _transcription(num_segments, method, mesh, dtype, ocp)
    ocp, guess, setup = _lowered(ocp, guess, setup, dtype)
    return _cast(ocp, dtype), _cast(p_batch, dtype), _cast(guess, dtype), tr, setup


#: `solve_refined`'s default mesh-size buckets: none below `max_segments`, so every solve pads
#: to `max_segments` (`_bucket_ladder`).  Measured (benchmarks/results/buckets.json, 8 -> 64
#: segments on 2 CPU cores): 2 compiled solvers and 87 s cold, against 4 and 128 s unpadded
#: and 3 and 134 s for the ladder (16, 64, 256, 1024); a compile costs tens of seconds, the
#: padded points milliseconds per iteration.
DEFAULT_BUCKETS = ()


def _bucket_ladder(buckets, max_segments: int) -> tuple[int, ...]:
    """The sizes the refinement pads to: `buckets` below `max_segments`, then `max_segments`
    itself (no mesh grows past it, so a larger bucket would only pad more); `()` for `None`."""
    if buckets is None:
        return ()
    sizes = sorted({int(b) for b in buckets})
    if any(b < 1 for b in sizes) or any(isinstance(b, bool) for b in buckets):
        raise ValueError(f"buckets must be positive integers (or None); got {buckets!r}")
    return tuple(b for b in sizes if b < max_segments) + (int(max_segments),)


def _bucket(num_segments: int, ladder: tuple[int, ...]) -> int | None:
    """The smallest size of `ladder` that holds `num_segments`, or `None` (no padding)."""
    return next((b for b in ladder if b >= num_segments), None)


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
    buckets=DEFAULT_BUCKETS,
    **solve_kwargs,
) -> tuple[Solution, list[Solution]]:
    """Solve, then bisect every segment whose error estimate (`Solution.segment_error`, in
    scaled units) exceeds `error_tol` and re-solve warm-started, up to `max_rounds` times.

    Returns the last solution and the history.  `solve_kwargs` (`solver`, `dtype`, ...) go to
    every `solve`.

    **Compiles.** A solver is compiled per mesh size (and guess layout); to share them, every
    solve pads its mesh (`solve(..., pad_to=...)`: zero-width segments that leave the optimum
    unchanged) to the smallest of `buckets` that holds it, the ladder being `buckets` below
    `max_segments` and then `max_segments` itself, and pads its `Solution` guess to the same
    size.  The default, `()`, pads every solve to `max_segments`: two compiled solvers (the
    first solve from no guess, then every warm-started one) however many rounds, for up to
    `max_segments / num_segments` times the points per iteration.  A ladder such as
    `(64, 256, 1024)` bounds that factor (by 4 above 64 segments) for a compile per bucket;
    `buckets=None` solves each mesh at its own size (each new size compiles anew).
    Gradients through a padded solve are not supported (`solve`'s `pad_to`).
    """
    ladder = _bucket_ladder(buckets, max_segments)

    def run(**kw):
        mesh = kw.get("mesh", solve_kwargs.get("mesh"))
        size = num_segments if mesh is None else np.size(mesh) - 1
        return solve(ocp, p, method=method, pad_to=_bucket(size, ladder), **kw, **solve_kwargs)

    sol = run(num_segments=num_segments, guess=guess)
    history = [sol]
    for _ in range(max_rounds):
        err = np.asarray(jnp.max(sol.segment_error, axis=1))
        if err.max() <= error_tol or sol.num_segments >= max_segments:
            break
        mesh = refine_mesh(np.asarray(sol.transcription.mesh), err, error_tol, max_segments)
        if mesh.size - 1 == sol.num_segments:
            break
        sol = run(guess=sol, mesh=mesh)
        history.append(sol)
    return sol, history
