r"""Physical cross-check: execute a detumbling plan on the full free-floating system in MJX.

The planner (`kdto.detumble.plan`) works in the base frame $\Sigma_0$, treats it as inertial in
the target dynamics, and predicts the base motion from momentum conservation.  Here the plan is
executed on the whole multibody system of `kdto/detumble/models/dual_arm_space_robot.xml` (free
base, two 7-DOF arms, a free target welded to both tool tips, zero gravity, RK4) and the base
disturbance is measured.

**Input**: `kdto.detumble.record.PlanRecord`s, what the planner hands over
(`kdto.detumble.plan.record`: dense joint and target samples, wrenches, masses and inertias,
the planner's predictions); `load_plan` reads them from a plan file (`kdto solve`'s JSON).

**Initial state** (consistent with the plan): base at rest at the origin with identity attitude
(so $\Sigma_0$ = world at t = 0); arms at the planned $q(0)$, $\dot q(0)$; target at $s_{ini}$:
position $p$, attitude $R = R_z R_y R_x(\psi)$, free-joint velocity = world linear velocity and
body-frame angular velocity $R^T N(\psi)\dot\psi$.  The welds then hold at position and
velocity level (`initial_weld_violation`), and the system carries the momentum of the grasped
tumbling target plus the moving arms.

**Grasp.**  The welds use `WELD_SOLREF` / `WELD_SOLIMP` (time constant 5 ms, impedance
0.99-0.999) instead of the MJCF's defaults (20 ms, 0.9-0.95): with those, the wrist (last link 2
kg, 0.003 kg m^2) turns by ~0.1 rad against the target under the planned torques, a grasp far
softer than the rigid one the planner assumes.

**Controller** (one function drives MJX and the C engine), arm k, joints $q_k$:

$$\tau_k = \underbrace{M_{k,:}\,a_{ff} + b_k + J_k^T F_k}_{\text{feedforward}}
 + M_{kk}\big(\omega^2 e_k + 2\zeta\omega\,\dot e_k\big) + J_k^T \Delta F_k,$$

- $J_k^T F_k$: the torque with which tip k applies the planned wrench $F_k$ (eq. 21; rotated
  from $\Sigma_0$ to the world with the measured base attitude) to the target.  The target
  pushes back with $-F_k$, so the joints add $+J_k^T F_k$; $J_k$ is the world-frame Jacobian of
  the tool-tip site (`mjx.jac` / `mj_jacSite`, arm columns, point = the grasp point).
- $M_{k,:}a_{ff} + b_k$: the arm rows of MuJoCo's mass matrix and bias forces at the current
  state (the arm's own inverse dynamics), $a_{ff}$ = the planned $\ddot q_d$ on the arm rows and
  the base acceleration measured over the last step on the base rows.
- Joint PD, $e_k = q_{d,k} - q_k$, through the arm's joint-space inertia $M_{kk}$, and a PD on
  the target's pose relative to the base (position and rotation-vector error against the planned
  $s(t)$, twist error), $\Delta F_t = M_t(\omega^2 e_x + 2\zeta\omega\dot e_x)$ with the target's
  spatial inertia, split between the grasps without internal force
  (`kdto.detumble.target.min_norm_split`).  Together they give every mode of the closed chain the stiffness
  $\omega^2$ times its own inertia: the arms' (self-motion) and the target's (its motion, which
  the light wrists alone could not hold: at the initial configuration the arms' inertia gives the
  target's roll about the grasp axis less than 1 % of $\omega$).
- Gains (`Gains`): $f = 5$ Hz, $\zeta = 1$ (no overshoot): $\omega\Delta t \approx 0.06$, far
  below RK4's stability limit (2.8) and the Nyquist limit ($\pi$), and well inside the welds'
  own bandwidth (5 ms); fast enough that the plan's non-inertial corrections (the base
  accelerates and turns under the target) leave ~1e-4 rad of tracking error.  Higher gains make
  the joint torques chatter against the soft welds (at 10-20 Hz the torque peaks triple).

$q_d, \dot q_d$ and the target's pose are cubic-Hermite interpolants of the dense plan samples;
$\ddot q_d$, $F_k$ and velocities are linear.  The plan's wrenches have kinks at the mesh nodes
(every T/segments, ~11 Hz for paper-4.1 at 50 segments), which shows as a small ripple in the
torques.  Each case is integrated with N steps of $\Delta t = T/N \le$ the model's time step, so
it ends exactly at its T.

**Recorded** at `n_records + 1` instants: qpos, qvel, qacc, motor torques, the joint targets, the
weld rows' `efc_pos` / `efc_force`, each weld's wrench on the target, and the total linear and
angular momentum about the world origin ($\sum m_i v_i$, $\sum I_i\omega_i + x_i\times m_i v_i$).
`analyze` turns them into the base pose (position, z-y-x Euler angles, rotation angle) and twist
(base coordinates, like the planner's), the target relative to the base, the arms' wrench on
the base, $M_d$ (eq. 32, $w_p = w_o = 1$), residual velocities, tracking errors, weld violation,
momentum drift, and the planner's predictions side by side.

Units are SI; run JAX in float64 (the CLI and the tests enable it).
"""

