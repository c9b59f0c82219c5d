"""Results that travel: the provenance every kdto file carries, and the schema of a `Solution`
file (`Solution.save` / `kdto.load`, in `kdto._solution`).

A `Solution` file holds each array of the `Solution` under its field path (`x`, `multipliers.defects`,
`transcription.mesh`, ...) and one JSON string `__meta__` with `schema_version`, the static
fields (collocation method, number of segments) and `provenance()`.  No pickle: loading a file
runs no code from it.  A batched `Solution` (from `solve_batch`) round-trips the same way.
"""

from __future__ import annotations

import datetime
import platform
import sys
from pathlib import Path

__all__ = ["SCHEMA_VERSION", "provenance"]

#: 2: path equalities (`multipliers.path_equality`, `max_path_equality_violation`); 3: boundary
#: inequalities (`multipliers.boundary_inequality`, `max_boundary_inequality_violation`),
#: decision parameters (`parameters.<name>`) and the initial time (`t0`).
#: Files of older schemas load with the newer fields zero-sized.
SCHEMA_VERSION = 3


def provenance() -> dict:
    """Who wrote a result, with what, where and when: kdto / JAX / jaxlib versions, the default
    device, the host's Python and platform, the UTC time and the command line."""
    import jax
    import jaxlib

    from kdto._version import __version__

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
