r"""The grasped tumbling target: inertia, grasp matrices, dynamics and base disturbance.

Everything is expressed in the base frame $\Sigma_0$ (the paper's left superscript 0), with the
target state of eq. 21

$$s = (p, \psi, v, \dot\psi) \in \mathbb{R}^{12},$$

$p$ the target CoM, $\psi$ its z-y-x Euler angles, and the control of eq. 21

$$F = (f_l, \tau_l, f_r, \tau_r) \in \mathbb{R}^{12},$$

the wrenches that the left and right end-effectors apply at the grasp points (force in N,
torque in N m, both in $\Sigma_0$).  A singularity-free alternative state
$s_q = (p, q, v, \omega) \in \mathbb{R}^{13}$ uses a unit quaternion and the angular velocity.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from kdto.detumble import rotations as rot

__all__ = [
    "TargetParams",
    "inertia_in_base",
    "omega_dot",
    "mass_matrix",
    "coriolis",
    "grasp_vectors",
    "grasp_matrix",
    "grasp_matrix_dot",
    "grasp_matrices",
    "total_wrench",
    "disturbance_wrench",
    "disturbance_wrench_from_arms",
    "state_derivative",
    "state_derivative_quat",
    "required_wrench",
    "twist",
    "end_effector_twists",
    "end_effector_accelerations",
    "angular_momentum",
    "linear_momentum",
    "min_norm_split",
    "euler_to_quat_state",
    "quat_to_euler_state",
]


class TargetParams(eqx.Module):
    """Mass properties and grasp points of the target (a pytree of arrays).

    **Fields:**

    - `mass`: $m_t$ in kg, shape ().
    - `inertia`: ${}^t I_t$ about the CoM in the target frame, kg m^2, shape (3, 3).
    - `grasp_points`: ${}^t r^t_{el}, {}^t r^t_{er}$, CoM-to-grasp-point vectors in the target
      frame, m, shape (2, 3) (left, right).
    """

    mass: Float[Array, ""]
    inertia: Float[Array, "3 3"]
    grasp_points: Float[Array, "2 3"]


def inertia_in_base(target: TargetParams, R: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    r"""${}^0 I_t = R\, {}^t I_t R^T$ (used in eq. 13)."""
    return R @ target.inertia @ R.T


def _inverse3(A: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    r"""$A^{-1}$ of a 3 x 3 matrix by its adjugate: rows $(a_2\times a_3, a_3\times a_1,
    a_1\times a_2) / \det A$, $a_i$ the columns.  Elementwise arithmetic only: no LU factor
    in the traced point functions, whose derivatives the solver takes every iteration."""
    a1, a2, a3 = A[:, 0], A[:, 1], A[:, 2]
    adj = jnp.stack([jnp.cross(a2, a3), jnp.cross(a3, a1), jnp.cross(a1, a2)])
    return adj / jnp.dot(a1, adj[0])


def omega_dot(
    target: TargetParams, R: Float[Array, "3 3"], omega: Float[Array, "3"], tau: Float[Array, "3"]
) -> Float[Array, "3"]:
    r"""$\dot\omega = {}^0I_t^{-1}(\tau - \omega \times {}^0I_t\omega)$ (Euler's equation, eq. 22),
    with ${}^0I_t^{-1} = R\,{}^tI_t^{-1}R^T$: the body-frame inertia is inverted in closed form
    (`_inverse3`; it does not depend on the state), so no linear solve is traced."""
    I = inertia_in_base(target, R)
    return R @ (_inverse3(target.inertia) @ (R.T @ (tau - jnp.cross(omega, I @ omega))))


def mass_matrix(target: TargetParams, R: Float[Array, "3 3"]) -> Float[Array, "6 6"]:
    r"""${}^0 M_t = \mathrm{diag}(m_t E_3, {}^0 I_t)$ (eq. 13)."""
    m = target.mass * jnp.eye(3, dtype=R.dtype)
    z = jnp.zeros((3, 3), R.dtype)
    return jnp.block([[m, z], [z, inertia_in_base(target, R)]])


def coriolis(
    target: TargetParams, R: Float[Array, "3 3"], omega: Float[Array, "3"]
) -> Float[Array, "6"]:
    r"""${}^0 C_t = (0, \omega \times ({}^0 I_t \omega))$ (eq. 13)."""
    I = inertia_in_base(target, R)
    return jnp.concatenate([jnp.zeros(3, omega.dtype), jnp.cross(omega, I @ omega)])


def grasp_vectors(target: TargetParams, R: Float[Array, "3 3"]) -> Float[Array, "2 3"]:
    r"""${}^0 r^t_{ek} = R\, {}^t r^t_{ek}$, CoM to grasp point in $\Sigma_0$."""
    return target.grasp_points @ R.T


def grasp_matrix(r: Float[Array, "3"]) -> Float[Array, "6 6"]:
    r"""$G_k = \begin{pmatrix} E_3 & O_3 \\ r^\times & E_3 \end{pmatrix}$, so that
    $G_k^T = \begin{pmatrix} E_3 & -r^\times \\ O_3 & E_3 \end{pmatrix}$ maps the target twist
    to the grasp-point twist (eq. 15)."""
    e, z = jnp.eye(3, dtype=r.dtype), jnp.zeros((3, 3), r.dtype)
    return jnp.block([[e, z], [rot.skew(r), e]])


def grasp_matrix_dot(r: Float[Array, "3"], omega: Float[Array, "3"]) -> Float[Array, "6 6"]:
    r"""$\dot G_k$, with $\dot r = \omega \times r$ (used in eq. 16)."""
    z = jnp.zeros((3, 3), r.dtype)
    return jnp.block([[z, z], [rot.skew(jnp.cross(omega, r)), z]])


def grasp_matrices(target: TargetParams, R: Float[Array, "3 3"]) -> Float[Array, "6 12"]:
    r"""$G = (G_l\; G_r)$, so that $F_t = G F$ (eq. 12 with $F_{ext} = 0$)."""
    r = grasp_vectors(target, R)
    return jnp.concatenate([grasp_matrix(r[0]), grasp_matrix(r[1])], axis=1)


def total_wrench(
    target: TargetParams, R: Float[Array, "3 3"], F: Float[Array, "12"]
) -> Float[Array, "6"]:
    r"""${}^0 F_t = G_l F_l + G_r F_r$ about the target CoM (eq. 12)."""
    return grasp_matrices(target, R) @ F


def disturbance_wrench(p: Float[Array, "3"], F_t: Float[Array, "6"]) -> Float[Array, "6"]:
    r"""The wrench on the base about its CoM (eq. 20):

    $${}^0F^f_{dis} = -\begin{pmatrix} E_3 & O_3 \\ {}^0 r_t^\times & E_3 \end{pmatrix} {}^0F_t,$$

    with ${}^0 r_t = p$ the target CoM seen from the base CoM.
    """
    f, tau = F_t[:3], F_t[3:]
    return -jnp.concatenate([f, jnp.cross(p, f) + tau])


def disturbance_wrench_from_arms(
    target: TargetParams, s: Float[Array, "12"], F: Float[Array, "12"]
) -> Float[Array, "6"]:
    r"""The same wrench summed arm by arm from the grasp-point positions (eq. 19)."""
    p, R = s[:3], rot.euler_zyx_to_matrix(s[3:6])
    r = grasp_vectors(target, R)
    out = jnp.zeros(6, F.dtype)
    for k in range(2):
        f, tau = F[6 * k : 6 * k + 3], F[6 * k + 3 : 6 * k + 6]
        out = out - jnp.concatenate([f, jnp.cross(p + r[k], f) + tau])
    return out


def twist(s: Float[Array, "12"]) -> Float[Array, "6"]:
    r"""${}^0\dot x_t = (v, \omega)$ with $\omega = N\dot\psi$ (eq. 23)."""
    return jnp.concatenate([s[6:9], rot.angular_velocity(s[3:6], s[9:12])])


def state_derivative(
    target: TargetParams, s: Float[Array, "12"], F: Float[Array, "12"]
) -> Float[Array, "12"]:
    r"""$\dot s$ for the Euler-angle state (eq. 22 with eqs. 23-25).

    $$m_t \dot v = f_t, \quad {}^0I_t\dot\omega + \omega \times {}^0I_t\omega = \tau_t, \quad
    \ddot\psi = N^{-1}(\dot\omega - \dot N\dot\psi).$$
    """
    psi, v, psid = s[3:6], s[6:9], s[9:12]
    R = rot.euler_zyx_to_matrix(psi)
    omega = rot.angular_velocity(psi, psid)
    F_t = total_wrench(target, R, F)
    vdot = F_t[:3] / target.mass
    omegadot = omega_dot(target, R, omega, F_t[3:])
    psiddot = rot.euler_accelerations(psi, psid, omegadot)
    return jnp.concatenate([v, psid, vdot, psiddot])


def state_derivative_quat(
    target: TargetParams, sq: Float[Array, "13"], F: Float[Array, "12"], stabilization: float = 1.0
) -> Float[Array, "13"]:
    r"""$\dot s_q$ for the quaternion state $s_q = (p, q, v, \omega)$, $\omega$ in $\Sigma_0$.

    $\dot q = \tfrac12 (0,\omega)\otimes q + k(1 - |q|^2) q$: the second term (gain
    `stabilization`, 1/s) vanishes on the unit sphere and makes it attractive, so collocation
    errors do not let $|q|$ drift.  The rest is eq. 22 without the Euler maps.
    """
    q, v, omega = sq[3:7], sq[7:10], sq[10:13]
    R = rot.quat_to_matrix(q)
    F_t = total_wrench(target, R, F)
    qdot = rot.quat_derivative(q, omega) + stabilization * (1.0 - jnp.sum(q * q)) * q
    vdot = F_t[:3] / target.mass
    omegadot = omega_dot(target, R, omega, F_t[3:])
    return jnp.concatenate([v, qdot, vdot, omegadot])


def required_wrench(
    target: TargetParams, s: Float[Array, "12"], sdot: Float[Array, "12"]
) -> Float[Array, "6"]:
    r"""Inverse dynamics: $F_t = {}^0M_t\, \ddot x_t + {}^0C_t$ (eq. 11) for a given motion.

    Used to replay one planned trajectory on a target of other mass (the paper's Fig. 9).
    """
    psi, psid, psidd = s[3:6], s[9:12], sdot[9:12]
    R = rot.euler_zyx_to_matrix(psi)
    omega = rot.angular_velocity(psi, psid)
    omegadot = rot.angular_acceleration(psi, psid, psidd)
    acc = jnp.concatenate([sdot[6:9], omegadot])
    return mass_matrix(target, R) @ acc + coriolis(target, R, omega)


def end_effector_twists(target: TargetParams, s: Float[Array, "12"]) -> Float[Array, "2 6"]:
    r"""${}^0\dot x_e^{(k)} = G_k^T\, {}^0\dot x_t$ for k = l, r (eq. 15)."""
    R = rot.euler_zyx_to_matrix(s[3:6])
    r = grasp_vectors(target, R)
    xt = twist(s)
    return jnp.stack([grasp_matrix(r[k]).T @ xt for k in range(2)])


def end_effector_accelerations(
    target: TargetParams, s: Float[Array, "12"], sdot: Float[Array, "12"]
) -> Float[Array, "2 6"]:
    r"""${}^0\ddot x_e^{(k)} = G_k^T\ddot x_t + \dot G_k^T \dot x_t$ (eq. 16)."""
    psi, psid = s[3:6], s[9:12]
    R = rot.euler_zyx_to_matrix(psi)
    r = grasp_vectors(target, R)
    omega = rot.angular_velocity(psi, psid)
    xt = jnp.concatenate([s[6:9], omega])
    xtdd = jnp.concatenate([sdot[6:9], rot.angular_acceleration(psi, psid, sdot[9:12])])
    return jnp.stack(
        [grasp_matrix(r[k]).T @ xtdd + grasp_matrix_dot(r[k], omega).T @ xt for k in range(2)]
    )


def linear_momentum(target: TargetParams, s: Float[Array, "12"]) -> Float[Array, "3"]:
    return target.mass * s[6:9]


def angular_momentum(target: TargetParams, s: Float[Array, "12"]) -> Float[Array, "3"]:
    r"""$L = p \times m_t v + {}^0I_t\omega$, about the base CoM (origin of $\Sigma_0$).

    With $\Sigma_0$ taken as inertial (the planner's model), $\dot L = -\tau_{dis}$, so
    $\int_0^T \tau_{dis}\,dt = L(0) - L(T)$.
    """
    p, psi = s[:3], s[3:6]
    R = rot.euler_zyx_to_matrix(psi)
    omega = rot.angular_velocity(psi, s[9:12])
    return jnp.cross(p, target.mass * s[6:9]) + inertia_in_base(target, R) @ omega


def min_norm_split(
    target: TargetParams, R: Float[Array, "3 3"], F_t: Float[Array, "6"]
) -> Float[Array, "12"]:
    r"""The minimum-norm arm wrenches $F = G^T (G G^T)^{-1} F_t$ with zero internal (squeeze)
    wrench (one of the distributions the paper's Section 2.3 allows, ref. [32])."""
    G = grasp_matrices(target, R)
    return G.T @ jnp.linalg.solve(G @ G.T, F_t)


def euler_to_quat_state(s: Float[Array, "12"]) -> Float[Array, "13"]:
    """(p, psi, v, psidot) -> (p, q, v, omega)."""
    q = rot.euler_zyx_to_quat(s[3:6])
    return jnp.concatenate([s[:3], q, s[6:9], rot.angular_velocity(s[3:6], s[9:12])])


def quat_to_euler_state(sq: Float[Array, "13"]) -> Float[Array, "12"]:
    """(p, q, v, omega) -> (p, psi, v, psidot); singular where cos(beta) = 0."""
    R = rot.quat_to_matrix(sq[3:7])
    psi = rot.matrix_to_euler_zyx(R)
    return jnp.concatenate([sq[:3], psi, sq[7:10], rot.euler_rates(psi, sq[10:13])])
