"""The `kdto` command line (issue 20, point 8): `--version`, `kdto scenarios`, help on every flag,
one-line errors (exit 2, no traceback) for unknown scenarios and bad values, `--quiet` /
`--verbose`; and the package metadata (LICENSE, SPDX license, py.typed).  No test here solves.
"""

import argparse
import logging
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import kdto
import kdto.detumble
from kdto.detumble import cli

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def stub_solve(monkeypatch):
    """`kdto solve` up to the solve: the stub logs at each level and records its arguments."""
    calls = []

    def solve(name, **kw):
        calls.append((name, kw))
        log = logging.getLogger("kdto")
        log.debug("DEBUG-LINE")
        log.info("INFO-LINE")
        log.warning("WARNING-LINE")
        return {}, []

    monkeypatch.setattr(cli, "_setup_jax", lambda: None)
    monkeypatch.setattr(cli, "solve_scenario", solve)
    return calls


def _one_line(text):
    lines = text.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in text, text
    return lines[0]


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"kdto {kdto.__version__}"


def test_scenarios_lists_every_name_with_a_description(capsys):
    assert cli.main(["scenarios"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    names = kdto.detumble.scenarios.names()
    assert [ln.split()[0] for ln in lines] == names
    assert "random-N" in names and "near-4.1-N" in names
    for ln in lines:
        assert len(ln.split(maxsplit=1)) == 2  # name + description
    assert "1 <= N <= 100,000" in lines[names.index("random-N")]


def test_unknown_scenario_is_one_line_exit_2(capsys, stub_solve):
    assert cli.main(["solve", "nope"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("kdto: error: unknown scenario 'nope'") and "kdto scenarios" in line
    assert cli.main(["solve", "random-0"]) == 2
    assert "N >= 1" in _one_line(capsys.readouterr().err)
    assert stub_solve == []


@pytest.mark.parametrize(
    "argv, words",
    [
        (["solve", "paper-4.1", "--segments", "0"], ["--segments", ">= 1"]),
        (["solve", "paper-4.1", "--segments", "ten"], ["--segments", "'ten'"]),
        (["solve", "paper-4.1", "--chunk", "-3"], ["--chunk"]),
        (["solve", "paper-4.1", "--method", "euler"], ["--method", "invalid choice"]),
        (["solve", "paper-4.1", "--attitude", "rpy"], ["--attitude"]),
        (["solve", "random-8", "--batch", "pmap"], ["--batch", "invalid choice"]),
        (["solve", "random-8", "--stream-slots", "0"], ["--stream-slots", ">= 1"]),
        (["simulate", "paper-4.1", "--segments", "0"], ["--segments"]),
        (["demo", "--segments", "x"], ["--segments"]),
        (["frobnicate"], ["invalid choice"]),
        ([], ["required"]),
        (["-q", "-v", "scenarios"], ["--quiet and --verbose"]),
    ],
)
def test_bad_values_are_one_line_exit_2(argv, words, capsys, stub_solve):
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == 2
    line = _one_line(capsys.readouterr().err)
    assert "error:" in line
    for w in words:
        assert w in line, (w, line)
    assert stub_solve == []


def test_every_flag_has_help():
    ap = cli._parser()
    subs = [a for a in ap._actions if isinstance(a, argparse._SubParsersAction)][0]
    assert set(subs.choices) == {"solve", "simulate", "demo", "scenarios", "robust", "warmup"}
    for name, p in [("kdto", ap), *subs.choices.items()]:
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                continue
            assert a.help and a.help != argparse.SUPPRESS, (name, a.option_strings or a.dest)
    solve = subs.choices["solve"]
    flags = {s for a in solve._actions for s in a.option_strings}
    # The flags that outside checks use stay.
    assert {"--segments", "--method", "--attitude", "--out", "--chunk", "--no-figures"} <= flags
    assert {"--quiet", "--verbose"} <= flags


@pytest.mark.parametrize(
    "argv, shown, hidden",
    [
        ([], ["INFO-LINE", "WARNING-LINE"], ["DEBUG-LINE"]),
        (["-q"], ["WARNING-LINE"], ["INFO-LINE", "DEBUG-LINE"]),
        (["--verbose"], ["DEBUG-LINE", "INFO-LINE", "WARNING-LINE"], []),
    ],
)
def test_quiet_and_verbose(argv, shown, hidden, tmp_path, capsys, stub_solve):
    for where in ("before", "after"):  # `kdto -q solve ...` and `kdto solve ... -q`
        args = ["solve", "paper-4.1", "--out", str(tmp_path)]
        args = argv + args if where == "before" else args + argv
        assert cli.main(args) == 0
        cap = capsys.readouterr()
        both = cap.out + cap.err
        for s in shown:
            assert s in both, (args, s, both)
        for s in hidden:
            assert s not in both, (args, s, both)
        if "WARNING-LINE" in shown:
            assert "WARNING-LINE" in cap.err and "WARNING-LINE" not in cap.out
    assert stub_solve[0][1]["quiet"] is (argv == ["-q"])


def test_solve_passes_batch_and_stream_slots(tmp_path, stub_solve):
    """`--batch` and `--stream-slots` reach the pipeline (`plan_batch`'s arguments); by default
    one vmapped batch per chunk, no stream."""
    out = str(tmp_path / "r")
    assert cli.main(["solve", "random-8", "--out", out]) == 0
    assert cli.main(["solve", "random-8", "--out", out, "--batch", "map"]) == 0
    assert cli.main(["solve", "random-8", "--out", out, "--stream-slots", "4"]) == 0
    got = [(kw["batch"], kw["stream_slots"]) for _, kw in stub_solve]
    assert got == [("vmap", None), ("map", None), ("vmap", 4)]


def test_warmup_runs_each_scenario_and_size_into_a_temporary_folder(
    tmp_path, capsys, monkeypatch, stub_solve
):
    """`kdto warmup A B --segments 20 30` plans every (scenario, size) once, figures off, into a
    temporary folder that is gone afterwards, and names the cache; an unknown name fails in
    one line before anything runs."""
    monkeypatch.setattr(cli, "_setup_jax", lambda: tmp_path / "cache")
    argv = ["warmup", "paper-4.1", "paper-4.1-min-force", "--segments", "20", "30"]
    assert cli.main(argv) == 0
    got = [(name, kw["segments"], kw["figures"]) for name, kw in stub_solve]
    assert got == [
        ("paper-4.1", 20, False), ("paper-4.1", 30, False),
        ("paper-4.1-min-force", 20, False), ("paper-4.1-min-force", 30, False),
    ]  # fmt: skip
    outs = {kw["out"] for _, kw in stub_solve}
    assert len(outs) == 4 and not any(Path(o).exists() for o in outs)
    assert str(tmp_path / "cache") in capsys.readouterr().out
    stub_solve.clear()
    assert cli.main(["warmup", "paper-4.1", "nope"]) == 2
    assert "nope" in _one_line(capsys.readouterr().err) and stub_solve == []


def test_the_cli_is_thin_and_the_simulator_does_not_import_it():
    """The work lives in `kdto.detumble.pipeline`; `cli.solve_scenario` is its re-export, and
    `kdto.detumble.sim` imports the pipeline, never the CLI (no import cycle)."""
    from kdto.detumble import pipeline

    assert cli.solve_scenario is pipeline.solve_scenario
    code = (
        "import sys, kdto.detumble.sim; "
        "assert 'kdto.detumble.cli' not in sys.modules; "
        "assert 'kdto.detumble.pipeline' in sys.modules"
    )
    pytest.importorskip("mujoco")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)  # fmt: skip
    assert r.returncode == 0, r.stderr


def test_unknown_scenario_from_a_shell_has_no_traceback():
    r = subprocess.run(
        [sys.executable, "-m", "kdto.detumble.cli", "solve", "nope"], capture_output=True, text=True,
        timeout=300, cwd=ROOT,
    )  # fmt: skip
    assert r.returncode == 2, r.stderr
    assert "unknown scenario 'nope'" in _one_line(r.stderr.replace("\n" * 2, "\n"))


def test_license_and_package_metadata():
    text = (ROOT / "LICENSE").read_text()
    assert "Apache License" in text and "Version 2.0, January 2004" in text
    assert "END OF TERMS AND CONDITIONS" in text and len(text) > 11000  # the full text
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    proj = meta["project"]
    assert proj["license"] == "Apache-2.0"  # SPDX expression (PEP 639)
    assert proj["license-files"] == ["LICENSE"]
    assert any(c.startswith("Programming Language :: Python :: 3") for c in proj["classifiers"])
    assert not any(c.startswith("License ::") for c in proj["classifiers"])  # not with SPDX
    assert (ROOT / "kdto" / "py.typed").exists()
    assert "py.typed" in meta["tool"]["setuptools"]["package-data"]["kdto"]
