"""`Solution.save` / `kdto.load` (issue 20, "results that travel"): a round trip is exact, a
batch round-trips, the file carries its schema and provenance, and a bad file is named."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kdto
from kdto._serialize import SCHEMA_VERSION


def _block():
    return kdto.OCP(
        dynamics=lambda t, x, u, p: jnp.stack([x[1], u[0]]),
        running_cost=lambda t, x, u, p: p["w"] * u[0] ** 2,
        x0=[0.0, 0.0],
        xT=[1.0, 0.0],
        time_bounds=(1.0, 1.0),
        num_controls=1,
    )


def _same(a, b):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb
    for x, y in zip(la, lb, strict=True):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.fixture(scope="module")
def sols():
    solver = kdto.AugmentedLagrangian(inner=kdto.BarrierNewton())
    one = kdto.solve(_block(), {"w": 1.0}, num_segments=8, solver=solver)
    many = kdto.solve_batch(_block(), {"w": jnp.array([1.0, 2.0])}, num_segments=8, solver=solver)
    return one, many


def test_round_trip_is_exact_and_usable(sols, tmp_path):
    one, _ = sols
    path = one.save(tmp_path / "block.npz")
    back = kdto.load(path)
    _same(one, back)
    # the loaded solution works like the original (its interpolant, its static fields)
    t = jnp.linspace(0.0, 1.0, 5)
    np.testing.assert_array_equal(back.interpolate(t)[0], one.interpolate(t)[0])
    assert back.method == one.method and back.num_segments == one.num_segments


def test_batched_round_trip(sols, tmp_path):
    _, many = sols
    _same(many, kdto.load(many.save(tmp_path / "batch.npz")))


def test_file_carries_schema_and_provenance(sols, tmp_path):
    one, _ = sols
    path = one.save(tmp_path / "block.npz")
    with np.load(path, allow_pickle=False) as f:
        meta = json.loads(str(f["__meta__"]))
    assert meta["schema_version"] == SCHEMA_VERSION
    prov = meta["provenance"]
    assert prov["kdto"] == kdto.__version__ and prov["jax"] == jax.__version__
    assert prov["device"].startswith(jax.devices()[0].platform)
    assert prov["written_utc"].endswith("+00:00")


def test_bad_files_are_named(sols, tmp_path):
    one, _ = sols
    path = one.save(tmp_path / "block.npz")
    cut = tmp_path / "cut.npz"
    cut.write_bytes(path.read_bytes()[:200])
    with pytest.raises(ValueError, match="cut.npz"):
        kdto.load(cut)
    other = tmp_path / "other.npz"
    np.savez(other, a=np.zeros(3))
    with pytest.raises(ValueError, match="other.npz"):
        kdto.load(other)
    newer = tmp_path / "newer.npz"
    with np.load(path, allow_pickle=False) as f:
        data = {k: f[k] for k in f.files}
    meta = json.loads(str(data.pop("__meta__")))
    meta["schema_version"] = SCHEMA_VERSION + 1
    np.savez(newer, __meta__=np.array(json.dumps(meta)), **data)
    with pytest.raises(ValueError, match="newer than this kdto reads"):
        kdto.load(newer)


def test_a_schema_1_file_without_path_equalities_still_loads(sols, tmp_path):
    """Schema 2 added `multipliers.path_equality` and `max_path_equality_violation`; a file of
    schema 1 (written before path equalities existed) loads with them zero-sized."""
    for sol, name in zip(sols, ("one", "many"), strict=True):
        path = sol.save(tmp_path / f"{name}.npz")
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
        meta = json.loads(str(data.pop("__meta__")))
        meta["schema_version"] = 1
        del data["multipliers.path_equality"], data["max_path_equality_violation"]
        old = tmp_path / f"{name}-v1.npz"
        np.savez(old, __meta__=np.array(json.dumps(meta)), **data)
        back = kdto.load(old)
        _same(sol, back)  # the saved arrays were zero-sized / zero already
        assert back.multipliers.path_equality.shape == sol.x.shape[:-1] + (0,)
