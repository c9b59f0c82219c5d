"""Tests of the structured Newton machinery: the block-tridiagonal Cholesky (`kdto.solvers.linear`), the
stage-ordered Hessian of the collocation NLP (`CollocationNLP.newton_system`) against automatic
differentiation of the merit function, the shifted and restricted solves of `NewtonSystem`, and
the barrier Newton inner solver's interior iterates."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from problems import MIN_TIME, integrator

import kdto
from kdto import OCP, _nlp, _solve
from kdto._nlp import CollocationNLP, NewtonSystem
from kdto.solvers import auglag as _auglag
from kdto.solvers import barrier as _barrier
from kdto.solvers import base as _base
from kdto.solvers import linear as _banded
from kdto.solvers import newton as _newton

METHODS = ("trapezoidal", "hermite_simpson")


# ---------------------------------------------------------------- a problem with every term


def rich_dynamics(t, x, u, p):
    # Nonlinear in x and u, explicitly time-varying, so every block of the Hessian is non-zero.
    return jnp.stack(
        [x[1] + 0.2 * jnp.sin(t) * x[0], u[0] * jnp.cos(x[0]) - 0.3 * x[1] ** 2 + u[1]]
    )


def rich_running(t, x, u, p):
    return u[0] ** 2 + 0.5 * u[1] ** 2 + 0.1 * t * x[0] ** 2 + 0.2 * x[1] * u[0]


def rich_terminal(T, x0, xT, p):
    return T + (xT[1] - 0.3) ** 2 + 0.5 * T * xT[1] ** 2


def rich_path(t, x, u, p):
    return jnp.stack([x[1] - 1.5, u[0] ** 2 + x[0] * u[1] - 1.0])


def rich_boundary(T, x0, xT, p):
    # Couples the free final velocity with T only (x(0) is fixed), so no x(0)-x(T) cross block.
    return jnp.atleast_1d(xT[1] ** 3 + T * xT[1] - 0.2)


def _rich(time_bounds):
    return OCP(
        dynamics=rich_dynamics,
        running_cost=rich_running,
        terminal_cost=rich_terminal,
        path_constraints=rich_path,
        boundary_constraints=rich_boundary,
        x0=[0.0, 0.0],
        xT=[1.0, np.nan],  # final position fixed, final velocity free
        state_bounds=([-2.0, -3.0], [2.0, 3.0]),
        control_bounds=([-3.0, -1.0], [3.0, 1.0]),
        time_bounds=time_bounds,
    )


RICH_FREE = _rich((0.5, 4.0))
RICH_FIXED = _rich((2.0, 2.0))


@eqx.filter_jit  # (eagerly, the op-by-op dispatch of these few lines takes seconds)
def build_nlp(ocp, num_segments, method, p=None) -> CollocationNLP:
    """The scaled NLP exactly as `kdto._solve._solve_impl` builds it for a cold start."""
    p = {} if p is None else p
    dtype = jnp.float64
    tr = _solve._transcription(num_segments, method, None, dtype)
    r = ocp.resolve(p, dtype)
    X0, U0, T0 = _solve._initial_guess(ocp, r, tr, None)
    T0 = jnp.clip(T0, r.T_min, r.T_max)
    scaling = _nlp._scaling(ocp, r, tr, X0, U0, T0, p, _solve._Setup(solver=None))
    nlp = CollocationNLP(ocp, tr, r, scaling, p, jnp.zeros(0, dtype), jnp.zeros(0, dtype))
    lo, hi = _nlp._bounds(nlp)
    return eqx.tree_at(lambda a: (a.lower, a.upper), nlp, (lo, hi))


@pytest.mark.parametrize("weight", [1.0, 1e5])
def test_objective_is_divided_by_ipopts_gradient_scale(weight):
    """The objective is divided by max(1, |grad f|_inf / 100), the gradient taken at the guess
    in the NLP's own (scaled) variables: IPOPT's gradient-based scaling.  Checked against
    jax.grad of the scaled NLP's objective (times its scale) through `pack` and `evaluate`, with
    the eliminated boundary entries left out.  The value-based rule this replaced (divide by
    |f(guess)|) gives 1e5 for the heavy objective, not ~1e5 * |grad| / 100."""
    ocp = OCP(  # the catalogue's LQ with its cost weighted
        dynamics=integrator,
        running_cost=lambda t, x, u, p: weight * (x[0] ** 2 + u[0] ** 2),
        x0=[1.0],
        xT=None,
        time_bounds=(1.0, 1.0),
        num_controls=1,
    )
    nlp = build_nlp(ocp, 8, "hermite_simpson")
    tr = nlp.tr
    _, z0 = _solve._prepare(ocp, {}, None, tr, _solve._Setup(solver=None))
    fixed = np.asarray(nlp.fixed_mask()).ravel()  # (a free T, if any, comes after)
    free = ~np.pad(fixed, (0, z0.size - fixed.size))
    grad = jax.grad(lambda z: nlp.evaluate(z)[0] * nlp.s.f_scale)(z0)
    g_max = np.max(np.abs(np.asarray(grad)[free]))
    assert (g_max > 100) == (weight > 1)
    np.testing.assert_allclose(float(nlp.s.f_scale), max(1.0, g_max / 100), rtol=1e-12)


def interior_z(nlp, rng, margin=0.1):
    """A random point strictly inside the box (the merit clips z to the box, so outside it the
    AD Hessian and the structured one legitimately differ)."""
    lo, hi = np.asarray(nlp.lower), np.asarray(nlp.upper)
    # Unbounded sides get a unit-width stand-in box next to the finite one (or around 0).
    lo_f = np.where(np.isfinite(lo), lo, np.where(np.isfinite(hi), hi - 2.0, -1.0))
    hi_f = np.where(np.isfinite(hi), hi, lo_f + 2.0)
    w = hi_f - lo_f
    return jnp.asarray(rng.uniform(lo_f + margin * w, hi_f - margin * w))


def fixed_stage_mask(nlp):
    """The fixed boundary components, in stage order (T last when free)."""
    fixed = np.zeros((nlp.M, nlp.n + nlp.m), bool)
    fixed[:, : nlp.n] = nlp.fixed_mask()
    fixed = fixed.ravel()
    return np.append(fixed, False) if nlp.free_time else fixed


@eqx.filter_jit
def evaluate(nlp, z):
    return nlp.evaluate(z)


def random_multipliers(nlp, z, rng):
    _, c, g = evaluate(nlp, z)
    nz = z.size
    return _base.KKTMultipliers(
        lam=jnp.asarray(rng.normal(size=c.size)),
        nu=jnp.asarray(rng.uniform(0.0, 2.0, g.size)),
        # Large enough that some bound terms are active at mu = 10 (nu + mu (l - z) > 0).
        nu_lo=jnp.asarray(rng.uniform(0.0, 10.0, nz)),
        nu_hi=jnp.asarray(rng.uniform(0.0, 10.0, nz)),
    )


def stage_permutation(nlp):
    """perm[k] = index in z of entry k of the stage-ordered vector ((x_j, u_j) per point, T)."""
    M, n, m = nlp.M, nlp.n, nlp.m
    j = np.arange(M)[:, None]
    xi = j * n + np.arange(n)[None]
    ui = M * n + j * m + np.arange(m)[None]
    perm = np.concatenate([xi, ui], axis=1).ravel()
    if nlp.free_time:
        perm = np.append(perm, M * (n + m))
    return perm


_dense = eqx.filter_jit(lambda system: system.dense())
_solve_system = eqx.filter_jit(
    lambda system, rZ, rT, delta, frozen: system.solve(rZ, rT, delta, frozen)
)
_restricted = eqx.filter_jit(lambda system, *args: system.restricted(*args))


def _shift_for(H):
    """A shift that makes the (indefinite) matrix positive definite, but not by much."""
    return max(0.0, -np.linalg.eigvalsh(H).min()) + 0.5


# ---------------------------------------------------------------- (a) block-tridiagonal Cholesky


def random_spd_blocks(rng, K, b):
    """Random block-tridiagonal SPD matrix: B B^T for a block-bidiagonal B (B B^T is
    block-tridiagonal and positive definite), with a dominant diagonal so it is well
    conditioned and the comparison tests the algorithm, not the rounding."""
    Bd = rng.normal(size=(K, b, b)) + (2.0 * np.sqrt(b) + 1.0) * np.eye(b)
    Bs = rng.normal(size=(K - 1, b, b)) / np.sqrt(b)
    D = np.einsum("kij,klj->kil", Bd, Bd)
    D[1:] += np.einsum("kij,klj->kil", Bs, Bs)
    E = np.einsum("kij,klj->kil", Bs, Bd[:-1])  # H[k+1, k] = Bs_k Bd_k^T
    return D, E


@pytest.mark.parametrize("K, b", [(1, 3), (2, 1), (9, 5)])
def test_banded_cholesky_matches_dense_solve(K, b):
    rng = np.random.default_rng(K * 10 + b)
    D, E = random_spd_blocks(rng, K, b)
    H = np.asarray(_banded.dense(jnp.asarray(D), jnp.asarray(E)))
    np.testing.assert_allclose(H, H.T, atol=0)
    assert np.linalg.eigvalsh(H).min() > 0 and np.linalg.cond(H) < 1e4
    L, F = _banded.factor(jnp.asarray(D), jnp.asarray(E))
    r = rng.normal(size=(K, b))
    x = np.asarray(_banded.solve(L, F, jnp.asarray(r)))
    x_ref = np.linalg.solve(H, r.ravel()).reshape(K, b)
    np.testing.assert_allclose(x, x_ref, rtol=1e-10, atol=1e-12 * np.abs(x_ref).max())
    # Several right-hand sides at once.
    R = rng.normal(size=(K, b, 3))
    X = np.asarray(_banded.solve(L, F, jnp.asarray(R)))
    X_ref = np.linalg.solve(H, R.reshape(K * b, 3)).reshape(K, b, 3)
    np.testing.assert_allclose(X, X_ref, rtol=1e-10, atol=1e-12 * np.abs(X_ref).max())
    # matvec is the same matrix.
    np.testing.assert_allclose(
        np.asarray(_banded.matvec(jnp.asarray(D), jnp.asarray(E), jnp.asarray(x))).ravel(),
        r.ravel(),
        atol=1e-10,
    )


def test_banded_factor_of_indefinite_matrix_is_not_finite():
    """The callers detect a non-positive-definite matrix by a non-finite factor."""
    rng = np.random.default_rng(3)
    D, E = random_spd_blocks(rng, 4, 2)
    D[2] -= 100.0 * np.eye(2)
    L, _ = _banded.factor(jnp.asarray(D), jnp.asarray(E))
    assert not np.all(np.isfinite(np.asarray(L)))


@pytest.mark.parametrize("inverse", [False, True], ids=["substitution", "inverse_blocks"])
@pytest.mark.parametrize("K", [1, 2, 3, 6, 7, 8, 51])
def test_cyclic_reduction_matches_dense_solve_and_the_scan(K, inverse):
    """Block cyclic reduction (`kdto.CyclicReduction()`) solves the same system
    as the dense solve and the scan, for odd and even block counts (its levels pad an odd
    tail), one and several right-hand sides; 51 is the 50-segment Hermite-Simpson size.
    `inverse` (`CyclicReduction(inverse_blocks=True)`): the factors' inverses, and products
    with them, in place of the substitutions."""
    b = 4
    rng = np.random.default_rng(K)
    D, E = random_spd_blocks(rng, K, b)
    H = np.asarray(_banded.dense(jnp.asarray(D), jnp.asarray(E)))
    levels, root = _banded.cyclic_factor(jnp.asarray(D), jnp.asarray(E), inverse=inverse)
    assert len(levels) == int(np.ceil(np.log2(K)))
    if inverse and K > 1:  # the first level keeps the inverses of its Cholesky factors
        Lo = np.linalg.cholesky(D[1::2])
        eye = np.broadcast_to(np.eye(b), Lo.shape)
        np.testing.assert_allclose(np.asarray(levels[0][0]) @ Lo, eye, atol=1e-12)
    R = rng.normal(size=(K, b, 2))
    X = np.asarray(_banded.cyclic_solve(levels, root, jnp.asarray(R), inverse=inverse))
    X_ref = np.linalg.solve(H, R.reshape(K * b, 2)).reshape(K, b, 2)
    np.testing.assert_allclose(X, X_ref, rtol=1e-10, atol=1e-12 * np.abs(X_ref).max())
    x = np.asarray(_banded.cyclic_solve(levels, root, jnp.asarray(R[..., 0]), inverse=inverse))
    np.testing.assert_allclose(x, X_ref[..., 0], rtol=1e-10, atol=1e-12 * np.abs(X_ref).max())
    if K > 1:
        L, F = _banded.factor(jnp.asarray(D), jnp.asarray(E))
        xs = np.asarray(_banded.solve(L, F, jnp.asarray(R)))
        np.testing.assert_allclose(X, xs, rtol=1e-10, atol=1e-12 * np.abs(xs).max())
    # an indefinite block shows up as a non-finite solve, as with the scan
    D[K // 2] -= 100.0 * np.eye(b)
    levels, root = _banded.cyclic_factor(jnp.asarray(D), jnp.asarray(E), inverse=inverse)
    bad = _banded.cyclic_solve(levels, root, jnp.asarray(R), inverse=inverse)
    assert not np.all(np.isfinite(np.asarray(bad)))


def test_cyclic_reduction_inverse_blocks_is_as_accurate_as_substitution_when_ill_conditioned():
    """`CyclicReduction(inverse_blocks=True)` multiplies by explicit inverses of the Cholesky
    blocks, whose rounding grows with their condition number where a substitution's does not.
    On block-tridiagonal matrices shaped like the condensed KKT matrix (a small SPD part plus
    a large penalty on coupling rows, condition numbers 3e5 to 3e13), its solve's error
    against an accurate dense solve stays within 3x the substitution's."""
    rng = np.random.default_rng(5)
    K, b = 51, 6
    n = K * b
    conds = []
    for scale in (1e2, 1e6, 1e10):
        M, G = np.zeros((n, n)), np.zeros((n, n))
        for k in range(K):
            i = slice(k * b, (k + 1) * b)
            M[i, i] = rng.normal(size=(b, b)) + 3 * np.eye(b)
            if k + 1 < K:  # half the rows of each block couple it to the next (defect-like)
                j = slice((k + 1) * b, (k + 2) * b)
                G[k * b : k * b + b // 2, i] = rng.normal(size=(b // 2, b))
                G[k * b : k * b + b // 2, j] = -rng.normal(size=(b // 2, b))
        H = 1e-2 * M.T @ M + scale * G.T @ G
        D = np.stack([H[k * b : (k + 1) * b, k * b : (k + 1) * b] for k in range(K)])
        E = np.stack([H[(k + 1) * b : (k + 2) * b, k * b : (k + 1) * b] for k in range(K - 1)])
        r = rng.normal(size=n)
        x_ref = np.linalg.solve(H, r)
        x_ref = x_ref + np.linalg.solve(H, r - H @ x_ref)  # one refinement step
        errs = []
        for solver in (kdto.CyclicReduction(), kdto.CyclicReduction(inverse_blocks=True)):
            x = solver.compute(
                solver.init(jnp.asarray(D), jnp.asarray(E)), jnp.asarray(r.reshape(K, b))
            )
            errs.append(np.linalg.norm(np.asarray(x).ravel() - x_ref) / np.linalg.norm(x_ref))
        conds.append(np.linalg.cond(H))
        assert errs[1] <= 3 * errs[0] + 1e-15, (scale, conds[-1], errs)
    assert conds[0] < 1e6 and conds[-1] > 1e13  # the range the docstring claims


@pytest.mark.parametrize("K", [1, 2, 7, 8, 51])
@pytest.mark.parametrize(
    "linear_solver",
    [kdto.BlockCholesky(), kdto.CyclicReduction(), kdto.CyclicReduction(inverse_blocks=True)],
    ids=["BlockCholesky", "CyclicReduction", "CyclicReduction-inverse_blocks"],
)
def test_linear_solver_objects_match_dense_solve(linear_solver, K):
    """The linear-solver objects the Newton-type solvers take (`InteriorPoint(linear_solver=)`,
    `BarrierNewton(linear_solver=)`): `state = init(D, E)` factors, `compute(state, r)` solves,
    for one and several right-hand sides, the same answer as `numpy.linalg.solve` on the dense
    matrix to rounding; an indefinite matrix gives a non-finite solve."""
    assert isinstance(linear_solver, kdto.solvers.AbstractLinearSolver)
    b = 3
    rng = np.random.default_rng(100 + K)
    D, E = random_spd_blocks(rng, K, b)
    H = np.asarray(_banded.dense(jnp.asarray(D), jnp.asarray(E)))
    assert np.linalg.eigvalsh(H).min() > 0 and np.linalg.cond(H) < 1e4
    state = jax.jit(linear_solver.init)(jnp.asarray(D), jnp.asarray(E))
    compute = jax.jit(linear_solver.compute)
    r = rng.normal(size=(K, b))
    x = np.asarray(compute(state, jnp.asarray(r)))
    x_ref = np.linalg.solve(H, r.ravel()).reshape(K, b)
    np.testing.assert_allclose(x, x_ref, rtol=1e-10, atol=1e-12 * np.abs(x_ref).max())
    R = rng.normal(size=(K, b, 3))
    X = np.asarray(compute(state, jnp.asarray(R)))
    X_ref = np.linalg.solve(H, R.reshape(K * b, 3)).reshape(K, b, 3)
    np.testing.assert_allclose(X, X_ref, rtol=1e-10, atol=1e-12 * np.abs(X_ref).max())
    # The same factor is reused: a second solve with it equals a fresh factor's.
    state2 = linear_solver.init(jnp.asarray(D), jnp.asarray(E))
    np.testing.assert_allclose(np.asarray(linear_solver.compute(state2, jnp.asarray(r))), x,
                               rtol=1e-13, atol=1e-15)  # fmt: skip
    D[K // 2] -= 100.0 * np.eye(b)
    bad = linear_solver.compute(linear_solver.init(jnp.asarray(D), jnp.asarray(E)), jnp.asarray(r))
    assert not np.all(np.isfinite(np.asarray(bad)))


# ---------------------------------------------------------------- (b) structured Hessian == AD


@pytest.mark.parametrize(
    "ocp, method",
    [(RICH_FREE, "trapezoidal"), (RICH_FREE, "hermite_simpson"), (RICH_FIXED, "hermite_simpson")],
    ids=["free_time-trapezoidal", "free_time-hermite_simpson", "fixed_time-hermite_simpson"],
)
def test_newton_system_equals_ad_hessian_of_merit(ocp, method):
    nlp = build_nlp(ocp, 4, method)
    rng = np.random.default_rng(7 if method == "trapezoidal" else 8)
    z = interior_z(nlp, rng)
    mult = random_multipliers(nlp, z, rng)
    mu = 10.0

    @eqx.filter_jit
    def both(v):
        system = nlp.newton_system(v, mult, mu)
        return jax.hessian(lambda w: _auglag.merit(nlp, w, mult, mu))(v), system.dense(), system

    H_ad, H_st, system = both(z)
    H_ad, H_st = np.asarray(H_ad), np.asarray(H_st)
    # The structured solve of this (indefinite, so shifted) system agrees with the dense one.
    H_full = H_st if nlp.free_time else H_st[:-1, :-1]
    delta = _shift_for(H_full)
    rZ, rT = rng.normal(size=(nlp.M, nlp.n + nlp.m)), rng.normal()
    xZ, xT = _solve_system(system, jnp.asarray(rZ), jnp.asarray(rT), delta, False)
    rhs = np.append(rZ.ravel(), rT) if nlp.free_time else rZ.ravel()
    ref = np.linalg.solve(H_full + delta * np.eye(H_full.shape[0]), rhs)
    x = np.append(np.asarray(xZ).ravel(), float(xT)) if nlp.free_time else np.asarray(xZ).ravel()
    np.testing.assert_allclose(x, ref, rtol=1e-8, atol=1e-10 * np.abs(ref).max())

    perm = stage_permutation(nlp)
    H_ad = H_ad[np.ix_(perm, perm)]
    fixed = fixed_stage_mask(nlp)
    if not nlp.free_time:
        # Without a free final time the border row and column are empty.
        np.testing.assert_array_equal(H_st[-1], 0.0)
        np.testing.assert_array_equal(H_st[:, -1], 0.0)
        H_st = H_st[:-1, :-1]
    # The merit overwrites the fixed boundary components: zero rows and columns in the AD
    # Hessian; the structured one puts 1 on their diagonal (and nothing else).
    assert fixed.sum() == 3
    np.testing.assert_array_equal(H_ad[fixed], 0.0)
    np.testing.assert_array_equal(H_st[fixed][:, ~fixed], 0.0)
    np.testing.assert_array_equal(H_st[np.ix_(fixed, fixed)], np.eye(fixed.sum()))
    free = ~fixed
    A, B = H_ad[np.ix_(free, free)], H_st[np.ix_(free, free)]
    scale = np.abs(A).max()
    assert scale > 1.0
    np.testing.assert_allclose(B, A, rtol=0, atol=1e-10 * scale)
    if nlp.free_time:
        # The border for T is populated (a dropped T coupling would be noticed).
        assert np.abs(A[-1, :-1]).max() > 1e-3
    # Bound terms actually active somewhere (the diagonal contribution mu).
    lo, hi = _base.bound_gaps(nlp, z)
    active = (mult.nu_lo + mu * lo > 0) | (mult.nu_hi + mu * hi > 0)
    assert 0 < int(np.sum(active)) < z.size


# ---------------------------------------------------------------- (c) shifted / restricted solves


def random_newton_system(rng, M, s, hermite, free_time, linear_solver=None):
    P = rng.normal(size=(M, s, s))
    P = P + np.swapaxes(P, 1, 2)
    Q = rng.normal(size=(M - 1, s, s))
    R2 = np.zeros((M - 2, s, s))
    if hermite:
        # Hermite-Simpson couples the two nodes of a segment (points 2k, 2k+2), never two
        # midpoints: only the even second-sub-diagonal blocks exist.
        R2[0::2] = rng.normal(size=R2[0::2].shape)
    C = rng.normal(size=(M, s)) if free_time else np.zeros((M, s))
    D = rng.normal() if free_time else 0.0
    return NewtonSystem(
        P=jnp.asarray(P),
        Q=jnp.asarray(Q),
        R2=jnp.asarray(R2),
        C=jnp.asarray(C),
        D=jnp.asarray(D),
        hermite=hermite,
        free_time=free_time,
        linear_solver=linear_solver or kdto.BlockCholesky(),
    )


@pytest.mark.parametrize(
    "linear_solver", [kdto.BlockCholesky(), kdto.CyclicReduction()], ids=lambda s: type(s).__name__
)
@pytest.mark.parametrize("free_time", [True, False], ids=["border", "no_border"])
@pytest.mark.parametrize("hermite, M", [(False, 6), (True, 9)])
def test_newton_system_shifted_solve_matches_dense(hermite, M, free_time, linear_solver):
    rng = np.random.default_rng(M + 100 * hermite + 1000 * free_time)
    s = 3
    sys_ = random_newton_system(rng, M, s, hermite, free_time, linear_solver)
    H = np.asarray(_dense(sys_))
    np.testing.assert_allclose(H, H.T, atol=0)
    if not free_time:
        H = H[:-1, :-1]
    delta = _shift_for(H)
    rZ = rng.normal(size=(M, s))
    rT = rng.normal()
    xZ, xT = _solve_system(sys_, jnp.asarray(rZ), jnp.asarray(rT), delta, False)
    rhs = np.append(rZ.ravel(), rT) if free_time else rZ.ravel()
    ref = np.linalg.solve(H + delta * np.eye(H.shape[0]), rhs)
    np.testing.assert_allclose(np.asarray(xZ).ravel(), ref[: M * s], rtol=1e-9, atol=1e-11)
    if free_time:
        np.testing.assert_allclose(float(xT), ref[-1], rtol=1e-9, atol=1e-11)
        # `frozen` holds T: the stage block alone is solved.
        xZ, xT = _solve_system(sys_, jnp.asarray(rZ), jnp.asarray(rT), delta, True)
        Hz = H[:-1, :-1] + delta * np.eye(M * s)
        ref = np.linalg.solve(Hz, rZ.ravel())
        assert float(xT) == 0.0
        np.testing.assert_allclose(np.asarray(xZ).ravel(), ref, rtol=1e-9, atol=1e-11)
    else:
        assert float(xT) == 0.0


@pytest.mark.parametrize("hermite, M", [(False, 6), (True, 9)])
def test_restricted_system_removes_the_active_variables(hermite, M):
    rng = np.random.default_rng(5 + hermite)
    s = 3
    sys_ = random_newton_system(rng, M, s, hermite, True)
    active_Z = rng.uniform(size=(M, s)) < 0.3
    diag_Z = rng.uniform(1.0, 2.0, (M, s))
    for active_T in (False, True):
        diag_T = 1.7
        res = _restricted(sys_, jnp.asarray(active_Z), active_T, jnp.asarray(diag_Z), diag_T)
        H = np.asarray(_dense(sys_))
        act = np.append(active_Z.ravel(), active_T)
        dg = np.append(diag_Z.ravel(), diag_T)
        Hr = H.copy()
        Hr[act, :] = 0.0
        Hr[:, act] = 0.0
        Hr[act, act] = dg[act]
        np.testing.assert_allclose(np.asarray(_dense(res)), Hr, atol=1e-15)
        delta = _shift_for(Hr)
        rZ, rT = rng.normal(size=(M, s)), rng.normal()
        xZ, xT = _solve_system(res, jnp.asarray(rZ), jnp.asarray(rT), delta, False)
        ref = np.linalg.solve(Hr + delta * np.eye(M * s + 1), np.append(rZ.ravel(), rT))
        x = np.append(np.asarray(xZ).ravel(), float(xT))
        np.testing.assert_allclose(x, ref, rtol=1e-9, atol=1e-11)
        # Removed variables decouple: x_i = r_i / (diag_i + delta).
        np.testing.assert_allclose(
            x[act], np.append(rZ.ravel(), rT)[act] / (dg[act] + delta), rtol=1e-12
        )


# ---------------------------------------------------------------- (d) barrier Newton stays inside


def test_barrier_newton_iterates_stay_strictly_inside_the_bounds():
    """On the minimum-time double integrator the optimal control sits on its bounds (bang-bang);
    every barrier-Newton iterate must nevertheless stay strictly inside the box."""
    nlp = build_nlp(MIN_TIME, 10, "hermite_simpson")
    z0 = eqx.filter_jit(
        lambda nlp: nlp.pack(*_solve._initial_guess(MIN_TIME, nlp.r, nlp.tr, None))
    )(nlp)
    _, c, g = evaluate(nlp, z0)
    mult = _base.KKTMultipliers(
        lam=jnp.zeros_like(c),
        nu=jnp.zeros_like(g),
        nu_lo=jnp.zeros_like(z0),
        nu_hi=jnp.zeros_like(z0),
    )
    mu = 1e3
    fun = lambda v: _auglag.merit(nlp, v, mult, mu, bound_terms=False)

    @jax.jit
    def run(k, beta):
        return _newton.barrier_newton(nlp, fun, z0, 1e-12, mult, mu, beta, k)

    lo, hi = np.asarray(nlp.lower), np.asarray(nlp.upper)
    flo, fhi = np.isfinite(lo), np.isfinite(hi)
    assert flo.sum() > 0 and fhi.sum() > 0
    u_idx = np.arange(nlp.M * nlp.n, nlp.M * (nlp.n + nlp.m))
    closest = np.inf
    for beta in (1e-1, 1e-4, 1e-8):
        values = []
        for k in (1, 2, 3, 5, 10, 30):
            res = run(k, beta)
            values.append(float(res.value))
            z = np.asarray(res.z)
            assert np.all(np.isfinite(z))
            assert np.all(z[flo] > lo[flo]) and np.all(z[fhi] < hi[fhi]), (beta, k)
            nu_lo, nu_hi = (np.asarray(a) for a in res.nu)
            assert np.all(nu_lo[flo] > 0) and np.all(nu_hi[fhi] > 0)
            closest = min(closest, np.min(np.minimum(z[u_idx] - lo[u_idx], hi[u_idx] - z[u_idx])))
        # Each accepted step decreases the barrier merit (Armijo), a rejected one keeps it.
        assert np.all(np.diff(values) <= 1e-12 * np.abs(values[:-1])), values
        assert values[-1] < values[0]
    # The controls did press against their bounds (so the test exercised the boundary rule).
    assert closest < 1e-2


def test_interior_point_moves_inside_and_pins_equal_bounds():
    lo = jnp.asarray([0.0, -jnp.inf, 1.0, 2.0, -1.0])
    hi = jnp.asarray([1.0, 0.0, jnp.inf, 2.0, 1.0])
    z = jnp.asarray([-5.0, 3.0, 0.0, 7.0, 0.3])
    out = np.asarray(_barrier.interior_point(z, lo, hi))
    assert 0 < out[0] < 1 and out[1] < 0 and out[2] > 1
    assert out[3] == 2.0  # equal bounds: pinned at the common value
    assert out[4] == 0.3  # already inside by more than the push
