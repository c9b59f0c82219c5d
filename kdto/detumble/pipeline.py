"""The application's pipeline: a named scenario -> plans -> files.

- `solve_scenario`: plan a named scenario (`kdto.detumble.scenarios`) with `kdto.detumble.plan`
  (a batch in chunks that a rerun reuses, `kdto.batching.store`), write `OUT/NAME.json` (the
  plan JSON, `kdto.detumble.plan.plan_json`; or its compact form) and the paper's figures;
- `replays`: `paper-table4`'s nominal plan replayed on the heavier targets (Fig. 9);
- `write_figures`: the figures of one scenario's result (`kdto.detumble.plotting`);
- `demo`: both Section 4.1 plans and their comparison (`kdto demo`; `demo_table` formats it).

`kdto.detumble.cli` parses the command line and calls these; `kdto.detumble.sim` plans a
missing scenario through `solve_scenario` before it simulates it.  Progress goes to the `kdto`
logger.
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

__all__ = [
    "DEMO_SCENARIOS",
    "solve_scenario",
    "compact_result",
    "replays",
    "write_figures",
    "demo",
    "demo_table",
    "summary_row",
]

log = logging.getLogger("kdto")

# `kdto demo`: the paper's Section 4.1, minimum base disturbance vs minimum arm force.
DEMO_SCENARIOS = ("paper-4.1", "paper-4.1-min-force")


def _progress(desc, total, *, quiet=False):
    """The CLI's bar over a scenario's cases (tqdm, on stderr; none when `quiet` or for a single
    case): members planned, reused chunks included."""
    from tqdm import tqdm

    return tqdm(
        total=total, desc=desc, unit="case", file=sys.stderr, disable=quiet or total <= 1,
        dynamic_ncols=True,
    )  # fmt: skip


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
    batch="vmap",
    stream_slots=None,
):
    """Plan a named scenario and write OUT/NAME.json and figures; returns (result dict, paths).

    `batch`, `stream_slots`: how a batched scenario's chunks are solved (`plan_batch`'s).

    `compact`: write the compact form (`kdto.detumble.plan.plan_json(..., dense=False)`: the
    nodes, no dense samples); the figures and the returned dict still come from the dense
    result."""
    import jax

    from kdto import beat, provenance
    from kdto import io as _io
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
        if batch != "vmap" or stream_slots is not None:
            say(f"  (one case: batch={batch!r} and stream_slots={stream_slots!r} do not apply)")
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
        bar = _progress(f"  {name}", sc.size, quiet=quiet)

        def work(a, b):
            sub = jax.tree_util.tree_map(lambda x: x[a:b], sc.params)
            got = P.plan_batch(
                sub, sc.config, labels=sc.labels[a:b], num_segments=segments, method=method,
                progress=lambda i, n, pl: bar.update(a + i - bar.n), batch=batch,
                stream_slots=stream_slots,
            )  # fmt: skip
            pls.extend(got)
            return [P.plan_json(pl, name, method) for pl in got]

        meta = {
            "scenario": name,
            "segments": segments,
            "method": method,
            "attitude": attitude,
            "n": sc.size,
        }
        ranges = _resume.chunk_ranges(sc.size, chunk)
        with bar:
            cases, counts = _resume.run_chunked(
                work, sc.size, chunk, out / ".partial" / f"{name}-{method}-{segments}-{attitude}",
                meta, ranges=ranges,
                progress=lambda k, n: bar.update(ranges[k - 1][1] - bar.n),  # reused chunks too
            )  # fmt: skip
        result = {
            "schema_version": P.PLAN_SCHEMA_VERSION,
            "provenance": provenance(),
            "scenario": name,
            "description": sc.description,
            "cases": cases,
            "chunks": counts,
        }
        # `pls` is empty when every chunk came from an earlier run's `.partial`.
        if sc.extra.get("replay_nominal") and pls:
            result["replay_nominal"] = replays(pls, sc)
    elapsed = time.perf_counter() - t0
    result["wall_time_s"] = elapsed
    target = out / f"{name}.json"
    beat(f"writing {target}")
    say(f"  writing {target}" + (" (compact: nodes only)" if compact else ""))
    t1 = time.perf_counter()
    path = _io.write_json(target, compact_result(result) if compact else result)
    say(f"  {path.stat().st_size / 1e6:.2f} MB in {time.perf_counter() - t1:.1f} s")
    paths = [path]
    if figures:
        beat("drawing the figures")
        say("  drawing the figures")
        try:
            paths += write_figures(name, result, out)
        except Exception as e:  # a figure must never lose the JSON
            log.warning("kdto: figures for %s failed: %s", name, e)
    for c in cases:
        say(
            f"  {c.get('label', name)}: {c['status']}, T* = {c['T_s']:.4f} s, J*(grid) = {c['cost_grid']:.6f}, "
            f"J*(continuous) = {c['cost_continuous']:.6f}, M_d = {c['M_d']:.4f}"
        )
    say(f"kdto: {name} done in {elapsed:.1f} s")
    return result, paths


def compact_result(result: dict) -> dict:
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


def replays(pls, sc) -> list[dict]:
    """The first (nominal) plan of `pls` replayed on every case's target of the scenario `sc`
    (`kdto.detumble.plan.replay`, the paper's Fig. 9): per case its label, the base-disturbance
    wrench over time and its integrals and peak, as plain data."""
    import numpy as np

    from kdto import io as _io
    from kdto.detumble import plan as P

    out = []
    nominal = pls[0]
    for i in range(sc.size):
        r = P.replay(nominal, sc.case(i).robot)
        t = np.asarray(r["t_s"])
        F = np.asarray(r["disturbance_wrench"])
        out.append(
            {
                "label": sc.labels[i],
                "t_s": t,
                "disturbance_wrench": F,
                "int_force_sq": float(np.trapezoid(np.sum(F[:, :3] ** 2, 1), t)),
                "int_torque_sq": float(np.trapezoid(np.sum(F[:, 3:] ** 2, 1), t)),
                "max_force_N": float(np.max(np.linalg.norm(F[:, :3], axis=1))),
            }
        )
    return _io.to_jsonable(out)


def write_figures(name, result, out) -> list[Path]:
    """The paper's figures for the result of scenario `name` (`solve_scenario`'s dict), in
    `out/figures/`; the Section 4.1 comparisons also read the other 4.1 plan from `out` when it
    is there.  Returns the written paths."""
    from kdto import io as _io
    from kdto.detumble import plotting

    out = Path(out)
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


# -- kdto demo ------------------------------------------------------------------------------------

_TABLE_HEAD = (
    "scenario",
    "status",
    "T* [s]",
    "J* grid",
    "J* cont.",
    "int|tau_dis|",
    "int|tau_dis|^2",
    "M_d pred.",
    "att. dist. [rad]",
)


def summary_row(d: dict) -> list[str]:
    """One row of `demo_table` from a single-case plan result."""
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


def demo_table(rows) -> str:
    """`summary_row`s as a Markdown table."""
    lines = [" | ".join(_TABLE_HEAD), " | ".join("---" for _ in _TABLE_HEAD)]
    for r in rows:
        lines.append(" | ".join(str(x) for x in r))
    return "\n".join(lines)


def demo(out, segments: int = 50) -> tuple[list[list[str]], list[Path]]:
    """Plan both `DEMO_SCENARIOS` into `out` and redraw their comparison figures; returns
    (`summary_row` of each, the written paths)."""
    from kdto import io as _io

    out = Path(out)
    rows, written = [], []
    for name in DEMO_SCENARIOS:
        res, paths = solve_scenario(name, segments=segments, out=out)
        rows.append(summary_row(res))
        written += paths
    # The first plan's comparison figures were drawn before the second existed: redraw them.
    written += write_figures(
        DEMO_SCENARIOS[0], _io.read_json(out / f"{DEMO_SCENARIOS[0]}.json"), out
    )
    return rows, written
