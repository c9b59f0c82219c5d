"""The generic solver on its known-solution problems: iterations, wall time after compile and
compile time at 25 / 50 / 100 segments, for both inner solvers (issue 3's measurements).

    .venv/bin/python benchmarks/bench_solver.py                 # block move + minimum time
    .venv/bin/python benchmarks/bench_solver.py --segments 25 50

Problems (analytic answers, so the error column is against the truth):
- block move: x'' = u, rest at 0 to rest at 1 in T = 1, min int u^2 (u = 6 - 12 t, J = 12);
- minimum time: x'' = u, |u| <= 1, rest to rest over distance 1, min T (bang-bang, T* = 2).

The persistent compilation cache is off, so compile times are honest.  Compile time = first call
minus the median of three further calls (the solve alone); every clock stops after
`block_until_ready`.  Writes benchmarks/results/bench_solver.json and prints a table.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from pathlib import Path

os.environ.setdefault("JAX_ENABLE_X64", "1")
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")  # kdto/config.py

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

jax.config.update("jax_enable_x64", True)

import _common as C  # noqa: E402

import kdto  # noqa: E402
from kdto import _io  # noqa: E402

BLOCK = C.block_ocp()
MIN_TIME = kdto.OCP(
    dynamics=lambda t, x, u, p: jnp.stack([x[1], u[0]]),
    terminal_cost=lambda T, x0, xT, p: T,
    x0=[0.0, 0.0],
    xT=[1.0, 0.0],
    control_bounds=(-1.0, 1.0),
    time_bounds=(0.5, 10.0),
)
PROBLEMS = {"block_move": (BLOCK, 12.0), "min_time": (MIN_TIME, 2.0)}


def run_one(name, n, method, inner, repeats=3):
    ocp, truth = PROBLEMS[name]
    solver = C.make_solver(inner)
    f = jax.jit(lambda: kdto.solve(ocp, {}, num_segments=n, method=method, solver=solver))
    sol, first, times = C.timed(f, repeats)
    wall = statistics.median(times)
    value = float(sol.cost) if name == "block_move" else float(sol.T)
    return {
        "problem": name,
        "segments": n,
        "method": method,
        "inner": C.inner_name(solver),
        "solver_repr": C.solver_repr(solver),
        "status": kdto.RESULTS(int(sol.status)).name,
        "outer_iterations": int(sol.iterations.outer),
        "inner_iterations": int(sol.iterations.inner),
        "wall_s": wall,
        "compile_s": max(first - wall, 0.0),
        "value": value,
        "error": abs(value - truth),
        "max_defect": float(sol.max_defect),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--segments", type=int, nargs="+", default=[25, 50, 100])
    ap.add_argument("--inner", nargs="+", default=list(C.INNER), choices=C.INNER)
    ap.add_argument("--method", default="hermite_simpson")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "bench_solver.json"))
    a = ap.parse_args()
    rows = []
    hdr = f"{'problem':<11} {'N':>4} {'inner':<7} {'status':<10} {'outer':>5} {'inner it':>8} {'solve s':>8} {'compile s':>9} {'error':>9}"
    print(hdr)
    for name in PROBLEMS:
        for inner in a.inner:
            for n in a.segments:
                r = run_one(name, n, a.method, inner)
                rows.append(r)
                print(
                    f"{name:<11} {n:>4} {inner:<7} {r['status']:<10} {r['outer_iterations']:>5} "
                    f"{r['inner_iterations']:>8} {r['wall_s']:>8.4f} {r['compile_s']:>9.2f} {r['error']:>9.1e}"
                )
    doc = {
        "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "device": str(jax.devices()[0]),
        "date": time.strftime("%Y-%m-%d"),
        "load_average": os.getloadavg(),
        "rows": rows,
    }
    _io.write_json(a.out, doc)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
