"""Every named detumbling scenario at several mesh sizes: T*, J* (grid and continuous), each
objective term, iterations, solve time after compile and compile time (issue 4's measurements),
for the Euler-angle state and the quaternion state.

    .venv/bin/python benchmarks/bench_scenarios.py                      # 25 50 100, euler
    .venv/bin/python benchmarks/bench_scenarios.py --segments 50 --attitude quaternion
    .venv/bin/python benchmarks/bench_scenarios.py --scenarios paper-4.1 --segments 25 50 100 200

Batch scenarios are planned with one vmapped solve (`kdto.detumble.plan.plan_batch`; solve time per case
= batch time / cases, compile time = first batch call minus a second call).  Rows are merged into
benchmarks/results/bench_scenarios.json (same scenario/case/segments/attitude replaced), written
atomically after every scenario, so an interrupted run keeps what it finished.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("JAX_ENABLE_X64", "1")
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")  # kdto/config.py

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from kdto import _io  # noqa: E402
from kdto.detumble import plan as P  # noqa: E402
from kdto.detumble import scenarios  # noqa: E402

OUT = Path(__file__).parent / "results" / "bench_scenarios.json"
DEFAULT = [
    "paper-4.1",
    "paper-4.1-min-force",
    "paper-table4",
    "paper-fig10",
    "paper-4.2",
    "random-8",
]


def _row(name, pl, n, attitude, compile_s, solve_s):
    c = pl.checks
    s = pl.solution
    tc = {k: float(v) for k, v in pl.analysis.continuous.integrals.items()}
    return {
        "scenario": name,
        "case": pl.label,
        "segments": n,
        "final_segments": int(s.num_segments),
        "attitude": attitude,
        "status": c.status,
        "checks_ok": c.ok,
        "failed": c.failed,
        "T_s": float(s.T),
        "cost_grid": c.cost_grid,
        "cost_continuous": c.cost_continuous,
        "gap": c.gap,
        "lower_bound": c.lower_bound,
        "terms_continuous": tc,
        "outer_iterations": int(s.iterations.outer),
        "inner_iterations": int(s.iterations.inner),
        "max_defect_scaled": float(s.max_defect),
        "resim_error": c.resim_error,
        "min_cos_beta": c.min_cos_beta,
        "solve_s": solve_s,
        "compile_s": compile_s,
        "refinements": len(pl.history) - 1,
    }


def bench(name, n, attitude, refine=True):
    sc = scenarios.get(name, attitude=attitude)
    if not sc.batched:
        pl = P.plan(sc.params, sc.config, label=sc.labels[0], num_segments=n, refine=refine)
        return [_row(name, pl, n, attitude, pl.compile_time_s, pl.history[0]["solve_time_s"])]
    t0 = time.perf_counter()
    P.plan_batch(sc.params, sc.config, labels=sc.labels, num_segments=n, refine=False)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    pls = P.plan_batch(sc.params, sc.config, labels=sc.labels, num_segments=n, refine=refine)
    second = time.perf_counter() - t0
    b = len(pls)
    # The second call's time includes analysis and any refinement; its first history entry holds
    # the batched solve time per case.
    return [
        _row(name, pl, n, attitude, max(first - second, 0.0), pl.history[0]["solve_time_s"])
        for pl in pls
    ] + [
        {"scenario": name, "segments": n, "attitude": attitude, "batch": b, "batch_wall_s": second}
    ]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenarios", nargs="+", default=DEFAULT)
    ap.add_argument("--segments", type=int, nargs="+", default=[25, 50, 100])
    ap.add_argument("--attitude", default="euler", choices=["euler", "quaternion"])
    ap.add_argument("--out", default=str(OUT))
    ap.add_argument(
        "--no-refine",
        action="store_true",
        help="report each plan as solved on the given mesh (no re-planning of failed checks)",
    )
    a = ap.parse_args()
    out = Path(a.out)
    rows = _io.read_json(out)["rows"] if out.exists() else []
    for name in a.scenarios:
        for n in a.segments:
            t0 = time.perf_counter()
            new = bench(name, n, a.attitude, refine=not a.no_refine)
            key = lambda r: (r["scenario"], r.get("case"), r["segments"], r["attitude"])
            keys = {key(r) for r in new}
            rows = [r for r in rows if key(r) not in keys] + new
            _io.write_json(
                out, {"date": time.strftime("%Y-%m-%d"), "cpu_count": os.cpu_count(), "rows": rows}
            )
            for r in new:
                if "case" in r:
                    print(
                        f"{name:<20} {r['case'][:28]:<28} N={n:<4} {r['attitude']:<10} {r['status']:<10} "
                        f"T*={r['T_s']:.5f} J_grid={r['cost_grid']:.6f} J_cont={r['cost_continuous']:.6f} "
                        f"it={r['outer_iterations']}/{r['inner_iterations']} solve={r['solve_s']:.2f}s "
                        f"compile={r['compile_s']:.1f}s ok={r['checks_ok']}",
                        flush=True,
                    )
            print(f"  ({time.perf_counter() - t0:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
