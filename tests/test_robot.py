"""Tests of kdto.detumble.robot against finite differences and against MuJoCo's own kinematics and mass
matrix for the same MJCF file."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from kdto.detumble import robot as rb
from kdto.detumble import target as tgt

H = 1e-6
FD_TOL = 1e-7
N_MUJOCO = 20

_poses = jax.jit(rb.end_effector_poses)
_gen_jac = jax.jit(rb.generalized_jacobian)
_momentum_matrices = jax.jit(rb.momentum_matrices)
_momentum = jax.jit(rb.momentum)
_coupling = jax.jit(rb.coupling_jacobian)
_manip_jacs = jax.jit(rb.manipulator_jacobians)
_manipulability = jax.jit(rb.manipulability)
_closure = jax.jit(rb.closure_residual)
_diff_ik = jax.jit(rb.differential_ik)
_closure_correction = jax.jit(rb.closure_correction, static_argnames=("iterations",))
_manip_jac = jax.jit(rb.manipulator_jacobian)
_joint_rates = jax.jit(rb.joint_rates)
_reach_ratios = jax.jit(rb.reach_ratios)
_fk = jax.jit(lambda arm, q: (rb.arm_kinematics(arm, q).ee_pos, rb.arm_kinematics(arm, q).ee_rot))


def np_unskew(m):
    return 0.5 * np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])


def random_q(rng, n=None):
    return rng.uniform(-2.0, 2.0, (14,) if n is None else (n, 14))


# ---------------------------------------------------------------- initial configuration


def test_q_initial_is_the_papers_configuration(model):
    left = np.deg2rad([0, 45, 0, 90, 0, 45, 0])
    right = np.deg2rad([0, -45, 0, -90, 0, -45, 0])
    np.testing.assert_allclose(model.q_initial, np.concatenate([left, right]), atol=1e-15)


def test_initial_end_effector_poses(model):
    pos, R = (np.asarray(x) for x in _poses(model, model.q_initial))
    np.testing.assert_allclose(pos[0], [0.0, 0.2, 0.4], atol=1e-9)
    np.testing.assert_allclose(pos[1], [0.0, -0.2, 0.4], atol=1e-9)
    np.testing.assert_allclose(R[0][:, 2], [0.0, -1.0, 0.0], atol=1e-9)  # left tool z: -y
    np.testing.assert_allclose(R[1][:, 2], [0.0, 1.0, 0.0], atol=1e-9)  # right tool z: +y
    for k in range(2):
        np.testing.assert_allclose(R[k] @ R[k].T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(R[k]), 1.0, atol=1e-12)


def test_initial_closure_residual_is_zero(model):
    rng = np.random.default_rng(0)
    for _ in range(3):
        s = np.concatenate([[0.0, 0.0, 0.4], np.zeros(3), rng.normal(size=6)])
        res = np.asarray(_closure(model, model.q_initial, jnp.asarray(s)))
        assert res.shape == (2, 6)
        np.testing.assert_allclose(res, 0.0, atol=1e-9)
    # and non-zero when the target is elsewhere
    s = jnp.asarray(np.concatenate([[0.01, 0.0, 0.4], [0.0, 0.02, 0.0], np.zeros(6)]))
    res = np.asarray(_closure(model, model.q_initial, s))
    np.testing.assert_allclose(res[:, 0], 0.01, atol=1e-3)
    assert np.abs(res[:, 3:]).max() > 0.01


# ---------------------------------------------------------------- Jacobians vs finite differences


def test_manipulator_jacobian_against_finite_differences(model):
    rng = np.random.default_rng(1)
    fk, jac = _fk, _manip_jac
    for arm in model.arms:
        for _ in range(4):
            q = rng.uniform(-2.0, 2.0, 7)
            J = np.asarray(jac(arm, jnp.asarray(q)))
            assert J.shape == (6, 7)
            R0 = np.asarray(fk(arm, jnp.asarray(q))[1])
            for j in range(7):
                e = np.zeros(7)
                e[j] = H
                pp, Rp = (np.asarray(x) for x in fk(arm, jnp.asarray(q + e)))
                pm, Rm = (np.asarray(x) for x in fk(arm, jnp.asarray(q - e)))
                np.testing.assert_allclose(J[:3, j], (pp - pm) / (2 * H), atol=FD_TOL)
                W = (Rp - Rm) / (2 * H) @ R0.T
                np.testing.assert_allclose(W, -W.T, atol=1e-7)
                np.testing.assert_allclose(J[3:, j], np_unskew(W), atol=FD_TOL)


def test_manipulator_jacobians_stacks_both_arms(model):
    q = jnp.asarray(random_q(np.random.default_rng(2)))
    Js = np.asarray(_manip_jacs(model, q))
    ql, qr = model.split(q)
    np.testing.assert_allclose(Js[0], _manip_jac(model.arms[0], ql), atol=1e-15)
    np.testing.assert_allclose(Js[1], _manip_jac(model.arms[1], qr), atol=1e-15)


# ---------------------------------------------------------------- against MuJoCo


def _mujoco_state(mj_model, q, qdot=None, base_twist=None):
    d = mujoco.MjData(mj_model)
    d.qpos[:] = mj_model.qpos0
    d.qpos[7:21] = q
    if qdot is not None:
        d.qvel[:] = 0.0
        d.qvel[:6] = base_twist  # free joint: linear in world, angular in body (= world here)
        d.qvel[6:20] = qdot
    mujoco.mj_forward(mj_model, d)
    return d


@pytest.fixture(scope="module")
def mujoco_samples(mj_model):
    """MuJoCo's answers at N_MUJOCO random arm configurations, base at the origin."""
    rng = np.random.default_rng(3)
    qs = random_q(rng, N_MUJOCO)
    nv = mj_model.nv
    sites = [
        mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, f"{a}_ee") for a in ("left", "right")
    ]
    assert min(sites) >= 0
    out = []
    for q in qs:
        d = _mujoco_state(mj_model, q)
        M = np.zeros((nv, nv))
        mujoco.mj_fullM(mj_model, d, M)  # (model, data, dst)
        J = []
        for sid in sites:
            jacp, jacr = np.zeros((3, nv)), np.zeros((3, nv))
            mujoco.mj_jacSite(mj_model, d, jacp, jacr, sid)
            J.append(np.vstack([jacp, jacr]))
        HB, Hbm = M[:6, :6], M[:6, 6:20]
        Jg = np.vstack([Jk[:, 6:20] - Jk[:, :6] @ np.linalg.solve(HB, Hbm) for Jk in J])
        out.append(
            dict(
                q=q,
                HB=HB,
                Hbm=Hbm,
                J=J,
                Jg=Jg,
                pos=np.stack([d.site_xpos[s].copy() for s in sites]),
                rot=np.stack([d.site_xmat[s].reshape(3, 3).copy() for s in sites]),
            )
        )
    return out


