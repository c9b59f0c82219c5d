r"""Receding-horizon replanning: execute a plan in MJX on a target the planner does not know
exactly, measure, re-solve from the measured state, continue (issue 23).

**The loop.**  The planner's model is the nominal one (`params.robot.target`); the executed
system is the true target (`TargetSamples`, put into the MJX model by
`kdto.detumble.robust.evaluate.true_model`) under the arms' controller of `kdto.detumble.sim`
(feedforward of the current plan, joint and target-pose PD; `Gains`).  From $t_0 = 0$ with the
plan $P_0$ (solved from $s_{ini}$, cold), at every $t_k = k\,\Delta$ ($\Delta$ = `dt_replan`):

1. execute the current plan in MJX over $[t_{k-1}, t_k]$ (one rollout from the full MJX state
   of the previous segment's end, so that the segments form one continuous simulation);
2. measure the target's state relative to the base in $\Sigma_0$, as the plan describes it
   (`measure`: position, z-y-x Euler angles of $R_b^T R_t$, linear velocity and Euler rates of
   the relative twist; `project`: moved into the state boxes, which the tracking error can
   leave by ~1e-4 where the plan rides on one) and the arms' joint angles, closed on the
   measured pose (`kdto.detumble.robot.closure_correction`, which removes the welds' ~1e-6 m
   give);
3. re-solve the detumbling OCP from that state, $s_{ini} \leftarrow s(t_k)$,
   $q_{ini} \leftarrow q(t_k)$, with the remaining time free ($T \in [T_{min}, T_{max}]$ of
   `params`, the target state $s_{fin}$ unchanged), warm-started from the previous plan shifted
   by $t_k - t_{k-1}$ (`shift`);
4. continue with the new plan (its own clock starts at 0).

No replan is made once the current plan has less than `min_horizon` seconds left (the last
plan is executed to its end): a horizon near $T_{min}$ would pin the final time at its bound.

**Why the initial state is a parameter.**  $s_{ini}$ and $q_{ini}$ are fields of
`DetumbleParams`, read by the OCP's `x0(p)` (`kdto.detumble.problem`), so every re-solve is the
same compiled solver on the same mesh (`num_segments` fixed): the state changes the traced
values only.  Nothing in `kdto.detumble.problem` or `plan` needed to change.

**Warm start** (`shift`): the previous `Solution`'s method-own interpolant on
$[\delta, T]$ mapped onto the same normalized mesh ($t' = \tau(T - \delta)$), and its
multipliers carried with it (`kdto.solve` transfers a `Solution` guess's multipliers when the
mesh size matches, `kdto._solve._warm_multipliers`), interpolated to the new points' times.
Defect multipliers approximate the costate, which does not scale with the segment length; the
path- and bound-constraint multipliers balance quadrature-weighted cost gradients ($\propto h$),
so they are scaled by $(T - \delta)/T$.  The interior point then starts at its warm barrier
weight (1e-6, `InteriorPoint.warm_barrier`).  A warm solve that does not converge is retried
from the default guess (cold); the new plan replaces the current one only when converged.

**Zero model error.**  By Bellman's principle of optimality the tail of an optimal free-time
plan is optimal from its own intermediate state, so with the true target equal to the model
(and the tracking error of the controller small) replanning reproduces the open-loop plan up
to the discretization of the shorter horizon on the same number of segments.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import kdto
from kdto import RESULTS, Solution
from kdto.detumble import analysis as an
from kdto.detumble import plan as pl
from kdto.detumble import problem as dt
from kdto.detumble import robot as rb
from kdto.detumble import rotations as rot
from kdto.detumble.record import PlanRecord
from kdto.detumble.robust import evaluate as ev
from kdto.detumble.robust.samples import TargetSamples, check_samples

__all__ = [
    "ReplanResult",
    "replan",
    "compare",
    "execute",
    "tail",
    "measure",
    "project",
    "shift",
    "final_metrics",
    "check_replan_args",
]

log = logging.getLogger(__name__)


class ReplanResult(eqx.Module):
    """The executed trajectory and the replanning record (numpy arrays, SI units).

    - `t` (R,): simulated time of the stitched records; `qpos` (R, nq), `qvel` (R, nv): the MJX
      state there; `target` (R, 12): the measured target state relative to the base
      ($p, \\psi, v, \\dot\\psi$ in $\\Sigma_0$, `measure`).
    - `residual_angular_velocity`, `residual_linear_velocity` (rad/s, m/s): $|\\omega|$ and
      $|v|$ of the target relative to the base at the end; `base_attitude_disturbance` (rad):
      the norm of the base's z-y-x Euler angles there; `duration` (s): the executed time.
    - `replan_times` (k,): when each re-solve started (s, simulated); `solve_time_s`,
      `iterations`, `status` (k,): the warm solves' wall time (solve only, compiled), Newton
      iterations and `RESULTS` codes; `horizon_s` (k,): the final time each found;
      `used` (k,): whether a plan was adopted (the warm one, or the cold retry's when the warm
      solve did not converge; `horizon_s` is then the adopted one's);
      `cold_solve_time_s`, `cold_iterations` (k,): the same state solved from the default
      guess (NaN / -1 unless `compare_cold` or a retry); `projection` (k,): how far `project`
      moved each measured state into the state boxes (max-norm, m or rad).
    - `initial_solve_time_s`: the first plan's solve; `plans`: the executed `PlanRecord`s.
    """

    t: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    target: np.ndarray
    residual_angular_velocity: float
    residual_linear_velocity: float
    base_attitude_disturbance: float
    duration: float
    replan_times: np.ndarray
    solve_time_s: np.ndarray
    iterations: np.ndarray
    status: np.ndarray
    horizon_s: np.ndarray
    used: np.ndarray
    cold_solve_time_s: np.ndarray
    cold_iterations: np.ndarray
    projection: np.ndarray
    initial_solve_time_s: float
    plans: list

    @property
    def num_replans(self) -> int:
        return int(self.replan_times.shape[0])


# -- arguments ---------------------------------------------------------------------------------


def _number(name, v, lo=None, hi=None, *, open_lo=False):
    ok = isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool)
    ok = ok and math.isfinite(float(v))
    if ok and lo is not None:
        ok = float(v) > lo if open_lo else float(v) >= lo
    if ok and hi is not None:
        ok = float(v) <= hi
    if not ok:
        rng = f"{'(' if open_lo else '['}{lo}, {hi if hi is not None else 'inf'}]"
        raise ValueError(f"replan: '{name}' must be a finite number in {rng}; got {v!r}")


def check_replan_args(dt_replan, min_horizon, num_segments, n_records, timestep, T_max=None):
    """`ValueError` naming the field, before anything compiles."""
    _number("dt_replan", dt_replan, 0.0, T_max, open_lo=True)
    _number("min_horizon", min_horizon, 0.0)
    _number("timestep", timestep, 0.0, 0.01, open_lo=True)
    for name, v, lo in (("num_segments", num_segments, 2), ("n_records", n_records, 1)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"replan: '{name}' must be an integer >= {lo}; got {v!r}")
    if dt_replan < timestep:
        raise ValueError(
            f"replan: 'dt_replan' ({dt_replan} s) must be at least one MJX step ('timestep' "
            f"{timestep} s)"
        )


def _one_truth(truth) -> TargetSamples:
    """A single true target (unbatched `TargetSamples`), checked (`ValueError` naming the field)."""
    if not isinstance(truth, TargetSamples):
        raise ValueError(f"replan: 'truth' must be TargetSamples; got {type(truth).__name__}")
    if np.ndim(truth.mass) == 0:
        truth = TargetSamples(*(jnp.asarray(a)[None] for a in (truth.mass, truth.inertia,
                                                               truth.com)))  # fmt: skip
    if truth.size != 1:
        raise ValueError(f"replan: 'truth' must be one target; got {truth.size} (index it)")
    check_samples(truth)
    return truth[0]


# -- measurement -------------------------------------------------------------------------------


def _measure(ix, qpos, qvel):
    from kdto.detumble.sim import engine as E

    b, t = ix.free[ix.free_base][0], ix.free[1 - ix.free_base][0]
    R_b = rot.quat_to_matrix(qpos[b + 3 : b + 7])
    R_t = rot.quat_to_matrix(qpos[t + 3 : t + 7])
    p, R, v, om = E.target_relative(ix, qpos, qvel, R_b, R_t)
    psi = rot.matrix_to_euler_zyx(R)
    return jnp.concatenate([p, psi, v, rot.euler_rates(psi, om)]), qpos[np.array(ix.arm_qpos)]


_measure_jit = jax.jit(_measure, static_argnums=0)
_close = jax.jit(lambda robot, q, s: rb.closure_correction(robot, q, s, 10, 1e-4))


def measure(sim, qpos, qvel):
    """(s (12,), q (14,)): the target's state relative to the base in $\\Sigma_0$ (what a plan
    describes and the controller tracks, `kdto.detumble.sim.engine.target_relative`) and the
    arms' joint angles, from an MJX state (numpy)."""
    s, q = _measure_jit(sim.ix, jnp.asarray(qpos, float), jnp.asarray(qvel, float))
    return np.asarray(s), np.asarray(q)


