r"""Time and iterations vs mesh size: kdto and IPOPT on `paper-4.1`, both transcriptions.

For each method (trapezoidal, hermite_simpson) and segment count: kdto's `solve` compiled ahead
of time (`compile_s`: trace + lower + XLA, persistent cache off), then the compiled solve timed
(`wall_s`, best of `--repeats`); its outer / inner iterations, T*, J*, status and scaled max
defect.  IPOPT (benchmarks/casadi_baseline.py) on the same NLP: `build_s` (CasADi graph +
derivatives + nlpsol), `solve_s` (median of `--repeats` after one warm-up), iterations, T*, J*.

`--block` adds the generic block move (tests/problems.py's `BLOCK`: $\ddot x = u$, $x: 0 \to 1$ at
rest in $T = 1$, $\min\int u^2$, $J^* = 12$), transcribed for IPOPT by `block_ipopt` below, so the
solver overheads can be compared on a problem with a known optimum.

    .venv/bin/python benchmarks/bench_scaling.py --segments 25 50            # CPU, quick-ish
    .venv/bin/python benchmarks/bench_scaling.py                             # 25 50 100 200
    .venv/bin/python benchmarks/bench_scaling.py --block --segments 25 50

Rows are merged into benchmarks/results/bench_scaling.json (key: problem, method, segments,
solver, device, dtype, inner).
"""

from __future__ import annotations

import argparse
import statistics
import time

import _common as C
import numpy as np

KEYS = ("problem", "method", "segments", "solver", "device", "dtype", "inner")
METHODS = ("trapezoidal", "hermite_simpson")
BLOCK_J = 12.0


block_ocp = C.block_ocp


def block_ipopt(segments: int, method: str, repeats: int) -> dict:
    """The block move transcribed like kdto (uniform mesh, boundary states fixed) for IPOPT."""
    import casadi as ca

    t0 = time.perf_counter()
    hs = method == "hermite_simpson"
    M = 2 * segments + 1 if hs else segments + 1
    h = 1.0 / segments
    X = ca.SX.sym("X", 2, M)
    U = ca.SX.sym("U", 1, M)
    f = lambda x, u: ca.vertcat(x[1], u[0])
    F = [f(X[:, j], U[:, j]) for j in range(M)]
    g = [X[:, 0] - ca.DM([0, 0]), X[:, M - 1] - ca.DM([1, 0])]
    if hs:
        w = np.zeros(M)
        w[0:-1:2] += h / 6
        w[2::2] += h / 6
        w[1::2] += 4 * h / 6
        for k in range(segments):
            a, m, b = 2 * k, 2 * k + 1, 2 * k + 2
            g.append(X[:, m] - 0.5 * (X[:, a] + X[:, b]) - h / 8 * (F[a] - F[b]))
            g.append(X[:, b] - X[:, a] - h / 6 * (F[a] + 4 * F[m] + F[b]))
    else:
        w = np.full(M, h)
        w[0] = w[-1] = h / 2
        for k in range(segments):
            g.append(X[:, k + 1] - X[:, k] - h / 2 * (F[k] + F[k + 1]))
    J = sum(float(w[j]) * U[0, j] ** 2 for j in range(M))
    z = ca.vertcat(ca.vec(X), ca.vec(U))
    opts = {"ipopt.tol": 1e-8, "ipopt.print_level": 0, "print_time": False}
    solver = ca.nlpsol("block", "ipopt", {"x": z, "f": J, "g": ca.vertcat(*g)}, opts)
    build = time.perf_counter() - t0
    times, sol = [], None
    for _ in range(max(1, repeats) + 1):
        t1 = time.perf_counter()
        sol = solver(x0=np.zeros(z.numel()), lbg=0, ubg=0)
        times.append(time.perf_counter() - t1)
    st = solver.stats()
    return {
        "build_s": build,
        "solve_s": statistics.median(times[1:]),
        "iterations": int(st["iter_count"]),
        "success": bool(st["success"]),
        "J": float(sol["f"]),
        "T": 1.0,
    }


