"""Result types: status codes, default tolerances and the `Solution` pytree (and its file)."""

from __future__ import annotations

import dataclasses
import enum
import io
import json
import os
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from kdto import _io
from kdto._serialize import SCHEMA_VERSION, provenance
from kdto._transcription import Transcription, pad_mesh


class RESULTS(enum.IntEnum):
    """Solver status codes, carried per batch element as int32 arrays (`Solution.status`)."""

    converged = 0
    max_iterations = 1
    diverged = 2
    infeasible = 3
    stalled = 4

    @property
    def message(self) -> str:
        return _MESSAGES[self]

    @classmethod
    def describe(cls, code) -> str:
        return cls(int(code)).name


_MESSAGES = {
    RESULTS.converged: "converged: constraints and stationarity within tolerance",
    RESULTS.max_iterations: "stopped at the iteration limit before reaching the tolerances",
    RESULTS.diverged: "diverged: a non-finite value appeared",
    RESULTS.infeasible: "infeasible: the constraint violation stalled at the maximum penalty",
    RESULTS.stalled: (
        "stalled before the iteration limit: five line searches in a row found no acceptable "
        "step, short of the tolerances"
    ),
}


#: (constraint_tol, optimality_tol) defaults per dtype.  In float32 the exact optimum of the
#: block move ends with scaled defects ~2e-7 and, with the interior point, a KKT residual
#: ~4e-5 (float64's 1e-7 / 1e-6 are out of reach); the float32 defaults leave a margin.
DEFAULT_TOLERANCES = {"float64": (1e-7, 1e-6), "float32": (1e-5, 1e-4)}

#: float32 rounding (eps = 1.2e-7) keeps violation and residual above about these: a tighter
#: explicit tolerance gets a warning from `kdto.solve`.
FLOAT32_REACH = (1e-6, 1e-5)


class Multipliers(eqx.Module):
    """Lagrange multipliers at the solution (PHR sign convention: L = f + lam.c + nu.g)."""

    defects: Float[Array, "D n"]
    boundary: Float[Array, " nh"]
    path: Float[Array, "M ng"]
    path_equality: Float[Array, "M ne"]
    boundary_inequality: Float[Array, " nb"]
    lower: Float[Array, " nz"]
    upper: Float[Array, " nz"]


class Iterations(eqx.Module):
    outer: Int[Array, ""]
    inner: Int[Array, ""]


class Solution(eqx.Module):
    """The result of `kdto.solve` (a pytree; under `solve_batch` every leaf gains a batch axis).

    **Fields:**

    - `t` (M,), `x` (M, n), `u` (M, m): the collocation points (mesh nodes, and for
      Hermite-Simpson the segment midpoints interleaved); `xdot` (M, n) the dynamics there.
    - `T`: final time; `cost`: objective value (grid quadrature).
    - `t0`: initial time (0 unless the OCP has `t0_bounds`); `parameters`: the optimized
      `decision_parameters` by name (`{}` if none).
    - `status`: a `RESULTS` code; `converged`: `status == converged`.
    - `max_defect`: max scaled defect; `max_bound_violation`: max scaled bound violation;
      `max_path_violation`, `max_path_equality_violation`, `max_boundary_violation`,
      `max_boundary_inequality_violation`: user constraints as given.
    - `iterations`: `outer` and total `inner` iterations (augmented Lagrangian: outer
      iterations and subproblem iterations; interior point: both count its Newton steps).
    - `kkt_residual`: max-norm of the scaled Lagrangian gradient.
    - `multipliers`: `Multipliers`; with `penalty` and `z` (the scaled decision vector) they
      define the active set and the KKT system for implicit differentiation.
    - `segment_error` (N, n): per-segment dynamics-residual integral (OptimTraj's error).
    - `transcription`: the method and mesh.
    """

    t: Float[Array, " M"]
    x: Float[Array, "M n"]
    u: Float[Array, "M m"]
    xdot: Float[Array, "M n"]
    T: Float[Array, ""]
    cost: Float[Array, ""]
    status: Int[Array, ""]
    converged: Bool[Array, ""]
    max_defect: Float[Array, ""]
    max_bound_violation: Float[Array, ""]
    max_path_violation: Float[Array, ""]
    max_boundary_violation: Float[Array, ""]
    max_path_equality_violation: Float[Array, ""]
    max_boundary_inequality_violation: Float[Array, ""]
    iterations: Iterations
    kkt_residual: Float[Array, ""]
    multipliers: Multipliers
    penalty: Float[Array, ""]
    z: Float[Array, " nz"]
    segment_error: Float[Array, "N n"]
    transcription: Transcription
    t0: Float[Array, ""]
    parameters: dict

    @property
    def method(self) -> str:
        return self.transcription.method

    @property
    def num_segments(self) -> int:
        return self.transcription.num_segments

    @property
    def nodes(self):
        """(t, x, u) at the mesh nodes only."""
        st = self.transcription.node_stride
        return self.t[..., ::st], self.x[..., ::st, :], self.u[..., ::st, :]

    def save(self, path):
        """Write this solution (batched or not) to `path` (`.npz`, atomic, no pickle) with its
        `schema_version` and provenance (kdto / JAX versions, device, time, command); read it
        back with `kdto.load(path)`."""
        return save_solution(self, path)

    def interpolate(self, t):
        """`(x(t), u(t))` from the method's own interpolant (see `kdto._transcription`).

        Works on an unbatched `Solution`; for a batch use `jax.vmap`.
        """
        if self.T.ndim:
            raise ValueError("interpolate() needs an unbatched Solution; use jax.vmap over a batch")
        t = jnp.asarray(t, self.x.dtype) - self.t0
        return self.transcription.interpolate(self.x, self.u, self.xdot, self.T - self.t0, t)

    def message(self) -> str:
        return RESULTS(int(self.status)).message if self.status.ndim == 0 else str(self.status)


