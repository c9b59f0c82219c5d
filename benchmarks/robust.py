"""Does a robust plan survive an uncertain target?  Nominal vs conservative vs robust plans of
one scenario, each executed in MJX on the same fresh true targets (issue 23).

    .venv/bin/python benchmarks/robust.py            # paper-4.1, 20 %, K = 16, 256 targets
    .venv/bin/python benchmarks/robust.py --quick    # K = 4, 16 targets, 16 segments (CPU smoke)
    .venv/bin/python benchmarks/robust.py --samples 32 --eval-samples 1024 --uncertainty 0.1

Plans (`kdto.detumble.robust.study`): the nominal target's plan, the paper's conservative plan
(largest mass and inertia, Sec. 4.1), and the robust plan (expected cost over K sampled
targets, every sample's wrench limits imposed; `kdto.detumble.robust.problem`).  The true
targets are drawn with another seed (`--eval-seed`) than the plan's samples.  Writes
benchmarks/results/robust.json (`uncertainty`, `samples_evaluated`, per plan the median /
p95 / max of residual target angular and linear velocity, base attitude disturbance and peak
joint torque, its nominal cost and T) and benchmarks/figures/robust_histograms.png; the
`--quick` size writes robust_quick.json / robust_quick_histograms.png instead.  Times are wall
clock on this machine, compile included (the persistent cache is on).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time

os.environ.setdefault("JAX_ENABLE_X64", "1")

from _common import HERE, RESULTS, machine  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-4.1")
    ap.add_argument("--samples", type=int, default=16, help="K, target models in the robust plan")
    ap.add_argument("--eval-samples", type=int, default=256, help="fresh true targets in MJX")
    ap.add_argument("--uncertainty", type=float, default=0.2)
    ap.add_argument("--segments", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--eval-seed", type=int, default=1)
    ap.add_argument("--n-records", type=int, default=50)
    ap.add_argument("--timestep", type=float, default=0.0025)
    ap.add_argument("--chunk", type=int, default=64)
    ap.add_argument("--quick", action="store_true", help="K = 4, 16 targets, 16 segments")
    ap.add_argument(
        "--out", default=None, help="JSON path (default benchmarks/results/robust.json)"
    )
    a = ap.parse_args(argv)
    if a.quick:
        a.samples, a.eval_samples, a.segments, a.chunk = 4, 16, 16, 16
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s", stream=sys.stdout)
    logging.getLogger("kdto").setLevel(logging.INFO)
    import kdto

    kdto.setup()
    import jax

    from kdto.detumble.robust import study as St

    t0 = time.perf_counter()
    doc, extra = St.study(
        a.scenario, samples=a.samples, uncertainty=a.uncertainty, eval_samples=a.eval_samples,
        segments=a.segments, seed=a.seed, eval_seed=a.eval_seed, n_records=a.n_records,
        timestep=a.timestep, chunk=a.chunk,
    )  # fmt: skip
    doc["meta"]["machine"] = machine(jax)
    doc["meta"]["command"] = "python benchmarks/robust.py " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    doc["meta"]["wall_time_s"] = time.perf_counter() - t0
    name = "robust_quick" if a.quick else "robust"
    out = a.out or RESULTS / f"{name}.json"
    print("wrote", St.write(doc, out))
    fig = HERE / "figures" / f"{name}_histograms.png"
    title = (f"{a.scenario}: {a.eval_samples} true targets, {a.uncertainty:.0%} uncertainty, "
             f"robust K = {a.samples}")  # fmt: skip
    print("wrote", St.figure(extra["metrics"], fig, title, series=extra["series"]))
    print(
        f"{'plan':13s} {'T [s]':>7s} {'J_nom':>8s} | residual w: median p95 max [rad/s] | "
        "residual v p95 [m/s] | base att. p95 [rad] | peak torque p95 [N m]"
    )
    for k in St.PLANS:
        d = doc[k]
        w = d["residual_angular_velocity"]
        print(
            f"{k:13s} {d['T_s']:7.3f} {d['nominal_cost']:8.4f} | {w['median']:.2e} "
            f"{w['p95']:.2e} {w['max']:.2e} | {d['residual_linear_velocity']['p95']:.2e} | "
            f"{d['base_attitude_disturbance']['p95']:.3e} | {d['peak_joint_torque']['p95']:.2f}"
        )
    print("goal:", doc["goal"])


if __name__ == "__main__":
    main()
