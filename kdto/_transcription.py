r"""Direct collocation: trapezoidal and Hermite-Simpson (separated form) on a mesh of segments.

The final time is scaled out: $t = T\tau$, $\tau \in [0, 1]$, with mesh breakpoints
$0 = \tau_0 < \dots < \tau_N = 1$ and segment lengths $h_k = T(\tau_{k+1} - \tau_k)$ (Betts 2010,
ch. 4; Kelly 2017, "An introduction to trajectory optimization").

Collocation points: trapezoidal uses the $N+1$ mesh nodes; Hermite-Simpson interleaves nodes
and segment midpoints, $2N+1$ points ordered $x_0, x_{1/2}, x_1, \dots, x_N$.

Defects (both are zero at a solution):

- trapezoidal: $x_{k+1} - x_k - \tfrac{h_k}{2}(f_k + f_{k+1})$;
- Hermite-Simpson: $x_{k+1/2} - \tfrac12(x_k + x_{k+1}) - \tfrac{h_k}{8}(f_k - f_{k+1})$ and
  $x_{k+1} - x_k - \tfrac{h_k}{6}(f_k + 4 f_{k+1/2} + f_{k+1})$.

Padding (`pad_mesh`, `padded=True`): a mesh of $N$ segments is carried as one of $N_b \ge N$,
the real breakpoints followed by zero-width segments $[\dots, \tau_N = 1, 1, \dots, 1]$, so one
compiled solver serves every $N \le N_b$ (`num_segments` is static, the mesh is data).  With
$h_k = 0$ the quadrature weights of the padded points vanish, `defect_coefficients` drops the
padded segments' rows, and `end_point` (the real final node, read by the boundary terms) is
data too; the NLP makes the padded points inert (`kdto._nlp`), and
`kdto._solution.strip_padding` cuts a padded `Solution` back to the real mesh.

The running cost uses the matching quadrature (trapezoid / Simpson).  Interpolants, as each
method defines them: trapezoidal, linear controls and quadratic states; Hermite-Simpson,
quadratic controls through $u_k, u_{k+1/2}, u_{k+1}$ and cubic Hermite states through
$x_k, f_k, x_{k+1}, f_{k+1}$.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

METHODS = ("trapezoidal", "hermite_simpson")


class Transcription(eqx.Module):
    """A collocation scheme on a mesh (static: method and size; the mesh is an array).  With
    `padded`, trailing zero-width segments of the mesh are padding (module docstring)."""

    method: str = eqx.field(static=True)
    num_segments: int = eqx.field(static=True)
    mesh: Float[Array, " N+1"]
    padded: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}; got {self.method!r}")

    @property
    def num_points(self) -> int:
        return self.num_segments + 1 if self.method == "trapezoidal" else 2 * self.num_segments + 1

    @property
    def num_defects(self) -> int:
        """Rows of defects (each of the state's size)."""
        return self.num_segments if self.method == "trapezoidal" else 2 * self.num_segments

    @property
    def node_stride(self) -> int:
        return 1 if self.method == "trapezoidal" else 2

    # -- padding (module docstring) ------------------------------------------------------------
    def segment_pad(self):
        """Which segments are padding, (N,) bool (`None` on an unpadded transcription)."""
        if not self.padded:
            return None
        return jnp.diff(self.mesh) <= 0

    def point_pad(self):
        """Which collocation points are padding, (M,) bool (`None` unpadded): every point of a
        zero-width segment but its first node (the last real node, or a copy of it)."""
        seg = self.segment_pad()
        if seg is None:
            return None
        per = jnp.repeat(seg, self.node_stride)
        return jnp.concatenate([jnp.zeros((1,), bool), per])

    def num_real_segments(self):
        """The segments of positive width: `num_segments` unpadded (an int), else an array."""
        if not self.padded:
            return self.num_segments
        return jnp.sum(~self.segment_pad())

    def end_point(self):
        """Index of the real final node: `num_points - 1` unpadded (an int), else an array."""
        if not self.padded:
            return self.num_points - 1
        return self.node_stride * self.num_real_segments()

    def point_tau(self) -> Float[Array, " M"]:
        """Normalised times of the collocation points."""
        if self.method == "trapezoidal":
            return self.mesh
        mid = 0.5 * (self.mesh[:-1] + self.mesh[1:])
        out = jnp.zeros(self.num_points, self.mesh.dtype)
        return out.at[0::2].set(self.mesh).at[1::2].set(mid)

    def quadrature_weights(self) -> Float[Array, " M"]:
        r"""$w$ with $\int_0^T L\,dt \approx T \sum_j w_j L_j$."""
        d = jnp.diff(self.mesh)
        if self.method == "trapezoidal":
            w = jnp.zeros(self.num_points, d.dtype)
            return w.at[:-1].add(0.5 * d).at[1:].add(0.5 * d)
        w = jnp.zeros(self.num_points, d.dtype)
        return w.at[0:-1:2].add(d / 6).at[2::2].add(d / 6).at[1::2].add(4 * d / 6)

    def defects(self, X, F, T) -> Float[Array, "D n"]:
        """Defect rows (unscaled), given states X and dynamics F at the points."""
        h = (T * jnp.diff(self.mesh))[:, None]
        if self.method == "trapezoidal":
            return X[1:] - X[:-1] - 0.5 * h * (F[:-1] + F[1:])
        xk, xm, xk1 = X[0:-1:2], X[1::2], X[2::2]
        fk, fm, fk1 = F[0:-1:2], F[1::2], F[2::2]
        mid = xm - 0.5 * (xk + xk1) - h / 8 * (fk - fk1)
        simpson = xk1 - xk - h / 6 * (fk + 4 * fm + fk1)
        # Interleave so row 2k is the midpoint defect of segment k and row 2k+1 its Simpson one.
        return jnp.stack([mid, simpson], axis=1).reshape(-1, X.shape[1])

    def defect_coefficients(self):
        r"""Defects as linear maps: row r of segment k is
        $\sum_p c^x_{rp}\,\tilde x_{j(k,p)} + c^g_{krp}\,\tilde G_{j(k,p)}$ with
        $\tilde G = T f / x_s$ and $j(k, p)$ the segment's points.

        Returns `cx` (R, P), `cg` (N, R, P) and the point indices `sp` (N, P) (numpy, static).
        On a padded mesh `cx` is (N, R, P), zero for padded segments: their rows vanish
        identically (the padded states are eliminated, `kdto._nlp`), so they get no
        multipliers and add nothing to the KKT system.
        """
        d = jnp.diff(self.mesh)
        k = np.arange(self.num_segments)
        if self.method == "trapezoidal":
            cx = jnp.asarray([[-1.0, 1.0]], d.dtype)
            cg = -0.5 * d[:, None, None] * jnp.ones((1, 1, 2), d.dtype)
            sp = np.stack([k, k + 1], 1)
        else:
            cx = jnp.asarray([[-0.5, 1.0, -0.5], [-1.0, 0.0, 1.0]], d.dtype)
            base = jnp.asarray([[-1 / 8, 0.0, 1 / 8], [-1 / 6, -4 / 6, -1 / 6]], d.dtype)
            cg = d[:, None, None] * base[None]
            sp = np.stack([2 * k, 2 * k + 1, 2 * k + 2], 1)
        if self.padded:
            cx = jnp.where(self.segment_pad()[:, None, None], 0.0, cx[None])
        return cx, cg, sp

    # -- interpolation -----------------------------------------------------------------------
    def _locate(self, tau):
        # On a padded mesh tau = 1 would land on a zero-width segment: clip to the real ones.
        last = self.num_real_segments() - 1
        k = jnp.clip(jnp.searchsorted(self.mesh, tau, side="right") - 1, 0, last)
        d = self.mesh[k + 1] - self.mesh[k]
        return k, (tau - self.mesh[k]) / jnp.where(d > 0, d, 1.0), d

    def interpolate(self, X, U, F, T, t) -> tuple[Array, Array]:
        """States and controls at times `t` (scalar or array), the way the method defines them."""
        t = jnp.asarray(t, X.dtype)
        flat = jnp.atleast_1d(t).reshape(-1)
        xs, us = jax.vmap(lambda ti: self._interp_one(X, U, F, T, ti))(flat)
        return xs.reshape(t.shape + X.shape[1:]), us.reshape(t.shape + U.shape[1:])

    def _interp_one(self, X, U, F, T, t):
        # `where` rather than `clip`: at t = 0 or t = T, clip's derivative is 1/2 (a tie), which
        # would halve d/dt (and d/dT) of the interpolant at the ends.
        tau = t / T
        tau = jnp.where(tau < 0.0, 0.0, jnp.where(tau > 1.0, 1.0, tau))
        k, s, d = self._locate(tau)
        h = T * d
        st = self.node_stride
        i0, i1 = st * k, st * (k + 1)
        x0, x1, f0, f1 = X[i0], X[i1], F[i0], F[i1]
        if self.method == "trapezoidal":
            u = (1 - s) * U[i0] + s * U[i1]
            x = x0 + h * (f0 * s + 0.5 * (f1 - f0) * s * s)
            return x, u
        um = U[i0 + 1]
        # Quadratic Lagrange basis on s in {0, 1/2, 1}.
        u = (
            (2 * (s - 0.5) * (s - 1)) * U[i0]
            + (-4 * s * (s - 1)) * um
            + (2 * s * (s - 0.5)) * U[i1]
        )
        h00 = 2 * s**3 - 3 * s**2 + 1
        h10 = s**3 - 2 * s**2 + s
        h01 = -2 * s**3 + 3 * s**2
        h11 = s**3 - s**2
        x = h00 * x0 + h10 * h * f0 + h01 * x1 + h11 * h * f1
        return x, u

    def interpolate_state_derivative(self, X, F, T, t):
        """d/dt of the state interpolant at times `t`."""
        U = jnp.zeros((X.shape[0], 1), X.dtype)
        return jax.vmap(lambda ti: jax.jacfwd(lambda tt: self._interp_one(X, U, F, T, tt)[0])(ti))(
            jnp.atleast_1d(jnp.asarray(t, X.dtype))
        )

    def segment_errors(self, dynamics, X, U, F, T, p, num_quad: int = 8) -> Float[Array, "N n"]:
        r"""Absolute error estimate per segment and state component, as OptimTraj's
        `soln.info.error`: $\epsilon_k = \int_{t_k}^{t_{k+1}} |\dot x_{interp} - f(t, x_{interp},
        u_{interp})|\,dt$ by Gauss-Legendre quadrature."""
        gx, gw = np.polynomial.legendre.leggauss(num_quad)
        gx = jnp.asarray(0.5 * (gx + 1), X.dtype)
        gw = jnp.asarray(0.5 * gw, X.dtype)
        d = jnp.diff(self.mesh)

        def seg(k):
            taus = self.mesh[k] + gx * d[k]
            ts = T * taus
            x, u = jax.vmap(lambda ti: self._interp_one(X, U, F, T, ti))(ts)
            xd = self.interpolate_state_derivative(X, F, T, ts)
            f = jax.vmap(lambda ti, xi, ui: dynamics(ti, xi, ui, p))(ts, x, u)
            return T * d[k] * jnp.sum(gw[:, None] * jnp.abs(xd - f), axis=0)

        return jax.vmap(seg)(jnp.arange(self.num_segments))


def cx_spec(cx) -> str:
    """The einsum subscripts of `defect_coefficients`' `cx`: "rp" (shared by the segments) or,
    on a padded mesh, "krp" (per segment)."""
    return "krp" if cx.ndim == 3 else "rp"


def pad_mesh(mesh, size: int):
    """`mesh` (N + 1 breakpoints) followed by `size - N` zero-width segments at 1."""
    mesh = np.asarray(mesh, dtype=np.float64)
    return np.concatenate([mesh, np.ones(size + 1 - mesh.size)])


def uniform_mesh(num_segments: int, dtype) -> Array:
    return jnp.linspace(0.0, 1.0, num_segments + 1, dtype=dtype)


def refine_mesh(mesh: np.ndarray, errors: np.ndarray, tol: float, max_segments: int) -> np.ndarray:
    """Bisect every segment whose error exceeds `tol` (largest first, up to `max_segments`)."""
    mesh = np.asarray(mesh, dtype=np.float64)
    errors = np.asarray(errors, dtype=np.float64)
    order = np.argsort(-errors)
    room = max_segments - (mesh.size - 1)
    split = [k for k in order if errors[k] > tol][: max(room, 0)]
    mids = 0.5 * (mesh[np.array(split, dtype=int)] + mesh[np.array(split, dtype=int) + 1])
    return np.sort(np.concatenate([mesh, mids]))
