"""Tests of kdto.detumble.rotations against independent numpy constructions and finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kdto.detumble import rotations as rot

H = 1e-5  # central-difference step (error ~ h^2 ~ 1e-10, roundoff ~ 1e-11)
FD_TOL = 1e-7


# ---------------------------------------------------------------- independent numpy helpers


def np_rx(g):
    c, s = np.cos(g), np.sin(g)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def np_ry(b):
    c, s = np.cos(b), np.sin(b)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def np_rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def np_euler(psi):
    return np_rz(psi[0]) @ np_ry(psi[1]) @ np_rx(psi[2])


def np_skew(r):
    return np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])


def np_unskew(m):
    return 0.5 * np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])


def np_expm_so3(v):
    """exp(v^x) by a truncated Taylor series of the matrix exponential (no Rodrigues)."""
    A = np_skew(v)
    out, term = np.eye(3), np.eye(3)
    for k in range(1, 40):
        term = term @ A / k
        out = out + term
    return out


def random_psi(rng, n=None, beta_max=1.3):
    shape = (3,) if n is None else (n, 3)
    psi = rng.uniform(-np.pi, np.pi, shape)
    psi[..., 1] = rng.uniform(-beta_max, beta_max, shape[:-1])
    return psi


def random_rotation(rng):
    v = rng.normal(size=3)
    v *= rng.uniform(0.1, 3.0) / np.linalg.norm(v)
    return np_expm_so3(v)


def random_unit_quat(rng):
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def fd(f, x, dx, h=H):
    """Central difference of f along direction dx at x."""
    return (np.asarray(f(x + h * dx)) - np.asarray(f(x - h * dx))) / (2 * h)


# ---------------------------------------------------------------- skew / axis-angle


def test_skew_is_cross_product_and_unskew_inverts_it():
    rng = np.random.default_rng(0)
    for _ in range(5):
        r, a = rng.normal(size=3), rng.normal(size=3)
        S = np.asarray(rot.skew(jnp.asarray(r)))
        np.testing.assert_allclose(S @ a, np.cross(r, a), atol=1e-14)
        np.testing.assert_allclose(S, -S.T, atol=0)
        np.testing.assert_allclose(rot.unskew(jnp.asarray(S)), r, atol=1e-14)


def test_axis_angle_matrix_matches_elementary_rotations():
    rng = np.random.default_rng(1)
    for _ in range(4):
        t = rng.uniform(-np.pi, np.pi)
        for axis, ref in ((np.eye(3)[0], np_rx), (np.eye(3)[1], np_ry), (np.eye(3)[2], np_rz)):
            np.testing.assert_allclose(
                rot.axis_angle_matrix(jnp.asarray(axis), t), ref(t), atol=1e-14
            )
        k = rng.normal(size=3)
        k /= np.linalg.norm(k)
        np.testing.assert_allclose(
            rot.axis_angle_matrix(jnp.asarray(k), t), np_expm_so3(t * k), atol=1e-12
        )


# ---------------------------------------------------------------- Euler angles


def test_euler_zyx_to_matrix_equals_rz_ry_rx():
    rng = np.random.default_rng(2)
    psis = random_psi(rng, 20, beta_max=np.pi)
    for psi in psis:
        np.testing.assert_allclose(
            rot.euler_zyx_to_matrix(jnp.asarray(psi)), np_euler(psi), atol=1e-14
        )
    # batched input
    np.testing.assert_allclose(
        rot.euler_zyx_to_matrix(jnp.asarray(psis)),
        np.stack([np_euler(p) for p in psis]),
        atol=1e-14,
    )


def test_matrix_to_euler_zyx_round_trip():
    rng = np.random.default_rng(3)
    psis = random_psi(rng, 30, beta_max=np.pi / 2 - 1e-3)
    for psi in psis:
        back = np.asarray(rot.matrix_to_euler_zyx(jnp.asarray(np_euler(psi))))
        np.testing.assert_allclose(back, psi, atol=1e-9)
    back = rot.matrix_to_euler_zyx(jnp.asarray(np.stack([np_euler(p) for p in psis])))
    np.testing.assert_allclose(back, psis, atol=1e-9)


def _omega_fd(psi, psid):
    """omega from omega^x = dR/dt R^T with R(psi + t psid), central differences."""
    R = np_euler(psi)
    Rdot = fd(np_euler, psi, psid)
    W = Rdot @ R.T
    np.testing.assert_allclose(W, -W.T, atol=1e-8)  # dR/dt R^T is skew
    return np_unskew(W)


def test_euler_rate_matrix_against_finite_differences():
    rng = np.random.default_rng(4)
    for _ in range(10):
        psi, psid = random_psi(rng), rng.normal(size=3)
        N = np.asarray(rot.euler_rate_matrix(jnp.asarray(psi)))
        np.testing.assert_allclose(N @ psid, _omega_fd(psi, psid), atol=FD_TOL)
        np.testing.assert_allclose(
            rot.angular_velocity(jnp.asarray(psi), jnp.asarray(psid)), N @ psid, atol=1e-14
        )


def test_euler_rate_matrix_inverse_and_determinant():
    rng = np.random.default_rng(5)
    psis = random_psi(rng, 20, beta_max=1.5)
    for psi in psis:
        N = np.asarray(rot.euler_rate_matrix(jnp.asarray(psi)))
        Ninv = np.asarray(rot.euler_rate_matrix_inv(jnp.asarray(psi)))
        np.testing.assert_allclose(N @ Ninv, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(Ninv @ N, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(N), -np.cos(psi[1]), atol=1e-13)
        omega = rng.normal(size=3)
        psid = np.asarray(rot.euler_rates(jnp.asarray(psi), jnp.asarray(omega)))
        np.testing.assert_allclose(
            _omega_fd(psi, psid), omega, atol=FD_TOL * (1 + np.abs(psid).max())
        )


def test_euler_rate_matrix_dot_against_finite_differences():
    rng = np.random.default_rng(6)
    for _ in range(10):
        psi, psid = random_psi(rng), rng.normal(size=3)
        Nd = rot.euler_rate_matrix_dot(jnp.asarray(psi), jnp.asarray(psid))
        Nd_fd = fd(lambda x: rot.euler_rate_matrix(jnp.asarray(x)), psi, psid)
        np.testing.assert_allclose(Nd, Nd_fd, atol=FD_TOL)


def test_angular_acceleration_and_euler_accelerations():
    rng = np.random.default_rng(7)
    for _ in range(10):
        psi0, psid0, psidd0 = random_psi(rng), rng.normal(size=3), rng.normal(size=3)

        def omega_of_t(t):
            psi = psi0 + psid0 * t + 0.5 * psidd0 * t**2
            psid = psid0 + psidd0 * t
            return _omega_fd(psi, psid)

        # nested central differences: use a coarser outer step
        h = 1e-4
        omegadot_fd = (omega_of_t(h) - omega_of_t(-h)) / (2 * h)
        args = tuple(jnp.asarray(x) for x in (psi0, psid0, psidd0))
        omegadot = np.asarray(rot.angular_acceleration(*args))
        np.testing.assert_allclose(omegadot, omegadot_fd, atol=1e-5)
        # and against differentiating omega = N(psi(t)) psi'(t) in closed form
        omega_exact = lambda t: np_omega(psi0 + psid0 * t + 0.5 * psidd0 * t**2, psid0 + psidd0 * t)
        np.testing.assert_allclose(
            omegadot, (omega_exact(H) - omega_exact(-H)) / (2 * H), atol=FD_TOL
        )
        # mutual inverses
        back = rot.euler_accelerations(args[0], args[1], jnp.asarray(omegadot))
        np.testing.assert_allclose(back, psidd0, atol=1e-11)
        wd = rng.normal(size=3)
        psidd = rot.euler_accelerations(args[0], args[1], jnp.asarray(wd))
        np.testing.assert_allclose(
            rot.angular_acceleration(args[0], args[1], psidd), wd, atol=1e-11
        )


def np_omega(psi, psid):
    """omega = N psid with N written out from eq. 23 of the paper."""
    a, b = psi[0], psi[1]
    N = np.array(
        [
            [0.0, -np.sin(a), np.cos(a) * np.cos(b)],
            [0.0, np.cos(a), np.sin(a) * np.cos(b)],
            [1.0, 0.0, -np.sin(b)],
        ]
    )
    return N @ psid


# ---------------------------------------------------------------- quaternions


def np_quat_from_axis_angle(k, t):
    k = np.asarray(k, float) / np.linalg.norm(k)
    return np.concatenate([[np.cos(t / 2)], np.sin(t / 2) * k])


def test_quat_to_matrix_against_axis_angle():
    rng = np.random.default_rng(8)
    for _ in range(10):
        k, t = rng.normal(size=3), rng.uniform(-np.pi, np.pi)
        q = np_quat_from_axis_angle(k, t)
        expected = np_expm_so3(t * k / np.linalg.norm(k))
        np.testing.assert_allclose(rot.quat_to_matrix(jnp.asarray(q)), expected, atol=1e-12)
        # normalised first: a scaled quaternion gives the same rotation
        np.testing.assert_allclose(rot.quat_to_matrix(jnp.asarray(3.7 * q)), expected, atol=1e-12)


def test_euler_zyx_to_quat_matches_matrix():
    rng = np.random.default_rng(9)
    for psi in random_psi(rng, 15, beta_max=np.pi):
        q = np.asarray(rot.euler_zyx_to_quat(jnp.asarray(psi)))
        np.testing.assert_allclose(np.linalg.norm(q), 1.0, atol=1e-14)
        np.testing.assert_allclose(rot.quat_to_matrix(jnp.asarray(q)), np_euler(psi), atol=1e-12)


def test_quat_multiply_and_conjugate():
    rng = np.random.default_rng(10)
    for _ in range(5):
        p, q = random_unit_quat(rng), random_unit_quat(rng)
        Rp, Rq = (np.asarray(rot.quat_to_matrix(jnp.asarray(x))) for x in (p, q))
        pq = rot.quat_multiply(jnp.asarray(p), jnp.asarray(q))
        np.testing.assert_allclose(rot.quat_to_matrix(pq), Rp @ Rq, atol=1e-12)
        qc = rot.quat_conjugate(jnp.asarray(q))
        np.testing.assert_allclose(rot.quat_to_matrix(qc), Rq.T, atol=1e-12)
        np.testing.assert_allclose(
            rot.quat_multiply(jnp.asarray(q), qc), [1.0, 0.0, 0.0, 0.0], atol=1e-14
        )


def _special_rotations():
    """Rotations that exercise every branch of Shepperd's method (large trace, large R_ii)."""
    out = [np.eye(3)]
    for axis in np.eye(3):
        for t in (np.pi, np.pi - 1e-3, 2.5, -2.9):
            out.append(np_expm_so3(t * axis))
    out.append(np_expm_so3(np.pi * np.array([1.0, 1.0, 0.0]) / np.sqrt(2)))
    out.append(np_expm_so3(np.pi * np.array([0.0, 1.0, 1.0]) / np.sqrt(2)))
    return out


