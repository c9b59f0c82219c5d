"""A model of a batch's and a stream's wall time on the GPU, from a step cost and an iteration
distribution (benchmarks/RESULTS.md, "How fast is a single solve / a batch").

    .venv/bin/python benchmarks/stream_model.py

- Step cost of a vmapped batch of B members: c(B) = 25 + 0.1 B ms (H100, interior point with
  `CyclicReduction(inverse_blocks=True)`: 131 ms at B = 1,024 and ~37 ms for the compacted
  batch of 128, the rows of 2026-12-24 in bench_batch.json).
- Iterations per member: piecewise uniform between the quantiles of the stream row of
  2026-12-25 (random-4096: median 55, 77 % within 100 steps, 90 % within 156, 94.4 % within
  200, 97.7 % within 300, 98.6 % within 400, the last ~1.2 % at the 500-step limit).
- A stream steps `chunk` steps at a time at c(slots), refills finished slots, and once nothing
  is left to load moves to each of `tails` slot counts in turn when that few are running; a
  compact batch steps at c(B) until ceil(B / 8) run, then at c(B / 8).  Host round-trips,
  refills and collection are not modelled (the H200 row took ~20 % more than this says).
"""

from __future__ import annotations

import numpy as np

QUANTILES = (0.0, 0.5, 0.77, 0.9, 0.944, 0.977, 0.986, 0.988, 1.0)
STEPS = (15, 55, 100, 156, 200, 300, 400, 480, 500)
LIMIT = 500


def step_ms(b: int) -> float:
    return 25.0 + 0.1 * b


def sample(n: int, seed: int = 0) -> np.ndarray:
    u = np.random.default_rng(seed).random(n)
    it = np.ceil(np.interp(u, QUANTILES, STEPS)).astype(int)
    it[u > QUANTILES[-2]] = LIMIT
    return it


def stream_s(its: np.ndarray, slots: int, chunk: int, tails=()) -> float:
    n, t, tails = len(its), 0.0, list(tails)
    left = np.zeros(slots, int)
    busy = np.zeros(slots, bool)
    k = min(slots, n)
    left[:k], busy[:k], loaded = its[:k], True, k
    while busy.any():
        run = min(chunk, left[busy].max())
        t += run * step_ms(len(left))
        left[busy] -= run
        busy &= left > 0
        free = np.flatnonzero(~busy)[: n - loaded]
        left[free], busy[free], loaded = its[loaded : loaded + len(free)], True, loaded + len(free)
        if loaded == n and tails and busy.sum() <= tails[0]:
            size, rest = tails.pop(0), left[busy]
            left, busy = np.zeros(size, int), np.zeros(size, bool)
            left[: len(rest)], busy[: len(rest)] = rest, True
    return t / 1e3


def compact_s(its: np.ndarray, fraction: float = 0.125) -> float:
    b = len(its)
    m = int(np.ceil(fraction * b))
    its = np.sort(its)
    t1 = its[b - m - 1]
    return (t1 * step_ms(b) + (its[-1] - t1) * step_ms(m)) / 1e3


def main() -> None:
    print(
        "problems  mean it.  all useful (1,024 slots)  compact (1,024 a batch)  stream  +tail 128"
    )
    for n in (1024, 4096, 8192, 16384):
        its = sample(n)
        ideal = its.sum() / 1024 * step_ms(1024) / 1e3
        comp = sum(compact_s(its[i : i + 1024]) for i in range(0, n, 1024))
        plain, tail = stream_s(its, 1024, 10), stream_s(its, 1024, 10, (128,))
        print(f"{n:8d}  {its.mean():8.1f}  {ideal:8.1f} s {n / ideal:6.1f}/s  "
              f"{comp:8.1f} s {n / comp:5.1f}/s  {plain:6.1f} s  {tail:6.1f} s {n / tail:5.1f}/s")  # fmt: skip


if __name__ == "__main__":
    main()
