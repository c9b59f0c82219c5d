"""End-to-end tests of `kdto.solve` / `solve_batch` / `solve_refined` on problems with closed-form
optima (`tests/problems.py`), the status codes, and the continuous-time re-evaluation.

Every distinct (OCP, num_segments, method, solver) compiles a new solver (5-10 s here), so the
tests share a few module-level configurations through `solved` (one solve per process)."""

import functools
import logging

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from problems import (
    BLOCK,
    BLOCK_COST,
    BLOCK_P,
    BLOCK_PATH,
    BLOCK_PATH_COST,
    LQ,
    LQ_COST,
    MIN_TIME,
    MIN_TIME_T,
    PULSE,
    PULSE_COST,
    SOLVERS,
    block_u,
    block_x,
    double_integrator,
    effort,
    lq_x,
)

import kdto
from kdto import OCP, RESULTS
from kdto._continuous import evaluate_continuous
from kdto._solution import pad_solution

NEWTON = SOLVERS["al-newton"]
# The defaults (constraint_tol 1e-7, optimality_tol 1e-6) stop the block move at J - 12 = -2.7e-7
# (the last outer iteration leaves a scaled defect ~3e-10 and a KKT residual ~6e-7, and the cost
# error is of the order of the residual); three more digits in both reach J - 12 = 3e-11.
NEWTON_TIGHT = kdto.AugmentedLagrangian(
    inner=kdto.BarrierNewton(), constraint_tol=1e-10, optimality_tol=1e-9
)
# One outer iteration: stops at max_iterations.
ONE_OUTER = kdto.AugmentedLagrangian(inner=kdto.BarrierNewton(), max_steps=1)
N_SEG = 40


def solved(name, num_segments=N_SEG, method="hermite_simpson", solver=NEWTON):
    """The solution of a catalogue problem, computed once per test process."""
    return _solved(name, num_segments, method, solver)


@functools.cache
def _solved(name, num_segments, method, solver):
    ocp = {"block": BLOCK, "min_time": MIN_TIME, "path": BLOCK_PATH, "lq": LQ}[name]
    return kdto.solve(ocp, num_segments=num_segments, method=method, solver=solver)


def _batch_params():
    xf = jnp.linspace(0.5, 1.5, 16)
    return {"xf": xf, "umax": jnp.full(16, 10.0)}


@functools.cache
def solved_batch():
    return kdto.solve_batch(BLOCK_P, _batch_params(), num_segments=N_SEG, solver=NEWTON)


def _member(p, i):
    return jax.tree_util.tree_map(lambda v: v[i], p)


# ---------------------------------------------------------------- known solutions


def test_block_move_hermite_simpson_is_exact():
    sol = solved("block", solver=NEWTON_TIGHT)
    assert int(sol.status) == RESULTS.converged and bool(sol.converged)
    assert abs(float(sol.cost) - BLOCK_COST) < 1e-8
    assert float(sol.T) == 1.0
    t = np.linspace(0.0, 1.0, 201)
    x, u = (np.asarray(a) for a in sol.interpolate(jnp.asarray(t)))
    np.testing.assert_allclose(u[:, 0], block_u(t), atol=1e-7)
    np.testing.assert_allclose(x, block_x(t), atol=1e-9)
    # ... and at the collocation points themselves.
    tp = np.asarray(sol.t)
    np.testing.assert_allclose(np.asarray(sol.x), block_x(tp), atol=1e-9)
    np.testing.assert_allclose(np.asarray(sol.u)[:, 0], block_u(tp), atol=1e-7)
    assert float(sol.max_defect) < 1e-9


