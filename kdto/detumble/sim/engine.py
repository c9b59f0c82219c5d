"""The engine behind `kdto.detumble.sim`: the controller, the MJX rollout (`jit` / `vmap` /
`lax.scan`) and the same loop on MuJoCo's C engine.  The physics and the design are described in
`kdto.detumble.sim`; everything here is private machinery.
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

_ARMS = ("left", "right")


def load_mjx():
    """`mujoco.mjx`, imported lazily (`kdto.detumble.quiet_mjx_import`: its 'Failed to import
    warp' lines kept quiet)."""
    from kdto.detumble._mjx import quiet_mjx_import

    return quiet_mjx_import()


class Gains(eqx.Module):
    r"""Controller settings (the controller is described in `kdto.detumble.sim`); every field is
    a traced scalar, so changing one does not recompile.

    - `bandwidth_hz`, `damping_ratio`: $f$ and $\zeta$ of both PD parts (joints through the arms'
      inertia, target pose through the target's), $\omega = 2\pi f$.
    - `feedforward`: 1 adds the planned wrenches $J^T F_k$ and the arms' inverse dynamics, 0
      leaves the PD parts only.
    - `base_acceleration`: 1 puts the measured base acceleration into the inverse dynamics.
    - `actuators`: 0 switches every motor off (`OFF` sets everything to 0).
    """

    bandwidth_hz: float = 5.0
    damping_ratio: float = 1.0
    feedforward: float = 1.0
    base_acceleration: float = 1.0
    actuators: float = 1.0


OFF = Gains(0.0, 0.0, 0.0, 0.0, 0.0)


class Traj(eqx.Module):
    t: jax.Array  # (K,)
    q: jax.Array  # (K, 14)
    qdot: jax.Array
    qddot: jax.Array
    wrench: jax.Array  # (K, 12): (f_l, tau_l, f_r, tau_r) in Sigma_0
    states: jax.Array  # (K, 12): the target's (p, psi, v, psidot) in Sigma_0
    T: jax.Array


class Case(eqx.Module):
    traj: Traj
    gains: Gains
    qpos0: jax.Array
    qvel0: jax.Array
    timestep: jax.Array
    record_every: jax.Array
    fields: dict  # mass-dependent model fields (after mj_setConst)


FIELDS = ("body_mass", "body_inertia", "body_subtreemass", "body_invweight0", "dof_invweight0")


@dataclass(frozen=True)
class Index:
    """Addresses in the MJCF model (static)."""

    base_body: int
    target_body: int
    base_dof: tuple
    arm_qpos: tuple
    arm_dof: tuple
    target_qpos: tuple
    target_dof: tuple
    ee_site: tuple
    ee_body: tuple
    grasp_site: tuple
    eq_rows: tuple  # ((6 rows left), (6 rows right))
    ctrl_of_joint: tuple
    hinge_qpos: tuple
    hinge_dof: tuple
    free: tuple  # ((qpos address, dof address) of each free joint)
    free_base: int  # which of `free` is the base's
    grasp_pos: tuple  # grasp sites in the target frame (2, 3)


def index(m) -> Index:
    import mujoco

    obj = mujoco.mjtObj
    nid = lambda t, n: mujoco.mj_name2id(m, t, n)
    base, target = nid(obj.mjOBJ_BODY, "base"), nid(obj.mjOBJ_BODY, "target")
    jb, jt = m.body_jntadr[base], m.body_jntadr[target]
    joints = [nid(obj.mjOBJ_JOINT, f"{a}_j{i}") for a in _ARMS for i in range(1, 8)]
    ee = tuple(nid(obj.mjOBJ_SITE, f"{a}_ee") for a in _ARMS)
    ctrl = []
    for j in joints:
        (acts,) = np.nonzero((m.actuator_trnid[:, 0] == j) & (m.actuator_trntype == 0))
        if len(acts) != 1 or m.actuator_gear[acts[0], 0] != 1.0:
            raise ValueError("each arm joint needs exactly one motor with gear 1")
        ctrl.append(int(acts[0]))
    eqs = [nid(obj.mjOBJ_EQUALITY, f"{a}_grasp") for a in _ARMS]
    if sorted(eqs) != [0, 1] or m.neq != 2 or any(m.eq_type != mujoco.mjtEq.mjEQ_WELD):
        raise ValueError("the model needs exactly the two welds left_grasp and right_grasp")
    grasp = tuple(nid(obj.mjOBJ_SITE, f"target_grasp_{a}") for a in _ARMS)
    rows = tuple(tuple(range(6 * e, 6 * e + 6)) for e in eqs)  # contacts off: only weld rows
    kinds = set(int(k) for k in m.jnt_type)
    if not kinds <= {int(mujoco.mjtJoint.mjJNT_FREE), int(mujoco.mjtJoint.mjJNT_HINGE)}:
        raise ValueError("the simulator supports free and hinge joints only")
    hinge = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    free = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    return Index(
        base_body=base,
        target_body=target,
        base_dof=tuple(range(m.jnt_dofadr[jb], m.jnt_dofadr[jb] + 6)),
        arm_qpos=tuple(int(m.jnt_qposadr[j]) for j in joints),
        arm_dof=tuple(int(m.jnt_dofadr[j]) for j in joints),
        target_qpos=tuple(range(m.jnt_qposadr[jt], m.jnt_qposadr[jt] + 7)),
        target_dof=tuple(range(m.jnt_dofadr[jt], m.jnt_dofadr[jt] + 6)),
        ee_site=ee,
        ee_body=tuple(int(m.site_bodyid[s]) for s in ee),
        grasp_site=grasp,
        eq_rows=rows,
        ctrl_of_joint=tuple(ctrl),
        hinge_qpos=tuple(int(m.jnt_qposadr[j]) for j in hinge),
        hinge_dof=tuple(int(m.jnt_dofadr[j]) for j in hinge),
        free=tuple((int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j])) for j in free),
        free_base=free.index(int(jb)),
        grasp_pos=tuple(tuple(float(x) for x in m.site_pos[s]) for s in grasp),
    )


