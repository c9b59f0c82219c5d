"""The stage-wise factorization of the augmented KKT system (`kdto.Riccati()`,
`kdto/solvers/riccati.py`): against the dense solve of random systems with both transcriptions'
block structure, its inertia test against the dense matrix's eigenvalues, and on the NLP the
limit of the condensed step as the condensing weight grows."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from problems import BLOCK, BLOCK_P, CATALOGUE, MIN_TIME

import kdto
from kdto._nlp import NewtonSystem
from kdto._solve import _build_nlp, _cast, _lowered, _prepare, _Setup, _transcription
from kdto.solvers.riccati import KKTBlocks, tail_segments


def random_kkt(rng, N, n, m, npts, free_time, tail=1, fixed_end=0, indefinite=0.0):
    """A random `KKTBlocks`: Hermite-Simpson (`npts` = 3) or trapezoidal (2) structure, point
    blocks P = A A^T / 10 + 0.01 I - `indefinite` e_0 e_0^T, a Gaussian defect Jacobian, the
    first `fixed_end` states of the last point removed (as fixed components of x(T) are)."""
    s, M, r = n + m, (npts - 1) * N + 1, (npts - 1) * n
    A = rng.normal(size=(M, s, s))
    P = np.einsum("kij,klj->kil", A, A) / 10 + 0.01 * np.eye(s)
    P[:, 0, 0] -= indefinite
    J = rng.normal(size=(N, r, npts * s + 1))
    k = np.arange(N)
    sp = np.stack([(npts - 1) * k + p for p in range(npts)], 1)
    C = rng.normal(size=(M, s))
    D = 50.0 + np.sum(C**2)
    if not free_time:
        C[:], J[:, :, -1], D = 0.0, 0.0, 0.0
    sys_ = KKTBlocks(
        P=jnp.asarray(P), C=jnp.asarray(C), D=jnp.asarray(D), J=jnp.asarray(J), pad=None,
        sp=tuple(map(tuple, sp.tolist())), tail=tail, free_time=free_time,
    )  # fmt: skip
    if fixed_end:
        act = np.zeros((M, s), bool)
        act[-1, :fixed_end] = True
        sys_ = sys_.restricted(jnp.asarray(act), False, jnp.ones((M, s)), 1.0)
    return sys_


def dense_shifted(sys_, delta):
    """The dense matrix with delta on its primal diagonal (T's too), T's row dropped when fixed."""
    K = sys_.dense()
    M, s, _ = sys_.P.shape
    K[: M * s, : M * s] += delta * np.eye(M * s)
    if not sys_.free_time:
        return K[:-1, :-1]
    K[-1, -1] += delta
    return K


_factor = eqx.filter_jit(lambda sys_, delta: sys_.factor(delta))
_solve = eqx.filter_jit(lambda fac, rZ, ry, rT: fac.solve(rZ, ry, rT))


@pytest.mark.parametrize(
    "npts, free_time, N, tail, fixed_end",
    [(3, True, 6, 1, 0), (2, True, 5, 2, 3), (3, False, 5, 2, 3), (2, False, 1, 1, 0),
     (3, True, 4, 4, 0)],
    ids=["hermite_simpson-border", "trapezoidal-fixed_end-border",
         "hermite_simpson-fixed_end", "trapezoidal-one_segment", "hermite_simpson-one_block"],
)  # fmt: skip
def test_factor_solves_the_augmented_system_like_the_dense_solve(
    npts, free_time, N, tail, fixed_end
):
    """`KKTBlocks.factor(delta).solve` equals `numpy.linalg.solve` on the dense augmented
    matrix wherever the factor exists, and the factor exists exactly when the matrix has the
    correct inertia (as many negative eigenvalues as defect rows): both directions, over random
    systems that are indefinite in the primal part."""
    n, m = 3, 2
    seen = set()
    for seed in range(6):
        rng = np.random.default_rng(seed + 10 * N + 100 * npts + 1000 * free_time)
        sys_ = random_kkt(rng, N, n, m, npts, free_time, tail, fixed_end, indefinite=0.4)
        delta = 0.05 * seed
        K = dense_shifted(sys_, delta)
        negatives = int(np.sum(np.linalg.eigvalsh(K) < 0))
        correct = negatives == sys_.J.shape[0] * sys_.J.shape[1]
        fac = _factor(sys_, delta)
        assert bool(fac.ok()) == correct, (seed, negatives)
        seen.add(correct)
        if not correct:
            continue
        M, s, _ = sys_.P.shape
        rZ = rng.normal(size=(M, s))
        ry = rng.normal(size=sys_.J.shape[:2])
        rT = rng.normal()
        xZ, y, xT = _solve(fac, jnp.asarray(rZ), jnp.asarray(ry), jnp.asarray(rT))
        rhs = np.concatenate([rZ.ravel(), ry.ravel()] + ([[rT]] if free_time else []))
        ref = np.linalg.solve(K, rhs)
        got = np.concatenate(
            [np.asarray(xZ).ravel(), np.asarray(y).ravel()] + ([[float(xT)]] if free_time else [])
        )
        np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-9 * np.abs(ref).max())
        if not free_time:
            assert float(xT) == 0.0
    # Both directions of the inertia test, and the solve, were exercised.
    assert seen == {True, False}, f"only {'correct' if True in seen else 'wrong'} inertia seen"


def test_several_right_hand_sides_and_a_held_final_time():
    """`solve_banded` with a (M, s, k) right-hand side equals k single solves; `frozen` drops
    the final time's row and column."""
    rng = np.random.default_rng(3)
    # The first random system with the correct inertia (the test above: then the factor exists).
    sys_ = random_kkt(rng, 5, 3, 2, 3, True)
    while int(np.sum(np.linalg.eigvalsh(dense_shifted(sys_, 0.0)) < 0)) != 5 * 6:
        sys_ = random_kkt(rng, 5, 3, 2, 3, True)
    fac = _factor(sys_, 0.0)
    assert bool(fac.ok())
    M, s, _ = sys_.P.shape
    N, r, _ = sys_.J.shape
    RZ, RY = rng.normal(size=(M, s, 3)), rng.normal(size=(N, r, 3))
    XZ, Y = fac.solve_banded(jnp.asarray(RZ), jnp.asarray(RY))
    for i in range(3):
        xz, y = fac.solve_banded(jnp.asarray(RZ[..., i]), jnp.asarray(RY[..., i]))
        np.testing.assert_allclose(np.asarray(XZ[..., i]), np.asarray(xz), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.asarray(Y[..., i]), np.asarray(y), rtol=1e-12, atol=1e-12)
    xz, y, xT = fac.solve(jnp.asarray(RZ[..., 0]), jnp.asarray(RY[..., 0]), 1.0, frozen=True)
    K = dense_shifted(sys_, 0.0)[:-1, :-1]
    ref = np.linalg.solve(K, np.concatenate([RZ[..., 0].ravel(), RY[..., 0].ravel()]))
    assert float(xT) == 0.0
    np.testing.assert_allclose(np.concatenate([np.ravel(xz), np.ravel(y)]), ref, rtol=1e-9)


def test_tail_is_long_enough_for_the_fixed_final_state():
    """The last block spans enough segments for its defect Jacobian to have as many columns as
    rows: the block move (n = 2, m = 1, x(T) fixed) needs two trapezoidal segments, one
    Hermite-Simpson segment."""
    assert tail_segments(8, 2, 1, 2) == 2
    assert tail_segments(8, 3, 1, 2) == 1
    assert tail_segments(8, 3, 1, 0) == 1
    assert tail_segments(3, 2, 1, 7) == 3
    assert tail_segments(8, 3, 0, 1) == 8


@pytest.mark.parametrize(
    "ocp, method", [(BLOCK, "hermite_simpson"), (MIN_TIME, "trapezoidal")],
    ids=["block-hermite_simpson", "min_time-trapezoidal"],
)  # fmt: skip
def test_exact_defects_step_is_the_condensed_steps_limit(ocp, method):
    """On the NLP (`newton_system(exact_defects=True)`): the augmented step
    $[H\\ J^T; J\\ 0](d, d_y) = -(g, c)$ is the limit of the condensed step $(H + \\rho J^T J) d
    = -(g + \\rho J^T c)$ as $\\rho \\to \\infty$: the distance falls as $1/\\rho$.  (The condensed
    matrix is checked against the AD Hessian in tests/test_newton.py.)  At $\rho = 10^6$, the
    interior point's default, the condensed step is still ~1e-3 (relative) off the exact one."""
    dtype = jnp.float64
    ocp, guess, setup = _lowered(ocp, None, _Setup(kdto.InteriorPoint()), dtype)
    ocp, p = _cast(ocp, dtype), {}
    tr = _transcription(6, method, None, dtype, ocp)
    scaling, z0 = _prepare(ocp, p, guess, tr, setup)
    nlp = _build_nlp(ocp, tr, p, scaling, setup.solver.linear_solver)
    rng = np.random.default_rng(0)
    lo = np.where(np.isfinite(nlp.lower), nlp.lower, -1.0)
    hi = np.where(np.isfinite(nlp.upper), nlp.upper, lo + 2.0)
    z = jnp.asarray(rng.uniform(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo)))
    _, c, _ = nlp.evaluate(z)
    mult = kdto.solvers.KKTMultipliers(
        lam=jnp.asarray(rng.normal(size=c.shape)), nu=jnp.zeros(0), nu_lo=jnp.zeros_like(z),
        nu_hi=jnp.zeros_like(z),
    )  # fmt: skip
    hold = (
        jnp.zeros(z.shape, bool)
        .at[: nlp.fixed_mask().size]
        .set(jnp.asarray(nlp.fixed_mask()).ravel())
    )
    g0 = jax.grad(lambda zz: nlp.evaluate(zz)[0] + jnp.dot(mult.lam, nlp.evaluate(zz)[1]))(z)
    sigma = jnp.full(z.shape, 0.5)
    hZ, hT = nlp.split(hold)
    one = jnp.ones(())

    def condensed(rho):
        sys_ = nlp.newton_system(z, mult, rho, bound_terms=False, gauss_newton=True,
                                 path_linear=True)  # fmt: skip
        assert isinstance(sys_, NewtonSystem)
        sZ, sT = nlp.split(sigma)
        sys_ = eqx.tree_at(lambda a: (a.P, a.D), sys_,
                           (sys_.P + jax.vmap(jnp.diag)(sZ), sys_.D + sT))  # fmt: skip
        sys_ = sys_.restricted(hZ, hT if nlp.free_time else True, jnp.ones_like(sZ), one)
        _, vjp = jax.vjp(lambda zz: nlp.evaluate(zz)[1], z)
        r = jnp.where(hold, 0.0, g0 + rho * vjp(c)[0])
        rZ, rT = nlp.split(r)
        xZ, xT = sys_.solve(-rZ, -rT, 0.0)
        return np.asarray(jnp.where(hold, 0.0, nlp.join(xZ, xT)))

    exact = nlp.newton_system(z, mult, 1e6, bound_terms=False, gauss_newton=True,
                              path_linear=True, exact_defects=True)  # fmt: skip
    assert isinstance(exact, KKTBlocks)
    sZ, sT = nlp.split(sigma)
    exact = exact.shifted(sZ, sT if nlp.free_time else 0.0)
    exact = exact.restricted(hZ, hT if nlp.free_time else True, jnp.ones_like(sZ), one)
    fac = exact.factor(0.0)
    assert bool(fac.ok())
    gZ, gT = nlp.split(jnp.where(hold, 0.0, g0))
    xZ, _, xT = fac.solve(-gZ, -c.reshape(exact.J.shape[:2]), -gT)
    d_exact = np.asarray(jnp.where(hold, 0.0, nlp.join(xZ, xT)))
    gaps = [np.abs(condensed(rho) - d_exact).max() for rho in (1e4, 1e6)]
    assert gaps[1] < 3e-2 * gaps[0], gaps
    assert gaps[1] < 3e-3 * np.abs(d_exact).max(), gaps


