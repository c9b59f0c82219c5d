"""The `kdto` command line: `kdto solve SCENARIO`, `kdto simulate SCENARIO`, `kdto demo`.

`kdto solve SCENARIO [--segments N] [--method M] [--attitude A] [--out DIR]` writes
`DIR/SCENARIO.json` (for a batch scenario a list `cases`) and PNG figures mirroring the paper's.
`kdto simulate SCENARIO [--out DIR]` executes the plan in MuJoCo MJX (solving it first if
`DIR/SCENARIO.json` is absent) and writes `DIR/SCENARIO.sim.json` and figures.  `kdto demo`
runs both for `paper-4.1` and `paper-4.1-min-force` and prints a comparison table.
`kdto robust SCENARIO --samples K --uncertainty U [--eval-samples N] [--out DIR]` plans the
nominal, the conservative (largest mass and inertia) and the robust plan (K sampled targets,
`kdto.detumble.robust`), executes all three in MJX on N fresh sampled targets and writes
`DIR/SCENARIO.robust.json` (median / p95 / max of residual velocities, base attitude
disturbance, peak joint torque) and `DIR/figures/SCENARIO_robust.png` (histograms); with
`--replan DT` it executes the nominal plan open loop and re-solved every DT s from the state
measured in MJX instead, on N (default 3) true targets, `DIR/SCENARIO.replan.json`.
`kdto warmup SCENARIO... [--segments N...] [--simulate]` runs each scenario once into a
temporary folder so its compiles land in the persistent cache (a later run of the same shapes
reads them); `kdto scenarios` lists the scenario names with a line each; `kdto --version` prints the version;
`-q/--quiet` keeps only warnings and errors, `-v/--verbose` adds debug messages (all through
the `kdto` logger).

Before any work the scenario name and `--out` are checked (a folder, created if missing, and
writable; no symlink or folder where a result goes), and stale temp files of killed runs are
removed from `--out`: a bad value ends at once with one line `kdto: error: ...` and exit
status 2, not after the solve.

JAX runs in float64 and uses a persistent compilation cache (`$KDTO_CACHE_DIR`, default
`~/.cache/kdto/jax`), so a second run pays far less compile time.

This module parses the command line, checks the arguments and turns bad ones into one-line
errors; the work is `kdto.detumble.pipeline`'s (planning, figures, JSON) and
`kdto.detumble.sim`'s (the MJX execution).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import sys
from pathlib import Path

from kdto.batching.batch import BATCH_MODES
from kdto.detumble import pipeline, quiet_mjx_import

# Re-exported, and called through this module's name so that tests can stand in for it.
from kdto.detumble.pipeline import solve_scenario

__all__ = ["main", "solve_scenario"]

log = logging.getLogger("kdto")


class CLIError(Exception):
    """A bad argument or file found before (or instead of) the work: one line, exit status 2."""


def _setup_jax():
    from kdto.config import setup

    return setup()


def _check_scenario(name: str) -> None:
    from kdto.detumble import scenarios as S

    try:
        S.parse(name)
    except ValueError as e:
        raise CLIError(str(e)) from None


def _prepare_out(out, *files) -> Path:
    """`--out` usable (see the module docstring) and every result name in it writable; stale
    temp files of killed runs removed."""
    from kdto import io as _io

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
        compact=args.compact, batch=args.batch, stream_slots=args.stream_slots,
    )  # fmt: skip
    _wrote(paths)
    return 0


def cmd_simulate(args):
    from kdto import io as _io

    if not (Path(args.out) / f"{args.scenario}.json").exists():
        _check_scenario(args.scenario)  # it will be planned first
    _prepare_out(args.out, f"{args.scenario}.sim.json")
    _setup_jax()
    quiet_mjx_import()
    from kdto.detumble import sim as sim

    try:
        paths = sim.simulate_scenario(
            args.scenario, out=args.out, segments=args.segments, progress=not args.quiet
        )
    except _io.FileFormatError as e:
        raise CLIError(f"bad plan file: {e}") from None
    _wrote(paths)
    return 0


def _check_robust(args) -> None:
    """The robust study's numbers, checked before any work (one-line errors)."""
    from kdto.detumble import scenarios as S

    _check_scenario(args.scenario)
    if S.parse(args.scenario)[0] not in ("paper-4.1", "paper-4.1-min-force"):
        raise CLIError(
            f"robust: scenario '{args.scenario}' is a batch; pick a single-case scenario "
            "(paper-4.1, paper-4.1-min-force)"
        )
    if not 0 <= args.uncertainty < 1:
        raise CLIError(f"--uncertainty must be in [0, 1); got {args.uncertainty}")
    if args.segments < 2:
        raise CLIError(f"--segments must be >= 2; got {args.segments}")
    for flag, v in (("--seed", args.seed), ("--eval-seed", args.eval_seed)):
        if v < 0:
            raise CLIError(f"{flag} must be >= 0; got {v}")
    if args.replan is not None and not (0 < args.replan <= 60):
        raise CLIError(f"--replan must be a replan interval in (0, 60] s; got {args.replan}")


