"""Shared pieces of the kdto benchmarks: JAX set-up, machine description, result rows.

Kept free of JAX at import time (the IPOPT worker processes import `benchmarks/ipopt_bench.py`,
not this), so `setup_jax` can still choose float64 / float32 and the platform.
"""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

# One BLAS thread: jaxlib's CPU LAPACK calls (Cholesky, triangular solves) and casadi's MUMPS go
# through OpenBLAS, whose worker threads on a shared 2-core machine turn a 48x48 triangular
# solve into a 4-16 ms wait for the scheduler (measured; RESULTS.md).  Batches are parallel
# through vmap / processes instead.  Must be set before numpy or scipy first loads OpenBLAS.
for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))


def setup_jax(dtype: str = "float64"):
    """float64 or float32 through `kdto.setup`, with JAX's persistent compilation cache *off*
    (so every compile time printed is a cold compile).  Returns the `jax` module."""
    import kdto

    kdto.setup(x64=(dtype == "float64"))
    import jax

    jax.config.update("jax_enable_compilation_cache", False)
    return jax


#: The solvers a benchmark's `--inner` picks, by the short names its result rows carry under
#: "inner": the interior point, the augmented Lagrangian with barrier Newton or L-BFGS.
INNER = ("ipm", "newton", "lbfgs")
#: `--linear-solver`: the KKT factorization, block Cholesky (a scan) or cyclic reduction of
#: the condensed matrix (`cyclic-inverse`: with `inverse_blocks=True`), or the stage-wise
#: factorization of the augmented one (`Riccati`, one
#: refinement step; interior point only).
LINEAR_SOLVERS = ("scan", "cyclic", "cyclic-inverse", "riccati")


def linear_solver_of(name: str):
    """The KKT factorization of a benchmark's `--linear-solver` name: `scan` -> None (the
    solvers' default, `kdto.BlockCholesky()`), `cyclic` / `cyclic-inverse` ->
    `kdto.CyclicReduction(inverse_blocks=False / True)`, `riccati` ->
    `kdto.Riccati(refinement_steps=1)`, `riccatiK` -> `kdto.Riccati(refinement_steps=K)`."""
    import kdto

    if name == "scan":
        return None
    if name in ("cyclic", "cyclic-inverse"):
        return kdto.CyclicReduction(inverse_blocks=name == "cyclic-inverse")
    if name == "riccati":
        return kdto.Riccati(refinement_steps=1)
    if name.startswith("riccati") and name[7:].isdigit():
        return kdto.Riccati(refinement_steps=int(name[7:]))
    raise ValueError(f"linear_solver must be one of {LINEAR_SOLVERS} or riccatiK; got {name!r}")


def make_solver(
    inner: str = "ipm",
    *,
    linear_solver: str = "scan",
    max_iterations: int | None = None,
    constraint_tol: float | None = None,
    optimality_tol: float | None = None,
    barrier_min: float | None = None,
    ipm_options: dict | None = None,
):
    """The kdto solver object of an `--inner` name with the benchmark's options (None: the
    solver's default).  `max_iterations` caps the interior point's steps (the augmented
    Lagrangian keeps its own limits); `linear_solver` applies where a Newton system is
    factored (interior point, barrier Newton); `barrier_min` where there is a barrier;
    `ipm_options`: more `InteriorPoint` fields (e.g. `{"bound_multiplier_init": 1.0}`)."""
    import kdto

    if inner not in INNER:
        raise ValueError(f"inner must be one of {INNER}; got {inner!r}")
    if linear_solver not in LINEAR_SOLVERS:
        raise ValueError(f"linear_solver must be one of {LINEAR_SOLVERS}; got {linear_solver!r}")
    # The default (BlockCholesky) is left to the solver, so that its repr stays short.
    obj = linear_solver_of(linear_solver)
    lin = {} if obj is None else {"linear_solver": obj}
    if linear_solver == "riccati" and inner != "ipm":
        raise ValueError("--linear-solver riccati is an interior-point option (--inner ipm)")
    tols = {k: v for k, v in (("constraint_tol", constraint_tol),
                              ("optimality_tol", optimality_tol)) if v is not None}  # fmt: skip
    barrier = {} if barrier_min is None else {"barrier_min": barrier_min}
    if inner == "ipm":
        steps = {} if max_iterations is None else {"max_steps": max_iterations}
        return kdto.InteriorPoint(**lin, **steps, **barrier, **tols, **(ipm_options or {}))
    if inner == "newton":
        return kdto.AugmentedLagrangian(inner=kdto.BarrierNewton(**lin, **barrier), **tols)
    return kdto.AugmentedLagrangian(inner=kdto.LBFGS(), **tols)