@pytest.mark.parametrize(
    "method, T_tol",
    [
        # The switch t = 1 falls on a mesh node (N even) and both arcs have quadratic states:
        # T is exact up to the solver's barrier / tolerance floor (measured T - 2 = 2.1e-7 at
        # 20 segments, 4.2e-7 at 40: not a discretization error).
        ("hermite_simpson", 1e-5),
        # Trapezoidal's linear control interpolant smears the switch over a segment: measured
        # T - 2 = 5.02e-3 at 20 segments and 1.25e-3 at 40, i.e. 2 / N^2 (second order).
        ("trapezoidal", 2e-3),
    ],
)
def test_min_time_double_integrator_is_bang_bang(method, T_tol):
    sol = solved("min_time", N_SEG, method)
    assert int(sol.status) == RESULTS.converged
    T = float(sol.T)
    assert abs(T - MIN_TIME_T) < T_tol
    np.testing.assert_allclose(float(sol.cost), T, rtol=1e-14)
    t = np.linspace(0.0, T, 401)
    away = np.abs(t - 0.5 * T) > 0.1
    _, u = sol.interpolate(jnp.asarray(t[away]))
    np.testing.assert_allclose(
        np.asarray(u)[:, 0], np.where(t[away] < 0.5 * T, 1.0, -1.0), atol=1e-4
    )
    # The controls stay in their box and the boundary states are met.
    assert np.all(np.abs(np.asarray(sol.u)) <= 1.0 + 1e-9)
    np.testing.assert_allclose(np.asarray(sol.x)[-1], [1.0, 0.0], atol=1e-8)
    # x = t^2/2, v = t while accelerating; v = T - t while braking (away from the switch, where
    # both schemes put u = 0 at the switching node).
    tp, xp = np.asarray(sol.t), np.asarray(sol.x)
    acc, brk = tp < 0.5 * T - 0.1, tp > 0.5 * T + 0.1
    np.testing.assert_allclose(xp[acc, 1], tp[acc], atol=1e-4)
    np.testing.assert_allclose(xp[acc, 0], 0.5 * tp[acc] ** 2, atol=1e-4)
    np.testing.assert_allclose(xp[brk, 1], T - tp[brk], atol=1e-4)


def test_active_path_constraint():
    sol = solved("path")
    assert int(sol.status) == RESULTS.converged
    J = float(sol.cost)
    # The analytic optimum's kinks (t = 1/4, 3/4) are mesh nodes at 40 segments, so it is
    # feasible for the discrete problem, whose optimum can only be lower; measured J - 15.36 =
    # -7.1e-5 (the limit is imposed at the collocation points only).
    assert BLOCK_PATH_COST - 2e-4 < J <= BLOCK_PATH_COST + 1e-6
    t = np.asarray(sol.t)
    v = np.asarray(sol.x)[:, 1]
    nu = np.asarray(sol.multipliers.path)
    assert nu.shape == (sol.t.shape[0], 1)
    assert float(sol.max_path_violation) < 1e-6
    on_arc = (t >= 0.25) & (t <= 0.75)
    np.testing.assert_allclose(v[on_arc], 1.2, atol=1e-3)
    assert np.all(nu[on_arc, 0] > 0.1)
    off_arc = (t < 0.2) | (t > 0.8)
    np.testing.assert_allclose(nu[off_arc, 0], 0.0, atol=1e-8)
    assert np.all(v[off_arc] < 1.2 - 1e-3)
    # The multipliers are the cost's sensitivity to the limit: sum nu = -dJ*/dV = 38.4.
    np.testing.assert_allclose(nu.sum(), 38.4, rtol=1e-3)


def test_lbfgs_inner_solver_converges_on_the_block_move():
    sol = kdto.solve(BLOCK, num_segments=N_SEG, solver=SOLVERS["al-lbfgs"])
    assert int(sol.status) == RESULTS.converged
    # L-BFGS stops at moderate accuracy (measured J - 12 = -5.7e-5 after ~13000 iterations).
    assert abs(float(sol.cost) - BLOCK_COST) < 1e-4
    assert int(sol.iterations.inner) > 100
    t = np.linspace(0.0, 1.0, 51)
    x, u = (np.asarray(a) for a in sol.interpolate(jnp.asarray(t)))
    np.testing.assert_allclose(u[:, 0], block_u(t), atol=1e-3)  # measured 2e-5
    np.testing.assert_allclose(x, block_x(t), atol=1e-4)  # measured 3e-6


def test_convergence_order_hermite_simpson_4_trapezoidal_2():
    """LQ has a non-polynomial optimum, so the cost error is the discretization error:
    halving h divides it by ~16 for Hermite-Simpson and ~4 for trapezoidal."""
    sizes = (10, 20, 40)
    err = {}
    for method in ("hermite_simpson", "trapezoidal"):
        err[method] = []
        for N in sizes:
            sol = solved("lq", N, method, NEWTON_TIGHT)
            assert int(sol.status) == RESULTS.converged
            err[method].append(abs(float(sol.cost) - LQ_COST))
            # The state error at the points has the same order of magnitude.
            x_err = np.abs(np.asarray(sol.x)[:, 0] - lq_x(np.asarray(sol.t))).max()
            assert x_err < (1e-6 if method == "hermite_simpson" else 3e-3) * (10 / N) ** 2
    hs, tz = np.asarray(err["hermite_simpson"]), np.asarray(err["trapezoidal"])
    order_hs = np.log2(hs[:-1] / hs[1:])
    order_tz = np.log2(tz[:-1] / tz[1:])
    assert np.all(order_hs > 3.5), order_hs  # measured 4.00, 4.00
    assert np.all((order_tz > 1.5) & (order_tz < 2.5)), order_tz  # measured 1.94, 1.97
    assert np.all(hs < 1e-3 * tz)


