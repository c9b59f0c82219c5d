"""Chunked, resumable batch work: each finished chunk is written atomically to its own file, so
an interrupted run restarts where it stopped and never repeats or loses a finished chunk."""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable
from pathlib import Path

from kdto._io import read_json, write_json

__all__ = ["run_chunked", "chunk_ranges"]

log = logging.getLogger("kdto")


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
    (the problem definition); a chunk file whose tag differs is recomputed, and so is one that
    cannot be read (truncated, corrupt, wrong structure: any error), with a warning.  Returns
    all results in order and counts `{"computed": k, "reused": k}`; a resume that reused chunks
    says so (INFO on the `kdto` logger).
    """
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    tag = _key(meta)
    results: list = []
    counts = {"computed": 0, "reused": 0}
    ranges = chunk_ranges(n, chunk)
    for i, (a, b) in enumerate(ranges):
        path = workdir / f"chunk_{a:08d}_{b:08d}.json"
        items = _load(path, tag, b - a) if path.exists() else None
        if items is not None:
            counts["reused"] += 1
        else:
            items = work(a, b)
            if len(items) != b - a:
                raise RuntimeError(f"chunk [{a}, {b}) returned {len(items)} items")
            write_json(path, {"tag": tag, "start": a, "stop": b, "items": items}, indent=None)
            items = read_json(path)["items"]
            counts["computed"] += 1
        results.extend(items)
        if progress is not None:
            progress(i + 1, len(ranges))
    if counts["reused"]:
        log.info(
            "kdto: resumed from %s: reused %d of %d chunk(s), computed %d",
            workdir, counts["reused"], len(ranges), counts["computed"],
        )  # fmt: skip
    return results, counts


def _load(path: Path, tag: str, size: int) -> list | None:
    """A finished chunk's items, or None to recompute it (another problem's chunk, or one that
    cannot be read: any error, with a warning)."""
    try:
        saved = read_json(path)
        if not isinstance(saved, dict) or not isinstance(saved.get("items"), list):
            raise ValueError("not a chunk file (no list 'items')")
        if saved.get("tag") != tag:
            log.debug("kdto: %s belongs to another problem definition; recomputing", path)
            return None
        if len(saved["items"]) != size:
            raise ValueError(f"{len(saved['items'])} items, expected {size}")
        return saved["items"]
    except Exception as e:  # a damaged chunk is recomputed, never fatal
        log.warning("kdto: chunk %s is unreadable (%s); recomputing it", path, e)
        return None
