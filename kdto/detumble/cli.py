"""The `kdto` command line: `kdto solve SCENARIO`, `kdto simulate SCENARIO`, `kdto demo`.

`kdto solve SCENARIO [--segments N] [--method M] [--attitude A] [--out DIR]` writes
`DIR/SCENARIO.json` (for a batch scenario a list `cases`) and PNG figures mirroring the paper's.
`kdto simulate SCENARIO [--out DIR]` executes the plan in MuJoCo MJX (solving it first if
`DIR/SCENARIO.json` is absent) and writes `DIR/SCENARIO.sim.json` and figures.  `kdto demo`
runs both for `paper-4.1` and `paper-4.1-min-force` and prints a comparison table.
`kdto scenarios` lists the scenario names with a line each; `kdto --version` prints the version;
`-q/--quiet` keeps only warnings and errors, `-v/--verbose` adds debug messages (all through
the `kdto` logger).

Before any work the scenario name and `--out` are checked (a folder, created if missing, and
writable; no symlink or folder where a result goes), and stale temp files of killed runs are
removed from `--out`: a bad value ends at once with one line `kdto: error: ...` and exit
status 2, not after the solve.

JAX runs in float64 and uses a persistent compilation cache (`$KDTO_CACHE_DIR`, default
`~/.cache/kdto/jax`), so a second run pays far less compile time.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import sys
import time
from pathlib import Path

__all__ = ["main", "solve_scenario"]

log = logging.getLogger("kdto")


class CLIError(Exception):
    """A bad argument or file found before (or instead of) the work: one line, exit status 2."""


def _setup_jax():
    from kdto.config import setup

    setup()


from kdto.detumble import quiet_mjx_import  # noqa: E402


def _progress(prefix):
    def cb(i, n, *_):
        sys.stdout.write(f"\r{prefix}: {i}/{n}")
        sys.stdout.flush()
        if i == n:
            sys.stdout.write("\n")

    return cb


def _case_dicts(pls, scenario, method):
    from kdto.detumble import plan as P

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
    compact=False,
):
    """Plan a named scenario and write DIR/NAME.json and figures; returns (result dict, paths).

    `compact`: write the compact form (`kdto.detumble.plan.plan_json(..., dense=False)`: the nodes, no
    dense samples); the figures and the returned dict still come from the dense result."""
    import jax

    from kdto import _io
    from kdto._serialize import provenance
    from kdto._watchdog import beat
    from kdto.batching import store as _resume
    from kdto.detumble import plan as P
    from kdto.detumble import scenarios as S

    beat(f"planning {name}")
    out = _io.check_output_dir(out)
    sc = S.get(name, attitude=attitude)
    say = (lambda *a: None) if quiet else log.info
    say(
        f"kdto: planning {name} ({sc.description}); {sc.size} case(s), {segments} {method} segments, {attitude} attitude"
    )
    t0 = time.perf_counter()
    if not sc.batched:
        pl = P.plan(sc.params, sc.config, label=sc.labels[0], num_segments=segments, method=method)
        beat(f"exporting {name}")
        say("  exporting the plan (dense samples, predictions)")
        t1 = time.perf_counter()
        result = P.plan_json(pl, name, method)
        say(f"  exported in {time.perf_counter() - t1:.1f} s")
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
        result = {
            "schema_version": P.PLAN_SCHEMA_VERSION,
            "provenance": provenance(),
            "scenario": name,
            "description": sc.description,
            "cases": cases,
            "chunks": counts,
        }
        if sc.extra.get("replay_nominal") and pls:
            result["replay_nominal"] = _replays(pls, sc)
    elapsed = time.perf_counter() - t0
    result["wall_time_s"] = elapsed
    target = out / f"{name}.json"
    beat(f"writing {target}")
    say(f"  writing {target}" + (" (compact: nodes only)" if compact else ""))
    t1 = time.perf_counter()
    path = _io.write_json(target, _compact_result(result) if compact else result)
    say(f"  {path.stat().st_size / 1e6:.2f} MB in {time.perf_counter() - t1:.1f} s")
    paths = [path]
    if figures:
        beat("drawing the figures")
        say("  drawing the figures")
        try:
            paths += _figures(name, result, out)
        except Exception as e:  # a figure must never lose the JSON
            log.warning("kdto: figures for %s failed: %s", name, e)
    for c in cases:
        say(
            f"  {c.get('label', name)}: {c['status']}, T* = {c['T_s']:.4f} s, J*(grid) = {c['cost_grid']:.6f}, "
            f"J*(continuous) = {c['cost_continuous']:.6f}, M_d = {c['M_d']:.4f}"
        )
    say(f"kdto: {name} done in {elapsed:.1f} s")
    return result, paths


def _compact_result(result: dict) -> dict:
    """A `solve_scenario` result in the compact form (`kdto.detumble.plan.compact`, per case)."""
    from kdto.detumble import plan as P

    if "cases" not in result:
        return P.compact(result)
    out = dict(result, cases=[P.compact(c) for c in result["cases"]], compact=True)
    if "replay_nominal" in out:
        series = ("t_s", "disturbance_wrench")
        out["replay_nominal"] = [
            {k: v for k, v in r.items() if k not in series} for r in out["replay_nominal"]
        ]
    return out


def _replays(pls, sc):
    from kdto import _io
    from kdto.detumble import plan as P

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
    from kdto import _io
    from kdto.detumble import plotting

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


def _check_scenario(name: str) -> None:
    from kdto.detumble import scenarios as S

    try:
        S.parse(name)
    except ValueError as e:
        raise CLIError(str(e)) from None


def _prepare_out(out, *files) -> Path:
    """`--out` usable (see the module docstring) and every result name in it writable; stale
    temp files of killed runs removed."""
    from kdto import _io

    try:
        out = _io.check_output_dir(out)
        for f in files:
            _io.check_target(out / f)
    except OSError as e:
        raise CLIError(f"--out: {e.filename or out}: {e.strerror or e}") from None
    for p in _io.clean_stale_temps(out):
        log.info("kdto: removed a stale temp file %s", p)
    return out


def _wrote(paths):
    for p in paths:
        log.info("  wrote %s", p)


def cmd_solve(args):
    _check_scenario(args.scenario)
    _prepare_out(args.out, f"{args.scenario}.json")
    _setup_jax()
    _, paths = solve_scenario(
        args.scenario, segments=args.segments, method=args.method, attitude=args.attitude,
        out=args.out, figures=not args.no_figures, chunk=args.chunk, quiet=args.quiet,
        compact=args.compact,
    )  # fmt: skip
    _wrote(paths)
    return 0


def cmd_simulate(args):
    from kdto import _io

    if not (Path(args.out) / f"{args.scenario}.json").exists():
        _check_scenario(args.scenario)  # it will be planned first
    _prepare_out(args.out, f"{args.scenario}.sim.json")
    _setup_jax()
    quiet_mjx_import()
    from kdto.detumble import sim as sim

    try:
        paths = sim.simulate_scenario(args.scenario, out=args.out, segments=args.segments)
    except _io.FileFormatError as e:
        raise CLIError(f"bad plan file: {e}") from None
    _wrote(paths)
    return 0


def cmd_scenarios(args):
    from kdto.detumble import scenarios as S

    rows = S.catalog()
    width = max(len(n) for n, _ in rows)
    for name, desc in rows:
        print(f"{name:<{width}}  {desc}")
    return 0


def cmd_demo(args):
    out = _prepare_out(args.out, "paper-4.1.json", "paper-4.1-min-force.json")
    _setup_jax()
    rows = []
    written = []
    for name in ("paper-4.1", "paper-4.1-min-force"):
        res, paths = solve_scenario(name, segments=args.segments, out=out)
        rows.append(_summary_row(res))
        written += paths
    # Redraw the comparison figures now that both plans exist.
    from kdto import _io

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
            from kdto.detumble import sim as sim

            for name in ("paper-4.1", "paper-4.1-min-force"):
                written += sim.simulate_scenario(name, out=out, segments=args.segments)
        except ImportError as e:
            log.warning("kdto: simulation skipped (%s)", e)
    print()
    print(f"kdto demo: results in {out.resolve()}")
    for p in sorted(set(map(str, written))):
        print(f"  {p}")
    return 0


class _Parser(argparse.ArgumentParser):
    """Usage errors in one line (`kdto solve: error: ...`), exit status 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = 0
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return v


