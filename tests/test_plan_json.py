"""Plan JSON that travels (issue "What a user hits first"): `schema_version`, `provenance`, the
compact form, the plan reader (`kdto.detumble.record.load_plan`, also `kdto.detumble.sim.load_plan`)
on old, new and compact files and its round trip with the planner's record, and the progress that
`kdto.detumble.plan.plan` logs.  No solver is compiled: the plan is a stand-in with the real shapes and
the refinement runs on the scripted solves of tests/test_plan.py."""

from __future__ import annotations

import json
import logging
from types import SimpleNamespace

import numpy as np
import pytest

from kdto import _io
from kdto.detumble import plan as P
from kdto.detumble import scenarios

K, N = 41, 4  # dense samples, segments


def _series(k, *shape):
    return np.linspace(0.0, 1.0, k * int(np.prod(shape))).reshape(k, *shape)


@pytest.fixture(scope="module")
def stand_in():
    """A `Plan` of the real parameters with a stand-in solution and analysis (the shapes of a
    4-segment Hermite-Simpson plan, values made up)."""
    sc = scenarios.get("paper-4.1")
    p = sc.params
    s = np.asarray(p.s_ini)
    terms = {"time": 1.0, "disturbance": 0.5, "singularity": 0.0, "force": 0.25, "regularization": 0.0}  # fmt: skip
    base = SimpleNamespace(
        position=_series(K, 3), euler=_series(K, 3), quat=_series(K, 4), twist=_series(K, 6),
        angle=np.linspace(0, 1, K),
    )  # fmt: skip
    A = SimpleNamespace(
        t=np.linspace(0, 2, K), states=np.tile(s, (K, 1)), controls=_series(K, 12),
        ee_position=_series(K, 2, 3), ee_twist=_series(K, 2, 6), q=_series(K, 14),
        qdot=_series(K, 14), qddot=_series(K, 14), closure_position=np.zeros(K),
        closure_orientation=np.zeros(K), manipulability=np.linspace(0.1, 0.2, K),
        disturbance=_series(K, 6), base_momentum=base, base_rigid=base,
        continuous=SimpleNamespace(integrals=dict(terms)), lower_bound=np.float64(0.1),
        angular_momentum_change=np.ones(3), terms_grid=dict(terms),
    )  # fmt: skip
    t_n = np.linspace(0, 2, 2 * N + 1)
    sol = SimpleNamespace(
        nodes=(t_n, np.tile(s, (2 * N + 1, 1)), _series(2 * N + 1, 12)), T=2.0, cost=1.75,
        method="hermite_simpson", num_segments=N,
        iterations=SimpleNamespace(outer=np.int32(7), inner=np.int32(30)),
        max_defect=1e-10, max_bound_violation=0.0, kkt_residual=1e-9,
    )  # fmt: skip
    checks = P.Checks(
        converged=True, status="converged", max_defect=1e-10, cost_grid=1.75,
        cost_continuous=1.75, gap=0.0, gap_ok=True, lower_bound=0.1, bound_ok=True,
        resim_error=0.0, resim_ok=True, closure_m=0.0, closure_ok=True, min_cos_beta=0.9,
        beta_at_bound=False,
    )  # fmt: skip
    return P.Plan("nominal", p, sc.config, sol, A, checks, [{"segments": N}], 1.0, 2.0)


STABLE = ("scenario", "status", "converged", "T_s", "cost_grid", "cost_continuous", "terms",
          "nodes", "dense", "joints", "closure_residual_m", "manipulability")  # fmt: skip


def test_plan_json_carries_its_schema_version_and_provenance(stand_in):
    d = P.plan_json(stand_in, "paper-4.1")
    for k in STABLE:
        assert k in d, k
    assert d["schema_version"] == P.PLAN_SCHEMA_VERSION and isinstance(d["schema_version"], int)
    prov = d["provenance"]
    for k in ("kdto", "jax", "device", "written_utc", "command"):
        assert k in prov, k
    assert d["compact"] is False
    json.dumps(_io.to_jsonable(d))  # plain data