def project(params: dt.DetumbleParams, s) -> np.ndarray:
    """The measured state `s` (12,) moved into the OCP's state boxes (position box, Euler-angle
    bounds with the beta margin; `kdto.detumble.problem`).  A plan that rides on a box (the
    12-segment paper-4.1 plan touches p_z = 0.2 m) is executed with the controller's tracking
    error, so the measured state can lie outside it (5e-5 m measured); the OCP's fixed initial state
    must lie inside (`kdto.OCP` raises otherwise), and the tracking error is not a state the
    plan can start from anyway."""
    s = np.array(s, dtype=float)
    lo, hi = np.asarray(params.pos_lo, float), np.asarray(params.pos_hi, float)
    amax = np.minimum(np.asarray(params.angle_max, float),
                      [np.inf, math.pi / 2 - float(params.beta_margin), np.inf])  # fmt: skip
    s[:3] = np.clip(s[:3], lo, hi)
    s[3:6] = np.clip(s[3:6], -amax, amax)
    return s


# -- warm start --------------------------------------------------------------------------------


def _interp_cols(t_new, t_old, a):
    """Linear interpolation of the rows of `a` (len(t_old), ...) at `t_new`, per column."""
    a = jnp.asarray(a)
    flat = a.reshape(a.shape[0], -1)
    out = jax.vmap(lambda col: jnp.interp(t_new, t_old, col), in_axes=1, out_axes=1)(flat)
    return out.reshape((t_new.shape[0],) + a.shape[1:])