def test_mujoco_layout(mj_model):
    """The qpos/qvel layout the comparisons below rely on."""
    assert mj_model.nq == 28 and mj_model.nv == 26
    for a, arm in enumerate(("left", "right")):
        for i in range(7):
            j = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, f"{arm}_j{i + 1}")
            assert mj_model.jnt_qposadr[j] == 7 + 7 * a + i
            assert mj_model.jnt_dofadr[j] == 6 + 7 * a + i


def test_generalized_jacobian_matches_mujoco(model, mujoco_samples):
    for smp in mujoco_samples:
        Jg = np.asarray(_gen_jac(model, jnp.asarray(smp["q"])))
        assert Jg.shape == (12, 14)
        np.testing.assert_allclose(Jg, smp["Jg"], atol=1e-9)


def test_momentum_matrices_match_mujoco_mass_matrix(model, mujoco_samples):
    for smp in mujoco_samples:
        HB, Hbm = (np.asarray(x) for x in _momentum_matrices(model, jnp.asarray(smp["q"])))
        np.testing.assert_allclose(HB, smp["HB"], atol=1e-9)
        np.testing.assert_allclose(Hbm, smp["Hbm"], atol=1e-9)
        np.testing.assert_allclose(HB, HB.T, atol=1e-12)


def test_end_effector_poses_match_mujoco(model, mujoco_samples):
    for smp in mujoco_samples:
        pos, R = (np.asarray(x) for x in _poses(model, jnp.asarray(smp["q"])))
        np.testing.assert_allclose(pos, smp["pos"], atol=1e-9)
        np.testing.assert_allclose(R, smp["rot"], atol=1e-9)