def test_compact_plan_json_keeps_the_nodes_and_scalars_only(stand_in):
    full = P.plan_json(stand_in, "paper-4.1")
    c = P.plan_json(stand_in, "paper-4.1", dense=False)
    assert c["compact"] is True and c["schema_version"] == P.PLAN_SCHEMA_VERSION
    for k in ("dense", "joints", "end_effectors", "manipulability", "disturbance_wrench"):
        assert k not in c, k
    assert "ratio_dense" not in c["reach"] and "t_s" not in c["base_momentum_prediction"]
    for k in ("T_s", "cost_grid", "checks", "solver", "problem", "M_d", "min_manipulability",
              "closure_residual_m", "provenance"):  # fmt: skip
        plain = _io.to_jsonable  # arrays as lists: compared by value
        assert plain(c[k]) == plain(full[k]) or k == "provenance", k
    assert c["base_momentum_prediction"]["M_d"] == full["base_momentum_prediction"]["M_d"]
    np.testing.assert_array_equal(c["nodes"]["states"], full["nodes"]["states"])
    size = lambda d: len(json.dumps(_io.to_jsonable(d)))
    assert size(c) < size(full) / 2


# -------------------------------------------------------------------------------- the loader


def _case(**extra):
    """The least a plan case holds for `kdto.detumble.record.from_json` (`record._REQUIRED`)."""
    t = [0.0, 0.5, 1.0]
    q = [[0.0] * 14] * 3
    return {"T_s": 1.0, "joints": {"t_s": t, "q_rad": q, "qdot_rad_s": q, "qddot_rad_s2": q},
            "dense": {"t_s": t, "states": [[0.0] * 12] * 3, "controls": [[0.0] * 12] * 3},
            **extra}  # fmt: skip


def _write(tmp_path, doc, name="plan.json"):
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return path


@pytest.fixture(scope="module")
def load_plan():
    pytest.importorskip("mujoco")
    from kdto.detumble.sim import load_plan

    return load_plan


@pytest.mark.parametrize("extra", [{}, {"schema_version": 0}, {"schema_version": 1}])
def test_loader_reads_older_and_current_files(tmp_path, load_plan, extra):
    cases, batched = load_plan(_write(tmp_path, _case(**extra)))
    assert len(cases) == 1 and not batched
    doc = {"scenario": "x", "cases": [_case(**extra), _case(**extra)], **extra}
    cases, batched = load_plan(_write(tmp_path, doc))
    assert len(cases) == 2 and batched


def _roundtrip(d):
    return json.loads(json.dumps(_io.to_jsonable(d)))


def _assert_same_record(a, b):
    import jax

    from kdto.detumble import record as R

    assert isinstance(a, R.PlanRecord) and isinstance(b, R.PlanRecord)
    assert (a.scenario, a.label) == (b.scenario, b.label)
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb  # the same fields present (predictions, wrench)
    for x, y in zip(la, lb, strict=True):
        np.testing.assert_array_equal(np.asarray(x, dtype=float), np.asarray(y, dtype=float))


def test_the_planners_record_survives_its_json(stand_in, tmp_path):
    """`plan.record` -> `plan_json` -> file -> `record.load_plan`: the same record, masses and
    inertias included; and the reader's dict entry (`from_json`) agrees."""
    from kdto.detumble import record as R

    rec = P.record(stand_in, "paper-4.1")
    assert rec.base_prediction is not None and rec.disturbance_wrench.shape == (K, 6)
    np.testing.assert_array_equal(
        rec.target_inertia, np.diag(np.asarray(stand_in.params.robot.target.inertia))
    )
    path = tmp_path / "plan.json"
    _io.write_json(path, P.plan_json(stand_in, "paper-4.1"))
    [back], batched = R.load_plan(path)
    assert not batched
    _assert_same_record(rec, back)
    _assert_same_record(rec, R.from_json(_roundtrip(R.to_json(rec))))


def test_an_older_file_without_inertias_gets_its_scenarios(stand_in):
    """Files written before the inertias were part of the plan: the named scenario's case with
    the file's masses gives them (the simulator does not look scenarios up)."""
    from kdto.detumble import record as R

    d = _roundtrip(P.plan_json(stand_in, "paper-4.1"))
    for k in ("base_inertia_kg_m2", "target_inertia_kg_m2"):
        del d["problem"][k]
    d.pop("schema_version")  # version 0: the same layout
    _assert_same_record(P.record(stand_in, "paper-4.1"), R.from_json(d))


