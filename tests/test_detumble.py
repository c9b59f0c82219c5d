"""Tests of kdto.detumble.problem: the OCP of eqs. 21-31 against independent formulas, its bounds and its
parameter checks.  Solved plans (the paper's claims) are in test_plan.py."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kdto
import kdto.detumble
from kdto.detumble import problem as dt
from kdto.detumble import scenarios

S_INI = scenarios.S_INI_41
S_FIN = scenarios.S_FIN


@pytest.fixture(scope="module")
def p41(model):
    return dt.make_params(model, S_INI, S_FIN)


def _skew(a):
    return np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])


def _rzyx(psi):
    a, b, c = psi  # z-y-x: R = Rz(a) Ry(b) Rx(c)
    Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    Ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
    Rx = np.array([[1, 0, 0], [0, math.cos(c), -math.sin(c)], [0, math.sin(c), math.cos(c)]])
    return Rz @ Ry @ Rx


def test_lower_bound_is_twice_the_initial_angular_momentum(p41):
    """J >= 2 sqrt(w1 w2 wt) |L0| with L0 = p0 x m v0 (target at rest in attitude): 8.944 for
    paper-4.1, computed here by hand."""
    L0 = np.cross([0.0, 0.0, 0.4], 100.0 * np.array([0.1, 0.05, 0.0]))
    np.testing.assert_allclose(dt.angular_momentum_change(p41), L0, atol=1e-12)
    assert float(dt.lower_bound(p41)) == pytest.approx(2 * np.linalg.norm(L0), rel=1e-12)
    assert float(dt.lower_bound(p41)) == pytest.approx(8.94427191, rel=1e-8)
    p3 = dt.make_params(p41.robot, S_INI, S_FIN, w3=1.0)
    assert float(dt.lower_bound(p3)) == -math.inf


def test_dynamics_and_integrands_match_eq_20_22_by_hand(model):
    """At a random state and control: the OCP dynamics are eq. 22 (Newton-Euler of the target
    with the Euler-rate map N of eq. 23, written out here independently), and the running cost
    is w2 (wf|f_dis|^2 + wt|tau_dis|^2) + (w_F + rho)|F|^2 with the disturbance wrench of eq. 20
    (minus the total wrench on the target, moved to the base CoM)."""
    rng = np.random.default_rng(3)
    s = np.concatenate([[0.05, -0.1, 0.35], rng.uniform(-0.5, 0.5, 3), rng.normal(0, 0.1, 6)])
    u = rng.normal(0, 5.0, 12)
    p = dt.make_params(
        model, s, S_FIN, wf=0.3, wt=0.7, w2=1.5, w_force=0.2, rho=0.01, reach_fraction=1.0
    )
    ocp = dt.detumble_ocp(dt.DetumbleConfig())
    xdot = np.asarray(ocp.dynamics(0.0, jnp.asarray(s), jnp.asarray(u), p))

    pos, psi, v, psid = s[:3], s[3:6], s[6:9], s[9:12]
    a, b, _ = psi
    # omega = N(psi) psidot for z-y-x angles (eq. 23): columns are the rotated rotation axes
    N = np.array(
        [
            [0, -math.sin(a), math.cos(a) * math.cos(b)],
            [0, math.cos(a), math.sin(a) * math.cos(b)],
            [1, 0, -math.sin(b)],
        ]
    )
    w = N @ psid
    R = _rzyx(psi)
    m = float(model.target.mass)
    I = R @ np.asarray(model.target.inertia) @ R.T
    rl, rr = (R @ np.asarray(g) for g in model.target.grasp_points)
    fl, tl, fr, tr = u[:3], u[3:6], u[6:9], u[9:12]
    f = fl + fr
    tau = tl + tr + np.cross(rl, fl) + np.cross(rr, fr)
    acc = f / m
    wdot = np.linalg.solve(I, tau - np.cross(w, I @ w))
    # N psidd + Ndot psid = wdot; Ndot by a central difference of N along psidot
    h = 1e-6

    def Nof(ps):
        a_, b_ = ps[0], ps[1]
        return np.array(
            [
                [0, -math.sin(a_), math.cos(a_) * math.cos(b_)],
                [0, math.cos(a_), math.sin(a_) * math.cos(b_)],
                [1, 0, -math.sin(b_)],
            ]
        )

    Ndot = (Nof(psi + h * psid) - Nof(psi - h * psid)) / (2 * h)
    psidd = np.linalg.solve(N, wdot - Ndot @ psid)
    np.testing.assert_allclose(xdot[:3], v, atol=1e-12)
    np.testing.assert_allclose(xdot[3:6], psid, atol=1e-12)
    np.testing.assert_allclose(xdot[6:9], acc, atol=1e-10)
    np.testing.assert_allclose(xdot[9:12], psidd, rtol=1e-6, atol=1e-8)

    # eq. 20: the base feels minus the total wrench, its torque taken about the base CoM
    f_dis = -f
    t_dis = -(tau + np.cross(pos, f))
    want = 1.5 * (0.3 * f_dis @ f_dis + 0.7 * t_dis @ t_dis) + (0.2 + 0.01) * u @ u
    got = float(ocp.running_cost(0.0, jnp.asarray(s), jnp.asarray(u), p))
    assert got == pytest.approx(want, rel=1e-10)


def test_manipulability_integrand_is_the_generalized_jacobian_one(model):
    """With joints collocated and w3 = 1 the running cost holds -sqrt(det(J_g J_g^T)) (eq. 30)
    at the state's joint angles, J_g from eq. 17 (checked against MuJoCo in test_robot)."""
    cfg = dt.DetumbleConfig(joints=True)
    ocp = dt.detumble_ocp(cfg)
    p0 = dt.make_params(model, S_INI, S_FIN, w3=0.0)
    p1 = dt.make_params(model, S_INI, S_FIN, w3=1.0)
    rng = np.random.default_rng(0)
    q = np.asarray(model.q_initial) + rng.normal(0, 0.1, 14)
    x = jnp.concatenate([jnp.asarray(S_INI), jnp.asarray(q)])
    u = jnp.asarray(rng.normal(0, 1.0, 12))
    d = float(ocp.running_cost(0.0, x, u, p1) - ocp.running_cost(0.0, x, u, p0))
    Jg = np.asarray(kdto.detumble.robot.generalized_jacobian(model, jnp.asarray(q)))
    assert d == pytest.approx(-math.sqrt(np.linalg.det(Jg @ Jg.T)), rel=1e-9)
    assert d < 0
    # manip_scale="initial": the same integrand in units of the manipulability at q_ini.
    pn = dt.make_params(model, S_INI, S_FIN, w3=1.0, manip_scale="initial")
    Jg0 = np.asarray(kdto.detumble.robot.generalized_jacobian(model, pn.q_ini))
    m0 = math.sqrt(np.linalg.det(Jg0 @ Jg0.T))
    assert float(pn.manip_scale) == pytest.approx(m0, rel=1e-9)
    dn = float(ocp.running_cost(0.0, x, u, pn) - ocp.running_cost(0.0, x, u, p0))
    assert dn == pytest.approx(d / m0, rel=1e-9)