from __future__ import annotations

import logging
import math
import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from kdto import io as _io
from kdto.detumble import models, pipeline
from kdto.detumble import record as plan_record
from kdto.detumble import rotations as rot
from kdto.detumble.record import PlanRecord, load_plan
from kdto.detumble.sim import engine as E
from kdto.detumble.sim import figures as F
from kdto.detumble.sim.engine import OFF, Gains, momentum

log = logging.getLogger("kdto")

__all__ = [
    "Gains",
    "Simulator",
    "default_simulator",
    "initial_state",
    "simulate",
    "simulate_scenario",
    "simulate_free",
    "load_plan",
    "mass_properties",
    "analyze",
    "momentum",
    "OFF",
    "WELD_SOLREF",
    "WELD_SOLIMP",
]


# A stiff grasp: the MJCF's default welds (solref 0.02 s, solimp 0.9-0.95) let the wrist, whose
# last link weighs 2 kg with 0.003 kg m^2, turn by ~0.1 rad against the target under the planned
# torques; these keep the weld within ~1e-6 m and ~2e-3 rad.
WELD_SOLREF = (0.005, 1.0)
WELD_SOLIMP = (0.99, 0.999, 0.001, 0.5, 2.0)


class Simulator:
    """The MJCF model compiled for MuJoCo and MJX, and the jitted, vmapped rollout.

    **Arguments:**

    - `path`: the MJCF file (default: the packaged dual-arm space robot).
    - `n_records`: records per case (plus one at the end).
    - `samples`: plan samples per case; plans are resampled onto this many uniform samples.
    - `weld_solref`, `weld_solimp`: the grasp welds' impedance (None keeps the MJCF's).

    `n_records` and `samples` fix every array shape but the batch size, so the rollout compiles
    once per batch size (one MJX compile takes ~30 s on a 2-core CPU; the persistent compilation
    cache keeps it).  `default_simulator()` shares one instance across callers.  Time steps below
    above half the welds' time constant make MuJoCo clamp it to two steps (softer welds).
    """

    def __init__(
        self, path=None, n_records: int = 200, samples: int = 1001, weld_solref=WELD_SOLREF,
        weld_solimp=WELD_SOLIMP,
    ):  # fmt: skip
        self.path = models.model_path(path)
        self.samples = int(samples)
        self.weld = (weld_solref, weld_solimp)
        self.mj_model = self._load()
        self.ix = E.index(self.mj_model)
        self.n_records = int(n_records)
        self._mx = self._d0 = None
        self._sizes: set[int] = set()
        # A rollout runs in `_RUNS` calls of one compiled function (progress between them).
        self._start = jax.jit(jax.vmap(lambda d0, c: E.rollout_start(self.ix, d0, c), (None, 0)))
        self._records = jax.jit(
            jax.vmap(
                lambda mx, carry, c, js: E.rollout_records(
                    self.ix, self.n_records, mx, carry, c, js
                ),
                (None, 0, 0, None),
            )
        )

    def _load(self):
        m = models.load_mujoco(self.path)
        if self.weld[0] is not None:
            m.eq_solref[:] = self.weld[0]
        if self.weld[1] is not None:
            m.eq_solimp[:] = self.weld[1]
        return m

    def mjx_model(self):
        if self._mx is None:
            mjx = E.load_mjx()
            self._mx = mjx.put_model(self.mj_model)
            self._d0 = mjx.make_data(self._mx)
        return self._mx, self._d0

    def case_model(self, props: dict):
        """A copy of the MjModel with the base and target mass properties of `props`
        (`base_mass`, `base_inertia`, `target_mass`, `target_inertia`, diagonals) and the
        derived constants recomputed (`mj_setConst`)."""
        import mujoco

        m = self._load()
        for b, key in ((self.ix.base_body, "base"), (self.ix.target_body, "target")):
            m.body_mass[b] = props[f"{key}_mass"]
            m.body_inertia[b] = props[f"{key}_inertia"]
        mujoco.mj_setConst(m, mujoco.MjData(m))
        return m

    def rollout(self, cases: list[E.Case], progress: bool = False):
        """Run a batch of prepared cases in MJX; returns the stacked records (numpy).  With
        `progress`, a tqdm bar on stderr counts the records as the rollout makes them (the
        compile before them is logged on the "kdto" logger)."""
        mx, d0 = self.mjx_model()
        batch = jax.tree_util.tree_map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *cases)
        if len(cases) not in self._sizes:
            self._sizes.add(len(cases))
            log.info(
                "kdto: MJX rollout of %d case(s): compiling (first call for this batch size; "
                "about 30 s on 2 cores, kept by the persistent compilation cache)", len(cases),
            )  # fmt: skip
        total = self.n_records + 1
        length = -(-total // _RUNS)
        carry, runs = self._start(d0, batch), []
        with _rollout_bar(progress, total, len(cases)) as report:
            for a in range(0, total, length):
                carry, recs = self._records(mx, carry, batch, jnp.arange(a, a + length))
                runs.append(jax.block_until_ready(recs))
                report(min(a + length, total))
        return jax.tree_util.tree_map(
            lambda *r: np.concatenate([np.asarray(x) for x in r], axis=1)[:, :total], *runs
        )

    def lower(self, cases: list[E.Case]):
        """The lowered run of `rollout` (its compiled function, for inspection)."""
        mx, d0 = self.mjx_model()
        batch = jax.tree_util.tree_map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *cases)
        length = -(-(self.n_records + 1) // _RUNS)
        return self._records.lower(mx, self._start(d0, batch), batch, jnp.arange(length))


#: Calls a rollout is split into, for its progress bar (each about 1/10 of the records).
_RUNS = 10


class _rollout_bar:
    """`Simulator.rollout`'s progress: a tqdm bar of records when on; the context's value is
    the `report(done)` to call after each run (a no-op when off)."""

    def __init__(self, on: bool, total: int, cases: int):
        self.on, self.total, self.cases = bool(on), total, cases

    def __enter__(self):
        if not self.on:
            return lambda done: None
        from tqdm import tqdm

        self.bar = tqdm(
            total=self.total, desc=f"  MJX rollout, {self.cases} case(s)", unit="record",
            file=sys.stderr, dynamic_ncols=True,
        )  # fmt: skip
        return lambda done: self.bar.update(done - self.bar.n)

    def __exit__(self, *exc):
        if self.on:
            self.bar.close()


_DEFAULT: dict = {}


def default_simulator(n_records: int = 200) -> Simulator:
    if n_records not in _DEFAULT:
        _DEFAULT[n_records] = Simulator(n_records=n_records)
    return _DEFAULT[n_records]


# -- cases from plan records ---------------------------------------------------------------------


def _as_record(case, where: str | None = None) -> PlanRecord:
    """A `PlanRecord`; a plan case dict (as `kdto.detumble.plan.plan_json` builds it or a
    file holds it) goes through the plan reader, `kdto.detumble.record.from_json`."""
    return case if isinstance(case, PlanRecord) else plan_record.from_json(case, where)


def mass_properties(case, mj_model=None) -> dict:
    """Base and target mass and principal inertia of a plan (`base_mass`, `base_inertia`,
    `target_mass`, `target_inertia`): a `PlanRecord`'s own; for a plan case dict, what the plan
    reader gives it (`kdto.detumble.record.masses_from_json`: older files without inertias
    default to their scenario's or to `mj_model`'s, the MJCF's)."""
    if isinstance(case, PlanRecord):
        return case.mass_properties
    m = plan_record.masses_from_json(case, mj_model=mj_model)
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in m.items()}


