"""Plan a detumbling manoeuvre end to end: solve, analyze, check, recover, export.

`plan` solves the `kdto.detumble.problem` OCP, computes what the plan implies (`kdto.detumble.analysis`) and
checks it in continuous time:

- the solver converged (status, scaled defects);
- grid and continuous costs agree within `gap_tol` (1 %): a coarse grid optimum that exploits
  the quadrature shows up here;
- for $w_3 = 0$ the continuous cost is not below the bound $2\\sqrt{w_1 w_2 w_t}|\\Delta L|$;
- the target re-simulated under the interpolated controls ends within `resim_tol` of $s_{fin}$;
- the closure residual of the integrated joint angles is small;
- how close $|\\beta|$ comes to $\\pi/2$ (min cos beta; a plan resting on the beta bound is
  flagged).

A plan that fails a check is re-solved on a mesh with twice the segments, warm-started from the
last solution when that converged (else from the default guess), up to `max_refinements` times
(the recovery that removed the spurious optimum seen with IPOPT on `paper-fig10` at 50
segments).  Two retries on the way: a first solve that did not converge is retried once from a
converged solve on half the mesh, when there is one; and a refined solve that, warm-started
from a converged plan that failed its checks, does not converge is repeated on the same mesh
from the default guess.  A solve that stops at the iteration limit
close to feasibility (defects below 1e-3) is first restarted once from its own iterate on the
same mesh (a fresh barrier sequence; on the fastest `paper-fig10` case this converged, to a
shorter T*, where the first run wandered).  `plan_batch` solves a batch in one `vmap` and
recovers failing members one by one.

`record` hands a plan to the simulator (`kdto.detumble.record.PlanRecord`); `plan_json` is the
plan as plain data for disk: the record's keys (`kdto.detumble.record.to_json`, read back by
`kdto.detumble.record.load_plan`) and the planner's report.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from kdto import (
    RESULTS,
    InteriorPoint,
    Solution,
    beat,
    compile_ahead,
    solution_shape,
    solve,
    solve_batch,
    solve_stream,
)
from kdto import config as kdto_config
from kdto.batching.batch import check_batch_mode
from kdto.detumble import analysis as an
from kdto.detumble import problem as dt
from kdto.detumble import record as _record
from kdto.detumble.record import PLAN_SCHEMA_VERSION, PlanRecord
from kdto.detumble.validation import validate_params

__all__ = [
    "Checks",
    "Plan",
    "plan",
    "plan_batch",
    "plan_json",
    "record",
    "compact",
    "make_checks",
    "costs_under",
    "DEFAULT_SOLVER",
    "replay",
    "validate_params",
    "PLAN_SCHEMA_VERSION",
]

log = logging.getLogger(__name__)  # "kdto.detumble.plan": the CLI shows the "kdto" logger's INFO

# The primal-dual interior point: it converges on detumbling problems where the augmented
# Lagrangian stalls (benchmarks/RESULTS.md, "Solver").
DEFAULT_SOLVER = InteriorPoint()


@dataclass
class Checks:
    converged: bool
    status: str
    max_defect: float
    cost_grid: float
    cost_continuous: float
    gap: float
    gap_ok: bool
    lower_bound: float
    bound_ok: bool
    resim_error: float
    resim_ok: bool
    closure_m: float
    closure_ok: bool
    min_cos_beta: float
    beta_at_bound: bool

    @property
    def ok(self) -> bool:
        return (
            self.converged and self.gap_ok and self.bound_ok and self.resim_ok and self.closure_ok
        )

    @property
    def failed(self) -> list[str]:
        names = ("converged", "gap_ok", "bound_ok", "resim_ok", "closure_ok")
        return [n for n in names if not getattr(self, n)]


@dataclass
class Plan:
    """One planned case: parameters, solution, analysis, checks and the refinement history."""

    label: str
    params: dt.DetumbleParams
    config: dt.DetumbleConfig
    solution: Solution
    analysis: an.PlanAnalysis
    checks: Checks
    history: list = field(default_factory=list)
    solve_time_s: float = math.nan
    compile_time_s: float = math.nan


def _costs(A: an.PlanAnalysis, sol: Solution, p: dt.DetumbleParams):
    """(grid terms, continuous terms, eq-31 cost grid, eq-31 cost continuous); the
    regularization term is reported but is not part of the paper's objective."""
    tg = {k: float(v) for k, v in A.terms_grid.items()}
    tc = {k: float(v) for k, v in A.continuous.integrals.items()}
    tc["time"] = float(p.w1 * sol.T)
    paper = ("time", "disturbance", "singularity", "force")
    return tg, tc, sum(tg[k] for k in paper), sum(tc[k] for k in paper)


