"""Results that travel: a `Solution` to and from one `.npz` file, and the provenance every kdto
file carries.

The file holds each array of the `Solution` under its field path (`x`, `multipliers.defects`,
`transcription.mesh`, ...) and one JSON string `__meta__` with `schema_version`, the static
fields (collocation method, number of segments) and `provenance()`.  No pickle: loading a file
runs no code from it.  A batched `Solution` (from `solve_batch`) round-trips the same way.
"""

from __future__ import annotations

import datetime
import io
import json
import os
import platform
import sys
from pathlib import Path

import numpy as np

__all__ = ["SCHEMA_VERSION", "provenance", "save_solution", "load_solution"]

SCHEMA_VERSION = 1
_KIND = "kdto.Solution"


def provenance() -> dict:
    """Who wrote a result, with what, where and when: kdto / JAX / jaxlib versions, the default
    device, the host's Python and platform, the UTC time and the command line."""
    import jax
    import jaxlib

    from kdto import __version__

    try:
        dev = jax.devices()[0]
        device = f"{dev.platform}: {getattr(dev, 'device_kind', '')}".strip()
    except RuntimeError:  # no backend could start
        device = "unknown"
    return {
        "kdto": __version__,
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "x64": bool(jax.config.jax_enable_x64),
        "device": device,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "written_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]) if sys.argv else "",
    }


def _flatten(sol) -> dict[str, np.ndarray]:
    from kdto._solution import Iterations, Multipliers
    from kdto._transcription import Transcription

    out = {}
    for name, value in vars(sol).items():
        if isinstance(value, Iterations | Multipliers | Transcription):
            for sub, leaf in vars(value).items():
                if not isinstance(leaf, str | int):
                    out[f"{name}.{sub}"] = np.asarray(leaf)
        else:
            out[name] = np.asarray(value)
    return out


def save_solution(sol, path: str | os.PathLike) -> Path:
    """Write `sol` to `path` (`.npz`), atomically; returns the path."""
    from kdto import _io

    tr = sol.transcription
    meta = {
        "schema_version": SCHEMA_VERSION,
        "kind": _KIND,
        "method": tr.method,
        "num_segments": tr.num_segments,
        "provenance": provenance(),
    }
    arrays = _flatten(sol)
    buf = io.BytesIO()
    np.savez(buf, __meta__=np.array(json.dumps(meta)), **arrays)
    return _io.atomic_write_bytes(path, buf.getvalue())


def load_solution(path: str | os.PathLike):
    """Read a `Solution` written by `save_solution` (or `Solution.save`).  Raises `ValueError`
    naming the file for anything that is not such a file, or of a newer schema."""
    import dataclasses

    import jax.numpy as jnp

    from kdto._solution import Iterations, Multipliers, Solution
    from kdto._transcription import Transcription

    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
        meta = json.loads(str(data.pop("__meta__")))
    except (OSError, ValueError, KeyError, EOFError) as e:
        raise ValueError(f"{path}: not a kdto Solution file ({e})") from None
    except Exception as e:  # zipfile.BadZipFile and the like from a truncated file
        raise ValueError(f"{path}: not a kdto Solution file ({type(e).__name__}: {e})") from None
    if meta.get("kind") != _KIND:
        raise ValueError(f"{path}: not a kdto Solution file (kind {meta.get('kind')!r})")
    if meta.get("schema_version", 0) > SCHEMA_VERSION:
        raise ValueError(
            f"{path}: schema_version {meta['schema_version']} is newer than this kdto reads "
            f"({SCHEMA_VERSION}); upgrade kdto"
        )

    def part(cls, prefix, **static):
        kw = {}
        for fld in dataclasses.fields(cls):
            if fld.name in static:
                continue
            key = f"{prefix}.{fld.name}"
            if key not in data:
                raise ValueError(f"{path}: missing array {key!r}")
            kw[fld.name] = jnp.asarray(data.pop(key))
        return cls(**kw, **static)

    tr = part(
        Transcription, "transcription", method=meta["method"], num_segments=meta["num_segments"]
    )
    its = part(Iterations, "iterations")
    mult = part(Multipliers, "multipliers")
    kw = {}
    for fld in dataclasses.fields(Solution):
        if fld.name in ("transcription", "iterations", "multipliers"):
            continue
        if fld.name not in data:
            raise ValueError(f"{path}: missing array {fld.name!r}")
        kw[fld.name] = jnp.asarray(data[fld.name])
    return Solution(**kw, iterations=its, multipliers=mult, transcription=tr)