def cmd_replan(args):
    """`kdto robust SCENARIO --replan DT`: open loop vs replanned execution of the nominal plan
    on `--eval-samples` true targets (default 3), `DIR/SCENARIO.replan.json`."""
    name = args.scenario
    out = _prepare_out(args.out, f"{name}.replan.json")
    _setup_jax()
    quiet_mjx_import()
    from kdto import io as _io
    from kdto.detumble.robust import replan as RP

    doc = RP.compare(
        name, uncertainty=args.uncertainty, targets=args.eval_samples or 3,
        seed=args.eval_seed, dt_replan=args.replan, segments=args.segments,
    )  # fmt: skip
    for c in ("tracking", "feedforward"):
        o, r = doc[c]["open_loop"], doc[c]["replanned"]
        log.info(
            "  %-11s residual angular velocity max: open loop %.2e, replanned %.2e rad/s; warm "
            "solve median %.2f s", c, o["residual_angular_velocity"]["max"],
            r["residual_angular_velocity"]["max"], r["warm_solve_time_s"]["median"] or 0.0,
        )  # fmt: skip
    _wrote([_io.write_json(out / f"{name}.replan.json", _io.to_jsonable(doc))])
    return 0


def cmd_robust(args):
    _check_robust(args)
    if args.replan is not None:
        return cmd_replan(args)
    name = args.scenario
    out = _prepare_out(args.out, f"{name}.robust.json", f"figures/{name}_robust.png")
    _setup_jax()
    quiet_mjx_import()
    from kdto.detumble.robust import study as St

    doc, extra = St.study(
        name, samples=args.samples, uncertainty=args.uncertainty,
        eval_samples=args.eval_samples or 256, segments=args.segments, seed=args.seed,
        eval_seed=args.eval_seed, n_records=args.n_records, chunk=args.chunk,
    )  # fmt: skip
    paths = [St.write(doc, out / f"{name}.robust.json")]
    try:
        title = f"{name}: {args.eval_samples} targets, {args.uncertainty:.0%}, K = {args.samples}"
        fig = out / "figures" / f"{name}_robust.png"
        paths.append(St.figure(extra["metrics"], fig, title, series=extra["series"]))
    except Exception as e:  # a figure must never lose the JSON
        log.warning("kdto: robust figure failed: %s", e)
    for k in St.PLANS:
        w = doc[k]["residual_angular_velocity"]
        log.info(
            "  %-12s T %.3f s, nominal cost %.4f, residual angular velocity median %.2e p95 "
            "%.2e max %.2e rad/s", k, doc[k]["T_s"], doc[k]["nominal_cost"], w["median"],
            w["p95"], w["max"],
        )  # fmt: skip
    _wrote(paths)
    return 0


def cmd_warmup(args):
    """Run each named scenario once per segment count into a temporary folder (plan, checks,
    JSON; with `--simulate` the MJX execution too), so that every compile of those shapes lands
    in the persistent compilation cache and a later `kdto solve` / `kdto simulate` reads it."""
    import tempfile
    import time

    for name in args.scenarios:
        _check_scenario(name)
    cache = _setup_jax()
    if cache is None:
        raise CLIError("warmup: the persistent compilation cache could not be created")
    say = (lambda *a: None) if args.quiet else log.info
    for name in args.scenarios:
        for n in args.segments:
            t0 = time.perf_counter()
            with tempfile.TemporaryDirectory(prefix="kdto-warmup-") as tmp:
                solve_scenario(name, segments=n, out=tmp, figures=False, quiet=args.quiet)
                if args.simulate:
                    quiet_mjx_import()
                    from kdto.detumble import sim as sim

                    sim.simulate_scenario(
                        name, out=tmp, segments=n, render=False, progress=not args.quiet
                    )
            say(f"kdto warmup: {name}, {n} segments in {time.perf_counter() - t0:.1f} s")
    print(f"kdto warmup: compiled code cached in {cache}")
    return 0