def test_the_loader_checks_the_dense_rows_and_defaults_to_the_mjcf(tmp_path, load_plan):
    from kdto.detumble import record as R

    [rec], _ = load_plan(_write(tmp_path, _case()))
    assert isinstance(rec, R.PlanRecord) and rec.base_prediction is None
    mjcf = R.mjcf_mass_properties()
    assert rec.mass_properties == {k: np.asarray(v).tolist() for k, v in mjcf.items()}
    np.testing.assert_array_equal(rec.s_ini, np.zeros(12))  # no `problem`: the first state
    bad = _case()
    bad["dense"]["controls"] = [[0.0] * 12] * 2
    with pytest.raises(_io.FileFormatError, match="'dense.controls' has 2 rows"):
        load_plan(_write(tmp_path, bad))


@pytest.mark.parametrize("where", ["case", "batch", "member"])
def test_loader_refuses_a_newer_schema_in_one_line_naming_the_file(tmp_path, load_plan, where):
    v = P.PLAN_SCHEMA_VERSION + 1
    doc = {
        "case": _case(schema_version=v),
        "batch": {"cases": [_case()], "schema_version": v},
        "member": {"cases": [_case(), _case(schema_version=v)]},
    }[where]
    path = _write(tmp_path, doc)
    with pytest.raises(_io.FileFormatError) as e:
        load_plan(path)
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg and f"schema_version {v}" in msg


@pytest.mark.parametrize("bad", ["1", 1.0, -1, True])
def test_loader_refuses_a_malformed_schema_version(tmp_path, load_plan, bad):
    path = _write(tmp_path, _case(schema_version=bad))
    with pytest.raises(_io.FileFormatError, match="schema_version"):
        load_plan(path)


def test_loader_says_a_compact_file_lacks_the_dense_samples(tmp_path, load_plan, stand_in):
    c = _io.to_jsonable(P.plan_json(stand_in, "paper-4.1", dense=False))
    path = _write(tmp_path, c)
    with pytest.raises(_io.FileFormatError, match="compact") as e:
        load_plan(path)
    assert "\n" not in str(e.value) and str(path) in str(e.value)
    path = _write(tmp_path, {"cases": [c]}, "batch.json")
    with pytest.raises(_io.FileFormatError, match="--compact"):
        load_plan(path)


def test_the_pipeline_writes_the_compact_file(tmp_path, stand_in, monkeypatch):
    """`solve_scenario(compact=True)` writes the compact form; the returned dict stays dense."""
    from kdto.detumble import pipeline

    monkeypatch.setattr(P, "plan", lambda *a, **kw: stand_in)
    res, paths = pipeline.solve_scenario("paper-4.1", out=tmp_path, figures=False, compact=True)
    on_disk = _io.read_json(paths[0])
    assert on_disk["compact"] is True and "dense" not in on_disk and "dense" in res
    assert on_disk["schema_version"] == P.PLAN_SCHEMA_VERSION and "wall_time_s" in on_disk


# ------------------------------------------------------------------------ progress while planning


def test_plan_logs_and_beats_each_phase(monkeypatch, caplog):
    from test_plan import R, _scripted_plan

    phases = []
    monkeypatch.setattr(P, "beat", phases.append)
    monkeypatch.setattr(P, "validate_params", lambda *a, **kw: None)  # the stand-in params
    logger = logging.getLogger("kdto.detumble.plan")
    logger.addHandler(caplog.handler)  # the CLI's "kdto" logger may not propagate to the root
    caplog.set_level(logging.INFO, logger="kdto.detumble.plan")
    try:
        script = {(25, "default"): (R.converged, False), (50, "warm25"): (R.converged, True)}
        pl, calls = _scripted_plan(monkeypatch, script, num_segments=25)
    finally:
        logger.removeHandler(caplog.handler)
    assert pl.checks.ok and calls == [(25, "default"), (50, "warm25")]
    text = [r.getMessage() for r in caplog.records if r.name == "kdto.detumble.plan"]
    joined = "\n".join(text)
    for words in (
        "solving on 25 segments (a new mesh compiles",
        "solved on 25 segments: converged",
        "checking in continuous time",
        "failed gap_ok",
        "refining to 50 segments",
        "solving on 50 segments (refined from 25",
        "planned: ok on 50 segments",
    ):
        assert words in joined, (words, joined)
    assert phases[0] == "solving on 25 segments"
    assert any(ph.startswith("checking 25 segments") for ph in phases)
    assert any(ph.startswith("solving on 50 segments") for ph in phases)
