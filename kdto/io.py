"""Files that are never half-written: the one atomic writer every kdto file goes through, JSON
helpers, and output checks (public: the detumbling client and user scripts use it).  See
`kdto._io` for the details of each."""

from kdto._io import (
    FileFormatError,
    SymlinkRefusedError,
    atomic_write,
    atomic_write_bytes,
    check_output_dir,
    check_target,
    clean_stale_temps,
    read_json,
    to_jsonable,
    write_json,
)

__all__ = [
    "FileFormatError",
    "SymlinkRefusedError",
    "atomic_write",
    "atomic_write_bytes",
    "check_output_dir",
    "check_target",
    "clean_stale_temps",
    "read_json",
    "to_jsonable",
    "write_json",
]