def test_state_boxes_follow_table_3_and_keep_beta_off_the_singularity(p41):
    """Table 3: x, y in [-0.6, 0.6], z in [0.2, 0.6], angles in [-pi, pi] except beta, which is
    kept within pi/2 - margin (det N = -cos beta)."""
    ocp = dt.detumble_ocp(dt.DetumbleConfig())
    lo, hi = (np.asarray(a) for a in ocp.state_bounds(p41))
    np.testing.assert_allclose(lo[:3], [-0.6, -0.6, 0.2])
    np.testing.assert_allclose(hi[:3], [0.6, 0.6, 0.6])
    np.testing.assert_allclose(hi[3:6], [math.pi, math.pi / 2 - 0.35, math.pi])
    np.testing.assert_allclose(lo[3:6], -hi[3:6])
    ulo, uhi = (np.asarray(a) for a in ocp.control_bounds(p41))
    np.testing.assert_allclose(uhi, [30, 30, 30, 10, 10, 10] * 2)
    np.testing.assert_allclose(ulo, -uhi)


def test_workspace_rows_are_the_arms_reach_ratios(p41):
    """The path inequality of the workspace is |W_k - S_k|^2 / (L1 + L2)^2 - eta^2 per arm, in
    both attitude forms, and `reach_limit=False` leaves the paper's box alone."""
    s = np.array(S_INI)
    s[:6] = (0.1, -0.05, 0.45, 0.2, -0.3, 0.1)
    R = kdto.detumble.rotations.euler_zyx_to_matrix(jnp.asarray(s[3:6]))
    ratio = np.asarray(kdto.detumble.robot.reach_ratios(p41.robot, jnp.asarray(s[:3]), R))
    u = jnp.zeros(12)
    g = dt.detumble_ocp(dt.DetumbleConfig()).path_constraints(0.0, jnp.asarray(s), u, p41)
    np.testing.assert_allclose(np.asarray(g), ratio**2 - 0.9**2, rtol=1e-12)
    sq = kdto.detumble.target.euler_to_quat_state(jnp.asarray(s))
    gq = dt.detumble_ocp(dt.DetumbleConfig(attitude="quaternion")).path_constraints(0.0, sq, u, p41)
    np.testing.assert_allclose(np.asarray(gq), np.asarray(g), rtol=1e-10)
    assert dt.detumble_ocp(dt.DetumbleConfig(reach_limit=False)).path_constraints is None


