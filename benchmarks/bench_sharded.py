"""Sharded batch throughput vs device count (issue 8): `kdto.solve_batch(devices=[...])` at a
fixed batch per device, and the scaling efficiency.

Each device count runs in its own subprocess.  On CPU the devices are forced host devices
(`XLA_FLAGS=--xla_force_host_platform_device_count=N`, set before JAX starts): they share the
machine's cores, so the CPU numbers test the code path and show what the cores give, not what N
real accelerators would.  On a GPU host the counts are the real GPUs (1, 2, 4, 8 up to what
exists).

Per count n: the batch is the first `--per-device` members of `random-<per-device>`, repeated on
each of the n devices (`--distinct`: n * per-device distinct members), so every shard does the
same work.  The sharded program of `solve_batch(devices=...)` is compiled ahead of time
(`compile_s`), then called `--repeats` times (`wall_s`: the best, host gather included);
`efficiency(n) = solves_per_s(n) / (n * solves_per_s(1))`.

    .venv/bin/python benchmarks/bench_sharded.py --quick                 # CPU: n = 1, 2
    .venv/bin/python benchmarks/bench_sharded.py --counts 1 2 4 --per-device 4
    python benchmarks/bench_sharded.py --per-device 512                  # GPU host

Rows are merged into benchmarks/results/bench_sharded.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import _common as C

KEYS = ("devices", "per_device", "members", "device", "dtype", "inner", "segments", "method")


def worker(a) -> dict:
    if a.platform == "cpu":
        flags = os.environ.get("XLA_FLAGS", "")
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={a.worker}"
        os.environ["JAX_PLATFORMS"] = "cpu"
    jax = C.setup_jax(a.dtype)
    import kdto.detumble

    n = a.worker
    devs = jax.devices()[:n]
    if len(devs) < n:
        raise SystemExit(f"only {len(devs)} devices, asked for {n}")
    b = n * a.per_device
    if a.distinct:
        sc = kdto.detumble.scenarios.get(f"random-{b}")
        params = sc.params
    else:
        # The same per-device members on every device: each shard does identical work (a
        # vmapped solve runs until its slowest member is done), so the efficiency measures the
        # sharding, not which problems a shard happened to get.
        sc = kdto.detumble.scenarios.get(f"random-{a.per_device}")
        params = jax.tree_util.tree_map(lambda x: jax.numpy.concatenate([x] * n), sc.params)
    ocp = kdto.detumble.problem.detumble_ocp(sc.config)
    guess = jax.vmap(kdto.detumble.problem.default_guess)(params)
    solver = C.make_solver(a.inner)
    # The program `solve_batch(devices=devs)` runs (kdto.batching.sharded), compiled ahead of time
    # once: `solve_sharded` wraps a fresh `filter_jit` on every call, so calling it twice would
    # compile twice (see RESULTS.md).  The batch is a multiple of n, so nothing is padded.
    import numpy as np
    from jax.sharding import Mesh

    from kdto import _solve as S
    from kdto.batching import sharded as D

    dtype = S._dtype(a.dtype)
    tr = S._transcription(a.segments, a.method, None, dtype)
    setup = S._runtime_options(S._Setup(solver), dtype)  # as kdto.solve passes it
    dmesh = Mesh(np.asarray(devs), ("batch",))
    fn, shard = D._sharded_fn(S._cast(ocp, dtype), tr, setup, guess, True, dmesh, "vmap")
    host = lambda t: jax.tree_util.tree_map(np.asarray, t)
    p_g = D._to_global(S._cast(host(params), dtype), shard)
    g_g = D._to_global(S._cast(host(guess), dtype), shard)
    t0 = time.perf_counter()
    compiled = fn.lower(p_g, g_g).compile()
    compile_s = time.perf_counter() - t0
    call = lambda: D._gather(jax.block_until_ready(compiled(p_g, g_g)))
    t0 = time.perf_counter()
    sol = call()
    first = time.perf_counter() - t0
    times = [first]
    for _ in range(max(0, a.repeats - 1)):
        t0 = time.perf_counter()
        sol = call()
        times.append(time.perf_counter() - t0)
    wall = min(times)
    meta = C.machine(jax)
    st = C.violation_stats(sol)
    return {
        "devices": n,
        "per_device": a.per_device,
        "batch": b,
        "members": "distinct" if a.distinct else "per-device set repeated",
        "device": meta["device"],
        "device_kinds": sorted({str(getattr(d, "device_kind", d.platform)) for d in devs}),
        "dtype": a.dtype,
        "inner": C.inner_name(solver),
        "solver_repr": C.solver_repr(solver),
        "segments": a.segments,
        "method": a.method,
        "compile_s": compile_s,
        "wall_s": wall,
        "wall_s_all": times,
        "solves_per_s": b / wall,
        "converged_solves_per_s": st["converged"] / wall,
        **st,
        "date": meta["date"],
        "load_average": meta["load_average_1_5_15"],
        "host_cpu": meta["host_cpu"],
        "cpu_count": meta["cpu_count"],
        "jax": meta["jax"],
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--counts", type=int, nargs="+", default=None)
    ap.add_argument("--per-device", type=int, default=None, help="default 4 CPU, 512 GPU")
    ap.add_argument("--segments", type=int, default=None, help="default 50 (25 with --quick)")
    ap.add_argument(
        "--method", default="hermite_simpson", choices=("hermite_simpson", "trapezoidal")
    )
    ap.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    ap.add_argument(
        "--inner",
        default="ipm",
        choices=C.INNER,
        help="the solver: kdto.InteriorPoint (ipm), kdto.AugmentedLagrangian with "
        "kdto.BarrierNewton (newton) or kdto.LBFGS (lbfgs)",
    )
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument(
        "--distinct",
        action="store_true",
        help="n * per-device distinct members (default: the same per-device set on each device)",
    )
    ap.add_argument("--quick", action="store_true", help="CPU: n = 1, 2; 2 per device; 25 segments")
    ap.add_argument("--platform", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=str(C.RESULTS / "bench_sharded.json"))
    a = ap.parse_args(argv)

    if a.worker is not None:
        print("RESULT" + json.dumps(worker(a)), flush=True)
        return

    platform = "gpu" if C.gpu_name() else "cpu"
    if a.quick:
        a.counts = a.counts or [1, 2]
        a.per_device = a.per_device or 2
        a.segments = a.segments or 25
    a.segments = a.segments or 50
    a.per_device = a.per_device or (512 if platform == "gpu" else 4)
    if a.counts is None:
        if platform == "gpu":
            out = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True).stdout
            ngpu = max(1, len([ln for ln in out.splitlines() if ln.startswith("GPU")]))
            a.counts = [c for c in (1, 2, 4, 8) if c <= ngpu]
        else:
            a.counts = [1, 2, 4]
    print(
        f"bench_sharded: {platform}, counts {a.counts}, {a.per_device} per device, "
        f"{a.segments} segments, {a.dtype}, inner={a.inner}; load {C.load_average()}",
        flush=True,
    )
    rows = []
    for n in a.counts:
        cmd = [sys.executable, __file__, "--worker", str(n), "--platform", platform]
        for k in ("per_device", "segments", "method", "dtype", "inner", "repeats"):
            cmd += [f"--{k.replace('_', '-')}", str(getattr(a, k))]
        cmd += ["--distinct"] if a.distinct else []
        t0 = time.perf_counter()
        p = subprocess.run(cmd, capture_output=True, text=True)
        res = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT")]
        if p.returncode != 0 or not res:
            print(f"  n={n}: failed (rc {p.returncode})\n{p.stderr[-3000:]}", flush=True)
            continue
        r = json.loads(res[-1][len("RESULT") :])
        rows.append(r)
        print(
            f"  n={n}: batch {r['batch']}, compile {r['compile_s']:.1f} s, wall {r['wall_s']:.3f} s,"
            f" {r['solves_per_s']:.2f} solves/s, converged {r['converged_fraction']:.3f}"
            f" (process {time.perf_counter() - t0:.0f} s)",
            flush=True,
        )
    base = next((r for r in rows if r["devices"] == 1), None)
    for r in rows:
        r["efficiency"] = (
            r["solves_per_s"] / (r["devices"] * base["solves_per_s"]) if base else None
        )
        r["platform_note"] = (
            "forced host devices sharing the CPU cores" if platform == "cpu" else "real GPUs"
        )
    print(
        f"\n{'devices':>7} {'batch':>6} {'wall s':>8} {'solves/s':>9} {'efficiency':>10} {'conv.':>6}"
    )
    for r in rows:
        print(
            f"{r['devices']:7d} {r['batch']:6d} {r['wall_s']:8.3f} {r['solves_per_s']:9.2f}"
            f" {C.fmt(r['efficiency'], '.3f'):>10} {r['converged_fraction']:6.3f}"
        )
    if rows:
        C.merge_rows(a.out, rows, KEYS)
        print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