@eqx.filter_jit
def shift(sol: Solution, delta) -> Solution:
    """The remainder of `sol` after `delta` seconds as a `Solution` on the same mesh, for a warm
    start (module docstring): points $x(\\delta + \\tau_j(T - \\delta))$ of `sol`'s own
    interpolant, `xdot` its derivative, $T - \\delta$, and the multipliers carried to the new
    points.  The status and cost fields are `sol`'s (not meaningful for the shifted plan)."""
    tr = sol.transcription
    T = sol.T
    Tn = T - delta
    tau = tr.point_tau()
    t_old, t_new = tau * T, delta + tau * Tn
    x, u = tr.interpolate(sol.x, sol.u, sol.xdot, T, t_new)
    xdot = tr.interpolate_state_derivative(sol.x, sol.xdot, T, t_new)
    M, n, m = sol.x.shape[0], sol.x.shape[1], sol.u.shape[1]
    scale = Tn / T  # h' / h: quadrature-weighted multipliers scale with the segment length
    mid_old = 0.5 * (tr.mesh[:-1] + tr.mesh[1:])
    seg_old, seg_new = mid_old * T, delta + mid_old * Tn
    mu = sol.multipliers
    D = mu.defects
    R = D.shape[0] // tr.num_segments  # defect rows per segment (HS: midpoint, Simpson)
    Dn = _interp_cols(seg_new, seg_old, D.reshape(tr.num_segments, R, n)).reshape(D.shape)

    def bounds(b):
        X = _interp_cols(t_new, t_old, b[: M * n].reshape(M, n)).ravel()
        U = _interp_cols(t_new, t_old, b[M * n : M * (n + m)].reshape(M, m)).ravel()
        return scale * jnp.concatenate([X, U, b[M * (n + m) :]])

    path = mu.path
    path = scale * _interp_cols(t_new, t_old, path) if path.shape[-1] else path
    pe = mu.path_equality
    pe = scale * _interp_cols(t_new, t_old, pe) if pe.shape[-1] else pe
    mult = eqx.tree_at(
        lambda q: (q.defects, q.path, q.path_equality, q.lower, q.upper),
        mu, (Dn, path, pe, bounds(mu.lower), bounds(mu.upper)),
    )  # fmt: skip
    return eqx.tree_at(
        lambda s: (s.t, s.x, s.u, s.xdot, s.T, s.multipliers),
        sol, (tau * Tn, x, u, xdot, Tn, mult),
    )  # fmt: skip