def test_riccati_is_an_interior_point_option_only():
    """`Riccati()` is accepted by the interior point and refused, by name, elsewhere; a padded
    mesh whose fixed x(T) needs a multi-segment last block says so before anything compiles
    (the block move's trapezoidal rule: two segments)."""
    kdto.InteriorPoint(linear_solver=kdto.Riccati())
    with pytest.raises(ValueError, match="BarrierNewton.linear_solver"):
        kdto.BarrierNewton(linear_solver=kdto.Riccati())
    with pytest.raises(ValueError, match="Riccati.refinement_steps"):
        kdto.Riccati(refinement_steps=-1)
    with pytest.raises(ValueError, match="padded mesh"):
        kdto.solve(BLOCK, num_segments=6, pad_to=8, method="trapezoidal",
                   solver=kdto.InteriorPoint(linear_solver=kdto.Riccati()))  # fmt: skip


RICCATI = kdto.InteriorPoint(linear_solver=kdto.Riccati(refinement_steps=1))


def test_riccati_batch_equals_the_loop_and_its_gradient_the_closed_form():
    """With `Riccati()`: a vmapped `solve_batch` equals member-by-member solves, and
    `jax.grad` through the optimum of the block move to x_f equals dJ*/dx_f = 24 x_f (J* = 12
    x_f^2; `BLOCK_P`, bound inactive)."""
    xs = jnp.asarray([0.3, 0.5])
    p = {"xf": xs, "umax": jnp.asarray([10.0, 10.0])}
    batch = kdto.solve_batch(BLOCK_P, p, num_segments=8, solver=RICCATI)
    for i in range(2):
        one = kdto.solve(BLOCK_P, {"xf": xs[i], "umax": 10.0}, num_segments=8, solver=RICCATI)
        assert int(one.status) == kdto.RESULTS.converged
        np.testing.assert_allclose(float(batch.cost[i]), float(one.cost), rtol=1e-9)
        np.testing.assert_allclose(np.asarray(batch.x[i]), np.asarray(one.x), atol=1e-8)
        np.testing.assert_allclose(float(one.cost), 12 * float(xs[i]) ** 2, rtol=1e-6)
    grad = jax.grad(
        lambda xf: kdto.solve(BLOCK_P, {"xf": xf, "umax": 10.0}, num_segments=8,
                              solver=RICCATI).cost
    )(0.5)  # fmt: skip
    np.testing.assert_allclose(float(grad), 24 * 0.5, rtol=1e-5)


def test_riccati_padded_solve_equals_unpadded():
    """On a padded mesh (zero-width segments at the end, their defect rows replaced by the
    selector of their held states) `Riccati()` gives the unpadded optimum: the block move with
    its speed limit active, Hermite-Simpson, 8 segments padded to 12."""
    ocp, p, segments, _ = CATALOGUE["block_path"]
    a = kdto.solve(ocp, p, num_segments=segments, solver=RICCATI)
    b = kdto.solve(ocp, p, num_segments=segments, pad_to=12, solver=RICCATI)
    assert int(a.status) == int(b.status) == kdto.RESULTS.converged
    assert abs(float(a.cost) - float(b.cost)) <= 1e-8 * abs(float(a.cost))
    np.testing.assert_allclose(np.asarray(b.x), np.asarray(a.x), atol=1e-6)
    np.testing.assert_allclose(np.asarray(b.u), np.asarray(a.u), atol=1e-6)