def initial_state(case, mj_model, ix: E.Index | None = None):
    """(qpos, qvel) consistent with the plan (a `PlanRecord`) at t = 0 (see the module
    docstring)."""
    case = _as_record(case)
    ix = ix or E.index(mj_model)
    s = np.asarray(case.s_ini, dtype=float)
    psi = jnp.asarray(s[3:6])
    R = np.asarray(rot.euler_zyx_to_matrix(psi))
    omega = np.asarray(rot.angular_velocity(psi, jnp.asarray(s[9:12])))
    qpos = np.array(mj_model.qpos0, dtype=float)
    qvel = np.zeros(mj_model.nv)
    b = mj_model.jnt_qposadr[mj_model.body_jntadr[ix.base_body]]
    qpos[b : b + 7] = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    qpos[list(ix.arm_qpos)] = case.q[0]
    qvel[list(ix.arm_dof)] = case.qdot[0]
    qpos[list(ix.target_qpos)] = np.concatenate([s[:3], np.asarray(rot.euler_zyx_to_quat(psi))])
    qvel[list(ix.target_dof)] = np.concatenate([s[6:9], R.T @ omega])
    return qpos, qvel


def _traj(case: PlanRecord, K: int) -> E.Traj:
    """The plan's joint trajectory, wrenches and target states on K uniform samples over
    [0, T] (resampled with the controller's own interpolation unless the dense grid already is
    that grid), so that plans of any mesh share one compiled rollout."""
    keys = (case.q, case.qdot, case.qddot, case.controls, case.states)
    tr = E.Traj(np.asarray(case.t, dtype=float), *(np.asarray(a, dtype=float) for a in keys),
                T=np.asarray(float(case.T)))  # fmt: skip
    tk = np.linspace(0.0, float(tr.t[-1]), K)
    if tr.t.shape == tk.shape and np.allclose(tr.t, tk, rtol=0, atol=1e-12):
        return tr
    tr_j = jax.tree_util.tree_map(jnp.asarray, tr)
    out = jax.vmap(lambda t: E.interp(tr_j, t))(jnp.asarray(tk))
    return E.Traj(tk, *(np.asarray(a) for a in out), T=tr.T)


