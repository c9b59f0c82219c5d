r"""Compile a jitted function on another thread, ahead of its first call (`compile_ahead`).

XLA compiles a program on one core and lets go of Python's GIL while it does, so a program
whose input shapes are known early can be compiled beside other work: on a machine with a spare
core (`kdto.config.spare_cores()`) its compile time is hidden.  `kdto.detumble.plan` compiles
the plan's continuous-time analysis this way while the solver compiles: a cold `kdto solve
paper-4.1` on 2 cores took ~32 s instead of ~37 (`benchmarks/RESULTS.md`, "How long does
compiling take?"; the two compiles slow each other there, so less than the analysis' ~8 s is
saved).

The compiled program lands in JAX's own caches (the in-memory cache of the jitted function and,
when it is on, the persistent cache), so the later call with arrays of the same shapes, dtypes
and weak types finds it there and does not compile again.  A call that comes while the
compile is still running would compile a second copy: `Ahead.wait` first.
"""

from __future__ import annotations

import logging
import threading

import jax
import numpy as np
from jax import lax

__all__ = ["Ahead", "compile_ahead"]

log = logging.getLogger("kdto")


def _stand_in(leaf):
    """An array of zeros for a `jax.ShapeDtypeStruct` (weak-typed when the struct is: the weak
    type is part of a compiled program's signature); other leaves as they are."""
    if not isinstance(leaf, jax.ShapeDtypeStruct):
        return leaf
    if getattr(leaf, "weak_type", False):
        z = lax.full(leaf.shape, np.zeros((), leaf.dtype).item())
        if z.dtype == leaf.dtype:
            return z
    return np.zeros(leaf.shape, leaf.dtype)


class Ahead:
    """A compile running on its own thread (`compile_ahead`)."""

    def __init__(self, what: str):
        self.what = what
        self.error: BaseException | None = None
        self._thread: threading.Thread | None = None

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the compile has finished (or `timeout` seconds passed); True when it
        finished without an error.  A failed compile only means the first call compiles."""
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                return False
        return self.error is None


def compile_ahead(fn, *args, what: str = "", **kwargs) -> Ahead:
    """Lower and compile `fn(*args, **kwargs)` on a daemon thread; return its `Ahead`.

    - `fn`: a `jax.jit` or `equinox.filter_jit` function (anything with `.lower(...)` whose
      result has `.compile()`).
    - `args`, `kwargs`: its arguments, in which `jax.ShapeDtypeStruct` leaves (as
      `jax.eval_shape` returns them) stand for arrays of that shape, dtype and weak type.
      Nothing is run: only the shapes matter.

    Errors on the thread are kept (`Ahead.error`) and logged at DEBUG on the "kdto" logger,
    never raised: the first real call then compiles, and raises if the error is real."""
    ahead = Ahead(what or getattr(fn, "__name__", repr(fn)))
    args, kwargs = jax.tree_util.tree_map(_stand_in, (args, kwargs))

    def work():
        try:
            fn.lower(*args, **kwargs).compile()
        except BaseException as e:  # noqa: BLE001 -- reported through `Ahead.error`
            ahead.error = e
            log.debug("kdto: compiling %s ahead failed: %r", ahead.what, e)

    ahead._thread = threading.Thread(target=work, name=f"kdto-ahead-{ahead.what}", daemon=True)
    ahead._thread.start()
    return ahead