def test_manipulator_jacobians_match_mujoco(model, mujoco_samples):
    for smp in mujoco_samples:
        Jm = np.asarray(_manip_jacs(model, jnp.asarray(smp["q"])))
        np.testing.assert_allclose(Jm[0], smp["J"][0][:, 6:13], atol=1e-9)
        np.testing.assert_allclose(Jm[1], smp["J"][1][:, 13:20], atol=1e-9)
        # each tool tip is independent of the other arm's joints
        np.testing.assert_allclose(smp["J"][0][:, 13:20], 0.0, atol=0)
        np.testing.assert_allclose(smp["J"][1][:, 6:13], 0.0, atol=0)


def _mujoco_base_momentum(mj_model, d):
    """(P, L about the base origin) of the base subtree (base + arms) from mj_subtreeVel."""
    mujoco.mj_subtreeVel(mj_model, d)
    base = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, "base")
    P = mj_model.body_subtreemass[base] * d.subtree_linvel[base]
    c = d.subtree_com[base]
    L = d.subtree_angmom[base] + np.cross(c, P)
    return P, L


def test_zero_momentum_base_motion(model, mj_model):
    rng = np.random.default_rng(4)
    for _ in range(5):
        q, qdot = random_q(rng), rng.normal(size=14)
        twist = np.asarray(_coupling(model, jnp.asarray(q))) @ qdot
        assert np.linalg.norm(twist) > 1e-4  # the base does move
        d = _mujoco_state(mj_model, q, qdot, twist)
        P, L = _mujoco_base_momentum(mj_model, d)
        np.testing.assert_allclose(P, 0.0, atol=1e-10)
        np.testing.assert_allclose(L, 0.0, atol=1e-10)
        mom = np.asarray(_momentum(model, jnp.asarray(q), jnp.asarray(twist), jnp.asarray(qdot)))
        np.testing.assert_allclose(mom, 0.0, atol=1e-10)
        # a base twist that is not the coupled one gives MuJoCo's non-zero momentum
        other = twist + rng.normal(size=6)
        d = _mujoco_state(mj_model, q, qdot, other)
        P, L = _mujoco_base_momentum(mj_model, d)
        mom = np.asarray(_momentum(model, jnp.asarray(q), jnp.asarray(other), jnp.asarray(qdot)))
        assert np.linalg.norm(mom) > 1.0
        np.testing.assert_allclose(mom, np.concatenate([P, L]), atol=1e-9)


def test_generalized_jacobian_gives_tip_velocity_of_free_floating_robot(model, mj_model):
    """J_g qdot equals MuJoCo's site velocity when the base moves with the coupled twist."""
    rng = np.random.default_rng(5)
    sites = [
        mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, f"{a}_ee") for a in ("left", "right")
    ]
    for _ in range(3):
        q, qdot = random_q(rng), rng.normal(size=14)
        twist = np.asarray(_coupling(model, jnp.asarray(q))) @ qdot
        d = _mujoco_state(mj_model, q, qdot, twist)
        vel = np.zeros(6)
        tips = []
        for sid in sites:
            mujoco.mj_objectVelocity(mj_model, d, mujoco.mjtObj.mjOBJ_SITE, sid, vel, 0)
            tips.append(np.concatenate([vel[3:], vel[:3]]))  # MuJoCo gives (angular, linear)
        Jg = np.asarray(_gen_jac(model, jnp.asarray(q)))
        np.testing.assert_allclose(Jg @ qdot, np.concatenate(tips), atol=1e-9)


# ---------------------------------------------------------------- manipulability


def test_manipulability(model, mujoco_samples):
    for smp in mujoco_samples[:6]:
        Jg = smp["Jg"]  # MuJoCo's generalized Jacobian
        w = float(_manipulability(model, jnp.asarray(smp["q"])))
        np.testing.assert_allclose(w, np.sqrt(np.linalg.det(Jg @ Jg.T)), rtol=1e-8)
        np.testing.assert_allclose(w, np.prod(np.linalg.svd(Jg, compute_uv=False)), rtol=1e-8)
        assert w > 0


def test_manipulability_at_stretched_singularity(model):
    w = float(_manipulability(model, jnp.zeros(14)))  # both arms straight: J_m rank-deficient
    assert np.isfinite(w)
    assert w < 1e-6
    assert float(_manipulability(model, model.q_initial)) > 1e-4


# ---------------------------------------------------------------- differential IK


def _target_motion(rng):
    s = np.concatenate([[0.0, 0.0, 0.4], np.zeros(3), rng.normal(scale=0.1, size=6)])
    sdot = np.concatenate([s[6:12], rng.normal(scale=0.1, size=6)])
    return jnp.asarray(s), jnp.asarray(sdot)


