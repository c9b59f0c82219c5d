"""Padded meshes (`kdto.solve(..., pad_to=...)`, `solve_refined(..., buckets=...)`): a mesh
carried with zero-width segments at its end gives the unpadded optimum, on the real mesh, and
one compiled solver serves every mesh size up to the padded one (issue 20, point 3)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from problems import CATALOGUE, PULSE

import kdto
from kdto import _solve
from kdto._solve import _bucket, _bucket_ladder
from kdto._transcription import Transcription, pad_mesh


def _compiled_solvers() -> int:
    """Compiled signatures of the jitted solve (one per trace, lowering and XLA compile or
    persistent-cache read; helper jits outside the solver do not count)."""
    return _solve._solve_jit._cached._cache_size()


def _assert_same(a, b):
    """Padded == unpadded: status, cost to 1e-8 relative, trajectory and final time to 1e-6,
    and the real mesh's shapes."""
    assert int(a.status) == int(b.status) == kdto.RESULTS.converged
    assert abs(float(a.cost) - float(b.cost)) <= 1e-8 * abs(float(a.cost))
    for name in ("t", "x", "u", "xdot", "segment_error"):
        va, vb = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        assert va.shape == vb.shape, name
        np.testing.assert_allclose(vb, va, rtol=0, atol=1e-6, err_msg=name)
    np.testing.assert_allclose(float(b.T), float(a.T), rtol=0, atol=1e-6)
    for name in ("defects", "path", "path_equality", "lower", "upper"):
        va = np.asarray(getattr(a.multipliers, name))
        vb = np.asarray(getattr(b.multipliers, name))
        assert va.shape == vb.shape, name
    assert a.z.shape == b.z.shape
    assert b.num_segments == a.num_segments and not b.transcription.padded
    np.testing.assert_array_equal(
        np.asarray(b.transcription.mesh), np.asarray(a.transcription.mesh)
    )


def _pair(name, method, pad_to, num_segments=None):
    ocp, p, segments, _ = CATALOGUE[name]
    kw = dict(num_segments=num_segments or segments, method=method)
    return kdto.solve(ocp, p, **kw), kdto.solve(ocp, p, pad_to=pad_to, **kw)


# An active path inequality (the speed limit of `block_path`) in the default transcription; the
# rest (path equalities, free time and bounded controls, free and bounded ends, boundary
# inequalities, decision parameters, a free initial time, the trapezoidal rule) in the slow set.
FAST = [("block_path", "hermite_simpson")]
SLOW = [
    (name, method)
    for name in ("block_path", "circle", "min_time", "lq", "ball", "block_xT", "mass", "free_t0")
    for method in ("hermite_simpson", "trapezoidal")
    if (name, method) not in FAST
]


@pytest.mark.parametrize(
    "name, method", FAST + [pytest.param(*c, marks=pytest.mark.slow) for c in SLOW]
)
def test_padded_solve_equals_unpadded(name, method):
    a, b = _pair(name, method, pad_to=16)
    _assert_same(a, b)


def test_one_compiled_solver_serves_a_bucket():
    """Two mesh sizes (and a nonuniform mesh) padded to the same size: one compile."""
    ocp, p, _, cost = CATALOGUE["block_path"]
    first = kdto.solve(ocp, p, num_segments=8, pad_to=16)
    before = _compiled_solvers()
    mesh = np.sort(np.concatenate([np.linspace(0, 1, 11), [0.05, 0.95]]))
    second = kdto.solve(ocp, p, mesh=mesh, pad_to=16)
    assert _compiled_solvers() == before
    for sol, size in ((first, 8), (second, 12)):
        assert int(sol.status) == kdto.RESULTS.converged
        assert sol.num_segments == size and sol.x.shape == (2 * size + 1, 2)
        assert abs(float(sol.cost) - cost) < 1e-2 * cost
    # Without padding the second mesh compiles its own solver.
    kdto.solve(ocp, p, mesh=mesh)
    assert _compiled_solvers() == before + 1


