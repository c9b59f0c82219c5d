r"""The fraction of the card's peak that a large-batch interior-point iteration reaches (issue 19,
goal 1), from work counted in the compiled HLO and a batch step timed on the GPU.

- Work per member and step: the flops and bytes of one `kdto.InteriorPoint` step on paper-4.1
  (50 Hermite-Simpson segments, float64), counted by `hlo_depth.Work` in the step's compiled
  HLO with every `while` loop's trip count (XLA's own `cost_analysis` visits a loop body once).
  The HLO is XLA:CPU's: the flops are the GPU's too, the bytes (per kernel: operands and
  result) are a rough count, since XLA fuses differently on a GPU.  Loops whose trip count is
  data-dependent (the line search, the inertia correction) count once.
- Time of a batch step: a GPU row of `bench_batch.json` (interior point, vmap): its wall time
  over its largest iteration count, since a vmapped `while` loop steps every member until the
  last one stops.  `batch="compact"` rows and `solve_stream` rows (`bench_stream.json`) count
  the member-steps that matter, the sum of the members' iterations.
- Peaks: the vendor's fp64 (vector and tensor-core) and memory bandwidth of the row's card.

    .venv/bin/python benchmarks/roofline.py      # -> benchmarks/results/roofline.json

The step's counts come from `hlo_depth.json` (the row of the batch row's linear solver at 50
segments, float64: `hlo_depth.py --linear-solver cyclic-inverse --out
benchmarks/results/hlo_depth.json` adds one); the scan's is compiled here when absent (~50 s).
"""

from __future__ import annotations

import argparse
import json
import sys

import _common as C

# Vendor peaks, SXM parts: fp64 on CUDA cores and on tensor cores (FLOP/s), HBM bandwidth (B/s).
PEAKS = {
    "H100": {"fp64_vector": 34e12, "fp64_tensor": 67e12, "bandwidth": 3.35e12},
    "H200": {"fp64_vector": 34e12, "fp64_tensor": 67e12, "bandwidth": 4.8e12},
}


def _card(device: str) -> str | None:
    return next((k for k in PEAKS if k in device), None)


def _step_work(path, linear_solver: str = "scan") -> dict | None:
    """The step's work with `linear_solver` from `hlo_depth.json`; the scan's is compiled here
    when absent, another factorization's is then None (its rows are left out)."""
    rows = json.loads(path.read_text()) if path.exists() else []
    for r in rows:
        key = (r.get("segments"), r.get("linear_solver"), r.get("dtype"))
        if key == (50, linear_solver, "float64"):
            # The default barrier's step (the GPU rows ran it): not an adaptive-barrier row.
            adaptive = r.get("ipm_options", {}).get("barrier_update") == "adaptive"
            if "paper-4.1" in r.get("what", "") and "flops" in r and not adaptive:
                return r
    if linear_solver != "scan":
        return None
    import hlo_depth

    compiled, _ = hlo_depth._step_program(50, "scan", "float64")
    return hlo_depth.Work(compiled.as_text()).total()


def rows_for(batch_rows: list[dict], works: dict) -> list[dict]:
    """Rows of the GPU's latest date only: the step's work is counted on today's code, and
    older rows ran older solvers.  `works`: the step's work per linear solver.  A plain vmapped
    batch computes every member's step until the last is done: B x its largest iteration
    count.  A `batch="compact"` row counts the member-steps that matter (the sum of the
    members' iterations, `inner_iterations_sum`, in rows since 2026-12-25), a lower bound of
    what its rule computes; older compact rows lack it and are left out."""
    gpu = [r for r in batch_rows if _card(r.get("device", ""))]
    latest = max((r["date"][:10] for r in gpu), default="")
    out = []
    for r in (r for r in gpu if r["date"].startswith(latest)):
        card = _card(r.get("device", ""))
        mode = r.get("batch_mode", "vmap")
        if card is None or r.get("inner") != "ipm" or mode not in ("vmap", "compact", "stream"):
            continue
        if mode != "vmap" and "inner_iterations_sum" not in r:
            continue
        if r.get("dtype") != "float64" or r.get("segments") != 50:
            continue
        work = works.get(r.get("linear_solver", "scan"))
        if work is None:  # no count of this factorization's step
            continue
        # Member-steps over the batch's wall time (for vmap: B per step of the slowest member).
        member_steps = (
            r["batch"] * r["inner_iterations_max"] if mode == "vmap" else r["inner_iterations_sum"]
        )
        # (A compacted or streamed batch's steps differ in size: no one step time.)
        step_s = r["wall_s"] / r["inner_iterations_max"] if mode == "vmap" else None
        flops = work["flops"] * member_steps / r["wall_s"]
        bytes_ = work["bytes"] * member_steps / r["wall_s"]
        peak = PEAKS[card]
        out.append(
            {
                "device": r["device"],
                "date": r["date"],
                "batch": r["batch"],
                "batch_mode": mode,
                "member_steps": member_steps,
                "linear_solver": r.get("linear_solver"),
                "batch_step_s": step_s,
                "flops_per_member_step": work["flops"],
                "bytes_per_member_step": work["bytes"],
                "flop_rate": flops,
                "byte_rate": bytes_,
                "fraction_of_fp64_vector": flops / peak["fp64_vector"],
                "fraction_of_fp64_tensor": flops / peak["fp64_tensor"],
                "fraction_of_bandwidth": bytes_ / peak["bandwidth"],
                "source": f"{r.get('source', 'bench_batch.json')} row; work from hlo_depth.Work "
                "(XLA:CPU HLO)",
            }
        )
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch-json", default=str(C.RESULTS / "bench_batch.json"))
    ap.add_argument("--stream-json", default=str(C.RESULTS / "bench_stream.json"))
    ap.add_argument("--out", default=str(C.RESULTS / "roofline.json"))
    a = ap.parse_args(argv)
    from pathlib import Path

    C.setup_jax("float64")
    path = C.RESULTS / "hlo_depth.json"
    works = {ls: _step_work(path, ls) for ls in ("scan", "cyclic", "cyclic-inverse")}
    # A stream row as a batch row: all its problems, its slots' member-steps.
    streams = [
        {**r, "batch": r["problems"], "inner": "ipm", "batch_mode": "stream",
         "source": "bench_stream.json"}
        for r in json.loads(Path(a.stream_json).read_text()) if r.get("kind") == "stream"
    ]  # fmt: skip
    rows = rows_for(json.loads(Path(a.batch_json).read_text()) + streams, works)
    for r in rows:
        print(
            f"{r['device']} {r['date']} B={r['batch']} {r['batch_mode']}: "
            + (f"{r['batch_step_s'] * 1e3:.1f} ms per step," if r["batch_step_s"] else "")
            + f" {r['member_steps']} member-steps,"
            f" {r['flop_rate'] / 1e9:.0f} GFLOP/s ({100 * r['fraction_of_fp64_vector']:.2f} % of"
            f" fp64 vector, {100 * r['fraction_of_fp64_tensor']:.2f} % of tensor),"
            f" {r['byte_rate'] / 1e9:.0f} GB/s ({100 * r['fraction_of_bandwidth']:.1f} % of HBM)"
        )
    from kdto import io

    io.write_json(a.out, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