def _gains(g: Gains) -> Gains:
    return jax.tree_util.tree_map(lambda x: np.asarray(float(x)), g)


def _prepare(sim: Simulator, case, props, gains, timestep, K, qpos0=None, qvel0=None, T=None):
    n = sim.n_records
    m = sim.case_model(props)
    if case is None:  # an unplanned (free) motion of duration T
        traj = E.Traj(*(np.zeros((K, w)) for w in (1, 14, 14, 14, 12, 12)), T=np.asarray(T))
        traj = eqx.tree_at(lambda tr: tr.t, traj, np.linspace(0.0, T, K))
    else:
        case = _as_record(case)
        traj = _traj(case, K)
        qpos_p, qvel_p = initial_state(case, m, sim.ix)
        qpos0 = qpos_p if qpos0 is None else qpos0
        qvel0 = qvel_p if qvel0 is None else qvel0
    T = float(traj.T)
    every = max(1, math.ceil(T / (timestep * n) - 1e-9))
    fields = {k: np.array(getattr(m, k), dtype=float) for k in E.FIELDS}
    c = E.Case(traj, _gains(gains), np.asarray(qpos0, float), np.asarray(qvel0, float),
              np.asarray(T / (n * every)), np.asarray(every), fields)  # fmt: skip
    return c, m


# -- analysis -------------------------------------------------------------------------------------


# The recorded samples are post-processed on the host: the NumPy section of
# kdto.detumble.rotations.
_mv, _mtv = rot.np_rotate, rot.np_rotate_inverse


