"""Does float32 give the float64 answer on the detumbling NLP (issue 19, goal 3)?

    .venv/bin/python benchmarks/float32.py [--n 64] [--members k] [--segments 50]
        [--refinement-steps 1] [--linear-solver riccati|scan] [--out benchmarks/results/float32.json]

For each member of `random-<n>` (from `detumble.default_guess`): the float64 optimum (the default
`InteriorPoint()`, the reference); a float32 solve with the chosen KKT factorization
(`Riccati(refinement_steps=k)`: the augmented system, defects exact; `scan`: the default
condensed block Cholesky) at float32's default tolerances (1e-5 / 1e-4); and, for a converged
float32 solve, its float64 polish (the default float64 solver, warm-started from the float32
`Solution`).  Records per member the statuses, iterations, final times and |T / T64 - 1|, and in
the summary the fraction converged in float32 (goal: >= 95 %) and, of those, the fraction whose
polished T is within 1e-4 of the float64 optimum's (goal: all), with paper-4.1 as one more row.
"""

from __future__ import annotations

import argparse
import time

import _common as C
import numpy as np

OUT = C.RESULTS / "float32.json"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--members", type=int, default=None, help="only the first k")
    ap.add_argument("--segments", type=int, default=50)
    ap.add_argument("--linear-solver", choices=("riccati", "scan"), default="riccati")
    ap.add_argument("--refinement-steps", type=int, default=1)
    ap.add_argument("--out", default=str(OUT))
    a = ap.parse_args(argv)
    jax = C.setup_jax("float64")
    import kdto
    import kdto.detumble
    from kdto.detumble import problem as dt

    load = C.load_average()
    riccati = a.linear_solver == "riccati"
    lin = C.linear_solver_of(f"riccati{a.refinement_steps}" if riccati else a.linear_solver)
    lin = lin or kdto.BlockCholesky()
    s32 = kdto.InteriorPoint(linear_solver=lin)
    s64 = kdto.InteriorPoint()
    sc = kdto.detumble.scenarios.get(f"random-{a.n}")
    ocp = dt.detumble_ocp(sc.config)
    cases = [(f"random-{a.n}[{i}]", jax.tree_util.tree_map(lambda x, i=i: jax.numpy.asarray(x)[i],
                                                          sc.params))  # fmt: skip
             for i in range(a.members or a.n)]  # fmt: skip
    p41 = kdto.detumble.scenarios.get("paper-4.1")
    cases.append(("paper-4.1", p41.params))
    ocp41 = dt.detumble_ocp(p41.config)
    rows = []
    for name, p in cases:
        o = ocp41 if name == "paper-4.1" else ocp
        guess = dt.default_guess(p)
        t0 = time.perf_counter()
        ref = kdto.solve(o, p, num_segments=a.segments, solver=s64, guess=guess)
        t1 = time.perf_counter()
        f32 = kdto.solve(o, p, num_segments=a.segments, solver=s32, guess=guess, dtype="float32")
        t2 = time.perf_counter()
        row = dict(
            case=name,
            float64=dict(status=kdto.RESULTS(int(ref.status)).name, T=float(ref.T),
                         iterations=int(ref.iterations.outer), wall_s=t1 - t0),
            float32=dict(status=kdto.RESULTS(int(f32.status)).name, T=float(f32.T),
                         iterations=int(f32.iterations.outer), wall_s=t2 - t1,
                         rel_T=abs(float(f32.T) / float(ref.T) - 1)),
        )  # fmt: skip
        if bool(f32.converged):
            pol = kdto.solve(o, p, num_segments=a.segments, solver=s64, guess=f32)
            row["polished"] = dict(
                status=kdto.RESULTS(int(pol.status)).name, T=float(pol.T),
                iterations=int(pol.iterations.outer), wall_s=time.perf_counter() - t2,
                rel_T=abs(float(pol.T) / float(ref.T) - 1),
            )  # fmt: skip
        rows.append(row)
        pol = row.get("polished", {})
        print(f"{name:16s} f64 {row['float64']['iterations']:4d} it T={row['float64']['T']:.5f} | "
              f"f32 {row['float32']['status']:14s} {row['float32']['iterations']:4d} it "
              f"dT {row['float32']['rel_T']:.1e} | polish {pol.get('iterations', '-')} it "
              f"dT {pol.get('rel_T', float('nan')):.1e}", flush=True)  # fmt: skip
    members = [r for r in rows if r["case"] != "paper-4.1"]
    conv = [r for r in members if r["float32"]["status"] == "converged"]
    match = [r for r in conv if r.get("polished", {}).get("rel_T", 1.0) <= 1e-4]
    summary = dict(
        members=len(members),
        float32_converged=len(conv),
        float32_converged_fraction=len(conv) / max(len(members), 1),
        polished_within_1e_4=len(match),
        float32_iterations_median=float(np.median([r["float32"]["iterations"] for r in members])),
        float64_iterations_median=float(np.median([r["float64"]["iterations"] for r in members])),
        polish_iterations_median=(
            float(np.median([r["polished"]["iterations"] for r in conv])) if conv else None
        ),  # fmt: skip
        float32_rel_T_median=(
            float(np.median([r["float32"]["rel_T"] for r in conv])) if conv else None
        ),  # fmt: skip
    )
    print(summary, flush=True)
    C.write_doc(a.out, "float32.py", argv, rows, load_before=load, solver32=repr(s32),
                summary=summary)  # fmt: skip


if __name__ == "__main__":
    main()