def inner_name(solver) -> str:
    """The short name ("ipm", "newton", "lbfgs", "lbfgsb") of a kdto solver object (result
    rows)."""
    import kdto

    if isinstance(solver, kdto.InteriorPoint):
        return "ipm"
    if isinstance(solver, kdto.AugmentedLagrangian):
        if isinstance(solver.inner, kdto.BarrierNewton):
            return "newton"
        return "lbfgsb" if isinstance(solver.inner, kdto.LBFGSB) else "lbfgs"
    return type(solver).__name__


def linear_solver_name(solver) -> str:
    """ "scan" (`BlockCholesky`), "cyclic" (`CyclicReduction`), "cyclic-inverse" (with
    `inverse_blocks`) or "riccati" (`Riccati`): the factorization the solver's Newton systems
    use (result rows)."""
    import kdto

    lin = solver.linear_solver
    if isinstance(lin, kdto.Riccati):
        return "riccati"
    if isinstance(lin, kdto.CyclicReduction):
        return "cyclic-inverse" if lin.inverse_blocks else "cyclic"
    return "scan"


def solver_repr(solver) -> str:
    """The solver object on one line, its non-default options spelled out (result rows)."""
    import equinox as eqx

    return eqx.tree_pformat(solver, width=10**6)


def max_iterations_of(solver) -> int | None:
    """The interior point's step limit (`InteriorPoint.max_steps`, the old
    `max_iterations`); None for the augmented Lagrangian (its limits are per loop)."""
    import kdto

    return solver.max_steps if isinstance(solver, kdto.InteriorPoint) else None


def block_ocp():
    """The generic block move (tests/problems.py's `BLOCK`): x'' = u, rest at 0 to rest at 1 in
    T = 1, min int u^2 (J* = 12)."""
    import jax.numpy as jnp

    from kdto import OCP

    return OCP(
        dynamics=lambda t, x, u, p: jnp.stack([x[1], u[0]]),
        running_cost=lambda t, x, u, p: u[0] ** 2,
        x0=[0.0, 0.0],
        xT=[1.0, 0.0],
        time_bounds=(1.0, 1.0),
        num_controls=1,
    )


def cpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return platform.processor() or platform.machine()


def gpu_name() -> str | None:
    try:
        out = subprocess.run(
            ["nvidia-smi", "--query-gpu=name,memory.total,driver_version", "--format=csv,noheader"],
            capture_output=True,
            text=True,
            timeout=20,
        )
        return out.stdout.strip().splitlines()[0] if out.returncode == 0 and out.stdout else None
    except (OSError, subprocess.SubprocessError, IndexError):
        return None


def load_average() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def device_label(jax) -> str:
    """'cpu (<model>, <n> cores)' or 'gpu (<card>)': the `device` key of every result row."""
    dev = jax.devices()[0]
    if dev.platform == "cpu":
        return f"cpu ({cpu_model()}, {os.cpu_count()} cores)"
    return f"{dev.platform} ({getattr(dev, 'device_kind', '') or gpu_name()})"


def machine(jax=None) -> dict:
    meta = {
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "host_cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "load_average_1_5_15": load_average(),
        "python": platform.python_version(),
        "gpu": gpu_name(),
        "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
    }
    if jax is not None:
        import jaxlib

        meta.update(
            jax=jax.__version__,
            jaxlib=jaxlib.__version__,
            platform=jax.devices()[0].platform,
            devices=len(jax.devices()),
            device=device_label(jax),
        )
    return meta