def _interp_rows(t, ts, ys):
    ys = np.asarray(ys, dtype=float)
    return np.stack([np.interp(t, ts, ys[:, i]) for i in range(ys.shape[1])], 1)


def _disturbance(pos, euler):
    dp, do = float(np.linalg.norm(pos)), float(np.linalg.norm(euler))
    return {"position_disturbance_m": pos, "attitude_disturbance_rad": euler, "M_d": dp + do,
            "M_d_position": dp, "M_d_attitude": do}  # fmt: skip


def analyze(
    rec: dict, case: PlanRecord | None, props: dict, sim: Simulator, engine: str, c: E.Case
):
    """Turn one case's records into the reported quantities (JSON-ready, SI units; base
    velocities in base coordinates, the target relative to the base in $\\Sigma_0$ like the
    plan, M_d by eq. 32 with w_p = w_o = 1)."""
    ix, m = sim.ix, sim.mj_model
    qpos, qvel, qacc, t = rec["qpos"], rec["qvel"], rec["qacc"], rec["t"]
    b0 = m.jnt_qposadr[m.body_jntadr[ix.base_body]]
    bd, td = list(ix.base_dof), list(ix.target_dof)
    pb, Rb = qpos[:, b0 : b0 + 3], rot.np_quat_to_matrix(qpos[:, b0 + 3 : b0 + 7])
    tq = list(ix.target_qpos)
    pt, Rt = qpos[:, tq[:3]], rot.np_quat_to_matrix(qpos[:, tq[3:]])
    vb_w, wb = qvel[:, bd[:3]], qvel[:, bd[3:]]
    wb_w, vt_w, wt_w = _mv(Rb, wb), qvel[:, td[:3]], _mv(Rt, qvel[:, td[3:]])
    r = pt - pb
    p_rel, R_rel = _mtv(Rb, r), np.einsum("tji,tjk->tik", Rb, Rt)
    v_rel = _mtv(Rb, vt_w - vb_w - np.cross(wb_w, r))
    w_rel = _mtv(Rb, wt_w - wb_w)
    euler_b = rot.np_matrix_to_euler_zyx(Rb)
    # the wrench the arms exert on the base, about its CoM, in base coordinates
    Ib = np.diag(props["base_inertia"])
    f_base = props["base_mass"] * _mtv(Rb, qacc[:, bd[:3]])
    tau_base = _mv(Ib, qacc[:, bd[3:]]) + np.cross(wb, _mv(Ib, wb))
    # each weld's wrench on the target, about its grasp point, in Sigma_0
    W = []
    for k in range(2):
        f, tc = rec["target_wrench"][:, k, :3], _mv(Rt, rec["target_wrench"][:, k, 3:])
        g = _mv(Rt, np.asarray(m.site_pos[ix.grasp_site[k]]))
        W.append(np.concatenate([_mtv(Rb, f), _mtv(Rb, tc - np.cross(g, f))], 1))
    q = qpos[:, list(ix.arm_qpos)]
    ep = rec["efc_pos"].reshape(-1, 2, 6)
    viol_p = np.linalg.norm(ep[..., :3], axis=-1)
    viol_r = 2 * np.arcsin(np.clip(np.linalg.norm(ep[..., 3:], axis=-1), 0, 1))
    P, L = rec["momentum"][:, :3], rec["momentum"][:, 3:]
    dP, dL = np.linalg.norm(P - P[0], axis=1).max(), np.linalg.norm(L - L[0], axis=1).max()
    out = {
        "scenario": case.scenario if case else None,
        "label": case.label if case else None,
        "engine": engine,
        "T_s": float(c.traj.T),
        "timestep_s": float(c.timestep),
        "steps": int(c.record_every) * sim.n_records,
        "gains": {k: float(v) for k, v in vars(c.gains).items()},
        "mass_properties": props,
        "t_s": t,
        "base_position_m": pb,
        "base_euler_rad": euler_b,
        "base_rotation_angle_rad": rot.np_quat_angle(qpos[:, b0 + 3 : b0 + 7]),
        "base_linear_velocity_m_s": _mtv(Rb, vb_w),
        "base_angular_velocity_rad_s": wb,
        "base_disturbance_wrench": {"force_N": f_base, "torque_N_m": tau_base},
        "target_relative": {"position_m": p_rel, "euler_rad": rot.np_matrix_to_euler_zyx(R_rel),
                            "linear_velocity_m_s": v_rel, "angular_velocity_rad_s": w_rel},
        "joints": {"q_rad": q, "q_des_rad": rec["q_des"],
                   "torque_N_m": rec["ctrl"][:, list(ix.ctrl_of_joint)]},
        "welds": {"efc_pos": rec["efc_pos"], "efc_force": rec["efc_force"],
                  "violation_position_m": viol_p, "violation_rotation_rad": viol_r,
                  "wrench_on_target": np.stack(W, 1)},
        "momentum": {"linear_N_s": P, "angular_N_m_s": L},
        "qpos": qpos,
        **_disturbance(pb[-1], euler_b[-1]),
        "target_residual_velocity_m_s": float(np.linalg.norm(v_rel[-1])),
        "target_residual_angular_velocity_rad_s": float(np.linalg.norm(w_rel[-1])),
        "target_initial_velocity_m_s": float(np.linalg.norm(v_rel[0])),
        "base_residual_angular_velocity_rad_s": wb[-1],
        "initial_weld_violation": {"position_m": float(viol_p[0].max()),
                                   "rotation_rad": float(viol_r[0].max())},
        "max_weld_violation": {"position_m": float(viol_p.max()),
                               "rotation_rad": float(viol_r.max())},
        "momentum_drift": {"linear": float(dP), "angular": float(dL),
                           "linear_relative": float(dP / max(np.linalg.norm(P[0]), 1e-12)),
                           "angular_relative": float(dL / max(np.linalg.norm(L[0]), 1e-12))},
    }  # fmt: skip
    if case is None:
        return out
    e = q - rec["q_des"]
    s_plan = _interp_rows(t, case.t, case.states)
    out["tracking"] = {
        "joint_max_rad": float(np.abs(e).max()),
        "joint_rms_rad": float(np.sqrt(np.mean(e**2))),
        "joint_rate_max_rad_s": float(np.abs(qvel[:, list(ix.arm_dof)] - rec["qdot_des"]).max()),
        "target_position_max_m": float(np.linalg.norm(p_rel - s_plan[:, :3], axis=1).max()),
        "target_attitude_max_rad": float(
            np.abs(rot.np_matrix_to_euler_zyx(R_rel) - s_plan[:, 3:6]).max()
        ),
    }
    for rigid, name in ((False, "predicted"), (True, "predicted_rigid")):
        series = plan_record.prediction_series(case, rigid=rigid)
        if series is None:
            continue
        out[name] = _disturbance(series["position_m"][-1], series["euler_rad"][-1])
        out[name]["base_residual_angular_velocity_rad_s"] = series["angular_velocity_rad_s"][-1]
        if not rigid:
            out["predicted_series"] = series
    if "predicted" in out:
        p = out["predicted"]
        da = out["attitude_disturbance_rad"] - p["attitude_disturbance_rad"]
        out["difference"] = {
            "position_disturbance_m": out["position_disturbance_m"] - p["position_disturbance_m"],
            "attitude_disturbance_rad": da,
            "M_d": out["M_d"] - p["M_d"],
            "attitude_relative": float(np.linalg.norm(da) / max(p["M_d_attitude"], 1e-12)),
        }
    if case.disturbance_wrench is not None:
        dw = case.disturbance_wrench
        out["planned_disturbance_wrench"] = {"t_s": case.t, "force_N": dw[:, :3],
                                             "torque_N_m": dw[:, 3:]}  # fmt: skip
    return out


