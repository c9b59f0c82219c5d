"""Does a new tolerance or step limit recompile the solver?  `InteriorPoint`'s runtime options
(`constraint_tol`, `optimality_tol`, `max_steps`: arrays in the compiled solve,
`InteriorPoint.as_runtime`) against one that shapes the program (`max_restorations`).

    .venv/bin/python benchmarks/runtime_options.py [--scenario paper-4.1] [--segments 50]
        [--out benchmarks/results/runtime_options.json]

Each row: one `kdto.solve` of the scenario in this process, in order, persistent cache off;
`compiled` says whether the call compiled the solver (JAX's compile events of the call).
"""

import argparse
import time

import _common as C

SOLVERS = (
    ("default", {}),
    ("constraint_tol=1e-8, optimality_tol=1e-7", {"constraint_tol": 1e-8, "optimality_tol": 1e-7}),
    ("max_steps=300", {"max_steps": 300}),
    ("constraint_tol=1e-6 (looser)", {"constraint_tol": 1e-6}),
    ("max_restorations=4 (shapes the program)", {"max_restorations": 4}),
)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-4.1")
    ap.add_argument("--segments", type=int, default=50)
    ap.add_argument("--out", default="benchmarks/results/runtime_options.json")
    a = ap.parse_args(argv)
    jax = C.setup_jax()
    import kdto
    import kdto.detumble as D

    events = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda e, d, **k: events.append(d) if e.endswith("backend_compile_duration") else None
    )
    sc = D.scenarios.get(a.scenario)
    ocp = D.problem.detumble_ocp(sc.config)
    guess = D.problem.default_guess(sc.params)
    rows = []
    for label, options in SOLVERS:
        solver = kdto.InteriorPoint(**options)
        n0 = len(events)
        t = time.perf_counter()
        sol = kdto.solve(ocp, sc.params, guess=guess, num_segments=a.segments, solver=solver,
                         throw=False)  # fmt: skip
        jax.block_until_ready(sol.cost)
        wall = time.perf_counter() - t
        row = {
            "solver": label, "wall_s": wall, "compiled": len(events) > n0,
            "xla_compile_s": sum(events[n0:]), "status": int(sol.status),
            "iterations": int(sol.iterations.outer), "T": float(sol.T),
            "kkt_residual": float(sol.kkt_residual),
        }  # fmt: skip
        rows.append(row)
        print(f"  {label:42s} {wall:7.2f} s  compiled={row['compiled']!s:5s}  status "
              f"{row['status']}  {row['iterations']:3d} steps  T={row['T']:.6f}", flush=True)  # fmt: skip
    C.write_doc(a.out, "runtime_options.py", argv, rows, **C.machine(jax))


if __name__ == "__main__":
    main()
