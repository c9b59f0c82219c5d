"""Result types: status codes, solver options and the `Solution` pytree."""

from __future__ import annotations

import enum

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from kdto._transcription import Transcription


class RESULTS(enum.IntEnum):
    """Solver status codes, carried per batch element as int32 arrays (`Solution.status`)."""

    converged = 0
    max_iterations = 1
    diverged = 2
    infeasible = 3

    @property
    def message(self) -> str:
        return _MESSAGES[self]

    @classmethod
    def describe(cls, code) -> str:
        return cls(int(code)).name


_MESSAGES = {
    RESULTS.converged: "converged: constraints and stationarity within tolerance",
    RESULTS.max_iterations: "stopped at the iteration limit before reaching the tolerances",
    RESULTS.diverged: "diverged: a non-finite value appeared",
    RESULTS.infeasible: "infeasible: the constraint violation stalled at the maximum penalty",
}


#: (constraint_tol, optimality_tol) defaults per dtype.  In float32 the exact optimum of the
#: block move ends with scaled defects ~2e-7 and, with the interior point, a KKT residual
#: ~4e-5 (float64's 1e-7 / 1e-6 are out of reach); the float32 defaults leave a margin.
DEFAULT_TOLERANCES = {"float64": (1e-7, 1e-6), "float32": (1e-5, 1e-4)}

#: float32 rounding (eps = 1.2e-7) keeps violation and residual above about these: a tighter
#: explicit tolerance gets a warning from `kdto.solve`.
FLOAT32_REACH = (1e-6, 1e-5)


