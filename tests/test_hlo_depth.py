"""`benchmarks/hlo_depth.py`, the latency proxy of issue 19: its count on a hand-written HLO
module (closed form) and on a tiny problem's compiled interior-point step (the scan's depth
grows with the mesh; cyclic reduction's grows by less, a slow test; inside the solver's loop it
is at most the step's alone)."""

import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import hlo_depth  # noqa: E402
import pytest  # noqa: E402

# ENTRY: a (fusion) -> while x5 [body: two chained fusions; condition: one compare] -> b, and
# beside it a data-dependent while [body: one fusion] and a conditional whose deeper branch
# holds three chained ops.  Depths: 1 + 5 * (2 + 1) + 1 = 17 on the first chain, 1 + 1 = 2 on
# the second, 1 + 3 = 4 on the third.
_HLO = """HloModule m, is_scheduled=true

%body (p: (s32[], f64[4])) -> (s32[], f64[4]) {
  %p = (s32[], f64[4]) parameter(0)
  %i = s32[] get-tuple-element(%p), index=0
  %x = f64[4] get-tuple-element(%p), index=1
  %f1 = f64[4] fusion(%x), kind=kLoop, calls=%fc
  %f2 = f64[4] fusion(%f1), kind=kLoop, calls=%fc
  ROOT %t = (s32[], f64[4]) tuple(%i, %f2)
}

%cond (q: (s32[], f64[4])) -> pred[] {
  %q = (s32[], f64[4]) parameter(0)
  %j = s32[] get-tuple-element(%q), index=0
  %five = s32[] constant(5)
  ROOT %lt = pred[] compare(%j, %five), direction=LT
}

%dyn_body (r: f64[4]) -> f64[4] {
  %r = f64[4] parameter(0)
  ROOT %g = f64[4] fusion(%r), kind=kLoop, calls=%fc
}

%dyn_cond (s: f64[4]) -> pred[] {
  %s = f64[4] parameter(0)
  ROOT %c = pred[] custom-call(%s), custom_call_target="any"
}

%deep (a: f64[4]) -> f64[4] {
  %a = f64[4] parameter(0)
  %d1 = f64[4] fusion(%a), kind=kLoop, calls=%fc
  %d2 = f64[4] fusion(%d1), kind=kLoop, calls=%fc
  ROOT %d3 = f64[4] fusion(%d2), kind=kLoop, calls=%fc
}

%shallow (b: f64[4]) -> f64[4] {
  ROOT %b = f64[4] parameter(0)
}

ENTRY %main (x0: f64[4], k: s32[]) -> (f64[4], f64[4], f64[4]) {
  %x0 = f64[4] parameter(0)
  %k = s32[] parameter(1)
  %a0 = f64[4] fusion(%x0), kind=kLoop, calls=%fc
  %zero = s32[] constant(0)
  %init = (s32[], f64[4]) tuple(%zero, %a0)
  %w = (s32[], f64[4]) while(%init), condition=%cond, body=%body, backend_config={"known_trip_count":{"n":"5"}}
  %wx = f64[4] get-tuple-element(%w), index=1
  %b0 = f64[4] fusion(%wx), kind=kLoop, calls=%fc
  %dw = f64[4] while(%x0), condition=%dyn_cond, body=%dyn_body
  %br = f64[4] conditional(%k, %x0, %x0), branch_computations={%deep, %shallow}
  ROOT %out = (f64[4], f64[4], f64[4]) tuple(%b0, %dw, %br)
}
"""


def test_depth_of_a_hand_written_module_is_its_closed_form():
    row = hlo_depth.depth_of_hlo(_HLO)
    assert row["depth"] == 17
    assert row["data_dependent_loops"] == 1


def test_loop_body_depth_is_the_deepest_loop_once():
    # The 5-trip loop's body (2) and condition (1), once; the data-dependent one is 1 + 1.
    assert hlo_depth.loop_body_depth(_HLO) == 3