# -- execution in MJX --------------------------------------------------------------------------


def _record(config, params, sol, label, per_segment=20):
    """A `PlanRecord` (what the controller needs) of a solve, through the planner's analysis."""
    ocp = dt.detumble_ocp(config)
    A = an.analyze_jit(config, ocp, params, sol, per_segment)
    checks = pl.make_checks(params, sol, A, config=config)
    return pl.record(pl.Plan(label, params, config, sol, A, checks)), checks


def _segment_case(sim, rec: PlanRecord, truth, gains, timestep, qpos0, qvel0, duration):
    """One MJX case: `rec` executed for `duration` s from (qpos0, qvel0) (None: the plan's own
    initial state) on the true target; n_records * every steps of duration / (n every)."""
    from kdto.detumble import sim as S
    from kdto.detumble.sim import engine as E

    props = rec.mass_properties
    c, _ = S._prepare(sim, rec, props, gains, timestep, sim.samples, qpos0, qvel0)
    n = sim.n_records
    every = max(1, math.ceil(duration / (timestep * n) - 1e-9))
    m = ev.true_model(sim, props, truth.mass, truth.inertia, truth.com)
    fields = {k: np.array(getattr(m, k), dtype=float) for k in ev._field_names(sim, props)}
    return E.Case(c.traj, c.gains, c.qpos0, c.qvel0, np.asarray(duration / (n * every)),
                  np.asarray(every), fields)  # fmt: skip


def tail(rec: PlanRecord, t0: float, K: int = 1001) -> PlanRecord:
    """`rec` from `t0` on, on its own clock (the controller's interpolation, `engine.interp`,
    sampled at K uniform times over [t0, T]): a plan whose replan did not converge goes on."""
    from kdto.detumble.sim import engine as E

    keys = (rec.q, rec.qdot, rec.qddot, rec.controls, rec.states)
    tr = E.Traj(jnp.asarray(rec.t, float), *(jnp.asarray(a, float) for a in keys),
                T=jnp.asarray(float(rec.T)))  # fmt: skip
    tk = np.linspace(float(t0), float(rec.T), K)
    q, qd, qdd, F, st = (np.asarray(a) for a in jax.vmap(lambda t: E.interp(tr, t))(tk))
    return dataclasses.replace(
        rec, t=tk - t0, q=q, qdot=qd, qddot=qdd, controls=F, states=st,
        T=np.asarray(float(rec.T) - t0), s_ini=st[0], disturbance_wrench=None,
        base_prediction=None, rigid_prediction=None,
    )  # fmt: skip


def _run(sim, case):
    recs = sim.rollout([case])
    return jax.tree_util.tree_map(lambda a: a[0], recs)


def execute(rec: PlanRecord, truth, *, simulator, gains=None, timestep=0.0025, qpos0=None,
            qvel0=None, duration=None):  # fmt: skip
    """Records of `rec` executed in MJX on the true target `truth` for `duration` s (default
    the plan's T) from (`qpos0`, `qvel0`) (default the plan's initial state): the open-loop
    execution, and one segment of `replan`."""
    from kdto.detumble import sim as S

    gains = gains or S.Gains()
    duration = float(rec.T) if duration is None else float(duration)
    return _run(simulator, _segment_case(simulator, rec, truth, gains, timestep, qpos0, qvel0,
                                         duration))  # fmt: skip


def final_metrics(sim, qpos, qvel) -> dict:
    """Residual target angular / linear velocity relative to the base and the base attitude
    disturbance (norm of its z-y-x Euler angles) of one MJX state, as `evaluate` reports them."""
    s, _ = measure(sim, qpos, qvel)
    om = np.asarray(rot.angular_velocity(jnp.asarray(s[3:6]), jnp.asarray(s[9:12])))
    b = sim.mj_model.jnt_qposadr[sim.mj_model.body_jntadr[sim.ix.base_body]]
    Rb = rot.np_quat_to_matrix(np.asarray(qpos)[b + 3 : b + 7])
    return {
        "residual_angular_velocity": float(np.linalg.norm(om)),
        "residual_linear_velocity": float(np.linalg.norm(s[6:9])),
        "base_attitude_disturbance": float(np.linalg.norm(rot.np_matrix_to_euler_zyx(Rb))),
    }


