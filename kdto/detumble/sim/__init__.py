r"""Physical cross-check: execute a detumbling plan on the full free-floating system in MJX.

The planner (`kdto.detumble.plan`) works in the base frame $\Sigma_0$, treats it as inertial in the target
dynamics, and predicts the base motion from momentum conservation.  Here the plan is executed on
the whole multibody system of `kdto/models/dual_arm_space_robot.xml` (free base, two 7-DOF arms,
a free target welded to both tool tips, zero gravity, RK4) and the base disturbance is measured.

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

import math
import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from kdto import _io
from kdto.detumble import models
from kdto.detumble.sim import engine as E
from kdto.detumble.sim import figures as F
from kdto.detumble.sim.engine import OFF, Gains, momentum

__all__ = [
    "Gains",
    "Simulator",
    "default_simulator",
    "initial_state",
    "simulate",
    "simulate_scenario",
    "simulate_free",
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
        self._fn = jax.jit(
            jax.vmap(
                lambda mx, d0, c: E.rollout(self.ix, self.n_records, mx, d0, c), (None, None, 0)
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

    def rollout(self, cases: list[E.Case]):
        """Run a batch of prepared cases in MJX; returns the stacked records (numpy)."""
        mx, d0 = self.mjx_model()
        batch = jax.tree_util.tree_map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *cases)
        out = self._fn(mx, d0, batch)
        return jax.tree_util.tree_map(np.asarray, jax.block_until_ready(out))

    def lower(self, cases: list[E.Case]):
        mx, d0 = self.mjx_model()
        batch = jax.tree_util.tree_map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *cases)
        return self._fn.lower(mx, d0, batch)


_DEFAULT: dict = {}


def default_simulator(n_records: int = 200) -> Simulator:
    if n_records not in _DEFAULT:
        _DEFAULT[n_records] = Simulator(n_records=n_records)
    return _DEFAULT[n_records]


# -- cases from plan dictionaries -----------------------------------------------------------------


def _diag(x):
    a = np.asarray(x, dtype=float)
    return np.diag(a) if a.ndim == 2 else np.broadcast_to(a, (3,)).copy()


def mass_properties(case: dict, mj_model=None) -> dict:
    """Base and target mass and principal inertia of a plan case: from `problem` (masses, and
    inertias where present), else the inertias of the named scenario's case with these masses,
    else the MJCF's."""
    import mujoco

    m = mj_model or models.load_mujoco()
    bid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)
    prob = case.get("problem", {})
    out = {}
    for key in ("base", "target"):
        out[f"{key}_mass"] = float(prob.get(f"{key}_mass_kg", m.body_mass[bid(key)]))
        inert = prob.get(f"{key}_inertia_kg_m2")
        out[f"{key}_inertia"] = None if inert is None else _diag(inert)
    if out["base_inertia"] is None or out["target_inertia"] is None:
        found = _scenario_inertia(case, out)
        for key in ("base", "target"):
            if out[f"{key}_inertia"] is None:
                default = np.array(m.body_inertia[bid(key)])
                if found is not None:
                    out[f"{key}_inertia"] = found[key]
                elif math.isclose(out[f"{key}_mass"], m.body_mass[bid(key)]):
                    out[f"{key}_inertia"] = default
                else:
                    raise ValueError(
                        f"plan case {case.get('label')!r}: {key} inertia unknown for mass "
                        f"{out[f'{key}_mass']} kg (add problem.{key}_inertia_kg_m2)"
                    )
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in out.items()}


def _scenario_inertia(case, masses):
    from kdto.detumble import scenarios

    try:
        sc = scenarios.get(case.get("scenario", ""))
    except ValueError:
        return None
    for i in range(sc.size):
        r = sc.case(i).robot
        if math.isclose(float(r.base_mass), masses["base_mass"]) and math.isclose(
            float(r.target.mass), masses["target_mass"]
        ):
            return {"base": _diag(r.base_inertia), "target": _diag(r.target.inertia)}
    return None


