"""`benchmarks/call_sites.py` (issue 19, goal 5: every copy of the problem's functions in the
traced step costs compile time): on the block move's interior-point step it finds the one
linearization and the two evaluations the step is written with (the full step's trial and the
line search's loop), and nothing else of the problem's functions.  A new call site of
`nlp.evaluate` or `nlp.linearize` in the step fails here."""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import call_sites  # noqa: E402
import hlo_depth  # noqa: E402


def test_the_step_holds_one_linearization_and_two_evaluations():
    step, dyn = hlo_depth.step_function(10, "scan", "float64", "block")
    found = call_sites.call_sites(step.lower(dyn).as_text(debug_info=True))
    sites = found["sites"]
    assert 0 < sum(sites.values()) < found["ops"]
    inner = sorted(chain[0].split(": ", 1)[1] for chain in sites)
    assert inner == [
        "ft, ct, gt = nlp.evaluate(zt)",
        "ft, ct, gt = nlp.evaluate(zt)",
        "lin = nlp.linearize(z, st.mult)",
    ], list(sites)
    looped = [c for c in sites if any("while_loop" in f for f in c)]
    assert len(looped) == 1 and "nlp.evaluate" in looped[0][0]
    assert all(n > 0 for n in sites.values())
