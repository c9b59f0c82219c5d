"""Tests of kdto._transcription: quadrature, defects, interpolants, segment errors and mesh
refinement, against polynomials the schemes must treat exactly (and ones they must not)."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from kdto._transcription import Transcription, refine_mesh, uniform_mesh

METHODS = ("trapezoidal", "hermite_simpson")
T_FINAL = 2.5


def nonuniform_mesh(num_segments, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.uniform(0.3, 1.7, num_segments)
    return np.concatenate([[0.0], np.cumsum(d) / d.sum()])


def transcription(method, num_segments=7, seed=0):
    mesh = jnp.asarray(nonuniform_mesh(num_segments, seed))
    return Transcription(method=method, num_segments=num_segments, mesh=mesh)


# Jitted once per shape: much cheaper than the eager op-by-op dispatch of the vmapped interpolant.
@eqx.filter_jit
def interpolate(tr, X, U, F, t):
    return tr.interpolate(X, U, F, T_FINAL, t)


@eqx.filter_jit
def state_derivative(tr, X, F, t):
    return tr.interpolate_state_derivative(X, F, T_FINAL, t)


def point_times(tr, T=T_FINAL):
    return np.asarray(tr.point_tau()) * T


def test_transcription_sizes_and_point_times():
    for method, M, D in (("trapezoidal", 8, 7), ("hermite_simpson", 15, 14)):
        tr = transcription(method)
        assert tr.num_points == M and tr.num_defects == D
        tau = np.asarray(tr.point_tau())
        assert tau.shape == (M,) and tau[0] == 0.0 and tau[-1] == 1.0
        assert np.all(np.diff(tau) > 0)
        np.testing.assert_array_equal(tau[:: tr.node_stride], np.asarray(tr.mesh))
    mid = np.asarray(transcription("hermite_simpson").point_tau())[1::2]
    mesh = nonuniform_mesh(7)
    np.testing.assert_allclose(mid, 0.5 * (mesh[:-1] + mesh[1:]), atol=1e-15)
    with pytest.raises(ValueError, match="method"):
        Transcription(method="euler", num_segments=2, mesh=uniform_mesh(2, jnp.float64))


# ---------------------------------------------------------------- quadrature


@pytest.mark.parametrize("method, degree", [("trapezoidal", 1), ("hermite_simpson", 3)])
def test_quadrature_is_exact_to_its_degree_on_a_nonuniform_mesh(method, degree):
    tr = transcription(method)
    t = point_times(tr)
    w = np.asarray(tr.quadrature_weights())
    for k in range(degree + 2):
        exact = T_FINAL ** (k + 1) / (k + 1)
        approx = T_FINAL * np.dot(w, t**k)
        if k <= degree:
            np.testing.assert_allclose(approx, exact, rtol=1e-13, err_msg=f"degree {k}")
        else:
            # One degree higher is no longer exact: the degree claimed is the true one.
            assert abs(approx - exact) > 1e-6 * exact, f"degree {k} unexpectedly exact"
    assert np.all(w > 0)
    np.testing.assert_allclose(w.sum(), 1.0, rtol=1e-14)


# ---------------------------------------------------------------- defects


@pytest.mark.parametrize(
    "method, f, x",
    [
        ("trapezoidal", lambda t: t, lambda t: t**2 / 2),  # quadratic state: trapezoid exact
        ("hermite_simpson", lambda t: t**2, lambda t: t**3 / 3),  # cubic state: HS exact
        ("hermite_simpson", lambda t: 1 - 2 * t + 3 * t**2, lambda t: t - t**2 + t**3),
    ],
)
def test_defects_vanish_for_exactly_representable_solutions(method, f, x):
    tr = transcription(method)
    t = point_times(tr)
    X = jnp.asarray(np.stack([x(t), 2.0 * x(t) + 1.0], axis=1))
    F = jnp.asarray(np.stack([f(t), 2.0 * f(t)], axis=1))
    d = np.asarray(tr.defects(X, F, T_FINAL))
    assert d.shape == (tr.num_defects, 2)
    np.testing.assert_allclose(d, 0.0, atol=1e-13)


@pytest.mark.parametrize(
    "method, f, x",
    [
        ("trapezoidal", lambda t: t**2, lambda t: t**3 / 3),
        ("hermite_simpson", lambda t: t**4, lambda t: t**5 / 5),
    ],
)
def test_defects_do_not_vanish_beyond_the_schemes_degree(method, f, x):
    tr = transcription(method)
    t = point_times(tr)
    d = np.asarray(tr.defects(jnp.asarray(x(t))[:, None], jnp.asarray(f(t))[:, None], T_FINAL))
    assert np.abs(d).max() > 1e-4


@pytest.mark.parametrize("method", METHODS)
def test_defect_coefficients_reproduce_defects(method):
    """The linear form `_nlp.CollocationNLP._defects` uses: d = cx X[sp] + cg G[sp], G = T f
    (state scale 1)."""
    tr = transcription(method, seed=3)
    rng = np.random.default_rng(4)
    n = 3
    X = rng.normal(size=(tr.num_points, n))
    F = rng.normal(size=(tr.num_points, n))
    cx, cg, sp = tr.defect_coefficients()
    G = T_FINAL * F
    d = np.einsum("rp,kpn->krn", np.asarray(cx), X[sp]) + np.einsum(
        "krp,kpn->krn", np.asarray(cg), G[sp]
    )
    N, R, _ = d.shape
    assert N == tr.num_segments and N * R == tr.num_defects
    ref = np.asarray(tr.defects(jnp.asarray(X), jnp.asarray(F), T_FINAL))
    np.testing.assert_allclose(d.reshape(-1, n), ref, rtol=1e-13, atol=1e-13)


# ---------------------------------------------------------------- interpolation


def consistent_data(tr, rng, n=2, m=2, T=T_FINAL):
    """Random dynamics and controls at the points, with states that satisfy the defects (the
    interpolants are defined from x_k, f_k; they pass through x_{k+1} and, for Hermite-Simpson,
    x_{k+1/2} only when the defects vanish)."""
    F = rng.normal(size=(tr.num_points, n))
    U = rng.normal(size=(tr.num_points, m))
    X = collocated_states(tr, F, rng.normal(size=n), T)
    return X, jnp.asarray(U), jnp.asarray(F)


@pytest.mark.parametrize("method", METHODS)
def test_interpolate_reproduces_the_collocation_points(method):
    tr = transcription(method)
    X, U, F = consistent_data(tr, np.random.default_rng(1))
    x, u = interpolate(tr, X, U, F, jnp.asarray(point_times(tr)))
    np.testing.assert_allclose(np.asarray(x), np.asarray(X), atol=1e-13)
    np.testing.assert_allclose(np.asarray(u), np.asarray(U), atol=1e-13)
    # Scalar time in, unbatched shapes out.
    x0, u0 = interpolate(tr, X, U, F, 0.0)
    assert x0.shape == (2,) and u0.shape == (2,)


@pytest.mark.parametrize("method", METHODS)
def test_interpolants_are_continuous_at_mesh_nodes_with_slope_f(method):
    tr = transcription(method)
    X, U, F = consistent_data(tr, np.random.default_rng(2))
    nodes = np.asarray(tr.mesh)[1:-1] * T_FINAL  # interior nodes
    eps = 1e-7
    xl, ul = interpolate(tr, X, U, F, jnp.asarray(nodes - eps))
    xr, ur = interpolate(tr, X, U, F, jnp.asarray(nodes + eps))
    # Bounded slopes: a jump would be O(1), continuity gives O(eps).
    assert np.abs(np.asarray(xl - xr)).max() < 100 * eps
    assert np.abs(np.asarray(ul - ur)).max() < 100 * eps
    # The state interpolant's derivative at every collocation node is the dynamics there.
    st = tr.node_stride
    xd = state_derivative(tr, X, F, jnp.asarray(point_times(tr)[::st]))
    np.testing.assert_allclose(np.asarray(xd), np.asarray(F)[::st], atol=1e-12)


def test_hermite_simpson_control_is_the_quadratic_through_node_mid_node():
    tr = transcription("hermite_simpson")
    X, U, F = consistent_data(tr, np.random.default_rng(3), m=1)
    t = point_times(tr)
    u_pts = np.asarray(U)[:, 0]
    rng = np.random.default_rng(4)
    for k in range(tr.num_segments):
        tk = t[2 * k : 2 * k + 3]
        coef = np.polyfit(tk, u_pts[2 * k : 2 * k + 3], 2)
        ts = rng.uniform(tk[0], tk[2], 9)
        _, u = interpolate(tr, X, U, F, jnp.asarray(ts))
        np.testing.assert_allclose(np.asarray(u)[:, 0], np.polyval(coef, ts), atol=1e-11)


def test_trapezoidal_interpolants_are_linear_control_and_quadratic_state():
    tr = transcription("trapezoidal")
    X, U, F = consistent_data(tr, np.random.default_rng(5), n=1, m=1)
    t = point_times(tr)
    rng = np.random.default_rng(6)
    for k in range(tr.num_segments):
        ts = rng.uniform(t[k], t[k + 1], 9)
        x, u = interpolate(tr, X, U, F, jnp.asarray(ts))
        s = (ts - t[k]) / (t[k + 1] - t[k])
        np.testing.assert_allclose(
            np.asarray(u)[:, 0], (1 - s) * U[k, 0] + s * U[k + 1, 0], atol=1e-12
        )
        # x(t) = x_k + int f_lin: slope f_k at the start, f_{k+1} at the end.
        h = t[k + 1] - t[k]
        xq = X[k, 0] + h * (F[k, 0] * s + 0.5 * (F[k + 1, 0] - F[k, 0]) * s**2)
        np.testing.assert_allclose(np.asarray(x)[:, 0], xq, atol=1e-12)


def test_hermite_simpson_state_interpolant_is_exact_for_cubics():
    tr = transcription("hermite_simpson")
    t = point_times(tr)
    x = lambda t: 0.3 - t + 0.7 * t**2 - 0.2 * t**3
    f = lambda t: -1 + 1.4 * t - 0.6 * t**2
    X, F = jnp.asarray(x(t))[:, None], jnp.asarray(f(t))[:, None]
    U = jnp.zeros((tr.num_points, 1))
    ts = np.linspace(0.0, T_FINAL, 57)
    xi, _ = interpolate(tr, X, U, F, jnp.asarray(ts))
    np.testing.assert_allclose(np.asarray(xi)[:, 0], x(ts), atol=1e-13)


# ---------------------------------------------------------------- segment errors


def _control_dynamics(t, x, u, p):
    return u  # x' = u


def _time_dynamics(t, x, u, p):
    return jnp.stack([t**2, x[0]])  # x1' = t^2, x2' = x1


@eqx.filter_jit
def segment_errors(tr, dynamics, X, U, F):
    return tr.segment_errors(dynamics, X, U, F, T_FINAL, {})


def collocated_states(tr, F, x0, T=T_FINAL):
    """States that satisfy the method's defects exactly for the given point dynamics F."""
    F = np.asarray(F)
    h = T * np.diff(np.asarray(tr.mesh))[:, None]
    X = np.zeros_like(F)
    X[0] = x0
    if tr.method == "trapezoidal":
        X[1:] = x0 + np.cumsum(0.5 * h * (F[:-1] + F[1:]), axis=0)
        return jnp.asarray(X)
    fk, fm, fk1 = F[0:-1:2], F[1::2], F[2::2]
    X[2::2] = x0 + np.cumsum(h / 6 * (fk + 4 * fm + fk1), axis=0)
    X[1::2] = 0.5 * (X[0:-1:2] + X[2::2]) + h / 8 * (fk - fk1)
    return jnp.asarray(X)