# -- the controller (shared by both engines) ------------------------------------------------------


def interp(tr: Traj, t):
    """q_d, qdot_d (cubic Hermite), qddot_d, F (linear) and the target state (pose Hermite,
    velocity linear) at time t (clamped to [0, T])."""
    t = jnp.clip(t, tr.t[0], tr.t[-1])
    i = jnp.clip(jnp.searchsorted(tr.t, t, side="right") - 1, 0, tr.t.shape[0] - 2)
    h = tr.t[i + 1] - tr.t[i]
    s = (t - tr.t[i]) / h
    h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
    h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
    herm = lambda y, dy: h00 * y[i] + h10 * h * dy[i] + h01 * y[i + 1] + h11 * h * dy[i + 1]
    lin = lambda y: (1 - s) * y[i] + s * y[i + 1]
    st = jnp.concatenate([herm(tr.states[:, :6], tr.states[:, 6:]), lin(tr.states[:, 6:])])
    return herm(tr.q, tr.qdot), herm(tr.qdot, tr.qddot), lin(tr.qddot), lin(tr.wrench), st


def _skew(r):
    z = jnp.zeros_like(r[0])
    return jnp.array([[z, -r[2], r[1]], [r[2], z, -r[0]], [-r[1], r[0], z]])


def target_relative(ix: Index, qpos, qvel, R_b, R_t):
    r"""The target's position, attitude and twist relative to the base, in $\Sigma_0$ (what the
    plan's state describes): $p = R_b^T(x_t - x_b)$, $R = R_b^T R_t$,
    $v = R_b^T(\dot x_t - \dot x_b - \omega_b \times (x_t - x_b))$, $\omega = R_b^T(\omega_t -
    \omega_b)$."""
    (b, vb), (t, vt) = ix.free[ix.free_base], ix.free[1 - ix.free_base]
    r = qpos[t : t + 3] - qpos[b : b + 3]
    w_b = R_b @ qvel[vb + 3 : vb + 6]
    v = R_b.T @ (qvel[vt : vt + 3] - qvel[vb : vb + 3] - jnp.cross(w_b, r))
    return R_b.T @ r, R_b.T @ R_t, v, R_b.T @ (R_t @ qvel[vt + 3 : vt + 6] - w_b)