def test_matrix_to_quat_round_trip():
    rng = np.random.default_rng(11)
    Rs = [random_rotation(rng) for _ in range(20)] + _special_rotations()
    for R in Rs:
        q = np.asarray(rot.matrix_to_quat(jnp.asarray(R)))
        assert q[0] >= 0
        np.testing.assert_allclose(np.linalg.norm(q), 1.0, atol=1e-14)
        np.testing.assert_allclose(rot.quat_to_matrix(jnp.asarray(q)), R, atol=1e-12)
    for _ in range(20):
        q = random_unit_quat(rng)
        back = np.asarray(rot.matrix_to_quat(rot.quat_to_matrix(jnp.asarray(q))))
        sign = np.sign(back @ q)
        np.testing.assert_allclose(sign * back, q, atol=1e-12)


def test_quat_derivative_against_finite_differences():
    rng = np.random.default_rng(12)
    for _ in range(10):
        R0, omega = random_rotation(rng), rng.normal(size=3)
        q0 = np.asarray(rot.matrix_to_quat(jnp.asarray(R0)))
        if q0[0] < 0.2:  # keep the w >= 0 convention continuous around t = 0
            continue

        def q_of_t(t):
            # dR/dt = omega^x R  =>  R(t) = exp(t omega^x) R0
            q = np.asarray(rot.matrix_to_quat(jnp.asarray(np_expm_so3(t * omega) @ R0)))
            return q * np.sign(q @ q0)

        qdot_fd = (q_of_t(H) - q_of_t(-H)) / (2 * H)
        qdot = rot.quat_derivative(jnp.asarray(q0), jnp.asarray(omega))
        np.testing.assert_allclose(qdot, qdot_fd, atol=FD_TOL)