@pytest.mark.parametrize("method", METHODS)
def test_segment_errors_vanish_for_representable_and_not_otherwise(method):
    tr = transcription(method, num_segments=6)
    t = point_times(tr)
    # x' = u, any control, states collocated: the state interpolant's derivative is the
    # method's control interpolant, so the dynamics residual vanishes identically.
    U = jnp.asarray(np.sin(3 * t))[:, None]
    X = collocated_states(tr, U, 0.4)
    np.testing.assert_allclose(np.asarray(tr.defects(X, U, T_FINAL)), 0.0, atol=1e-13)
    err = np.asarray(segment_errors(tr, _control_dynamics, X, U, U))
    assert err.shape == (6, 1)
    np.testing.assert_allclose(err, 0.0, atol=1e-12)

    # x1' = t^2, x2' = x1 at the exact solution: x1 is cubic (Hermite-Simpson exact, the
    # trapezoidal quadratic is not), x2 quartic (neither).
    Xe = jnp.asarray(np.stack([t**3 / 3, t**4 / 12], axis=1))
    Fe = jnp.asarray(np.stack([t**2, t**3 / 3], axis=1))
    Ue = jnp.zeros((tr.num_points, 1))
    err = np.asarray(segment_errors(tr, _time_dynamics, Xe, Ue, Fe))
    assert err.shape == (6, 2) and np.all(err >= 0)
    if method == "hermite_simpson":
        np.testing.assert_allclose(err[:, 0], 0.0, atol=1e-12)
    else:
        assert np.all(err[:, 0] > 1e-5)
    assert np.all(err[:, 1] > 1e-7)