def test_differential_ik_reproduces_twists_and_accelerations(model):
    rng = np.random.default_rng(6)
    q = model.q_initial
    for _ in range(3):
        s, sdot = _target_motion(rng)
        ik = _diff_ik(model, q, s, sdot)
        np.testing.assert_allclose(
            ik.ee_twist, tgt.end_effector_twists(model.target, s), atol=1e-14
        )
        np.testing.assert_allclose(
            ik.ee_accel, tgt.end_effector_accelerations(model.target, s, sdot), atol=1e-14
        )
        np.testing.assert_allclose(ik.closure, 0.0, atol=1e-9)
        Jm = np.asarray(_manip_jacs(model, q))
        qd, qdd = np.asarray(ik.qdot), np.asarray(ik.qddot)
        Jdot = (
            np.asarray(_manip_jacs(model, q + H * ik.qdot))
            - np.asarray(_manip_jacs(model, q - H * ik.qdot))
        ) / (2 * H)
        for k, sl in enumerate((slice(0, 7), slice(7, 14))):
            np.testing.assert_allclose(Jm[k] @ qd[sl], ik.ee_twist[k], atol=1e-10)
            np.testing.assert_allclose(
                Jm[k] @ qdd[sl] + Jdot[k] @ qd[sl], ik.ee_accel[k], atol=1e-7
            )
        # the rates are minimum-norm: orthogonal to the null space of each J_m
        for k, sl in enumerate((slice(0, 7), slice(7, 14))):
            null = np.linalg.svd(Jm[k])[2][6:]
            np.testing.assert_allclose(null @ qd[sl], 0.0, atol=1e-10)


def test_joint_rates_damped_differs_and_undamped_is_exact(model):
    rng = np.random.default_rng(7)
    q = jnp.asarray(random_q(rng))
    tw = jnp.asarray(rng.normal(size=(2, 6)))
    Jm = np.asarray(_manip_jacs(model, q))
    qd = np.asarray(_joint_rates(model, q, tw, 0.0))
    qd_damped = np.asarray(_joint_rates(model, q, tw, 0.5))
    for k, sl in enumerate((slice(0, 7), slice(7, 14))):
        np.testing.assert_allclose(qd[sl], np.linalg.pinv(Jm[k]) @ np.asarray(tw[k]), atol=1e-9)
    assert np.linalg.norm(qd_damped) < np.linalg.norm(qd)


def test_closure_correction_converges(model):
    rng = np.random.default_rng(8)
    s0 = jnp.asarray(np.concatenate([[0.0, 0.0, 0.4], np.zeros(9)]))
    for _ in range(3):
        q = model.q_initial + jnp.asarray(rng.normal(scale=1e-2, size=14))
        before = np.abs(np.asarray(_closure(model, q, s0))).max()
        assert before > 1e-4
        q1 = _closure_correction(model, q, s0, iterations=5)
        after = np.abs(np.asarray(_closure(model, q1, s0))).max()
        assert after < 1e-8
    # a moved target, starting from q_initial
    s1 = jnp.asarray(np.concatenate([[0.02, -0.01, 0.41], [0.05, -0.03, 0.04], np.zeros(6)]))
    q1 = _closure_correction(model, model.q_initial, s1, iterations=5)
    assert np.abs(np.asarray(_closure(model, model.q_initial, s1))).max() > 1e-2
    assert np.abs(np.asarray(_closure(model, q1, s1))).max() < 1e-8


# ---------------------------------------------------------------- jit / vmap, bad input


@pytest.mark.parametrize(
    "fn",
    [rb.generalized_jacobian, rb.manipulability, rb.end_effector_poses],
    ids=lambda f: f.__name__,
)
def test_jit_equals_eager_and_vmap_equals_loop(model, fn):
    rng = np.random.default_rng(9)
    qs = jnp.asarray(random_q(rng, 4))
    jitted = jax.jit(fn)
    for q in qs[:1]:  # eager is slow (op-by-op): one sample
        jax.tree_util.tree_map(
            lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12),
            jitted(model, q),
            fn(model, q),
        )
    looped = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *[jitted(model, q) for q in qs])
    vm = jax.vmap(fn, in_axes=(None, 0))(model, qs)
    jax.tree_util.tree_map(
        lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12), vm, looped
    )


