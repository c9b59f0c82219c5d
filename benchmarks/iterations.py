"""Iteration counts of kdto's interior point against IPOPT on random detumbling problems
(issue 19, goal 4: "fewer iterations").

    .venv/bin/python benchmarks/iterations.py [--n 64] [--segments 50] [--label after]
        [--baseline] [--kdto-options '{"max_steps": 500}'] [--members k] [--no-ipopt]
        [--ipopt-monotone] [--ipopt-options '{"kappa_d": 0}'] [--linear-solver riccati]
        [--dtype float32] [--start s] [--only i,j,...] [--out benchmarks/results/iterations.json]

Solves the members of `random-<n>` one at a time with `kdto.solve` (one compile, then one call
per member, each from `detumble.default_guess`) and, on the same NLP from the same guess, with
IPOPT (`casadi_baseline`: exact Hessian, MUMPS, tol 1e-8, its default adaptive barrier; with
`--ipopt-monotone` also the monotone barrier from mu = 0.1, the rule kdto follows).  Records each
member's iterations and status, median / p90 / p99 / max, the number at the iteration limit, and
paper-4.1's iterations, under `runs[<label>]` of benchmarks/results/iterations.json (the rows of
other labels are kept, so a run before a change and one after it sit side by side; the IPOPT
rows are kept unless IPOPT is run again).  The file is written atomically.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import tempfile
import time

import _common as C
import numpy as np

OUT = C.RESULTS / "iterations.json"


def summary(its, limit=None, ok=None) -> dict:
    a = np.asarray(its, float)
    out = {
        "n": int(a.size),
        "median": float(np.median(a)),
        "mean": float(np.mean(a)),
        "p90": float(np.percentile(a, 90)),
        "p99": float(np.percentile(a, 99)),
        "max": float(np.max(a)),
    }
    if limit is not None:
        out["at_limit"] = int(np.sum(a >= limit))
    if ok is not None:
        out["converged"] = int(np.sum(ok))
    return out


def run_kdto(
    jax, kdto, sc, members, segments, options, linear_solver="scan", dtype="float64"
) -> dict:
    import kdto.detumble
    from kdto.detumble import problem as dt

    # This script's rows name `kdto.Riccati()` (no refinement) "riccati" (the others' riccati0).
    lin = C.linear_solver_of("riccati0" if linear_solver == "riccati" else linear_solver)
    solver = kdto.InteriorPoint(**options, **({} if lin is None else {"linear_solver": lin}))
    ocp = dt.detumble_ocp(sc.config)
    rows = []
    t_all = time.perf_counter()
    for i in members:
        p = jax.tree_util.tree_map(lambda x: jax.numpy.asarray(x)[i], sc.params)
        t0 = time.perf_counter()
        sol = kdto.solve(ocp, p, num_segments=segments, solver=solver, guess=dt.default_guess(p),
                         dtype=dtype)  # fmt: skip
        it = int(sol.iterations.outer)
        rows.append(
            dict(
                member=i,
                iterations=it,
                status=kdto.RESULTS(int(sol.status)).name,
                converged=bool(sol.converged),
                T=float(sol.T),
                cost=float(sol.cost),
                wall_s=time.perf_counter() - t0,
            )
        )
        print(f"  kdto {i:3d}: {it:4d} it {rows[-1]['status']:14s} T={rows[-1]['T']:.4f} "
              f"J={rows[-1]['cost']:.6f} ({rows[-1]['wall_s']:.1f} s)", flush=True)  # fmt: skip
    wall = time.perf_counter() - t_all
    # paper-4.1 at the same mesh.
    sp = kdto.detumble.scenarios.get("paper-4.1")
    ocp41 = dt.detumble_ocp(sp.config)
    s41 = kdto.solve(ocp41, sp.params, num_segments=segments, solver=solver,
                     guess=dt.default_guess(sp.params), dtype=dtype)  # fmt: skip
    its = [r["iterations"] for r in rows]
    return {
        "solver": repr(solver),
        "options": options,
        "linear_solver": linear_solver,
        "dtype": dtype,
        "wall_s": wall,
        "members": rows,
        "summary": summary(its, solver.max_steps, [r["converged"] for r in rows]),
        "paper_4.1": dict(
            iterations=int(s41.iterations.outer),
            status=kdto.RESULTS(int(s41.status)).name,
            T=float(s41.T),
            cost=float(s41.cost),
        ),
    }


def run_ipopt(sc, n, members, segments, mu_strategy, mu_init=None, extra=None) -> dict:
    import casadi_baseline as cb
    import ipopt_bench as ib

    probs = ib.problems_of(sc.params, n)
    w = ib.weights_of(sc.params)
    opts = ({} if mu_init is None else {"mu_init": mu_init}) | (extra or {})
    prob = cb.build(segments, "hermite_simpson", mu_strategy=mu_strategy, ipopt_options=opts, **w)
    rows = []
    for i in members:
        s0, s1 = probs[i]
        s = prob.solve(s_ini=s0, s_fin=s1)
        rows.append(dict(member=i, iterations=int(s["iterations"]), success=bool(s["success"]),
                         T=float(s["T"]), cost=float(s["cost"])))  # fmt: skip
    p41 = cb.build(segments, "hermite_simpson", mu_strategy=mu_strategy, ipopt_options=opts,
                   **cb.SCENARIOS["paper-4.1"])  # fmt: skip
    s = p41.solve()
    its = [r["iterations"] for r in rows]
    return {
        "settings": dict(mu_strategy=mu_strategy, tol=1e-8, max_iter=prob_max_iter(cb), **opts),
        "members": rows,
        "summary": summary(its, prob_max_iter(cb), [r["success"] for r in rows]),
        "paper_4.1": dict(
            iterations=int(s["iterations"]),
            success=bool(s["success"]),
            T=float(s["T"]),
            cost=float(s["cost"]),
        ),  # fmt: skip
    }


def prob_max_iter(cb):
    import inspect

    return inspect.signature(cb.CasadiDetumble.__init__).parameters["max_iter"].default


def write(doc, label, out=OUT):
    """Merge `doc["runs"][label]` into the file as it is now (another run may have written
    other labels meanwhile), atomically."""
    out.parent.mkdir(parents=True, exist_ok=True)
    cur = json.loads(out.read_text()) if out.exists() else {}
    cur.setdefault("runs", {})[label] = doc["runs"][label]
    doc = {**doc, "runs": cur["runs"]}
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=".iterations.", suffix=".json")
    with os.fdopen(fd, "w") as fh:
        json.dump(doc, fh, indent=1)
    os.replace(tmp, out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=64, help="random-<n> members (default 64)")
    ap.add_argument("--segments", type=int, default=50)
    ap.add_argument("--out", default=str(OUT), help="the JSON (default %(default)s)")
    ap.add_argument("--members", type=int, default=None, help="only the first k (screening)")
    ap.add_argument("--start", type=int, default=0,
                    help="skip the first s members (a second sample: --n 128 --start 64)")  # fmt: skip
    ap.add_argument("--only", default=None,
                    help="only these members, comma-separated (e.g. another run's failures)")  # fmt: skip
    ap.add_argument("--label", default="kdto", help="row name under runs (default kdto)")
    ap.add_argument("--kdto-options", default="{}", help="InteriorPoint(**options), JSON")
    ap.add_argument("--baseline", action="store_true",
                    help="the solver before issue 19's change (inertia_zero_first=False)")  # fmt: skip
    ap.add_argument("--linear-solver", default="scan",
                    choices=("scan", "cyclic", "cyclic-inverse", "riccati", "riccati1", "riccati2"),
                    help="the KKT factorization: BlockCholesky (default), CyclicReduction, "
                         "Riccati (the augmented system, defects exact; riccati1/2: with 1/2 "
                         "refinement steps)")  # fmt: skip
    ap.add_argument("--dtype", choices=("float64", "float32"), default="float64",
                    help="kdto's dtype (float32: the float32 tolerances)")  # fmt: skip
    ap.add_argument("--no-kdto", action="store_true")
    ap.add_argument("--no-ipopt", action="store_true")
    ap.add_argument("--ipopt-monotone", action="store_true",
                    help="also IPOPT's monotone barrier from mu = 0.1")  # fmt: skip
    ap.add_argument("--ipopt-options", default=None,
                    help="more IPOPT options, JSON (e.g. '{\"kappa_d\": 0}'): the IPOPT rows are "
                         "then named ipopt_<strategy>_<label>")  # fmt: skip
    a = ap.parse_args(argv)
    members = range(a.start, a.n if a.members is None else a.start + a.members)
    if a.only:
        members = [int(m) for m in a.only.split(",")]
    jax = C.setup_jax("float64")
    import kdto
    import kdto.detumble

    meta = C.machine(jax)
    sc = kdto.detumble.scenarios.get(f"random-{a.n}")
    out = pathlib.Path(a.out)
    doc = json.loads(out.read_text()) if out.exists() else {}
    doc.setdefault("runs", {})
    # Each run records its own family; the file's top level says so (runs of several sit here).
    doc["family"] = "random-64 (each run names its own family)"
    doc["segments"] = a.segments
    cmd = "benchmarks/iterations.py " + " ".join(sys.argv[1:] if argv is None else argv)
    if not a.no_kdto:
        options = json.loads(a.kdto_options)
        if a.baseline:
            options = {"inertia_zero_first": False, **options}
        r = run_kdto(jax, kdto, sc, members, a.segments, options, a.linear_solver,
                     a.dtype)  # fmt: skip
        r.update(machine=meta, command=cmd, family=f"random-{a.n}", segments=a.segments)
        doc["runs"][a.label] = r
        print(f"kdto [{a.label}]: {r['summary']}; paper-4.1 {r['paper_4.1']}", flush=True)
        write(doc, a.label, out)
    if not a.no_ipopt:
        strategies = [("ipopt_adaptive", "adaptive", None)]
        if a.ipopt_monotone:
            strategies.append(("ipopt_monotone", "monotone", 0.1))
        extra = json.loads(a.ipopt_options) if a.ipopt_options else None
        for name, strat, mu0 in strategies:
            name = name if extra is None else f"{name}_{a.label}"
            t0 = time.perf_counter()
            r = run_ipopt(sc, a.n, members, a.segments, strat, mu0, extra)
            r.update(machine=C.machine(), command=cmd, family=f"random-{a.n}",
                     segments=a.segments, wall_s=time.perf_counter() - t0)  # fmt: skip
            doc["runs"][name] = r
            print(f"{name}: {r['summary']}; paper-4.1 {r['paper_4.1']}", flush=True)
            write(doc, name, out)


if __name__ == "__main__":
    main()