def control(ix: Index, nv: int, tr: Traj, g: Gains, t, qpos, qvel, a_base, dyn):
    r"""Motor commands (nu,) and the joint targets (q_d, qdot_d) at time `t`.

    `a_base` is the base acceleration measured over the last step.  `dyn` = (M_arm (14, nv),
    bias (14,), J (2, 6, 7), R_b, R_t, m_t, I_t (3,)): the arm rows of the mass matrix and bias
    forces, the world-frame tip Jacobians (arm columns), the base and target attitudes, the
    target's mass and principal inertia.  The three parts (module docstring of `kdto.detumble.sim`):
    feedforward, joint PD through $M_{aa}$, target PD through the target's inertia, its wrench
    split between the grasps without internal force.
    """
    from kdto.detumble import rotations as rot
    from kdto.detumble import target as tgt

    M_arm, bias, J, R_b, R_t, m_t, I_t = dyn
    q, qd = qpos[np.array(ix.arm_qpos)], qvel[np.array(ix.arm_dof)]
    q_d, qd_d, qdd_d, F, s = interp(tr, t)
    arm, base = jnp.array(ix.arm_dof), jnp.array(ix.base_dof)
    acc = jnp.zeros(nv, q.dtype).at[arm].set(qdd_d).at[base].set(g.base_acceleration * a_base)
    w = 2 * jnp.pi * g.bandwidth_hz
    kp, kd = w**2, 2 * g.damping_ratio * w
    # the target, relative to the base: pose and twist error against the plan, in Sigma_0
    p, R, v, om = target_relative(ix, qpos, qvel, R_b, R_t)
    R_d = rot.euler_zyx_to_matrix(s[3:6])
    e = jnp.concatenate([s[:3] - p, rot.rotation_vector(R_d @ R.T)])
    de = jnp.concatenate([s[6:9] - v, rot.angular_velocity(s[3:6], s[9:12]) - om])
    M_t = jnp.zeros((6, 6), q.dtype).at[:3, :3].set(m_t * jnp.eye(3))
    M_t = M_t.at[3:, 3:].set(R @ jnp.diag(I_t) @ R.T)
    target = tgt.TargetParams(m_t, jnp.diag(I_t), jnp.asarray(ix.grasp_pos, q.dtype))
    dF = tgt.min_norm_split(target, R, M_t @ (kp * e + kd * de))
    Fw = jnp.einsum("ij,kj->ki", R_b, (g.feedforward * F + dF).reshape(4, 3)).reshape(2, 6)
    pd = kp * (q_d - q) + kd * (qd_d - qd)
    tau = []
    for k in range(2):
        rows = slice(7 * k, 7 * k + 7)
        ff = g.feedforward * (M_arm[rows] @ acc + bias[rows])
        tau.append(ff + M_arm[rows][:, arm[rows]] @ pd[rows] + J[k].T @ Fw[k])
    tau = g.actuators * jnp.concatenate(tau)
    ctrl = jnp.zeros(len(ix.ctrl_of_joint), q.dtype).at[jnp.array(ix.ctrl_of_joint)].set(tau)
    return ctrl, (q_d, qd_d)


# -- MJX rollout ----------------------------------------------------------------------------------


def momentum(mx, d):
    """Total (P, L) of all bodies, L about the world origin, from MJX data after
    `fwd_velocity` (CoM velocity from `cvel`, which is given at the tree's subtree CoM)."""
    mass, inert = mx.body_mass[1:], mx.body_inertia[1:]
    x, R = d.xipos[1:], d.ximat[1:]
    w, lin = d.cvel[1:, :3], d.cvel[1:, 3:]
    v = lin + jnp.cross(w, x - d.subtree_com[np.asarray(mx.body_rootid)[1:]])
    Iw = jnp.einsum("bij,bj,bkj,bk->bi", R, inert, R, w)
    P = jnp.sum(mass[:, None] * v, axis=0)
    L = jnp.sum(Iw + jnp.cross(x, mass[:, None] * v), axis=0)
    return jnp.concatenate([P, L])


def _evaluate(ix, mx, d, c: Case, vb_prev):
    """Forward dynamics at the current state with the controller between the velocity and the
    actuation stages (what `mjx.forward` does, plus the control law); and the record."""
    mjx = load_mjx()
    d = mjx.sensor_pos(mx, mjx.fwd_position(mx, d))
    d = mjx.sensor_vel(mx, mjx.fwd_velocity(mx, d))
    arm_dof, base_dof = np.array(ix.arm_dof), np.array(ix.base_dof)
    M = mjx.full_m(mx, d)
    J = []
    for k in range(2):
        jp_, jr_ = mjx.jac(mx, d, d.site_xpos[ix.ee_site[k]], ix.ee_body[k])
        dofs = arm_dof[7 * k : 7 * k + 7]
        J.append(jnp.concatenate([jp_[dofs].T, jr_[dofs].T]))
    a_base = (d.qvel[base_dof] - vb_prev) / mx.opt.timestep
    tb = ix.target_body
    dyn = (
        M[arm_dof], d.qfrc_bias[arm_dof], jnp.stack(J), d.xmat[ix.base_body], d.xmat[tb],
        mx.body_mass[tb], mx.body_inertia[tb],
    )  # fmt: skip
    ctrl, (q_d, qd_d) = control(ix, mx.nv, c.traj, c.gains, d.time, d.qpos, d.qvel, a_base, dyn)
    d = mjx.fwd_acceleration(mx, mjx.fwd_actuation(mx, d.replace(ctrl=ctrl)))
    d = mjx.sensor_acc(mx, mjx.solve(mx, d))
    efc = d._impl
    rows = np.array(ix.eq_rows)
    tdof = np.array(ix.target_dof)
    wrench = jnp.stack([efc.efc_J[r][:, tdof].T @ efc.efc_force[r] for r in rows])
    rec = {
        "t": d.time, "qpos": d.qpos, "qvel": d.qvel, "qacc": d.qacc, "ctrl": ctrl,
        "q_des": q_d, "qdot_des": qd_d, "efc_pos": efc.efc_pos[rows.ravel()],
        "efc_force": efc.efc_force[rows.ravel()], "target_wrench": wrench,
        "momentum": momentum(mx, d),
    }  # fmt: skip
    return d, rec


