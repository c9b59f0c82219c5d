"""Does replanning from measured states bring an uncertain target to rest?  The nominal plan
executed open loop vs re-solved every `dt_replan` s from the state measured in MJX (issue 23).

    .venv/bin/python benchmarks/replan.py            # paper-4.1, 20 %, 3 true targets, 0.5 s
    .venv/bin/python benchmarks/replan.py --quick    # 1 target, 12 segments, tracking only
    .venv/bin/python benchmarks/replan.py --targets 8 --dt-replan 0.25

Work: `kdto.detumble.robust.replan.compare`: the nominal plan (cold solve, timed compiled),
then on the nominal target (the zero-error control) and on `--targets` true targets drawn at
`--uncertainty` (`sample_targets`, seed `--seed`, not the planner's model), each executed in
MJX open loop and with replanning, under two controllers: `tracking` (`Gains()`, the one of
`kdto simulate` and the robust study) and `feedforward` (`Gains(bandwidth_hz=0)`: replanning
is then the only feedback).  Also the proxy residual sensitivities of the nominal plan
(`kdto.detumble.robust.sensitivity`).  Writes benchmarks/results/replan.json (the `--quick`
size: replan_quick.json).  Solve times are wall clock on this machine (compiled; the
persistent cache is on), with its load average in `meta.machine`.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time

os.environ.setdefault("JAX_ENABLE_X64", "1")

from _common import RESULTS, machine  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-4.1")
    ap.add_argument("--uncertainty", type=float, default=0.2)
    ap.add_argument("--targets", type=int, default=3, help="sampled true targets")
    ap.add_argument("--seed", type=int, default=1, help="seed of the true targets")
    ap.add_argument("--dt-replan", type=float, default=0.5, help="replan interval, s")
    ap.add_argument("--min-horizon", type=float, default=1.0, help="no replan below, s")
    ap.add_argument("--segments", type=int, default=50)
    ap.add_argument("--controllers", default="tracking,feedforward")
    ap.add_argument("--quick", action="store_true", help="1 target, 12 segments, tracking only")
    ap.add_argument(
        "--out", default=None, help="JSON path (default benchmarks/results/replan.json)"
    )
    a = ap.parse_args(argv)
    if a.quick:
        a.targets, a.segments, a.controllers = 1, 12, "tracking"
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stdout)
    logging.getLogger("kdto").setLevel(logging.INFO)
    import kdto

    kdto.setup()
    import jax

    from kdto import io as _io
    from kdto.detumble.robust import replan as RP

    t0 = time.perf_counter()
    doc = RP.compare(
        a.scenario, uncertainty=a.uncertainty, targets=a.targets, seed=a.seed,
        dt_replan=a.dt_replan, min_horizon=a.min_horizon, segments=a.segments,
        controllers=tuple(c for c in a.controllers.split(",") if c),
    )  # fmt: skip
    doc["meta"]["machine"] = machine(jax)
    doc["meta"]["command"] = "python benchmarks/replan.py " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    doc["meta"]["wall_time_s"] = time.perf_counter() - t0
    out = a.out or RESULTS / ("replan_quick.json" if a.quick else "replan.json")
    print("wrote", _io.write_json(out, _io.to_jsonable(doc)))
    for c in doc["meta"]["controllers"]:
        if c not in doc:
            continue
        d = doc[c]
        o, r = d["open_loop"], d["replanned"]
        print(
            f"{c:12s} open loop |w| max {o['residual_angular_velocity']['max']:.2e} rad/s, |v| max "
            f"{o['residual_linear_velocity']['max']:.2e} m/s | replanned |w| max "
            f"{r['residual_angular_velocity']['max']:.2e}, |v| max "
            f"{r['residual_linear_velocity']['max']:.2e}; {r['replans']['median']:.0f} replans, "
            f"warm solve median {r['warm_solve_time_s']['median']:.2f} s max "
            f"{r['warm_solve_time_s']['max']:.2f} s vs dt_replan {a.dt_replan} s"
        )
    print("cold solve:", doc["cold_solve_s"])
    print("most sensitive:", doc["sensitivity"]["most_sensitive_angular"],
          doc["sensitivity"]["most_sensitive_linear"])  # fmt: skip


if __name__ == "__main__":
    main()
