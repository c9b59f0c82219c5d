"""Where a large batch's step goes on the accelerator, from a profile (issue 19, goal 1).

    python benchmarks/gpu_profile.py --batch 1024 --steps 30 [--linear-solver cyclic]
        [--dtype float64|float32] [--no-trace] [--out benchmarks/results/gpu_profile.json]

`solve_batch`'s program for the first `--batch` members of `random-<batch>` (50
Hermite-Simpson segments, in `--dtype` (float64 unless told), the default interior point with
`--linear-solver`, at most `--steps` steps) is compiled ahead of time (`compile_s`, with the process's `XLA_FLAGS`, so
`XLA_FLAGS=... python benchmarks/gpu_profile.py` measures a compiler option's cost), called
once, then called again under `jax.profiler.trace`.  The trace is read back here
(`jax.profiler.ProfileData`): on the device plane (the host's XLA thunks on a CPU), the
kernels' summed time per kind (`kind_of`), the number of kernels per step, their mean length,
and the busy fraction of the call (kernel time over wall time: near 1, the card computes; far
below, it waits on launches and the host).
The 25 kernels with the most time are listed with their counts, and the time is also summed
by how often an HLO op ran (`by_count_s`: an op run once a step is in the step's straight-line
part, one run more often is in the inertia correction's or the line search's loop).  Rows
merge into `--out` on (batch, steps, linear solver, `--ipm-options`, device, XLA flags, dtype;
rows without a dtype are float64).  float32 is worth its convergence trouble on the card only
if its step is much cheaper than float64's; `--dtype float32 --linear-solver riccati` (the
factorization float32 converges with) against float64's rows says by how much.
"""

from __future__ import annotations

import argparse
import collections
import glob
import json
import os
import tempfile
import time

import _common as C

XLA_FLAGS = os.environ.get("XLA_FLAGS", "")  # before `import kdto` adds its CPU flags
KEYS = ("batch", "steps", "linear_solver", "ipm_options", "device", "xla_flags", "dtype")


def kind_of(name: str) -> str:
    """The kind of a kernel from its (HLO op or kernel) name: `triangular` (solves), `factor`
    (Cholesky, LU), `product` (matrix products), `copy`, `fusion` (XLA's own kernels) or
    `other`.  (The rows of 2026-12-24 17:38-17:43 UTC counted cuBLAS's triangular solves under
    an older `blas` kind with the products, and the factorizations as `solver`.)"""
    n = name.lower()
    if any(k in n for k in ("trsm", "triangular")):
        return "triangular"
    if any(k in n for k in ("potrf", "getrf", "cusolver", "cholesky")):
        return "factor"
    if any(k in n for k in ("gemm", "cublas", "dot", "matmul")):
        return "product"
    if any(k in n for k in ("memcpy", "memset", "copy")):
        return "copy"
    if "fusion" in n:
        return "fusion"
    return "other"


