"""Nominal vs conservative vs robust plans on fresh uncertain targets: the study behind
`kdto robust` and `benchmarks/robust.py`.

`study` plans three trajectories for one scenario and executes each on the same
`eval_samples` true targets, drawn with another seed than the robust plan's K samples (the
plans have not seen them; `include_nominal=False`):

- **nominal**: `kdto.detumble.plan.plan` for the nominal target (the paper's plan);
- **conservative**: the same for the largest mass and inertia (`conservative_target`, the
  paper's Sec. 4.1 suggestion after Table 4 / Fig. 9);
- **robust**: `plan_robust` for K samples (the nominal first), warm-started from the nominal.

`write` stores the JSON document (`kdto.io.write_json`, atomic) and `figure` the residual
velocity histograms and base-attitude distributions (atomic, through `kdto.detumble.plotting`).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import equinox as eqx
import numpy as np

from kdto import io as _io
from kdto.detumble import plan as pl
from kdto.detumble import scenarios
from kdto.detumble.robust import evaluate as ev
from kdto.detumble.robust.problem import RobustParams, plan_robust, sample_costs
from kdto.detumble.robust.samples import (
    Uncertainty,
    conservative_target,
    nominal_samples,
    sample_targets,
)

__all__ = ["PLANS", "study", "write", "figure"]

log = logging.getLogger(__name__)

PLANS = ("nominal", "conservative", "robust")


def _nominal_cost(config, params, sol, nominal_target) -> float:
    """The plan's eq.-31 cost (regularization included) when it moves the nominal target."""
    return float(
        sample_costs(config, RobustParams(params, nominal_samples(nominal_target)), sol)[0]
    )


def study(
    name: str = "paper-4.1",
    *,
    samples: int = 16,
    uncertainty: float | Uncertainty = 0.2,
    eval_samples: int = 256,
    segments: int = 25,
    seed: int = 0,
    eval_seed: int = 1,
    n_records: int = 50,
    timestep: float = 0.0025,
    chunk: int = 64,
    simulator=None,
    refine: bool = True,
) -> tuple[dict, dict]:
    """Plan (nominal, conservative, robust) and evaluate them in MJX (module docstring).
    `refine=False` keeps the nominal and conservative plans on `segments` even when a check
    fails (toy sizes: each refinement compiles the solver again; failed checks are reported in
    `checks_failed`).

    **Returns:** `(doc, extra)`: `doc` the JSON-ready summary (`uncertainty`,
    `samples_evaluated`, one object per plan with `residual_angular_velocity`,
    `residual_linear_velocity`, `base_attitude_disturbance`, `peak_joint_torque` as
    {median, p95, max}, `nominal_cost`, `T_s`, ...; `goal`; `meta`), `extra` the raw
    per-case metrics and the plans."""
    for field, v, lo in (("samples", samples, 1), ("eval_samples", eval_samples, 1),
                         ("segments", segments, 2), ("seed", seed, 0), ("eval_seed", eval_seed, 0),
                         ("n_records", n_records, 1), ("chunk", chunk, 1)):  # fmt: skip
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"robust study: '{field}' must be an integer >= {lo}; got {v!r}")
    if not (isinstance(timestep, (int, float)) and 0 < timestep <= 0.01):
        raise ValueError(f"robust study: 'timestep' must be in (0, 0.01] s; got {timestep!r}")
    level = uncertainty if isinstance(uncertainty, (int, float)) else None
    u = uncertainty if isinstance(uncertainty, Uncertainty) else Uncertainty.level(uncertainty)
    sc = scenarios.get(name)
    if sc.batched:
        raise ValueError(
            f"robust study: scenario '{name}' is a batch of {sc.size} cases; pick a single-case "
            "scenario (paper-4.1, paper-4.1-min-force)"
        )
    p, config = sc.params, sc.config
    target = p.robot.target
    t_all = time.perf_counter()
    log.info("planning the nominal target (%d segments)", segments)
    kw = dict(num_segments=segments, measure_compile=False, refine=refine)
    nom = pl.plan(p, config, label="nominal", **kw)
    ct = conservative_target(target, u)
    p_c = eqx.tree_at(lambda q: q.robot, p, p.robot.with_target(ct.mass, ct.inertia))
    log.info("planning the conservative target (%.1f kg)", float(ct.mass))
    con = pl.plan(p_c, config, label="conservative", **kw)
    S = sample_targets(target, samples, u, seed)
    log.info("planning against %d sampled targets", samples)
    rob = plan_robust(p, S, config, num_segments=segments, guess=nom.solution)
    plans = {"nominal": nom, "conservative": con, "robust": rob.plan}
    records = {"nominal": pl.record(nom, name), "conservative": pl.record(con, name),
               "robust": rob.record(name)}  # fmt: skip
    truths = sample_targets(target, eval_samples, u, eval_seed, include_nominal=False)
    log.info("executing 3 plans x %d true targets in MJX", eval_samples)
    res = ev.evaluate(records, truths, simulator=simulator, n_records=n_records,
                      timestep=timestep, chunk=chunk)  # fmt: skip
    doc = {"uncertainty": level if level is not None else u.as_dict(),
           "samples_evaluated": int(eval_samples)}  # fmt: skip
    for k in PLANS:
        sol = plans[k].solution
        entry = {m: ev.summarize(res["plans"][k][m]) for m in ev.METRICS}
        entry["nominal_cost"] = _nominal_cost(config, plans[k].params, sol, target)
        entry["T_s"] = float(sol.T)
        entry["status"] = plans[k].checks.status
        entry["checks_failed"] = plans[k].checks.failed
        entry["solve_time_s"] = float(plans[k].solve_time_s)
        entry["steps_per_case"] = int(res["steps"][k])
        doc[k] = entry
    doc["robust"]["planning_samples"] = int(samples)
    doc["robust"]["expected_cost"] = rob.expected_cost
    doc["robust"]["sample_costs"] = {"min": float(rob.sample_costs.min()),
                                     "max": float(rob.sample_costs.max())}  # fmt: skip
    p95 = {k: doc[k]["residual_angular_velocity"]["p95"] for k in PLANS}
    ratio = p95["nominal"] / max(p95["robust"], 1e-300)
    doc["goal"] = {
        "p95_residual_angular_velocity_nominal_over_robust": ratio,
        "p95_residual_angular_velocity_conservative_over_robust": p95["conservative"]
        / max(p95["robust"], 1e-300),
        "nominal_cost_increase_relative": doc["robust"]["nominal_cost"]
        / doc["nominal"]["nominal_cost"]
        - 1,
        "met": bool(ratio >= 2.0 and p95["robust"] < p95["conservative"]),
    }
    doc["meta"] = {
        "scenario": name, "distribution": u.as_dict(), "planning_seed": seed,
        "evaluation_seed": eval_seed, "segments": segments, "n_records": n_records,
        "timestep_bound_s": timestep, "mjx_wall_time_s": res["wall_time_s"],
        "total_wall_time_s": time.perf_counter() - t_all,
        "controller": "kdto.detumble.sim Gains() (5 Hz, zeta 1); feedforward from each plan's "
        "model (robust: the sample-mean wrench), feedback inertia from the simulated target",
    }  # fmt: skip
    extra = {"metrics": res["plans"], "series": res["series"], "plans": plans, "robust": rob}
    return doc, {**extra, "records": records}