def initial_state(case: dict, mj_model, ix: E.Index | None = None):
    """(qpos, qvel) consistent with the plan at t = 0 (see the module docstring)."""
    from kdto.detumble import rotations as rot

    ix = ix or E.index(mj_model)
    s = np.asarray(case["problem"]["s_ini"] if "problem" in case else case["dense"]["states"][0])
    psi = jnp.asarray(s[3:6])
    R = np.asarray(rot.euler_zyx_to_matrix(psi))
    omega = np.asarray(rot.angular_velocity(psi, jnp.asarray(s[9:12])))
    qpos = np.array(mj_model.qpos0, dtype=float)
    qvel = np.zeros(mj_model.nv)
    b = mj_model.jnt_qposadr[mj_model.body_jntadr[ix.base_body]]
    qpos[b : b + 7] = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    qpos[list(ix.arm_qpos)] = case["joints"]["q_rad"][0]
    qvel[list(ix.arm_dof)] = case["joints"]["qdot_rad_s"][0]
    qpos[list(ix.target_qpos)] = np.concatenate([s[:3], np.asarray(rot.euler_zyx_to_quat(psi))])
    qvel[list(ix.target_dof)] = np.concatenate([s[6:9], R.T @ omega])
    return qpos, qvel


def _traj(case: dict, K: int) -> E.Traj:
    """The plan's joint trajectory, wrenches and target states on K uniform samples over
    [0, T] (resampled with the controller's own interpolation unless the dense grid already is
    that grid), so that plans of any mesh share one compiled rollout."""
    j, dn = case["joints"], case["dense"]
    keys = (j["q_rad"], j["qdot_rad_s"], j["qddot_rad_s2"], dn["controls"], dn["states"])
    tr = E.Traj(np.asarray(j["t_s"], dtype=float), *(np.asarray(a, dtype=float) for a in keys),
                T=np.asarray(float(case["T_s"])))  # fmt: skip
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


def _quat_mat(q):
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _euler(R):
    """z-y-x Euler angles (alpha, beta, gamma) of rotation matrices (as kdto.detumble.rotations)."""
    a = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    b = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    g = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    return np.stack([a, b, g], -1)


def _angle(q):
    return 2 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), np.abs(q[..., 0]))


_mv = lambda R, v: np.einsum("...ij,...j->...i", R, v)
_mtv = lambda R, v: np.einsum("...ji,...j->...i", R, v)


def _interp_rows(t, ts, ys):
    ys = np.asarray(ys, dtype=float)
    return np.stack([np.interp(t, ts, ys[:, i]) for i in range(ys.shape[1])], 1)


def _disturbance(pos, euler):
    dp, do = float(np.linalg.norm(pos)), float(np.linalg.norm(euler))
    return {"position_disturbance_m": pos, "attitude_disturbance_rad": euler, "M_d": dp + do,
            "M_d_position": dp, "M_d_attitude": do}  # fmt: skip


