"""`CollocationNLP.linearize` (kdto/_linearize.py): its values, `vjp` and `jvp`, assembled from
per-point Jacobians, equal `evaluate` and `jax.vjp` / `jax.jvp` of it -- on every catalogue
problem (free and fixed final time, fixed and bounded ends, path inequalities and equalities,
boundary inequalities, decision parameters, a free initial time) and both transcriptions, at a
random point inside the bounds with random cotangents and directions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from problems import CATALOGUE

import kdto
from kdto._solve import _build_nlp, _cast, _lowered, _prepare, _Setup, _transcription


def _nlp(name, method):
    ocp, p, segments, _ = CATALOGUE[name]
    dtype = jnp.float64
    setup = _Setup(kdto.InteriorPoint())
    ocp, guess, setup = _lowered(ocp, None, setup, dtype)
    ocp, p = _cast(ocp, dtype), _cast({} if p is None else p, dtype)
    tr = _transcription(4, method, None, dtype, ocp)
    scaling, z0 = _prepare(ocp, p, guess, tr, setup)
    return _build_nlp(ocp, tr, p, scaling, setup.solver.linear_solver), z0


# Every problem in the default transcription; the trapezoidal rule (other defect coefficients,
# two points per segment) on the kinds whose rows it changes: path and boundary inequalities, a
# free initial time.  (Each case compiles once: suite time.)
CASES = [(name, "hermite_simpson") for name in sorted(CATALOGUE)] + [
    (name, "trapezoidal") for name in ("block_path", "ball", "free_t0")
]


@pytest.mark.parametrize("name, method", CASES)
def test_linearization_equals_autodiff_of_evaluate(name, method):
    nlp, z0 = _nlp(name, method)
    rng = np.random.default_rng(0)
    lo = np.where(np.isfinite(nlp.lower), nlp.lower, -2.0)
    hi = np.where(np.isfinite(nlp.upper), nlp.upper, 2.0)
    z = jnp.asarray(lo + (hi - lo) * rng.uniform(0.2, 0.8, z0.shape))

    @jax.jit
    def both(z, cot, d):
        lin = nlp.linearize(z)
        values, vjp = jax.vjp(nlp.evaluate, z)
        _, tangents = jax.jvp(nlp.evaluate, (z,), (d,))
        return lin.values, lin.vjp(cot), lin.jvp(d), values, vjp(cot)[0], tangents

    f, c, g = nlp.evaluate(z)
    cot = (jnp.asarray(rng.normal()), jnp.asarray(rng.normal(size=c.shape)),
           jnp.asarray(rng.normal(size=g.shape)))  # fmt: skip
    d = jnp.asarray(rng.normal(size=z.shape))
    lin_values, lin_vjp, lin_jvp, values, ref_vjp, ref_jvp = both(z, cot, d)
    for a, b in zip(jax.tree.leaves((lin_values, lin_vjp, lin_jvp)),
                    jax.tree.leaves((values, ref_vjp, ref_jvp)), strict=True):  # fmt: skip
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10)
