"""Iterations of each inner solver on each problem of the test catalogue (tests/problems.py).

    .venv/bin/python benchmarks/catalogue_iterations.py [--out PATH] [--solvers ipm lbfgsb ...]

For every problem of `problems.CATALOGUE` (its own small mesh, Hermite-Simpson, float64) and
every solver ("ipm": `kdto.InteriorPoint()`, the default; "newton":
`kdto.AugmentedLagrangian(inner=kdto.BarrierNewton())`; "lbfgs":
`kdto.AugmentedLagrangian(inner=kdto.LBFGS())`, optax's L-BFGS with the bounds in the merit;
"lbfgsb": `kdto.AugmentedLagrangian(inner=kdto.LBFGSB())`, bound-constrained L-BFGS-B with
the stage-structured diagonal scaling), with that solver's default options:
status, outer and inner iteration counts, cost and its relative error against the closed-form
optimum.  Writes benchmarks/results/catalogue_iterations.json and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import _common as C

SOLVERS = (*C.INNER, "lbfgsb")


def make_solver(inner: str):
    """The solver of a column name (`_common.make_solver` for the shared ones)."""
    import kdto

    if inner == "lbfgsb":
        return kdto.AugmentedLagrangian(inner=kdto.LBFGSB())
    return C.make_solver(inner)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(C.RESULTS / "catalogue_iterations.json"))
    ap.add_argument("--solvers", nargs="+", choices=SOLVERS, default=list(SOLVERS))
    a = ap.parse_args(argv)
    solvers = tuple(a.solvers)
    jax = C.setup_jax("float64")
    sys.path.insert(0, str(C.HERE.parent / "tests"))
    from problems import CATALOGUE

    import kdto

    rows = []
    for name, (ocp, p, segments, optimum) in CATALOGUE.items():
        for inner in solvers:
            t0 = time.perf_counter()
            solver = make_solver(inner)
            sol = kdto.solve(ocp, p, num_segments=segments, solver=solver)
            cost = float(sol.cost)
            rows.append(
                {
                    "problem": name,
                    "num_segments": segments,
                    # The column name (`_common.inner_name` knows the shared three only).
                    "inner": inner,
                    "solver_repr": C.solver_repr(solver),
                    "status": kdto.RESULTS(int(sol.status)).name,
                    "outer": int(sol.iterations.outer),
                    "inner_iterations": int(sol.iterations.inner),
                    "cost": cost,
                    "optimum": optimum,
                    "rel_error": abs(cost - optimum) / abs(optimum),
                    "seconds_with_compile": time.perf_counter() - t0,
                }
            )
            print(json.dumps(rows[-1]), flush=True)
    with open(a.out, "w") as f:
        json.dump({"machine": C.machine(jax), "rows": rows}, f, indent=1)
    print("\n| problem | " + " | ".join(solvers) + " |")
    print("|---|" + "---|" * len(solvers))
    for name in CATALOGUE:
        cells = []
        for inner in solvers:
            r = next(r for r in rows if r["problem"] == name and r["inner"] == inner)
            cells.append(
                f"{r['status']} {r['outer']}/{r['inner_iterations']} ({r['rel_error']:.1e})"
            )
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
