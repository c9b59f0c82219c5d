"""Mesh-size buckets (issue 20, point 3): `kdto.solve_refined` cold, with and without padding.

The block move (tests/problems.py's `BLOCK`, 2 states) by the trapezoidal rule, refined from 8
to 64 segments (error_tol 1e-9 bisects every segment: 8 -> 16 -> 32 -> 64).  Each ladder runs
in a fresh process with JAX's persistent compilation cache off, so every solver compiles cold;
the row records the wall time of the refinement, its XLA compiles (JAX's
`/jax/core/compile/backend_compile_duration` events, and the signatures of the jitted solve),
their seconds, the final cost and the mesh sizes, and the wall time of the same refinement
repeated in the same process (compiled: the price of the padded points per iteration).

    .venv/bin/python benchmarks/buckets.py            # all ladders -> results/buckets.json
    .venv/bin/python benchmarks/buckets.py --child none   # one ladder, a JSON row on stdout
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

from _common import HERE, RESULTS, machine

#: name -> `buckets` of `solve_refined` (`None`: no padding; `()`: one bucket, max_segments).
LADDERS = {
    "none": None,
    "ladder x4 (16, 64, 256, 1024)": (16, 64, 256, 1024),
    "one bucket, max_segments (the default)": (),
}
REFINE = dict(num_segments=8, method="trapezoidal", error_tol=1e-9, max_rounds=3, max_segments=64)


def child(name: str) -> dict:
    from _common import setup_jax

    jax = setup_jax("float64")
    sys.path.insert(0, str(HERE.parent / "tests"))
    from problems import BLOCK

    import kdto
    from kdto import _solve

    events = {"count": 0, "seconds": 0.0}

    def listen(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            events["count"] += 1
            events["seconds"] += duration

    jax.monitoring.register_event_duration_secs_listener(listen)
    buckets = LADDERS[name]
    t0 = time.perf_counter()
    sol, history = kdto.solve_refined(BLOCK, buckets=buckets, **REFINE)
    jax.block_until_ready(sol.cost)
    cold = time.perf_counter() - t0
    compiles = dict(events)
    solvers = _solve._solve_jit._cached._cache_size()
    t0 = time.perf_counter()
    again, _ = kdto.solve_refined(BLOCK, buckets=buckets, **REFINE)
    jax.block_until_ready(again.cost)
    warm = time.perf_counter() - t0
    ladder = _solve._bucket_ladder(buckets, REFINE["max_segments"])
    return {
        "ladder": name,
        "buckets": None if buckets is None else list(buckets),
        "padded_sizes": [_solve._bucket(h.num_segments, ladder) for h in history],
        "mesh_sizes": [h.num_segments for h in history],
        "cold_wall_s": round(cold, 2),
        "xla_compiles": compiles["count"],
        "xla_compile_s": round(compiles["seconds"], 2),
        "compiled_solvers": solvers,
        "warm_wall_s": round(warm, 3),
        "final_cost": float(sol.cost),
        "statuses": [int(h.status) for h in history],
        "iterations": [int(h.iterations.outer) for h in history],
        "machine": machine(jax),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--child", choices=list(LADDERS), help="run one ladder, print its row")
    args = ap.parse_args()
    if args.child:
        print("ROW " + json.dumps(child(args.child)))
        return
    rows = []
    for name in LADDERS:
        out = subprocess.run(
            [sys.executable, __file__, "--child", name],
            capture_output=True, text=True, check=True, env=dict(os.environ),
        )  # fmt: skip
        row = json.loads(next(x for x in out.stdout.splitlines() if x.startswith("ROW "))[4:])
        rows.append(row)
        print(
            f"{name:32s} sizes {row['mesh_sizes']} -> padded {row['padded_sizes']}: cold "
            f"{row['cold_wall_s']:.1f} s, {row['compiled_solvers']} solvers, "
            f"{row['xla_compiles']} XLA compiles ({row['xla_compile_s']:.1f} s), warm "
            f"{row['warm_wall_s']:.2f} s, cost {row['final_cost']:.12g}",
            flush=True,
        )
    costs = [r["final_cost"] for r in rows]
    result = {
        "what": "solve_refined cold (fresh process, persistent compilation cache off), BLOCK "
        "by the trapezoidal rule, 8 -> 64 segments",
        "refine": REFINE,
        "command": "python benchmarks/buckets.py",
        "machine": rows[0]["machine"],
        "load_average_per_row": [r["machine"]["load_average_1_5_15"] for r in rows],
        "max_cost_spread": max(costs) - min(costs),
        "rows": rows,
    }
    from kdto import _io

    RESULTS.mkdir(exist_ok=True)
    # Atomic: a temp file then os.replace (`kdto._io.write_json`).
    _io.write_json(RESULTS / "buckets.json", result)


if __name__ == "__main__":
    main()