def cmd_scenarios(args):
    from kdto.detumble import scenarios as S

    rows = S.catalog()
    width = max(len(n) for n, _ in rows)
    for name, desc in rows:
        print(f"{name:<{width}}  {desc}")
    return 0


def cmd_demo(args):
    out = _prepare_out(args.out, *(f"{n}.json" for n in pipeline.DEMO_SCENARIOS))
    _setup_jax()
    rows, written = pipeline.demo(out, segments=args.segments)
    print()
    print("Section 4.1: minimum base disturbance (paper-4.1) vs minimum arm force (ref. [21])")
    print(pipeline.demo_table(rows))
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

            for name in pipeline.DEMO_SCENARIOS:
                written += sim.simulate_scenario(
                    name, out=out, segments=args.segments, progress=not args.quiet
                )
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
    s.add_argument(
        "--batch", default="vmap", choices=list(BATCH_MODES),
        help="how a chunk is solved: one vmapped batch, one member after another (map; the "
        "fastest on a CPU) or a batch whose last running members go on as a smaller one "
        "(compact; on a GPU) (default: %(default)s)",
    )  # fmt: skip
    s.add_argument(
        "--stream-slots", type=_positive_int, default=None, metavar="S",
        help="solve each chunk as a stream of S slots, refilled as members finish (the fastest "
        "through thousands of problems on a GPU, with --chunk 4096 --stream-slots 1024); "
        "overrides --batch",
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
    r = sub.add_parser(
        "robust", help="nominal vs conservative vs robust plans on uncertain targets, in MJX"
    )
    r.add_argument("scenario", help="a single-case scenario (paper-4.1, paper-4.1-min-force)")
    r.add_argument(
        "--samples", type=_positive_int, default=16, metavar="K",
        help="sampled target models the robust plan is optimized against (default: %(default)s)",
    )  # fmt: skip
    r.add_argument(
        "--uncertainty", type=float, default=0.2, metavar="U",
        help="relative mass / inertia uncertainty, in [0, 1); axes U/2 rad, centre of mass "
        "U/10 m (default: %(default)s)",
    )  # fmt: skip
    r.add_argument(
        "--eval-samples", type=_positive_int, default=None, metavar="N",
        help="fresh true targets each plan is executed on in MJX (default: 256; 3 with --replan)",
    )  # fmt: skip
    r.add_argument(
        "--replan", type=float, default=None, metavar="DT",
        help="instead: the nominal plan open loop vs re-solved every DT s from the state "
        "measured in MJX, DIR/SCENARIO.replan.json (kdto.detumble.robust.replan)",
    )  # fmt: skip
    r.add_argument("--seed", type=int, default=0, help="seed of the plan's K samples (default: 0)")
    r.add_argument("--eval-seed", type=int, default=1, help="seed of the true targets (default: 1)")
    r.add_argument(
        "--n-records", type=_positive_int, default=50, metavar="R",
        help="MJX records per case (default: %(default)s)",
    )  # fmt: skip
    r.add_argument(
        "--chunk", type=_positive_int, default=64, metavar="B",
        help="cases per vmapped MJX rollout (default: %(default)s)",
    )  # fmt: skip
    _out(r)
    _segments(r)
    _verbosity(r, top=False)
    r.set_defaults(fn=cmd_robust)
    w = sub.add_parser(
        "warmup", help="compile the named scenarios' shapes into the persistent cache, ahead of use"
    )
    w.add_argument("scenarios", nargs="+", metavar="SCENARIO", help=f"scenario names ({names})")
    w.add_argument(
        "--segments", type=_positive_int, nargs="+", default=[50], metavar="N",
        help="segment counts to compile for (default: 50)",
    )  # fmt: skip
    w.add_argument(
        "--simulate", action="store_true", help="also compile the MJX execution (`kdto simulate`)"
    )
    _verbosity(w, top=False)
    w.set_defaults(fn=cmd_warmup)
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
    from kdto import Watchdog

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
