"""kdto in a process pool on the CPU, one pinned process per core, against IPOPT on one core
(issue 19, goal 2: a batch of 64 at >= 2x IPOPT's one-core throughput, both cores used).

The members of `random-N` (50 Hermite-Simpson segments, the default interior point, the default
guess) are solved by `--processes` child processes, one member at a time with `kdto.solve` (one
compiled solver, from a persistent cache that a first child fills).  Every child compiles,
waits until all have, then claims the next unsolved member whenever it is free (a file created
with `O_EXCL`: the pool's `chunksize=1`, as IPOPT's pool in `ipopt_bench.py`; until
2026-12-25 16:00 UTC the members were dealt round-robin, so one child could be left with the
slow ones); the throughput is N over the slowest child's wall time.  `--unpinned` lets the
children run on any core (two unpinned kdto
processes slowed each other ~4x until `import kdto` set `OPENBLAS_NUM_THREADS=1`:
`benchmarks/contention.py`).  IPOPT (`ipopt_bench.serial`: the
same NLP and guess, one process) solves the same N problems in the same run.

    .venv/bin/python benchmarks/process_pool.py --n 64 --out benchmarks/results/process_pool.json
    .venv/bin/python benchmarks/process_pool.py --ipm-options '{}' '{"barrier_update": "adaptive"}'

`--ipm-options` gives the children's `InteriorPoint` fields (JSON), a pinned row per set and
per count of `--processes` (`--processes 1 2`: how two processes scale, in one run).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_CHILD = r"""
import json, os, sys, time, pathlib
cache, barrier, name, index, count = sys.argv[1], pathlib.Path(sys.argv[2]), sys.argv[3], int(sys.argv[4]), int(sys.argv[5])
options = json.loads(sys.argv[6])
import jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", cache)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
import kdto, kdto.detumble
sc = kdto.detumble.scenarios.get(name)
ocp = kdto.detumble.problem.detumble_ocp(sc.config)
n = sc.params.s_ini.shape[0]
def claims():
    # The next member no other child has claimed (O_EXCL: exactly one creator per file).
    for i in range(n):
        try:
            os.close(os.open(barrier / f"claim{i}", os.O_CREAT | os.O_EXCL))
        except FileExistsError:
            continue
        yield i
member = lambda i: jax.tree_util.tree_map(lambda a: a[i], sc.params)
def solve(i):
    p = member(i)
    return jax.block_until_ready(kdto.solve(ocp, p, guess=kdto.detumble.problem.default_guess(p),
                                            num_segments=50, solver=kdto.InteriorPoint(**options)))
solve(0)
if not count:
    sys.exit(0)
(barrier / f"ready{index}").touch()
while len(list(barrier.glob("ready*"))) < count:
    time.sleep(0.05)
t0 = time.perf_counter()
out = []
for i in claims():
    s = solve(i)
    out.append({"member": i, "converged": bool(s.converged), "iterations": int(s.iterations.outer),
                "cost": float(s.cost)})
print(json.dumps({"wall_s": time.perf_counter() - t0, "solves": out}))
"""


def _pool(name: str, processes: int, pinned: bool, cache: str, options: str = "{}") -> dict:
    cores = sorted(os.sched_getaffinity(0))
    with tempfile.TemporaryDirectory() as barrier:
        procs = []
        for i in range(processes):
            pre = ["taskset", "-c", str(cores[i % len(cores)])] if pinned else []
            argv = [sys.executable, "-c", _CHILD, cache, barrier, name, str(i), str(processes),
                    options]  # fmt: skip
            procs.append(subprocess.Popen(pre + argv, cwd=ROOT, stdout=subprocess.PIPE,
                                          stderr=subprocess.DEVNULL, text=True))  # fmt: skip
        outs = [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in procs]
    solves = sorted((s for o in outs for s in o["solves"]), key=lambda s: s["member"])
    wall = max(o["wall_s"] for o in outs)
    conv = sum(s["converged"] for s in solves)
    return {
        "what": f"kdto, {processes} processes" + (", pinned" if pinned else ", unpinned")
        + ("" if options == "{}" else f", InteriorPoint(**{options})"),
        "problems": len(solves), "wall_s": round(wall, 2),
        "solves_per_s": round(len(solves) / wall, 3),
        "converged_solves_per_s": round(conv / wall, 3), "converged": conv,
        "median_iterations": sorted(s["iterations"] for s in solves)[len(solves) // 2],
        "costs": [s["cost"] for s in solves],
    }  # fmt: skip


def _ipopt(name: str) -> dict:
    import jax

    jax.config.update("jax_enable_x64", True)
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import ipopt_bench as ib

    import kdto.detumble

    params = kdto.detumble.scenarios.get(name).params
    probs = ib.problems_of(params, params.s_ini.shape[0])
    ser = ib.serial(probs, 50, "hermite_simpson", ib.weights_of(params))
    conv = sum(bool(r["success"]) for r in ser["results"])
    return {
        "what": "IPOPT, 1 process", "problems": ser["problems"], "wall_s": round(ser["wall_s"], 2),
        "solves_per_s": round(ser["solves_per_s"], 3),
        "converged_solves_per_s": round(conv / ser["wall_s"], 3), "converged": conv,
        "median_iterations": ser["median_iterations"],
        "costs": [r.get("cost") for r in ser["results"]],
    }  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=64, help="problems: the members of random-N")
    ap.add_argument("--processes", type=int, nargs="+", default=[len(os.sched_getaffinity(0))],
                    help="children per row (several: a row each, e.g. 1 2 for the scaling)")  # fmt: skip
    ap.add_argument("--unpinned", action="store_true", help="also a row of unpinned processes")
    ap.add_argument("--ipm-options", nargs="+", default=["{}"],
                    help="InteriorPoint fields, JSON, a pinned row each (default: the default)")  # fmt: skip
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    load = round(os.getloadavg()[0], 2)
    name = f"random-{args.n}"
    rows = []
    with tempfile.TemporaryDirectory() as cache:
        for options in args.ipm_options:
            # One child fills the cache (its compile is not part of any row).
            subprocess.run([sys.executable, "-c", _CHILD, cache, "-", name, "0", "0", options],
                           cwd=ROOT, check=True, capture_output=True)  # fmt: skip
            for count in args.processes:
                rows.append(_pool(name, count, True, cache, options))
                print(json.dumps({k: v for k, v in rows[-1].items() if k != "costs"}), flush=True)
        if args.unpinned:
            rows.append(_pool(name, args.processes[-1], False, cache, args.ipm_options[0]))
            print(json.dumps({k: v for k, v in rows[-1].items() if k != "costs"}), flush=True)
    rows.append(_ipopt(name))
    print(json.dumps({k: v for k, v in rows[-1].items() if k != "costs"}), flush=True)
    ipopt = rows[-1]["converged_solves_per_s"]
    for r in rows[:-1]:
        r["ratio_vs_ipopt_one_core"] = round(r["converged_solves_per_s"] / ipopt, 3)
        print(f"{r['what']}: {r['ratio_vs_ipopt_one_core']}x IPOPT's one-core throughput")
    if args.out is not None:
        import _common

        _common.write_doc(args.out, "process_pool.py", argv, rows, load_1min_before=load)
    return 0


if __name__ == "__main__":
    sys.exit(main())
