"""How many copies of the problem's own functions one interior-point step holds (issue 19,
goal 5: compile time grows with every copy of the traced functions).

    .venv/bin/python benchmarks/call_sites.py [--problem paper-4.1|block] [--segments 50]
        [--linear-solver scan] [--ipm-options '{}'] [--out benchmarks/results/call_sites.json]

The step (`hlo_depth.step_function`, as `kdto.solve` builds it) is lowered to StableHLO with its
source locations (`as_text(debug_info=True)`), not compiled.  An op comes from the problem's
functions when its location's call stack has a frame in a user file (any file outside the
generic library and outside JAX: the benchmark's own `block` problem, or `kdto/detumble` for
paper-4.1).  Such ops are grouped by their chain of frames in `kdto/solvers/` (the step's call
sites, innermost first, each with its source line): one group per copy of the user's functions
in the program.  Ops inside a function the user's code jits itself are lowered once, as a
private function that each copy calls (XLA inlines it into every copy later), so `user_ops`
counts the ops at the call sites only; the number of sites is the count that matters.  (A frame of a user file counts only inside the step's first solver frame: the
script that calls the step is a user file too.)  XLA may merge copies later; each one is traced, lowered and optimized first.
"""

from __future__ import annotations

import argparse
import collections
import json
import linecache
import re
import sys
from pathlib import Path

import hlo_depth

_LOC = re.compile(r"^#(loc\d+) = (.*)$", re.M)
_OP = re.compile(r"=\s*\"?(stablehlo|chlo|mhlo)\.(\w+).*loc\(#(loc\d+)\)\s*$", re.M)
_FILE = re.compile(r'^loc\("([^"]+)":(\d+)')
_REF = re.compile(r"#(loc\d+)")


def _frames(locs: dict, ref: str, seen: frozenset = frozenset()) -> list[tuple[str, int]]:
    """The (file, line) frames of location `ref`, innermost first (MLIR's `callsite(callee at
    caller)` and named locations, resolved through the module's `#locN = ...` table)."""
    text = locs.get(ref, "")
    m = _FILE.match(text)
    if m:
        return [(m.group(1), int(m.group(2)))]
    out = []
    for r in _REF.findall(text):
        if r not in seen:
            out += _frames(locs, r, seen | {ref})
    return out


def _kind(path: str) -> str:
    """`solver` (kdto/solvers), `library` (the rest of the generic kdto), `jax` (site-packages:
    JAX, equinox, ...) or `user`."""
    p = path.replace("\\", "/")
    # kdto first: installed without `-e`, it lives in site-packages too.
    if "/kdto/" in p or p.startswith("kdto/"):
        tail = p.split("/kdto/")[-1] if "/kdto/" in p else p[len("kdto/") :]
        if tail.startswith("detumble/"):
            return "user"
        return "solver" if tail.startswith("solvers/") else "library"
    if "/site-packages/" in p or "/jax/" in p or "/equinox/" in p:
        return "jax"
    return "user"


def call_sites(text: str) -> dict:
    """{chain of solver frames: ops of the user's functions under it} from a lowered module's
    text with debug info; each chain is `file:line: source` strings, innermost first."""
    locs = dict(_LOC.findall(text))
    groups: collections.Counter = collections.Counter()
    total = 0
    for m in _OP.finditer(text):
        total += 1
        frames = _frames(locs, m.group(3))
        kinds = [_kind(f) for f, _ in frames]
        # From the user's functions: a user frame inside the first solver frame (the script
        # that calls the step is a user file too, but outside it).
        if "solver" not in kinds or "user" not in kinds[: kinds.index("solver")]:
            continue
        # dict.fromkeys: a nested `jit` in the user's code repeats the caller's frames.
        chain = tuple(dict.fromkeys(
            f"{Path(f).name}:{n}: {linecache.getline(f, n).strip()}"
            for f, n in frames
            if _kind(f) == "solver"
        ))  # fmt: skip
        groups[chain] += 1
    return {"ops": total, "sites": dict(groups)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--problem", choices=["paper-4.1", "block"], default="paper-4.1")
    ap.add_argument("--segments", type=int, default=50)
    ap.add_argument("--linear-solver", default="scan",
                    choices=["scan", "cyclic", "cyclic-inverse", "riccati"])  # fmt: skip
    ap.add_argument("--ipm-options", default="{}", help="more InteriorPoint fields, JSON")
    ap.add_argument("--out", type=Path, help="merge the row into this JSON file")
    a = ap.parse_args(argv)
    options = json.loads(a.ipm_options)
    step, dyn = hlo_depth.step_function(a.segments, a.linear_solver, "float64", a.problem, options)
    found = call_sites(step.lower(dyn).as_text(debug_info=True))
    row = {
        "problem": a.problem,
        "segments": a.segments,
        "linear_solver": a.linear_solver,
        "ipm_options": json.dumps(options, sort_keys=True),
        "ops": found["ops"],
        "user_ops": sum(found["sites"].values()),
        "sites": [{"ops": n, "chain": list(c)} for c, n in found["sites"].items()],
    }
    print(f"{a.problem}, {a.segments} segments, {a.linear_solver} {a.ipm_options}: "
          f"{row['ops']} ops, {row['user_ops']} from the problem's functions, "
          f"{len(row['sites'])} call sites")  # fmt: skip
    for s in sorted(row["sites"], key=lambda s: -s["ops"]):
        print(f"  {s['ops']:6d} ops  " + "  <-  ".join(s["chain"]))
    if a.out is not None:
        import _common as C

        C.merge_rows(a.out, [row], ("problem", "segments", "linear_solver", "ipm_options"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
