"""Tests of the primal-dual interior point (`kdto.InteriorPoint`, `kdto.solvers.interior_point`):
closed-form optima, agreement with the augmented-Lagrangian solver on a problem with every term
(its optimum and its multipliers), batch isolation of an infeasible member, gradients through
the optimum against the analytic derivative, the factor reuse of the second-order correction,
and path inequalities (slacks) against the same limit as a state bound."""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from problems import (
    BLOCK,
    BLOCK_P,
    BLOCK_PATH,
    BLOCK_PATH_COST,
    LQ,
    LQ_COST,
    MIN_TIME,
    MIN_TIME_T,
    block_u,
    double_integrator,
    effort,
)
from test_newton import rich_boundary, rich_dynamics, rich_running, rich_terminal

import kdto
from kdto import OCP, RESULTS, _solve
from kdto.solvers import barrier
from kdto.solvers.base import KKTMultipliers
from kdto.solvers.interior_point import _SAVED, _Watched

IPM = kdto.InteriorPoint()
# The solver before the adaptive barrier became the default: IPOPT's monotone rule, the bound
# multipliers centred on the barrier weight (the step-by-step tests below follow its path).
MONOTONE = dict(barrier_update="monotone", bound_multiplier_init=None)
# The defaults stop the block move at J - 12 = -2.6e-5 (scaled defects below 1e-7 summed with
# their multipliers); three more digits in both tolerances make it exact to 1e-8.
IPM_TIGHT = kdto.InteriorPoint(constraint_tol=1e-10, optimality_tol=1e-9)
NEWTON_TIGHT = kdto.AugmentedLagrangian(
    inner=kdto.BarrierNewton(), constraint_tol=1e-10, optimality_tol=1e-9
)
N_SEG = 40


@functools.cache
def _solved(name, solver=IPM, num_segments=N_SEG):
    ocp = {"block": BLOCK, "min_time": MIN_TIME, "lq": LQ, "rich": RICH}[name]
    return kdto.solve(ocp, num_segments=num_segments, solver=solver)


# Every term of the generic layer except path inequalities (tested on their own below): nonlinear time-varying dynamics, a
# running and a terminal cost, a boundary equality, state and control boxes, a free final time.
RICH = OCP(
    dynamics=rich_dynamics,
    running_cost=rich_running,
    terminal_cost=rich_terminal,
    boundary_constraints=rich_boundary,
    x0=[0.0, 0.0],
    xT=[1.0, np.nan],
    state_bounds=([-2.0, -3.0], [2.0, 3.0]),
    control_bounds=([-3.0, -1.0], [3.0, 1.0]),
    time_bounds=(0.5, 4.0),
)


def test_block_move_is_exact():
    sol = _solved("block", IPM_TIGHT)
    assert int(sol.status) == RESULTS.converged
    np.testing.assert_allclose(float(sol.cost), 12.0, atol=1e-8)
    np.testing.assert_allclose(np.asarray(sol.u[:, 0]), block_u(np.asarray(sol.t)), atol=1e-4)


def test_min_time_is_bang_bang_with_T_2():
    sol = _solved("min_time")
    assert int(sol.status) == RESULTS.converged
    np.testing.assert_allclose(float(sol.T), MIN_TIME_T, atol=2e-3)
    # Bang-bang: the control sits at its bounds away from the switch at t = T/2.
    t, u = np.asarray(sol.t), np.asarray(sol.u[:, 0])
    away = np.abs(t - float(sol.T) / 2) > 0.1
    np.testing.assert_allclose(np.abs(u[away]), 1.0, atol=1e-3)


def test_lq_matches_the_euler_lagrange_solution():
    sol = _solved("lq", IPM_TIGHT)
    assert int(sol.status) == RESULTS.converged
    # 40 Hermite-Simpson segments leave a discretization error of 1.3e-6 relative ...
    np.testing.assert_allclose(float(sol.cost), LQ_COST, rtol=1e-5)
    # ... which the augmented Lagrangian sees identically on the same grid.
    al = _solved("lq", NEWTON_TIGHT)
    np.testing.assert_allclose(float(sol.cost), float(al.cost), rtol=1e-9)


