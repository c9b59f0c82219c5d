"""How long the detumbling solver takes to compile, and what an iteration then costs, per XLA
flag set (issue 19, goal 5).

Each row comes from a fresh child process with the persistent compilation cache off: one
`kdto.solve` of paper-4.1 (Hermite-Simpson, 50 segments, the default interior point), JAX's
compile events summed (tracing, lowering to StableHLO, the XLA compile), then the same solve
again, compiled, timed (wall seconds, iterations, seconds per iteration).  `--cold-cli` adds
the wall time of a first `kdto solve paper-4.1 --no-figures` with empty caches; `--warm-cli`
(alone: `--flags` with no value skips the solver rows) times `kdto warmup paper-4.1` on an
empty cache and then that `kdto solve` reading it.  `--ipopt` adds IPOPT's solve of the same
NLP (`casadi_baseline.py`, its default options, median of 5; a child process of its own), so
the single-solve comparison of issue 19's goal 2 comes from one run on one machine state.

    python benchmarks/compile_time.py --out benchmarks/results/compile_time.json
    python benchmarks/compile_time.py --flags "" "--xla_llvm_disable_expensive_passes=true"
    python benchmarks/compile_time.py --kdto-path /tmp/baseline

`--flags` gives one row per XLA flag set (e.g. `--xla_llvm_disable_expensive_passes=true`:
no faster on this CPU, RESULTS.md); `--kdto-path DIR...` imports kdto from other checkouts, a row each (a
baseline: `git worktree add DIR COMMIT`; `.` is this one), the `--cold-cli` rows too.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_CHILD = r"""
import json, os, sys, time
import jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_enable_compilation_cache", False)
import kdto, kdto.detumble
acc = {"trace": 0.0, "lower": 0.0, "xla": 0.0}
names = {"/jax/core/compile/jaxpr_trace_duration": "trace",
         "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
         "/jax/core/compile/backend_compile_duration": "xla"}
def listen(event, duration, **kw):
    if event in names:
        acc[names[event]] += duration
jax.monitoring.register_event_duration_secs_listener(listen)
sc = kdto.detumble.scenarios.get("paper-4.1")
ocp = kdto.detumble.problem.detumble_ocp(sc.config)
guess = kdto.detumble.problem.default_guess(sc.params)
segments = int(sys.argv[1])
lin = (kdto.CyclicReduction() if sys.argv[2] == "cyclic" else
       kdto.Riccati(refinement_steps=1) if sys.argv[2] == "riccati" else kdto.BlockCholesky())
solver = kdto.InteriorPoint(linear_solver=lin)
t0 = time.perf_counter()
sol = kdto.solve(ocp, sc.params, guess=guess, num_segments=segments, solver=solver)
jax.block_until_ready(sol.T)
first = time.perf_counter() - t0
runs = []
for _ in range(3):
    t0 = time.perf_counter()
    sol = kdto.solve(ocp, sc.params, guess=guess, num_segments=segments, solver=solver)
    jax.block_until_ready(sol.T)
    runs.append(time.perf_counter() - t0)
