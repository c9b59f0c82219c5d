"""Progress bars (tqdm, on stderr): off by default in the library, opt-in with `progress=True`
on `kdto.solve_stream` and on chunked `kdto.solve_batch` runs (`kdto.batching.store`), and
shown by the CLI's pipeline over a batched scenario's cases.  A bar never changes a result."""

import re
import types

import jax.numpy as jnp
import numpy as np
import pytest
from problems import BLOCK_P

import kdto
from kdto.batching import store

N_SEG = 10
SOLVER = kdto.InteriorPoint()
FIELDS = ("status", "cost", "T", "x", "u")


def _params(n=6):
    return {"xf": jnp.linspace(0.5, 1.5, n), "umax": jnp.full(n, 10.0)}


def _same(a, b):
    for f in FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)), f)


def _bar_line(err: str, desc: str) -> str:
    """The last state of the bar `desc` written to stderr (tqdm redraws it after `\\r`)."""
    states = [s for s in re.split(r"[\r\n]", err) if s.startswith(desc)]
    assert states, f"no {desc!r} bar on stderr: {err!r}"
    return states[-1]


def test_solve_stream_progress_bar_same_result(capsys):
    kw = dict(num_segments=N_SEG, solver=SOLVER, slots=2, chunk=3)
    quiet = kdto.solve_stream(BLOCK_P, _params(), **kw)
    assert capsys.readouterr().err == ""  # off by default
    shown = kdto.solve_stream(BLOCK_P, _params(), progress=True, **kw)
    err = capsys.readouterr().err
    _same(shown, quiet)
    assert bool(jnp.all(shown.converged))
    assert "6/6" in _bar_line(err, "kdto.solve_stream")
    off = kdto.solve_stream(BLOCK_P, _params(), progress=False, **kw)
    assert capsys.readouterr().err == ""
    _same(off, quiet)


def test_chunked_solve_batch_progress_bar_same_result(capsys):
    kw = dict(num_segments=N_SEG, solver=SOLVER, chunk_size=2)
    quiet = kdto.solve_batch(BLOCK_P, _params(), **kw)
    assert capsys.readouterr().err == ""
    shown = kdto.solve_batch(BLOCK_P, _params(), progress=True, **kw)
    err = capsys.readouterr().err
    _same(shown, quiet)
    assert "6/6" in _bar_line(err, "kdto: chunks")


def test_run_chunked_progress_forms(tmp_path, capsys):
    work = lambda a, b: list(range(a, b))
    items, _ = store.run_chunked(work, 7, 3, None, "t")
    assert capsys.readouterr().err == ""
    seen = []
    assert (
        store.run_chunked(work, 7, 3, None, "t", progress=lambda k, n: seen.append((k, n)))[0]
        == items
    )
    assert seen == [(1, 3), (2, 3), (3, 3)]  # a callable: (chunks done, chunks)
    # a bar counts members, reused chunks included
    store.run_chunked(work, 7, 3, tmp_path, "t")
    capsys.readouterr()
    again, counts = store.run_chunked(work, 7, 3, tmp_path, "t", progress=True)
    assert again == items and counts == {"computed": 0, "reused": 3}
    assert "7/7" in _bar_line(capsys.readouterr().err, "kdto: chunks")
    with pytest.raises(TypeError, match="progress must be"):
        store.run_chunked(work, 7, 3, None, "t", progress="yes")


def test_pipeline_shows_a_bar_over_the_cases(monkeypatch, tmp_path, capsys):
    """`kdto solve` of a batched scenario: one bar over its cases (planning stubbed out)."""
    from kdto.detumble import pipeline
    from kdto.detumble import plan as P
    from kdto.detumble import scenarios as S

    n = 5
    sc = types.SimpleNamespace(
        size=n, batched=True, params={"a": np.arange(n)}, labels=[f"#{i}" for i in range(n)],
        config=None, description="stub", extra={},
    )  # fmt: skip
    monkeypatch.setattr(S, "get", lambda name, attitude="euler": sc)

    def plan_batch(sub, config, *, labels, progress=None, **kw):
        for i in range(len(labels)):
            progress(i + 1, len(labels), None)
        return list(labels)

    monkeypatch.setattr(P, "plan_batch", plan_batch)
    case = dict(status="converged", T_s=1.0, cost_grid=1.0, cost_continuous=1.0, M_d=0.0)
    monkeypatch.setattr(P, "plan_json", lambda pl, name, method: dict(case, label=pl))
    res, _ = pipeline.solve_scenario("stub", out=tmp_path, figures=False, chunk=2)
    assert [c["label"] for c in res["cases"]] == sc.labels
    assert "5/5" in _bar_line(capsys.readouterr().err, "  stub")
    # a rerun reuses every chunk from `.partial`, and the bar still counts every case
    pipeline.solve_scenario("stub", out=tmp_path, figures=False, chunk=2)
    assert "5/5" in _bar_line(capsys.readouterr().err, "  stub")
    pipeline.solve_scenario("stub", out=tmp_path, figures=False, chunk=2, quiet=True)
    assert capsys.readouterr().err == ""
