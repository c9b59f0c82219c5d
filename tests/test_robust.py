"""Robust detumbling (kdto.detumble.robust): samples, the robust OCP, its gradients, MJX.

Fast tests: the samples (seeded, physical, inside their distribution), the per-sample wrench
against the independent inverse dynamics of eq. 11 (`kdto.detumble.target.required_wrench`)
and against finite differences of the sample's momentum, and the validation errors.  Slow
tests (each compiles a solver, minutes on 2 cores): K = 1 is the nominal plan, the robust
plan costs more on the nominal model than the nominal plan, the gradient of the planned cost
against finite differences of re-solves, and the MJX evaluation against `kdto simulate`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kdto.detumble import problem as dt
from kdto.detumble import robust as R
from kdto.detumble import rotations as rot
from kdto.detumble import scenarios
from kdto.detumble import target as tgt
from kdto.detumble.robust.samples import check_samples

SEGMENTS = 12


@pytest.fixture(scope="module")
def sc():
    return scenarios.get("paper-4.1")


@pytest.fixture(scope="module")
def nominal_target(sc):
    return sc.params.robot.target


# -- samples ----------------------------------------------------------------------------------


def test_samples_are_seeded_and_reproducible(nominal_target):
    a = R.sample_targets(nominal_target, 6, 0.2, seed=3)
    b = R.sample_targets(nominal_target, 6, 0.2, seed=3)
    c = R.sample_targets(nominal_target, 6, 0.2, seed=4)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert not np.array_equal(np.asarray(a.mass[1:]), np.asarray(c.mass[1:]))


def test_samples_lie_in_their_distribution(nominal_target):
    u = R.Uncertainty(mass=0.2, inertia=0.1, axes=0.3, com=0.05)
    s = R.sample_targets(nominal_target, 200, u, seed=0)
    m0 = float(nominal_target.mass)
    lam0 = np.linalg.eigvalsh(np.asarray(nominal_target.inertia))
    # the first sample is the nominal model itself (include_nominal)
    assert float(s.mass[0]) == m0
    np.testing.assert_array_equal(np.asarray(s.inertia[0]), np.asarray(nominal_target.inertia))
    assert not np.any(np.asarray(s.com[0]))
    m = np.asarray(s.mass)
    assert np.all(np.abs(m / m0 - 1) <= 0.2 + 1e-12)
    I = np.asarray(s.inertia)
    np.testing.assert_allclose(I, np.swapaxes(I, 1, 2), atol=1e-12)
    lam = np.linalg.eigvalsh(I)
    assert np.all(lam >= lam0.min() * 0.9 - 1e-9) and np.all(lam <= lam0.max() * 1.1 + 1e-9)
    # products of inertia are present (the axes are perturbed) and the triangle inequality holds
    assert np.abs(I[1:, 0, 1]).max() > 1e-3
    assert np.all(lam[:, 0] + lam[:, 1] >= lam[:, 2])
    assert np.all(np.linalg.norm(np.asarray(s.com), axis=1) <= 0.05 + 1e-12)
    check_samples(s)


def test_conservative_target_is_the_largest(nominal_target):
    ct = R.conservative_target(nominal_target, 0.2)
    assert float(ct.mass) == pytest.approx(1.2 * float(nominal_target.mass))
    np.testing.assert_allclose(np.asarray(ct.inertia), 1.2 * np.asarray(nominal_target.inertia))
    s = R.sample_targets(nominal_target, 100, 0.2, seed=0)
    assert float(np.max(np.asarray(s.mass))) <= float(ct.mass)


# -- the sample wrenches --------------------------------------------------------------------------


def _state_control(seed=0):
    rng = np.random.default_rng(seed)
    s = np.array(scenarios.S_INI_41, dtype=float)
    s[3:6] += rng.uniform(-0.3, 0.3, 3)
    s[9:12] += rng.uniform(-0.05, 0.05, 3)
    return jnp.asarray(s), jnp.asarray(rng.uniform(-5, 5, 12))


def test_nominal_sample_wrench_is_the_control_exactly(sc):
    rp = R.robust_params(sc.params)
    x, u = _state_control()
    F = jax.jit(lambda x, u: R.sample_wrenches(sc.config, rp, x, u))(x, u)
    np.testing.assert_array_equal(np.asarray(F[0]), np.asarray(u))


def test_sample_wrench_matches_inverse_dynamics(sc, nominal_target):
    """A sample with its centre of mass at the nominal one: G F_k is eq. 11's wrench of that
    model for the motion the nominal model makes under u (`required_wrench`, independent)."""
    s = R.sample_targets(nominal_target, 4, R.Uncertainty(0.2, 0.2, 0.2, 0.0), seed=2)
    rp = R.robust_params(sc.params, s)
    x, u = _state_control(1)
    F = R.sample_wrenches(sc.config, rp, x, u)
    sdot = tgt.state_derivative(nominal_target, x, u)
    R_ = rot.euler_zyx_to_matrix(x[3:6])
    for k in range(4):
        model = tgt.TargetParams(s.mass[k], s.inertia[k], nominal_target.grasp_points)
        want = tgt.required_wrench(model, x, sdot)
        got = tgt.total_wrench(nominal_target, R_, F[k])
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-10, atol=1e-9)
        # the minimum-norm correction: no squeeze added to the nominal wrench
        G = tgt.grasp_matrices(nominal_target, R_)
        d = np.asarray(F[k] - u)
        np.testing.assert_allclose(d, np.asarray(G.T @ jnp.linalg.lstsq(G.T, d)[0]), atol=1e-9)


def test_sample_wrench_with_offset_matches_momentum_rate(sc, nominal_target):
    """With a displaced centre of mass: the wrench about the nominal centre of mass P equals
    the rate of the sample's momentum, by central finite differences in time along the motion
    (linear: m (v_P + w x c); angular about the moving P: dL_P/dt + v_P x p)."""
    s = R.sample_targets(nominal_target, 3, R.Uncertainty(0.2, 0.2, 0.2, 0.05), seed=5)
    rp = R.robust_params(sc.params, s)
    x0, u = _state_control(2)
    f = lambda x: tgt.state_derivative(nominal_target, x, u)  # noqa: E731

    def flow(h):  # RK4 with the control held: the nominal model's motion through x0
        k1 = f(x0)
        k2 = f(x0 + 0.5 * h * k1)
        k3 = f(x0 + 0.5 * h * k2)
        k4 = f(x0 + h * k3)
        return x0 + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    def momentum(x, k):
        R_ = rot.euler_zyx_to_matrix(x[3:6])
        w = rot.angular_velocity(x[3:6], x[9:12])
        c = R_ @ s.com[k]
        vc = x[6:9] + jnp.cross(w, c)
        P = s.mass[k] * vc
        L = R_ @ s.inertia[k] @ R_.T @ w + jnp.cross(c, P)  # about P
        return P, L

    h = 1e-4
    F = R.sample_wrenches(sc.config, rp, x0, u)
    R0 = rot.euler_zyx_to_matrix(x0[3:6])
    for k in range(3):
        (Pp, Lp), (Pm, Lm) = momentum(flow(h), k), momentum(flow(-h), k)
        P0, _ = momentum(x0, k)
        fd = np.concatenate([(Pp - Pm) / (2 * h), (Lp - Lm) / (2 * h) + np.cross(x0[6:9], P0)])
        got = np.asarray(tgt.total_wrench(nominal_target, R0, F[k]))
        np.testing.assert_allclose(got, fd, rtol=1e-6, atol=1e-6)


# -- validation -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "call, field",
    [
        (lambda t: R.sample_targets(t, 0), "'K'"),
        (lambda t: R.sample_targets(t, 4, seed=-1), "'seed'"),
        (lambda t: R.sample_targets(t, 4, 1.5), "uncertainty"),
        (lambda t: R.Uncertainty(mass=1.2), "'mass'"),
        (lambda t: R.Uncertainty(axes=-0.1), "'axes'"),
        (lambda t: R.Uncertainty(com=float("nan")), "'com'"),
        (lambda t: check_samples(R.TargetSamples(jnp.ones(2), jnp.ones((3, 3, 3)), jnp.zeros((2, 3)))), "'inertia'"),
        (lambda t: check_samples(R.TargetSamples(-jnp.ones(1), jnp.eye(3)[None], jnp.zeros((1, 3)))), "'mass'"),
        (lambda t: check_samples(R.TargetSamples(jnp.ones(1), -jnp.eye(3)[None], jnp.zeros((1, 3)))), "'inertia'"),
        (lambda t: check_samples(R.TargetSamples(jnp.ones(1), jnp.eye(3)[None], jnp.zeros((1, 2)))), "'com'"),
    ],
)  # fmt: skip
def test_validation_names_the_field(nominal_target, call, field):
    with pytest.raises(ValueError, match=field):
        call(nominal_target)


def test_plan_robust_needs_the_nominal_first(sc, nominal_target):
    s = R.sample_targets(nominal_target, 3, 0.2, seed=0, include_nominal=False)
    with pytest.raises(ValueError, match="'samples'"):
        R.plan_robust(sc.params, s, sc.config, num_segments=SEGMENTS)


def test_study_rejects_bad_sizes():
    from kdto.detumble.robust import study

    with pytest.raises(ValueError, match="'eval_samples'"):
        study.study("paper-4.1", eval_samples=0)
    with pytest.raises(ValueError, match="batch"):
        study.study("paper-table4")


def test_cli_robust_rejects_bad_values(tmp_path, capsys):
    from kdto.detumble import cli

    assert cli.main(["robust", "paper-4.1", "--uncertainty", "1.5", "--out", str(tmp_path)]) == 2
    assert "--uncertainty" in capsys.readouterr().err
    assert cli.main(["robust", "paper-table4", "--out", str(tmp_path)]) == 2
    assert "batch" in capsys.readouterr().err


def test_figure_draws_histograms_and_attitude_envelopes(tmp_path):
    """The study's figure from `evaluate`-shaped metrics and series (no solve): three histograms
    and, with the series, the base-attitude envelope panel."""
    from kdto.detumble.robust import study

    rng = np.random.default_rng(0)
    metrics = {k: {m: rng.random(8) for m in study.ev.METRICS} for k in study.PLANS}
    t = np.linspace(0.0, 5.0, 11)
    series = {
        k: {"t_s": t, "base_rotation_angle_rad": np.outer(1 + rng.random(8), t / 30)}
        for k in study.PLANS
    }
    a = study.figure(metrics, tmp_path / "a.png", "t")
    b = study.figure(metrics, tmp_path / "b.png", "t", series=series)
    import imageio.v3 as iio

    wa, wb = iio.imread(a).shape[1], iio.imread(b).shape[1]
    assert wb > 1.25 * wa  # the fourth panel
    assert iio.imread(b).std() > 5


# -- slow: solves ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def nominal_plan(sc):
    from kdto.detumble import plan as pl

    return pl.plan(sc.params, sc.config, num_segments=SEGMENTS, refine=False, measure_compile=False)


@pytest.mark.slow
def test_k1_reproduces_the_nominal_plan(sc, nominal_target, nominal_plan):
    """K = 1 (the nominal model as the only sample) is the nominal NLP: the same scaling, start,
    bounds, cost, defects and path constraints, up to rounding (the robust OCP reaches them
    through a `vmap` over one sample and a mean over it), and the same optimum.  Iteration
    counts are not compared: rounding-level differences change the path of a 100-iteration
    solve by a few iterations, never its optimum."""
    import equinox as eqx

    from kdto._solve import _build_nlp, _make_setup, _prepare, _transcription

    p, cfg = sc.params, sc.config
    samples = R.sample_targets(nominal_target, 1)
    rp = R.robust_params(p, samples)
    tr = _transcription(SEGMENTS, "hermite_simpson", None, jnp.float64, dt.detumble_ocp(cfg))
    guess = dt.default_guess(p)
    r_plan = R.plan_robust(p, samples, cfg, num_segments=SEGMENTS)
    sols = {"nominal": nominal_plan.solution, "robust": r_plan.plan.solution}
    values = {}
    for name, ocp, pp in (("nominal", dt.detumble_ocp(cfg), p), ("robust", R.robust_ocp(cfg), rp)):
        scaling, z0 = _prepare(ocp, pp, guess, tr, _make_setup(ocp, None, None, None))
        nlp = _build_nlp(ocp, tr, pp, scaling)
        z1 = z0 + 0.01 * jax.random.normal(jax.random.PRNGKey(0), z0.shape, z0.dtype)
        ev = eqx.filter_jit(lambda n, z: n.evaluate(z))
        values[name] = (jax.tree_util.tree_leaves(scaling), [nlp.lower, nlp.upper, z0],
                        [ev(nlp, z) for z in (z0, z1)])  # fmt: skip
    (sn, bn, en), (sr, br, er) = values["nominal"], values["robust"]
    for x, y in zip(sn + bn, sr + br, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    for fn, fr in zip(en, er, strict=True):
        for x, y in zip(fn, fr, strict=True):
            assert x.shape == y.shape
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=0, atol=1e-14)
    a, b = sols["robust"], sols["nominal"]
    assert int(a.status) == int(b.status) == 0
    assert float(a.cost) == pytest.approx(float(b.cost), rel=1e-8)
    assert float(a.T) == pytest.approx(float(b.T), rel=1e-7)
    xs = np.maximum(1.0, np.max(np.abs(np.asarray(b.x)), axis=0))
    us = np.maximum(1.0, np.max(np.abs(np.asarray(b.u)), axis=0))
    np.testing.assert_allclose(np.asarray(a.x) / xs, np.asarray(b.x) / xs, rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(a.u) / us, np.asarray(b.u) / us, rtol=0, atol=1e-6)
    assert r_plan.nominal_cost == pytest.approx(r_plan.expected_cost, rel=1e-12)


@pytest.mark.slow
def test_robust_costs_more_on_the_nominal_model(sc, nominal_target, nominal_plan):
    s = R.sample_targets(nominal_target, 4, 0.2, seed=0)
    r = R.plan_robust(sc.params, s, sc.config, num_segments=SEGMENTS, guess=nominal_plan.solution)
    assert int(r.plan.solution.status) == 0
    J_nom = float(nominal_plan.solution.cost)
    assert r.nominal_cost >= J_nom * (1 - 1e-8)
    # and the nominal plan is no better than the robust one on average over the samples
    rp = R.robust_params(sc.params, s)
    assert float(
        jnp.mean(R.sample_costs(sc.config, rp, nominal_plan.solution))
    ) >= r.expected_cost * (1 - 1e-6)
    # every sample's wrench within its limits on the grid (the constraint it was planned with)
    Fk = jax.vmap(lambda x, u: R.sample_wrenches(sc.config, rp, x, u))(
        r.plan.solution.x, r.plan.solution.u
    )
    lim = np.concatenate([sc.params.f_max, sc.params.tau_max] * 2)
    assert np.all(np.abs(np.asarray(Fk)) <= lim * (1 + 1e-6))


@pytest.mark.slow
def test_cost_gradient_matches_finite_differences(sc):
    """dJ*/d(mass, inertia, com) through the optimum against central differences of re-solves:
    mass and inertia by the nominal planner (an independent path: `detumble_ocp`), the
    centre-of-mass offset by the robust OCP."""
    import equinox as eqx

    import kdto

    p, cfg = sc.params, sc.config
    ocp = dt.detumble_ocp(cfg)
    # Every solve starts from one converged solve of the nominal problem (kdto.solve's default
    # start): the 12-segment NLP has several local optima, and differences must not jump
    # between them.
    g0 = kdto.solve(ocp, p, num_segments=SEGMENTS)
    assert int(g0.status) == 0
    J, status, g = R.cost_sensitivity(p, cfg, num_segments=SEGMENTS, guess=g0)
    assert status == 0

    def J_nom(mass=None, inertia=None):
        robot = p.robot.with_target(mass=mass, inertia=inertia)
        q = eqx.tree_at(lambda z: z.robot, p, robot)
        sol = kdto.solve(ocp, q, num_segments=SEGMENTS, guess=g0)
        assert int(sol.status) == 0
        return float(sol.cost)

    m0, I0 = float(p.robot.target.mass), np.asarray(p.robot.target.inertia)
    h = 1e-3 * m0
    fd_m = (J_nom(mass=m0 + h) - J_nom(mass=m0 - h)) / (2 * h)
    np.testing.assert_allclose(g["mass"], fd_m, rtol=2e-3, atol=1e-7)
    for i, j in ((0, 0), (2, 2), (0, 1)):
        E = np.zeros((3, 3))
        E[i, j] = E[j, i] = 1.0
        hI = 1e-3 * I0[0, 0]
        fd = (J_nom(inertia=I0 + hI * E) - J_nom(inertia=I0 - hI * E)) / (2 * hI)
        np.testing.assert_allclose(np.sum(g["inertia"] * E), fd, rtol=2e-3, atol=1e-6)
    ocp_r = R.robust_ocp(cfg, nominal_first=True)
    dtype = p.robot.target.mass.dtype

    def J_c(c):
        s = R.TargetSamples(p.robot.target.mass[None], p.robot.target.inertia[None],
                            jnp.asarray(c, dtype)[None])  # fmt: skip
        sol = kdto.solve(ocp_r, R.RobustParams(p, s), num_segments=SEGMENTS, guess=g0)
        return float(sol.cost)

    hc = 1e-4
    for i in range(3):
        e = np.zeros(3)
        e[i] = hc
        fd = (J_c(e) - J_c(-e)) / (2 * hc)
        np.testing.assert_allclose(g["com"][i], fd, rtol=5e-3, atol=1e-5)


@pytest.mark.slow
def test_mjx_evaluation_on_the_nominal_target_reproduces_simulate(sc, nominal_target, nominal_plan):
    from kdto.detumble import plan as pl
    from kdto.detumble import sim as S
    from kdto.detumble.robust import evaluate as ev

    rec = pl.record(nominal_plan, "paper-4.1")
    simr = S.Simulator(n_records=10)
    ref = S.simulate(rec, simulator=simr, timestep=0.0025)
    out = ev.evaluate({"nominal": rec}, R.nominal_samples(nominal_target), simulator=simr,
                      timestep=0.0025)  # fmt: skip
    got = out["plans"]["nominal"]
    np.testing.assert_allclose(got["residual_angular_velocity"][0],
                               ref["target_residual_angular_velocity_rad_s"], rtol=1e-6, atol=1e-10)  # fmt: skip
    np.testing.assert_allclose(got["residual_linear_velocity"][0],
                               ref["target_residual_velocity_m_s"], rtol=1e-6, atol=1e-10)  # fmt: skip
    np.testing.assert_allclose(got["base_attitude_disturbance"][0], ref["M_d_attitude"], rtol=1e-6)
    np.testing.assert_allclose(got["peak_joint_torque"][0],
                               np.abs(ref["joints"]["torque_N_m"]).max(), rtol=1e-6)  # fmt: skip
