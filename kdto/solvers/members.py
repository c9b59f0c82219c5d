"""Per-member selection in a batch written by hand (the batching rules of
`kdto.solvers.compacted_loop` and `kdto.solvers.shift_search`, and `solve_stream`'s refills).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def select(mask, new, old):
    """`new` where `mask` (one bool per member, the leading axis of every leaf), else `old`:
    what `vmap` of `lax.while_loop` does to freeze a finished member."""
    return jax.tree_util.tree_map(
        lambda n, o: jnp.where(mask.reshape((-1,) + (1,) * (n.ndim - 1)), n, o), new, old
    )
