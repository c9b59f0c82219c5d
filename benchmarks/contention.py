"""What a second busy process does to a kdto solve on this machine, pinned and unpinned.

Each row runs one or two child processes at once; each child solves paper-4.1 (Hermite-Simpson,
50 segments, the default interior point) once to compile (the compiled solver comes from a
persistent cache shared by the children, filled by a first child), waits until every child of
the row has done so, then times `--repeat` solves (the fastest reported).  Rows:

- `alone`: one child, free to run on any core; `alone, pinned`: one child on core 0;
- `2 at once`: two children, each free to run on any core (what two unpinned pytest-xdist
  workers, or two user processes, do);
- `2 at once, pinned`: two children, each on a core of its own (`os.sched_setaffinity`);
- `ipopt alone` / `ipopt, 2 at once`: IPOPT (`casadi_baseline.py`) on the same NLP, the
  contrast: a process with one busy thread.

    .venv/bin/python benchmarks/contention.py --out benchmarks/results/contention.json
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

_KDTO = r"""
import os, sys, time, json, pathlib
cache, barrier, index, count, repeat = sys.argv[1], pathlib.Path(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
import jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", cache)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
import kdto, kdto.detumble
sc = kdto.detumble.scenarios.get("paper-4.1")
ocp = kdto.detumble.problem.detumble_ocp(sc.config)
guess = kdto.detumble.problem.default_guess(sc.params)
solve = lambda: jax.block_until_ready(kdto.solve(ocp, sc.params, guess=guess, num_segments=50))
sol = solve()
(barrier / f"ready{index}").touch()
while len(list(barrier.glob("ready*"))) < count:
    time.sleep(0.05)
ts = []
for _ in range(repeat):
    t0 = time.perf_counter(); sol = solve(); ts.append(time.perf_counter() - t0)
print(json.dumps({"solve_s": round(min(ts), 4), "iterations": int(sol.iterations.outer)}))
"""

_IPOPT = r"""
import sys, time, json, pathlib
sys.path.insert(0, "benchmarks")
barrier, index, count, repeat = pathlib.Path(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
import casadi_baseline as cb
prob, s = cb._run("paper-4.1", 50, "hermite_simpson", 1, "adaptive")
(barrier / f"ready{index}").touch()
while len(list(barrier.glob("ready*"))) < count:
    time.sleep(0.05)
ts = []
for _ in range(repeat):
    t0 = time.perf_counter(); prob2, s = cb._run("paper-4.1", 50, "hermite_simpson", 1, "adaptive")
    ts.append(s["median_solve_time_s"])
print(json.dumps({"solve_s": round(min(ts), 4), "iterations": s["iterations"]}))
"""


def _row(what: str, code: str, cores: list[int | None], cache: str, repeat: int) -> dict:
    with tempfile.TemporaryDirectory() as barrier:
        procs = []
        for i, core in enumerate(cores):
            pre = [] if core is None else ["taskset", "-c", str(core)]
            argv = [
                sys.executable,
                "-c",
                code,
                cache,
                barrier,
                str(i),
                str(len(cores)),
                str(repeat),
            ]
            procs.append(subprocess.Popen(pre + argv, cwd=ROOT, stdout=subprocess.PIPE,
                                          stderr=subprocess.DEVNULL, text=True))  # fmt: skip
        outs = [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in procs]
    return {"what": what, "cores": [c if c is not None else "any" for c in cores],
            "solve_s": [o["solve_s"] for o in outs], "iterations": outs[0]["iterations"]}  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-ipopt", action="store_true")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    load = round(os.getloadavg()[0], 2)
    rows = []
    with tempfile.TemporaryDirectory() as cache:
        plan = [
            ("kdto alone", _KDTO, [None]),
            ("kdto alone, pinned", _KDTO, [0]),
            ("kdto, 2 at once", _KDTO, [None, None]),
            ("kdto, 2 at once, pinned", _KDTO, [0, 1]),
        ]
        if not args.no_ipopt:
            plan += [("ipopt alone", _IPOPT, [None]), ("ipopt, 2 at once", _IPOPT, [None, None])]
        for what, code, cores in plan:
            rows.append(_row(what, code, cores, cache, args.repeat))
            print(json.dumps(rows[-1]), flush=True)
    if args.out is not None:
        import _common

        _common.write_doc(args.out, "contention.py", argv, rows, load_1min_before=load)
    return 0


if __name__ == "__main__":
    sys.exit(main())