def costs_under(pl: Plan, params: dt.DetumbleParams, per_segment: int = 20) -> dict:
    """Eq. 31 for `pl`'s trajectory under the weights of `params` (the same problem with, e.g.,
    another w3): {"grid": terms, "continuous": terms, "cost_grid", "cost_continuous"}, the
    costs summing the paper's terms (regularization left out).  Comparing two plans in each
    other's objective tells whether either stopped in an optimum worse than the other's
    trajectory (Sec. 4.2: `tests/test_plan.py`)."""
    ocp = dt.detumble_ocp(pl.config)
    A = an.analyze_jit(pl.config, ocp, params, pl.solution, per_segment)
    tg, tc, jg, jc = _costs(A, pl.solution, params)
    return {"grid": tg, "continuous": tc, "cost_grid": jg, "cost_continuous": jc}


def make_checks(
    p, sol, A, gap_tol=0.01, resim_tol=1e-3, closure_tol=1e-6, *, config=None
) -> Checks:
    """The checks of the module docstring for one solved case; `config`: the
    `DetumbleConfig` it was solved with (default: `DetumbleConfig()`, the paper's Euler state
    without joints; a state of another width raises a `ValueError`)."""
    config = config or dt.DetumbleConfig()
    if sol.x.shape[-1] != config.num_states:
        raise ValueError(
            f"make_checks: the solution has {sol.x.shape[-1]} states, {config} has "
            f"{config.num_states}; pass the config it was solved with"
        )
    _, _, cg, cc = _costs(A, sol, p)
    gap = abs(cg - cc) / max(abs(cc), 1e-12)
    lb = float(A.lower_bound)
    # The re-simulated target against s_fin, in the OCP's own state form: the target's part of
    # the state, which comes first (the joint angles, when collocated, follow it).
    nt = config.num_target_states
    resim = np.asarray(A.continuous.x_final)[:nt]
    xT = np.asarray(sol.x[-1])[:nt]
    resim_err = float(np.max(np.abs(resim - xT))) if bool(A.continuous.success) else math.inf
    cosb = float(np.min(np.asarray(A.cos_beta)))
    beta_bound = math.pi / 2 - float(p.beta_margin)
    return Checks(
        converged=bool(sol.converged),
        status=RESULTS(int(sol.status)).name,
        max_defect=float(sol.max_defect),
        cost_grid=cg,
        cost_continuous=cc,
        gap=gap,
        gap_ok=gap <= gap_tol,
        lower_bound=lb,
        bound_ok=(not math.isfinite(lb)) or cc >= lb * (1 - 1e-6),
        resim_error=resim_err,
        resim_ok=resim_err <= resim_tol,
        closure_m=float(np.max(np.asarray(A.closure_position))),
        closure_ok=float(np.max(np.asarray(A.closure_position))) <= closure_tol,
        min_cos_beta=cosb,
        beta_at_bound=cosb <= math.cos(beta_bound) + 1e-4,
    )


def _restartable(sol) -> bool:
    stopped = int(sol.status) in (RESULTS.max_iterations, RESULTS.stalled)
    return stopped and float(sol.max_defect) < 1e-3


def _entry(n, status, sol, elapsed) -> dict:
    return {"segments": n, "status": status, "T_s": float(sol.T), "solve_time_s": elapsed}


def _solve_one(ocp, p, n, method, solver, guess):
    t0 = time.perf_counter()
    sol = solve(ocp, p, num_segments=n, method=method, guess=guess, solver=solver)
    jax.block_until_ready(sol)
    return sol, time.perf_counter() - t0


def _outcome(sol) -> str:
    """'converged in 37 iterations' (robust to stand-in solutions without every field)."""
    try:
        what = RESULTS.describe(sol.status)
    except Exception:
        what = str(getattr(sol, "status", "?"))
    it = getattr(sol, "iterations", None)
    try:
        return f"{what} in {int(it.outer)} iterations" if it is not None else what
    except Exception:
        return what