it = int(sol.iterations.outer)
print(json.dumps({
    "segments": segments, "linear_solver": sys.argv[2], "first_call_s": round(first, 2),
    "compile_s": round(acc["trace"] + acc["lower"] + acc["xla"], 2),
    "trace_s": round(acc["trace"], 2), "lower_s": round(acc["lower"], 2),
    "xla_s": round(acc["xla"], 2), "solve_s": round(min(runs), 4), "iterations": it,
    "ms_per_iteration": round(1e3 * min(runs) / max(it, 1), 2), "T": float(sol.T),
    "status": sol.message(), "effective_xla_flags": os.environ.get("XLA_FLAGS", ""),
}))
"""


def _row(flags: str, segments: int, kdto_path: Path | None = None, linear_solver="scan") -> dict:
    env = dict(os.environ, XLA_FLAGS=flags)
    if kdto_path is not None:
        env["PYTHONPATH"] = str(kdto_path.resolve())
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, str(segments), linear_solver], env=env, capture_output=True, text=True,
        check=True, cwd=kdto_path or ROOT,
    )  # fmt: skip
    row = json.loads(out.stdout.strip().splitlines()[-1])
    return {"xla_flags": flags or "(kdto's defaults)", **_where(kdto_path), **row}


def _where(kdto_path: Path | None) -> dict:
    """{"kdto": the checkout's commit (+ whether it has uncommitted changes)}."""
    src = kdto_path or ROOT
    commit = subprocess.run(["git", "-C", str(src), "rev-parse", "--short", "HEAD"],
                            capture_output=True, text=True).stdout.strip()  # fmt: skip
    dirty = subprocess.run(["git", "-C", str(src), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()  # fmt: skip
    return {"kdto": commit + (" + uncommitted changes" if dirty else "")}


def _cold_cli(kdto_path: Path | None = None, scenario: str = "paper-4.1") -> dict:
    env = dict(os.environ)
    if kdto_path is not None:
        env["PYTHONPATH"] = str(kdto_path.resolve())
    with tempfile.TemporaryDirectory() as d:
        env["KDTO_CACHE_DIR"] = str(Path(d) / "cache")
        t0 = time.perf_counter()
        subprocess.run(
            [sys.executable, "-m", "kdto.detumble.cli", "solve", scenario, "--no-figures",
             "--out", str(Path(d) / "out"), "--quiet"],
            env=env, check=True, cwd=kdto_path or ROOT, capture_output=True,
        )  # fmt: skip
        return {"what": f"cold `kdto solve {scenario} --no-figures`", **_where(kdto_path),
                "wall_s": round(time.perf_counter() - t0, 1)}  # fmt: skip


def _warm_cli() -> dict:
    with tempfile.TemporaryDirectory() as d:
        env = dict(os.environ, KDTO_CACHE_DIR=str(Path(d) / "cache"))
        cli = [sys.executable, "-m", "kdto.detumble.cli"]
        t0 = time.perf_counter()
        subprocess.run(cli + ["warmup", "paper-4.1", "--quiet"], env=env, check=True, cwd=ROOT,
                       capture_output=True)  # fmt: skip
        t1 = time.perf_counter()
        subprocess.run(
            cli + ["solve", "paper-4.1", "--no-figures", "--out", str(Path(d) / "out"), "--quiet"],
            env=env, check=True, cwd=ROOT, capture_output=True,
        )  # fmt: skip
        return {"what": "`kdto warmup paper-4.1` on an empty cache, then `kdto solve paper-4.1 "
                "--no-figures`", "warmup_s": round(t1 - t0, 1),
                "solve_after_warmup_s": round(time.perf_counter() - t1, 1)}  # fmt: skip


_IPOPT_CHILD = r"""
import json, sys
sys.path.insert(0, "benchmarks")
import casadi_baseline as cb
prob, s = cb._run("paper-4.1", int(sys.argv[1]), "hermite_simpson", 5, "adaptive")
print(json.dumps({"what": "IPOPT (casadi_baseline.py, mu_strategy adaptive, tol 1e-8)",
                  "segments": int(sys.argv[1]), "solve_s": round(s["median_solve_time_s"], 4),
                  "iterations": s["iterations"], "T": s["T"], "status": s["status"]}))
"""


def _ipopt(segments: int) -> dict:
    out = subprocess.run([sys.executable, "-c", _IPOPT_CHILD, str(segments)], cwd=ROOT,
                         capture_output=True, text=True, check=True)  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flags", nargs="*", default=[""],
                    help="XLA_FLAGS of each row ('' = kdto's defaults)")  # fmt: skip
    ap.add_argument("--kdto-path", type=Path, nargs="+", default=[None],
                    help="import kdto from these checkouts (a row each; '.' = this one)")  # fmt: skip
    ap.add_argument("--segments", type=int, default=50)
    ap.add_argument("--linear-solver", nargs="+", default=["scan"],
                    choices=("scan", "cyclic", "riccati"),
                    help="the interior point's KKT factorization of each row (default scan: "
                         "BlockCholesky; riccati: Riccati(refinement_steps=1))")  # fmt: skip
    ap.add_argument("--cold-cli", action="store_true", help="also time a cold `kdto solve`")
    ap.add_argument("--cli-scenario", default="paper-4.1",
                    help="the scenario of --cold-cli (e.g. random-4: the batched path)")  # fmt: skip
    ap.add_argument("--warm-cli", action="store_true",
                    help="also time `kdto warmup` and the `kdto solve` after it")  # fmt: skip
    ap.add_argument("--ipopt", action="store_true", help="also time IPOPT on the same NLP")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args(argv)
    rows = []
    for path in args.kdto_path:
        for flags in args.flags:
            for lin in args.linear_solver:
                rows.append(_row(flags, args.segments, path, lin))
            print(json.dumps(rows[-1]), flush=True)
    if args.ipopt:
        rows.append(_ipopt(args.segments))
        print(json.dumps(rows[-1]), flush=True)
    if args.cold_cli:
        for path in args.kdto_path:  # one row per checkout, in the order given
            rows.append(_cold_cli(path, args.cli_scenario))
            print(json.dumps(rows[-1]), flush=True)
    if args.warm_cli:
        rows.append(_warm_cli())
        print(json.dumps(rows[-1]), flush=True)
    if args.out is not None:
        from kdto import io

        doc = {
            "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "load_1min": round(os.getloadavg()[0], 2),
            "command": "python benchmarks/compile_time.py " + " ".join(argv or sys.argv[1:]),
            "rows": rows,
        }
        io.write_json(args.out, doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
