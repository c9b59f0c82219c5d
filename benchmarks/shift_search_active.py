"""Does it pay that finished batch members take no place in the shift search's rounds?

    python benchmarks/shift_search_active.py {on,off} [--batches 16]

Runs `bench_batch.py` (random-N, no IPOPT, rows to /tmp/shift_search_active_<mode>.json) with
the library as it is (`on`: `search(..., active=~st.done)`, `kdto.solvers.shift_search`) or
with the condensed step's search told that every member is active (`off`: a finished member,
whose step the vmapped driver computes and discards, still searches).  The answers are the
same; only the time differs.  Alternate the two in one session (RESULTS.md).
"""

from __future__ import annotations

import sys

import kdto.solvers.barrier as barrier
from kdto.solvers import shift_search


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    mode = argv.pop(0) if argv else "on"
    if mode not in ("on", "off"):
        raise SystemExit("usage: shift_search_active.py {on,off} [bench_batch.py flags]")
    if mode == "off":

        def every_member_active(attempt, schedule, ops, delta0, tries, chunk=1.0, active=None):
            return shift_search.search(attempt, schedule, ops, delta0, tries, chunk, None)

        barrier.search = every_member_active
    import bench_batch

    bench_batch.main(
        ["--batches", "16", "--family", "random", "--no-ipopt", "--no-check",
         "--out", f"/tmp/shift_search_active_{mode}.json", *argv]
    )  # fmt: skip


if __name__ == "__main__":
    main()