def _analysis_ahead(config, ocp, params, n, method, solver, guess, per_segment):
    """Compile the analysis of an n-segment plan on another thread (`kdto.compile_ahead`), at
    the solution's shapes (`kdto.solution_shape`: a trace of the solve, which its first call
    then reuses)."""
    shape = solution_shape(ocp, params, num_segments=n, method=method, guess=guess, solver=solver)
    return compile_ahead(
        an.analyze_jit, config, ocp, params, shape, per_segment, what="the plan's analysis"
    )


# The batch's analysis: one function (so that `compile_ahead` and the call share its cache),
# `vmap`ped over the parameters and solutions only.
_analyze_batch = eqx.filter_jit(
    eqx.filter_vmap(an.analyze, in_axes=(None, None, eqx.if_array(0), eqx.if_array(0), None))
)


def _batch_analysis_ahead(config, ocp, params, b, n, method, solver, per_segment):
    """`_analysis_ahead` for a batch of b: a member's solution shape with a batch axis on every
    leaf (as `kdto.solve_batch` returns it), from one member's trace."""
    member = jax.tree_util.tree_map(lambda x: x[0], params)
    one = solution_shape(
        ocp, member, num_segments=n, method=method, guess=dt.default_guess(member), solver=solver
    )
    batched = jax.tree_util.tree_map(
        lambda s: jax.ShapeDtypeStruct((b, *s.shape), s.dtype, weak_type=s.weak_type), one
    )
    return compile_ahead(
        _analyze_batch, config, ocp, params, batched, per_segment, what="the batch's analysis"
    )


def _solve_logged(ocp, p, n, method, solver, guess, why, compiled):
    """`_solve_one` with its phase told to the log and the watchdog; `compiled`: the set of
    segment counts solved before in this `plan` call (a new one compiles first)."""
    note = "" if n in compiled else " (a new mesh compiles the solver first, ~1 min)"
    compiled.add(n)
    phase = f"solving on {n} segments{why}"
    beat(phase)
    log.info("  %s%s", phase, note)
    sol, elapsed = _solve_one(ocp, p, n, method, solver, guess)
    log.info("  solved on %d segments: %s, %.1f s", n, _outcome(sol), elapsed)
    return sol, elapsed