def _integrate_pos(ix: Index, qpos, qvel, dt):
    """qpos + dt * qvel on the manifold: free joints (position, quaternion with body-frame
    angular velocity, as `mj_integratePos`) and hinges."""
    from kdto.detumble import rotations as rot

    out = qpos.at[np.array(ix.hinge_qpos)].add(dt * qvel[np.array(ix.hinge_dof)])
    for qa, va in ix.free:
        out = out.at[qa : qa + 3].add(dt * qvel[va : va + 3])
        out = out.at[qa + 3 : qa + 7].set(
            rot.quat_integrate(qpos[qa + 3 : qa + 7], qvel[va + 3 : va + 6], dt)
        )
    return out


_RK4 = (np.array([0.5, 0.5, 1.0]), np.array([1 / 3, 1 / 3, 1 / 6]))


def _rk4(ix: Index, mx, d):
    """MuJoCo's RK4 step (the tableau of `mjx.rungekutta4`, controls held) from data already
    evaluated at the current state; the three later stages run in a `lax.scan` without
    unrolling, so the compiled graph holds one copy of the forward dynamics, not three."""
    mjx = load_mjx()
    dt = mx.opt.timestep
    a, b = _RK4

    def stage(carry, ab):
        v_sum, a_sum, kv, ka = carry
        ai, bi = ab
        dd = d.replace(
            qpos=_integrate_pos(ix, d.qpos, ai * kv, dt), qvel=d.qvel + ai * dt * ka,
            time=d.time + ai * dt,
        )  # fmt: skip
        dd = mjx.forward(mx, dd)
        return (v_sum + bi * dd.qvel, a_sum + bi * dd.qacc, dd.qvel, dd.qacc), None

    init = (d.qvel / 6, d.qacc / 6, d.qvel, d.qacc)
    (v_sum, a_sum, _, _), _ = jax.lax.scan(stage, init, (a, b))
    return d.replace(
        qpos=_integrate_pos(ix, d.qpos, v_sum, dt), qvel=d.qvel + dt * a_sum,
        time=d.time + dt, qacc_warmstart=d.qacc,
    )  # fmt: skip


def rollout_start(ix: Index, d0, c: Case):
    """The carry of `rollout_records` before the first step: the case's initial data and the
    base velocity."""
    d = d0.replace(qpos=c.qpos0, qvel=c.qvel0)
    return d, c.qvel0[np.array(ix.base_dof)]


def rollout_records(ix: Index, n_records: int, mx, carry, c: Case, js):
    """Records `js` of one case (a run of consecutive record indices), from `carry` (of
    `rollout_start` or the previous run); returns the new carry and the records.  Record j is
    taken at step j e (e = `record_every`), at the state before that step, from the evaluation
    that drives it; indices past `n_records` step nothing and return zeros.  A rollout in
    several runs lets the caller report progress between them (a host callback inside would
    keep the executable out of JAX's persistent compilation cache)."""
    mjx = load_mjx()
    mx = mx.replace(opt=mx.opt.replace(timestep=c.timestep), **c.fields)
    rk4 = int(mx.opt.integrator) == 1
    base_dof = np.array(ix.base_dof)

    def step(i, carry):
        d, vb, rec_old = carry
        d, rec = _evaluate(ix, mx, d, c, vb)
        vb = d.qvel[base_dof]
        d = _rk4(ix, mx, d) if rk4 else mjx.euler(mx, d)
        rec = jax.tree_util.tree_map(lambda n, o: jnp.where(i == 0, n, o), rec, rec_old)
        return d, vb, rec

    def chunk(carry, j):
        d, vb = carry
        # the last record only records; padding past it does nothing
        n = jnp.where(j == n_records, 1, jnp.where(j > n_records, 0, c.record_every))
        d, vb, rec = jax.lax.fori_loop(0, n, step, (d, vb, rec0))
        return (d, vb), rec

    d = carry[0]
    z = lambda *shape: jnp.zeros(shape, d.qpos.dtype)
    nq, nv, nu = d.qpos.shape[0], d.qvel.shape[0], d.ctrl.shape[0]
    rec0 = {
        "t": z(), "qpos": z(nq), "qvel": z(nv), "qacc": z(nv), "ctrl": z(nu), "q_des": z(14),
        "qdot_des": z(14), "efc_pos": z(12), "efc_force": z(12), "target_wrench": z(2, 6),
        "momentum": z(6),
    }  # fmt: skip
    return jax.lax.scan(chunk, carry, js)