def analyze(rec: dict, case: dict | None, props: dict, sim: Simulator, engine: str, c: E.Case):
    """Turn one case's records into the reported quantities (JSON-ready, SI units; base
    velocities in base coordinates, the target relative to the base in $\\Sigma_0$ like the
    plan, M_d by eq. 32 with w_p = w_o = 1)."""
    ix, m = sim.ix, sim.mj_model
    qpos, qvel, qacc, t = rec["qpos"], rec["qvel"], rec["qacc"], rec["t"]
    b0 = m.jnt_qposadr[m.body_jntadr[ix.base_body]]
    bd, td = list(ix.base_dof), list(ix.target_dof)
    pb, Rb = qpos[:, b0 : b0 + 3], _quat_mat(qpos[:, b0 + 3 : b0 + 7])
    tq = list(ix.target_qpos)
    pt, Rt = qpos[:, tq[:3]], _quat_mat(qpos[:, tq[3:]])
    vb_w, wb = qvel[:, bd[:3]], qvel[:, bd[3:]]
    wb_w, vt_w, wt_w = _mv(Rb, wb), qvel[:, td[:3]], _mv(Rt, qvel[:, td[3:]])
    r = pt - pb
    p_rel, R_rel = _mtv(Rb, r), np.einsum("tji,tjk->tik", Rb, Rt)
    v_rel = _mtv(Rb, vt_w - vb_w - np.cross(wb_w, r))
    w_rel = _mtv(Rb, wt_w - wb_w)
    euler_b = _euler(Rb)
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
        "scenario": case.get("scenario") if case else None,
        "label": case.get("label") if case else None,
        "engine": engine,
        "T_s": float(c.traj.T),
        "timestep_s": float(c.timestep),
        "steps": int(c.record_every) * sim.n_records,
        "gains": {k: float(v) for k, v in vars(c.gains).items()},
        "mass_properties": props,
        "t_s": t,
        "base_position_m": pb,
        "base_euler_rad": euler_b,
        "base_rotation_angle_rad": _angle(qpos[:, b0 + 3 : b0 + 7]),
        "base_linear_velocity_m_s": _mtv(Rb, vb_w),
        "base_angular_velocity_rad_s": wb,
        "base_disturbance_wrench": {"force_N": f_base, "torque_N_m": tau_base},
        "target_relative": {"position_m": p_rel, "euler_rad": _euler(R_rel),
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
    s_plan = _interp_rows(t, case["dense"]["t_s"], case["dense"]["states"])
    out["tracking"] = {
        "joint_max_rad": float(np.abs(e).max()),
        "joint_rms_rad": float(np.sqrt(np.mean(e**2))),
        "joint_rate_max_rad_s": float(np.abs(qvel[:, list(ix.arm_dof)] - rec["qdot_des"]).max()),
        "target_position_max_m": float(np.linalg.norm(p_rel - s_plan[:, :3], axis=1).max()),
        "target_attitude_max_rad": float(np.abs(_euler(R_rel) - s_plan[:, 3:6]).max()),
    }
    for key, name in (
        ("base_momentum_prediction", "predicted"),
        ("base_rigid_prediction", "predicted_rigid"),
    ):
        bp = case.get(key)
        if bp is None:
            continue
        pos, eul = (
            np.asarray(bp["position_disturbance_m"]),
            np.asarray(bp["attitude_disturbance_rad"]),
        )
        out[name] = _disturbance(pos, eul)
        out[name]["base_residual_angular_velocity_rad_s"] = np.asarray(
            bp["angular_velocity_rad_s"][-1]
        )
        if name == "predicted":
            keys = (
                "t_s",
                "position_m",
                "euler_rad",
                "linear_velocity_m_s",
                "angular_velocity_rad_s",
            )
            out["predicted_series"] = {k: bp[k] for k in keys}
    if "predicted" in out:
        p = out["predicted"]
        da = out["attitude_disturbance_rad"] - p["attitude_disturbance_rad"]
        out["difference"] = {
            "position_disturbance_m": out["position_disturbance_m"] - p["position_disturbance_m"],
            "attitude_disturbance_rad": da,
            "M_d": out["M_d"] - p["M_d"],
            "attitude_relative": float(np.linalg.norm(da) / max(p["M_d_attitude"], 1e-12)),
        }
    if "disturbance_wrench" in case:
        dw = case["disturbance_wrench"]
        out["planned_disturbance_wrench"] = {"t_s": dw["t_s"], "force_N": dw["force_N"],
                                             "torque_N_m": dw["torque_N_m"]}  # fmt: skip
    return out


# -- public entry points --------------------------------------------------------------------------


# What `simulate` reads of a plan case (`kdto.detumble.plan.plan_json`): key path -> array rank.
_PLAN_KEYS = {
    ("T_s",): 0,
    ("joints", "t_s"): 1,
    ("joints", "q_rad"): 2,
    ("joints", "qdot_rad_s"): 2,
    ("joints", "qddot_rad_s2"): 2,
    ("dense", "t_s"): 1,
    ("dense", "states"): 2,
    ("dense", "controls"): 2,
}


def _check_schema(doc, where: str) -> None:
    """A file without `schema_version` is an older plan of the same layout; a newer version
    than this kdto writes is refused."""
    from kdto.detumble.plan import PLAN_SCHEMA_VERSION

    if not isinstance(doc, dict) or "schema_version" not in doc:
        return
    v = doc["schema_version"]
    if not isinstance(v, int) or isinstance(v, bool) or v < 0:
        raise _io.FileFormatError(
            f"{where}: key 'schema_version' must be a whole number >= 0, got {_kind(v)} {v!r}"
        )
    if v > PLAN_SCHEMA_VERSION:
        raise _io.FileFormatError(
            f"{where}: plan schema_version {v} is newer than this kdto reads "
            f"({PLAN_SCHEMA_VERSION}); upgrade kdto or solve the plan again with this one"
        )


def _check_case(case, where: str) -> None:
    if not isinstance(case, dict):
        raise _io.FileFormatError(f"{where}: a plan case must be a JSON object, got {_kind(case)}")
    _check_schema(case, where)
    if case.get("compact") is True or ("nodes" in case and "dense" not in case):
        raise _io.FileFormatError(
            f"{where}: a compact plan (nodes only, `kdto solve --compact`) has no dense "
            "samples ('dense', 'joints'), which simulate needs; solve again without --compact"
        )
    for keys, rank in _PLAN_KEYS.items():
        v, name = case, ".".join(keys)
        for k in keys:
            if not isinstance(v, dict) or k not in v:
                raise _io.FileFormatError(f"{where}: missing key '{name}'")
            v = v[k]
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            a = None
        if a is None or a.ndim != rank or (rank and a.shape[0] == 0):
            what = "a number" if rank == 0 else f"a non-empty {rank}-d numeric array"
            raise _io.FileFormatError(f"{where}: key '{name}' must be {what}, got {_kind(v)}")
    n = len(case["joints"]["t_s"])
    for k in ("q_rad", "qdot_rad_s", "qddot_rad_s2"):
        if len(case["joints"][k]) != n:
            raise _io.FileFormatError(
                f"{where}: key 'joints.{k}' has {len(case['joints'][k])} rows, 'joints.t_s' {n}"
            )


def _kind(v) -> str:
    return {dict: "an object", list: "a list", str: "a string"}.get(type(v), type(v).__name__)


def load_plan(path) -> tuple[list[dict], bool]:
    """The cases of a plan JSON (`kdto solve`'s `NAME.json`: one case, or a batch with `cases`)
    and whether it is a batch.  A truncated or structurally wrong file raises
    `kdto._io.FileFormatError` (a `ValueError`) naming the file and the missing key; so do a
    `schema_version` newer than `kdto.detumble.plan.PLAN_SCHEMA_VERSION` (a file without the key is an
    older plan, read as before) and a compact plan (`kdto solve --compact`), which lacks the
    dense samples that the simulation follows."""
    plan = _io.read_json(path)
    _check_schema(plan, str(path))
    if isinstance(plan, dict) and "cases" in plan:
        cases, batched = plan["cases"], True
        if not isinstance(cases, list) or not cases:
            raise _io.FileFormatError(
                f"{path}: key 'cases' must be a non-empty list of plan cases, got {_kind(cases)}"
            )
    elif isinstance(plan, dict):
        cases, batched = [plan], False
    elif isinstance(plan, list) and plan:
        cases, batched = plan, True
    else:
        raise _io.FileFormatError(
            f"{path}: not a plan (a JSON object or a list of plan cases), got {_kind(plan)}"
        )
    for i, c in enumerate(cases):
        label = c.get("label") if isinstance(c, dict) else None
        where = f"{path}, case {i}" + (f" ({label})" if label else "") if batched else str(path)
        _check_case(c, where)
    return list(cases), batched


def _as_cases(plan) -> tuple[list[dict], bool]:
    if isinstance(plan, dict) and "cases" in plan:
        return list(plan["cases"]), True
    if isinstance(plan, dict):
        return [plan], False
    return list(plan), True


def simulate(
    plan,
    *,
    engine: str = "mjx",
    gains: Gains | None = None,
    timestep: float | None = None,
    n_records: int = 200,
    mass_properties: list[dict] | None = None,
    simulator: Simulator | None = None,
):
    """Execute planned detumbling manoeuvres on the full free-floating system.

    **Arguments:**

    - `plan`: a case dictionary of `kdto.detumble.plan.plan_json`, a list of them, or a batch result
      `{"scenario": ..., "cases": [...]}`.  A batch runs as one jitted `vmap` in MJX.
    - `engine`: `"mjx"` or `"mujoco"` (the C engine, `mj_step` in a Python loop, case by case).
    - `gains`: `Gains` (default: 20 Hz bandwidth, damping ratio 1, full feedforward).
    - `timestep`: upper bound of the step (s); default the model's 0.002 s.  Each case uses
      $T/N \\le$ `timestep` so that it ends at its own $T$.
    - `n_records`: records per case (plus one at the end); static, changing it recompiles.
    - `mass_properties`: per case, override base/target mass and inertia (see
      `mass_properties`); default from each plan's `problem`.
    - `simulator`: a `Simulator` to reuse (default: a shared one).

    **Returns:** the `analyze` dictionary of each case (a list for a list or batch input).
    """
    cases, batched = _as_cases(plan)
    if engine not in ("mjx", "mujoco"):
        raise ValueError(f"engine must be 'mjx' or 'mujoco', got {engine!r}")
    sim = simulator or default_simulator(n_records)
    gains = gains or Gains()
    dt = float(timestep or sim.mj_model.opt.timestep)
    K = sim.samples
    props = mass_properties or [mass_properties_of(c, sim) for c in cases]
    prepared = [_prepare(sim, c, p, gains, dt, K) for c, p in zip(cases, props, strict=True)]
    if engine == "mjx":
        recs = sim.rollout([c for c, _ in prepared])
        recs = [jax.tree_util.tree_map(lambda a, i=i: a[i], recs) for i in range(len(cases))]
    else:
        recs = [E.cpu_rollout(sim.ix, sim.n_records, c, m) for c, m in prepared]
    out = [
        analyze(r, case, p, sim, engine, c)
        for r, case, p, (c, _) in zip(recs, cases, props, prepared, strict=True)
    ]
    return out if batched else out[0]


def mass_properties_of(case: dict, sim: Simulator) -> dict:
    return mass_properties(case, sim.mj_model)


def simulate_free(
    qpos, qvel, duration: float, timesteps, *, engine: str = "mjx", gains: Gains = OFF,
    simulator: Simulator | None = None,
) -> list[dict]:  # fmt: skip
    """The system from (`qpos`, `qvel`) for `duration` s with every motor off (default `OFF`),
    once per time step bound in `timesteps` (one vmapped MJX batch); the `analyze` dictionary of
    each (momentum drift, weld violation, trajectories)."""
    sim = simulator or default_simulator()
    props = mass_properties({}, sim.mj_model)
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
    name: str, out="results", segments: int = 50, render: bool = True
) -> list[Path]:
    """Simulate every case of a planned scenario and write `out/NAME.sim.json` and figures.

    Reads `out/NAME.json` (or plans it with `kdto.detumble.cli.solve_scenario` if absent), runs every
    case in one vmapped MJX batch and the first case again on the C engine (`cpu_reference`),
    and for `paper-table4` also the nominal plan on the 0 / 10 / 20 % heavier targets
    (`replay_nominal`, the paper's Fig. 9).  Figures (mirroring the paper's Figs. 6, 9, 15) go to
    `out/figures/`, with snapshots (Fig. 4) and a GIF when a headless GL backend works.
    Returns the written paths.
    """
    out = Path(out)
    src = out / f"{name}.json"
    if not src.exists():
        from kdto.detumble.cli import solve_scenario

        solve_scenario(name, segments=segments, out=out)
    cases, batched = load_plan(src)
    t0 = time.perf_counter()
    results = simulate(cases)
    wall = time.perf_counter() - t0
    results[0]["cpu_reference"] = _cpu_reference(results[0], simulate(cases[0], engine="mujoco"))
    doc = {"scenario": name, "engine": "mjx", "wall_time_s": wall}
    if name == "paper-table4" and batched:
        sim = default_simulator()
        props = [mass_properties_of(c, sim) for c in cases]
        rep = simulate([cases[0]] * len(cases), mass_properties=props)
        doc["replay_nominal"] = [
            {"label": c.get("label"), **_summary(r), "t_s": r["t_s"],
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