@pytest.mark.slow  # the AL side is crossed with the catalogue in tests/test_catalogue_cross.py
def test_same_optimum_and_multipliers_as_the_augmented_lagrangian():
    ip, al = _solved("rich", IPM_TIGHT), _solved("rich", NEWTON_TIGHT)
    assert int(ip.status) == RESULTS.converged and int(al.status) == RESULTS.converged
    np.testing.assert_allclose(float(ip.cost), float(al.cost), rtol=1e-6)
    np.testing.assert_allclose(float(ip.T), float(al.T), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(ip.x), np.asarray(al.x), atol=1e-4)
    # Multipliers are what gradients through the optimum are built from: they must agree too.
    np.testing.assert_allclose(
        np.asarray(ip.multipliers.defects), np.asarray(al.multipliers.defects), atol=1e-3, rtol=1e-3
    )
    np.testing.assert_allclose(
        np.asarray(ip.multipliers.boundary), np.asarray(al.multipliers.boundary), atol=1e-4
    )


@pytest.mark.slow  # an iteration-count comparison (benchmarks/catalogue_iterations.py prints it)
def test_far_fewer_newton_iterations_than_the_augmented_lagrangian():
    """The reason the interior point exists: one Newton step per iteration, multipliers updated
    every step, instead of a penalty subproblem solved to completion per outer iteration."""
    ip, al = _solved("rich", IPM_TIGHT), _solved("rich", NEWTON_TIGHT)
    assert int(ip.iterations.inner) < int(al.iterations.inner)


def _batch_params():
    return {"xf": jnp.linspace(0.5, 1.5, 8), "umax": jnp.full(8, 10.0)}


def test_batch_with_an_infeasible_member_leaves_the_others_unchanged():
    bad = 3
    p = _batch_params()
    p_bad = {"xf": p["xf"], "umax": p["umax"].at[bad].set(3.0)}  # covers only 3/4 < xf
    assert float(p["xf"][bad]) > 0.75
    good = kdto.solve_batch(BLOCK_P, p, num_segments=N_SEG, solver=IPM)
    mixed = kdto.solve_batch(BLOCK_P, p_bad, num_segments=N_SEG, solver=IPM)
    np.testing.assert_array_equal(np.asarray(good.status), RESULTS.converged)
    np.testing.assert_allclose(np.asarray(good.cost), 12 * np.asarray(p["xf"]) ** 2, rtol=1e-5)
    status = np.asarray(mixed.status)
    assert status[bad] in (RESULTS.max_iterations, RESULTS.infeasible, RESULTS.stalled)
    assert float(mixed.max_defect[bad]) > 1e-4
    others = np.arange(8) != bad
    np.testing.assert_array_equal(status[others], RESULTS.converged)
    for field in ("cost", "T", "x", "u"):
        np.testing.assert_allclose(
            np.asarray(getattr(mixed, field))[others],
            np.asarray(getattr(good, field))[others],
            rtol=1e-10,
            atol=1e-10,
            err_msg=field,
        )
    # ... and one member solved alone gives the batch's answer.
    one = kdto.solve(BLOCK_P, jax.tree_util.tree_map(lambda v: v[5], p), num_segments=N_SEG,
                     solver=IPM)  # fmt: skip
    np.testing.assert_allclose(float(one.cost), float(good.cost[5]), rtol=1e-8)
    # `batch="compact"` (`kdto.solvers.compacted_loop`): the infeasible member runs on alone
    # after the others are done, in a batch of one; every member's answer is the plain batch's.
    compact = kdto.solve_batch(BLOCK_P, p_bad, num_segments=N_SEG, solver=IPM, batch="compact")
    it = np.asarray(compact.iterations.outer)
    assert it[bad] > np.max(it[others])  # the compacted phase had work
    np.testing.assert_array_equal(np.asarray(compact.status), status)
    np.testing.assert_array_equal(it, np.asarray(mixed.iterations.outer))
    for field in ("cost", "T", "x", "u"):
        np.testing.assert_allclose(
            np.asarray(getattr(compact, field)), np.asarray(getattr(mixed, field)),
            rtol=1e-12, atol=1e-12, err_msg=field,
        )  # fmt: skip