def test_default_joint_angles_close_the_chain_on_the_initial_pose(model):
    """`make_params` without q_ini: the MJCF keyframe on the paper's initial pose, and an
    inverse-kinematics configuration that closes the chain on any other (reachable) pose."""
    assert np.array_equal(
        np.asarray(dt.make_params(model, S_INI).q_ini), np.asarray(model.q_initial)
    )
    s = np.array(S_INI)
    s[:6] = (0.06, -0.04, 0.42, 0.15, -0.1, 0.1)
    p = dt.make_params(model, s)
    res = kdto.detumble.robot.closure_residual(model, p.q_ini, jnp.asarray(s))
    assert float(jnp.max(jnp.abs(res))) < 1e-10
    # In float32 the same closes to float32 accuracy (1e-9 is out of its reach).
    m32 = kdto.detumble.models.load(dtype=jnp.float32)
    p32 = dt.make_params(m32, s)
    assert p32.q_ini.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(p32.q_ini), np.asarray(p.q_ini), atol=1e-4)


def test_quaternion_dynamics_agree_with_euler(model):
    """The singularity-free state (p, q, v, omega) and the Euler state describe the same motion:
    mapping the Euler derivative to the quaternion state equals the quaternion derivative."""
    rng = np.random.default_rng(5)
    s = np.concatenate([[0.0, 0.1, 0.4], rng.uniform(-0.6, 0.6, 3), rng.normal(0, 0.1, 6)])
    u = jnp.asarray(rng.normal(0, 5.0, 12))
    p = dt.make_params(model, s, S_FIN)
    oe = dt.detumble_ocp(dt.DetumbleConfig(attitude="euler"))
    oq = dt.detumble_ocp(dt.DetumbleConfig(attitude="quaternion"))
    se = jnp.asarray(s)
    sq = kdto.detumble.target.euler_to_quat_state(se)
    de = oe.dynamics(0.0, se, u, p)
    dq = oq.dynamics(0.0, sq, u, p)
    # push the Euler derivative through the (differentiable) map to the quaternion state
    _, dq_from_e = jax.jvp(kdto.detumble.target.euler_to_quat_state, (se,), (de,))
    np.testing.assert_allclose(dq, dq_from_e, rtol=1e-8, atol=1e-10)
    ce = oe.running_cost(0.0, se, u, p)
    cq = oq.running_cost(0.0, sq, u, p)
    assert float(ce) == pytest.approx(float(cq), rel=1e-12)