# ---------------------------------------------------------------- batching, jit, vmap


def test_solve_batch_equals_separate_solves():
    p = _batch_params()
    batch = solved_batch()
    assert batch.cost.shape == (16,) and batch.x.shape == (16, 2 * N_SEG + 1, 2)
    np.testing.assert_array_equal(np.asarray(batch.status), RESULTS.converged)
    np.testing.assert_allclose(np.asarray(batch.cost), 12.0 * np.asarray(p["xf"]) ** 2, rtol=1e-6)
    for i in range(16):
        one = kdto.solve(BLOCK_P, _member(p, i), num_segments=N_SEG, solver=NEWTON)
        np.testing.assert_allclose(float(batch.cost[i]), float(one.cost), rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(float(batch.T[i]), float(one.T), rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(np.asarray(batch.x[i]), np.asarray(one.x), atol=1e-8)
        assert int(batch.status[i]) == int(one.status)


def test_batch_with_an_infeasible_member_leaves_the_others_unchanged():
    bad = 5
    p = _batch_params()
    assert float(p["xf"][bad]) > 3.0 / 4  # a bang-bang move with |u| <= 3 covers only 3/4
    p_bad = {"xf": p["xf"], "umax": p["umax"].at[bad].set(3.0)}
    good = solved_batch()
    mixed = kdto.solve_batch(BLOCK_P, p_bad, num_segments=N_SEG, solver=NEWTON)
    status = np.asarray(mixed.status)
    assert status[bad] != RESULTS.converged
    assert status[bad] in (RESULTS.max_iterations, RESULTS.infeasible, RESULTS.stalled)
    assert not bool(mixed.converged[bad])
    # ... and it shows: the defects stay open (measured 2.2e-3) with the controls at +-3.
    assert float(mixed.max_defect[bad]) > 1e-4
    others = np.arange(16) != bad
    np.testing.assert_array_equal(status[others], RESULTS.converged)
    for field in ("cost", "T", "x", "u"):
        np.testing.assert_allclose(
            np.asarray(getattr(mixed, field))[others],
            np.asarray(getattr(good, field))[others],
            rtol=1e-8,
            atol=1e-8,
            err_msg=field,
        )
    np.testing.assert_array_equal(
        np.asarray(mixed.iterations.outer)[others], np.asarray(good.iterations.outer)[others]
    )


def test_batch_map_mode_equals_vmap_with_per_member_iterations():
    """`solve_batch(..., batch="map")` (lax.map, each member stops on its own) returns what the
    vmapped batch returns, bad member included, with a shared and with a batched guess."""
    p = _batch_params()
    p_bad = {"xf": p["xf"], "umax": p["umax"].at[5].set(3.0)}
    g = kdto.Guess(T=jnp.linspace(1.0, 2.0, 16))
    for guess, batched in ((None, False), (g, True)):
        kw = dict(num_segments=N_SEG, guess=guess, guess_batched=batched)
        vm = kdto.solve_batch(BLOCK_P, p_bad, solver=NEWTON, **kw)
        mp = kdto.solve_batch(BLOCK_P, p_bad, solver=NEWTON, batch="map", **kw)
        np.testing.assert_array_equal(np.asarray(mp.status), np.asarray(vm.status))
        assert int(mp.status[5]) != RESULTS.converged
        np.testing.assert_array_equal(
            np.asarray(mp.iterations.outer), np.asarray(vm.iterations.outer)
        )
        for field in ("cost", "T", "x", "u"):
            np.testing.assert_allclose(
                np.asarray(getattr(mp, field)), np.asarray(getattr(vm, field)), rtol=1e-8, atol=1e-8
            )
    with pytest.raises(ValueError, match="batch must be 'vmap', 'map' or 'compact'; got 'pmap'"):
        kdto.solve_batch(BLOCK_P, p, num_segments=N_SEG, batch="pmap")


@pytest.mark.parametrize(
    "solver",
    [pytest.param(SOLVERS["al-newton"], marks=pytest.mark.slow), SOLVERS["ipm"]],
    ids=["al-newton", "ipm"],
)
def test_solve_stream_equals_solve_batch_member_by_member(solver, caplog):
    """`solve_stream` with fewer slots than members (finished slots refilled every `chunk`
    iterations, the last running ones moved to `tail_slots` slots) returns, in member order,
    what `solve_batch` returns: same statuses and iteration counts, the bad member included."""
    p = _batch_params()
    p_bad = {"xf": p["xf"], "umax": p["umax"].at[5].set(3.0)}
    # A batched guess under the interior point (refills copy each member's own guess).
    guess = kdto.Guess(T=jnp.ones(16)) if isinstance(solver, kdto.InteriorPoint) else None
    kw = dict(num_segments=N_SEG, solver=solver, guess=guess, guess_batched=guess is not None)
    ref = kdto.solve_batch(BLOCK_P, p_bad, **kw)
    seen = []
    with caplog.at_level(logging.INFO, logger="kdto"):
        st = kdto.solve_stream(
            BLOCK_P, p_bad, slots=3, chunk=2, tail_slots=2,
            progress=lambda k, n: seen.append((k, n)), **kw,
        )  # fmt: skip
    # The tail phase ran (the bad member runs longest, so it is among the last two).
    assert any("go on in 2 slots" in r.getMessage() for r in caplog.records)
    np.testing.assert_array_equal(np.asarray(st.status), np.asarray(ref.status))
    assert int(st.status[5]) != RESULTS.converged
    np.testing.assert_array_equal(np.asarray(st.iterations.outer), np.asarray(ref.iterations.outer))
    np.testing.assert_array_equal(np.asarray(st.iterations.inner), np.asarray(ref.iterations.inner))
    for field in ("cost", "T", "x", "u", "kkt_residual"):
        np.testing.assert_allclose(
            np.asarray(getattr(st, field)), np.asarray(getattr(ref, field)), rtol=1e-8, atol=1e-8
        )
    # Progress: called after each chunk, counting up to every member.
    assert seen[-1] == (16, 16) and len(seen) > 16 // 3
    assert all(a[0] <= b[0] for a, b in zip(seen, seen[1:], strict=False))


def test_solve_stream_of_another_size_compiles_no_solver_program(caplog):
    """The programs that run the solver see only slot-sized arrays, so a stream of 11 members
    after one of 7 (same slots) compiles only gathers, scatters and a concatenation; both
    reach the closed form J* = 12 xf^2.  (Sizes no other test streams, so the gathers at 11
    are compiled here and the log is not empty.)"""
    p = jax.tree_util.tree_map(lambda a: a[:11], _batch_params())
    kw = dict(num_segments=N_SEG, slots=3, chunk=2)
    first = kdto.solve_stream(BLOCK_P, jax.tree_util.tree_map(lambda a: a[:7], p), **kw)
    with jax.log_compiles(True), caplog.at_level(logging.WARNING, logger="jax"):
        sol = kdto.solve_stream(BLOCK_P, p, **kw)
    compiled = [r.getMessage() for r in caplog.records if "Compiling" in r.getMessage()]
    assert compiled, "the log of compiles is empty: the check below would pass vacuously"
    for name in ("_start", "_run_slots", "_refill", "_results"):
        assert not any(f"jit({name})" in m for m in compiled), name
    for s, xf in ((first, p["xf"][:7]), (sol, p["xf"])):
        assert bool(np.all(np.asarray(s.converged)))
        np.testing.assert_allclose(np.asarray(s.cost), 12 * np.asarray(xf) ** 2, rtol=1e-6)


def test_solve_stream_rejects_bad_arguments():
    p = _batch_params()
    with pytest.raises(ValueError, match="slots"):
        kdto.solve_stream(BLOCK_P, p, slots=0)
    for bad in (0, 2.5):
        with pytest.raises(
            ValueError, match=f"tail_slots must be None or an integer >= 1; got {bad}"
        ):
            kdto.solve_stream(BLOCK_P, p, tail_slots=bad)
    with pytest.raises(ValueError, match="cannot be traced"):
        jax.jit(lambda q: kdto.solve_stream(BLOCK_P, q, num_segments=N_SEG).cost)(p)
    with pytest.raises(ValueError, match="needs a guess"):
        kdto.solve_stream(BLOCK_P, p, guess_batched=True, num_segments=N_SEG)
    with pytest.raises(ValueError, match=r"fallbacks\[1\] must be a kdto solver.*got str"):
        kdto.solve_stream(BLOCK_P, p, fallbacks=(kdto.InteriorPoint(), "ipm"))
    with pytest.raises(ValueError, match="fallbacks must be a sequence of solvers"):
        kdto.solve_stream(BLOCK_P, p, fallbacks=kdto.InteriorPoint())


@pytest.mark.slow  # ~35 s idle (four stream compiles); the Restart test below stays fast
def test_solve_stream_fallbacks_rescue_failed_members_only():
    """`fallbacks`: the members the primary solver leaves unconverged (here: a 5-step limit)
        are re-solved by each fallback in turn from the same guess (the first, that same limit,
    rescues none).  A rescued member carries the
        solution `solve_batch` gives with the rescuing solver and the steps of every attempt; the
        converged members are the primary stream's, bit for bit; a member no fallback rescues
        (member 5, infeasible) keeps the primary's status."""
    k = 6
    p = _batch_params()
    p_bad = {"xf": p["xf"], "umax": p["umax"].at[5].set(3.0)}
    kw = dict(num_segments=N_SEG, slots=4, chunk=2)
    short, full = kdto.InteriorPoint(max_steps=k), kdto.InteriorPoint()
    ref = kdto.solve_batch(BLOCK_P, p_bad, num_segments=N_SEG, solver=full)
    plain = kdto.solve_stream(BLOCK_P, p_bad, solver=short, **kw)
    sol = kdto.solve_stream(BLOCK_P, p_bad, solver=short, fallbacks=(short, full), **kw)
    n_ref = np.asarray(ref.iterations.outer)
    failed = np.flatnonzero(~np.asarray(plain.converged))
    assert 5 in failed and 2 <= failed.size < 16 and np.all(n_ref[failed] >= k)
    rescued = failed[failed != 5]
    np.testing.assert_array_equal(np.asarray(sol.converged), np.arange(16) != 5)
    # Steps: k in the primary, k in the first fallback, then the full solve's own count.
    expected = n_ref + np.isin(np.arange(16), failed) * 2 * k
    np.testing.assert_array_equal(np.asarray(sol.iterations.outer), expected)
    for field in ("cost", "T", "x", "u", "kkt_residual"):
        got, want, first = (np.asarray(getattr(s, field)) for s in (sol, ref, plain))
        np.testing.assert_allclose(got[rescued], want[rescued], rtol=1e-8, atol=1e-8)
        ok = np.setdiff1d(np.arange(16), failed)
        np.testing.assert_array_equal(got[ok], first[ok])
        np.testing.assert_array_equal(got[5], first[5])
    assert int(sol.status[5]) == int(plain.status[5]) != RESULTS.converged


def test_solve_stream_restart_fallback_starts_from_the_failed_attempt():
    """`kdto.Restart(solver)`: the failed members start again from the primary's own solution;
    each rescued member is what `solve_batch` gives from that solution as a batched guess, and
    carries the primary's steps as well."""
    k = 6
    p = _batch_params()
    p_bad = {"xf": p["xf"], "umax": p["umax"].at[5].set(3.0)}
    kw = dict(num_segments=N_SEG, slots=4, chunk=2)
    short, full = kdto.InteriorPoint(max_steps=k), kdto.InteriorPoint()
    plain = kdto.solve_stream(BLOCK_P, p_bad, solver=short, **kw)
    sol = kdto.solve_stream(BLOCK_P, p_bad, solver=short, fallbacks=(kdto.Restart(full),), **kw)
    failed = np.flatnonzero(~np.asarray(plain.converged))
    take = lambda tree: jax.tree_util.tree_map(lambda a: a[failed], tree)
    ref = kdto.solve_batch(
        BLOCK_P, take(p_bad), num_segments=N_SEG, guess=take(plain), guess_batched=True,
        solver=full,
    )  # fmt: skip
    ok = np.asarray(ref.converged)
    assert ok.any()
    np.testing.assert_array_equal(np.asarray(sol.converged)[failed], ok)
    np.testing.assert_array_equal(
        np.asarray(sol.iterations.outer)[failed], k + np.asarray(ref.iterations.outer)
    )
    for field in ("cost", "T", "x", "u"):
        got, want = np.asarray(getattr(sol, field))[failed], np.asarray(getattr(ref, field))
        np.testing.assert_allclose(got[ok], want[ok], rtol=1e-8, atol=1e-8)
    with pytest.raises(ValueError, match="Restart.solver.: solver must be a kdto solver"):
        kdto.Restart("ipm")


def test_solve_batch_fallbacks_rescue_failed_members_only():
    """`solve_batch(fallbacks=...)`, as `solve_stream`'s: a `Restart` re-solves only the members
    the primary batch left unconverged (a 6-step limit), from the primary's own solution: each
    rescued member is `solve_batch` of the failed members from that solution, and carries the
    primary's steps as well; the converged members and the one no fallback rescues (member 5,
    infeasible) are the primary's, bit for bit."""
    k = 6
    p = _batch_params()
    p_bad = {"xf": p["xf"], "umax": p["umax"].at[5].set(3.0)}
    short, full = kdto.InteriorPoint(max_steps=k), kdto.InteriorPoint()
    plain = kdto.solve_batch(BLOCK_P, p_bad, num_segments=N_SEG, solver=short)
    sol = kdto.solve_batch(
        BLOCK_P, p_bad, num_segments=N_SEG, solver=short, fallbacks=(kdto.Restart(full),)
    )
    failed = np.flatnonzero(~np.asarray(plain.converged))
    assert 5 in failed and 2 <= failed.size < 16
    take = lambda tree: jax.tree_util.tree_map(lambda a: a[failed], tree)
    ref = kdto.solve_batch(
        BLOCK_P, take(p_bad), num_segments=N_SEG, guess=take(plain), guess_batched=True,
        solver=full,
    )  # fmt: skip
    np.testing.assert_array_equal(np.asarray(sol.converged), np.arange(16) != 5)
    np.testing.assert_array_equal(
        np.asarray(sol.iterations.outer)[failed], k + np.asarray(ref.iterations.outer)
    )
    rescued = np.asarray(ref.converged)
    kept = np.setdiff1d(np.arange(16), failed[rescued])
    for field in ("cost", "T", "x", "u", "status"):
        got, want, first = (np.asarray(getattr(s, field)) for s in (sol, ref, plain))
        np.testing.assert_array_equal(got[failed[rescued]], want[rescued])
        np.testing.assert_array_equal(got[kept], first[kept])
    np.testing.assert_allclose(
        np.asarray(sol.cost)[failed[rescued]], 12 * np.asarray(p["xf"])[failed[rescued]] ** 2,
        rtol=1e-5,
    )  # fmt: skip
    with pytest.raises(ValueError, match=r"fallbacks\[0\] must be a kdto solver.*got str"):
        kdto.solve_batch(BLOCK_P, p, fallbacks=("ipm",))
    with pytest.raises(ValueError, match="solve_batch: fallbacks .* cannot be traced"):
        fb = (kdto.Restart(full),)
        jax.jit(lambda q: kdto.solve_batch(BLOCK_P, q, num_segments=N_SEG, fallbacks=fb).cost)(p)


def test_batch_guess_shapes_are_checked():
    """A guess with a batch axis passed as a shared one, a batched guess whose axis does not
    match the batch, or guess_batched without a guess: a ValueError before anything compiles."""
    p = _batch_params()
    kw = dict(num_segments=N_SEG, solver=NEWTON)
    with pytest.raises(ValueError, match="guess_batched=True"):
        kdto.solve_batch(BLOCK_P, p, guess=kdto.Guess(T=jnp.ones(16)), **kw)
    with pytest.raises(ValueError, match="batch axis of size 16"):
        kdto.solve_batch(BLOCK_P, p, guess=kdto.Guess(T=jnp.ones(3)), guess_batched=True, **kw)
    with pytest.raises(ValueError, match="needs a guess"):
        kdto.solve_batch(BLOCK_P, p, guess_batched=True, **kw)
    with pytest.raises(ValueError, match="scalar"):
        kdto.solve(BLOCK_P, {k: v[0] for k, v in p.items()}, guess={"T": jnp.ones(2)}, **kw)


def test_solve_under_outer_jit_and_vmap_equals_eager_and_solve_batch():
    """`solve` with traced parameters: inside a user's `jax.jit` (validation is skipped for
    tracers) and under `jax.vmap` (one compile covers both)."""
    p = _batch_params()

    @jax.jit
    @jax.vmap
    def run(q):
        sol = kdto.solve(BLOCK_P, q, num_segments=N_SEG, solver=NEWTON)
        return sol.cost, sol.x, sol.status

    cost, x, status = (np.asarray(a) for a in run(p))
    batch = solved_batch()
    np.testing.assert_allclose(cost, np.asarray(batch.cost), rtol=1e-10)
    np.testing.assert_allclose(x, np.asarray(batch.x), atol=1e-10)
    np.testing.assert_array_equal(status, np.asarray(batch.status))
    for i in (0, 9):
        eager = kdto.solve(BLOCK_P, _member(p, i), num_segments=N_SEG, solver=NEWTON)
        assert int(eager.status) == RESULTS.converged
        np.testing.assert_allclose(cost[i], float(eager.cost), rtol=1e-8)
        np.testing.assert_allclose(x[i], np.asarray(eager.x), atol=1e-8)


# ---------------------------------------------------------------- warm start, refinement


def _total_iterations(sol):
    return int(sol.iterations.outer) + int(sol.iterations.inner)


@pytest.mark.parametrize("num_segments", [N_SEG, 20])
def test_warm_start_takes_fewer_iterations(num_segments):
    """From a previous `Solution` (interpolated onto the new mesh by its own method)."""
    first = solved("min_time", N_SEG)
    cold = solved("min_time", num_segments)
    warm = kdto.solve(MIN_TIME, num_segments=num_segments, guess=first, solver=NEWTON)
    assert int(cold.status) == int(warm.status) == RESULTS.converged
    assert _total_iterations(warm) < _total_iterations(cold)
    assert abs(float(warm.T) - MIN_TIME_T) < 1e-5
    np.testing.assert_allclose(float(warm.T), float(cold.T), atol=1e-5)
    np.testing.assert_allclose(np.asarray(warm.x), np.asarray(cold.x), atol=1e-4)


def test_solve_refined_bisects_where_the_error_is():
    tol = 1e-3
    sol, history = kdto.solve_refined(
        PULSE, num_segments=10, error_tol=tol, max_rounds=1, solver=NEWTON
    )
    assert len(history) == 2 and sol is history[-1]
    for h in history:
        assert int(h.status) == RESULTS.converged
        assert h.segment_error.shape == (h.num_segments, 1)
        assert np.all(np.asarray(h.segment_error) >= 0)
    for before, after in zip(history[:-1], history[1:], strict=True):
        mesh0, mesh1 = np.asarray(before.transcription.mesh), np.asarray(after.transcription.mesh)
        err = np.asarray(before.segment_error)[:, 0]
        over = np.flatnonzero(err > tol)
        assert over.size > 0
        # Exactly the segments over the tolerance were bisected, the rest kept.
        added = np.setdiff1d(mesh1, mesh0)
        np.testing.assert_allclose(
            np.sort(added), 0.5 * (mesh0[over] + mesh0[over + 1]), atol=1e-15
        )
        assert np.all(np.isin(mesh0, mesh1))
        # The large errors sit at the pulse, t = 1/2.
        assert np.all((mesh0[over] > 0.2) & (mesh0[over + 1] < 0.8))
        assert float(after.segment_error.max()) < 0.5 * float(before.segment_error.max())
    # The cost error falls with the refinement (measured 0.11 -> 6.9e-5).
    costs = [abs(float(h.cost) - PULSE_COST) for h in history]
    assert costs[0] > 1e-2 and costs[1] < 1e-3


def test_segment_error_vanishes_where_the_method_is_exact():
    sol = solved("block", solver=NEWTON_TIGHT)
    assert sol.segment_error.shape == (N_SEG, 2)
    # The block move is exact for Hermite-Simpson: no residual anywhere.
    assert float(sol.segment_error.max()) < 1e-8


# ---------------------------------------------------------------- continuous re-evaluation


def test_continuous_evaluation_of_hermite_simpson_block_move_is_exact():
    sol = solved("block", solver=NEWTON_TIGHT)
    ev = evaluate_continuous(BLOCK, {}, sol)
    assert bool(ev.success)
    np.testing.assert_allclose(np.asarray(ev.x_final), [1.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(float(ev.running_cost), BLOCK_COST, atol=1e-8)
    np.testing.assert_allclose(float(ev.cost), float(sol.cost), atol=1e-8)
    assert float(np.max(np.asarray(ev.state_error))) < 1e-9
    # Extra integrands: int 1 dt = T and int x dt = int (3t^2 - 2t^3) dt = 1/2.
    ev = evaluate_continuous(
        BLOCK,
        {},
        sol,
        integrands={"one": lambda t, x, u, p: 1.0 + 0 * t, "x": lambda t, x, u, p: x[0]},
    )
    np.testing.assert_allclose(float(ev.integrals["one"]), 1.0, atol=1e-10)
    np.testing.assert_allclose(float(ev.integrals["x"]), 0.5, atol=1e-9)


def test_continuous_evaluation_compiles_without_host_callbacks_so_it_is_cached():
    """JAX keeps no program with a host callback in its persistent compilation cache (diffrax's
    checks of traced save times were one: `eqx.error_if`), and then every process compiled the
    re-evaluation again.  The jitted re-evaluation has none, on a padded mesh too (its
    zero-width intervals are no-ops: the same end state as the unpadded mesh)."""
    sol = solved("block", solver=NEWTON_TIGHT)
    dyn, static = eqx.partition(sol, eqx.is_array)
    hlo = (
        jax.jit(lambda d: evaluate_continuous(BLOCK, {}, eqx.combine(d, static)))
        .lower(dyn)
        .as_text()
    )
    assert "callback" not in hlo
    padded = pad_solution(sol, sol.transcription.num_segments + 3)
    assert bool(jnp.any(padded.transcription.segment_pad()))
    ev = evaluate_continuous(BLOCK, {}, padded)
    assert bool(ev.success)
    np.testing.assert_allclose(np.asarray(ev.x_final), [1.0, 0.0], atol=1e-9)


def test_continuous_evaluation_reveals_the_trapezoidal_grid_error():
    """LQ (x' = u) with trapezoidal's piecewise-linear control: the re-simulated state is
    piecewise quadratic, x(s) = x_k + h (u_k s + (u_{k+1} - u_k) s^2 / 2), so the continuous
    cost int (x^2 + u^2) is exact with 3-point Gauss-Legendre per segment; the grid cost uses
    the trapezoid rule instead."""
    sol = solved("lq", 10, "trapezoidal", NEWTON_TIGHT)
    assert int(sol.status) == RESULTS.converged
    ev = evaluate_continuous(LQ, {}, sol)
    assert bool(ev.success)
    u = np.asarray(sol.u)[:, 0]
    h = np.diff(np.asarray(sol.t))
    gx, gw = np.polynomial.legendre.leggauss(3)
    gx, gw = 0.5 * (gx + 1), 0.5 * gw
    x, cost = 1.0, 0.0
    for k in range(h.size):
        du = u[k + 1] - u[k]
        us = u[k] + du * gx
        xs = x + h[k] * (u[k] * gx + 0.5 * du * gx**2)
        cost += h[k] * np.dot(gw, xs**2 + us**2)
        x = x + h[k] * (u[k] + 0.5 * du)
    np.testing.assert_allclose(float(ev.x_final[0]), x, atol=1e-10)
    np.testing.assert_allclose(float(ev.running_cost), cost, rtol=1e-10)
    # x' = u is integrated exactly by the trapezoidal defect: the states agree ...
    assert float(ev.state_error[0]) < 1e-9
    # ... but the cost does not: the grid quadrature misses a measurable amount (measured
    # 2.0e-3).  The re-simulated control is admissible for the continuous problem, so its
    # continuous cost cannot beat J* (measured 1.1e-4 above it, the grid cost 2.1e-3 above).
    assert abs(float(ev.cost) - float(sol.cost)) > 1e-3
    assert float(ev.cost) >= LQ_COST - 1e-12


# ---------------------------------------------------------------- status codes


def test_results_codes_are_distinct_ints_with_messages():
    codes = [int(r) for r in RESULTS]
    assert len(set(codes)) == len(codes) == 5
    assert RESULTS.converged == 0
    for r in RESULTS:
        assert isinstance(r.message, str) and r.message
        assert RESULTS.describe(np.int32(r)) == r.name


def test_tiny_iteration_budget_reports_max_iterations():
    sol = kdto.solve(BLOCK, num_segments=N_SEG, solver=ONE_OUTER)
    assert int(sol.status) == RESULTS.max_iterations
    assert not bool(sol.converged)
    assert int(sol.iterations.outer) == 1
    assert sol.status.dtype == jnp.int32
    assert "iteration limit" in sol.message()


def _sqrt_dynamics(t, x, u, p):
    return jnp.stack([jnp.sqrt(x[0]), u[0]])


NAN_OCP = OCP(
    dynamics=_sqrt_dynamics,
    running_cost=effort,
    x0=[-1.0, 0.0],
    xT=[1.0, 0.0],
    time_bounds=(1.0, 1.0),
    num_controls=1,
)


def test_nan_dynamics_report_diverged_without_raising():
    sol = kdto.solve(NAN_OCP, num_segments=10, solver=NEWTON)
    assert int(sol.status) == RESULTS.diverged
    assert not bool(sol.converged)
    assert "non-finite" in sol.message()


def test_problem_catalogue_is_consistent():
    """The closed forms used above, checked by quadrature independent of the solver."""
    t = np.linspace(0.0, 1.0, 20001)
    integ = lambda y: float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t)))
    np.testing.assert_allclose(integ(block_u(t) ** 2), BLOCK_COST, rtol=1e-7)
    xb = block_x(t)
    np.testing.assert_allclose(np.gradient(xb[:, 0], t)[1:-1], xb[1:-1, 1], atol=1e-6)
    u_path = np.where(t < 0.25, 38.4 * (0.25 - t), np.where(t > 0.75, -38.4 * (t - 0.75), 0.0))
    np.testing.assert_allclose(integ(u_path**2), BLOCK_PATH_COST, rtol=1e-6)
    v_path = np.concatenate([[0.0], np.cumsum(0.5 * (u_path[1:] + u_path[:-1]) * np.diff(t))])
    np.testing.assert_allclose(v_path.max(), 1.2, rtol=1e-6)
    np.testing.assert_allclose(integ(v_path), 1.0, rtol=1e-6)
    x = lq_x(t)
    xd = -np.sinh(1.0 - t) / np.cosh(1.0)
    np.testing.assert_allclose(np.gradient(x, t)[1:-1], xd[1:-1], atol=1e-6)
    np.testing.assert_allclose(integ(x**2 + xd**2), LQ_COST, rtol=1e-6)
    f = double_integrator(0.0, jnp.asarray([0.3, 0.4]), jnp.asarray([0.5]), {})
    np.testing.assert_allclose(np.asarray(f), [0.4, 0.5])
