"""The chunk store of every resumable batch: each finished chunk is written atomically to its
own file, tagged with a hash of the problem definition, so an interrupted run restarts where it
stopped and never repeats or loses a finished chunk.

Two codecs, one protocol: `JSON_ITEMS` (a list of JSON-ready items per chunk; the detumbling
planner's scenario batches) and `NpzLeaves(template)` (the array leaves of a batched
`Solution`; `kdto.batching.sharded`).  A chunk file that belongs to another problem is
recomputed quietly; one that cannot be read (truncated, corrupt, wrong structure, shapes or
dtypes: any error) is recomputed with a warning; a resume that reused chunks says so (INFO on
the "kdto" logger).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from kdto._io import atomic_write, read_json, write_json

__all__ = ["run_chunked", "chunk_ranges", "key", "progress_bar", "JSON_ITEMS", "NpzLeaves"]

log = logging.getLogger("kdto")


@contextlib.contextmanager
def progress_bar(
    progress: bool | Callable[[int, int], None] | None, total: int, *, desc: str, unit: str
) -> Iterator[Callable[[int, int], None] | None]:
    """What a `progress=` argument of the batch drivers becomes, as a context: `None` or
    `False` (the default everywhere): `None`, nothing is reported; a callable
    `progress(done, total)`: itself; `True`: a `tqdm` bar on stderr (`desc`, counted in `unit`),
    closed on exit, and the callable `(done, total)` that moves it to `done`."""
    if progress is None or progress is False:
        yield None
    elif progress is True:
        from tqdm import tqdm

        with tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True) as bar:

            def update(done: int, n: int) -> None:
                if bar.total != n:
                    bar.total = n
                bar.update(done - bar.n)

            yield update
    elif callable(progress):
        yield progress
    else:
        raise TypeError(
            f"progress must be True, False, None or a callable (done, total); got {progress!r}"
        )


def chunk_ranges(n: int, chunk: int) -> list[tuple[int, int]]:
    if chunk < 1:
        raise ValueError("chunk size must be >= 1")
    return [(i, min(i + chunk, n)) for i in range(0, n, chunk)]


def key(meta: dict) -> str:
    """The tag of a problem definition: a hash of its JSON description."""
    return hashlib.sha256(json.dumps(meta, sort_keys=True, default=str).encode()).hexdigest()[:16]


class _JsonItems:
    """A chunk is a list of JSON-ready items, one per batch member."""

    def path(self, workdir: Path, a: int, b: int) -> Path:
        return workdir / f"chunk_{a:08d}_{b:08d}.json"

    def save(self, path: Path, payload: list, tag: str, a: int, b: int) -> list:
        write_json(path, {"tag": tag, "start": a, "stop": b, "items": payload}, indent=None)
        # What a later resume reads back (JSON turns tuples into lists, etc.).
        return read_json(path)["items"]

    def load(self, path: Path, tag: str, size: int):
        saved = read_json(path)
        if not isinstance(saved, dict) or not isinstance(saved.get("items"), list):
            raise ValueError("not a chunk file (no list 'items')")
        if saved.get("tag") != tag:
            return None
        if len(saved["items"]) != size:
            raise ValueError(f"{len(saved['items'])} items, expected {size}")
        return saved["items"]

    def size(self, payload) -> int:
        return len(payload)


JSON_ITEMS = _JsonItems()


class NpzLeaves:
    """A chunk is the list of array leaves of a batched pytree (batch axis first), checked on
    load against `template` (the leaves' `ShapeDtypeStruct`s; scalars are not batched)."""

    def __init__(self, template: list):
        self.template = template

    def path(self, workdir: Path, a: int, b: int) -> Path:
        return workdir / f"chunk_{a:09d}_{b:09d}.npz"

    def save(self, path: Path, payload: list, tag: str, a: int, b: int) -> list:
        arrays = {f"l{i}": np.asarray(x) for i, x in enumerate(payload)}
        atomic_write(path, lambda f: np.savez(f, tag=np.array(tag), **arrays))
        return payload

    def load(self, path: Path, tag: str, size: int | None):
        n = len(self.template)
        with np.load(path, allow_pickle=False) as z:
            if str(z["tag"]) != tag:
                return None
            leaves = [np.asarray(z[f"l{i}"]) for i in range(n)]
            if len(z.files) != n + 1:
                raise ValueError(f"{len(z.files) - 1} leaves, expected {n}")
        for i, (x, t) in enumerate(zip(leaves, self.template, strict=True)):
            want = t.shape if len(t.shape) == 0 or size is None else (size, *t.shape[1:])
            if x.shape != tuple(want) or x.dtype != t.dtype:
                raise ValueError(
                    f"leaf {i}: {x.dtype}{list(x.shape)}, expected {t.dtype}{list(want)}"
                )
        return leaves

    def size(self, payload) -> int:
        batched = [x for x in payload if np.ndim(x) > 0]
        return int(np.shape(batched[0])[0]) if batched else 0


def load_chunk(codec, path: Path, tag: str, size: int | None):
    """A finished chunk's payload, or None to recompute it (module docstring)."""
    try:
        payload = codec.load(path, tag, size)
        if payload is None:
            log.debug("kdto: %s belongs to another problem definition; recomputing", path)
        return payload
    except Exception as e:  # a damaged chunk is recomputed, never fatal
        log.warning("kdto: chunk %s is unreadable (%s); recomputing it", path, e)
        return None


def run_chunked(
    work: Callable[[int, int], list],
    n: int,
    chunk: int,
    workdir: str | Path | None,
    meta: dict | str,
    progress: bool | Callable[[int, int], None] | None = None,
    codec=JSON_ITEMS,
    ranges: list[tuple[int, int]] | None = None,
) -> tuple[list, dict]:
    """Run `work(start, stop) -> payload of stop - start members` over [0, n) in chunks.

    Finished chunks live in `workdir` (one file each, named by the codec), tagged with
    `key(meta)` (or `meta` itself when it is a string tag); with `workdir=None` nothing is
    stored.  `progress(k, len(ranges))` is called after each chunk (computed or reused);
    `progress=True` shows a tqdm bar of the members done on stderr instead (`progress_bar`).
    Returns the payloads in order (`JSON_ITEMS`: the items, concatenated) and counts
    `{"computed": k, "reused": k}`."""
    wd = Path(workdir) if workdir is not None else None
    if wd is not None:
        wd.mkdir(parents=True, exist_ok=True)
    tag = meta if isinstance(meta, str) else key(meta)
    ranges = chunk_ranges(n, chunk) if ranges is None else ranges
    parts: list = []
    counts = {"computed": 0, "reused": 0}
    done = 0
    with progress_bar(progress, n, desc="kdto: chunks", unit="member") as report:
        for i, (a, b) in enumerate(ranges):
            path = codec.path(wd, a, b) if wd is not None else None
            payload = (
                load_chunk(codec, path, tag, b - a) if path is not None and path.exists() else None
            )
            if payload is not None:
                counts["reused"] += 1
            else:
                payload = work(a, b)
                if codec.size(payload) != b - a:
                    raise RuntimeError(f"chunk [{a}, {b}) returned {codec.size(payload)} members")
                if path is not None:
                    payload = codec.save(path, payload, tag, a, b)
                counts["computed"] += 1
            parts.append(payload)
            done += b - a
            if report is not None:
                # the bar counts members; a callable gets (chunks done, chunks)
                report(*((done, n) if progress is True else (i + 1, len(ranges))))
    if counts["reused"]:
        log.info(
            "kdto: resumed from %s: reused %d of %d chunk(s), computed %d",
            wd, counts["reused"], len(ranges), counts["computed"],
        )  # fmt: skip
    if codec is JSON_ITEMS:
        return [item for part in parts for item in part], counts
    return parts, counts
