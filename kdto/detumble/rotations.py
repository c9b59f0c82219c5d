r"""Rotations: skew matrices, z-y-x Euler angles and their rate maps, quaternions.

Conventions (the paper's Section 3.2):

- $\psi = (\alpha, \beta, \gamma)$ are z-y-x Euler angles, $R(\psi) = R_z(\alpha) R_y(\beta)
  R_x(\gamma)$ maps target-frame vectors to $\Sigma_0$.
- $\omega = N(\psi)\dot\psi$ is the angular velocity expressed in $\Sigma_0$ (eq. 23); $N$ is
  singular at $\beta = \pm\pi/2$ ($\det N = -\cos\beta$).
- Quaternions are $(w, x, y, z)$ with $w$ the scalar part (MuJoCo's order).

Every function is pure, works on the last axes of its inputs and is safe under `jit`, `vmap`
and `grad`.

The NumPy section at the end (`np_quat_to_matrix`, `np_matrix_to_euler_zyx`, `np_quat_angle`,
`np_rotate`, `np_rotate_inverse`) holds the same conventions for host-side post-processing of
recorded data (the MuJoCo cross-check, the MJCF loader), where a JAX round trip per array is
not wanted.  `__all__` lists the JAX functions only.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = [
    "quat_integrate",
    "skew",
    "unskew",
    "axis_angle_matrix",
    "euler_zyx_to_matrix",
    "matrix_to_euler_zyx",
    "euler_rate_matrix",
    "euler_rate_matrix_inv",
    "euler_rate_matrix_dot",
    "angular_velocity",
    "euler_rates",
    "angular_acceleration",
    "euler_accelerations",
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_multiply",
    "quat_conjugate",
    "quat_derivative",
    "euler_zyx_to_quat",
    "rotation_vector",
    "rotation_vector_to_matrix",
]


def skew(r: Float[Array, "... 3"]) -> Float[Array, "... 3 3"]:
    r"""The skew-symmetric matrix $r^\times$ with $r^\times a = r \times a$ (eq. 3)."""
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def unskew(m: Float[Array, "... 3 3"]) -> Float[Array, "... 3"]:
    """The vector of the skew-symmetric part of `m` (the inverse of `skew`)."""
    return 0.5 * jnp.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1
    )


def axis_angle_matrix(axis: Float[Array, "3"], angle: Float[Array, ""]) -> Float[Array, "3 3"]:
    r"""Rodrigues' formula $R = E + \sin\theta\, k^\times + (1 - \cos\theta)(k^\times)^2$ for a unit
    axis $k$."""
    k = skew(axis)
    return jnp.eye(3, dtype=k.dtype) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * (k @ k)


def euler_zyx_to_matrix(psi: Float[Array, "... 3"]) -> Float[Array, "... 3 3"]:
    r"""$R_z(\alpha) R_y(\beta) R_x(\gamma)$ for $\psi = (\alpha, \beta, \gamma)$."""
    a, b, g = psi[..., 0], psi[..., 1], psi[..., 2]
    ca, sa, cb, sb, cg, sg = jnp.cos(a), jnp.sin(a), jnp.cos(b), jnp.sin(b), jnp.cos(g), jnp.sin(g)
    return jnp.stack(
        [
            jnp.stack([ca * cb, ca * sb * sg - sa * cg, ca * sb * cg + sa * sg], -1),
            jnp.stack([sa * cb, sa * sb * sg + ca * cg, sa * sb * cg - ca * sg], -1),
            jnp.stack([-sb, cb * sg, cb * cg], -1),
        ],
        -2,
    )


def matrix_to_euler_zyx(R: Float[Array, "... 3 3"]) -> Float[Array, "... 3"]:
    r"""The z-y-x Euler angles of a rotation matrix, with $\beta \in [-\pi/2, \pi/2]$."""
    alpha = jnp.arctan2(R[..., 1, 0], R[..., 0, 0])
    beta = jnp.arcsin(jnp.clip(-R[..., 2, 0], -1.0, 1.0))
    gamma = jnp.arctan2(R[..., 2, 1], R[..., 2, 2])
    return jnp.stack([alpha, beta, gamma], -1)


def euler_rate_matrix(psi: Float[Array, "... 3"]) -> Float[Array, "... 3 3"]:
    r"""$N^\omega_{zyx}(\psi)$ of eq. 23: $\omega = N \dot\psi$, with $\omega$ in $\Sigma_0$.

    $$N = \begin{pmatrix} 0 & -s_\alpha & c_\alpha c_\beta \\ 0 & c_\alpha & s_\alpha c_\beta \\
    1 & 0 & -s_\beta \end{pmatrix}$$
    """
    a, b = psi[..., 0], psi[..., 1]
    ca, sa, cb, sb = jnp.cos(a), jnp.sin(a), jnp.cos(b), jnp.sin(b)
    o, one = jnp.zeros_like(a), jnp.ones_like(a)
    return jnp.stack(
        [
            jnp.stack([o, -sa, ca * cb], -1),
            jnp.stack([o, ca, sa * cb], -1),
            jnp.stack([one, o, -sb], -1),
        ],
        -2,
    )


def euler_rate_matrix_inv(psi: Float[Array, "... 3"]) -> Float[Array, "... 3 3"]:
    r"""$N^{-1}$ of eq. 24 in closed form (singular at $\cos\beta = 0$).

    $$N^{-1} = \begin{pmatrix} c_\alpha t_\beta & s_\alpha t_\beta & 1 \\ -s_\alpha & c_\alpha & 0
    \\ c_\alpha / c_\beta & s_\alpha / c_\beta & 0 \end{pmatrix}$$
    """
    a, b = psi[..., 0], psi[..., 1]
    ca, sa, cb, sb = jnp.cos(a), jnp.sin(a), jnp.cos(b), jnp.sin(b)
    o, one = jnp.zeros_like(a), jnp.ones_like(a)
    tb = sb / cb
    return jnp.stack(
        [
            jnp.stack([ca * tb, sa * tb, one], -1),
            jnp.stack([-sa, ca, o], -1),
            jnp.stack([ca / cb, sa / cb, o], -1),
        ],
        -2,
    )


def euler_rate_matrix_dot(
    psi: Float[Array, "... 3"], psidot: Float[Array, "... 3"]
) -> Float[Array, "... 3 3"]:
    r"""$\dot N = \partial_\alpha N\, \dot\alpha + \partial_\beta N\, \dot\beta$, used in eq. 25."""
    a, b = psi[..., 0], psi[..., 1]
    ad, bd = psidot[..., 0], psidot[..., 1]
    ca, sa, cb, sb = jnp.cos(a), jnp.sin(a), jnp.cos(b), jnp.sin(b)
    o = jnp.zeros_like(a)
    return jnp.stack(
        [
            jnp.stack([o, -ca * ad, -sa * cb * ad - ca * sb * bd], -1),
            jnp.stack([o, -sa * ad, ca * cb * ad - sa * sb * bd], -1),
            jnp.stack([o, o, -cb * bd], -1),
        ],
        -2,
    )


def angular_velocity(psi: Float[Array, "... 3"], psidot: Float[Array, "... 3"]) -> Array:
    r"""$\omega = N(\psi)\dot\psi$ (eq. 23)."""
    return jnp.einsum("...ij,...j->...i", euler_rate_matrix(psi), psidot)


def euler_rates(psi: Float[Array, "... 3"], omega: Float[Array, "... 3"]) -> Array:
    r"""$\dot\psi = N^{-1}(\psi)\,\omega$ (eq. 24)."""
    return jnp.einsum("...ij,...j->...i", euler_rate_matrix_inv(psi), omega)


def angular_acceleration(
    psi: Float[Array, "... 3"], psidot: Float[Array, "... 3"], psiddot: Float[Array, "... 3"]
) -> Array:
    r"""$\dot\omega = N\ddot\psi + \dot N\dot\psi$ (eq. 25, first line)."""
    return jnp.einsum("...ij,...j->...i", euler_rate_matrix(psi), psiddot) + jnp.einsum(
        "...ij,...j->...i", euler_rate_matrix_dot(psi, psidot), psidot
    )


def euler_accelerations(
    psi: Float[Array, "... 3"], psidot: Float[Array, "... 3"], omegadot: Float[Array, "... 3"]
) -> Array:
    r"""$\ddot\psi = N^{-1}(\dot\omega - \dot N\dot\psi)$ (eq. 25, second line)."""
    rhs = omegadot - jnp.einsum("...ij,...j->...i", euler_rate_matrix_dot(psi, psidot), psidot)
    return jnp.einsum("...ij,...j->...i", euler_rate_matrix_inv(psi), rhs)


def quat_to_matrix(q: Float[Array, "... 4"]) -> Float[Array, "... 3 3"]:
    """Rotation matrix of a quaternion (w, x, y, z); the quaternion is normalised first."""
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat(R: Float[Array, "3 3"]) -> Float[Array, "4"]:
    """Quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method, branch-free)."""
    tr = jnp.trace(R)
    cands = jnp.stack(
        [
            jnp.array([1.0 + tr, R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]),
            jnp.array(
                [R[2, 1] - R[1, 2], 1.0 + 2 * R[0, 0] - tr, R[0, 1] + R[1, 0], R[0, 2] + R[2, 0]]
            ),
            jnp.array(
                [R[0, 2] - R[2, 0], R[0, 1] + R[1, 0], 1.0 + 2 * R[1, 1] - tr, R[1, 2] + R[2, 1]]
            ),
            jnp.array(
                [R[1, 0] - R[0, 1], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], 1.0 + 2 * R[2, 2] - tr]
            ),
        ]
    )
    # Each candidate is 4 q_i q; pick the one with the largest |q_i| for accuracy.
    i = jnp.argmax(jnp.stack([tr, R[0, 0], R[1, 1], R[2, 2]]))
    q = cands[i]
    q = q / jnp.linalg.norm(q)
    return q * jnp.where(q[0] < 0, -1.0, 1.0)


def quat_multiply(p: Float[Array, "... 4"], q: Float[Array, "... 4"]) -> Float[Array, "... 4"]:
    """Hamilton product p * q."""
    pw, pv = p[..., :1], p[..., 1:]
    qw, qv = q[..., :1], q[..., 1:]
    w = pw * qw - jnp.sum(pv * qv, -1, keepdims=True)
    v = pw * qv + qw * pv + jnp.cross(pv, qv)
    return jnp.concatenate([w, v], -1)


def quat_integrate(q: Float[Array, "4"], v: Float[Array, "3"], dt) -> Float[Array, "4"]:
    r"""MuJoCo's free-joint quaternion update (`mju_quatIntegrate`): $q \otimes (\cosrac{|v|
    dt}{2}, \hat v \sinrac{|v| dt}{2})$, normalized, with $v$ the angular velocity in the body
    frame.  The norm is guarded at $v = 0$ (no rotation, finite gradients)."""
    sq = jnp.sum(v * v)
    nonzero = sq > 0
    n = jnp.sqrt(jnp.where(nonzero, sq, 1.0))
    axis = jnp.where(nonzero, v / n, jnp.zeros_like(v))
    half = 0.5 * dt * jnp.where(nonzero, n, 0.0)
    dq = jnp.concatenate([jnp.cos(half)[None], axis * jnp.sin(half)])
    out = quat_multiply(q, dq)
    return out / jnp.linalg.norm(out)


def quat_conjugate(q: Float[Array, "... 4"]) -> Float[Array, "... 4"]:
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_derivative(q: Float[Array, "4"], omega: Float[Array, "3"]) -> Float[Array, "4"]:
    r"""$\dot q = \tfrac12 (0, \omega) \otimes q$ for $\omega$ expressed in the fixed frame."""
    return 0.5 * quat_multiply(jnp.concatenate([jnp.zeros(1, omega.dtype), omega]), q)


def euler_zyx_to_quat(psi: Float[Array, "3"]) -> Float[Array, "4"]:
    """Quaternion of z-y-x Euler angles: q_z(alpha) q_y(beta) q_x(gamma)."""
    h = 0.5 * psi
    c, s = jnp.cos(h), jnp.sin(h)
    o = jnp.zeros((), psi.dtype)
    qz = jnp.stack([c[0], o, o, s[0]])
    qy = jnp.stack([c[1], o, s[1], o])
    qx = jnp.stack([c[2], s[2], o, o])
    return quat_multiply(quat_multiply(qz, qy), qx)


def rotation_vector(R: Float[Array, "... 3 3"]) -> Float[Array, "... 3"]:
    r"""The rotation vector $\theta k$ of $R$ (the SO(3) logarithm), for $\theta < \pi$.

    Uses $\theta / (2\sin\theta)$ with its series near $\theta = 0$, so the gradient is finite
    at the identity.
    """
    v = unskew(R)
    s2 = jnp.sum(v * v, axis=-1)
    c = 0.5 * (jnp.trace(R, axis1=-2, axis2=-1) - 1.0)
    small = s2 < 1e-12
    # sqrt only of a value bounded away from 0: the gradient of |v| at v = 0 is 0 * inf = NaN.
    s_safe = jnp.sqrt(jnp.where(small, 1.0, s2))
    theta = jnp.arctan2(s_safe, c)
    factor = jnp.where(small, 1.0 + s2 / 6.0, theta / s_safe)
    return v * factor[..., None]


def rotation_vector_to_matrix(v: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """The SO(3) exponential of a rotation vector, with a finite gradient at zero."""
    theta2 = jnp.sum(v * v)
    small = theta2 < 1e-12
    theta = jnp.sqrt(jnp.where(small, 1.0, theta2))
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(
        small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(theta)) / jnp.where(small, 1.0, theta2)
    )
    k = skew(v)
    return jnp.eye(3, dtype=v.dtype) + a * k + b * (k @ k)


# -- NumPy versions (host-side post-processing; not in `__all__`) --------------------------------


def np_quat_to_matrix(q) -> np.ndarray:
    """`quat_to_matrix` in NumPy: rotation matrices (..., 3, 3) of quaternions (..., 4)
    (w, x, y, z), each normalised first."""
    q = np.asarray(q, dtype=float)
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


def np_matrix_to_euler_zyx(R) -> np.ndarray:
    """`matrix_to_euler_zyx` in NumPy: z-y-x Euler angles (..., 3), beta in [-pi/2, pi/2]."""
    R = np.asarray(R, dtype=float)
    a = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    b = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    g = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    return np.stack([a, b, g], -1)


def np_quat_angle(q) -> np.ndarray:
    """The rotation angle in [0, pi] of quaternions (..., 4) (w, x, y, z), not necessarily
    normalised: 2 atan2(|v|, |w|)."""
    q = np.asarray(q, dtype=float)
    return 2 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), np.abs(q[..., 0]))


def np_rotate(R, v) -> np.ndarray:
    """R v over the leading axes of both (rotation matrices (..., 3, 3), vectors (..., 3))."""
    return np.einsum("...ij,...j->...i", R, v)


def np_rotate_inverse(R, v) -> np.ndarray:
    """R^T v over the leading axes of both."""
    return np.einsum("...ji,...j->...i", R, v)