@pytest.mark.parametrize("method, order", [("trapezoidal", 2), ("hermite_simpson", 3)])
def test_segment_errors_fall_with_the_segment_length(method, order):
    """For x2' = x1 with x1 = t^3/3, the summed residual falls at least like h^order."""
    totals = []
    for N in (6, 12):
        tr = Transcription(method=method, num_segments=N, mesh=uniform_mesh(N, jnp.float64))
        t = point_times(tr)
        Xe = jnp.asarray(np.stack([t**3 / 3, t**4 / 12], axis=1))
        Fe = jnp.asarray(np.stack([t**2, t**3 / 3], axis=1))
        e = segment_errors(tr, _time_dynamics, Xe, jnp.zeros((tr.num_points, 1)), Fe)
        totals.append(float(jnp.sum(e[:, 1])))
    assert totals[1] < 2.0**-order * totals[0] * 1.1


# ---------------------------------------------------------------- mesh refinement


def test_refine_mesh_bisects_exactly_the_segments_over_tolerance():
    mesh = nonuniform_mesh(6, seed=5)
    errors = np.array([1e-9, 3e-6, 1e-7, 5e-5, 2e-6, 1e-10])
    new = refine_mesh(mesh, errors, tol=1e-6, max_segments=100)
    split = [1, 3, 4]
    mids = 0.5 * (mesh[split] + mesh[np.array(split) + 1])
    np.testing.assert_allclose(new, np.sort(np.concatenate([mesh, mids])), atol=0)
    assert new.size - 1 == 9
    # Nothing over tolerance: unchanged.
    np.testing.assert_array_equal(refine_mesh(mesh, errors, 1e-3, 100), mesh)


def test_refine_mesh_respects_max_segments_largest_first():
    mesh = np.linspace(0.0, 1.0, 6)
    errors = np.array([2e-3, 5e-3, 1e-8, 4e-3, 3e-3])
    new = refine_mesh(mesh, errors, tol=1e-6, max_segments=7)
    # Room for two: the two largest (segments 1 and 3) are bisected.
    expected = np.sort(np.concatenate([mesh, [0.3, 0.7]]))
    np.testing.assert_allclose(new, expected, atol=1e-15)
    np.testing.assert_array_equal(refine_mesh(mesh, errors, 1e-6, max_segments=5), mesh)


def test_uniform_mesh():
    m = np.asarray(uniform_mesh(4, jnp.float64))
    np.testing.assert_allclose(m, [0.0, 0.25, 0.5, 0.75, 1.0], atol=0)
    assert uniform_mesh(4, jnp.float32).dtype == jnp.float32