# -- public entry points --------------------------------------------------------------------------


def _as_records(plan) -> tuple[list[PlanRecord], bool]:
    """(records, batched) of `simulate`'s `plan` argument."""
    if isinstance(plan, PlanRecord):
        return [plan], False
    if isinstance(plan, dict) and "cases" in plan:
        plan_record.check_schema(plan, "plan")
        cases = list(plan["cases"])
        return [_as_record(c, f"plan case {i}") for i, c in enumerate(cases)], True
    if isinstance(plan, dict):
        return [_as_record(plan)], False
    return [_as_record(c, f"plan case {i}") for i, c in enumerate(plan)], True


def simulate(
    plan,
    *,
    engine: str = "mjx",
    gains: Gains | None = None,
    timestep: float | None = None,
    n_records: int = 200,
    mass_properties: list[dict] | None = None,
    simulator: Simulator | None = None,
    progress: bool = False,
):
    """Execute planned detumbling manoeuvres on the full free-floating system.

    **Arguments:**

    - `plan`: a `kdto.detumble.record.PlanRecord` (`kdto.detumble.plan.record`, or
      `load_plan` of a file), a list of them, or the same as plan case dictionaries
      (`kdto.detumble.plan.plan_json`; a batch result `{"scenario": ..., "cases": [...]}`),
      which go through the plan reader `kdto.detumble.record.from_json`.  A list or batch runs
      as one jitted `vmap` in MJX.
    - `engine`: `"mjx"` or `"mujoco"` (the C engine, `mj_step` in a Python loop, case by case).
    - `gains`: `Gains` (default: 20 Hz bandwidth, damping ratio 1, full feedforward).
    - `timestep`: upper bound of the step (s); default the model's 0.002 s.  Each case uses
      $T/N \\le$ `timestep` so that it ends at its own $T$.
    - `n_records`: records per case (plus one at the end); static, changing it recompiles.
    - `mass_properties`: per case, override base/target mass and inertia (see
      `mass_properties`); default each plan's own.
    - `simulator`: a `Simulator` to reuse (default: a shared one).
    - `progress`: `True` shows a tqdm bar of the MJX records on stderr (default `False`).

    **Returns:** the `analyze` dictionary of each case (a list for a list or batch input).
    """
    cases, batched = _as_records(plan)
    if engine not in ("mjx", "mujoco"):
        raise ValueError(f"engine must be 'mjx' or 'mujoco', got {engine!r}")
    sim = simulator or default_simulator(n_records)
    gains = gains or Gains()
    dt = float(timestep or sim.mj_model.opt.timestep)
    K = sim.samples
    props = mass_properties or [c.mass_properties for c in cases]
    prepared = [_prepare(sim, c, p, gains, dt, K) for c, p in zip(cases, props, strict=True)]
    if engine == "mjx":
        recs = sim.rollout([c for c, _ in prepared], progress=progress)
        recs = [jax.tree_util.tree_map(lambda a, i=i: a[i], recs) for i in range(len(cases))]
    else:
        recs = [E.cpu_rollout(sim.ix, sim.n_records, c, m) for c, m in prepared]
    out = [
        analyze(r, case, p, sim, engine, c)
        for r, case, p, (c, _) in zip(recs, cases, props, prepared, strict=True)
    ]
    return out if batched else out[0]