def plan(
    params: dt.DetumbleParams,
    config: dt.DetumbleConfig | None = None,
    *,
    label: str = "",
    num_segments: int = 50,
    method: str = "hermite_simpson",
    solver: InteriorPoint | None = None,
    refine: bool = True,
    max_refinements: int = 2,
    guess=None,
    per_segment: int = 20,
    measure_compile: bool = True,
    compile_analysis_ahead: bool = True,
) -> Plan:
    """Solve, analyze and check one detumbling problem (see the module docstring).

    The parameters are checked first (`validate_params`).  With `measure_compile` the first
    solve runs twice, so that `compile_time_s` (first call minus second) and `solve_time_s`
    (second call) are honest; without it the first call's time, which includes any
    compilation, is reported as the solve time.  With `compile_analysis_ahead` (and a spare
    core) the analysis of a `num_segments` plan compiles on another thread while the solver
    compiles (`kdto.compile_ahead`), so a cold plan waits for the longer of the two compiles
    rather than for both."""
    validate_params(params)
    config = config or dt.DetumbleConfig()
    solver = solver or DEFAULT_SOLVER
    ocp = dt.detumble_ocp(config)
    guess = guess if guess is not None else dt.default_guess(params)
    history = []
    n = num_segments
    t_total = 0.0
    compile_time = math.nan
    warm_refined = False  # this mesh was refined from a converged plan that failed a check
    compiled: set[int] = set()
    why = ""
    t_start = time.perf_counter()
    ahead = None
    if compile_analysis_ahead and kdto_config.spare_cores():
        ahead = _analysis_ahead(config, ocp, params, n, method, solver, guess, per_segment)
    for round_ in range(max_refinements + 1):
        sol, elapsed = _solve_logged(ocp, params, n, method, solver, guess, why, compiled)
        if round_ == 0 and measure_compile:
            # A second call of the same compiled solve: its time is the solve alone.
            sol2, elapsed2 = _solve_logged(
                ocp, params, n, method, solver, guess, " again (timing without compilation)",
                compiled,
            )  # fmt: skip
            compile_time = max(elapsed - elapsed2, 0.0)
            elapsed = elapsed2
            sol = sol2
        t_total += elapsed
        if refine and _restartable(sol):
            # Stopped (iteration limit, or stalled line searches) close to feasibility: one
            # restart from its own iterate (a fresh barrier sequence) before refining the mesh.
            history.append(_entry(n, f"{RESULTS.describe(sol.status)} (restarted)", sol, elapsed))
            sol, elapsed = _solve_logged(
                ocp, params, n, method, solver, sol, ", restarted from its own iterate", compiled
            )
            t_total += elapsed
        if refine and warm_refined and int(sol.status) != RESULTS.converged:
            # The coarse plan was a spurious grid optimum and led this mesh astray (paper-4.2's
            # w3 = 1 case: 25 segments converged but failed the checks, the 50-segment re-solve
            # from it ended infeasible, from the default guess it is ok): try this mesh again
            # from the default guess before refining further.
            history.append(_entry(n, f"warm start: {RESULTS.describe(sol.status)}", sol, elapsed))
            sol, elapsed = _solve_logged(
                ocp, params, n, method, solver, dt.default_guess(params),
                ", again from the default guess", compiled,
            )  # fmt: skip
            t_total += elapsed
        beat(f"checking {n} segments in continuous time")
        log.info("  checking in continuous time")
        t0 = time.perf_counter()
        if ahead is not None:
            ahead.wait()  # a call while it compiles would compile a second copy
            ahead = None
        A = an.analyze_jit(config, ocp, params, sol, per_segment)
        checks = make_checks(params, sol, A, config=config)
        log.info(
            "  checked in %.1f s: %s", time.perf_counter() - t0,
            "ok" if checks.ok else "failed " + ", ".join(checks.failed),
        )  # fmt: skip
        history.append(
            {
                "segments": n,
                "status": checks.status,
                "T_s": float(sol.T),
                "cost_grid": checks.cost_grid,
                "cost_continuous": checks.cost_continuous,
                "failed": checks.failed,
                "solve_time_s": elapsed,
            }
        )
        if checks.ok or not refine or round_ == max_refinements:
            break
        if not checks.converged and round_ == 0 and n >= 20:
            # Not converged on the first mesh: solve on half the mesh from the default guess and,
            # if that converges, start this mesh again from it (a continuation in the mesh: the
            # fastest paper-fig10 case stopped at the iteration limit on 100 segments and
            # converged there from a 50-segment solution).
            coarse, el = _solve_logged(
                ocp, params, n // 2, method, solver, dt.default_guess(params),
                " (a coarse start for the finer mesh)", compiled,
            )  # fmt: skip
            t_total += el
            history.append(
                _entry(n // 2, f"coarse start ({RESULTS.describe(coarse.status)})", coarse, el)
            )
            if int(coarse.status) == RESULTS.converged:
                guess = coarse
                why = f", warm-started from {n // 2} segments"
                continue
        # A failed solve is a poor warm start (its final time may have drifted far): start the
        # finer mesh from the default guess then.
        guess, n = (sol if checks.converged else dt.default_guess(params)), 2 * n
        warm_refined = checks.converged
        why = f" (refined from {n // 2}: {', '.join(checks.failed)} failed)"
        log.info("  refining to %d segments", n)
    log.info(
        "  planned%s: %s on %d segments, %.1f s in all", f" {label}" if label else "",
        "ok" if checks.ok else "failed " + ", ".join(checks.failed), n,
        time.perf_counter() - t_start,
    )  # fmt: skip
    return Plan(label, params, config, sol, A, checks, history, t_total, compile_time)


def plan_batch(
    params: dt.DetumbleParams,
    config: dt.DetumbleConfig | None = None,
    *,
    labels: list[str] | None = None,
    num_segments: int = 50,
    method: str = "hermite_simpson",
    solver: InteriorPoint | None = None,
    refine: bool = True,
    max_refinements: int = 2,
    per_segment: int = 20,
    progress=None,
    compile_analysis_ahead: bool = True,
    batch: str = "vmap",
    stream_slots: int | None = None,
) -> list[Plan]:
    """Plan a batch (every leaf of `params` has a leading batch axis) with one vmapped solve;
    members that fail a check are re-planned one by one with mesh refinement.  The parameters
    are checked first (`validate_params(params, batched=True)`).  `compile_analysis_ahead`: as
    `plan`'s, for the batch's vmapped analysis.  `batch`: `kdto.solve_batch`'s (`"compact"`
    on a GPU for large batches: the last members running go on as a smaller batch; `"map"` on
    a CPU).  `stream_slots`: solve with `kdto.solve_stream` instead, that many in flight
    (`chunk=10`, `tail_slots=ceil(stream_slots / 8)`: the fastest way through thousands of
    problems on a GPU, benchmarks/RESULTS.md; `batch` is then unused)."""
    validate_params(params, batched=True)
    check_batch_mode(batch)  # before the batch analysis starts compiling
    if stream_slots is not None and (
        isinstance(stream_slots, bool) or not isinstance(stream_slots, int) or stream_slots < 1
    ):
        raise ValueError(f"stream_slots must be None or an integer >= 1; got {stream_slots!r}")
    config = config or dt.DetumbleConfig()
    solver = solver or DEFAULT_SOLVER
    ocp = dt.detumble_ocp(config)
    b = jax.tree_util.tree_leaves(params)[0].shape[0]
    labels = labels or [f"#{i}" for i in range(b)]
    guess = jax.vmap(dt.default_guess)(params)
    ahead = None
    if compile_analysis_ahead and kdto_config.spare_cores():
        ahead = _batch_analysis_ahead(
            config, ocp, params, b, num_segments, method, solver, per_segment
        )
    phase = f"solving a batch of {b} on {num_segments} segments"
    beat(phase)
    log.info("  %s (one vmapped solve; a new size compiles first, ~1-2 min)", phase)
    t0 = time.perf_counter()
    common = dict(num_segments=num_segments, method=method, guess=guess, guess_batched=True,
                  solver=solver)  # fmt: skip
    if stream_slots is None:
        sols = solve_batch(ocp, params, batch=batch, **common)
    else:
        slots = min(stream_slots, b)
        sols = solve_stream(
            ocp, params, slots=slots, chunk=10, tail_slots=math.ceil(slots / 8), **common
        )
    jax.block_until_ready(sols)
    t_batch = time.perf_counter() - t0
    n_conv = int(np.sum(np.asarray(sols.status) == RESULTS.converged))
    log.info("  solved the batch: %d of %d converged, %.1f s", n_conv, b, t_batch)
    beat(f"checking a batch of {b} in continuous time")
    log.info("  checking in continuous time")
    t0 = time.perf_counter()
    if ahead is not None:
        ahead.wait()  # a call while it compiles would compile a second copy
    analyses = _analyze_batch(config, ocp, params, sols, per_segment)
    jax.block_until_ready(analyses)
    log.info("  checked the batch in %.1f s", time.perf_counter() - t0)
    out = []
    for i in range(b):
        take = lambda a: a[i]
        p_i = jax.tree_util.tree_map(take, params)
        s_i = jax.tree_util.tree_map(take, sols)
        A_i = jax.tree_util.tree_map(take, analyses)
        checks = make_checks(p_i, s_i, A_i, config=config)
        hist = [
            {
                "segments": num_segments,
                "status": checks.status,
                "T_s": float(s_i.T),
                "cost_grid": checks.cost_grid,
                "cost_continuous": checks.cost_continuous,
                "failed": checks.failed,
                "solve_time_s": t_batch / b,
                "batched": True,
            }
        ]
        pl = Plan(labels[i], p_i, config, s_i, A_i, checks, hist, t_batch / b)
        if not checks.ok and refine:
            log.info("  re-planning %s alone (failed %s)", labels[i], ", ".join(checks.failed))
            again = plan(
                p_i, config, label=labels[i], num_segments=2 * num_segments, method=method, solver=solver,
                refine=True, max_refinements=max_refinements - 1, guess=s_i if checks.converged else None,
                per_segment=per_segment, measure_compile=False,
            )  # fmt: skip
            again.history = hist + again.history
            pl = again
        out.append(pl)
        if progress is not None:
            progress(i + 1, b, pl)
    return out


def replay(plan_: Plan, robot) -> dict:
    """The nominal plan's target motion replayed on another target (the paper's Fig. 9): the
    wrench that the same trajectory needs (eq. 11 inverse dynamics with the other mass and
    inertia) and the base-disturbance wrench it causes (eq. 20)."""
    A = plan_.analysis
    cfg = plan_.config
    ocp = dt.detumble_ocp(cfg)
    p = plan_.params
    X, U = plan_.solution.interpolate(A.t)
    Xd = jax.vmap(lambda t, x, u: ocp.dynamics(t, x, u, p))(A.t, X, U)
    S = dt.euler_states(cfg, X)
    Sd = Xd[:, :12] if cfg.attitude == "euler" else jnp.gradient(S, A.t, axis=0)
    F_t = jax.vmap(lambda s, sd: dt.tgt.required_wrench(robot.target, s, sd))(S, Sd)
    Fdis = jax.vmap(dt.tgt.disturbance_wrench)(S[:, :3], F_t)
    return {"t_s": A.t, "total_wrench": F_t, "disturbance_wrench": Fdis}


# -- the record and JSON -------------------------------------------------------------------------


def _prediction(B: an.BaseResponse) -> _record.BasePrediction:
    tw = np.asarray(B.twist)
    return _record.BasePrediction(np.asarray(B.position), np.asarray(B.euler), tw[:, :3], tw[:, 3:])


def record(pl: Plan, scenario: str | None = None) -> PlanRecord:
    """What the simulator needs of a plan (`kdto.detumble.record.PlanRecord`): the dense
    samples of the analysis, the initial state, the mass properties of `pl.params.robot`
    (the diagonals of the inertias) and the base predictions; `scenario` names it."""
    A, p = pl.analysis, pl.params
    diag = lambda I: np.diag(np.asarray(I, dtype=float)).copy()
    return PlanRecord(
        t=np.asarray(A.t), q=np.asarray(A.q), qdot=np.asarray(A.qdot),
        qddot=np.asarray(A.qddot), states=np.asarray(A.states),
        controls=np.asarray(A.controls), T=np.asarray(pl.solution.T),
        s_ini=np.asarray(p.s_ini), base_mass=np.asarray(p.robot.base_mass),
        base_inertia=diag(p.robot.base_inertia), target_mass=np.asarray(p.robot.target.mass),
        target_inertia=diag(p.robot.target.inertia),
        disturbance_wrench=np.asarray(A.disturbance),
        base_prediction=_prediction(A.base_momentum), rigid_prediction=_prediction(A.base_rigid),
        scenario=scenario, label=pl.label,
    )  # fmt: skip


# The base predictions' series (written by `kdto.detumble.record.to_json`) and the one the
# planner adds; the compact form drops them.
_BASE_SERIES = (
    "t_s",
    "position_m",
    "euler_rad",
    "rotation_angle_rad",
    "linear_velocity_m_s",
    "angular_velocity_rad_s",
)


def _base_report(B: an.BaseResponse, wp=1.0, wo=1.0):
    """What `plan_json` adds to a base prediction's record keys."""
    return {
        "rotation_angle_rad": B.angle,
        "M_d": float(an.disturbance_metric(B.position[-1], B.euler[-1], wp, wo)),
        "residual_angular_velocity_rad_s": B.twist[-1, 3:],
    }


def _reach_json(p, node_states, dense_states) -> dict:
    """Wrist-centre distance over the arm's reach, |W - S| / (L1 + L2) per arm (left, right),
    at the nodes (where the workspace constraint is imposed) and along the dense interpolant."""
    ratios = jax.vmap(dt.reach_ratios, in_axes=(None, 0))
    rn = np.asarray(ratios(p.robot, jnp.asarray(node_states)))
    rd = np.asarray(ratios(p.robot, jnp.asarray(dense_states)))
    return {
        "fraction": float(p.reach_fraction),
        "max_ratio_nodes": rn.max(axis=0).tolist(),
        "max_ratio_dense": rd.max(axis=0).tolist(),
        "ratio_dense": rd,
    }


# What the compact form (`plan_json(..., dense=False)`) leaves out: the series sampled along
# the dense interpolant (`per_segment` points per segment).  Its scalars stay.
_DENSE_KEYS = ("dense", "end_effectors", "joints", "manipulability", "disturbance_wrench")
_DENSE_SUBKEYS = {
    "reach": ("ratio_dense",),
    "base_momentum_prediction": _BASE_SERIES,
    "base_rigid_prediction": _BASE_SERIES,
}


def compact(case: dict) -> dict:
    """A `plan_json` case without its dense samples (see `plan_json`'s `dense`)."""
    out = {k: v for k, v in case.items() if k not in _DENSE_KEYS}
    for k, drop in _DENSE_SUBKEYS.items():
        if isinstance(out.get(k), dict):
            out[k] = {kk: v for kk, v in out[k].items() if kk not in drop}
    out["compact"] = True
    return out


def _merge(a: dict, b: dict) -> dict:
    """`a` with `b`'s keys added, objects merged key by key (the record's and the report's
    parts of `problem` and of the base predictions)."""
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(out.get(k), dict) and isinstance(v, dict) else v
    return out


def plan_json(pl: Plan, scenario: str, method: str | None = None, *, dense: bool = True) -> dict:
    """The result of one case as plain data: the record's keys (`record`, written by
    `kdto.detumble.record.to_json`; the simulator reads them back with
    `kdto.detumble.record.load_plan`) and the planner's report.  Stable keys (other tools read
    them): `scenario`, `status`, `converged`, `T_s`, `cost_grid`, `cost_continuous`, `terms`,
    `nodes`, `dense`, `joints`, `closure_residual_m`, `manipulability`; `reach` holds the arms'
    wrist-centre distance over their reach, |W - S| / (L1 + L2), against the constraint's
    `fraction`.  `schema_version` (`PLAN_SCHEMA_VERSION`) and `provenance`
    (`kdto.provenance`: versions, device, UTC time, command) say what wrote it;
    `compact` whether it is the compact form.

    `dense=False`: the compact form, the nodes only (`nodes`, every scalar and check), without
    the series sampled along the interpolant (`dense`, `joints`, `end_effectors`,
    `manipulability`, `disturbance_wrench`, `reach.ratio_dense` and the base predictions'
    series): several times smaller, enough to re-create a warm start or compare plans, not
    enough for `kdto simulate` or the figures."""
    sol, A, p, c = pl.solution, pl.analysis, pl.params, pl.checks
    tg, tc, _, _ = _costs(A, sol, p)
    t_n, x_n, u_n = sol.nodes
    cfg = pl.config
    x_euler = dt.euler_states(cfg, x_n)
    bm = _base_report(A.base_momentum)
    from kdto import provenance

    report = {
        "provenance": provenance(),
        "compact": False,
        "status": "ok" if c.ok else "check_failed: " + ",".join(c.failed),
        "solver_status": c.status,
        "converged": c.converged,
        "cost_grid": c.cost_grid,
        "cost_continuous": c.cost_continuous,
        "cost_grid_with_regularization": float(sol.cost),
        "terms": {"grid": tg, "continuous": tc},
        "checks": {
            "gap_grid_continuous": c.gap,
            "gap_ok": c.gap_ok,
            "lower_bound": c.lower_bound if math.isfinite(c.lower_bound) else None,
            "bound_ok": c.bound_ok,
            "resim_final_state_error": c.resim_error,
            "resim_ok": c.resim_ok,
            "closure_ok": c.closure_ok,
            "min_cos_beta": c.min_cos_beta,
            "beta_at_bound": c.beta_at_bound,
        },
        "problem": {
            "attitude": cfg.attitude,
            "joints_collocated": cfg.joints,
            "method": method or sol.method,
            "segments": sol.num_segments,
            "s_fin": p.s_fin,
            "weights": {
                k: float(getattr(p, k)) for k in ("w1", "w2", "w3", "wf", "wt", "w_force", "rho")
            },
            "angular_momentum_change_N_m_s": A.angular_momentum_change,
        },
        "solver": {
            "outer_iterations": int(sol.iterations.outer),
            "inner_iterations": int(sol.iterations.inner),
            "max_defect_scaled": float(sol.max_defect),
            "max_bound_violation_scaled": float(sol.max_bound_violation),
            "kkt_residual": float(sol.kkt_residual),
            "solve_time_s": pl.solve_time_s,
            "compile_time_s": pl.compile_time_s,
            "history": pl.history,
        },
        "nodes": {"t_s": t_n, "states": x_euler, "controls": u_n},
        "end_effectors": {"position_m": A.ee_position, "twist": A.ee_twist},
        "closure_residual_m": float(np.max(np.asarray(A.closure_position))),
        "closure_residual_rad": float(np.max(np.asarray(A.closure_orientation))),
        "manipulability": A.manipulability,
        "reach": _reach_json(p, x_euler, A.states),
        "base_momentum_prediction": bm,
        "base_rigid_prediction": _base_report(A.base_rigid),
        "M_d": bm["M_d"],
        "min_cos_beta": c.min_cos_beta,
        "min_manipulability": float(np.min(np.asarray(A.manipulability))),
    }
    out = _merge(_record.to_json(record(pl, scenario)), report)
    return out if dense else compact(out)