class SolverOptions(eqx.Module):
    r"""Options of `kdto.solve` (all static: changing one recompiles).

    - `constraint_tol`: max scaled constraint violation (defects in units of each state's scale,
      bounds in units of each variable's scale, user constraints as given).
    - `optimality_tol`: max-norm of the scaled Lagrangian gradient.
      Both default (`None`) to what the dtype can reach: 1e-7 and 1e-6 in float64, 1e-5 and
      1e-4 in float32 (`DEFAULT_TOLERANCES`); a value you pass is kept (`kdto.solve` warns
      when it is below float32's reach).  The default is filled in at construction, so
      `dataclasses.replace(options, dtype=...)` keeps the old dtype's values.
    - `inner`: the solver, one documented default for every problem: `"ipm"` (the
      default), a primal-dual interior point (one Newton step on the barrier KKT conditions per
      iteration, multipliers updated every step; see `kdto.solvers.interior_point`; path inequalities
      get slacks): `max_iterations` Newton steps at most, dual regularization
      `1 / ipm_dual_penalty`, and `ipm_stall` iterations without a 10 % fall of a violation
      above 1e-3 declare the problem infeasible.  It converges on every problem of the test
      catalogue (tests/problems.py, tests/test_defaults.py), with no more Newton steps than
      `"newton"` on any of them (benchmarks/catalogue_iterations.py; `"lbfgs"` stops at its
      iteration limit on the minimum-time and the path-constrained problems).  The two others
      run an augmented-Lagrangian loop (PHR; Nocedal & Wright 2006, Algorithm 17.4):
      `"lbfgs"` (optax's L-BFGS with its zoom line search on each subproblem) or `"newton"`
      (structured Newton on the same subproblem, block-banded Cholesky; see `kdto.solvers.newton`),
      with `max_newton` Newton iterations per outer iteration; its bounds are handled by a log
      barrier whose weight starts at `barrier_init` and falls superlinearly to `barrier_min`.
    - `max_outer`, `max_inner` (augmented Lagrangian only): outer and inner iteration limits
      (per outer iteration); `max_linesearch`: line-search steps.
    - `penalty_init` (default: 10 for L-BFGS, 1e5 for Newton), `penalty_growth`,
      `penalty_max` (default: 1e8 for L-BFGS, 1e6 for Newton): the augmented-Lagrangian
      penalty $\mu$ schedule in scaled units.
    - `inner_tol_init`: the first inner tolerance; it falls tenfold per outer iteration down to
      `optimality_tol`.
    - `memory`: L-BFGS history length.
    - `time_continuation`: for a free final time, hold T at its guess for up to this many outer
      iterations, until the scaled violation is below `time_release_violation` (0 disables).
    - `dtype`: `"float64"` (reference) or `"float32"`.
    - `state_scale`, `control_scale`: override the automatic scales (tuples or None).
    - `batch` (`solve_batch` only): `"vmap"` (default; every member steps together until the
      slowest is done, the fast path on a GPU) or `"map"` (`lax.map`: one member after the
      other, each stopping at its own iteration count; on a CPU, where vmap brings no
      parallelism, a batch then costs the sum of its single solves, not B times its slowest).
    - `linear_solver` (Newton and interior-point inner solvers): how the block-banded KKT
      matrix is factored: `"scan"` (default; the sequential Riccati-like recursion over the
      collocation nodes, `lax.scan`) or `"cyclic"` (block cyclic reduction: log2 of the node
      count sequential levels, the same factor up to rounding; for GPUs, where the scan's
      per-node steps are latency-bound).
    - `verbose`: `False` (default; nothing is added to the compiled solver) or `True`: one line
      per iteration at INFO on the `"kdto"` logger (`logging.getLogger("kdto")`; `kdto.solve`
      attaches a stderr handler when logging is not configured), from inside the compiled
      loop (`jax.debug.callback`).  Interior point: iteration, scaled objective, constraint
      violation, optimality error, barrier weight, step length (negative: a second-order
      correction; 0: rejected).  Augmented Lagrangian: one line per outer iteration (penalty,
      subproblem iterations).  Under `solve_batch` every member prints its own lines.
    """

    constraint_tol: float | None = eqx.field(static=True, default=None)
    optimality_tol: float | None = eqx.field(static=True, default=None)
    max_outer: int = eqx.field(static=True, default=40)
    max_inner: int = eqx.field(static=True, default=3000)
    max_linesearch: int = eqx.field(static=True, default=25)
    penalty_init: float | None = eqx.field(static=True, default=None)
    penalty_growth: float = eqx.field(static=True, default=10.0)
    penalty_max: float | None = eqx.field(static=True, default=None)
    inner_tol_init: float = eqx.field(static=True, default=1e-2)
    memory: int = eqx.field(static=True, default=20)
    inner: str = eqx.field(static=True, default="ipm")
    max_newton: int = eqx.field(static=True, default=60)
    barrier_init: float = eqx.field(static=True, default=0.1)
    barrier_min: float = eqx.field(static=True, default=1e-9)
    max_iterations: int = eqx.field(static=True, default=500)
    ipm_dual_penalty: float = eqx.field(static=True, default=1e6)
    ipm_stall: int = eqx.field(static=True, default=200)
    ipm_time_hold: int = eqx.field(static=True, default=50)
    time_continuation: int = eqx.field(static=True, default=3)
    time_release_violation: float = eqx.field(static=True, default=1e-3)
    dtype: str = eqx.field(static=True, default="float64")
    state_scale: tuple | None = eqx.field(static=True, default=None)
    control_scale: tuple | None = eqx.field(static=True, default=None)
    batch: str = eqx.field(static=True, default="vmap")
    linear_solver: str = eqx.field(static=True, default="scan")
    verbose: bool = eqx.field(static=True, default=False)

    def __post_init__(self):
        defaults = DEFAULT_TOLERANCES.get(self.dtype, DEFAULT_TOLERANCES["float64"])
        if self.constraint_tol is None:
            self.constraint_tol = defaults[0]
        if self.optimality_tol is None:
            self.optimality_tol = defaults[1]

    def __check_init__(self):
        if self.inner not in ("lbfgs", "newton", "ipm"):
            raise ValueError(
                f"options.inner must be 'lbfgs', 'newton' or 'ipm'; got {self.inner!r}"
            )
        if self.linear_solver not in ("scan", "cyclic"):
            raise ValueError(
                f"options.linear_solver must be 'scan' or 'cyclic'; got {self.linear_solver!r}"
            )
        if self.dtype not in ("float64", "float32"):
            raise ValueError(f"options.dtype must be 'float64' or 'float32'; got {self.dtype!r}")
        for name in ("constraint_tol", "optimality_tol", "inner_tol_init", "initial_penalty"):
            if not getattr(self, name) > 0:
                raise ValueError(f"options.{name} must be positive")
        if self.penalty_growth <= 1:
            raise ValueError("options.penalty_growth must be > 1")

    @property
    def initial_penalty(self) -> float:
        """`penalty_init`, or its default: 10 for L-BFGS, 1e5 for Newton (which is insensitive to
        the conditioning a large penalty brings, and a weak first penalty lets the first
        subproblems trade feasibility for objective, e.g. by collapsing a free final time)."""
        if self.penalty_init is not None:
            return float(self.penalty_init)
        return 1e5 if self.inner == "newton" else 10.0

    @property
    def max_penalty(self) -> float:
        """`penalty_max`, or its default: 1e8 for L-BFGS, 1e6 for Newton (a larger penalty only
        narrows the valley Newton has to follow; the multipliers do the rest)."""
        if self.penalty_max is not None:
            return float(self.penalty_max)
        return 1e6 if self.inner == "newton" else 1e8