def write(doc: dict, path) -> Path:
    return _io.write_json(path, _io.to_jsonable(doc))


def figure(metrics: dict, path, title: str = "", series: dict | None = None) -> Path:
    """Histograms of residual angular and linear velocity and of the base attitude
    disturbance, one colour per plan; with `series` (`evaluate`'s) a fourth panel, the base
    attitude envelopes: the rotation angle of the base over time, median and 5-95 % band over
    the true targets, per plan."""
    from kdto.detumble.plotting import _plt, _save

    plt = _plt()
    keys = (("residual_angular_velocity", "residual target angular velocity [rad/s]"),
            ("residual_linear_velocity", "residual target linear velocity [m/s]"),
            ("base_attitude_disturbance", "base attitude disturbance |psi_b(T)| [rad]"))  # fmt: skip
    panels = 3 + (series is not None)
    fig, axes = plt.subplots(1, panels, figsize=(4.7 * panels, 3.8))
    for ax, (k, label) in zip(axes, keys, strict=False):
        allv = np.concatenate([np.asarray(metrics[p][k]) for p in metrics])
        bins = np.linspace(0.0, float(allv.max()) * 1.02 + 1e-12, 30)
        for pname in metrics:
            v = np.asarray(metrics[pname][k])
            ax.hist(v, bins=bins, alpha=0.45, label=f"{pname} (p95 {np.percentile(v, 95):.2e})")
        ax.set_xlabel(label)
        ax.set_ylabel("true targets")
        ax.legend(fontsize=7)
    if series is not None:
        ax = axes[3]
        for pname, sr in series.items():
            t, a = np.asarray(sr["t_s"]), np.asarray(sr["base_rotation_angle_rad"])
            lo, med, hi = np.percentile(a, [5, 50, 95], axis=0)
            (line,) = ax.plot(t, med, label=f"{pname} (median)")
            ax.fill_between(t, lo, hi, color=line.get_color(), alpha=0.25, lw=0)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("base rotation angle [rad]")
        ax.set_title("base attitude envelopes (5-95 %)", fontsize=9)
        ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    return _save(fig, path)