def summarize(path: str, steps: int, wall_s: float) -> dict:
    """Kernel time by kind and by name from the profile at `path` (an .xplane.pb)."""
    from jax.profiler import ProfileData

    pd = ProfileData.from_file(path)
    planes = [p for p in pd.planes if p.name.startswith("/device:")]
    on_device = bool(planes)
    if not on_device:
        planes = [p for p in pd.planes if p.name == "/host:CPU"]
    spans, by_name, counts = [], collections.Counter(), collections.Counter()
    # Per HLO op where the event names it (the CPU's thunks, and most GPU kernels): how often
    # it ran tells which loop it is in (once a step; once a shift-search or line-search trial).
    op_t, op_n = collections.Counter(), collections.Counter()
    for plane in planes:
        for line in plane.lines:
            if not on_device and not line.name.startswith("tf_XLA"):
                continue
            for ev in line.events:
                stats = dict(ev.stats)
                if not on_device and "hlo_op" not in stats:
                    continue  # thread-pool bookkeeping, not an XLA kernel
                name = str(stats.get("hlo_op", ev.name)) if not on_device else ev.name
                by_name[name] += ev.duration_ns
                counts[name] += 1
                op = str(stats.get("hlo_op", name))
                op_t[op] += ev.duration_ns
                op_n[op] += 1
                spans.append((ev.start_ns, ev.start_ns + ev.duration_ns))
    spans.sort()
    busy, end = 0.0, -float("inf")
    for a, b in spans:  # the union of the kernels' intervals
        if b > end:
            busy += b - max(a, end)
            end = b
    kinds = collections.Counter()
    for name, t in by_name.items():
        kinds[kind_of(name)] += t
    by_count = collections.Counter()
    for op, t in op_t.items():
        by_count[op_n[op]] += t
    total = sum(by_name.values())
    n = sum(counts.values())
    span = (spans[-1][1] - spans[0][0]) if spans else 0.0
    return {
        "on_device": on_device,
        "kernels": n,
        "kernels_per_step": n / max(steps, 1),
        "kernel_s": total * 1e-9,
        "busy_s": busy * 1e-9,
        "span_s": span * 1e-9,
        "busy_fraction_of_wall": busy * 1e-9 / wall_s if wall_s else None,
        "mean_kernel_us": total / max(n, 1) * 1e-3,
        "by_kind_s": {k: t * 1e-9 for k, t in kinds.most_common()},
        # {runs of an op in the profiled call: seconds of the ops that ran that often}, top 12.
        "by_count_s": {str(c): t * 1e-9 for c, t in by_count.most_common(12)},
        "top": [
            {"name": k[:120], "s": t * 1e-9, "count": counts[k], "mean_us": t / counts[k] * 1e-3}
            for k, t in by_name.most_common(25)
        ],
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--steps", type=int, default=30, help="InteriorPoint max_iterations")
    ap.add_argument("--linear-solver", default="cyclic", choices=C.LINEAR_SOLVERS)
    ap.add_argument("--ipm-options", default="{}",
                    help="more InteriorPoint fields, JSON, e.g. "
                         '\'{"inertia_zero_first": false}\'')  # fmt: skip
    ap.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    ap.add_argument("--no-trace", action="store_true", help="time the call only, no profile")
    ap.add_argument("--out", default=str(C.RESULTS / "gpu_profile.json"))
    a = ap.parse_args(argv)
    jax = C.setup_jax("float64")
    from bench_batch import compile_batch, run_batch, take

    import kdto.detumble

    meta = C.machine(jax)
    solver = C.make_solver(
        "ipm", linear_solver=a.linear_solver, max_iterations=a.steps, constraint_tol=None,
        optimality_tol=None, ipm_options=json.loads(a.ipm_options),
    )  # fmt: skip
    t0 = time.perf_counter()
    sc = kdto.detumble.scenarios.get(f"random-{a.batch}")
    ocp = kdto.detumble.problem.detumble_ocp(sc.config)
    guess = jax.vmap(kdto.detumble.problem.default_guess)(sc.params)
    build_s = time.perf_counter() - t0
    params, guess = take(sc.params, a.batch, jax), take(guess, a.batch, jax)
    compiled, args, ct = compile_batch(
        jax, ocp, params, guess, 50, "hermite_simpson", solver, a.dtype, "vmap"
    )
    print(f"gpu_profile on {meta['device']}: B={a.batch}, {a.dtype}, XLA_FLAGS={XLA_FLAGS!r}: "
          f"built in {build_s:.1f} s, compiled in {ct['compile_s']:.1f} s", flush=True)  # fmt: skip
    sol, times = run_batch(jax, compiled, args, 1)
    steps = int(jax.numpy.max(sol.iterations.outer))
    row = {
        "batch": a.batch,
        "steps": steps,
        "linear_solver": a.linear_solver,
        "ipm_options": a.ipm_options,
        "device": meta["device"],
        "xla_flags": XLA_FLAGS,
        "dtype": a.dtype,
        "build_s": build_s,
        **ct,
        "wall_s": times[0],
        "ms_per_batch_step_unprofiled": times[0] / max(steps, 1) * 1e3,
        "date": meta["date"],
        "host_cpu": meta["host_cpu"],
        "jax": meta["jax"],
    }
    print(f"  unprofiled: {steps} steps in {times[0]:.2f} s "
          f"({row['ms_per_batch_step_unprofiled']:.1f} ms a step)", flush=True)  # fmt: skip
    # Saved before the trace: a deep step's trace (millions of kernels) can take minutes to
    # record and to read back, and a run cut off there keeps its timing.
    C.merge_rows(a.out, [row], KEYS)
    if a.no_trace:
        return
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            t1 = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            wall = time.perf_counter() - t1
        files = glob.glob(os.path.join(d, "**", "*.xplane.pb"), recursive=True)
        prof = summarize(files[-1], steps, wall) if files else {}
    row.update(profiled_wall_s=wall, ms_per_batch_step=wall / max(steps, 1) * 1e3, **prof)
    kinds = {k: round(v, 3) for k, v in prof.get("by_kind_s", {}).items()}
    print(
        f"  {steps} steps in {wall:.2f} s ({row['ms_per_batch_step']:.1f} ms a step): "
        f"{prof.get('kernels_per_step', 0):.0f} kernels a step, mean "
        f"{prof.get('mean_kernel_us', 0):.1f} us, busy {prof.get('busy_fraction_of_wall') or 0:.2f}"
        f" of the wall; by kind {kinds}",
        flush=True,
    )
    for t in prof.get("top", [])[:12]:
        print(f"    {t['s']:8.3f} s {t['count']:7d} x {t['mean_us']:8.1f} us  {t['name']}")
    C.merge_rows(a.out, [row], KEYS)


if __name__ == "__main__":
    main()