def test_a_new_real_size_compiles_little_beside_the_shared_solver():
    """With the padded solver compiled, a solve of another real size compiles only the small
    programs that cut its `Solution` to the real mesh (and pad a warm start), not one XLA
    program per slice (eagerly, ~40 each; `benchmarks/buckets.py`)."""
    ocp, p, _, _ = CATALOGUE["block_path"]
    first = kdto.solve(ocp, p, num_segments=8, pad_to=16)
    kdto.solve(ocp, p, num_segments=8, pad_to=16, guess=first)  # the warm-start solver
    compiles = []

    def listen(event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(duration)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        a = kdto.solve(ocp, p, num_segments=11, pad_to=16)
        b = kdto.solve(ocp, p, num_segments=11, pad_to=16, guess=first)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert a.num_segments == b.num_segments == 11
    assert int(a.status) == int(b.status) == kdto.RESULTS.converged
    assert len(compiles) <= 6, f"{len(compiles)} XLA compiles for a new real size"


def test_pad_to_smaller_than_the_mesh_raises():
    ocp, p, _, _ = CATALOGUE["block"]
    with pytest.raises(ValueError, match="pad_to"):
        kdto.solve(ocp, p, num_segments=8, pad_to=7)
    with pytest.raises(ValueError, match="pad_to"):
        kdto.solve(ocp, p, mesh=np.linspace(0, 1, 6), pad_to=4)
    with pytest.raises(ValueError, match="pad_to"):
        kdto.solve(ocp, p, num_segments=8, pad_to=16.0)
    with pytest.raises(ValueError, match="buckets"):
        kdto.solve_refined(ocp, p, num_segments=8, buckets=(0, 16))


def test_padded_transcription_helpers():
    """Pad flags, the real final node and interpolation on a padded mesh (no compile)."""
    mesh = np.array([0.0, 0.3, 0.55, 1.0])
    for method, stride in (("trapezoidal", 1), ("hermite_simpson", 2)):
        tr = Transcription(method=method, num_segments=3, mesh=jnp.asarray(mesh))
        tp = Transcription(
            method=method, num_segments=5, mesh=jnp.asarray(pad_mesh(mesh, 5)), padded=True
        )
        assert tr.point_pad() is None and tr.end_point() == tr.num_points - 1
        pad = np.asarray(tp.point_pad())
        assert pad.shape == (tp.num_points,) and pad.sum() == 2 * stride
        assert not pad[: tr.num_points].any() and pad[tr.num_points :].all()
        assert int(tp.end_point()) == tr.num_points - 1
        np.testing.assert_allclose(np.asarray(tp.quadrature_weights())[pad], 0.0)
        rng = np.random.default_rng(0)
        X = rng.normal(size=(tr.num_points, 2))
        U = rng.normal(size=(tr.num_points, 1))
        F = rng.normal(size=(tr.num_points, 2))
        extra = tp.num_points - tr.num_points
        Xp, Up, Fp = (np.concatenate([a, np.repeat(a[-1:], extra, 0)]) for a in (X, U, F))
        t = jnp.asarray([0.0, 0.2, 0.3, 0.9, 2.0])
        want = tr.interpolate(*map(jnp.asarray, (X, U, F)), 2.0, t)
        got = tp.interpolate(*map(jnp.asarray, (Xp, Up, Fp)), 2.0, t)
        for w, g in zip(want, got, strict=True):
            assert np.all(np.isfinite(np.asarray(g)))
            np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-14, atol=1e-14)


def test_bucket_ladder():
    assert _bucket_ladder((16, 64, 256, 1024), 400) == (16, 64, 256, 400)
    assert _bucket_ladder((64, 16), 64) == (16, 64)
    assert _bucket_ladder(None, 400) == ()
    assert _bucket_ladder((), 400) == (400,) and _solve.DEFAULT_BUCKETS == ()
    ladder = _bucket_ladder((16, 64), 400)
    assert [_bucket(n, ladder) for n in (8, 16, 17, 64, 65, 400)] == [16, 16, 64, 64, 400, 400]
    assert _bucket(401, ladder) is None and _bucket(8, ()) is None


@pytest.mark.slow
def test_padded_warm_start_equals_unpadded():
    """A `Solution` of the same size as the guess keeps its multipliers when padded."""
    ocp, p, segments, _ = CATALOGUE["block_path"]
    first = kdto.solve(ocp, p, num_segments=segments)
    a = kdto.solve(ocp, p, num_segments=segments, guess=first)
    b = kdto.solve(ocp, p, num_segments=segments, guess=first, pad_to=16)
    _assert_same(a, b)
    assert int(a.iterations.outer) == int(b.iterations.outer)