def kdto_solve(jax, ocp, p, guess, segments, method, solver, repeats) -> dict:
    """`kdto.solve`'s program (`kdto._solve._solve_impl`, jitted as `solve` jits it, without
    `throw`) compiled ahead of time, then timed."""
    import equinox as eqx

    from kdto import _solve as S

    dtype = S._dtype("float64")
    tr = S._transcription(segments, method, None, dtype)
    setup = S._runtime_options(S._Setup(solver), dtype)  # as kdto.solve passes it
    args = (S._cast(ocp, dtype), S._cast(p, dtype), S._cast(guess, dtype), tr, setup)
    t0 = time.perf_counter()
    compiled = eqx.filter_jit(S._solve_impl).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    times, sol = [], None
    for _ in range(max(1, repeats)):
        t1 = time.perf_counter()
        sol = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t1)
    return {
        "compile_s": compile_s,
        "solve_s": min(times),
        "solve_s_all": times,
        "outer_iterations": int(sol.iterations.outer),
        "iterations": int(sol.iterations.inner),
        "converged": bool(sol.converged),
        "status": int(sol.status),
        "max_defect": float(sol.max_defect),
        "T": float(sol.T),
        "J": float(sol.cost),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--segments", type=int, nargs="+", default=[25, 50, 100, 200])
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument(
        "--inner",
        default="ipm",
        choices=C.INNER,
        help="the solver: kdto.InteriorPoint (ipm), kdto.AugmentedLagrangian with "
        "kdto.BarrierNewton (newton) or kdto.LBFGS (lbfgs)",
    )
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--block", action="store_true", help="also the block move (J* = 12)")
    ap.add_argument("--no-paper", action="store_true", help="skip paper-4.1 (block move only)")
    ap.add_argument("--no-ipopt", action="store_true")
    ap.add_argument("--out", default=str(C.RESULTS / "bench_scaling.json"))
    a = ap.parse_args(argv)
    jax = C.setup_jax("float64")
    import kdto.detumble

    meta = C.machine(jax)
    solver = C.make_solver(a.inner)
    print(f"bench_scaling on {meta['device']}; {meta['date']}; load {meta['load_average_1_5_15']}")
    problems = []
    if not a.no_paper:
        sc = kdto.detumble.scenarios.get("paper-4.1")
        problems.append(
            ("paper-4.1", kdto.detumble.problem.detumble_ocp(sc.config), sc.params,
             kdto.detumble.problem.default_guess(sc.params))
        )  # fmt: skip
    if a.block:
        problems.append(("block-move", block_ocp(), {}, None))
    rows = []
    common = dict(device=meta["device"], dtype="float64", inner=C.inner_name(solver),
                  date=meta["date"])  # fmt: skip
    for name, ocp, p, guess in problems:
        for method in a.methods:
            for n in a.segments:
                k = kdto_solve(jax, ocp, p, guess, n, method, solver, a.repeats)
                row = dict(problem=name, method=method, segments=n, solver="kdto", **common, **k)
                row["solver_repr"] = C.solver_repr(solver)
                row["load_average"] = C.load_average()
                rows.append(row)
                line = (
                    f"  {name:10s} {method:15s} N={n:4d} kdto : compile {k['compile_s']:6.1f} s,"
                    f" solve {k['solve_s']:8.3f} s, it {k['outer_iterations']}/{k['iterations']},"
                    f" T {k['T']:.5f}, J {k['J']:.7f}, {'ok' if k['converged'] else 'NOT converged'}"
                )
                print(line, flush=True)
                if not a.no_ipopt:
                    if name == "paper-4.1":
                        import casadi_baseline as cb

                        t0 = time.perf_counter()
                        prob = cb.build(n, method, **cb.SCENARIOS["paper-4.1"])
                        build = time.perf_counter() - t0
                        sols = [prob.solve() for _ in range(max(1, a.repeats) + 1)]
                        s = sols[-1]
                        ip = {
                            "build_s": build,
                            "solve_s": statistics.median(x["solve_time_s"] for x in sols[1:]),
                            "iterations": s["iterations"],
                            "success": s["success"],
                            "T": s["T"],
                            "J": s["cost"],
                            "max_defect": s["max_defect"],
                        }
                    else:
                        ip = block_ipopt(n, method, a.repeats)
                    row_i = dict(problem=name, method=method, segments=n, solver="ipopt", **common)
                    row_i.update(ip, load_average=C.load_average())
                    row["J_rel_diff_vs_ipopt"] = abs(k["J"] - ip["J"]) / abs(ip["J"])
                    row["speed_ratio_vs_ipopt"] = ip["solve_s"] / k["solve_s"]
                    rows.append(row_i)
                    print(
                        f"  {name:10s} {method:15s} N={n:4d} IPOPT: build   {ip['build_s']:6.2f} s,"
                        f" solve {ip['solve_s']:8.3f} s, it {ip['iterations']},"
                        f" T {ip['T']:.5f}, J {ip['J']:.7f}; |dJ|/J {row['J_rel_diff_vs_ipopt']:.1e}",
                        flush=True,
                    )
                if name == "block-move":
                    row["J_error_vs_exact"] = abs(k["J"] - BLOCK_J) / BLOCK_J
                C.merge_rows(a.out, rows, KEYS)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