# ---------------------------------------------------------------- rotation vector


def test_quat_integrate_matches_mujoco():
    """The free-joint update of the MJX engine (kdto/detumble/sim/engine.py) against MuJoCo's
    own C function `mju_quatIntegrate`, including a zero angular velocity."""
    import mujoco

    rng = np.random.default_rng(7)
    for k in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        v = rng.normal(size=3) * (0.0 if k == 0 else rng.uniform(0.1, 5.0))
        dt = rng.uniform(1e-3, 0.5)
        ref = q.copy()
        mujoco.mju_quatIntegrate(ref, v, dt)
        np.testing.assert_allclose(rot.quat_integrate(jnp.asarray(q), jnp.asarray(v), dt), ref,
                                   rtol=0, atol=1e-13)  # fmt: skip
    g = jax.grad(lambda v: rot.quat_integrate(jnp.asarray(q), v, 0.1)[1])(jnp.zeros(3))
    assert np.all(np.isfinite(g))


def test_rotation_vector_round_trip():
    rng = np.random.default_rng(13)
    vs = []
    for _ in range(20):
        v = rng.normal(size=3)
        vs.append(v * rng.uniform(0.0, np.pi - 0.05) / np.linalg.norm(v))
    for scale in (1e-9, 1e-7, 1e-6, 2e-6, 1e-5):  # around the small-angle switch
        v = rng.normal(size=3)
        vs.append(scale * v / np.linalg.norm(v))
    vs.append(np.zeros(3))
    for v in vs:
        R = np.asarray(rot.rotation_vector_to_matrix(jnp.asarray(v)))
        np.testing.assert_allclose(R, np_expm_so3(v), atol=1e-12)
        np.testing.assert_allclose(rot.rotation_vector(jnp.asarray(R)), v, atol=1e-10)
        np.testing.assert_allclose(rot.rotation_vector(jnp.asarray(np_expm_so3(v))), v, atol=1e-10)
    # batched rotation_vector
    Rs = np.stack([np_expm_so3(v) for v in vs])
    np.testing.assert_allclose(rot.rotation_vector(jnp.asarray(Rs)), np.stack(vs), atol=1e-10)