def simulate_free(
    qpos, qvel, duration: float, timesteps, *, engine: str = "mjx", gains: Gains = OFF,
    simulator: Simulator | None = None,
) -> list[dict]:  # fmt: skip
    """The system from (`qpos`, `qvel`) for `duration` s with every motor off (default `OFF`),
    once per time step bound in `timesteps` (one vmapped MJX batch); the `analyze` dictionary of
    each (momentum drift, weld violation, trajectories)."""
    sim = simulator or default_simulator()
    props = {
        k: np.asarray(v).tolist() for k, v in plan_record.mjcf_mass_properties(sim.mj_model).items()
    }
    prepared = [
        _prepare(sim, None, props, gains, float(dt), sim.samples, qpos, qvel, T=float(duration))
        for dt in timesteps
    ]
    if engine == "mjx":
        recs = sim.rollout([c for c, _ in prepared])
        recs = [jax.tree_util.tree_map(lambda a, i=i: a[i], recs) for i in range(len(prepared))]
    else:
        recs = [E.cpu_rollout(sim.ix, sim.n_records, c, m) for c, m in prepared]
    return [
        analyze(r, None, props, sim, engine, c) for r, (c, _) in zip(recs, prepared, strict=True)
    ]


def _summary(r: dict) -> dict:
    keys = (
        "position_disturbance_m", "attitude_disturbance_rad", "M_d", "M_d_position",
        "M_d_attitude", "target_residual_velocity_m_s", "target_residual_angular_velocity_rad_s",
        "momentum_drift", "max_weld_violation",
    )  # fmt: skip
    return {k: r[k] for k in keys}