def test_compacted_inertia_correction_gives_the_loop_answer(monkeypatch):
    """`inertia_chunk` (`kdto.solvers.shift_search`): a batch whose later shift attempts run on
    one member at a time returns, member by member, what every member attempting every time
    returns; the infeasible member's failed line searches force searches of several attempts,
    so the compacted rounds run (counted here: a test that counts nothing could pass with the
    rule never used).  (`Riccati()` shares `search`; on this batch it never needs a second
    attempt, so it is not the one tested here.)"""
    from kdto.solvers import shift_search

    attempts = []

    def counted(*args, **kw):
        out = shift_search.search(*args, **kw)
        jax.debug.callback(lambda k: attempts.append(np.max(np.asarray(k))), out[3])
        return out

    monkeypatch.setattr(barrier, "search", counted)
    p = _batch_params()
    p = {"xf": p["xf"], "umax": p["umax"].at[3].set(3.0)}  # member 3 is infeasible
    runs = {}
    for chunk in (1 / 8, 1.0):
        solver = kdto.InteriorPoint(inertia_chunk=chunk)
        attempts.clear()
        runs[chunk] = kdto.solve_batch(BLOCK_P, p, num_segments=N_SEG, solver=solver)
        assert max(attempts) >= 3
    a, b = runs[1 / 8], runs[1.0]
    np.testing.assert_array_equal(np.asarray(a.status), np.asarray(b.status))
    np.testing.assert_array_equal(np.asarray(a.iterations.outer), np.asarray(b.iterations.outer))
    for field in ("cost", "T", "x", "u"):
        np.testing.assert_allclose(
            np.asarray(getattr(a, field)), np.asarray(getattr(b, field)), rtol=1e-12, atol=1e-12
        )


def test_gradient_through_the_optimum_matches_the_analytic_derivative():
    """J*(xf) = 12 xf^2 for the block move: dJ*/dxf = 24 xf, by implicit differentiation of
    the interior point's KKT point."""
    xf = 0.8

    def cost(x):
        p = {"xf": x, "umax": jnp.asarray(10.0)}
        return kdto.solve(BLOCK_P, p, num_segments=N_SEG, solver=IPM).cost

    g = jax.grad(cost)(jnp.asarray(xf))
    np.testing.assert_allclose(float(g), 24 * xf, rtol=1e-4)


# The rich problem in the slow suite (~60 s of compilation); the linear solvers themselves are
# compared on random systems in the fast one.
@pytest.mark.parametrize("inverse", [False, True], ids=["substitution", "inverse_blocks"])
@pytest.mark.parametrize("name", ["block", pytest.param("rich", marks=pytest.mark.slow)])
def test_cyclic_reduction_gives_the_same_solve_as_the_scan(name, inverse):
    """The interior point with the KKT matrix factored by cyclic reduction follows the same
    iterates as with the scan (same factor up to rounding): same status, iterations, optimum;
    with `inverse_blocks` (products with the factors' inverses instead of substitutions) too."""
    a = _solved(name, IPM_TIGHT)
    b = _solved(
        name,
        kdto.InteriorPoint(
            constraint_tol=1e-10, optimality_tol=1e-9,
            linear_solver=kdto.CyclicReduction(inverse_blocks=inverse),
        ),
    )  # fmt: skip
    assert int(a.status) == int(b.status) == RESULTS.converged
    assert abs(int(a.iterations.inner) - int(b.iterations.inner)) <= 1
    np.testing.assert_allclose(float(b.cost), float(a.cost), rtol=1e-9)
    np.testing.assert_allclose(np.asarray(b.x), np.asarray(a.x), rtol=1e-7, atol=1e-8)
    with pytest.raises(ValueError, match="InteriorPoint.linear_solver"):
        kdto.InteriorPoint(linear_solver="qr")
    with pytest.raises(ValueError, match="BarrierNewton.linear_solver"):
        kdto.BarrierNewton(linear_solver="cyclic")


def _rich_newton_system(lam_of):
    """The interior point's Newton system of `RICH` (10 segments) at its starting point, with
    equality multipliers `lam_of(rows)`: (nlp, system, z)."""
    ocp = RICH
    setup = _solve._Setup(IPM)
    tr = _solve._transcription(10, "hermite_simpson", None, jnp.float64)
    r = ocp.resolve({}, jnp.float64)
    X0, U0, T0 = _solve._initial_guess(ocp, r, tr, None)
    T0 = jnp.clip(T0, r.T_min, r.T_max)
    nlp = _solve._build_nlp(ocp, tr, {}, _solve._scaling(ocp, r, tr, X0, U0, T0, {}, setup))
    z = barrier.interior_point(nlp.pack(X0, U0, T0), nlp.lower, nlp.upper)
    mult = KKTMultipliers(
        lam=lam_of(nlp.evaluate(z)[1].size),
        nu=jnp.zeros(0),
        nu_lo=jnp.zeros_like(z),
        nu_hi=jnp.zeros_like(z),
    )
    system = nlp.newton_system(z, mult, 1e3, bound_terms=False, gauss_newton=True)
    return nlp, system, z