@pytest.mark.slow
def test_solve_refined_with_buckets_compiles_less():
    """The same refinement (meshes and answer) with fewer compiled solvers (`buckets=()`: one
    bucket, `max_segments`)."""
    kw = dict(num_segments=10, error_tol=1e-3, max_rounds=2, max_segments=64)
    start = _compiled_solvers()
    plain, plain_history = kdto.solve_refined(PULSE, buckets=None, **kw)
    mid = _compiled_solvers()
    padded, padded_history = kdto.solve_refined(PULSE, buckets=(), **kw)
    end = _compiled_solvers()
    sizes = [h.num_segments for h in plain_history]
    assert len(set(sizes)) == 3 and mid - start == 3
    # One bucket (max_segments): the cold start (no guess) and the warm-started rounds, whose
    # guesses are padded to the bucket too.
    assert end - mid == 2
    assert [h.num_segments for h in padded_history] == sizes
    for a, b in zip(plain_history, padded_history, strict=True):
        np.testing.assert_array_equal(np.asarray(a.transcription.mesh), b.transcription.mesh)
        _assert_same(a, b)
    assert abs(float(plain.cost) - float(padded.cost)) <= 1e-8 * abs(float(plain.cost))


@pytest.mark.parametrize(
    "name", ["block_path", pytest.param("circle", marks=pytest.mark.slow),
             pytest.param("ball", marks=pytest.mark.slow)],
)  # fmt: skip
def test_padded_linearization_equals_autodiff_of_evaluate(name):
    """`linearize` and `evaluate` see the same pad-masked point functions; the padded rows
    (defects, path inequalities and equalities) are constant with zero derivative."""
    from kdto._solve import _build_nlp, _cast, _lowered, _prepare, _Setup, _transcription

    ocp, p, _, _ = CATALOGUE[name]
    setup = _Setup(kdto.InteriorPoint())
    ocp, guess, setup = _lowered(ocp, None, setup, jnp.float64)
    ocp, p = _cast(ocp, jnp.float64), _cast({} if p is None else p, jnp.float64)
    tr = _transcription(3, "hermite_simpson", None, jnp.float64, ocp, pad_to=5)
    scaling, z0 = _prepare(ocp, p, guess, tr, setup)
    nlp = _build_nlp(ocp, tr, p, scaling)
    rng = np.random.default_rng(0)
    lo = np.where(np.isfinite(nlp.lower), nlp.lower, -2.0)
    hi = np.where(np.isfinite(nlp.upper), nlp.upper, 2.0)
    z = jnp.asarray(lo + (hi - lo) * rng.uniform(0.2, 0.8, z0.shape))
    c_size, g_size = (a.size for a in jax.eval_shape(nlp.evaluate, z)[1:])
    cot = (jnp.asarray(1.0), jnp.asarray(rng.normal(size=c_size)),
           jnp.asarray(rng.normal(size=g_size)))  # fmt: skip
    d = jnp.asarray(rng.normal(size=z.shape))
    nd = nlp.num_defect_rows

    @jax.jit
    def both(z, cot, d):
        lin = nlp.linearize(z)
        values, vjp = jax.vjp(nlp.evaluate, z)
        _, tangents = jax.jvp(nlp.evaluate, (z,), (d,))
        jac = jax.jacfwd(lambda zz: nlp.evaluate(zz)[1][:nd])(z)
        return (lin.values, lin.vjp(cot), lin.jvp(d)), (values, vjp(cot)[0], tangents), jac

    mine, ref, jac = both(z, cot, d)
    for a, b in zip(jax.tree.leaves(mine), jax.tree.leaves(ref), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10)
    f, c, g = ref[0]
    # The padded rows: defects of the 2 padded segments (2 rows each), the points after the
    # real final node (index 6 of 11).
    M, n = tr.num_points, nlp.n
    np.testing.assert_array_equal(np.asarray(c[:nd]).reshape(-1, n)[6:], 0.0)
    ng = nlp.num_path
    np.testing.assert_array_equal(np.asarray(g[: M * ng]).reshape(M, ng)[7:], -1.0)
    assert np.all(np.asarray(jac)[6 * n :] == 0)
