"""A scenario solved by `kdto.solve` from its default start (no guess, no recovery: what the
generic layer does alone) at several mesh sizes, for each solver configuration given: status,
steps, T*, J*.  `kdto.detumble.plan` adds restarts on top of this; here a failure shows.

    .venv/bin/python benchmarks/mesh_sizes.py --segments 12 20 50 \
        --kdto-options '{}' '{"barrier_update": "monotone", "bound_multiplier_init": null}'

Rows are merged into benchmarks/results/mesh_sizes.json (same scenario, segments and options
replaced), written atomically after each solve.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("JAX_ENABLE_X64", "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import _common as C  # noqa: E402

import kdto  # noqa: E402
from kdto import _io  # noqa: E402
from kdto.detumble import problem as dt  # noqa: E402
from kdto.detumble import scenarios  # noqa: E402

OUT = Path(__file__).parent / "results" / "mesh_sizes.json"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="paper-4.1")
    ap.add_argument("--segments", type=int, nargs="+", default=[12, 20, 50])
    ap.add_argument("--kdto-options", nargs="+", default=["{}"], help="InteriorPoint fields, JSON")
    ap.add_argument("--out", type=Path, default=OUT)
    a = ap.parse_args(argv)
    sc = scenarios.get(a.scenario)
    ocp = dt.detumble_ocp(sc.config)
    for options in a.kdto_options:
        opts = json.loads(options)
        solver = kdto.InteriorPoint(**opts)
        for n in a.segments:
            t0 = time.perf_counter()
            sol = kdto.solve(ocp, sc.params, num_segments=n, solver=solver)
            row = {
                "scenario": a.scenario,
                "segments": n,
                "options": opts,
                "solver": C.solver_repr(solver),
                "status": kdto.RESULTS(int(sol.status)).name,
                "iterations": int(sol.iterations.outer),
                "T": float(sol.T),
                "cost": float(sol.cost),
                "wall_s": round(time.perf_counter() - t0, 1),
                "machine": C.machine(jax),
                "command": "benchmarks/mesh_sizes.py "
                + " ".join(f"'{x}'" if x.startswith("{") else x for x in (argv or sys.argv[1:])),
            }
            print(json.dumps({k: row[k] for k in ("segments", "options", "status",
                                                  "iterations", "T", "cost")}), flush=True)  # fmt: skip
            key = lambda r: (r["scenario"], r["segments"], json.dumps(r["options"], sort_keys=True))
            rows = _io.read_json(a.out)["rows"] if a.out.exists() else []
            rows = [r for r in rows if key(r) != key(row)] + [row]
            _io.write_json(a.out, {"rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