class Multipliers(eqx.Module):
    """Lagrange multipliers at the solution (PHR sign convention: L = f + lam.c + nu.g)."""

    defects: Float[Array, "D n"]
    boundary: Float[Array, " nh"]
    path: Float[Array, "M ng"]
    lower: Float[Array, " nz"]
    upper: Float[Array, " nz"]


class Iterations(eqx.Module):
    outer: Int[Array, ""]
    inner: Int[Array, ""]


class Solution(eqx.Module):
    """The result of `kdto.solve` (a pytree; under `solve_batch` every leaf gains a batch axis).

    **Fields:**

    - `t` (M,), `x` (M, n), `u` (M, m): the collocation points (mesh nodes, and for
      Hermite-Simpson the segment midpoints interleaved); `xdot` (M, n) the dynamics there.
    - `T`: final time; `cost`: objective value (grid quadrature).
    - `status`: a `RESULTS` code; `converged`: `status == converged`.
    - `max_defect`: max scaled defect; `max_bound_violation`: max scaled bound violation;
      `max_path_violation`, `max_boundary_violation`: user constraints as given.
    - `iterations`: `outer` and total `inner` iterations (augmented Lagrangian: outer
      iterations and subproblem iterations; interior point: both count its Newton steps).
    - `kkt_residual`: max-norm of the scaled Lagrangian gradient.
    - `multipliers`: `Multipliers`; with `penalty` and `z` (the scaled decision vector) they
      define the active set and the KKT system for implicit differentiation.
    - `segment_error` (N, n): per-segment dynamics-residual integral (OptimTraj's error).
    - `transcription`: the method and mesh.
    """

    t: Float[Array, " M"]
    x: Float[Array, "M n"]
    u: Float[Array, "M m"]
    xdot: Float[Array, "M n"]
    T: Float[Array, ""]
    cost: Float[Array, ""]
    status: Int[Array, ""]
    converged: Bool[Array, ""]
    max_defect: Float[Array, ""]
    max_bound_violation: Float[Array, ""]
    max_path_violation: Float[Array, ""]
    max_boundary_violation: Float[Array, ""]
    iterations: Iterations
    kkt_residual: Float[Array, ""]
    multipliers: Multipliers
    penalty: Float[Array, ""]
    z: Float[Array, " nz"]
    segment_error: Float[Array, "N n"]
    transcription: Transcription

    @property
    def method(self) -> str:
        return self.transcription.method

    @property
    def num_segments(self) -> int:
        return self.transcription.num_segments

    @property
    def nodes(self):
        """(t, x, u) at the mesh nodes only."""
        st = self.transcription.node_stride
        return self.t[..., ::st], self.x[..., ::st, :], self.u[..., ::st, :]

    def save(self, path):
        """Write this solution (batched or not) to `path` (`.npz`, atomic, no pickle) with its
        `schema_version` and provenance (kdto / JAX versions, device, time, command); read it
        back with `kdto.load(path)`."""
        from kdto._serialize import save_solution

        return save_solution(self, path)

    def interpolate(self, t):
        """`(x(t), u(t))` from the method's own interpolant (see `kdto._transcription`).

        Works on an unbatched `Solution`; for a batch use `jax.vmap`.
        """
        if self.T.ndim:
            raise ValueError("interpolate() needs an unbatched Solution; use jax.vmap over a batch")
        return self.transcription.interpolate(self.x, self.u, self.xdot, self.T, t)

    def message(self) -> str:
        return RESULTS(int(self.status)).message if self.status.ndim == 0 else str(self.status)


def status_code(x) -> Array:
    return jnp.asarray(x, jnp.int32)