def test_bad_joint_vector_shape_raises(model):
    with pytest.raises(ValueError, match="shape"):
        rb.generalized_jacobian(model, jnp.zeros(13))
    with pytest.raises(ValueError, match=r"\(13,\)"):
        rb.end_effector_poses(model, jnp.zeros(13))
    with pytest.raises(ValueError, match="shape"):
        rb.manipulator_jacobian(model.arms[0], jnp.zeros(6))


# ---------------------------------------------------------------- workspace (arm reach)


def test_arm_reach_agrees_with_mujoco_anchors(model, mj_model):
    """At random configurations MuJoCo's joint anchors put the shoulder centre where
    `arm_reach` says (fixed to the base), the wrist centre at a fixed offset in the tool-tip
    frame, and |W - S| <= L1 + L2, with equality for a straight elbow."""
    a = rb.arm_reach(model)
    rng = np.random.default_rng(11)
    qs = random_q(rng, 6)
    qs[0, 3] = qs[0, 10] = 0.0  # straight elbows
    for q in qs:
        d = _mujoco_state(mj_model, q)
        for k, arm in enumerate(("left", "right")):
            jid = lambda i: mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, f"{arm}_j{i}")
            S, W = d.xanchor[jid(2)], d.xanchor[jid(6)]
            np.testing.assert_allclose(d.xanchor[jid(3)], S, atol=1e-12)
            np.testing.assert_allclose(d.xanchor[jid(7)], W, atol=1e-12)
            np.testing.assert_allclose(S, a.shoulder[k], atol=1e-12)
            sid = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, f"{arm}_ee")
            R_ee, p_ee = d.site_xmat[sid].reshape(3, 3), d.site_xpos[sid]
            # The wrist in the tool frame, mapped through the weld into the target frame.
            w_target = model.target.grasp_points[k] + model.grasp_rot[k] @ (R_ee.T @ (W - p_ee))
            np.testing.assert_allclose(w_target, a.wrist[k], atol=1e-12)
            dist = np.linalg.norm(W - S)
            assert dist <= float(a.reach[k]) + 1e-12
            if q[3 + 7 * k] == 0.0:
                np.testing.assert_allclose(dist, float(a.reach[k]), rtol=1e-12)


def _ik_along(model, pos_fin, steps=40):
    """Closure residual left by damped Newton IK that follows the target from its initial pose
    (0, 0, 0.4) to `pos_fin` (zero attitude), a continuation that avoids a far jump."""
    q = model.q_initial
    for lam in np.linspace(0.0, 1.0, steps + 1)[1:]:
        s = jnp.asarray(
            np.concatenate([lam * pos_fin + (1 - lam) * np.array([0, 0, 0.4]), np.zeros(9)])
        )
        q = _closure_correction(model, q, s, iterations=30, damping=1e-3)
    return float(np.max(np.abs(np.asarray(_closure(model, q, s)))))


@pytest.mark.parametrize("ratio", [0.95, 1.05])
def test_reach_ratio_decides_whether_the_chain_closes(model, ratio):
    """An independent inverse-kinematics solve closes the chain for a target pose whose reach
    ratio is 0.95 and cannot for 1.05 (the wrist centre would be out of the arm's reach)."""
    direction = np.array([0.6, 0.3, 0.35]) / np.linalg.norm([0.6, 0.3, 0.35])
    r = lambda d: float(np.max(_reach_ratios(model, jnp.asarray(d * direction), jnp.eye(3))))
    lo, hi = 0.0, 2.0
    for _ in range(60):  # bisection for the distance with the wanted ratio
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if r(mid) < ratio else (lo, mid)
    residual = _ik_along(model, lo * direction)
    if ratio < 1:
        assert residual < 1e-8
    else:
        assert residual > 1e-3


def test_closing_configuration_closes_the_chain_on_a_moved_pose(model):
    """Continuation IK from the keyframe: zero closure residual on a moved, turned target pose,
    and the keyframe itself (unchanged) on the keyframe pose."""
    key = np.asarray(rb.keyframe_target_pose(model))
    np.testing.assert_allclose(key, [0, 0, 0.4, 0, 0, 0], atol=1e-12)
    s = jnp.asarray(np.concatenate([[0.08, -0.05, 0.47], [0.15, -0.1, 0.2], np.zeros(6)]))
    q = jax.jit(rb.closing_configuration)(model, s)
    assert np.abs(np.asarray(_closure(model, model.q_initial, s))).max() > 1e-2
    assert np.abs(np.asarray(_closure(model, q, s))).max() < 1e-10
