"""Replanning from measured states and residual-velocity sensitivities (kdto.detumble.robust).

Fast tests: the warm start `shift` on a small free-time OCP (its tail re-solved from the
shifted state is the tail of the optimum, Bellman), the rigid-body residual proxy against its
closed form and its gradient against central finite differences, the input checks of
`replan` (a `ValueError` naming the field, before any compile) and of `kdto robust --replan`.
Slow tests (they compile the detumbling solver on 25 segments, ~2 min each on 2 cores, and the
MJX rollout): replanning with zero model error reproduces the open-loop execution, and the
proxy's gradient on a real plan against finite differences.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kdto
from kdto.detumble import scenarios
from kdto.detumble.robust import replan as RP
from kdto.detumble.robust import sensitivity as SE
from kdto.detumble.robust.samples import nominal_samples, sample_targets


@pytest.fixture(scope="module")
def sc():
    return scenarios.get("paper-4.1")


# -- the warm start ----------------------------------------------------------------------------


def _block_ocp():
    # min T + int u^2: x'' = u from p["x0"] to (1, 0), |u| <= 2 (an active bound: its
    # multipliers travel with the shift); the initial state is a parameter, as in detumbling.
    return kdto.OCP(
        dynamics=lambda t, x, u, p: jnp.array([x[1], u[0]]),
        running_cost=lambda t, x, u, p: u[0] ** 2,
        terminal_cost=lambda T, x0, xT, p: T,
        x0=lambda p: p["x0"],
        xT=[1.0, 0.0],
        control_bounds=([-2.0], [2.0]),
        time_bounds=(0.1, 10.0),
        num_controls=1,
    )


@pytest.fixture(scope="module")
def block():
    ocp = _block_ocp()
    sol = kdto.solve(ocp, {"x0": jnp.array([0.0, 0.0])}, num_segments=10)
    assert sol.converged
    return ocp, sol


def test_shift_by_zero_is_the_solution(block):
    _, sol = block
    s = RP.shift(sol, 0.0)
    np.testing.assert_allclose(np.asarray(s.x), np.asarray(sol.x), atol=1e-12)
    np.testing.assert_allclose(np.asarray(s.u), np.asarray(sol.u), atol=1e-12)
    assert float(s.T) == pytest.approx(float(sol.T), abs=0)
    for a, b in zip(jax.tree_util.tree_leaves(s.multipliers),
                    jax.tree_util.tree_leaves(sol.multipliers), strict=True):  # fmt: skip
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-12)


def test_shift_tail_is_the_tail_of_the_optimum(block):
    """Re-solved from the state at delta with the shifted guess (multipliers carried), the
    problem's optimum is the remainder of the first one (principle of optimality): T - delta
    and the same states, to the discretization of a shorter horizon on the same mesh size."""
    ocp, sol = block
    delta = 0.3 * float(sol.T)
    s = RP.shift(sol, delta)
    x_d, _ = sol.interpolate(delta)
    np.testing.assert_allclose(np.asarray(s.x[0]), np.asarray(x_d), atol=1e-12)
    assert s.x.shape == sol.x.shape and s.multipliers.lower.shape == sol.multipliers.lower.shape
    again = kdto.solve(ocp, {"x0": x_d}, num_segments=10, guess=s)
    assert again.converged
    assert float(again.T) == pytest.approx(float(sol.T) - delta, rel=2e-3)
    x_tail, _ = sol.interpolate(delta + np.asarray(again.t))
    np.testing.assert_allclose(np.asarray(again.x), np.asarray(x_tail), atol=5e-3)
    # the warm start needs fewer Newton steps than the cold solve of the same state
    cold = kdto.solve(ocp, {"x0": x_d}, num_segments=10)
    assert int(again.iterations.outer) < int(cold.iterations.outer)


# -- the residual proxy ------------------------------------------------------------------------


def _wrench_profile(K=201, T=4.0):
    t = np.linspace(0.0, T, K)
    F = np.zeros((K, 12))
    F[:, 0] = -1.5 + 0.5 * np.sin(t)
    F[:, 6] = -1.5 + 0.3 * np.cos(2 * t)
    F[:, 4] = 0.4 * np.sin(1.3 * t)
    F[:, 11] = 0.2 - 0.1 * t
    F[:, 7] = 0.3 * np.sin(0.7 * t)
    return t, F


def test_proxy_linear_closed_form(sc):
    """A constant force through the centre of mass: v(T) = v0 - f T / m, so at the mass that
    the force was sized for the residual is 0 and dv/dm = f T / m^2 = v0 / m0."""
    tgt = sc.params.robot.target
    m0, T, v0 = float(tgt.mass), 3.0, np.array([0.1, 0.05, 0.0])
    t = np.linspace(0.0, T, 31)
    F = np.zeros((31, 12))
    F[:, 0:3] = F[:, 6:9] = -m0 * v0 / (2 * T)
    s0 = np.zeros(12)
    s0[2], s0[6:9] = 0.4, v0
    th0 = SE.theta(tgt.mass, tgt.inertia)
    res = lambda th: SE.rigid_residual(th, s0, t, F, tgt.grasp_points)
    (om, v), J = jax.jit(lambda th: (res(th), jax.jacfwd(lambda x: res(x)[1])(th)))(th0)
    np.testing.assert_allclose(np.asarray(v), 0.0, atol=1e-14)
    np.testing.assert_allclose(np.asarray(om), 0.0, atol=1e-14)
    np.testing.assert_allclose(np.asarray(J[:, 0]), v0 / m0, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(J[:, 1:7]), 0.0, atol=1e-14)  # inertia: no effect


def test_proxy_gradient_matches_finite_differences(sc):
    tgt = sc.params.robot.target
    t, F = _wrench_profile()
    s0 = np.array([0.0, 0.0, 0.4, 0.1, -0.2, 0.05, 0.1, 0.05, 0.0, 0.02, -0.03, 0.04])
    truth = sample_targets(tgt, 2, 0.2, seed=5, include_nominal=False)[0]
    th = SE.theta(truth.mass, truth.inertia, truth.com)
    sc_ = SE.parameter_scales(tgt, 0.2)
    f = lambda x: jnp.stack(SE.residual_norms(x, s0, t, F, tgt.grasp_points))
    g = np.asarray(jax.jit(jax.jacrev(f))(th))  # (2, 10): the gradients of |w(T)| and |v(T)|
    fd = SE.finite_difference(f, th, sc_, 1e-4)
    # central differences: O(h^2) truncation at h = 1e-4 sigma, ~1e-8 relative
    for k in (0, 1):
        np.testing.assert_allclose(g[k], fd[k], rtol=1e-6, atol=1e-9 * np.abs(fd[k]).max())


def test_theta_round_trip(sc):
    tgt = sc.params.robot.target
    truth = sample_targets(tgt, 2, 0.2, seed=2, include_nominal=False)[0]
    m, I, c = SE.mass_properties(SE.theta(truth.mass, truth.inertia, truth.com))
    np.testing.assert_allclose(np.asarray(I), np.asarray(truth.inertia), rtol=1e-15)
    assert float(m) == float(truth.mass)
    np.testing.assert_array_equal(np.asarray(c), np.asarray(truth.com))


# -- input checks ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kw, field",
    [
        ({"dt_replan": 0.0}, "dt_replan"),
        ({"dt_replan": -0.5}, "dt_replan"),
        ({"dt_replan": float("nan")}, "dt_replan"),
        ({"dt_replan": "0.5"}, "dt_replan"),
        ({"dt_replan": True}, "dt_replan"),
        ({"dt_replan": 1e3}, "dt_replan"),  # beyond T_max
        ({"dt_replan": 0.001}, "dt_replan"),  # shorter than one MJX step
        ({"min_horizon": -1.0}, "min_horizon"),
        ({"num_segments": 1}, "num_segments"),
        ({"num_segments": 2.5}, "num_segments"),
        ({"n_records": 0}, "n_records"),
        ({"timestep": 0.05}, "timestep"),
        ({"max_replans": -1}, "max_replans"),
        ({"max_time": 0.0}, "max_time"),
    ],
)
def test_replan_rejects_bad_arguments(sc, kw, field):
    truth = nominal_samples(sc.params.robot.target)
    with pytest.raises(ValueError, match=field):
        RP.replan(sc.params, truth, sc.config, **kw)


def test_replan_rejects_bad_truth(sc):
    tgt = sc.params.robot.target
    with pytest.raises(ValueError, match="truth"):
        RP.replan(sc.params, sample_targets(tgt, 3, 0.2), sc.config)
    with pytest.raises(ValueError, match="truth"):
        RP.replan(sc.params, tgt, sc.config)
    bad = nominal_samples(tgt)
    bad = type(bad)(-bad.mass, bad.inertia, bad.com)
    with pytest.raises(ValueError, match="mass"):
        RP.replan(sc.params, bad, sc.config)


def test_cli_robust_replan_rejects_a_bad_interval(tmp_path, capsys):
    from kdto.detumble import cli

    for bad in ("0", "-1", "nan"):
        assert cli.main(["robust", "paper-4.1", "--replan", bad, "--out", str(tmp_path)]) == 2
        assert "--replan" in capsys.readouterr().err


def test_cli_robust_replan_writes_the_comparison(tmp_path, monkeypatch):
    """`kdto robust SCENARIO --replan DT` hands its flags to `compare` and writes its document
    (the work itself stubbed: it is the slow test below and benchmarks/replan.py)."""
    import json

    from kdto.detumble import cli

    seen = {}
    entry = {"residual_angular_velocity": {"max": 1.0}, "warm_solve_time_s": {"median": 0.1}}

    def fake(name, **kw):
        seen.update(kw, name=name)
        return {c: {"open_loop": entry, "replanned": entry} for c in ("tracking", "feedforward")}

    monkeypatch.setattr(RP, "compare", fake)
    argv = ["robust", "paper-4.1", "--replan", "0.25", "--segments", "12", "--out", str(tmp_path)]
    assert cli.main(argv) == 0
    assert seen["name"] == "paper-4.1" and seen["dt_replan"] == 0.25
    assert seen["targets"] == 3 and seen["segments"] == 12 and seen["seed"] == 1
    doc = json.loads((tmp_path / "paper-4.1.replan.json").read_text())
    assert doc["tracking"]["open_loop"]["residual_angular_velocity"]["max"] == 1.0


# -- slow: the detumbling solver and MJX -------------------------------------------------------

# 25, not fewer: on 12 segments paper-4.1's optimum is a coarse-grid one (T = 5.11 s against
# 4.58 s on 25 and 50 segments) that the re-solves, on the finer grid of a shorter horizon,
# rightly leave, so replanning could not reproduce it.
SEGMENTS = 25


@pytest.fixture(scope="module")
def nominal_plan(sc):
    from kdto.detumble import problem as dt

    ocp = dt.detumble_ocp(sc.config)
    sol = kdto.solve(ocp, sc.params, num_segments=SEGMENTS, guess=dt.default_guess(sc.params))
    assert sol.converged
    return sol


@pytest.mark.slow
def test_replanning_without_model_error_reproduces_the_open_loop_plan(sc, nominal_plan):
    """Truth = the planner's model.  By the principle of optimality every re-solve from the
    executed state keeps the open-loop plan's end time (each t_k + T_k within 2 % of T: a
    shorter horizon on the same 25 segments is a finer grid, so T_k moves by its
    discretization error), and the executed motion is the open-loop one: the same duration
    (2 %), base attitude disturbance (5 %) and target path (5 mm on a 10 cm manoeuvre; the
    difference is the open loop's tracking error, which each re-solve from the measured state
    removes, so the replanned residual velocity is not larger than the open loop's)."""
    from kdto.detumble import sim as S

    truth = nominal_samples(sc.params.robot.target)
    sim = S.Simulator(n_records=10)
    kw = dict(initial=nominal_plan, num_segments=SEGMENTS, simulator=sim, n_records=10)
    open_ = RP.replan(sc.params, truth, sc.config, max_replans=0, **kw)
    re = RP.replan(sc.params, truth, sc.config, dt_replan=1.0, **kw)
    T = float(nominal_plan.T)
    assert open_.num_replans == 0 and re.num_replans >= 2
    assert np.all(re.used) and np.all(re.status == 0)
    np.testing.assert_allclose(re.replan_times + re.horizon_s, T, rtol=2e-2)
    assert open_.duration == pytest.approx(T, rel=1e-12)
    assert re.duration == pytest.approx(open_.duration, rel=2e-2)
    assert re.base_attitude_disturbance == pytest.approx(open_.base_attitude_disturbance, rel=5e-2)
    t = np.clip(open_.t, 0, re.t[-1])
    path = np.stack([np.interp(t, re.t, re.target[:, k]) for k in range(3)], 1)
    assert np.max(np.linalg.norm(path - open_.target[:, :3], axis=1)) < 5e-3
    assert re.residual_angular_velocity <= open_.residual_angular_velocity + 1e-4
    assert re.residual_linear_velocity <= open_.residual_linear_velocity + 1e-4
    # the warm re-solves start next to their optimum
    assert np.all(re.iterations < 60)


@pytest.mark.slow
def test_residual_gradient_of_a_plan_matches_finite_differences(sc, nominal_plan):
    rec, _ = RP._record(sc.config, sc.params, nominal_plan, "nominal")
    tgt = sc.params.robot.target
    truth = sample_targets(tgt, 2, 0.2, seed=1, include_nominal=False)[0]
    s = SE.residual_sensitivity(rec, tgt, truth)
    # central differences at 1e-4 of each scale: ~1e-7 of the largest component (measured on
    # 25 segments), so the absolute tolerance is 1e-6 of it
    np.testing.assert_allclose(s.grad_angular, s.fd_angular, rtol=1e-5,
                               atol=1e-6 * np.abs(s.fd_angular).max())  # fmt: skip
    np.testing.assert_allclose(s.grad_linear, s.fd_linear, rtol=1e-5,
                               atol=1e-6 * np.abs(s.fd_linear).max())  # fmt: skip
    # on its own model the plan's wrenches leave only its discretization error (25 segments),
    # far below what a 20 % error leaves
    assert np.linalg.norm(s.residual0[:3]) < 0.2 * s.value[0]
    assert s.most_sensitive in SE.PARAMETERS