def status_code(x) -> Array:
    return jnp.asarray(x, jnp.int32)


# -- files (`Solution.save`, `kdto.load`; the format is described in `kdto._serialize`) ----

_KIND = "kdto.Solution"


def _flatten(sol) -> dict[str, np.ndarray]:
    out = {}
    for name, value in vars(sol).items():
        if isinstance(value, dict):
            for sub, leaf in value.items():
                out[f"{name}.{sub}"] = np.asarray(leaf)
        elif isinstance(value, Iterations | Multipliers | Transcription):
            for sub, leaf in vars(value).items():
                if not isinstance(leaf, str | int):
                    out[f"{name}.{sub}"] = np.asarray(leaf)
        else:
            out[name] = np.asarray(value)
    return out


def save_solution(sol, path: str | os.PathLike) -> Path:
    """Write `sol` to `path` (`.npz`), atomically; returns the path."""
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

    # Fields added after schema 1 (path equalities; schema 3: boundary inequalities): absent
    # from older files, zero-sized there.
    lead = np.shape(data.get("t", np.zeros(0)))
    defaults = {
        "multipliers.path_equality": np.zeros((*lead, 0)),
        "max_path_equality_violation": np.zeros(lead[:-1]),
        "multipliers.boundary_inequality": np.zeros((*lead[:-1], 0)),
        "max_boundary_inequality_violation": np.zeros(lead[:-1]),
        "t0": np.zeros(lead[:-1]),
    }

    def part(cls, prefix, **static):
        kw = {}
        for fld in dataclasses.fields(cls):
            if fld.name in static:
                continue
            key = f"{prefix}.{fld.name}"
            if key not in data and key in defaults:
                data[key] = defaults[key]
            if key not in data:
                raise ValueError(f"{path}: missing array {key!r}")
            kw[fld.name] = jnp.asarray(data.pop(key))
        return cls(**kw, **static)

    # A returned Solution is never padded (`strip_padding`), so neither is a saved one.
    tr = part(
        Transcription, "transcription", method=meta["method"],
        num_segments=meta["num_segments"], padded=False,
    )  # fmt: skip
    its = part(Iterations, "iterations")
    mult = part(Multipliers, "multipliers")
    kw = {}
    prefix = "parameters."
    kw["parameters"] = {
        k[len(prefix) :]: jnp.asarray(v) for k, v in data.items() if k.startswith(prefix)
    }
    for fld in dataclasses.fields(Solution):
        if fld.name in ("transcription", "iterations", "multipliers", "parameters"):
            continue
        if fld.name not in data and fld.name in defaults:
            data[fld.name] = defaults[fld.name]
        if fld.name not in data:
            raise ValueError(f"{path}: missing array {fld.name!r}")
        kw[fld.name] = jnp.asarray(data[fld.name])
    return Solution(**kw, iterations=its, multipliers=mult, transcription=tr)


# -- padded meshes (`kdto.solve(pad_to=...)`; the layout is `kdto._transcription`'s) --------


def _z_rows(z, rows: int, num_points: int, n: int, m: int):
    """The entries of a z-shaped vector (X (M, n), U (M, m), then T if free) at the first
    `rows` points: X and U rows are cut, a trailing T is kept."""
    M = num_points
    return jnp.concatenate([z[: rows * n], z[M * n : M * n + rows * m], z[M * (n + m) :]])


