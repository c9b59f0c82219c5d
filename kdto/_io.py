"""Result files: the one atomic writer of every file kdto writes (JSON, NPZ, PNG, GIF), and
JSON-ready conversion of arrays.

`atomic_write(path, write)` calls `write(f)` on a private temporary file in the target folder
(`tempfile.mkstemp`: a unique name, created exclusively, so a symlink planted at a temp name is
never followed), fsyncs it and `os.replace`s it over `path`: a reader never sees a half-written
file and an interrupted run leaves the old file intact.  It refuses a `path` that is a symbolic
link (`SymlinkRefusedError`).  The temp file is removed on any exception, and on SIGTERM / SIGHUP
arriving while it exists (a handler is installed for the duration of the write, in the main
thread, and chains to the previous one).  `clean_stale_temps` removes temp files that a killed
process left behind (`.NAME.XXXXXXXX.tmp`, older than a few minutes); the CLI runs it on start.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import re
import signal
import stat
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import numpy as np

__all__ = [
    "to_jsonable",
    "write_json",
    "read_json",
    "atomic_write",
    "atomic_write_bytes",
    "check_output_dir",
    "check_target",
    "clean_stale_temps",
    "FileFormatError",
    "SymlinkRefusedError",
]


class SymlinkRefusedError(OSError):
    """kdto does not write through a symbolic link at a result's path."""


class FileFormatError(ValueError):
    """A file kdto reads (a plan JSON, a resume chunk) is truncated or has the wrong structure;
    the message names the file (and the missing key)."""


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


# Temp files that exist right now (removed by the signal handler), and the handlers it replaced.
_live_temps: set[str] = set()
_guard_depth = 0
_previous: dict = {}
_SIGNALS = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGHUP") if hasattr(signal, n))
# `tempfile.mkstemp(prefix=".NAME.", suffix=".tmp")`: 8 random characters of [a-z0-9_].  The
# second form is the fixed temp name of older kdto figure writers (`.STEM.tmp.png`).
_TEMP_RE = re.compile(r"^\..+\.[a-z0-9_]{8}\.tmp$|^\..+\.tmp\.(png|gif|npz|json)$")
_NAME_MAX = 200  # of the temp name's NAME part (file names are at most 255 bytes)


def _remove_live_temps() -> None:
    for tmp in list(_live_temps):
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        _live_temps.discard(tmp)


def _on_signal(signum, frame):
    prev = _previous.get(signum, signal.SIG_DFL)
    if prev == signal.SIG_IGN:
        return
    if callable(prev):
        try:
            prev(signum, frame)
        except BaseException:
            _remove_live_temps()
            raise
        return  # the previous handler let the process go on: so does the write
    _remove_live_temps()
    raise SystemExit(128 + signum)  # 143 for SIGTERM, as a shell reports a killed process


@contextlib.contextmanager
def _signal_guard():
    """While a temp file exists: SIGTERM / SIGHUP remove it before the process ends (main
    thread only, where Python allows handlers; the previous handlers come back afterwards)."""
    global _guard_depth
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _guard_depth += 1
    if _guard_depth == 1:
        _previous.clear()
        for sig in _SIGNALS:
            prev = signal.getsignal(sig)
            if prev is None:  # installed outside Python: cannot be restored, leave it
                continue
            _previous[sig] = prev
            signal.signal(sig, _on_signal)
    try:
        yield
    finally:
        _guard_depth -= 1
        if _guard_depth == 0:
            for sig, prev in _previous.items():
                signal.signal(sig, prev)
            _previous.clear()


def check_target(path: str | os.PathLike) -> Path:
    """Refuse to write `path` when it is a symbolic link (`SymlinkRefusedError`) or a folder
    (`IsADirectoryError`); a missing or regular file is fine."""
    path = Path(path)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return path
    if stat.S_ISLNK(st.st_mode):
        raise SymlinkRefusedError(
            errno.ELOOP, "refusing to write through a symbolic link (remove it first)", str(path)
        )
    if stat.S_ISDIR(st.st_mode):
        raise IsADirectoryError(errno.EISDIR, "is a folder, cannot write a file there", str(path))
    return path


def _umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask


def atomic_write(path: str | os.PathLike, write: Callable[[BinaryIO], object]) -> Path:
    """Write a file atomically: `write(f)` fills a unique temp file in `path`'s folder (a binary
    file object: `fig.savefig(f, format="png")`, `np.savez(f, ...)`, `f.write(data)`), which is
    fsynced and renamed over `path` (see the module docstring).  Returns `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    check_target(path)
    with _signal_guard():
        fd, tmp = tempfile.mkstemp(
            dir=path.parent, prefix=f".{path.name[:_NAME_MAX]}.", suffix=".tmp"
        )
        _live_temps.add(tmp)
        try:
            with os.fdopen(fd, "wb") as f:
                write(f)
                f.flush()
                os.fsync(f.fileno())
                # mkstemp makes the file private (0600); results are ordinary files (umask).
                os.fchmod(f.fileno(), 0o666 & ~_umask())
            check_target(path)  # again just before the rename
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
        finally:
            _live_temps.discard(tmp)
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """`atomic_write` of `data`."""
    return atomic_write(path, lambda f: f.write(data))


def clean_stale_temps(
    folder: str | os.PathLike, max_age_s: float = 600.0, depth: int = 2
) -> list[Path]:
    """Remove kdto's temp files (`.NAME.XXXXXXXX.tmp`, regular files, not symlinks) older than
    `max_age_s` in `folder` and its subfolders down to `depth` levels (a killed process leaves
    them; a live writer's temp file is seconds old).  Returns the removed paths."""
    removed: list[Path] = []
    now = time.time()
    root = Path(folder)

    def visit(d: Path, level: int):
        try:
            entries = list(os.scandir(d))
        except OSError:
            return
        for e in entries:
            try:
                if e.is_dir(follow_symlinks=False):
                    if level < depth:
                        visit(Path(e.path), level + 1)
                    continue
                if not _TEMP_RE.match(e.name) or not e.is_file(follow_symlinks=False):
                    continue
                if now - e.stat(follow_symlinks=False).st_mtime < max_age_s:
                    continue
                os.unlink(e.path)
                removed.append(Path(e.path))
            except OSError:
                continue

    visit(root, 0)
    return removed


def check_output_dir(out: str | os.PathLike) -> Path:
    """Make sure results can be written to the folder `out` before any work: it is created if
    missing, must be a folder and writable (a probe file is created and removed).  Raises
    `OSError` with a one-line message otherwise."""
    out = Path(out)
    if os.path.lexists(out) and not out.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, "exists and is not a folder", str(out))
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OSError(e.errno, f"cannot create the folder ({e.strerror})", str(out)) from None
    try:
        fd, probe = tempfile.mkstemp(dir=out, prefix=".kdto-write-test.", suffix=".tmp")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise OSError(e.errno, f"folder is not writable ({e.strerror})", str(out)) from None
    return out


def write_json(path: str | os.PathLike, obj, indent: int | None = 1) -> Path:
    data = json.dumps(to_jsonable(obj), indent=indent, allow_nan=False).encode()
    return atomic_write_bytes(path, data + b"\n")


def read_json(path: str | os.PathLike):
    """Parse a JSON file; a truncated or corrupt one raises `FileFormatError` naming the file."""
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise FileFormatError(
            f"{path}: not valid JSON ({e.msg} at line {e.lineno}, column {e.colno}; "
            "truncated or corrupt?)"
        ) from None
    except UnicodeDecodeError as e:
        raise FileFormatError(f"{path}: not a JSON text file ({e.reason})") from None