def _verbosity(p, top: bool) -> None:
    # On the top level and on every command (`kdto -q solve ...`, `kdto solve ... -q`).
    kw = {} if top else {"default": argparse.SUPPRESS}
    p.add_argument("-q", "--quiet", action="store_true", help="print only warnings and errors", **kw)  # fmt: skip
    p.add_argument("-v", "--verbose", action="store_true", help="also print debug messages", **kw)  # fmt: skip


def _out(p) -> None:
    p.add_argument(
        "--out", default="results", metavar="DIR",
        help="folder for the results (created if missing; checked before any work; default: %(default)s)",
    )  # fmt: skip


def _segments(p) -> None:
    p.add_argument(
        "--segments", type=_positive_int, default=50, metavar="N",
        help="collocation segments of the first mesh (refined where a check fails; default: %(default)s)",
    )  # fmt: skip


def _parser() -> argparse.ArgumentParser:
    from kdto import __version__
    from kdto.detumble import scenarios as S

    names = ", ".join(S.names())
    ap = _Parser(prog="kdto", description=__doc__.split("\n")[0])
    ap.add_argument("-V", "--version", action="version", version=f"%(prog)s {__version__}")
    ap.add_argument(
        "--watchdog", type=float, default=float(os.environ.get("KDTO_WATCHDOG_S", 120)),
        metavar="SECONDS",
        help="exit 3 with the stacks of every thread when the process uses no CPU for this long "
        "(a wedged XLA:CPU pool; kdto/_watchdog.py); 0 = off (default: %(default)s, $KDTO_WATCHDOG_S)",
    )  # fmt: skip
    _verbosity(ap, top=True)
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    s = sub.add_parser("solve", help="plan a named scenario")
    s.add_argument("scenario", help=f"scenario name ({names}; `kdto scenarios` describes them)")
    _segments(s)
    s.add_argument(
        "--method", default="hermite_simpson", choices=["hermite_simpson", "trapezoidal"],
        help="collocation scheme (default: %(default)s)",
    )  # fmt: skip
    s.add_argument(
        "--attitude", default="euler", choices=["euler", "quaternion"],
        help="the target's attitude in the OCP state (default: %(default)s)",
    )  # fmt: skip
    _out(s)
    s.add_argument(
        "--chunk", type=_positive_int, default=64, metavar="K",
        help="members per batch chunk; finished chunks are kept in DIR/.partial and reused by a rerun (default: %(default)s)",
    )  # fmt: skip
    s.add_argument("--no-figures", action="store_true", help="write the JSON only, no PNG figures")
    s.add_argument(
        "--compact", action="store_true",
        help="write the compact JSON: the nodes and every scalar, no dense samples (several times "
        "smaller; `kdto simulate` needs the default dense file)",
    )  # fmt: skip
    _verbosity(s, top=False)
    s.set_defaults(fn=cmd_solve)
    m = sub.add_parser("simulate", help="execute a plan in MuJoCo MJX")
    m.add_argument("scenario", help="scenario name; DIR/SCENARIO.json is planned first if absent")
    _out(m)
    _segments(m)
    _verbosity(m, top=False)
    m.set_defaults(fn=cmd_simulate)
    d = sub.add_parser("demo", help="paper Section 4.1: solve, compare, simulate")
    _out(d)
    _segments(d)
    d.add_argument("--no-simulate", action="store_true", help="skip the MuJoCo MJX execution")
    _verbosity(d, top=False)
    d.set_defaults(fn=cmd_demo)
    c = sub.add_parser("scenarios", help="list the scenario names with a one-line description")
    _verbosity(c, top=False)
    c.set_defaults(fn=cmd_scenarios)
    return ap


class _Console(logging.Handler):
    """The CLI's messages: INFO and DEBUG to stdout, warnings and errors to stderr (the streams
    of the moment, so that redirections and test captures see them)."""

    def emit(self, record):
        try:
            stream = sys.stderr if record.levelno >= logging.WARNING else sys.stdout
            stream.write(self.format(record) + "\n")
            stream.flush()
        except Exception:
            self.handleError(record)


def _setup_logging(args) -> None:
    for h in [h for h in log.handlers if isinstance(h, _Console)]:
        log.removeHandler(h)
    h = _Console()
    h.setFormatter(logging.Formatter("%(message)s"))
    log.addHandler(h)
    log.propagate = False
    log.setLevel(logging.WARNING if args.quiet else logging.DEBUG if args.verbose else logging.INFO)


def main(argv=None) -> int:
    ap = _parser()
    args = ap.parse_args(argv)
    if args.quiet and args.verbose:
        ap.error("--quiet and --verbose exclude each other")
    _setup_logging(args)
    from kdto._watchdog import Watchdog

    dog = Watchdog(args.watchdog) if args.watchdog > 0 else contextlib.nullcontext()
    try:
        with dog:
            return args.fn(args)
    except CLIError as e:
        print(f"kdto: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("kdto: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
