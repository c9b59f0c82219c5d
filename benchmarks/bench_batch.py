"""Batch throughput of kdto on random detumbling problems vs IPOPT (issue 6).

For each batch size B, the first B members of `random-<max B>` are solved in one
`kdto.solve_batch` call (one jitted `vmap` of the whole augmented-Lagrangian solve, default
guess per member).  Reported per B:

- `compile_s`: tracing + lowering + XLA compilation (ahead of time, `jit(...).lower().compile()`,
  JAX's persistent cache off), and `wall_s`: the compiled call on the batch (best of
  `--repeats`, every clock stopped after `block_until_ready`); `solves_per_s = B / wall_s`,
  `converged_solves_per_s` counts converged members only;
- `converged_fraction`, and the median / worst constraint violation over the batch, each
  member's violation being max(scaled max defect, scaled bound violation) as kdto reports them;
- IPOPT (benchmarks/casadi_baseline.py: the same NLP, exact Hessian, MUMPS, tol 1e-8) on the
  first `--ipopt-problems` members: serially in this process (one core) and with one process per
  core (multiprocessing); `ratio = solves_per_s / ipopt_solves_per_s` (single core) and
  `ratio_vs_parallel` against all cores, both from this run; and the agreement of kdto's and
  IPOPT's costs on those members.

Before any timing, kdto (the B = 1 program) and IPOPT solve `paper-4.1` at the same mesh and the
optima are compared (T*, J* within 0.5 %).

    .venv/bin/python benchmarks/bench_batch.py --quick                 # B = 1, 8 at 25 segments
    .venv/bin/python benchmarks/bench_batch.py                         # B = 1, 8, 64 at 50
    python benchmarks/bench_batch.py --batches 1 64 512 4096           # GPU
    python benchmarks/bench_batch.py --dtype float32 --batches 4096

Rows are merged into benchmarks/results/bench_batch.json (a row with the same batch, device,
dtype, inner, batch mode, segments and method is replaced), written atomically.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import _common as C
import numpy as np

KEYS = (
    "batch", "device", "dtype", "inner", "batch_mode", "max_iterations", "linear_solver",
    "segments", "method", "family", "solver_repr",
)  # fmt: skip
# The user's XLA flags (e.g. GPU compiler options), read before `import kdto` adds its CPU ones.
XLA_FLAGS = os.environ.get("XLA_FLAGS", "")


def make_solver(a):
    """The solver of `--inner` with this run's options (the dtype and the batch mode are
    arguments of `solve_batch`: `a.dtype`, `a.batch_mode`)."""
    kw = dict(
        linear_solver=getattr(a, "linear_solver", "scan"),
        max_iterations=getattr(a, "max_iterations", None),
        constraint_tol=a.constraint_tol,
        optimality_tol=a.optimality_tol,
        ipm_options=json.loads(getattr(a, "ipm_options", None) or "{}"),
    )
    if a.dtype == "float32":
        # float64's 1e-7 / 1e-6 are at or below float32 rounding (eps 1.2e-7): loosen them.
        kw["constraint_tol"] = kw["constraint_tol"] or 1e-5
        kw["optimality_tol"] = kw["optimality_tol"] or 1e-4
        kw["barrier_min"] = 1e-7
    return C.make_solver(a.inner, **kw)


def compile_batch(jax, ocp, params, guess, segments, method, solver, dtype, batch_mode):
    """AOT-compile `solve_batch`'s program for this batch (`kdto._solve._batched_solve`, jitted
    as `solve_batch` jits it); returns (callable, args, timings)."""
    import equinox as eqx

    from kdto import _solve as S

    dtype = S._dtype(dtype)
    tr = S._transcription(segments, method, None, dtype)
    setup = S._runtime_options(S._Setup(solver), dtype)  # as kdto.solve passes it
    args = (S._cast(ocp, dtype), S._cast(params, dtype), S._cast(guess, dtype), tr, setup, True,
            batch_mode)  # fmt: skip
    t0 = time.perf_counter()
    lowered = eqx.filter_jit(S._batched_solve).lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    return compiled, args, {"lower_s": t1 - t0, "xla_compile_s": t2 - t1, "compile_s": t2 - t0}


def run_batch(jax, compiled, args, repeats):
    times, sol = [], None
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        sol = jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return sol, times


def take(tree, b, jax):
    return jax.tree_util.tree_map(lambda x: x[:b], tree)


def paper_check(jax, kdto, ocp, compiled1, args1, segments, method, use_ipopt):
    """kdto (the compiled B = 1 program) vs IPOPT on paper-4.1."""
    sc = kdto.detumble.scenarios.get("paper-4.1")
    p = jax.tree_util.tree_map(lambda x: jax.numpy.asarray(x)[None], sc.params)
    g = jax.vmap(kdto.detumble.problem.default_guess)(p)
    from kdto import _solve as S

    dtype = args1[1].s_ini.dtype
    args = (args1[0], S._cast(p, dtype), S._cast(g, dtype), *args1[3:])
    t0 = time.perf_counter()
    sol = jax.block_until_ready(compiled1(*args))
    wall = time.perf_counter() - t0
    out = {
        "kdto_T": float(sol.T[0]),
        "kdto_J": float(sol.cost[0]),
        "kdto_converged": bool(sol.converged[0]),
        "kdto_wall_s": wall,
        "kdto_inner_iterations": int(sol.iterations.inner[0]),
        "kdto_outer_iterations": int(sol.iterations.outer[0]),
    }
    if use_ipopt:
        import casadi_baseline as cb

        # With the reach constraint the NLP has several local optima: IPOPT's default
        # (adaptive barrier from mu = 0.1) stops in a worse one on paper-4.1 (T* 4.752 against
        # 4.575); a monotone barrier from mu = 1e-3 finds kdto's.  Both are reported.
        settings = {
            "default": dict(mu_strategy="adaptive"),
            "monotone_mu1e-3": dict(mu_strategy="monotone", ipopt_options={"mu_init": 1e-3}),
        }
        runs = {}
        for name, opts in settings.items():
            prob = cb.build(segments, method, **cb.SCENARIOS["paper-4.1"], **opts)
            prob.solve()
            s = prob.solve()
            r = dict(T=s["T"], J=s["cost"], iterations=s["iterations"],
                     solve_s=s["solve_time_s"], success=s["success"])  # fmt: skip
            r["rel_dT"] = abs(out["kdto_T"] - s["T"]) / abs(s["T"])
            r["rel_dJ"] = abs(out["kdto_J"] - s["cost"]) / abs(s["cost"])
            r["agree"] = bool(r["rel_dT"] <= 5e-3 and r["rel_dJ"] <= 5e-3)
            runs[name] = r
        d = runs["default"]
        out.update(
            ipopt_T=d["T"],
            ipopt_J=d["J"],
            ipopt_iterations=d["iterations"],
            ipopt_solve_s=d["solve_s"],
            ipopt_success=d["success"],
            rel_dT=d["rel_dT"],
            rel_dJ=d["rel_dJ"],
            ipopt_settings=runs,
        )
        out["agree_0.5pct"] = any(r["agree"] for r in runs.values())
        out["agree_with"] = [k for k, r in runs.items() if r["agree"]]
    return out


def ipopt_throughput(params, k, segments, method, processes, parallel=True):
    import ipopt_bench as ib

    probs = ib.problems_of(params, k)
    w = ib.weights_of(params)
    ser = ib.serial(probs, segments, method, w)
    par = ib.parallel(probs, segments, method, w, processes) if parallel else None
    return ser, par


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batches", type=int, nargs="+", default=None, help="default 1 8 64")
    ap.add_argument("--segments", type=int, default=None, help="default 50 (25 with --quick)")
    ap.add_argument(
        "--method", default="hermite_simpson", choices=("hermite_simpson", "trapezoidal")
    )
    ap.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    ap.add_argument(
        "--family",
        default="random",
        choices=("random", "near-4.1"),
        help="problem family: random-B (default) or near-4.1-B (perturbations of paper-4.1)",
    )
    ap.add_argument(
        "--inner",
        default="ipm",
        choices=C.INNER,
        help="the solver: kdto.InteriorPoint (ipm), kdto.AugmentedLagrangian with "
        "kdto.BarrierNewton (newton) or kdto.LBFGS (lbfgs)",
    )
    ap.add_argument(
        "--batch-mode",
        default="vmap",
        choices=("vmap", "map", "compact"),
        help="solve_batch(batch=...): vmap (members step together), map (one after the other) "
        "or compact (vmap, the last ones running as a smaller batch)",
    )
    ap.add_argument(
        "--max-iterations",
        type=int,
        default=None,
        help="InteriorPoint.max_steps (interior point; default 500): a vmapped batch "
        "runs until its slowest member stops, so a cap near the converged members' worst "
        "count trades a few marginal members for throughput",
    )
    ap.add_argument(
        "--linear-solver",
        default="scan",
        choices=C.LINEAR_SOLVERS,
        help="the KKT factorization: kdto.BlockCholesky (scan) or kdto.CyclicReduction (cyclic)",
    )
    ap.add_argument("--ipm-options", default=None,
                    help='more InteriorPoint fields, JSON (e.g. \'{"bound_multiplier_init": 1}\')')  # fmt: skip
    ap.add_argument("--constraint-tol", type=float, default=None)
    ap.add_argument("--optimality-tol", type=float, default=None)
    ap.add_argument("--repeats", type=int, default=None, help="timed calls (default 1 CPU, 2 GPU)")
    ap.add_argument("--ipopt-problems", type=int, default=None, help="IPOPT sample (default 8)")
    ap.add_argument("--ipopt-processes", type=int, default=None, help="default os.cpu_count()")
    ap.add_argument("--no-ipopt", action="store_true", help="skip IPOPT (ratios left empty)")
    ap.add_argument("--no-check", action="store_true", help="skip the paper-4.1 optimum check")
    ap.add_argument(
        "--quick", action="store_true", help="B = 1, 8 at 25 segments, 4 IPOPT problems"
    )
    ap.add_argument("--out", default=str(C.RESULTS / "bench_batch.json"))
    a = ap.parse_args(argv)
    if a.quick:
        a.batches = a.batches or [1, 8]
        a.segments = a.segments or 25
        a.ipopt_problems = a.ipopt_problems or 4
    a.batches = sorted(set(a.batches or [1, 8, 64]))
    a.segments = a.segments or 50
    a.ipopt_problems = a.ipopt_problems or 8

    jax = C.setup_jax(a.dtype)
    import kdto.detumble

    meta = C.machine(jax)
    gpu = meta["platform"] != "cpu"
    repeats = a.repeats or (2 if gpu else 1)
    solver = make_solver(a)
    ctol, otol = solver.tolerances(a.dtype)
    print(
        f"bench_batch on {meta['device']}; jax {meta['jax']}; {meta['date']}; "
        f"load average {meta['load_average_1_5_15']}"
    )
    print(
        f"  {a.segments} segments, {a.method}, {a.dtype}, inner={C.inner_name(solver)}, "
        f"linear_solver={C.linear_solver_name(solver)}, "
        f"max_iterations={C.max_iterations_of(solver)}, "
        f"constraint_tol={ctol:g}, optimality_tol={otol:g}; {C.solver_repr(solver)}"
    )
    compile_args = (a.segments, a.method, solver, a.dtype, a.batch_mode)
    bmax = max(a.batches)
    t0 = time.perf_counter()
    sc = kdto.detumble.scenarios.get(f"{a.family}-{bmax}")
    ocp = kdto.detumble.problem.detumble_ocp(sc.config)
    guess_all = jax.vmap(kdto.detumble.problem.default_guess)(sc.params)
    print(f"  built {a.family}-{bmax} in {time.perf_counter() - t0:.1f} s", flush=True)

    # IPOPT on the common first members (done first, while the CPU is otherwise idle).
    ser = par = None
    if not a.no_ipopt:
        k = min(a.ipopt_problems, bmax)
        ser, par = ipopt_throughput(sc.params, k, a.segments, a.method, a.ipopt_processes)
        print(
            f"  IPOPT on {k} problems: serial {ser['solves_per_s']:.3f} solves/s "
            f"(median {ser['median_solve_s']:.3f} s, {ser['median_iterations']:.0f} it, "
            f"success {ser['success_fraction']:.2f}, build {ser['build_s']:.2f} s); "
            f"{par['processes']} processes {par['solves_per_s']:.3f} solves/s",
            flush=True,
        )

    compiled1 = args1 = None
    rows = []
    check = None
    for b in a.batches:
        params, guess = take(sc.params, b, jax), take(guess_all, b, jax)
        compiled, args, ct = compile_batch(jax, ocp, params, guess, *compile_args)
        print(f"  B={b}: compiled in {ct['compile_s']:.1f} s", flush=True)
        if b == 1:
            compiled1, args1 = compiled, args
        if check is None and not a.no_check:
            if compiled1 is None:
                p1, g1 = take(sc.params, 1, jax), take(guess_all, 1, jax)
                compiled1, args1, _ = compile_batch(jax, ocp, p1, g1, *compile_args)
            check = paper_check(
                jax, kdto, ocp, compiled1, args1, a.segments, a.method, not a.no_ipopt
            )
            line = f"  paper-4.1 check: kdto T*={check['kdto_T']:.5f} J*={check['kdto_J']:.7f}"
            line += f" ({check['kdto_inner_iterations']} inner it, {check['kdto_wall_s']:.2f} s)"
            if "ipopt_T" in check:
                line += (
                    f"; IPOPT T*={check['ipopt_T']:.5f} J*={check['ipopt_J']:.7f}"
                    f" ({check['ipopt_iterations']} it, {check['ipopt_solve_s']:.3f} s);"
                    f" |dT|/T={check['rel_dT']:.1e} |dJ|/J={check['rel_dJ']:.1e}"
                    f" -> {'AGREE' if check['agree_0.5pct'] else 'DISAGREE'} within 0.5 %"
                )
                for k, r in check["ipopt_settings"].items():
                    line += f"\n    IPOPT {k}: T*={r['T']:.5f} J*={r['J']:.7f} agree={r['agree']}"

            print(line, flush=True)
        sol, times = run_batch(jax, compiled, args, repeats)
        wall = min(times)
        st = C.violation_stats(sol)
        row = {
            "batch": b,
            "device": meta["device"],
            "dtype": a.dtype,
            "inner": C.inner_name(solver),
            "solver_repr": C.solver_repr(solver),
            "batch_mode": a.batch_mode,
            "max_iterations": C.max_iterations_of(solver),
            "linear_solver": C.linear_solver_name(solver),
            "segments": a.segments,
            "method": a.method,
            "family": a.family,
            "xla_flags": XLA_FLAGS,
            **ct,
            "wall_s": wall,
            "wall_s_all": times,
            "solves_per_s": b / wall,
            "converged_solves_per_s": st["converged"] / wall,
            **st,
            "constraint_tol": ctol,
            "optimality_tol": otol,
            "date": meta["date"],
            "load_average": C.load_average(),
            "host_cpu": meta["host_cpu"],
            "cpu_count": meta["cpu_count"],
            "jax": meta["jax"],
        }
        if ser is not None:
            k = ser["problems"]
            kc = np.asarray(sol.cost[: min(k, b)], np.float64)
            ic = np.asarray([r["cost"] for r in ser["results"]][: kc.size])
            rel = np.abs(kc - ic) / np.abs(ic)
            row.update(
                ipopt_solves_per_s=ser["solves_per_s"],
                ipopt_parallel_solves_per_s=par["solves_per_s"],
                ipopt_processes=par["processes"],
                ipopt_problems=k,
                ipopt_success_fraction=ser["success_fraction"],
                ipopt_median_iterations=ser["median_iterations"],
                ratio=row["solves_per_s"] / ser["solves_per_s"],
                converged_ratio=row["converged_solves_per_s"] / ser["solves_per_s"],
                ratio_vs_parallel=row["solves_per_s"] / par["solves_per_s"],
                cost_vs_ipopt_max_rel=float(np.max(rel)),
                cost_vs_ipopt_within_0_5pct=int(np.sum(rel <= 5e-3)),
                cost_vs_ipopt_compared=int(rel.size),
            )
        else:
            row.update(ipopt_solves_per_s=None, ratio=None)
        if check is not None:
            row["paper_check"] = check
        rows.append(row)
        print(
            f"  B={b}: wall {wall:.3f} s, {row['solves_per_s']:.2f} solves/s, converged "
            f"{st['converged_fraction']:.3f}, violation median {st['median_constraint_violation']:.1e}"
            f" worst {st['worst_constraint_violation']:.1e}, inner it median "
            f"{st['inner_iterations_median']:.0f} max {st['inner_iterations_max']}",
            flush=True,
        )
        C.merge_rows(a.out, [row], KEYS)  # keep what is done if a later batch fails

    print()
    hdr = (
        f"{'B':>5} {'compile s':>9} {'wall s':>8} {'solves/s':>9} {'conv.':>6} {'med viol':>8}"
        f" {'worst viol':>10} {'IPOPT/s':>8} {'IPOPT/s (n)':>12} {'ratio':>7} {'vs n':>7}"
    )
    print(hdr)
    for r in rows:
        par_s = (
            f"{r['ipopt_parallel_solves_per_s']:.2f} ({r['ipopt_processes']})"
            if r.get("ipopt_parallel_solves_per_s")
            else "-"
        )
        print(
            f"{r['batch']:5d} {r['compile_s']:9.1f} {r['wall_s']:8.3f} {r['solves_per_s']:9.2f}"
            f" {r['converged_fraction']:6.3f} {r['median_constraint_violation']:8.1e}"
            f" {r['worst_constraint_violation']:10.1e} {C.fmt(r.get('ipopt_solves_per_s'), '.2f'):>8}"
            f" {par_s:>12} {C.fmt(r.get('ratio'), '.3f'):>7} {C.fmt(r.get('ratio_vs_parallel'), '.3f'):>7}"
        )
    print(f"wrote {a.out} (load average now {C.load_average()}; {os.cpu_count()} cores)")


if __name__ == "__main__":
    main()