def test_the_step_in_the_solvers_loop_is_at_most_the_step_alone(tmp_path):
    # Inside the loop, XLA may move loop-invariant work out of the body, never add to it; and
    # the body it measures is the step's, not an inner loop's (the line search's is ~1/20).
    out = tmp_path / "depth.json"
    argv = ["--problem", "block", "--segments", "4", "--linear-solver", "scan", "--in-loop"]
    assert hlo_depth.main([*argv, "--out", str(out)]) == 0
    (row,) = json.loads(out.read_text())
    assert row["depth"] / 2 <= row["depth_in_loop"] <= row["depth"]


def _depths(tmp_path, *argv):
    """{(segments, linear solver): depth} from the script's `main` on the tiny problem."""
    out = tmp_path / "depth.json"
    assert hlo_depth.main(["--problem", "block", *argv, "--out", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert all(r["xla_pipeline"].startswith("XLA's defaults") for r in rows)
    return {(r["segments"], r["linear_solver"]): r["depth"] for r in rows}


def test_the_scan_deepens_with_the_mesh(tmp_path):
    # The scan's factorization and sweeps are loops over the blocks, counted per trip: at
    # least one kernel per block and sweep.
    d = _depths(tmp_path, "--segments", "4", "8", "--linear-solver", "scan")
    assert d[8, "scan"] - d[4, "scan"] >= 4


def test_the_count_is_the_default_pipelines_under_kdtos_cpu_flag():
    # This process runs with kdto's CPU code generator flag, which turns scatters into loops;
    # the script compiles with it undone.
    assert "--xla_cpu_use_fusion_emitters=false" in os.environ["XLA_FLAGS"].split()
    assert hlo_depth._default_pipeline() == {"xla_cpu_use_fusion_emitters": True}


@pytest.mark.slow
def test_cyclic_reduction_deepens_by_less_than_the_scan(tmp_path):
    # Cyclic reduction adds one level when the blocks double.
    d = _depths(tmp_path, "--segments", "4", "8", "--linear-solver", "scan", "cyclic")
    scan_growth = d[8, "scan"] - d[4, "scan"]
    assert d[8, "cyclic"] - d[4, "cyclic"] < scan_growth / 2
    assert d[8, "cyclic"] < d[8, "scan"]


def test_work_counts_loop_trips_dots_and_factorizations():
    """`hlo_depth.Work` on a compiled program: a 7-trip loop of 48 x 48 matmuls (+ tanh), one
    Cholesky factor and a triangular solve with 3 right-hand sides: 7 (2 n^3 + n^2) + n^3/3 +
    3 n^2 flops, within 5 % (the few elementwise ops around them); XLA's own cost analysis
    visits the loop body once, so it counts several times fewer."""
    import jax
    import jax.numpy as jnp

    def f(a, b):
        spd = a @ a.T + 10.0 * jnp.eye(48)
        x = jax.scipy.linalg.solve_triangular(jnp.linalg.cholesky(spd), b[:, :3], lower=True)
        return jax.lax.fori_loop(0, 7, lambda i, c: jnp.tanh(c @ b), a), x

    a = jnp.ones((48, 48), jnp.float32)
    compiled = jax.jit(f).lower(a, a).compile()
    n = 48
    want = 7 * (2 * n**3 + n**2) + 2 * n**3 + n**3 / 3 + 3 * n**2
    got = hlo_depth.Work(compiled.as_text()).total()
    assert got["uncounted_custom_calls"] == []
    assert want <= got["flops"] <= 1.05 * want, (got, want)
    # every byte it moves: at least the loop's 7 reads of b and writes of c
    assert got["bytes"] >= 7 * 2 * n * n * 4
    xla = compiled.cost_analysis()
    xla = xla[0] if isinstance(xla, list) else xla
    assert xla["flops"] < 0.5 * got["flops"]