def merge_rows(path: str | os.PathLike, rows: list[dict], keys: tuple[str, ...]) -> list[dict]:
    """Replace the rows of the JSON list at `path` that match a new row on `keys`, append the
    others, and write the file atomically (temp file + rename, `kdto._io.write_json`)."""
    from kdto import _io

    path = Path(path)
    old = []
    if path.exists():
        try:
            old = _io.read_json(path)
        except (OSError, ValueError):
            old = []
        if not isinstance(old, list):
            old = []
    key = lambda r: tuple(r.get(k) for k in keys)
    new_keys = {key(r) for r in rows}
    merged = [r for r in old if key(r) not in new_keys] + list(rows)
    _io.write_json(path, merged)
    return merged


def violation_stats(sol) -> dict:
    """Per-member constraint violation = max(scaled max defect, scaled bound violation); its
    median and worst over the batch, and the converged fraction."""
    import numpy as np

    d = np.asarray(sol.max_defect, dtype=np.float64).reshape(-1)
    b = np.asarray(sol.max_bound_violation, dtype=np.float64).reshape(-1)
    v = np.maximum(np.nan_to_num(d, nan=np.inf), np.nan_to_num(b, nan=np.inf))
    conv = np.asarray(sol.converged).reshape(-1)
    inner = np.asarray(sol.iterations.inner).reshape(-1)
    outer = np.asarray(sol.iterations.outer).reshape(-1)
    status = np.asarray(sol.status).reshape(-1)
    return {
        "converged_fraction": float(conv.mean()),
        "converged": int(conv.sum()),
        "status_counts": {int(s): int((status == s).sum()) for s in np.unique(status)},
        "median_constraint_violation": float(np.median(v)),
        "worst_constraint_violation": float(np.max(v)),
        "median_defect": float(np.median(d)),
        "worst_defect": float(np.nanmax(d)) if np.isfinite(d).any() else None,
        "worst_bound_violation": float(np.nanmax(b)) if np.isfinite(b).any() else None,
        "inner_iterations_median": float(np.median(inner)),
        "inner_iterations_max": int(inner.max()),
        "inner_iterations_p90": float(np.percentile(inner, 90)),
        "inner_iterations_p99": float(np.percentile(inner, 99)),
        # the member-steps that count (a `batch="compact"` row's work; roofline.py)
        "inner_iterations_sum": int(inner.sum()),
        # what a lower step limit would keep: members converged within k steps
        "converged_within": {k: int((conv & (inner <= k)).sum()) for k in (100, 200, 300, 400)},
        "outer_iterations_max": int(outer.max()),
    }


def timed(fn, repeats: int):
    """(result, first call's seconds, list of `repeats` later calls' seconds) of `fn()`, each
    call waited for (`jax.block_until_ready`): the first includes any compilation."""
    import jax

    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return out, first, times


class Timer:
    def __enter__(self):
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.s = time.perf_counter() - self.t0
        return False


def fmt(x, spec=".3g"):
    if x is None:
        return "-"
    try:
        return format(x, spec)
    except (TypeError, ValueError):
        return str(x)


def write_doc(out, script: str, argv, rows: list, **extra) -> None:
    """Write a results file (atomically): the machine, the date, `extra` (e.g. the load before
    the run), the command that made it and its rows."""
    from kdto import io

    io.write_json(out, {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        **extra,
        "command": f"python benchmarks/{script} " + " ".join(argv or sys.argv[1:]),
        "rows": rows,
    })  # fmt: skip


def interior_point_start(ocp, p, guess, segments: int):
    """The collocation NLP of `ocp` at parameters `p` (Hermite-Simpson, `segments`, float64,
    the scaling `kdto.solve` computes from `guess`), the default `InteriorPoint` and its first
    state: the pieces `kdto.solve` builds internally, for benchmarks that inspect one iteration.
    The one place the benchmarks reach into kdto's private modules."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from kdto import _solve as S
    from kdto._nlp import _build_nlp

    tr = S._transcription(segments, "hermite_simpson", None, jnp.float64, ocp)
    setup = S._make_setup(ocp, None, None, None)
    scaling, z0 = jax.jit(lambda p: S._prepare(ocp, p, guess, tr, setup))(p)
    nlp = _build_nlp(ocp, tr, p, scaling)
    return nlp, setup.solver, eqx.filter_jit(setup.solver.init)(nlp, z0)
