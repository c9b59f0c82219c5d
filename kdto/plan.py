"""Plan a detumbling manoeuvre end to end: solve, analyze, check, recover, export.

`plan` solves the `kdto.detumble` OCP, computes what the plan implies (`kdto.analysis`) and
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
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import analysis as an
from . import detumble as dt
from ._solution import RESULTS, Solution, SolverOptions
from ._solve import solve, solve_batch

__all__ = [
    "Checks",
    "Plan",
    "plan",
    "plan_batch",
    "plan_json",
    "make_checks",
    "DEFAULT_OPTIONS",
    "replay",
]

# The primal-dual interior point: it converges on detumbling problems where the augmented
# Lagrangian stalls (benchmarks/RESULTS.md, "Solver").
DEFAULT_OPTIONS = SolverOptions(inner="ipm")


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


def make_checks(p, sol, A, gap_tol=0.01, resim_tol=1e-3, closure_tol=1e-6) -> Checks:
    _, _, cg, cc = _costs(A, sol, p)
    gap = abs(cg - cc) / max(abs(cc), 1e-12)
    lb = float(A.lower_bound)
    # The re-simulated target against s_fin, in the OCP's own state form (target part only).
    nt = 12 if sol.x.shape[-1] in (12, 26) else 13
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
    return int(sol.status) == RESULTS.max_iterations and float(sol.max_defect) < 1e-3


def _entry(n, status, sol, elapsed) -> dict:
    return {"segments": n, "status": status, "T_s": float(sol.T), "solve_time_s": elapsed}


def _solve_one(ocp, p, n, method, options, guess):
    t0 = time.perf_counter()
    sol = solve(ocp, p, num_segments=n, method=method, guess=guess, options=options)
    jax.block_until_ready(sol)
    return sol, time.perf_counter() - t0


def plan(
    params: dt.DetumbleParams,
    config: dt.DetumbleConfig | None = None,
    *,
    label: str = "",
    num_segments: int = 50,
    method: str = "hermite_simpson",
    options: SolverOptions | None = None,
    refine: bool = True,
    max_refinements: int = 2,
    guess=None,
    per_segment: int = 20,
    measure_compile: bool = True,
) -> Plan:
    """Solve, analyze and check one detumbling problem (see the module docstring).

    With `measure_compile` the first solve runs twice, so that `compile_time_s` (first call minus
    second) and `solve_time_s` (second call) are honest; without it the first call's time, which
    includes any compilation, is reported as the solve time."""
    config = config or dt.DetumbleConfig()
    options = options or DEFAULT_OPTIONS
    ocp = dt.detumble_ocp(config)
    guess = guess if guess is not None else dt.default_guess(params)
    history = []
    n = num_segments
    t_total = 0.0
    compile_time = math.nan
    warm_refined = False  # this mesh was refined from a converged plan that failed a check
    for round_ in range(max_refinements + 1):
        sol, elapsed = _solve_one(ocp, params, n, method, options, guess)
        if round_ == 0 and measure_compile:
            # A second call of the same compiled solve: its time is the solve alone.
            sol2, elapsed2 = _solve_one(ocp, params, n, method, options, guess)
            compile_time = max(elapsed - elapsed2, 0.0)
            elapsed = elapsed2
            sol = sol2
        t_total += elapsed
        if refine and _restartable(sol):
            # Stopped at the iteration limit close to feasibility: one restart from its own
            # iterate (a fresh barrier sequence) before refining the mesh.
            history.append(_entry(n, "max_iterations (restarted)", sol, elapsed))
            sol, elapsed = _solve_one(ocp, params, n, method, options, sol)
            t_total += elapsed
        if refine and warm_refined and int(sol.status) != RESULTS.converged:
            # The coarse plan was a spurious grid optimum and led this mesh astray (paper-4.2's
            # w3 = 1 case: 25 segments converged but failed the checks, the 50-segment re-solve
            # from it ended infeasible, from the default guess it is ok): try this mesh again
            # from the default guess before refining further.
            history.append(_entry(n, f"warm start: {RESULTS.describe(sol.status)}", sol, elapsed))
            sol, elapsed = _solve_one(ocp, params, n, method, options, dt.default_guess(params))
            t_total += elapsed
        A = an.analyze_jit(config, ocp, params, sol, per_segment)
        checks = make_checks(params, sol, A)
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
            coarse, el = _solve_one(ocp, params, n // 2, method, options, dt.default_guess(params))
            t_total += el
            history.append(
                _entry(n // 2, f"coarse start ({RESULTS.describe(coarse.status)})", coarse, el)
            )
            if int(coarse.status) == RESULTS.converged:
                guess = coarse
                continue
        # A failed solve is a poor warm start (its final time may have drifted far): start the
        # finer mesh from the default guess then.
        guess, n = (sol if checks.converged else dt.default_guess(params)), 2 * n
        warm_refined = checks.converged
    return Plan(label, params, config, sol, A, checks, history, t_total, compile_time)


def plan_batch(
    params: dt.DetumbleParams,
    config: dt.DetumbleConfig | None = None,
    *,
    labels: list[str] | None = None,
    num_segments: int = 50,
    method: str = "hermite_simpson",
    options: SolverOptions | None = None,
    refine: bool = True,
    max_refinements: int = 2,
    per_segment: int = 20,
    progress=None,
) -> list[Plan]:
    """Plan a batch (every leaf of `params` has a leading batch axis) with one vmapped solve;
    members that fail a check are re-planned one by one with mesh refinement."""
    config = config or dt.DetumbleConfig()
    options = options or DEFAULT_OPTIONS
    ocp = dt.detumble_ocp(config)
    b = jax.tree_util.tree_leaves(params)[0].shape[0]
    labels = labels or [f"#{i}" for i in range(b)]
    guess = jax.vmap(dt.default_guess)(params)
    t0 = time.perf_counter()
    sols = solve_batch(
        ocp,
        params,
        num_segments=num_segments,
        method=method,
        guess=guess,
        guess_batched=True,
        options=options,
    )
    jax.block_until_ready(sols)
    t_batch = time.perf_counter() - t0
    analyses = eqx.filter_jit(
        eqx.filter_vmap(lambda p, s: an.analyze(config, ocp, p, s, per_segment))
    )(params, sols)
    out = []
    for i in range(b):
        take = lambda a: a[i]
        p_i = jax.tree_util.tree_map(take, params)
        s_i = jax.tree_util.tree_map(take, sols)
        A_i = jax.tree_util.tree_map(take, analyses)
        checks = make_checks(p_i, s_i, A_i)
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
            again = plan(
                p_i, config, label=labels[i], num_segments=2 * num_segments, method=method, options=options,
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


# -- JSON ---------------------------------------------------------------------------------------


def _base_json(B: an.BaseResponse, wp=1.0, wo=1.0):
    return {
        "t_s": None,
        "position_m": B.position,
        "euler_rad": B.euler,
        "rotation_angle_rad": B.angle,
        "linear_velocity_m_s": B.twist[:, :3],
        "angular_velocity_rad_s": B.twist[:, 3:],
        "position_disturbance_m": B.position[-1],
        "attitude_disturbance_rad": B.euler[-1],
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


def plan_json(pl: Plan, scenario: str, method: str | None = None) -> dict:
    """The result of one case as plain data.  Stable keys (other tools read them): `scenario`,
    `status`, `converged`, `T_s`, `cost_grid`, `cost_continuous`, `terms`, `nodes`, `dense`,
    `joints`, `closure_residual_m`, `manipulability`; `reach` holds the arms' wrist-centre
    distance over their reach, |W - S| / (L1 + L2), against the constraint's `fraction`."""
    sol, A, p, c = pl.solution, pl.analysis, pl.params, pl.checks
    tg, tc, _, _ = _costs(A, sol, p)
    t_n, x_n, u_n = sol.nodes
    cfg = pl.config
    x_euler = dt.euler_states(cfg, x_n)
    bm = _base_json(A.base_momentum)
    br = _base_json(A.base_rigid)
    bm["t_s"] = A.t
    br["t_s"] = A.t
    return {
        "scenario": scenario,
        "label": pl.label,
        "status": "ok" if c.ok else "check_failed: " + ",".join(c.failed),
        "solver_status": c.status,
        "converged": c.converged,
        "T_s": float(sol.T),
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
            "s_ini": p.s_ini,
            "s_fin": p.s_fin,
            "weights": {
                k: float(getattr(p, k)) for k in ("w1", "w2", "w3", "wf", "wt", "w_force", "rho")
            },
            "target_mass_kg": float(p.robot.target.mass),
            "base_mass_kg": float(p.robot.base_mass),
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
        "dense": {"t_s": A.t, "states": A.states, "controls": A.controls},
        "end_effectors": {"position_m": A.ee_position, "twist": A.ee_twist},
        "joints": {"t_s": A.t, "q_rad": A.q, "qdot_rad_s": A.qdot, "qddot_rad_s2": A.qddot},
        "closure_residual_m": float(np.max(np.asarray(A.closure_position))),
        "closure_residual_rad": float(np.max(np.asarray(A.closure_orientation))),
        "manipulability": A.manipulability,
        "reach": _reach_json(p, x_euler, A.states),
        "disturbance_wrench": {
            "t_s": A.t,
            "force_N": A.disturbance[:, :3],
            "torque_N_m": A.disturbance[:, 3:],
        },
        "base_momentum_prediction": bm,
        "base_rigid_prediction": br,
        "M_d": bm["M_d"],
        "min_cos_beta": c.min_cos_beta,
    }