def test_rotation_vector_gradient_finite_at_identity():
    g = jax.jit(jax.grad(lambda R: jnp.sum(rot.rotation_vector(R) * jnp.array([1.0, 2.0, 3.0]))))(
        jnp.eye(3)
    )
    assert np.all(np.isfinite(np.asarray(g)))
    # d log / dR at E applied to a skew perturbation W is unskew(W)
    W = np_skew(np.array([0.3, -0.2, 0.5]))
    jvp = jax.jit(lambda W: jax.jvp(rot.rotation_vector, (jnp.eye(3),), (W,))[1])(jnp.asarray(W))
    np.testing.assert_allclose(jvp, [0.3, -0.2, 0.5], atol=1e-14)
    np.testing.assert_allclose(np.sum(np.asarray(g) * W), 0.3 - 0.4 + 1.5, atol=1e-14)
    # log(exp(v)) = v has identity Jacobian at v = 0, in both modes
    f = lambda v: rot.rotation_vector(rot.rotation_vector_to_matrix(v))
    for jac in (jax.jacfwd, jax.jacrev):
        J = np.asarray(jax.jit(jac(f))(jnp.zeros(3)))
        assert np.all(np.isfinite(J))
        np.testing.assert_allclose(J, np.eye(3), atol=1e-14)
    # the exponential's Jacobian at 0: d exp(v) / dv_i = e_i^x
    Jexp = np.asarray(jax.jit(jax.jacfwd(rot.rotation_vector_to_matrix))(jnp.zeros(3)))
    for i in range(3):
        np.testing.assert_allclose(Jexp[..., i], np_skew(np.eye(3)[i]), atol=1e-14)


