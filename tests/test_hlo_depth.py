"""`benchmarks/hlo_depth.py`, the latency proxy of issue 19: its count on a hand-written HLO
module (closed form) and on a tiny problem's compiled interior-point step (the scan's depth
grows with the mesh, cyclic reduction's does not)."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import hlo_depth  # noqa: E402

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


def test_the_scan_deepens_with_the_mesh_and_cyclic_reduction_does_not():
    # A child process: the script selects XLA's default pipeline before kdto starts JAX.
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("XLA_FLAGS", None)  # this process's kdto flags; the script picks XLA's defaults
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "hlo_depth.py"), "--problem", "block",
         "--segments", "4", "8", "--linear-solver", "scan", "cyclic"],
        env=env, check=True, capture_output=True, text=True, cwd=ROOT,
    ).stdout  # fmt: skip
    rows = {
        (r["segments"], r["linear_solver"]): r["depth"]
        for r in map(json.loads, out.split("\n")[:-1])
    }
    scan_growth = rows[8, "scan"] - rows[4, "scan"]
    cyclic_growth = rows[8, "cyclic"] - rows[4, "cyclic"]
    # The scan's factorization and sweeps are loops over the blocks: at least one kernel per
    # block and sweep; cyclic reduction adds one level when the blocks double.
    assert scan_growth >= 4
    assert cyclic_growth < scan_growth / 2
    assert rows[8, "cyclic"] < rows[8, "scan"]
