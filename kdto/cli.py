"""The `kdto` command line: `kdto solve SCENARIO`, `kdto simulate SCENARIO`, `kdto demo`.

`kdto solve SCENARIO [--segments N] [--method M] [--attitude A] [--out DIR]` writes
`DIR/SCENARIO.json` (for a batch scenario a list `cases`) and PNG figures mirroring the paper's.
`kdto simulate SCENARIO [--out DIR]` executes the plan in MuJoCo MJX (solving it first if
`DIR/SCENARIO.json` is absent) and writes `DIR/SCENARIO.sim.json` and figures.  `kdto demo`
runs both for `paper-4.1` and `paper-4.1-min-force` and prints a comparison table.

JAX runs in float64 and uses a persistent compilation cache (`$KDTO_CACHE_DIR`, default
`~/.cache/kdto/jax`), so a second run pays far less compile time.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
import time
from pathlib import Path

__all__ = ["main"]


def _setup_jax():
    from .config import setup

    setup()


def quiet_mjx_import():
    """Import MJX with its two 'Failed to import warp' lines kept out of our output."""
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        from mujoco import mjx  # noqa: F401


def _progress(prefix):
    def cb(i, n, *_):
        sys.stdout.write(f"\r{prefix}: {i}/{n}")
        sys.stdout.flush()
        if i == n:
            sys.stdout.write("\n")

    return cb


def _case_dicts(pls, scenario, method):
    from . import plan as P

    return [P.plan_json(pl, scenario, method) for pl in pls]


def solve_scenario(
    name,
    *,
    segments=50,
    method="hermite_simpson",
    attitude="euler",
    out="results",
    figures=True,
    chunk=64,
    quiet=False,
):
    """Plan a named scenario and write DIR/NAME.json and figures; returns (result dict, paths)."""
    import jax

    from . import _io, _resume
    from . import plan as P
    from . import scenarios as S

    out = Path(out)
    sc = S.get(name, attitude=attitude)
    say = (lambda *a: None) if quiet else print
    say(
        f"kdto: planning {name} ({sc.description}); {sc.size} case(s), {segments} {method} segments, {attitude} attitude"
    )
    t0 = time.perf_counter()
    if not sc.batched:
        pl = P.plan(sc.params, sc.config, label=sc.labels[0], num_segments=segments, method=method)
        result = P.plan_json(pl, name, method)
        cases = [result]
        pls = [pl]
    else:
        pls = []

        def work(a, b):
            sub = jax.tree_util.tree_map(lambda x: x[a:b], sc.params)
            got = P.plan_batch(
                sub, sc.config, labels=sc.labels[a:b], num_segments=segments, method=method
            )
            pls.extend(got)
            return _case_dicts(got, name, method)

        meta = {
            "scenario": name,
            "segments": segments,
            "method": method,
            "attitude": attitude,
            "n": sc.size,
        }
        cases, counts = _resume.run_chunked(
            work, sc.size, chunk, out / ".partial" / f"{name}-{method}-{segments}-{attitude}", meta,
            progress=None if quiet or sc.size <= chunk else _progress(f"  chunks of {chunk}"),
        )  # fmt: skip
        result = {"scenario": name, "description": sc.description, "cases": cases, "chunks": counts}
        if sc.extra.get("replay_nominal") and pls:
            result["replay_nominal"] = _replays(pls, sc)
    elapsed = time.perf_counter() - t0
    result["wall_time_s"] = elapsed
    path = _io.write_json(out / f"{name}.json", result)
    paths = [path]
    if figures:
        try:
            paths += _figures(name, result, out)
        except Exception as e:  # a figure must never lose the JSON
            print(f"kdto: figures for {name} failed: {e}", file=sys.stderr)
    for c in cases:
        say(
            f"  {c.get('label', name)}: {c['status']}, T* = {c['T_s']:.4f} s, J*(grid) = {c['cost_grid']:.6f}, "
            f"J*(continuous) = {c['cost_continuous']:.6f}, M_d = {c['M_d']:.4f}"
        )
    say(f"kdto: {name} done in {elapsed:.1f} s")
    return result, paths


def _replays(pls, sc):
    from . import _io
    from . import plan as P

    out = []
    nominal = pls[0]
    for i in range(sc.size):
        robot = sc.case(i).robot
        r = P.replay(nominal, robot)
        F = r["disturbance_wrench"]
        import numpy as np

        t = np.asarray(r["t_s"])
        Fn = np.asarray(F)
        out.append(
            {
                "label": sc.labels[i],
                "t_s": t,
                "disturbance_wrench": Fn,
                "int_force_sq": float(np.trapezoid(np.sum(Fn[:, :3] ** 2, 1), t)),
                "int_torque_sq": float(np.trapezoid(np.sum(Fn[:, 3:] ** 2, 1), t)),
                "max_force_N": float(np.max(np.linalg.norm(Fn[:, :3], axis=1))),
            }
        )
    return _io.to_jsonable(out)


def _figures(name, result, out):
    from . import _io, plotting

    paths = []
    f = out / "figures"
    if name in ("paper-4.1", "paper-4.1-min-force"):
        paths.append(plotting.fig5_target(result, f / f"{name}_fig5_target.png"))
        both = [result]
        other = out / ("paper-4.1-min-force.json" if name == "paper-4.1" else "paper-4.1.json")
        if other.exists():
            od = _io.read_json(other)
            both = [od, result] if name == "paper-4.1" else [result, od]
            both = sorted(both, key=lambda d: d["scenario"] != "paper-4.1-min-force")
        paths.append(plotting.fig6_base_disturbance(both, f / "fig6_base_disturbance.png"))
        paths.append(plotting.fig7_trajectory_metric(both, f / "fig7_trajectory_metric.png"))
    elif name == "paper-table4":
        paths.append(plotting.fig8_trajectories(result["cases"], f / "fig8_trajectories.png"))
        if "replay_nominal" in result:
            paths.append(
                plotting.fig9_replay_force(result["replay_nominal"], f / "fig9_replay_force.png")
            )
    elif name == "paper-fig10":
        paths.append(plotting.fig10_velocity_sweep(result["cases"], f / "fig10_velocity_sweep.png"))
    elif name == "paper-4.2":
        c0, c1 = result["cases"]
        paths.append(plotting.fig11_13_results(c0, f / "fig11_results_w3_0.png", "11"))
        paths.append(plotting.fig12_16_joints(c0, f / "fig12_joints_w3_0.png", "12"))
        paths.append(plotting.fig11_13_results(c1, f / "fig13_results_w3_1.png", "13"))
        paths.append(plotting.fig14_target_velocity(c1, f / "fig14_target_velocity_w3_1.png"))
        paths.append(plotting.fig15_base_velocity([c1], f / "fig15_base_velocity_w3_1.png"))
        paths.append(plotting.fig12_16_joints(c1, f / "fig16_joints_w3_1.png", "16"))
    elif name.startswith("random-"):
        paths.append(plotting.batch_histograms(result["cases"], f / f"{name}_histograms.png"))
    return paths


def _table(rows):
    head = [
        "scenario",
        "status",
        "T* [s]",
        "J* grid",
        "J* cont.",
        "int|tau_dis|",
        "int|tau_dis|^2",
        "M_d pred.",
        "att. dist. [rad]",
    ]
    lines = [" | ".join(head), " | ".join("---" for _ in head)]
    for r in rows:
        lines.append(" | ".join(str(x) for x in r))
    return "\n".join(lines)


def _summary_row(d):
    import numpy as np

    t = np.asarray(d["disturbance_wrench"]["t_s"])
    tau = np.asarray(d["disturbance_wrench"]["torque_N_m"])
    att = d["base_momentum_prediction"]["attitude_disturbance_rad"]
    return [
        d["scenario"],
        d["status"],
        f"{d['T_s']:.3f}",
        f"{d['cost_grid']:.4f}",
        f"{d['cost_continuous']:.4f}",
        f"{np.trapezoid(np.linalg.norm(tau, axis=1), t):.3f}",
        f"{np.trapezoid(np.sum(tau**2, axis=1), t):.3f}",
        f"{d['M_d']:.3f}",
        "[" + ", ".join(f"{a:.3f}" for a in att) + "]",
    ]


def cmd_solve(args):
    _setup_jax()
    _, paths = solve_scenario(
        args.scenario, segments=args.segments, method=args.method, attitude=args.attitude,
        out=args.out, figures=not args.no_figures, chunk=args.chunk,
    )  # fmt: skip
    for p in paths:
        print(f"  wrote {p}")
    return 0


def cmd_simulate(args):
    _setup_jax()
    quiet_mjx_import()
    from . import simulate as sim

    paths = sim.simulate_scenario(args.scenario, out=args.out, segments=args.segments)
    for p in paths:
        print(f"  wrote {p}")
    return 0


def cmd_demo(args):
    _setup_jax()
    out = Path(args.out)
    rows = []
    written = []
    for name in ("paper-4.1", "paper-4.1-min-force"):
        res, paths = solve_scenario(name, segments=args.segments, out=out)
        rows.append(_summary_row(res))
        written += paths
    # Redraw the comparison figures now that both plans exist.
    from . import _io

    written += _figures("paper-4.1", _io.read_json(out / "paper-4.1.json"), out)
    print()
    print("Section 4.1: minimum base disturbance (paper-4.1) vs minimum arm force (ref. [21])")
    print(_table(rows))
    print(
        "  J* grid / cont.: the paper's objective (eq. 31, regularization excluded) on the grid and"
    )
    print(
        "  re-evaluated in continuous time; M_d: eq. 32 with w_p = w_o = 1 from momentum conservation."
    )
    if not args.no_simulate:
        try:
            quiet_mjx_import()
            from . import simulate as sim

            for name in ("paper-4.1", "paper-4.1-min-force"):
                written += sim.simulate_scenario(name, out=out, segments=args.segments)
        except ImportError as e:
            print(f"kdto: simulation skipped ({e})")
    print()
    print(f"kdto demo: results in {out.resolve()}")
    for p in sorted(set(map(str, written))):
        print(f"  {p}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="kdto", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("solve", help="plan a named scenario")
    s.add_argument("scenario")
    s.add_argument("--segments", type=int, default=50)
    s.add_argument(
        "--method", default="hermite_simpson", choices=["hermite_simpson", "trapezoidal"]
    )
    s.add_argument("--attitude", default="euler", choices=["euler", "quaternion"])
    s.add_argument("--out", default="results")
    s.add_argument("--chunk", type=int, default=64, help="batch chunk size (resumable)")
    s.add_argument("--no-figures", action="store_true")
    s.set_defaults(fn=cmd_solve)
    m = sub.add_parser("simulate", help="execute a plan in MuJoCo MJX")
    m.add_argument("scenario")
    m.add_argument("--out", default="results")
    m.add_argument("--segments", type=int, default=50)
    m.set_defaults(fn=cmd_simulate)
    d = sub.add_parser("demo", help="paper Section 4.1: solve, compare, simulate")
    d.add_argument("--out", default="results")
    d.add_argument("--segments", type=int, default=50)
    d.add_argument("--no-simulate", action="store_true")
    d.set_defaults(fn=cmd_demo)
    args = ap.parse_args(argv)
    if getattr(args, "segments", 1) < 1:
        ap.error("--segments must be >= 1")
    return args.fn(args)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