def test_rotation_vector_gradient_matches_finite_differences():
    rng = np.random.default_rng(14)
    f = jax.jit(jax.jacfwd(lambda v: rot.rotation_vector(rot.rotation_vector_to_matrix(v))))
    for _ in range(5):
        v = rng.normal(size=3)
        v *= rng.uniform(0.2, 2.5) / np.linalg.norm(v)
        J = np.asarray(f(jnp.asarray(v)))
        np.testing.assert_allclose(J, np.eye(3), atol=1e-10)
    g = jax.jit(jax.jacrev(rot.rotation_vector))
    for _ in range(5):
        R, W = random_rotation(rng), np_skew(rng.normal(size=3))
        dR = W @ R
        lhs = np.tensordot(np.asarray(g(jnp.asarray(R))), dR, axes=2)
        rhs = fd(lambda x: rot.rotation_vector(jnp.asarray(x)), R, dR)
        np.testing.assert_allclose(lhs, rhs, atol=FD_TOL)


# ---------------------------------------------------------------- jit / vmap


def _psi(rng):
    return random_psi(rng)


def _rotm(rng):
    return random_rotation(rng)


def _vec(rng):
    return rng.normal(size=3)


def _unit(rng):
    k = rng.normal(size=3)
    return k / np.linalg.norm(k)


def _angle(rng):
    return np.asarray(rng.uniform(-np.pi, np.pi))


def _quat(rng):
    return random_unit_quat(rng)


def _mat(rng):
    return rng.normal(size=(3, 3))


def _rotvec(rng):
    v = rng.normal(size=3)
    return v * rng.uniform(0.0, 3.0) / np.linalg.norm(v)


CASES = {
    "skew": (rot.skew, (_vec,)),
    "unskew": (rot.unskew, (_mat,)),
    "axis_angle_matrix": (rot.axis_angle_matrix, (_unit, _angle)),
    "euler_zyx_to_matrix": (rot.euler_zyx_to_matrix, (_psi,)),
    "matrix_to_euler_zyx": (rot.matrix_to_euler_zyx, (_rotm,)),
    "euler_rate_matrix": (rot.euler_rate_matrix, (_psi,)),
    "euler_rate_matrix_inv": (rot.euler_rate_matrix_inv, (_psi,)),
    "euler_rate_matrix_dot": (rot.euler_rate_matrix_dot, (_psi, _vec)),
    "angular_velocity": (rot.angular_velocity, (_psi, _vec)),
    "euler_rates": (rot.euler_rates, (_psi, _vec)),
    "angular_acceleration": (rot.angular_acceleration, (_psi, _vec, _vec)),
    "euler_accelerations": (rot.euler_accelerations, (_psi, _vec, _vec)),
    "quat_to_matrix": (rot.quat_to_matrix, (_quat,)),
    "matrix_to_quat": (rot.matrix_to_quat, (_rotm,)),
    "quat_multiply": (rot.quat_multiply, (_quat, _quat)),
    "quat_conjugate": (rot.quat_conjugate, (_quat,)),
    "quat_derivative": (rot.quat_derivative, (_quat, _vec)),
    "quat_integrate": (rot.quat_integrate, (_quat, _vec, _angle)),
    "euler_zyx_to_quat": (rot.euler_zyx_to_quat, (_psi,)),
    "rotation_vector": (rot.rotation_vector, (_rotm,)),
    "rotation_vector_to_matrix": (rot.rotation_vector_to_matrix, (_rotvec,)),
}


def test_cases_cover_public_api():
    assert set(CASES) <= set(rot.__all__)
    missing = set(rot.__all__) - set(CASES)
    assert not missing, f"public functions without a jit/vmap test: {missing}"


@pytest.mark.parametrize("name", sorted(CASES))
def test_jit_equals_eager_and_vmap_equals_loop(name):
    fn, makers = CASES[name]
    rng = np.random.default_rng(sorted(CASES).index(name))
    args = [jnp.asarray(m(rng)) for m in makers]
    eager = np.asarray(fn(*args))
    assert eager.dtype == np.float64
    np.testing.assert_allclose(jax.jit(fn)(*args), eager, rtol=1e-12, atol=1e-13)
    batch = [jnp.asarray(np.stack([m(rng) for _ in range(4)])) for m in makers]
    looped = np.stack([np.asarray(fn(*(b[i] for b in batch))) for i in range(4)])
    np.testing.assert_allclose(jax.vmap(fn)(*batch), looped, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(jax.jit(jax.vmap(fn))(*batch), looped, rtol=1e-12, atol=1e-13)