def test_factor_reuse_solves_the_same_system():
    """The second-order correction reuses the factor of the Newton step (`regularized_step`'s
    `resolve`): its answer equals a fresh solve of the same regularized matrix."""
    nlp, system, z = _rich_newton_system(lambda k: jnp.linspace(-1, 1, k))
    hold = jnp.zeros(z.shape, bool)
    sigma = jnp.full(z.shape, 0.5)
    g1 = jnp.cos(jnp.arange(z.size, dtype=z.dtype))
    g2 = jnp.sin(jnp.arange(z.size, dtype=z.dtype))
    d1, delta, ok, resolve = barrier.regularized_step(nlp, system, sigma, hold, g1, 0.0, True)
    d2, _, ok2 = barrier.regularized_step(nlp, system, sigma, hold, g2, 3.0 * delta)
    assert bool(ok) and bool(ok2)
    np.testing.assert_allclose(np.asarray(resolve(g2)), np.asarray(d2), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(np.asarray(resolve(g1)), np.asarray(d1), rtol=1e-12, atol=1e-14)


def test_inertia_correction_tries_no_shift_first():
    """`regularized_step(try_zero=...)` follows IPOPT's inertia correction: where the matrix is
    already positive definite no shift is used even after a large earlier one (the old schedule
    starts from a third of it); an indefinite matrix gets 1e-4 times a power of 100 when there
    was no earlier shift; `try_zero` false keeps the old schedule."""
    nlp, system, z = _rich_newton_system(jnp.zeros)
    hold = jnp.zeros(z.shape, bool)
    g = jnp.cos(jnp.arange(z.size, dtype=z.dtype))
    step = functools.partial(barrier.regularized_step, nlp, system, hold=hold, g=g)
    pd = jnp.full(z.shape, 1.0)
    d_new, delta_new, ok_new = step(pd, delta_prev=1.0, try_zero=jnp.bool_(True))
    d_ref, delta_ref, _ = step(pd, delta_prev=0.0)
    _, delta_old, _ = step(pd, delta_prev=1.0)
    _, delta_forced, _ = step(pd, delta_prev=1.0, try_zero=jnp.bool_(False))
    assert bool(ok_new) and float(delta_new) == 0.0 == float(delta_ref)
    np.testing.assert_allclose(np.asarray(d_new), np.asarray(d_ref), rtol=1e-12, atol=1e-14)
    assert float(delta_old) == pytest.approx(1.0 / 3.0) == float(delta_forced)
    # Indefinite: a shift is needed; without an earlier one IPOPT's 1e-4, 1e-2, 1, ... .
    neg = jnp.full(z.shape, -3.0)
    _, delta_ind, ok_ind = step(neg, delta_prev=0.0, try_zero=jnp.bool_(True))
    k = np.log(float(delta_ind) / 1e-4) / np.log(100.0)
    assert bool(ok_ind) and float(delta_ind) > 0 and k == pytest.approx(round(k), abs=1e-9)


def test_path_inequality_gives_the_optimum_of_the_same_limit_as_a_state_bound():
    """v <= 1.2 as a path inequality (slacks) and as a state bound are the same discrete problem:
    same optimum and trajectory, the closed-form cost 15.36 (the kinks t = 1/4, 3/4 are mesh
    nodes), and path multipliers equal to the augmented Lagrangian's."""
    box = OCP(
        dynamics=double_integrator,
        running_cost=effort,
        x0=[0.0, 0.0],
        xT=[1.0, 0.0],
        state_bounds=([-np.inf, -np.inf], [np.inf, 1.2]),
        time_bounds=(1.0, 1.0),
        num_controls=1,
    )
    path = kdto.solve(BLOCK_PATH, num_segments=N_SEG, solver=IPM_TIGHT)
    bound = kdto.solve(box, num_segments=N_SEG, solver=IPM_TIGHT)
    al = kdto.solve(BLOCK_PATH, num_segments=N_SEG, solver=NEWTON_TIGHT)
    for sol in (path, bound, al):
        assert int(sol.status) == RESULTS.converged
    np.testing.assert_allclose(float(path.cost), float(bound.cost), rtol=1e-8)
    np.testing.assert_allclose(np.asarray(path.x), np.asarray(bound.x), atol=1e-6)
    np.testing.assert_allclose(np.asarray(path.u), np.asarray(bound.u), atol=1e-5)
    assert BLOCK_PATH_COST - 2e-4 < float(path.cost) <= BLOCK_PATH_COST + 1e-6
    assert float(path.max_path_violation) <= 1e-9
    t = np.asarray(path.t)
    nu, nu_al = np.asarray(path.multipliers.path[:, 0]), np.asarray(al.multipliers.path[:, 0])
    on_arc = (t > 0.3) & (t < 0.7)
    np.testing.assert_allclose(nu[on_arc], nu_al[on_arc], rtol=1e-3)
    off_arc = (t < 0.2) | (t > 0.8)
    assert np.all(np.abs(nu[off_arc]) < 1e-6)


def _limited_block(vmax):
    return kdto.solve(
        OCP(
            dynamics=double_integrator,
            running_cost=effort,
            path_constraints=lambda t, x, u, p: x[1] - p["vmax"],
            x0=[0.0, 0.0],
            xT=[1.0, 0.0],
            time_bounds=(1.0, 1.0),
            num_controls=1,
        ),
        {"vmax": vmax},
        num_segments=N_SEG,
        solver=IPM_TIGHT,
    )


def test_gradient_through_an_active_path_inequality_matches_finite_differences():
    """J*(v_max) for the block move under v <= v_max: implicit differentiation with the active
    path rows (positive multiplier, zero slack) against central differences of re-solves, and
    against the continuous-time optimum J = 16 v^3 / (9 (v - 1)) (dJ/dv = -30.34 at v = 1.3,
    whose kinks t = 0.346, 0.654 lie between mesh points)."""
    v = 1.3
    g = jax.grad(lambda vm: _limited_block(vm).cost)(jnp.asarray(v))
    h = 1e-4
    fd = (float(_limited_block(v + h).cost) - float(_limited_block(v - h).cost)) / (2 * h)
    np.testing.assert_allclose(float(g), fd, rtol=1e-4)
    np.testing.assert_allclose(float(g), 16 / 9 * v**2 * (2 * v - 3) / (v - 1) ** 2, rtol=1e-2)


def test_unknown_solver_is_refused():
    with pytest.raises(ValueError, match="solver must be a kdto solver"):
        kdto.solve(BLOCK, num_segments=N_SEG, solver="sqp")
    with pytest.raises(ValueError, match="AugmentedLagrangian.inner"):
        kdto.AugmentedLagrangian(inner="sqp")


def test_constant_bound_multiplier_start_is_ipopts_and_reaches_the_same_optimum():
    """`bound_multiplier_init` starts every bound multiplier (of z's bounds and of the path
    slacks) at the given constant, as IPOPT's `bound_mult_init_val`, instead of centring it on
    the barrier weight (the default); the optimum is the same: the closed-form cost of the
    block move under a path inequality, and `RICH` (every term) against the default start."""
    one = kdto.InteriorPoint(bound_multiplier_init=1.0, constraint_tol=1e-10, optimality_tol=1e-9)
    nlp, _, z = _rich_newton_system(jnp.zeros)
    st, centred = one.init(nlp, z), kdto.InteriorPoint(**MONOTONE).init(nlp, z)
    flo, fhi, _ = one._masks(nlp, st.z)
    np.testing.assert_array_equal(np.asarray(st.mult.nu_lo), np.where(np.asarray(flo), 1.0, 0.0))
    np.testing.assert_array_equal(np.asarray(st.mult.nu_hi), np.where(np.asarray(fhi), 1.0, 0.0))
    assert not np.allclose(np.asarray(centred.mult.nu_lo)[np.asarray(flo)], 1.0)
    path = kdto.solve(BLOCK_PATH, num_segments=N_SEG, solver=one)
    assert int(path.status) == RESULTS.converged
    np.testing.assert_allclose(float(path.cost), BLOCK_PATH_COST, rtol=1e-3)
    rich, ref = _solved("rich", one), _solved("rich", IPM_TIGHT)
    assert int(rich.status) == RESULTS.converged == int(ref.status)
    np.testing.assert_allclose(float(rich.cost), float(ref.cost), rtol=1e-8)
    np.testing.assert_allclose(np.asarray(rich.x), np.asarray(ref.x), atol=1e-5)
    with pytest.raises(ValueError, match="InteriorPoint.bound_multiplier_init"):
        kdto.InteriorPoint(bound_multiplier_init=0.0)


def test_watchdog_forces_full_steps_and_goes_back_to_where_it_started():
    """IPOPT's watchdog (`watchdog_trigger`, `watchdog_trials`), step by step on `RICH` (whose
    own steps 3 and 4 are full steps at one barrier weight): a full step the filter test
    rejects against the watched iterate is taken anyway while trials are left (the plain
    solver's full step); with none left the solver returns to the watched iterate, and its
    next step is the plain solver's step from there; a full step acceptable against the
    watched iterate ends the watchdog.  Off (0), the state holds no copy."""
    nlp, _, z = _rich_newton_system(jnp.zeros)
    wd = kdto.InteriorPoint(watchdog_trigger=2, watchdog_trials=2, **MONOTONE)
    off = kdto.InteriorPoint(watchdog_trigger=0, **MONOTONE)
    assert IPM.watchdog_trigger > 0  # the default has it
    plain_step = jax.jit(lambda s: off.step(nlp, s))
    wd_step = jax.jit(lambda s: wd.step(nlp, s))
    plain, st = [off.init(nlp, z)], [wd.init(nlp, z)]
    assert plain[0].watched is None and st[0].watched is not None
    for _ in range(5):
        plain.append(plain_step(plain[-1]))
        st.append(wd_step(st[-1]))
    np.testing.assert_array_equal(np.asarray(st[4].z), np.asarray(plain[4].z))
    assert float(plain[5].step_size) == float(plain[5].max_step) > 0  # a full step ...
    assert float(plain[3].barrier) == float(plain[5].barrier)  # ... at one barrier weight

    def watching(state, trials, of, theta, phi):
        w = _Watched(
            **{k: getattr(of, k) for k in _SAVED}, theta=jnp.float64(theta),
            phi=jnp.float64(phi), gphi=jnp.float64(-1.0), f_type=jnp.bool_(False),
        )  # fmt: skip
        return eqx.tree_at(lambda s: (s.trials, s.watched), state, (jnp.int32(trials), w))

    # A reference no trial beats: the full step is forced while trials are left ...
    forced = wd_step(watching(st[4], 1, st[3], 0.0, -1e300))
    np.testing.assert_allclose(np.asarray(forced.z), np.asarray(plain[5].z), rtol=0, atol=1e-14)
    assert int(forced.trials) == 2 and int(forced.short) == 0
    # ... and with none left, back to the watched iterate (step 3's).
    back = wd_step(watching(st[4], 2, st[3], 0.0, -1e300))
    np.testing.assert_array_equal(np.asarray(back.z), np.asarray(st[3].z))
    np.testing.assert_array_equal(np.asarray(back.mult.lam), np.asarray(st[3].mult.lam))
    assert int(back.trials) == 0 == int(back.short) and not bool(back.done)
    np.testing.assert_allclose(
        np.asarray(wd_step(back).z), np.asarray(plain[4].z), rtol=0, atol=1e-14
    )
    # A reference the full step beats ends the watchdog at the full step.
    beaten = wd_step(watching(st[4], 1, st[3], 1e300, 1e300))
    np.testing.assert_allclose(np.asarray(beaten.z), np.asarray(plain[5].z), rtol=0, atol=1e-14)
    assert int(beaten.trials) == 0
    with pytest.raises(ValueError, match="InteriorPoint.watchdog_trials"):
        kdto.InteriorPoint(watchdog_trigger=5, watchdog_trials=0)


def _nlp_at_guess(ocp, segments=10):
    """The NLP of `ocp` and its starting point (the solver's own construction)."""
    setup = _solve._Setup(IPM)
    tr = _solve._transcription(segments, "hermite_simpson", None, jnp.float64)
    r = ocp.resolve({}, jnp.float64)
    X0, U0, T0 = _solve._initial_guess(ocp, r, tr, None)
    T0 = jnp.clip(T0, r.T_min, r.T_max)
    nlp = _solve._build_nlp(ocp, tr, {}, _solve._scaling(ocp, r, tr, X0, U0, T0, {}, setup))
    return nlp, barrier.interior_point(nlp.pack(X0, U0, T0), nlp.lower, nlp.upper)


@pytest.mark.parametrize("name", ["rich", "block_path"])
def test_adaptive_barrier_in_fixed_mode_takes_the_monotone_step(name):
    """`barrier_update="adaptive"` factors the matrix once and takes $d_{aff} + \\mu d_1$
    (`kdto.solvers.adaptive_barrier`): in its fixed mode (a filter no iterate passes) that is
    the monotone solver's step at the monotone rule's weight, to rounding, iterate by iterate
    along the monotone solver's path (`RICH`: bounds and a free final time; `BLOCK_PATH`:
    path inequalities, their slacks and slack multipliers)."""
    nlp, z = _nlp_at_guess({"rich": RICH, "block_path": BLOCK_PATH}[name])
    mono = kdto.InteriorPoint(watchdog_trigger=0, **MONOTONE)
    ada = kdto.InteriorPoint(
        watchdog_trigger=0, barrier_update="adaptive", bound_multiplier_init=None
    )
    mono_step = jax.jit(lambda s: mono.step(nlp, s))
    ada_step = jax.jit(lambda s: ada.step(nlp, s))
    path = [mono.init(nlp, z)]
    for _ in range(6):
        path.append(mono_step(path[-1]))

    def fixed(s):
        return eqx.tree_at(
            lambda s: (s.free, s.refs), s, (jnp.bool_(False), jnp.full_like(s.refs, -jnp.inf))
        )

    moved = 0
    for k in range(1, 6):
        a, m = ada_step(fixed(path[k])), path[k + 1]
        assert not bool(a.free) and float(a.barrier) == float(m.barrier)
        for got, want in [(a.z, m.z), (a.slack, m.slack), (a.mult.lam, m.mult.lam),
                          (a.mult.nu, m.mult.nu), (a.mult.nu_lo, m.mult.nu_lo)]:  # fmt: skip
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-8, atol=1e-10)
        moved += float(m.step_size) != 0.0
    assert moved >= 3  # the comparison covers steps that move
    with pytest.raises(ValueError, match="InteriorPoint.barrier_update"):
        kdto.InteriorPoint(barrier_update="mehrotra")