def rollout(ix: Index, n_records: int, mx, d0, c: Case):
    """One case in one run: records 0, ..., `n_records` (`rollout_records`)."""
    carry = rollout_start(ix, d0, c)
    _, recs = rollout_records(ix, n_records, mx, carry, c, jnp.arange(n_records + 1))
    return recs


# -- the C engine (second opinion) ----------------------------------------------------------------

_CONTROL_JIT: dict = {}


def cpu_rollout(ix: Index, n_records: int, c: Case, m):
    """The same controller and recording on `mujoco.mj_step` (one case, a Python loop)."""
    import mujoco

    nv = m.nv
    m.opt.timestep = float(c.timestep)
    m.opt.jacobian = mujoco.mjtJacobian.mjJAC_DENSE
    if ix not in _CONTROL_JIT:
        _CONTROL_JIT[ix] = jax.jit(lambda *a: control(ix, nv, *a))
    ctl = _CONTROL_JIT[ix]
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = c.qpos0, c.qvel0
    arm_dof, base_dof = list(ix.arm_dof), list(ix.base_dof)
    rows, tdof = np.array(ix.eq_rows), list(ix.target_dof)
    M = np.zeros((nv, nv))
    jp_, jr_ = np.zeros((3, nv)), np.zeros((3, nv))
    every, n_total = int(c.record_every), int(c.record_every) * n_records
    vb = d.qvel[base_dof].copy()
    recs = []
    for step in range(n_total + 1):
        mujoco.mj_fwdPosition(m, d)
        mujoco.mj_fwdVelocity(m, d)
        mujoco.mj_fullM(m, d, M)
        J = []
        for k in range(2):
            mujoco.mj_jacSite(m, d, jp_, jr_, ix.ee_site[k])
            dofs = arm_dof[7 * k : 7 * k + 7]
            J.append(np.concatenate([jp_[:, dofs], jr_[:, dofs]]))
        a_base = (d.qvel[base_dof] - vb) / m.opt.timestep
        tb = ix.target_body
        dyn = (
            M[arm_dof], d.qfrc_bias[arm_dof], np.stack(J), d.xmat[ix.base_body].reshape(3, 3),
            d.xmat[tb].reshape(3, 3), m.body_mass[tb], m.body_inertia[tb],
        )  # fmt: skip
        ctrl, (q_d, qd_d) = ctl(c.traj, c.gains, d.time, d.qpos, d.qvel, a_base, dyn)
        d.ctrl[:] = np.asarray(ctrl)
        mujoco.mj_forward(m, d)
        if step % every == 0:
            mujoco.mj_subtreeVel(m, d)
            P = m.body_subtreemass[0] * d.subtree_linvel[0]
            L = d.subtree_angmom[0] + np.cross(d.subtree_com[0], P)
            efcJ = d.efc_J.reshape(d.nefc, nv)
            recs.append({
                "t": d.time, "qpos": d.qpos.copy(), "qvel": d.qvel.copy(), "qacc": d.qacc.copy(),
                "ctrl": d.ctrl.copy(), "q_des": np.asarray(q_d), "qdot_des": np.asarray(qd_d),
                "efc_pos": d.efc_pos[rows.ravel()].copy(),
                "efc_force": d.efc_force[rows.ravel()].copy(),
                "target_wrench": np.stack([efcJ[r][:, tdof].T @ d.efc_force[r] for r in rows]),
                "momentum": np.concatenate([P, L]),
            })  # fmt: skip
        if step == n_total:
            break
        vb = d.qvel[base_dof].copy()
        mujoco.mj_step(m, d)
    return {k: np.stack([np.asarray(r[k]) for r in recs]) for k in recs[0]}