# -- the loop ----------------------------------------------------------------------------------


def _solve(ocp, p, n, method, solver, guess):
    t0 = time.perf_counter()
    sol = kdto.solve(ocp, p, num_segments=n, method=method, guess=guess, solver=solver)
    jax.block_until_ready(sol)
    return sol, time.perf_counter() - t0


def replan(
    params: dt.DetumbleParams,
    truth: TargetSamples,
    config: dt.DetumbleConfig | None = None,
    *,
    dt_replan: float = 0.5,
    min_horizon: float = 1.0,
    num_segments: int = 25,
    method: str = "hermite_simpson",
    solver=None,
    initial: Solution | None = None,
    gains=None,
    timestep: float = 0.0025,
    n_records: int = 10,
    simulator=None,
    compare_cold: bool = False,
    max_replans: int | None = None,
    max_time: float | None = None,
) -> ReplanResult:
    """Execute the plan for `params` on the true target `truth`, re-solving from the measured
    state every `dt_replan` s (module docstring).

    **Arguments:** `params` (the planner's `DetumbleParams`, nominal target), `truth` (one
    target, `TargetSamples` of size 1 or an element of one), `config`; `dt_replan` (s, > 0),
    `min_horizon` (s: no replan when less plan time is left), `num_segments` and `method` (the
    mesh of every solve, fixed), `solver` (default `kdto.detumble.plan.DEFAULT_SOLVER`),
    `initial` (the first plan's `Solution` on this mesh; default solved here from
    `params`), `gains` (`kdto.detumble.sim.Gains`, default `Gains()`), `timestep` (bound of the
    MJX step), `n_records` (records per segment; the simulator's), `simulator` (a
    `kdto.detumble.sim.Simulator` with `n_records`), `compare_cold` (also solve every replan
    state from the default guess, timing only), `max_replans` (None: no limit; 0 is the
    open-loop execution through the same machinery), `max_time` (s; default twice the first
    plan's T: no replan after it, the current plan runs to its end; a loop whose re-solves keep
    pushing the end out, as feedforward-only replanning at 4 Hz did, stops there).

    **Returns:** `ReplanResult`.  Bad arguments raise a `ValueError` naming the field before
    anything compiles.
    """
    from kdto.detumble import sim as S

    config = config or dt.DetumbleConfig()
    pl.validate_params(params)
    check_replan_args(dt_replan, min_horizon, num_segments, n_records, timestep,
                      float(params.T_max))  # fmt: skip
    if max_replans is not None and (
        isinstance(max_replans, bool) or not isinstance(max_replans, int) or max_replans < 0
    ):
        raise ValueError(f"replan: 'max_replans' must be None or an integer >= 0; got {max_replans!r}")  # fmt: skip
    if max_time is not None:
        _number("max_time", max_time, 0.0, open_lo=True)
    truth = _one_truth(truth)
    if initial is not None and (
        not isinstance(initial, Solution) or initial.num_segments != num_segments
    ):
        raise ValueError(f"replan: 'initial' must be a Solution on {num_segments} segments")
    if config.attitude != "euler" or config.joints:
        raise ValueError("replan: only the paper's Euler state without collocated joints is supported")  # fmt: skip
    sim = simulator or S.default_simulator(n_records)
    if sim.n_records != n_records:
        raise ValueError(f"replan: the simulator records {sim.n_records} per case, 'n_records' {n_records}")  # fmt: skip
    gains = gains or S.Gains()
    solver = solver or pl.DEFAULT_SOLVER
    ocp = dt.detumble_ocp(config)
    t_init = math.nan
    if initial is None:
        initial, t_init = _solve(
            ocp, params, num_segments, method, solver, dt.default_guess(params)
        )
        if int(initial.status) != RESULTS.converged:
            raise RuntimeError(f"replan: the initial plan did not converge ({_status(initial)})")
    sol, p = initial, params
    t_stop = 2.0 * float(initial.T) if max_time is None else float(max_time)
    rec, _ = _record(config, p, sol, "plan 0")
    plans = [rec]
    qpos = qvel = None  # the plan's own initial state
    t_sim, t_plan = 0.0, 0.0  # simulated time; time into the current plan
    out = {k: [] for k in ("t", "qpos", "qvel", "target")}
    keys = ("time", "solve", "it", "status", "T", "used", "cold", "cold_it", "proj")
    log_ = {k: [] for k in keys}
    while True:
        remaining = float(sol.T) - t_plan
        more = max_replans is None or len(log_["time"]) < max_replans
        more = more and t_sim + dt_replan < t_stop
        last = not more or remaining - dt_replan < min_horizon
        duration = remaining if last else dt_replan
        run = rec if t_plan == 0.0 else tail(rec, t_plan, sim.samples)
        r = execute(run, truth, simulator=sim, gains=gains, timestep=timestep, qpos0=qpos,
                    qvel0=qvel, duration=duration)  # fmt: skip
        first = 0 if not out["t"] else 1  # the segment's first record repeats the last one
        for k in ("qpos", "qvel"):
            out[k].append(np.asarray(r[k])[first:])
        out["t"].append(t_sim + np.asarray(r["t"])[first:])
        out["target"].append(
            np.stack([measure(sim, a, b)[0] for a, b in zip(r["qpos"][first:], r["qvel"][first:], strict=True)])
        )  # fmt: skip
        qpos, qvel = np.asarray(r["qpos"][-1]), np.asarray(r["qvel"][-1])
        t_sim += duration
        t_plan += duration
        if last:
            break
        s_raw, q_m = measure(sim, qpos, qvel)
        s_m = project(p, s_raw)
        q_m = np.asarray(_close(p.robot, jnp.asarray(q_m), jnp.asarray(s_m)))
        p_new = eqx.tree_at(lambda q: (q.s_ini, q.q_ini), p,
                            (jnp.asarray(s_m, p.s_ini.dtype), jnp.asarray(q_m, p.q_ini.dtype)))  # fmt: skip
        guess = shift(sol, jnp.asarray(t_plan, sol.T.dtype))
        new, el = _solve(ocp, p_new, num_segments, method, solver, guess)
        ok = int(new.status) == RESULTS.converged
        warm_it, warm_status = int(new.iterations.outer), int(new.status)
        cold = cold_it = None
        if compare_cold or not ok:
            c_sol, c_el = _solve(ocp, p_new, num_segments, method, solver,
                                 dt.default_guess(p_new))  # fmt: skip
            cold, cold_it = c_el, int(c_sol.iterations.outer)
            if not ok and int(c_sol.status) == RESULTS.converged:
                new, ok = c_sol, True
        log.info("  replan at t = %.3f s: %s, %.2f s (T %.3f s)%s", t_sim, pl._outcome(new), el,
                 float(new.T), "" if cold is None else f"; cold {cold:.2f} s")  # fmt: skip
        log_["time"].append(t_sim)
        log_["proj"].append(float(np.max(np.abs(s_m - s_raw))))
        log_["solve"].append(el)
        log_["it"].append(warm_it)
        log_["status"].append(warm_status)
        log_["T"].append(float(new.T))
        log_["used"].append(ok)
        log_["cold"].append(math.nan if cold is None else cold)
        log_["cold_it"].append(-1 if cold_it is None else cold_it)
        if ok:
            sol, p, t_plan = new, p_new, 0.0
            rec, _ = _record(config, p, sol, f"plan {len(log_['time'])}")
            plans.append(rec)
    fin = final_metrics(sim, qpos, qvel)
    a = lambda k, dtype=float: np.asarray(log_[k], dtype=dtype)
    return ReplanResult(
        t=np.concatenate(out["t"]), qpos=np.concatenate(out["qpos"]),
        qvel=np.concatenate(out["qvel"]), target=np.concatenate(out["target"]),
        residual_angular_velocity=fin["residual_angular_velocity"],
        residual_linear_velocity=fin["residual_linear_velocity"],
        base_attitude_disturbance=fin["base_attitude_disturbance"], duration=t_sim,
        replan_times=a("time"), solve_time_s=a("solve"), iterations=a("it", int),
        status=a("status", int), horizon_s=a("T"), used=a("used", bool),
        cold_solve_time_s=a("cold"), cold_iterations=a("cold_it", int), projection=a("proj"),
        initial_solve_time_s=t_init, plans=plans,
    )  # fmt: skip