def _cpu_reference(mjx_r: dict, cpu_r: dict) -> dict:
    out = {"engine": "mujoco", **_summary(cpu_r)}
    out["max_qpos_difference"] = float(np.abs(np.asarray(mjx_r["qpos"]) - cpu_r["qpos"]).max())
    out["attitude_disturbance_difference_rad"] = (
        np.asarray(mjx_r["attitude_disturbance_rad"]) - cpu_r["attitude_disturbance_rad"]
    )
    return out


def simulate_scenario(
    name: str, out="results", segments: int = 50, render: bool = True, progress: bool = False
) -> list[Path]:
    """Simulate every case of a planned scenario and write `out/NAME.sim.json` and figures.

    Reads `out/NAME.json` (`load_plan`; planned first with
    `kdto.detumble.pipeline.solve_scenario` if absent), runs every
    case in one vmapped MJX batch and the first case again on the C engine (`cpu_reference`),
    and for `paper-table4` also the nominal plan on the 0 / 10 / 20 % heavier targets
    (`replay_nominal`, the paper's Fig. 9).  Figures (mirroring the paper's Figs. 6, 9, 15) go to
    `out/figures/`, with snapshots (Fig. 4) and a GIF when a headless GL backend works.
    `progress` shows the MJX rollouts' bars (`simulate`).  Returns the written paths.
    """
    out = Path(out)
    src = out / f"{name}.json"
    if not src.exists():
        pipeline.solve_scenario(name, segments=segments, out=out)
    cases, batched = load_plan(src)
    t0 = time.perf_counter()
    results = simulate(cases, progress=progress)
    wall = time.perf_counter() - t0
    results[0]["cpu_reference"] = _cpu_reference(results[0], simulate(cases[0], engine="mujoco"))
    doc = {"scenario": name, "engine": "mjx", "wall_time_s": wall}
    if name == "paper-table4" and batched:
        # The nominal plan executed with each case's masses.
        props = [c.mass_properties for c in cases]
        rep = simulate([cases[0]] * len(cases), mass_properties=props, progress=progress)
        doc["replay_nominal"] = [
            {"label": c.label, **_summary(r), "t_s": r["t_s"],
             "base_disturbance_wrench": r["base_disturbance_wrench"]}
            for c, r in zip(cases, rep, strict=True)
        ]  # fmt: skip
    stored = [{k: v for k, v in r.items() if k != "predicted_series"} for r in results]
    if batched:
        doc["cases"] = stored
    else:
        doc.update(stored[0])
    paths = [_io.write_json(out / f"{name}.sim.json", doc)]
    _print_table(name, results)
    try:
        paths += F.figures(name, results, doc, out)
        paths += F.pair_figure(name, results[0], out)
    except Exception as e:  # a figure must never lose the JSON
        print(f"kdto: simulation figures for {name} failed: {e}", file=sys.stderr)
    if render:
        paths += F.render_snapshots(results[0], out / "figures" / f"{name}_sim")
    return paths


def _print_table(name, results):
    print(f"kdto simulate {name}: MJX, {results[0]['steps']} steps per case")
    print("case | M_d sim | M_d pred | att. dist. sim [rad] | att. dist. pred [rad] | v_res [m/s]")
    f3 = lambda a: "[" + ", ".join(f"{x:.4f}" for x in np.asarray(a)) + "]"
    for r in results:
        p = r.get("predicted", {})
        att_p = p.get("attitude_disturbance_rad", [math.nan] * 3)
        print(
            f"{r.get('label') or r.get('scenario')} | {r['M_d']:.4f} | {p.get('M_d', math.nan):.4f}"
            f" | {f3(r['attitude_disturbance_rad'])} | {f3(att_p)}"
            f" | {r['target_residual_velocity_m_s']:.2e}"
        )
