r"""Kinematics and momentum of the free-floating dual-arm robot (paper Section 2.1).

A `RobotModel` is built from the MJCF file by `kdto.detumble.models.load`; nothing here holds
hand-copied geometry.  All quantities are expressed in the base frame $\Sigma_0$, whose origin is
the base CoM.  Joint vectors `q` have shape (14,): the left arm's 7 joints, then the right's.

Velocities of a body are twists $(v, \omega)$; the base twist $(v_0, \omega_0)$ is the velocity
of the base CoM and the base angular velocity.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from kdto.detumble import rotations as rot
from kdto.detumble import target as tgt

__all__ = [
    "Arm",
    "RobotModel",
    "ArmKinematics",
    "arm_kinematics",
    "end_effector_poses",
    "manipulator_jacobian",
    "manipulator_jacobians",
    "base_jacobian",
    "momentum_matrices",
    "momentum",
    "coupling_jacobian",
    "generalized_jacobian",
    "manipulability",
    "desired_end_effector_poses",
    "pose_error",
    "closure_residual",
    "pinv",
    "joint_rates",
    "joint_accelerations",
    "DiffIK",
    "differential_ik",
    "closure_correction",
    "keyframe_target_pose",
    "closing_configuration",
    "ArmReach",
    "arm_reach",
    "reach_ratios",
]


class Arm(eqx.Module):
    """One serial arm of hinge joints (a pytree of arrays; `n` = number of links).

    **Fields** (each link's quantities in its own body frame, as MuJoCo stores them):

    - `body_pos` (n, 3), `body_rot` (n, 3, 3): body frame relative to the parent body frame.
    - `joint_axis` (n, 3), `joint_pos` (n, 3): hinge axis (unit) and anchor.
    - `com` (n, 3), `mass` (n,), `inertia` (n, 3, 3): mass properties about each CoM.
    - `ee_pos` (3,), `ee_rot` (3, 3): the tool-tip site in the last body's frame.
    """

    body_pos: Float[Array, "n 3"]
    body_rot: Float[Array, "n 3 3"]
    joint_axis: Float[Array, "n 3"]
    joint_pos: Float[Array, "n 3"]
    com: Float[Array, "n 3"]
    mass: Float[Array, " n"]
    inertia: Float[Array, "n 3 3"]
    ee_pos: Float[Array, "3"]
    ee_rot: Float[Array, "3 3"]

    @property
    def num_joints(self) -> int:
        return self.mass.shape[-1]


class RobotModel(eqx.Module):
    """The free-floating base, its two arms and the grasped target (a pytree).

    Masses and geometry are arrays, so they can be batched with `vmap` or differentiated; the
    arm names and the source file are static.

    **Fields:**

    - `base_mass` (), `base_inertia` (3, 3): base mass properties about its CoM.
    - `arms`: `(left, right)` `Arm`s.
    - `target`: `kdto.detumble.target.TargetParams` (mass, inertia, grasp points).
    - `grasp_rot` (2, 3, 3): orientation of each grasp frame in the target frame; a weld holds
      the tool-tip frame equal to it.
    - `q_initial` (14,): the MJCF keyframe `initial` (the paper's initial configuration).
    """

    base_mass: Float[Array, ""]
    base_inertia: Float[Array, "3 3"]
    arms: tuple[Arm, Arm]
    target: tgt.TargetParams
    grasp_rot: Float[Array, "2 3 3"]
    q_initial: Float[Array, "14"]
    arm_names: tuple[str, ...] = eqx.field(static=True, default=("left", "right"))
    source: str = eqx.field(static=True, default="")

    @property
    def num_joints(self) -> int:
        return sum(a.num_joints for a in self.arms)

    def with_base(self, mass=None, inertia=None) -> RobotModel:
        """A copy with other base mass (kg) and/or inertia (3, 3) or (3,) diagonal (kg m^2)."""
        m = self
        if mass is not None:
            m = eqx.tree_at(lambda r: r.base_mass, m, jnp.asarray(mass, m.base_mass.dtype))
        if inertia is not None:
            m = eqx.tree_at(lambda r: r.base_inertia, m, _as_inertia(inertia, m.base_mass.dtype))
        return m

    def with_target(self, mass=None, inertia=None, grasp_points=None) -> RobotModel:
        """A copy with other target mass, inertia ((3, 3) or diagonal) or grasp points (2, 3)."""
        t = self.target
        dt = t.mass.dtype
        if mass is not None:
            t = eqx.tree_at(lambda x: x.mass, t, jnp.asarray(mass, dt))
        if inertia is not None:
            t = eqx.tree_at(lambda x: x.inertia, t, _as_inertia(inertia, dt))
        if grasp_points is not None:
            t = eqx.tree_at(lambda x: x.grasp_points, t, jnp.asarray(grasp_points, dt))
        return eqx.tree_at(lambda r: r.target, self, t)

    def split(self, q: Float[Array, "14"]) -> tuple[Array, Array]:
        n = self.arms[0].num_joints
        return q[..., :n], q[..., n:]


def _as_inertia(inertia, dtype) -> Array:
    inertia = jnp.asarray(inertia, dtype)
    return jnp.diag(inertia) if inertia.ndim == 1 else inertia


class ArmKinematics(eqx.Module):
    """Forward kinematics of one arm in $\\Sigma_0$: joint anchors $p_i$, axes $k_i$, link CoMs
    $r_i$ and orientations, and the tool-tip pose $p_e$, $R_e$."""

    joint_pos: Float[Array, "n 3"]
    joint_axis: Float[Array, "n 3"]
    com: Float[Array, "n 3"]
    rot: Float[Array, "n 3 3"]
    ee_pos: Float[Array, "3"]
    ee_rot: Float[Array, "3 3"]


def _check_q(model: RobotModel, q) -> None:
    n = model.num_joints
    if jnp.shape(q)[-1:] != (n,):
        raise ValueError(
            f"q must have shape ({n},) (left joints then right joints); got {jnp.shape(q)}"
        )


def arm_kinematics(arm: Arm, q: Float[Array, " n"]) -> ArmKinematics:
    """Forward kinematics of a serial hinge chain, MuJoCo's convention: each body frame is placed
    by `body_pos`/`body_rot` in its parent, then turned by `q_i` about its hinge through the
    anchor.  A `lax.scan` over the links keeps the compiled graph small."""
    if jnp.shape(q) != (arm.num_joints,):
        raise ValueError(
            f"arm joint vector must have shape ({arm.num_joints},); got {jnp.shape(q)}"
        )
    dtype = arm.mass.dtype

    def link(carry, inp):
        p, R = carry
        body_pos, body_rot, axis, jpos, com, qi = inp
        p_b = p + R @ body_pos
        R_b = R @ body_rot
        anchor = p_b + R_b @ jpos
        R1 = R_b @ rot.axis_angle_matrix(axis, qi)
        p1 = anchor - R1 @ jpos
        return (p1, R1), (anchor, R_b @ axis, p1 + R1 @ com, R1)

    init = (jnp.zeros(3, dtype), jnp.eye(3, dtype=dtype))
    (p, R), (anchors, axes, coms, rots) = jax.lax.scan(
        link, init, (arm.body_pos, arm.body_rot, arm.joint_axis, arm.joint_pos, arm.com, q)
    )
    return ArmKinematics(
        joint_pos=anchors,
        joint_axis=axes,
        com=coms,
        rot=rots,
        ee_pos=p + R @ arm.ee_pos,
        ee_rot=R @ arm.ee_rot,
    )


def _kinematics(model: RobotModel, q) -> tuple[ArmKinematics, ArmKinematics]:
    _check_q(model, q)
    ql, qr = model.split(q)
    return arm_kinematics(model.arms[0], ql), arm_kinematics(model.arms[1], qr)


def end_effector_poses(
    model: RobotModel, q: Float[Array, "14"]
) -> tuple[Float[Array, "2 3"], Float[Array, "2 3 3"]]:
    """Tool-tip positions (2, 3) and orientations (2, 3, 3) of both arms in $\\Sigma_0$."""
    ks = _kinematics(model, q)
    return jnp.stack([k.ee_pos for k in ks]), jnp.stack([k.ee_rot for k in ks])


def _jacobian_at(kin: ArmKinematics, point: Float[Array, "3"]) -> Array:
    """Columns $k_j \\times (\\text{point} - p_j)$ over $k_j$ (6, n)."""
    lin = jnp.cross(kin.joint_axis, point - kin.joint_pos)
    return jnp.concatenate([lin, kin.joint_axis], axis=1).T


def _link_jacobians(kin: ArmKinematics) -> tuple[Array, Array]:
    """$J_{Ti}$, $J_{Ri}$ of eq. 5 for every link i at once, (n, 3, n) each: columns j <= i are
    $k_j \\times (r_i - p_j)$ and $k_j$, the rest zero."""
    n = kin.joint_axis.shape[0]
    mask = (jnp.arange(n)[None, :] <= jnp.arange(n)[:, None]).astype(kin.com.dtype)  # (i, j)
    lin = jnp.cross(kin.joint_axis[None, :, :], kin.com[:, None, :] - kin.joint_pos[None, :, :])
    JT = jnp.swapaxes(lin * mask[:, :, None], 1, 2)
    JR = jnp.swapaxes(jnp.broadcast_to(kin.joint_axis, (n, n, 3)) * mask[:, :, None], 1, 2)
    return JT, JR


def manipulator_jacobian(arm: Arm, q: Float[Array, " n"]) -> Float[Array, "6 n"]:
    r"""$J_m^{(k)}$ (eq. 2): columns $(k_i \times (p_e - p_i);\; k_i)$, tool-tip twist relative to
    the base, in $\Sigma_0$."""
    kin = arm_kinematics(arm, q)
    return _jacobian_at(kin, kin.ee_pos)


def manipulator_jacobians(model: RobotModel, q: Float[Array, "14"]) -> Float[Array, "2 6 7"]:
    """$J_m$ of both arms, stacked."""
    ql, qr = model.split(q)
    _check_q(model, q)
    return jnp.stack(
        [manipulator_jacobian(model.arms[0], ql), manipulator_jacobian(model.arms[1], qr)]
    )


def base_jacobian(p_0e: Float[Array, "3"]) -> Float[Array, "6 6"]:
    r"""$J_b^{(k)} = \begin{pmatrix} E_3 & -p_{0e}^\times \\ O_3 & E_3\end{pmatrix}$ (eq. 2)."""
    e, z = jnp.eye(3, dtype=p_0e.dtype), jnp.zeros((3, 3), p_0e.dtype)
    return jnp.block([[e, -rot.skew(p_0e)], [z, e]])


def _body_blocks(m, r, I):
    """The momentum contribution [[m E, -m r^x], [m r^x, I - m r^x r^x]] of bodies (batched)."""
    e = jnp.eye(3, dtype=r.dtype)
    rx = rot.skew(r)
    m = jnp.asarray(m)[..., None, None]
    top = jnp.concatenate([m * e, -m * rx], axis=-1)
    bot = jnp.concatenate([m * rx, I - m * rx @ rx], axis=-1)
    return jnp.concatenate([top, bot], axis=-2)


def momentum_matrices(
    model: RobotModel, q: Float[Array, "14"]
) -> tuple[Float[Array, "6 6"], Float[Array, "6 14"]]:
    r"""$H_B$ and $H_{bm} = (H_{bm}^l\; H_{bm}^r)$ of eq. 6 (built as in eqs. 4-5):

    $$\begin{pmatrix} P \\ L\end{pmatrix} = H_B \begin{pmatrix} v_0 \\ \omega_0\end{pmatrix}
    + H_{bm}\dot\Theta,$$

    the linear and angular momentum of base + arms (target excluded), $L$ about the base CoM.
    Per link $i$: $H_B \mathrel{+}= [[m_i E, -m_i r_i^\times], [m_i r_i^\times, I_i - m_i
    r_i^\times r_i^\times]]$ and $H_{bm} \mathrel{+}= [[m_i J_{Ti}], [I_i J_{Ri} + m_i
    r_i^\times J_{Ti}]]$, which sum to eq. 5's $M$, $M r_g^\times$, $I_w$, $J_{Tw}$,
    $I_\phi$.
    """
    ks = _kinematics(model, q)
    dtype = model.base_mass.dtype
    HB = _body_blocks(model.base_mass, jnp.zeros(3, dtype), model.base_inertia)
    cols = []
    for arm, kin in zip(model.arms, ks, strict=True):
        Iw = jnp.einsum("iab,ibc,idc->iad", kin.rot, arm.inertia, kin.rot)
        HB = HB + jnp.sum(_body_blocks(arm.mass, kin.com, Iw), axis=0)
        JT, JR = _link_jacobians(kin)
        m = arm.mass[:, None, None]
        lin = jnp.sum(m * JT, axis=0)
        ang = jnp.sum(
            jnp.einsum("iab,ibj->iaj", Iw, JR)
            + m * jnp.einsum("iab,ibj->iaj", rot.skew(kin.com), JT),
            axis=0,
        )
        cols.append(jnp.concatenate([lin, ang], axis=0))
    return HB, jnp.concatenate(cols, axis=1)


def momentum(
    model: RobotModel,
    q: Float[Array, "14"],
    base_twist: Float[Array, "6"],
    qdot: Float[Array, "14"],
) -> Float[Array, "6"]:
    """(P, L) of base + arms (eq. 6)."""
    HB, Hbm = momentum_matrices(model, q)
    return HB @ base_twist + Hbm @ qdot


def coupling_jacobian(model: RobotModel, q: Float[Array, "14"]) -> Float[Array, "6 14"]:
    r"""$J_{bm} = -H_B^{-1} H_{bm}$: the base twist that keeps the momentum of base + arms zero
    (eq. 7; this linear solve equals the paper's closed form with $I_s$ and $I_\Theta$)."""
    HB, Hbm = momentum_matrices(model, q)
    return -jnp.linalg.solve(HB, Hbm)


def generalized_jacobian(model: RobotModel, q: Float[Array, "14"]) -> Float[Array, "12 14"]:
    r"""The generalized Jacobian $J_g$ of the dual-arm robot (eqs. 9-10):

    $$\begin{pmatrix}\dot x_e^l \\ \dot x_e^r\end{pmatrix} = \begin{pmatrix} J_b^l J_{bm}^l +
    J_m^l & J_b^l J_{bm}^r \\ J_b^r J_{bm}^l & J_b^r J_{bm}^r + J_m^r\end{pmatrix}\dot\Theta,$$

    tool-tip twists of the free-floating system with zero momentum, in $\Sigma_0$.
    """
    ks = _kinematics(model, q)
    Jbm = coupling_jacobian(model, q)
    rows = []
    n0 = 0
    for kin in ks:
        n = kin.joint_axis.shape[0]
        Jm = jnp.zeros((6, model.num_joints), Jbm.dtype)
        Jm = Jm.at[:, n0 : n0 + n].set(_jacobian_at(kin, kin.ee_pos))
        rows.append(base_jacobian(kin.ee_pos) @ Jbm + Jm)
        n0 += n
    return jnp.concatenate(rows, axis=0)


def manipulability(model: RobotModel, q: Float[Array, "14"]) -> Float[Array, ""]:
    r"""$\sqrt{\det(J_g J_g^T)}$ (eq. 30; the objective's $M_{J_g}$ is its negative)."""
    Jg = generalized_jacobian(model, q)
    sign, logdet = jnp.linalg.slogdet(Jg @ Jg.T)
    return jnp.where(sign > 0, jnp.exp(0.5 * logdet), 0.0)


def desired_end_effector_poses(
    model: RobotModel, s: Float[Array, "12"]
) -> tuple[Float[Array, "2 3"], Float[Array, "2 3 3"]]:
    r"""Tool-tip poses that the closed chain (eq. 14) implies for target state `s`: position
    $p_t + R\,{}^t r_{ek}$, orientation $R\,R_{grasp,k}$."""
    R = rot.euler_zyx_to_matrix(s[3:6])
    pos = s[:3] + tgt.grasp_vectors(model.target, R)
    return pos, jnp.einsum("ij,kjl->kil", R, model.grasp_rot)


def pose_error(pos, R, pos_des, R_des) -> Float[Array, "6"]:
    r"""Twist-like error $(p_d - p,\; \log(R_d R^T))$ in $\Sigma_0$."""
    return jnp.concatenate([pos_des - pos, rot.rotation_vector(R_des @ R.T)])


def closure_residual(
    model: RobotModel, q: Float[Array, "14"], s: Float[Array, "12"]
) -> Float[Array, "2 6"]:
    """Position-level closure error (eq. 14) of both arms: (position error, rotation vector)."""
    pos, R = end_effector_poses(model, q)
    pos_d, R_d = desired_end_effector_poses(model, s)
    return jnp.stack([pose_error(pos[k], R[k], pos_d[k], R_d[k]) for k in range(2)])


def pinv(J: Float[Array, "6 n"], damping: float = 0.0) -> Float[Array, "n 6"]:
    r"""$J^+ = J^T (J J^T + \lambda^2 E)^{-1}$: the Moore-Penrose pseudoinverse of a full-row-rank
    $J$ for $\lambda = 0$ (eq. 18), damped least squares for $\lambda > 0$."""
    A = J @ J.T + (damping**2) * jnp.eye(J.shape[0], dtype=J.dtype)
    return jnp.linalg.solve(A, J).T


def joint_rates(
    model: RobotModel, q: Float[Array, "14"], ee_twists: Float[Array, "2 6"], damping: float = 0.0
) -> Float[Array, "14"]:
    r"""$\dot\Theta_d^{(k)} = (J_m^{(k)})^+\, \dot x_e^{(k)}$ (eq. 18), tool-tip twists relative to
    the base, in $\Sigma_0$ (eq. 17's rotation to the arm frame cancels in $J_m^+$)."""
    Jm = manipulator_jacobians(model, q)
    return jnp.concatenate([pinv(Jm[k], damping) @ ee_twists[k] for k in range(2)])


def joint_accelerations(
    model: RobotModel,
    q: Float[Array, "14"],
    qdot: Float[Array, "14"],
    ee_accels: Float[Array, "2 6"],
    damping: float = 0.0,
) -> Float[Array, "14"]:
    r"""$\ddot\Theta_d^{(k)} = (J_m^{(k)})^+(\ddot x_e^{(k)} - \dot J_m^{(k)}\dot\Theta_d^{(k)})$
    (eq. 18), with $\dot J_m \dot\Theta$ by forward-mode differentiation."""
    Jm, Jdot = jax.jvp(lambda qq: manipulator_jacobians(model, qq), (q,), (qdot,))
    ql_dot, qr_dot = model.split(qdot)
    out = []
    for k, qk in enumerate((ql_dot, qr_dot)):
        out.append(pinv(Jm[k], damping) @ (ee_accels[k] - Jdot[k] @ qk))
    return jnp.concatenate(out)


class DiffIK(eqx.Module):
    """Result of `differential_ik` (eqs. 15-18)."""

    ee_twist: Float[Array, "2 6"]
    ee_accel: Float[Array, "2 6"]
    qdot: Float[Array, "14"]
    qddot: Float[Array, "14"]
    closure: Float[Array, "2 6"]


def differential_ik(
    model: RobotModel,
    q: Float[Array, "14"],
    s: Float[Array, "12"],
    sdot: Float[Array, "12"],
    damping: float = 0.0,
) -> DiffIK:
    r"""Given the target state $s$ and its derivative, the tool-tip twists and accelerations
    (eqs. 15-16), the joint rates and accelerations (eqs. 17-18), and the position-level closure
    residual of eq. 14 at joint angles `q`."""
    tw = tgt.end_effector_twists(model.target, s)
    acc = tgt.end_effector_accelerations(model.target, s, sdot)
    qd = joint_rates(model, q, tw, damping)
    qdd = joint_accelerations(model, q, qd, acc, damping)
    return DiffIK(tw, acc, qd, qdd, closure_residual(model, q, s))


def closure_correction(
    model: RobotModel,
    q: Float[Array, "14"],
    s: Float[Array, "12"],
    iterations: int = 2,
    damping: float = 0.0,
) -> Float[Array, "14"]:
    r"""Newton steps $q \leftarrow q + J_m^+ e(q)$ on the closure error $e$ of eq. 14: the
    position-level correction that keeps integrated joint angles on the closed chain.  Each step
    is minimum-norm, like eq. 18, so it adds no self-motion."""

    def body(_, q):
        e = closure_residual(model, q, s)
        return q + joint_rates(model, q, e, damping)

    return jax.lax.fori_loop(0, iterations, body, q)


def keyframe_target_pose(model: RobotModel) -> Float[Array, "6"]:
    r"""The target pose (position, z-y-x Euler angles) on which `q_initial` closes the chain:
    read through the left weld, $R_t = R_{e,l} R_{grasp,l}^T$, $p_t = p_{e,l} - R_t\,{}^t r_{el}$."""
    pos, R = end_effector_poses(model, model.q_initial)
    Rt = R[0] @ model.grasp_rot[0].T
    return jnp.concatenate(
        [pos[0] - Rt @ model.target.grasp_points[0], rot.matrix_to_euler_zyx(Rt)]
    )


def closing_configuration(
    model: RobotModel,
    s: Float[Array, "12"],
    steps: int = 20,
    iterations: int = 10,
    damping: float = 1e-4,
) -> Float[Array, "14"]:
    """Joint angles that close the chain (eq. 14) on the pose of target state `s`: continuation
    from `q_initial` on the keyframe pose (`keyframe_target_pose`) along the straight line to
    the pose of `s`, with `closure_correction` at every one of `steps` stations.  On the
    keyframe pose itself it returns `q_initial` unchanged (zero error, zero correction).  Check
    `closure_residual` of the result: a pose beyond the arms' reach cannot be closed."""
    s = jnp.asarray(s)
    start = keyframe_target_pose(model)

    def station(k, q):
        lam = (k + 1) / steps
        pose = start + lam * (s[:6] - start)
        return closure_correction(model, q, jnp.concatenate([pose, s[6:]]), iterations, damping)

    return jax.lax.fori_loop(0, steps, station, model.q_initial)


class ArmReach(eqx.Module):
    r"""The position workspace of each S-R-S arm (see `arm_reach`): `shoulder` (2, 3) centres in
    $\Sigma_0$, `wrist` (2, 3) wrist centres in the target frame (where the closed chain puts
    them), `reach` (2,) $L_1 + L_2$ (m)."""

    shoulder: Float[Array, "2 3"]
    wrist: Float[Array, "2 3"]
    reach: Float[Array, "2"]


def arm_reach(model: RobotModel) -> ArmReach:
    r"""The reachable set of an S-R-S arm (paper Sec. 2.1: adjacent axes perpendicular, no
    offsets).  Joints 1-3 meet at the shoulder centre $S$ (anchor of joint 2), joints 5-7 at the
    wrist centre $W$ (anchor of joint 6), joint 4 is the elbow $E$.  $S$ is fixed to the base,
    $W$ fixed to the tool tip, and $|W - S|$ depends on the elbow angle alone, so (no joint
    limits) a tool pose is reachable iff $|L_1 - L_2| \le |W - S| \le L_1 + L_2$,
    $L_1 = |E - S|$, $L_2 = |W - E|$; the spherical wrist then sets any orientation.  With the
    tool tip welded to the grasp frame, $W = p_t + R\,{}^t w_k$: a function of the target pose.
    Everything is read from the forward kinematics at `q_initial` (the lengths and offsets are
    rigid, so any configuration gives the same)."""
    shoulder, wrist, reach = [], [], []
    for k, kin in enumerate(_kinematics(model, model.q_initial)):
        S, E, W = kin.joint_pos[1], kin.joint_pos[3], kin.joint_pos[5]
        w_tool = kin.ee_rot.T @ (W - kin.ee_pos)
        shoulder.append(S)
        wrist.append(model.target.grasp_points[k] + model.grasp_rot[k] @ w_tool)
        reach.append(jnp.linalg.norm(E - S) + jnp.linalg.norm(W - E))
    return ArmReach(jnp.stack(shoulder), jnp.stack(wrist), jnp.stack(reach))


def reach_ratios(
    model: RobotModel, pos: Float[Array, "3"], R: Float[Array, "3 3"]
) -> Float[Array, "2"]:
    """$|W_k - S_k| / (L_1 + L_2)$ for both arms at target pose (pos, R): above 1 the closed
    chain cannot be closed (see `arm_reach`)."""
    a = arm_reach(model)
    W = pos + a.wrist @ R.T
    return jnp.linalg.norm(W - a.shoulder, axis=-1) / a.reach