def test_the_default_barrier_is_monotone_and_the_bound_multipliers_follow_the_barrier():
    """`InteriorPoint()`: the monotone barrier with the bound multipliers centred in both
    dtypes (the adaptive one fails paper-4.1 at 50 segments from the default start, RESULTS); "auto" starts them at 1 with the adaptive barrier; explicit fields win."""
    d = kdto.InteriorPoint()
    for dtype in (jnp.float64, jnp.float32):
        assert d.barrier_update_of(dtype) == "monotone"
        assert d.bound_multiplier_init_of(dtype) is None
    m = kdto.InteriorPoint(barrier_update="adaptive")
    assert (
        m.barrier_update_of(jnp.float64) == "adaptive"
        and m.bound_multiplier_init_of(jnp.float64) == 1.0
    )
    a = kdto.InteriorPoint(barrier_update="adaptive", bound_multiplier_init=None)
    assert (
        a.barrier_update_of(jnp.float32) == "adaptive"
        and a.bound_multiplier_init_of(jnp.float32) is None
    )
    nlp, z = _nlp_at_guess(RICH)
    flo, fhi, _ = m._masks(nlp, z)
    st64 = m.init(nlp, z)
    np.testing.assert_array_equal(np.asarray(st64.mult.nu_lo), np.where(np.asarray(flo), 1.0, 0.0))
    with pytest.raises(ValueError, match="InteriorPoint.bound_multiplier_init"):
        kdto.InteriorPoint(bound_multiplier_init="centred")


