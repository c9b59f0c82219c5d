"""Result files: atomic writes (temp file + rename) and JSON-ready conversion of arrays."""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["to_jsonable", "write_json", "read_json", "atomic_write_bytes"]


def to_jsonable(x):
    """Arrays to nested lists, numpy scalars to Python numbers, NaN/inf to None."""
    if isinstance(x, dict):
        return {str(k): to_jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [to_jsonable(v) for v in x]
    if hasattr(x, "__array__") and not isinstance(x, str | bytes):
        a = np.asarray(x)
        if a.ndim == 0:
            return to_jsonable(a.item())
        if a.dtype.kind == "b":
            return a.tolist()
        if a.dtype.kind in "iu":
            return a.astype(int).tolist()
        return [to_jsonable(v) for v in a] if a.ndim > 1 else [_num(v) for v in a.tolist()]
    if isinstance(x, float | np.floating):
        return _num(float(x))
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def _num(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write to a temporary file in the same folder, fsync, then rename over `path`: a reader
    never sees a half-written file and an interrupted run leaves the old file intact."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        # mkstemp makes the file private (0600); results are ordinary files (umask applies).
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def write_json(path: str | os.PathLike, obj, indent: int | None = 1) -> Path:
    data = json.dumps(to_jsonable(obj), indent=indent, allow_nan=False).encode()
    return atomic_write_bytes(path, data + b"\n")


def read_json(path: str | os.PathLike):
    with open(path) as f:
        return json.load(f)