def _status(sol) -> str:
    return RESULTS.describe(sol.status)


# -- open loop vs replanned on uncertain targets -----------------------------------------------


def _stats(v) -> dict:
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    if not v.size:
        return {"median": None, "max": None, "count": 0}
    return {"median": float(np.median(v)), "max": float(np.max(v)), "count": int(v.size)}


def compare(
    name: str = "paper-4.1",
    *,
    uncertainty=0.2,
    targets: int = 3,
    seed: int = 1,
    dt_replan: float = 0.5,
    min_horizon: float = 1.0,
    segments: int = 25,
    controllers: tuple = ("tracking", "feedforward"),
    timestep: float = 0.0025,
    n_records: int = 10,
    compare_cold: bool = True,
) -> dict:
    """The nominal plan of scenario `name`, executed open loop and replanned every `dt_replan`
    s on `targets` true targets (`sample_targets(..., seed, include_nominal=False)`), under
    each controller of `controllers`: `"tracking"` (`Gains()`, the one `kdto simulate` and
    `evaluate` use: feedforward + 5 Hz joint and target-pose PD) and `"feedforward"`
    (`Gains(bandwidth_hz=0)`: the plan's wrenches and the arms' inverse dynamics only, so the
    replanning is the only feedback).  Plus the proxy sensitivities (`sensitivity`) of the
    nominal plan.  Returns the JSON-ready document (`benchmarks/replan.py`, `kdto robust
    --replan`)."""
    from kdto.detumble import scenarios
    from kdto.detumble import sim as S
    from kdto.detumble.robust import sensitivity as SE
    from kdto.detumble.robust.samples import Uncertainty, sample_targets

    known = {"tracking": S.Gains(), "feedforward": S.Gains(bandwidth_hz=0.0)}
    bad = [c for c in controllers if c not in known]
    if bad or not controllers:
        raise ValueError(f"replan: 'controllers' must be among {sorted(known)}; got {controllers!r}")  # fmt: skip
    for field, v, lo in (("targets", targets, 1), ("seed", seed, 0)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"replan: '{field}' must be an integer >= {lo}; got {v!r}")
    check_replan_args(dt_replan, min_horizon, segments, n_records, timestep)
    u = uncertainty if isinstance(uncertainty, Uncertainty) else Uncertainty.level(uncertainty)
    sc = scenarios.get(name)
    if sc.batched:
        raise ValueError(f"replan: scenario '{name}' is a batch; pick a single-case scenario")
    p, config = sc.params, sc.config
    t_all = time.perf_counter()
    ocp = dt.detumble_ocp(config)
    solver = pl.DEFAULT_SOLVER
    guess = dt.default_guess(p)
    nom, first = _solve(ocp, p, segments, "hermite_simpson", solver, guess)
    nom, cold = _solve(ocp, p, segments, "hermite_simpson", solver, guess)  # compiled: timing
    if int(nom.status) != RESULTS.converged:
        raise RuntimeError(f"replan: the nominal plan did not converge ({_status(nom)})")
    rec, _ = _record(config, p, nom, "nominal")
    truths = sample_targets(p.robot.target, targets, u, seed, include_nominal=False)
    sim = S.Simulator(n_records=n_records)
    kw = dict(initial=nom, num_segments=segments, simulator=sim, n_records=n_records,
              timestep=timestep, min_horizon=min_horizon)  # fmt: skip
    doc = {"scenario": name, "uncertainty": u.as_dict(), "dt_replan_s": dt_replan,
           "min_horizon_s": min_horizon, "segments": segments, "targets": int(targets),
           "nominal_T_s": float(nom.T),
           "cold_solve_s": {"nominal_first_call_with_compile": first, "nominal": cold}}  # fmt: skip
    from kdto.detumble.robust.samples import nominal_samples

    cases, colds = [], []
    # The nominal target first: the zero-error control (what replanning does without a model
    # error), then the sampled true targets.
    runs = [("nominal (zero error)", nominal_samples(p.robot.target)[0])]
    runs += [(f"target {i}", truths[i]) for i in range(targets)]
    for j, (label, tr) in enumerate(runs):
        case = {"label": label, "mass_kg": float(tr.mass),
                "principal_moments_kg_m2": np.linalg.eigvalsh(np.asarray(tr.inertia)).tolist(),
                "com_offset_m": np.asarray(tr.com).tolist()}  # fmt: skip
        for cname in controllers:
            g = known[cname]
            log.info("%s, %s controller: open loop", label, cname)
            o = replan(p, tr, config, gains=g, max_replans=0, **kw)
            log.info("%s, %s controller: replanning every %.2f s", label, cname, dt_replan)
            r = replan(p, tr, config, gains=g, dt_replan=dt_replan,
                       compare_cold=compare_cold and j == 1, **kw)  # fmt: skip
            colds += [c for c in r.cold_solve_time_s.tolist() if math.isfinite(c)]
            case[cname] = {
                "open_loop": _summary(o),
                "replanned": {**_summary(r), "replans": r.num_replans,
                              "replans_used": int(np.sum(r.used)),
                              "replan_times_s": r.replan_times.tolist(),
                              "solve_time_s": r.solve_time_s.tolist(),
                              "iterations": r.iterations.tolist(),
                              "horizon_s": r.horizon_s.tolist(),
                              "cold_solve_time_s": [None if not math.isfinite(c) else c
                                                    for c in r.cold_solve_time_s.tolist()],
                              "cold_iterations": r.cold_iterations.tolist(),
                              "max_projection": float(np.max(r.projection, initial=0.0))},
            }  # fmt: skip
            log.info("  %s: open loop |w| %.2e |v| %.2e; replanned (%d) |w| %.2e |v| %.2e",
                     cname, o.residual_angular_velocity, o.residual_linear_velocity,
                     r.num_replans, r.residual_angular_velocity,
                     r.residual_linear_velocity)  # fmt: skip
        cases.append(case)
    doc["zero_error"] = cases[0]
    cases = cases[1:]
    doc["cases"] = cases
    for cname in controllers:
        o = [c[cname]["open_loop"] for c in cases]
        r = [c[cname]["replanned"] for c in cases]
        warm = [t for c in r for t in c["solve_time_s"]]
        its = [t for c in r for t in c["iterations"]]
        w_o = [c["residual_angular_velocity"] for c in o]
        w_r = [c["residual_angular_velocity"] for c in r]
        v_o = [c["residual_linear_velocity"] for c in o]
        v_r = [c["residual_linear_velocity"] for c in r]
        doc[cname] = {
            "open_loop": {"residual_angular_velocity": _stats(w_o),
                          "residual_linear_velocity": _stats(v_o),
                          "base_attitude_disturbance": _stats(
                              [c["base_attitude_disturbance"] for c in o])},
            "replanned": {"residual_angular_velocity": _stats(w_r),
                          "residual_linear_velocity": _stats(v_r),
                          "base_attitude_disturbance": _stats(
                              [c["base_attitude_disturbance"] for c in r]),
                          "replans": _stats([c["replans"] for c in r]),
                          "warm_solve_time_s": _stats(warm),
                          "warm_iterations": _stats(its)},
            "every_target_improved": bool(all(a < b for a, b in zip(w_r, w_o, strict=True))
                                          and all(a < b for a, b in zip(v_r, v_o, strict=True))),
            "max_residual_ratio_open_over_replanned": {
                "angular": max(w_o) / max(max(w_r), 1e-300),
                "linear": max(v_o) / max(max(v_r), 1e-300)},
        }  # fmt: skip
    doc["cold_solve_s"]["replan_states"] = _stats(colds)
    sens = SE.residual_sensitivity(rec, p.robot.target, truths[0], u)
    doc["sensitivity"] = sens.as_dict()
    doc["meta"] = {
        "total_wall_time_s": time.perf_counter() - t_all, "timestep_bound_s": timestep,
        "n_records_per_segment": n_records, "seed": seed,
        "solve_times": "wall clock of kdto.solve (compiled), block_until_ready",
        "controllers": {"tracking": "Gains(): feedforward + 5 Hz joint and target-pose PD",
                        "feedforward": "Gains(bandwidth_hz=0): feedforward only"},
    }  # fmt: skip
    return doc


def _summary(r: ReplanResult) -> dict:
    return {
        "residual_angular_velocity": r.residual_angular_velocity,
        "residual_linear_velocity": r.residual_linear_velocity,
        "base_attitude_disturbance": r.base_attitude_disturbance,
        "duration_s": r.duration,
    }
