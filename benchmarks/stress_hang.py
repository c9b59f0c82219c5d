"""Stress test for the XLA:CPU hang (issue 17): run a path many times in a row, each in a fresh
process under a watchdog, with another process busy on the other core.

    .venv/bin/python benchmarks/stress_hang.py --path cli --runs 20
    .venv/bin/python benchmarks/stress_hang.py --path batch mjx --runs 20
    .venv/bin/python benchmarks/stress_hang.py --path cli batch --runs 10 --env KDTO_NPROC=auto
    .venv/bin/python benchmarks/stress_hang.py --path reproducer --runs 20 [--env NPROC=1]

Paths: `cli` (`kdto solve paper-4.1 --no-figures`, what a new user runs first), `batch`
(a vmapped `kdto.solve_batch` of 64 members of the block move with the interior point), `mjx`
(a vmapped MJX rollout of 64 perturbed robots, `benchmarks/_stress_child.py`), `reproducer`
(`benchmarks/hang_reproducer.py`, plain JAX without kdto: pools unsized unless `--env NPROC=1`).  A run counts as
**hung** when its own watchdog fires (exit 3; kdto/_watchdog.py) or, as a backstop, when it
outlives `--timeout`; the stacks it printed are kept in `--logs`.  `--env K=V` is passed to the
children (an empty value removes K): `--env KDTO_NPROC=auto` undoes kdto's fix (kdto/config.py).
Rows go to `benchmarks/results/stress_hang.json` (one per path and env).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
# The children's environment is the caller's: importing kdto here sets NPROC in ours.
ENV = dict(os.environ)

from kdto._io import write_json  # noqa: E402

PY = sys.executable


def _command(path: str, out: Path) -> list[str]:
    if path == "cli":
        return [
            PY,
            "-m",
            "kdto.detumble.cli",
            "solve",
            "paper-4.1",
            "--no-figures",
            "--out",
            str(out),
        ]
    if path == "reproducer":
        return [PY, str(HERE / "hang_reproducer.py"), "--stall", "20"]
    return [PY, str(HERE / "_stress_child.py"), path]


def _busy() -> subprocess.Popen:
    """Another process spinning on a core, as a loaded machine has."""
    return subprocess.Popen([PY, "-c", "while True: pass"])


def run_path(path, runs, timeout, stall, env_over, logs: Path):
    env = dict(ENV)
    env["KDTO_WATCHDOG_S"] = str(stall)
    for k, v in env_over.items():
        if v == "":
            env.pop(k, None)
        else:
            env[k] = v
    rows = []
    busy = _busy()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for i in range(runs):
                log = logs / f"{path}-{i:02d}.log"
                t0 = time.perf_counter()
                with open(log, "w") as f:
                    p = subprocess.Popen(
                        _command(path, Path(tmp) / "out"), stdout=f, stderr=subprocess.STDOUT,
                        env=env, cwd=ROOT,
                    )  # fmt: skip
                    try:
                        rc = p.wait(timeout=timeout)
                    except subprocess.TimeoutExpired:
                        rc = "timeout"
                    finally:
                        if p.poll() is None:
                            p.kill()
                            p.wait()
                wall = time.perf_counter() - t0
                hung = rc in (3, "timeout")
                rows.append({"run": i, "rc": rc, "wall_s": round(wall, 1), "hung": hung})
                print(
                    f"{path} run {i + 1}/{runs}: rc={rc} {wall:.1f} s" + ("  HUNG" if hung else "")
                )
                sys.stdout.flush()
    finally:
        busy.kill()
    return rows


def main():
    # SIGTERM unwinds like an exception, so the busy process and a running child are killed too.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--path", nargs="+", default=["cli", "batch", "mjx"])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--timeout", type=float, default=900, help="backstop per run [s]")
    ap.add_argument("--stall", type=float, default=90, help="watchdog window per run [s]")
    ap.add_argument("--env", nargs="*", default=[], help="K=V for the children ('K=' removes K)")
    ap.add_argument("--logs", default=None, help="folder for each run's output")
    ap.add_argument("--out", default=str(HERE / "results" / "stress_hang.json"))
    ap.add_argument("--summary", action="store_true", help="print the table of --out and exit")
    a = ap.parse_args()
    if a.summary:
        return summary(Path(a.out))
    env_over = dict(kv.split("=", 1) for kv in a.env)
    logs = Path(a.logs or tempfile.mkdtemp(prefix="kdto-stress-"))
    logs.mkdir(parents=True, exist_ok=True)
    print(f"logs in {logs}")
    import jax
    import jaxlib

    out = Path(a.out)
    table = json.loads(out.read_text()) if out.exists() else {"rows": []}
    for path in a.path:
        rows = run_path(path, a.runs, a.timeout, a.stall, env_over, logs)
        row = {
            "path": path,
            "env": env_over,
            "runs": len(rows),
            "hangs": sum(r["hung"] for r in rows),
            "failures": sum(r["rc"] not in (0, 3, "timeout") for r in rows),
            "wall_s_median": sorted(r["wall_s"] for r in rows)[len(rows) // 2],
            "jax": jax.__version__,
            "jaxlib": jaxlib.__version__,
            "cpus": os.cpu_count(),
            "load": "one busy process",
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "command": "benchmarks/stress_hang.py " + " ".join(sys.argv[1:]),
            "per_run": rows,
        }
        key = (path, json.dumps(env_over, sort_keys=True))
        table["rows"] = [
            r for r in table["rows"] if (r["path"], json.dumps(r["env"], sort_keys=True)) != key
        ] + [row]
        write_json(out, table)
        print(f"{path}: {row['hangs']} hung, {row['failures']} failed of {row['runs']}")


def summary(path: Path) -> None:
    """The rows of `path` as a markdown table (for benchmarks/RESULTS.md)."""
    print("| path | environment | runs | hung | failed | median wall [s] | jaxlib | date |")
    print("|---|---|---:|---:|---:|---:|---|---|")
    for r in json.loads(path.read_text())["rows"]:
        env = " ".join(f"{k}={v}" for k, v in r["env"].items()) or "kdto default"
        if r["path"] == "reproducer" and not r["env"]:
            env = "NPROC unset (XLA default)"
        print(
            f"| {r['path']} | {env} | {r['runs']} | {r['hangs']} | {r['failures']} | "
            f"{r['wall_s_median']} | {r['jaxlib']} | {r['date']} |"
        )


if __name__ == "__main__":
    main()