def test_joint_states_follow_eq_18(model):
    """With `joints=True` the joint part of the dynamics is the closed-loop inverse kinematics of
    eq. 18: on the closed chain (no closure error) J_m qdot = G^T xdot_t for each arm, i.e. the
    tool tips move with the grasp points."""
    cfg = dt.DetumbleConfig(joints=True)
    ocp = dt.detumble_ocp(cfg)
    s = np.array(S_INI)
    s[9:12] = (0.02, -0.03, 0.05)
    p = dt.make_params(model, s, S_FIN)
    x = jnp.concatenate([jnp.asarray(s), model.q_initial])
    xdot = ocp.dynamics(0.0, x, jnp.zeros(12), p)
    qdot = np.asarray(xdot[12:])
    Jm = np.asarray(kdto.detumble.robot.manipulator_jacobians(model, model.q_initial))
    tw = np.asarray(kdto.detumble.target.end_effector_twists(model.target, jnp.asarray(s)))
    for k in range(2):
        np.testing.assert_allclose(Jm[k] @ qdot[7 * k : 7 * k + 7], tw[k], atol=1e-4)
    assert np.linalg.norm(qdot) > 0.05


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(pos_lo=(0.7, -0.6, 0.2)), "pos_lo"),
        (dict(T_min=5.0, T_max=1.0), "T_min"),
        (dict(s_ini=(0, 0, 0.9) + (0,) * 9), "s_ini"),
        (dict(s_ini=(0, 0, 0.4, 0, 1.5, 0) + (0,) * 6), "s_ini"),
        (dict(s_ini=(0, 0, math.nan) + (0,) * 9), "s_ini"),
        (dict(w2=-1.0), "w2"),
        (dict(w1=0.0), "w1"),
        (dict(f_max=(30, 0, 30)), "f_max"),
        (dict(s_fin=(0.0,) * 11), "s_fin"),
        (dict(q_ini=np.zeros(13)), "q_ini"),
        (dict(s_ini=(0.3, 0.3, 0.45) + (0,) * 9), "s_ini.*reach"),
        (dict(reach_fraction=0.0), "reach_fraction"),
        (dict(manip_scale=0.0), "manip_scale"),
        (dict(manip_scale="final"), "manip_scale"),
    ],
)
def test_bad_parameters_raise_naming_the_field(model, kwargs, field):
    kw = dict(s_ini=S_INI, s_fin=S_FIN) | kwargs
    with pytest.raises(ValueError, match=field):
        dt.make_params(model, kw.pop("s_ini"), kw.pop("s_fin"), **kw)


def test_non_positive_masses_are_rejected(model):
    with pytest.raises(ValueError, match="mass"):
        dt.make_params(model.with_target(0.0, (20.0, 20.0, 20.0)), S_INI, S_FIN)
    with pytest.raises(ValueError, match="mass"):
        dt.make_params(model.with_base(-5.0, (50.0, 50.0, 50.0)), S_INI, S_FIN)


def test_scenarios_are_parameter_batches(model):
    """Each named scenario is one set of parameters p (batched along a leading axis)."""
    for name in ("paper-4.1", "paper-4.1-min-force", "paper-table4", "paper-fig10", "paper-4.2"):
        sc = scenarios.get(name, model)
        b = jax.tree_util.tree_leaves(sc.params)[0].shape
        assert (b[0] if sc.batched else 1) == sc.size, name
    t4 = scenarios.get("paper-table4", model)
    np.testing.assert_allclose(t4.params.robot.target.mass, [100.0, 110.0, 120.0])
    np.testing.assert_allclose(t4.params.robot.base_mass, [100.0] * 3)
    f10 = scenarios.get("paper-fig10", model)
    np.testing.assert_allclose(f10.params.s_ini[:, 6], [0.20, 0.22, 0.24])
    r = scenarios.get("random-5", model)
    assert r.size == 5 and r.params.s_ini.shape == (5, 12)
    # Their joint angles (one vmapped IK for the batch) close each member's chain.
    for i in range(5):
        res = kdto.detumble.robot.closure_residual(model, r.params.q_ini[i], r.params.s_ini[i])
        assert float(jnp.max(jnp.abs(res))) < 1e-9
    # near-4.1-N: perturbations of paper-4.1's initial state within the documented ranges.
    near = scenarios.get("near-4.1-40", model)
    s0 = np.asarray(near.params.s_ini)
    base = np.asarray(scenarios.S_INI_41)
    assert near.size == 40 and s0.shape == (40, 12)
    assert np.all(np.abs(s0[:, :3] - base[:3]) <= 0.05)
    assert np.all(np.abs(s0[:, 3:6]) <= 0.05) and np.all(np.abs(s0[:, 9:]) <= 0.01)
    ratio = s0[:, 6:8] / base[6:8]
    assert np.all((ratio >= 0.5) & (ratio <= 1.5)) and np.ptp(ratio) > 0.5
    np.testing.assert_array_equal(s0, scenarios.get("near-4.1-40", model).params.s_ini)
    with pytest.raises(ValueError, match="N >= 1"):
        scenarios.get("near-4.1-0", model)
    with pytest.raises(ValueError, match="unknown scenario"):
        scenarios.get("paper-9.9", model)