def _z_pad(z, rows: int, num_points: int, n: int, m: int):
    """A z-shaped vector on `num_points` points from one on `rows` points: zero X and U rows
    appended, a trailing T kept."""
    pad = num_points - rows
    X, U = z[: rows * n].reshape(rows, n), z[rows * n : rows * (n + m)].reshape(rows, m)
    X = jnp.concatenate([X, jnp.zeros((pad, n), z.dtype)])
    U = jnp.concatenate([U, jnp.zeros((pad, m), z.dtype)])
    return jnp.concatenate([X.ravel(), U.ravel(), z[rows * (n + m) :]])


# One compiled program per real size instead of ~40 eager slices and concatenations, each a
# compile of its own the first time: eagerly, stripping and padding added ~1.2 s to a padded
# solve of every new real size (paper-4.1, 21 of 24 segments: 0.9 s for the solve itself).
@eqx.filter_jit
def strip_padding(sol: Solution, num_segments: int, num_states: int) -> Solution:
    """The `Solution` of a padded solve cut back to its real mesh of `num_segments` segments
    (its first points, defect rows and segments; `num_states`: the solved (core) problem's
    states, of `z`'s layout)."""
    tr = sol.transcription
    stride = tr.node_stride
    M, D = num_segments * stride + 1, num_segments * stride
    Mb = tr.num_points
    n, m = num_states, sol.u.shape[-1]
    mult = sol.multipliers
    mult = dataclasses.replace(
        mult,
        defects=mult.defects[:D],
        path=mult.path[:M],
        path_equality=mult.path_equality[:M],
        lower=_z_rows(mult.lower, M, Mb, n, m),
        upper=_z_rows(mult.upper, M, Mb, n, m),
    )
    real = Transcription(
        method=tr.method, num_segments=num_segments, mesh=tr.mesh[: num_segments + 1]
    )
    return dataclasses.replace(
        sol,
        t=sol.t[:M],
        x=sol.x[:M],
        u=sol.u[:M],
        xdot=sol.xdot[:M],
        multipliers=mult,
        z=_z_rows(sol.z, M, Mb, n, m),
        segment_error=sol.segment_error[:num_segments],
        transcription=real,
    )


def pad_solution(sol: Solution, num_segments: int) -> Solution:
    """An (unbatched, unpadded) `Solution` in the layout of its mesh padded to `num_segments`
    segments, as a warm start of a padded solve: padded points copy the final point (t, x; u
    and xdot zero), multipliers, z's padded entries and segment errors are zero."""
    tr = sol.transcription
    # The padded mesh from the concrete one (numpy), outside the compiled part.
    padded = Transcription(
        method=tr.method,
        num_segments=num_segments,
        mesh=jnp.asarray(pad_mesh(np.asarray(tr.mesh), num_segments), tr.mesh.dtype),
        padded=True,
    )
    return _pad_arrays(sol, padded)


@eqx.filter_jit
def _pad_arrays(sol: Solution, padded: Transcription) -> Solution:
    """`pad_solution`'s arrays, compiled once per pair of sizes (as `strip_padding`)."""
    tr = sol.transcription
    num_segments = padded.num_segments
    stride = tr.node_stride
    M = tr.num_points
    Mb, Db = num_segments * stride + 1, num_segments * stride
    m = sol.u.shape[-1]
    # z = (X (M, ns), U (M, m)[, T]): ns, the core problem's states, from its size.
    ns = (sol.z.shape[0] - sol.z.shape[0] % M) // M - m

    def rows(a, total, fill=None):
        extra = total - a.shape[0]
        tail = (
            jnp.zeros((extra,) + a.shape[1:], a.dtype)
            if fill is None
            else (jnp.broadcast_to(fill, (extra,) + a.shape[1:]))
        )
        return jnp.concatenate([a, tail])

    mult = sol.multipliers
    mult = dataclasses.replace(
        mult,
        defects=rows(mult.defects, Db),
        path=rows(mult.path, Mb),
        path_equality=rows(mult.path_equality, Mb),
        lower=_z_pad(mult.lower, M, Mb, ns, m),
        upper=_z_pad(mult.upper, M, Mb, ns, m),
    )
    return dataclasses.replace(
        sol,
        t=rows(sol.t, Mb, sol.t[-1]),
        x=rows(sol.x, Mb, sol.x[-1]),
        u=rows(sol.u, Mb),
        xdot=rows(sol.xdot, Mb),
        multipliers=mult,
        z=_z_pad(sol.z, M, Mb, ns, m),
        segment_error=rows(sol.segment_error, num_segments),
        transcription=padded,
    )
