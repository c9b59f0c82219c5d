"""Reliability of what kdto writes and reads (issue 21): the one atomic writer (symlinks, signals,
stale temp files), `--out` checked before any solve, damaged resume chunks recomputed, bad plan
files named, `random-N` bounded and vectorized, and parameters re-validated by `plan`.

The cheap tests (no JAX compile) come first; the last few build detumbling parameters.
"""

import json
import logging
import os
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from kdto import _io
from kdto.batching import store as _resume
from kdto.detumble import cli

ROOT = Path(__file__).resolve().parents[1]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _temps(folder: Path) -> list[Path]:
    return [p for p in folder.rglob(".*") if p.name.endswith(".tmp") or ".tmp." in p.name]


@pytest.fixture
def no_solve(monkeypatch):
    """Fail loudly if a CLI command gets as far as setting up JAX or solving."""

    def boom(*a, **k):
        raise AssertionError("the command started the solve before checking its arguments")

    monkeypatch.setattr(cli, "_setup_jax", boom)
    monkeypatch.setattr(cli, "solve_scenario", boom)


# ------------------------------------------------------------ 3: figures and planted symlinks


def _figure():
    from kdto.detumble import plotting

    plt = plotting._plt()
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    return fig


def test_figure_writer_does_not_follow_a_symlink_planted_at_its_temp_name(tmp_path):
    from kdto.detumble import plotting

    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    figs = tmp_path / "figures"
    figs.mkdir()
    path = figs / "fig5.png"
    # The temp names of the old writer (fixed) and of a guessable mkstemp-like pattern.
    for name in (".fig5.tmp.png", ".fig5.png.tmp"):
        (figs / name).symlink_to(victim)
    out = plotting._save(_figure(), path)
    assert out == path
    assert victim.read_text() == "precious"  # not overwritten with PNG data
    assert not path.is_symlink() and path.read_bytes().startswith(PNG_MAGIC)
    links = sorted(p.name for p in figs.iterdir() if p.is_symlink())
    assert links == [".fig5.png.tmp", ".fig5.tmp.png"]


def test_writer_refuses_a_symlink_at_the_final_name(tmp_path):
    from kdto.detumble import plotting

    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    link = tmp_path / "fig.png"
    link.symlink_to(victim)
    with pytest.raises(_io.SymlinkRefusedError, match="symbolic link"):
        plotting._save(_figure(), link)
    with pytest.raises(_io.SymlinkRefusedError):
        _io.write_json(link, {"a": 1})
    assert victim.read_text() == "precious" and link.is_symlink()
    assert _temps(tmp_path) == []


# ---------------------------------------------------------------- 4: --out before any solve


def _one_line_error(capsys, rc, *words):
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def test_out_that_is_a_file_fails_before_the_solve(tmp_path, capsys, no_solve):
    f = tmp_path / "results"
    f.write_text("not a folder")
    rc = cli.main(["solve", "paper-4.1", "--out", str(f)])
    _one_line_error(capsys, rc, "kdto: error:", "--out", str(f), "not a folder")
    rc = cli.main(["solve", "paper-4.1", "--out", str(f / "sub")])
    _one_line_error(capsys, rc, "--out")


def test_out_on_a_read_only_filesystem_fails_before_the_solve(tmp_path, capsys, no_solve, monkeypatch):  # fmt: skip
    def erofs(*a, **k):
        raise OSError(30, "Read-only file system")

    monkeypatch.setattr(_io.tempfile, "mkstemp", erofs)
    rc = cli.main(["solve", "paper-4.1", "--out", str(tmp_path)])
    _one_line_error(capsys, rc, "not writable", "Read-only file system")


def test_out_with_a_folder_where_the_result_goes_fails_before_the_solve(tmp_path, capsys, no_solve):  # fmt: skip
    (tmp_path / "paper-4.1.json").mkdir()
    rc = cli.main(["solve", "paper-4.1", "--out", str(tmp_path)])
    _one_line_error(capsys, rc, "paper-4.1.json")
    os.rmdir(tmp_path / "paper-4.1.json")
    (tmp_path / "paper-4.1.json").symlink_to(tmp_path / "elsewhere.json")
    rc = cli.main(["solve", "paper-4.1", "--out", str(tmp_path)])
    _one_line_error(capsys, rc, "symbolic link")


def test_missing_out_is_created_and_checked(tmp_path):
    out = _io.check_output_dir(tmp_path / "a" / "b")
    assert out.is_dir() and list(out.iterdir()) == []


# ----------------------------------------------------------------- 8: damaged resume chunks


