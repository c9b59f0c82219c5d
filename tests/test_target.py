"""Tests of kdto.detumble.target: Newton-Euler dynamics, grasp kinematics, momentum and state maps.

s = (p, psi, v, psidot) and F = (f_l, tau_l, f_r, tau_r), all in the base frame.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kdto.detumble import rotations as rot
from kdto.detumble import target as tgt

H = 1e-5
FD_TOL = 1e-7


# ---------------------------------------------------------------- helpers


def np_euler(psi):
    a, b, g = psi
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])
    Ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1.0, 0], [-np.sin(b), 0, np.cos(b)]])
    Rx = np.array([[1.0, 0, 0], [0, np.cos(g), -np.sin(g)], [0, np.sin(g), np.cos(g)]])
    return Rz @ Ry @ Rx


def np_unskew(m):
    return 0.5 * np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])


def random_state(rng, beta_max=1.2):
    s = np.concatenate(
        [
            rng.uniform(-0.5, 0.5, 3),
            rng.uniform(-np.pi, np.pi, 3),
            rng.normal(scale=0.3, size=3),
            rng.normal(scale=0.5, size=3),
        ]
    )
    s[4] = rng.uniform(-beta_max, beta_max)
    return s


def random_wrench(rng):
    return rng.normal(scale=10.0, size=12)


def asymmetric_target():
    """A target with a non-isotropic, non-diagonal inertia and off-centre grasp points, so that
    the gyroscopic and lever-arm terms are exercised (the packaged target has I = 20 E)."""
    rng = np.random.default_rng(1234)
    A = rng.normal(size=(3, 3))
    Q, _ = np.linalg.qr(A)
    I = Q @ np.diag([8.0, 15.0, 27.0]) @ Q.T
    return tgt.TargetParams(
        mass=jnp.asarray(37.0),
        inertia=jnp.asarray(I),
        grasp_points=jnp.asarray([[0.05, 0.21, -0.03], [-0.02, -0.18, 0.07]]),
    )


@pytest.fixture(params=["model", "asymmetric"])
def target(request, model):
    return model.target if request.param == "model" else asymmetric_target()


_state_derivative = jax.jit(tgt.state_derivative)
_state_derivative_quat = jax.jit(tgt.state_derivative_quat)
_twists = jax.jit(tgt.end_effector_twists)
_accels = jax.jit(tgt.end_effector_accelerations)
_L = jax.jit(tgt.angular_momentum)
_P = jax.jit(tgt.linear_momentum)


def newton_euler(target, s, F):
    """Independent numpy: vdot and omegadot from m vdot = f, I wdot + w x I w = tau."""
    m = float(target.mass)
    Ib = np.asarray(target.inertia)
    rb = np.asarray(target.grasp_points)
    psi, psid = s[3:6], s[9:12]
    R = np_euler(psi)
    Rdot = (np_euler(psi + H * psid) - np_euler(psi - H * psid)) / (2 * H)
    omega = np_unskew(Rdot @ R.T)
    I = R @ Ib @ R.T
    r = [R @ rb[0], R @ rb[1]]
    f_l, tau_l, f_r, tau_r = F[:3], F[3:6], F[6:9], F[9:12]
    f = f_l + f_r
    tau = tau_l + tau_r + np.cross(r[0], f_l) + np.cross(r[1], f_r)
    vdot = f / m
    omegadot = np.linalg.solve(I, tau - np.cross(omega, I @ omega))
    return vdot, omegadot, omega, f, tau


# ---------------------------------------------------------------- dynamics


def test_state_derivative_against_newton_euler(target):
    rng = np.random.default_rng(0)
    for _ in range(6):
        s, F = random_state(rng), random_wrench(rng)
        sd = np.asarray(_state_derivative(target, jnp.asarray(s), jnp.asarray(F)))
        vdot, omegadot, _, _, _ = newton_euler(target, s, F)
        np.testing.assert_allclose(sd[:3], s[6:9], atol=0)
        np.testing.assert_allclose(sd[3:6], s[9:12], atol=0)
        np.testing.assert_allclose(sd[6:9], vdot, rtol=1e-12, atol=1e-13)
        wd = rot.angular_acceleration(jnp.asarray(s[3:6]), jnp.asarray(s[9:12]), sd[9:12])
        np.testing.assert_allclose(wd, omegadot, atol=FD_TOL * (1 + np.abs(omegadot).max()))


def test_total_wrench_and_grasp_matrices(target):
    rng = np.random.default_rng(1)
    for _ in range(4):
        s, F = random_state(rng), random_wrench(rng)
        R = jnp.asarray(np_euler(s[3:6]))
        _, _, _, f, tau = newton_euler(target, s, F)
        Ft = np.asarray(tgt.total_wrench(target, R, jnp.asarray(F)))
        np.testing.assert_allclose(Ft, np.concatenate([f, tau]), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(
            tgt.grasp_vectors(target, R),
            np.asarray(target.grasp_points) @ np.asarray(R).T,
            atol=1e-14,
        )


def test_required_wrench_inverts_state_derivative(target):
    rng = np.random.default_rng(2)
    for _ in range(6):
        s, F = jnp.asarray(random_state(rng)), jnp.asarray(random_wrench(rng))
        R = rot.euler_zyx_to_matrix(s[3:6])
        sd = _state_derivative(target, s, F)
        np.testing.assert_allclose(
            tgt.required_wrench(target, s, sd),
            tgt.total_wrench(target, R, F),
            rtol=1e-10,
            atol=1e-10,
        )


def test_disturbance_wrench_eq20_equals_eq19(target):
    rng = np.random.default_rng(3)
    for _ in range(6):
        s, F = random_state(rng), random_wrench(rng)
        R = jnp.asarray(np_euler(s[3:6]))
        Ft = tgt.total_wrench(target, R, jnp.asarray(F))
        d20 = np.asarray(tgt.disturbance_wrench(jnp.asarray(s[:3]), Ft))
        d19 = np.asarray(tgt.disturbance_wrench_from_arms(target, jnp.asarray(s), jnp.asarray(F)))
        np.testing.assert_allclose(d20, d19, rtol=1e-12, atol=1e-12)
        # eq. 20 spelled out: -(f, p x f + tau)
        Ft = np.asarray(Ft)
        expected = -np.concatenate([Ft[:3], np.cross(s[:3], Ft[:3]) + Ft[3:]])
        np.testing.assert_allclose(d20, expected, rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------- grasp-point kinematics


def test_end_effector_twists_against_finite_differences(target):
    rng = np.random.default_rng(4)
    rb = np.asarray(target.grasp_points)
    for _ in range(5):
        s = random_state(rng)
        p, psi, v, psid = s[:3], s[3:6], s[6:9], s[9:12]
        tw = np.asarray(_twists(target, jnp.asarray(s)))
        Rp, Rm, R = np_euler(psi + H * psid), np_euler(psi - H * psid), np_euler(psi)
        omega = np_unskew((Rp - Rm) / (2 * H) @ R.T)
        for k in range(2):
            xp = p + H * v + Rp @ rb[k]
            xm = p - H * v + Rm @ rb[k]
            np.testing.assert_allclose(tw[k, :3], (xp - xm) / (2 * H), atol=FD_TOL)
            np.testing.assert_allclose(tw[k, 3:], omega, atol=FD_TOL)


def test_end_effector_accelerations_against_finite_differences(target):
    rng = np.random.default_rng(5)
    for _ in range(5):
        s = random_state(rng)
        sdot = np.concatenate([s[6:12], rng.normal(size=6)])
        acc = np.asarray(_accels(target, jnp.asarray(s), jnp.asarray(sdot)))
        acc_fd = (
            np.asarray(_twists(target, jnp.asarray(s + H * sdot)))
            - np.asarray(_twists(target, jnp.asarray(s - H * sdot)))
        ) / (2 * H)
        np.testing.assert_allclose(acc, acc_fd, atol=FD_TOL)


# ---------------------------------------------------------------- momentum


def test_angular_momentum_rate_is_minus_disturbance_torque(target):
    rng = np.random.default_rng(6)
    for _ in range(5):
        s, F = jnp.asarray(random_state(rng)), jnp.asarray(random_wrench(rng))
        sd = _state_derivative(target, s, F)
        _, Ldot = jax.jvp(lambda x: tgt.angular_momentum(target, x), (s,), (sd,))
        _, Pdot = jax.jvp(lambda x: tgt.linear_momentum(target, x), (s,), (sd,))
        Ft = np.asarray(tgt.total_wrench(target, rot.euler_zyx_to_matrix(s[3:6]), F))
        p = np.asarray(s[:3])
        np.testing.assert_allclose(Ldot, np.cross(p, Ft[:3]) + Ft[3:], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(Pdot, Ft[:3], rtol=1e-12, atol=1e-12)
        dis = np.asarray(tgt.disturbance_wrench(s[:3], jnp.asarray(Ft)))
        np.testing.assert_allclose(Ldot, -dis[3:], rtol=1e-9, atol=1e-9)
        # and by central differences along s + t sdot
        sdn = np.asarray(sd)
        Ld_fd = (np.asarray(_L(target, s + H * sd)) - np.asarray(_L(target, s - H * sd))) / (2 * H)
        np.testing.assert_allclose(Ldot, Ld_fd, atol=1e-6 * (1 + np.abs(sdn).max()))


def test_angular_momentum_expression(target):
    rng = np.random.default_rng(7)
    s = random_state(rng)
    _, _, omega, _, _ = newton_euler(target, s, np.zeros(12))
    R = np_euler(s[3:6])
    m, I = float(target.mass), R @ np.asarray(target.inertia) @ R.T
    expected = np.cross(s[:3], m * s[6:9]) + I @ omega
    np.testing.assert_allclose(_L(target, jnp.asarray(s)), expected, atol=1e-8)
    np.testing.assert_allclose(_P(target, jnp.asarray(s)), m * s[6:9], atol=1e-13)


@jax.jit
def _rk4(target, s, F, dt, steps):
    def step(_, x):
        k1 = tgt.state_derivative(target, x, F)
        k2 = tgt.state_derivative(target, x + 0.5 * dt * k1, F)
        k3 = tgt.state_derivative(target, x + 0.5 * dt * k2, F)
        k4 = tgt.state_derivative(target, x + dt * k3, F)
        return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)

    return jax.lax.fori_loop(0, steps, step, s)


def test_momentum_conserved_without_wrench(target):
    rng = np.random.default_rng(8)
    s0 = random_state(rng, beta_max=0.6)
    s0[9:12] = rng.normal(scale=1.0, size=3)
    s0 = jnp.asarray(s0)
    F = jnp.zeros(12)
    s1 = _rk4(target, s0, F, 1e-3, 300)
    # the motion is not trivial
    assert np.linalg.norm(np.asarray(s1 - s0)[3:6]) > 0.05
    np.testing.assert_allclose(_L(target, s1), _L(target, s0), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(_P(target, s1), _P(target, s0), rtol=1e-12, atol=1e-12)
    # a non-zero wrench does change it (the check above can fail)
    s2 = _rk4(target, s0, jnp.asarray(random_wrench(rng)), 1e-3, 300)
    assert np.linalg.norm(np.asarray(_L(target, s2) - _L(target, s0))) > 1e-3


# ---------------------------------------------------------------- wrench distribution


def test_min_norm_split(target):
    rng = np.random.default_rng(9)
    for _ in range(5):
        s = random_state(rng)
        R = jnp.asarray(np_euler(s[3:6]))
        Ft = rng.normal(scale=10.0, size=6)
        F = np.asarray(tgt.min_norm_split(target, R, jnp.asarray(Ft)))
        G = np.asarray(tgt.grasp_matrices(target, R))
        np.testing.assert_allclose(G @ F, Ft, rtol=1e-11, atol=1e-11)
        F_ls = np.linalg.lstsq(G, Ft, rcond=None)[0]
        np.testing.assert_allclose(F, F_ls, rtol=1e-10, atol=1e-10)
        null = np.linalg.svd(G)[2][6:].T  # (12, 6) basis of the null space
        np.testing.assert_allclose(G @ null, 0.0, atol=1e-12)
        for _ in range(3):
            Fn = F + null @ rng.normal(size=6)
            np.testing.assert_allclose(G @ Fn, Ft, rtol=1e-10, atol=1e-10)
            assert np.linalg.norm(Fn) > np.linalg.norm(F)


# ---------------------------------------------------------------- quaternion state


def test_euler_quat_state_round_trip():
    rng = np.random.default_rng(10)
    for _ in range(10):
        s = random_state(rng, beta_max=1.5)
        sq = np.asarray(tgt.euler_to_quat_state(jnp.asarray(s)))
        assert sq.shape == (13,)
        np.testing.assert_allclose(np.linalg.norm(sq[3:7]), 1.0, atol=1e-14)
        np.testing.assert_allclose(
            rot.quat_to_matrix(jnp.asarray(sq[3:7])), np_euler(s[3:6]), atol=1e-12
        )
        np.testing.assert_allclose(sq[:3], s[:3], atol=0)
        np.testing.assert_allclose(sq[7:10], s[6:9], atol=0)
        back = np.asarray(tgt.quat_to_euler_state(jnp.asarray(sq)))
        np.testing.assert_allclose(back, s, atol=1e-9)
        # the other way, up to the quaternion's sign
        sq2 = np.asarray(tgt.euler_to_quat_state(jnp.asarray(back)))
        sign = np.sign(sq2[3:7] @ sq[3:7])
        np.testing.assert_allclose(sq2[3:7] * sign, sq[3:7], atol=1e-9)
        np.testing.assert_allclose(sq2[10:], sq[10:], atol=1e-9)


def test_state_derivative_quat_consistent_with_euler(target):
    rng = np.random.default_rng(11)
    for _ in range(5):
        s, F = jnp.asarray(random_state(rng)), jnp.asarray(random_wrench(rng))
        sq = tgt.euler_to_quat_state(s)
        dq = np.asarray(_state_derivative_quat(target, sq, F))
        ds = np.asarray(_state_derivative(target, s, F))
        np.testing.assert_allclose(dq[:3], ds[:3], atol=0)
        np.testing.assert_allclose(dq[7:10], ds[6:9], rtol=1e-12, atol=1e-13)
        wd = rot.angular_acceleration(s[3:6], s[9:12], jnp.asarray(ds[9:12]))
        np.testing.assert_allclose(dq[10:13], wd, rtol=1e-9, atol=1e-9)
        # qdot is the rate of the Euler angles' quaternion
        _, qdot = jax.jvp(rot.euler_zyx_to_quat, (s[3:6],), (s[9:12],))
        np.testing.assert_allclose(dq[3:7], qdot, atol=1e-12)


def test_state_derivative_quat_stabilization(model):
    rng = np.random.default_rng(12)
    target = model.target
    s, F = jnp.asarray(random_state(rng)), jnp.asarray(random_wrench(rng))
    sq = np.array(tgt.euler_to_quat_state(s))
    sq[3:7] *= 1.1  # off the unit sphere
    q = sq[3:7]
    for k in (0.0, 1.0, 3.0):
        dq = np.asarray(_state_derivative_quat(target, jnp.asarray(sq), F, k))
        # d|q|^2/dt = 2 q . qdot = 2 k (1 - |q|^2) |q|^2 (the rotation part is tangent)
        np.testing.assert_allclose(2 * q @ dq[3:7], 2 * k * (1 - q @ q) * (q @ q), atol=1e-12)
    # the stabilization does not affect the dynamics on the unit sphere
    sq_unit = tgt.euler_to_quat_state(s)
    np.testing.assert_allclose(
        _state_derivative_quat(target, sq_unit, F, 0.0),
        _state_derivative_quat(target, sq_unit, F, 5.0),
        atol=1e-12,
    )


# ---------------------------------------------------------------- jit / vmap


def test_state_derivative_jit_and_vmap(target):
    rng = np.random.default_rng(13)
    S = jnp.asarray(np.stack([random_state(rng) for _ in range(5)]))
    Fs = jnp.asarray(np.stack([random_wrench(rng) for _ in range(5)]))
    looped = np.stack([np.asarray(tgt.state_derivative(target, S[i], Fs[i])) for i in range(5)])
    for i in range(5):
        np.testing.assert_allclose(_state_derivative(target, S[i], Fs[i]), looped[i], rtol=1e-12)
    vm = jax.vmap(tgt.state_derivative, in_axes=(None, 0, 0))
    np.testing.assert_allclose(vm(target, S, Fs), looped, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(jax.jit(vm)(target, S, Fs), looped, rtol=1e-12, atol=1e-12)
    # batching over the target's mass too
    masses = jnp.asarray([50.0, 100.0, 150.0, 200.0, 250.0])
    vt = jax.vmap(
        lambda m, s, F: tgt.state_derivative(
            tgt.TargetParams(m, target.inertia, target.grasp_points), s, F
        )
    )(masses, S, Fs)
    for i in range(5):
        t_i = tgt.TargetParams(masses[i], target.inertia, target.grasp_points)
        np.testing.assert_allclose(vt[i], tgt.state_derivative(t_i, S[i], Fs[i]), rtol=1e-12)