@pytest.mark.parametrize(
    "name, linear_solver",
    [("rich", kdto.BlockCholesky()), ("block_path", kdto.BlockCholesky()),
     ("rich", kdto.CyclicReduction()), ("rich", "adaptive")],
)  # fmt: skip
def test_restoration_step_is_the_proximal_gauss_newton_step_of_the_violation(name, linear_solver):
    r"""A restoration-phase step (`InteriorPoint.max_restorations`) solves
    $(\Sigma + \sqrt\beta I + \rho J^T J + G^T\Sigma_s G)\,d = -(\rho J^T c + G^T\Sigma_s r_g)$,
    the barrier-damped Gauss-Newton step of the violation with no objective, no multipliers
    and no barrier gradient: against the dense solve of that system, with $J$ and $G$ by
    `jax.jacobian` (`RICH`: bounds and a free final time; `BLOCK_PATH`: path inequalities and
    their slacks; the adaptive barrier's step too).  The step lowers the violation $\theta$ and
    leaves the equality multipliers;
    a phase whose entry violation is 0 (so never left) stays on."""
    nlp, z = _nlp_at_guess({"rich": RICH, "block_path": BLOCK_PATH}[name])
    if linear_solver == "adaptive":  # the adaptive barrier's step, d_aff + mu d_1
        ip = kdto.InteriorPoint(time_hold=0, watchdog_trigger=0, barrier_update="adaptive")
    else:
        ip = kdto.InteriorPoint(
            time_hold=0, watchdog_trigger=0, linear_solver=linear_solver, **MONOTONE
        )
    step = jax.jit(lambda s: ip.step(nlp, s))
    st = ip.init(nlp, z)
    for _ in range(3):
        st = step(st)
    st = eqx.tree_at(lambda s: (s.resto, s.resto_theta), st, (jnp.bool_(True), jnp.float64(0.0)))
    new = step(st)

    beta, rho, zk, s = st.barrier, st.rho, st.z, st.slack
    _, c, g = nlp.evaluate(zk)
    J = jax.jacobian(lambda v: nlp.evaluate(v)[1])(zk)
    G = jax.jacobian(lambda v: nlp.evaluate(v)[2])(zk).reshape(g.size, zk.size)
    flo, fhi, hold = ip._masks(nlp, zk)
    slo, shi = barrier.slacks(zk, nlp.lower, nlp.upper, flo, fhi)
    nu_lo = barrier.safeguard(st.mult.nu_lo, slo, flo, beta)
    nu_hi = barrier.safeguard(st.mult.nu_hi, shi, fhi, beta)
    nu_s = barrier.safeguard(st.nu_s, s, jnp.ones(s.shape, bool), beta)
    sig = jnp.where(flo, nu_lo / slo, 0.0) + jnp.where(fhi, nu_hi / shi, 0.0) + jnp.sqrt(beta)
    M = jnp.diag(sig) + rho * J.T @ J + G.T @ jnp.diag(nu_s / s) @ G
    r = jnp.where(hold, 0.0, rho * J.T @ c + G.T @ ((nu_s / s) * (g + s)))
    free = ~np.asarray(hold)
    d = np.zeros(zk.size)
    d[free] = -np.linalg.solve(np.asarray(M)[np.ix_(free, free)], np.asarray(r)[free])
    assert float(new.step_size) > 0 and bool(new.resto) and not bool(new.done)
    np.testing.assert_allclose(
        np.asarray(new.z - zk), float(new.step_size) * d, rtol=1e-6, atol=1e-9 * np.abs(d).max()
    )

    def theta(v, sl):
        _, cv, gv = nlp.evaluate(v)
        return float(jnp.sum(jnp.abs(cv)) + jnp.sum(jnp.abs(gv + sl)))

    assert theta(new.z, new.slack) < theta(zk, s)
    np.testing.assert_array_equal(np.asarray(new.mult.lam), np.asarray(st.mult.lam))
    if name != "rich" or not isinstance(linear_solver, kdto.BlockCholesky):
        return
    # Entering: a line search that fails at an infeasible iterate (here a filter entry that
    # blocks every trial) starts the phase where it is, with that iterate in the filter.
    normal = eqx.tree_at(lambda s: (s.resto, s.resto_theta), st, (jnp.bool_(False), jnp.inf))
    blocking = eqx.tree_at(
        lambda s: (s.filter_theta, s.filter_phi, s.filter_count), normal,
        (normal.filter_theta.at[0].set(0.0), normal.filter_phi.at[0].set(-jnp.inf), jnp.int32(1)),
    )  # fmt: skip
    entered = step(blocking)
    assert bool(entered.resto) and int(entered.restorations) == int(st.restorations) + 1
    np.testing.assert_array_equal(np.asarray(entered.z), np.asarray(zk))
    np.testing.assert_allclose(float(entered.resto_theta), theta(zk, s), rtol=1e-12)
    assert int(entered.filter_count) == 2 and int(entered.fails) == 1
    # ... unless the solve has used its phases: then only the next step's shift rises.
    used = eqx.tree_at(lambda s: s.restorations, blocking, jnp.int32(ip.max_restorations))
    refused = step(used)
    assert not bool(refused.resto) and int(refused.fails) == 1
    # Leaving: a restoration step to a point the filter accepts, with the violation below
    # 0.9 of the entry's; the next step re-estimates the equality multipliers (`pending`).
    ready = eqx.tree_at(lambda s: s.resto_theta, st, jnp.float64(jnp.inf))
    left = step(ready)
    assert not bool(left.resto) and bool(left.pending)
    np.testing.assert_array_equal(np.asarray(left.z), np.asarray(new.z))
