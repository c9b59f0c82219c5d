"""The package's layering: the generic library (`kdto`) imports no robot code and no MuJoCo,
the client (`kdto.detumble`) uses only the library's public modules, and no module takes part
in an import cycle (tools/import_graph.py walks the imports)."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import import_graph  # noqa: E402


def test_no_import_cycle_and_no_client_import_in_the_generic_library():
    graph = import_graph.edges(import_graph.modules())
    assert import_graph.cycles(graph) == []
    assert import_graph.layer_violations(graph) == []
    assert import_graph.private_imports(graph) == []


def test_the_walker_finds_a_cycle_and_a_layer_violation():
    # The checks above can fail: a two-module cycle and a generic module importing the client.
    graph = {"kdto.a": {"kdto.b"}, "kdto.b": {"kdto.a", "mujoco"}, "kdto.detumble.x": {"kdto.a"}}
    assert import_graph.cycles(graph) == [["kdto.a", "kdto.b"]]
    assert import_graph.layer_violations(graph) == [("kdto.b", "mujoco")]
    graph["kdto.detumble.x"].add("kdto._private")
    assert import_graph.private_imports(graph) == [("kdto.detumble.x", "kdto._private")]


def test_import_kdto_loads_no_client_and_no_mujoco():
    code = (
        "import sys, kdto; kdto.solve; kdto.solve_batch; kdto.solve_stream; "
        "print(sorted(m for m in sys.modules if m.startswith('kdto.detumble') "
        "or m.split('.')[0] == 'mujoco'))"
    )
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_the_old_options_bag_says_where_its_fields_went():
    import pytest

    import kdto

    with pytest.raises(AttributeError, match=r"solver=kdto\.InteriorPoint"):
        kdto.SolverOptions  # noqa: B018
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        kdto.nope  # noqa: B018
    # ... and so do the old keywords of kdto.solve / solve_batch (before anything is built).
    ocp = kdto.OCP(dynamics=lambda t, x, u, p: u, x0=[0.0], xT=[1.0], num_controls=1)
    with pytest.raises(TypeError, match=r"'options': solver options live on the solver object"):
        kdto.solve(ocp, options=None)
    with pytest.raises(TypeError, match=r"'inner': the inner solver is a field of the AL"):
        kdto.solve_batch(ocp, {"a": [1.0]}, inner="newton")
    with pytest.raises(TypeError, match=r"'nope': see help\(kdto.solve\)"):
        kdto.solve(ocp, nope=1)
