"""Chunked, resumable batch work: each finished chunk is written atomically to its own file, so
an interrupted run restarts where it stopped and never repeats or loses a finished chunk."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from pathlib import Path

from ._io import read_json, write_json

__all__ = ["run_chunked", "chunk_ranges"]


def chunk_ranges(n: int, chunk: int) -> list[tuple[int, int]]:
    if chunk < 1:
        raise ValueError("chunk size must be >= 1")
    return [(i, min(i + chunk, n)) for i in range(0, n, chunk)]


def _key(meta: dict) -> str:
    return hashlib.sha256(json.dumps(meta, sort_keys=True, default=str).encode()).hexdigest()[:16]


def run_chunked(
    work: Callable[[int, int], list],
    n: int,
    chunk: int,
    workdir: str | Path,
    meta: dict,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[list, dict]:
    """Run `work(start, stop) -> list of n_items JSON-ready results` over [0, n) in chunks.

    Finished chunks live in `workdir/chunk_<start>_<stop>.json`, tagged with a hash of `meta`
    (the problem definition); a chunk file whose tag differs is recomputed.  Returns all results
    in order and counts `{"computed": k, "reused": k}`.
    """
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    tag = _key(meta)
    results: list = []
    counts = {"computed": 0, "reused": 0}
    ranges = chunk_ranges(n, chunk)
    for i, (a, b) in enumerate(ranges):
        path = workdir / f"chunk_{a:08d}_{b:08d}.json"
        items = None
        if path.exists():
            try:
                saved = read_json(path)
                if saved.get("tag") == tag and len(saved.get("items", [])) == b - a:
                    items = saved["items"]
                    counts["reused"] += 1
            except (OSError, ValueError):
                items = None
        if items is None:
            items = work(a, b)
            if len(items) != b - a:
                raise RuntimeError(f"chunk [{a}, {b}) returned {len(items)} items")
            write_json(path, {"tag": tag, "start": a, "stop": b, "items": items}, indent=None)
            items = read_json(path)["items"]
            counts["computed"] += 1
        results.extend(items)
        if progress is not None:
            progress(i + 1, len(ranges))
    return results, counts