def test_damaged_json_chunks_are_recomputed_with_a_warning(tmp_path, caplog):
    calls = []

    def work(a, b):
        calls.append((a, b))
        return [{"i": i} for i in range(a, b)]

    meta = {"problem": 1}
    res, counts = _resume.run_chunked(work, 10, 4, tmp_path, meta)
    assert counts == {"computed": 3, "reused": 0}
    files = sorted(tmp_path.glob("chunk_*.json"))
    data = files[0].read_bytes()
    files[0].write_bytes(data[: len(data) // 2])  # truncated
    files[1].write_text("[1, 2, 3]")  # valid JSON, wrong structure
    calls.clear()
    with caplog.at_level(logging.INFO, logger="kdto"):
        res2, counts2 = _resume.run_chunked(work, 10, 4, tmp_path, meta)
    assert res2 == res
    assert counts2 == {"computed": 2, "reused": 1}
    assert calls == [(0, 4), (4, 8)]
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warned) == 2 and str(files[0]) in warned[0] and "recomput" in warned[0]
    assert any("reused 1 of 3" in r.getMessage() for r in caplog.records)  # the resume says so
    _, counts3 = _resume.run_chunked(work, 10, 4, tmp_path, meta)
    assert counts3 == {"computed": 0, "reused": 3}


def test_damaged_npz_chunks_are_recomputed_with_a_warning(tmp_path, caplog):
    import jax

    leaves = [np.arange(12.0).reshape(4, 3), np.arange(4), np.asarray(2.5)]
    template = [jax.ShapeDtypeStruct((1, *x.shape[1:]), x.dtype) if x.ndim else
                jax.ShapeDtypeStruct((), x.dtype) for x in leaves]  # fmt: skip
    codec = _resume.NpzLeaves(template)
    path = codec.path(tmp_path, 0, 4)
    assert path == tmp_path / "chunk_000000000_000000004.npz"
    assert codec.save(path, leaves, "tag", 0, 4) is leaves
    assert codec.size(leaves) == 4
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # truncated: recomputed, not a BadZipFile
    assert _resume.load_chunk(codec, path, "tag", None) is None
    with pytest.raises(zipfile.BadZipFile):  # the codec raises; load_chunk makes it None
        codec.load(path, "tag", 4)
    path.write_bytes(data)
    got = _resume.load_chunk(codec, path, "tag", 4)
    assert all(np.array_equal(a, b) for a, b in zip(got, leaves, strict=True))
    assert all(a.dtype == b.dtype for a, b in zip(got, leaves, strict=True))
    caplog.clear()
    with caplog.at_level(logging.DEBUG, logger="kdto"):
        # Another problem: recomputed, quietly (no warning).
        assert codec.load(path, "other", 4) is None
        assert _resume.load_chunk(codec, path, "other", 4) is None
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert _resume.load_chunk(codec, path, "tag", 5) is None  # wrong member count
    # Another structure (a template of other leaves, shapes or dtypes): recomputed.
    for other in (template[:2], [template[1], template[0], template[2]],
                  [jax.ShapeDtypeStruct((1, 4), np.float64), *template[1:]],
                  [jax.ShapeDtypeStruct((1, 3), np.float32), *template[1:]]):  # fmt: skip
        assert _resume.load_chunk(_resume.NpzLeaves(other), path, "tag", 4) is None
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="kdto"):
        for cut in (len(data) // 2, len(data) - 30, 10):
            path.write_bytes(data[:cut])  # truncated
            assert _resume.load_chunk(codec, path, "tag", 4) is None
        path.write_bytes(b"\0" * len(data))  # garbage
        assert _resume.load_chunk(codec, path, "tag", 4) is None
    assert len([r for r in caplog.records if "recomputing" in r.getMessage()]) >= 4
    assert _temps(tmp_path) == []


def test_npz_chunks_through_run_chunked_resume_and_recompute(tmp_path, caplog):
    """The unified store with the `NpzLeaves` codec: a rerun reuses every chunk, a damaged one
    is recomputed with a warning, another problem's chunks are recomputed quietly."""
    import jax

    calls = []

    def work(a, b):
        calls.append((a, b))
        return [np.arange(a, b, dtype=np.float64)[:, None] * np.ones(3), np.arange(a, b),
                np.asarray(2.5)]  # fmt: skip

    template = [jax.ShapeDtypeStruct((1, 3), np.float64),
                jax.ShapeDtypeStruct((1,), np.arange(1).dtype),
                jax.ShapeDtypeStruct((), np.float64)]  # fmt: skip
    codec = _resume.NpzLeaves(template)
    meta = {"problem": 2}
    parts, counts = _resume.run_chunked(work, 10, 4, tmp_path, meta, codec=codec)
    assert counts == {"computed": 3, "reused": 0}
    assert [int(p[0].shape[0]) for p in parts] == [4, 4, 2]
    files = sorted(tmp_path.glob("chunk_*.npz"))
    assert len(files) == 3
    data = files[1].read_bytes()
    files[1].write_bytes(data[: len(data) // 2])  # truncated
    calls.clear()
    with caplog.at_level(logging.INFO, logger="kdto"):
        parts2, counts2 = _resume.run_chunked(work, 10, 4, tmp_path, meta, codec=codec)
    assert counts2 == {"computed": 1, "reused": 2} and calls == [(4, 8)]
    for p, q in zip(parts, parts2, strict=True):
        assert all(np.array_equal(a, b) for a, b in zip(p, q, strict=True))
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warned) == 1 and str(files[1]) in warned[0] and "recomput" in warned[0]
    assert any("reused 2 of 3" in r.getMessage() for r in caplog.records)
    caplog.clear()
    calls.clear()
    with caplog.at_level(logging.INFO, logger="kdto"):
        _, counts3 = _resume.run_chunked(work, 10, 4, tmp_path, {"problem": 3}, codec=codec)
    assert counts3 == {"computed": 3, "reused": 0} and len(calls) == 3
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert _temps(tmp_path) == []


# ------------------------------------------------------------------- 9: bad plan JSON files


def test_bad_plan_json_names_the_file_and_the_key(tmp_path):
    from kdto.detumble import sim as S

    good = {"T_s": 2.0, "joints": {"t_s": [0, 1], "q_rad": [[0] * 14] * 2,
            "qdot_rad_s": [[0] * 14] * 2, "qddot_rad_s2": [[0] * 14] * 2},
            "dense": {"t_s": [0, 1], "states": [[0] * 12] * 2, "controls": [[0] * 12] * 2}}  # fmt: skip
    p = tmp_path / "plan.json"
    p.write_text(json.dumps({"scenario": "x", "cases": [good, good]}))
    cases, batched = S.load_plan(p)
    assert batched and len(cases) == 2
    p.write_text(json.dumps(good)[:50])  # truncated
    with pytest.raises(_io.FileFormatError, match="plan.json.*not valid JSON"):
        S.load_plan(p)
    for doc, words in (
        ({"cases": 5}, ["'cases'"]),
        (5, ["not a plan"]),
        ({"T_s": 1.0}, ["missing key 'joints.t_s'"]),
        ({"cases": [good, {**good, "dense": {"t_s": [0, 1]}}]}, ["case 1", "missing key 'dense.states'"]),
        ({**good, "T_s": "soon"}, ["'T_s' must be a number"]),
        ({**good, "joints": {**good["joints"], "q_rad": 3}}, ["'joints.q_rad'"]),
    ):  # fmt: skip
        p.write_text(json.dumps(doc))
        with pytest.raises(_io.FileFormatError) as e:
            S.load_plan(p)
        assert str(p) in str(e.value), e.value
        for w in words:
            assert w in str(e.value), (w, str(e.value))


def test_kdto_simulate_on_a_truncated_plan_is_one_line_naming_the_file(tmp_path, capsys, monkeypatch):  # fmt: skip
    monkeypatch.setattr(cli, "_setup_jax", lambda: None)
    (tmp_path / "paper-4.1.json").write_text('{"scenario": "paper-4.1", "T_s": 3.')
    rc = cli.main(["simulate", "paper-4.1", "--out", str(tmp_path)])
    _one_line_error(capsys, rc, str(tmp_path / "paper-4.1.json"), "not valid JSON")


# ------------------------------------------------------------------------ 10: random-N bound


def test_random_n_is_bounded_before_any_work(monkeypatch, capsys, no_solve):
    from kdto.detumble import models
    from kdto.detumble import scenarios as S

    def boom(*a, **k):
        raise AssertionError("states were being generated")

    for f in ("random_params", "near_41_params"):
        monkeypatch.setattr(S, f, boom)
    monkeypatch.setattr(models, "load", boom)
    for name in ("random-1000000", "near-4.1-100001"):
        with pytest.raises(ValueError, match=f"N <= {S.MAX_STATES}"):
            S.get(name)
    assert S.parse(f"random-{S.MAX_STATES}") == ("random", S.MAX_STATES)
    rc = cli.main(["solve", "random-1000000"])
    _one_line_error(capsys, rc, "random-N needs N <= 100000")


# -------------------------------------------------------- 11: signals and stale temp files


def test_a_failing_write_leaves_no_temp_and_the_old_file(tmp_path):
    path = tmp_path / "r.json"
    _io.write_json(path, {"old": True})

    def half(f):
        f.write(b"x" * 100_000)
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="fire"):
        _io.atomic_write(path, half)
    assert _io.read_json(path) == {"old": True}
    assert _temps(tmp_path) == []
    # npz through the same writer
    _io.atomic_write(tmp_path / "a.npz", lambda f: np.savez(f, x=np.arange(3)))
    with np.load(tmp_path / "a.npz") as z:
        assert z["x"].tolist() == [0, 1, 2]
    assert oct((tmp_path / "a.npz").stat().st_mode & 0o777) != oct(0o600)  # umask, not private


_WRITER = r"""
import importlib.util, sys, time
spec = importlib.util.spec_from_file_location("kio", sys.argv[1])
io_ = importlib.util.module_from_spec(spec)
spec.loader.exec_module(io_)  # kdto/_io.py alone: no JAX import

def slow(f):
    f.write(b"x" * 5_000_000)
    f.flush()
    print("WRITING", flush=True)
    time.sleep(60)

io_.atomic_write(sys.argv[2], slow)
"""


def test_sigterm_during_a_write_removes_the_temp_file(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "big.json").write_text('{"old": 1}')
    p = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(ROOT / "kdto" / "_io.py"), str(out / "big.json")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert p.stdout.readline().strip() == "WRITING", p.stderr.read()
        assert len(_temps(out)) == 1  # the full-size temp file exists now
        p.send_signal(signal.SIGTERM)
        rc = p.wait(timeout=30)
    finally:
        p.kill()
    assert rc == 143, (rc, p.stderr.read())
    assert _temps(out) == []
    assert (out / "big.json").read_text() == '{"old": 1}'


def test_handler_is_only_installed_during_a_write_and_chains(tmp_path):
    before = signal.getsignal(signal.SIGTERM)
    seen = []
    _io.atomic_write(tmp_path / "a", lambda f: seen.append(signal.getsignal(signal.SIGTERM)))
    assert seen == [_io._on_signal] and signal.getsignal(signal.SIGTERM) == before


def test_stale_temp_files_are_removed_at_cli_start(tmp_path, monkeypatch, capsys):
    old = time.time() - 3600
    stale = [tmp_path / ".paper-4.1.json.ab12cd_9.tmp", tmp_path / "figures" / ".fig5.tmp.png",
             tmp_path / ".partial" / "k" / ".chunk_00000000_00000004.json.zzzzzzzz.tmp"]  # fmt: skip
    fresh = tmp_path / ".paper-4.1.json.fresh123.tmp"  # a live writer's
    other = [tmp_path / "notes.tmp", tmp_path / ".hidden", tmp_path / "paper-4.1.json"]
    for p in [*stale, fresh, *other]:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("x")
    for p in [*stale, *other]:
        os.utime(p, (old, old))
    calls = []
    monkeypatch.setattr(cli, "_setup_jax", lambda: None)
    monkeypatch.setattr(cli, "solve_scenario", lambda *a, **k: calls.append(a) or ({}, []))
    assert cli.main(["solve", "paper-4.1", "--out", str(tmp_path)]) == 0
    assert calls == [("paper-4.1",)]
    assert not any(p.exists() for p in stale)
    assert fresh.exists() and all(p.exists() for p in other)
    assert "stale temp file" in capsys.readouterr().out


# ------------------------------------------------------ 12: plan re-validates its parameters


@pytest.fixture(scope="module")
def params(model):
    from kdto.detumble import scenarios

    return scenarios.get("paper-4.1", model).params, scenarios.get("paper-table4", model).params


def test_plan_rejects_parameters_edited_after_make_params(params, monkeypatch):
    import equinox as eqx
    import jax.numpy as jnp

    from kdto.detumble import plan as P

    def boom(*a, **k):
        raise AssertionError("solved edited parameters")

    monkeypatch.setattr(P, "solve", boom)
    monkeypatch.setattr(P, "solve_batch", boom)
    p, batch = params
    edits = (
        (lambda r: r.w1, jnp.asarray(-1.0), "'w1'"),
        (lambda r: r.T_max, jnp.asarray(0.1), "T_min <= T_max"),
        (lambda r: r.reach_fraction, jnp.asarray(1.5), "reach_fraction"),
        (lambda r: r.s_fin, p.s_fin.at[2].set(5.0), "'s_fin' position"),
        (lambda r: r.q_ini, p.q_ini.at[0].add(0.2), "'q_ini' does not close"),
        (lambda r: r.robot.base_mass, jnp.asarray(-1.0), "base mass"),
    )
    for where, value, words in edits:
        with pytest.raises(ValueError, match=words):
            P.plan(eqx.tree_at(where, p, value), measure_compile=False)
    bad = eqx.tree_at(lambda r: r.w2, batch, batch.w2.at[2].set(-3.0))
    with pytest.raises(ValueError, match=r"'w2'.*batch member 2"):
        P.plan_batch(bad)
    P.validate_params(p)  # the parameters as make_params built them pass
    P.validate_params(batch, batched=True)


def test_plan_batch_passes_its_batch_mode_and_checks_it_first(params, monkeypatch):
    """`plan_batch(..., batch=...)` reaches `solve_batch` (`stream_slots=...`: `solve_stream`);
    a bad value fails before anything compiles (the batch analysis would start compiling on
    the second core first)."""
    import jax

    from kdto.detumble import plan as P

    seen = {}

    class Stop(Exception):
        pass

    def record(*a, **k):
        seen.update(k)
        raise Stop

    def no_compile(*a, **k):
        raise AssertionError("compiled before checking batch")

    monkeypatch.setattr(P, "solve_batch", record)
    monkeypatch.setattr(P, "_batch_analysis_ahead", no_compile)
    batch = params[1]
    with pytest.raises(ValueError, match="batch must be 'vmap', 'map' or 'compact'; got 'pmap'"):
        P.plan_batch(batch, batch="pmap")
    with pytest.raises(Stop):
        P.plan_batch(batch, batch="compact", compile_analysis_ahead=False)
    assert seen["batch"] == "compact"
    # `stream_slots`: kdto.solve_stream with a tail of 1/8 of the slots, checked first too.
    monkeypatch.setattr(P, "solve_stream", record)
    for bad in (0, 2.5, True):
        with pytest.raises(
            ValueError, match=f"stream_slots must be None or an integer >= 1; got {bad}"
        ):
            P.plan_batch(batch, stream_slots=bad)
    seen.clear()
    with pytest.raises(Stop):
        P.plan_batch(batch, stream_slots=16, compile_analysis_ahead=False)
    b = len(jax.tree_util.tree_leaves(batch)[0])
    assert (seen["slots"], seen["chunk"], seen["tail_slots"]) == (
        min(16, b),
        10,
        -(-min(16, b) // 8),
    )


# ------------------------------------------------------------- 10: random-N generation


def _sequential_random_states(model, n, seed=0):
    """The one-state-at-a-time sampler that `random_params` replaced (kdto 0.1.0)."""
    import jax.numpy as jnp

    from kdto.detumble import problem as dt

    rng = np.random.default_rng(seed)
    states = []
    for _ in range(n):
        s = np.zeros(12)
        while True:
            s[:3] = np.array([0.0, 0.0, 0.4]) + rng.uniform(-0.15, 0.15, 3)
            s[3:6] = rng.uniform(-0.2, 0.2, 3)
            if float(jnp.max(dt.reach_ratios(model, jnp.asarray(s)))) <= 0.85:
                break
        s[6:9] = rng.uniform(-0.15, 0.15, 3)
        s[9:12] = rng.uniform(-0.05, 0.05, 3)
        states.append(s)
    return np.stack(states)


def test_random_n_is_vectorized_with_progress_and_keeps_its_states(model, monkeypatch, caplog):
    from kdto.detumble import problem as dt
    from kdto.detumble import scenarios as S

    want = _sequential_random_states(model, 6)
    made = []
    real = dt.make_params
    monkeypatch.setattr(dt, "make_params", lambda *a, **k: made.append(1) or real(*a, **k))
    # Blocks of 4: 6 states need two of everything.
    monkeypatch.setattr(S, "_BLOCK", 4, raising=False)
    with caplog.at_level(logging.INFO, logger="kdto"):
        p = S.random_params(model, 6)
    np.testing.assert_array_equal(np.asarray(p.s_ini), want)  # the same states as before
    assert len(made) == 1  # one make_params for the shared fields, not one per member
    msgs = [r.getMessage() for r in caplog.records]
    assert any("random states 6/6" in m for m in msgs), msgs
    assert any("inverse kinematics 6/6" in m for m in msgs), msgs
    from kdto.detumble import robot

    res = [robot.closure_residual(model, p.q_ini[i], p.s_ini[i]) for i in range(6)]
    assert max(float(np.max(np.abs(np.asarray(r)))) for r in res) < 1e-9
