r"""One linearization of the collocation NLP per iteration: values and Jacobians of every point
function, computed once, and the products $J^T w$ and $J d$ assembled from them.

A Newton-type iteration needs, at one point $z$, the values $(f, c, g)$, several products
$J^T w$ (the Lagrangian gradient, the right-hand sides of the step and of its second-order
correction, the objective gradient) and several products $J d$ (the multiplier steps).  With
`jax.vjp` / `jax.jvp` of `evaluate` each call traces and compiles one more pass through the
user's functions.  Here every point function is differentiated once, forward mode over its own
$s + 1$ inputs ($\zeta_j = (\tilde x_j, \tilde u_j)$ and $\tilde T$):

$$F_j = (L_j, \tilde G_j, g_j, e_j), \qquad J^F_j = \partial F_j / \partial(\zeta_j, \tilde T)
\quad (1 + n + n_g + n_e) \times (s + 1),$$

and the boundary functions $F_B = (f_B, h, b)$ once over $(\tilde x_0, \tilde x_T, \tilde T)$.
Every defect row is linear in $\tilde x$ and $\tilde G$ (`Transcription.defect_coefficients`:
$d_{kr} = \sum_p c^x_{rp}\tilde x_{j(k,p)} + c^g_{krp}\tilde G_{j(k,p)}$), so

$$J d = \big(\textstyle\sum_j \delta L_j + \delta f_B,\; (c^x \delta\tilde x + c^g \delta\tilde G,
\delta h, \delta e),\; (\delta g, \delta b)\big), \qquad \delta F_j = J^F_j (\delta\zeta_j,
\delta\tilde T),$$

and $J^T w$ is its transpose, point by point (the defect cotangents pulled back to the points
by the same coefficients).  The products are einsums over small blocks: no pass through the
user's functions.  The same per-point Jacobians are the $J_k$ of `newton_system`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from kdto._transcription import cx_spec


class Linearization(eqx.Module):
    """Values and Jacobians of a `CollocationNLP` at one point `z` (`CollocationNLP.linearize`).

    - `f`, `c`, `g`: `evaluate(z)`;
    - `JF` (M, 1 + n + ng + ne, s + 1): per point, the Jacobian of (cost, G, path inequalities,
      path equalities) with respect to (zeta_j, T~);
    - `JB` (1 + nh + nb, 2n + 1): the Jacobian of (terminal cost, boundary equalities, boundary
      inequalities) with respect to (x~_0, x~_T, T~);
    - `H` (M, s + 1, s + 1), `HB` (2n + 1, 2n + 1): with multipliers, the Hessian blocks of the
      Lagrangian f + lam.c + nu.g per point and of its boundary part (else None).

    `vjp` and `jvp` equal `jax.vjp` / `jax.jvp` of `evaluate` at `z` (tests/test_linearize.py)."""

    f: Float[Array, ""]
    c: Float[Array, " nc"]
    g: Float[Array, " ng_total"]
    JF: Float[Array, "M nF s1"]
    JB: Float[Array, "nFB b1"]
    H: Float[Array, "M s1 s1"] | None
    HB: Float[Array, "b1 b1"] | None
    mask: Array
    cx: Array
    cg: Array
    end: object  # the row of x(T): -1, or on a padded mesh the real final node (an array)
    sp: tuple = eqx.field(static=True)
    n: int = eqx.field(static=True)
    m: int = eqx.field(static=True)
    ng: int = eqx.field(static=True)
    ne: int = eqx.field(static=True)
    nh: int = eqx.field(static=True)
    nb: int = eqx.field(static=True)
    free_time: bool = eqx.field(static=True)

    @property
    def values(self):
        return self.f, self.c, self.g

    # The rows of JF: cost (0), G (1 : 1 + n), path inequalities, path equalities.
    @property
    def JG(self):
        return self.JF[:, 1 : 1 + self.n]

    @property
    def Jg(self):
        return self.JF[:, 1 + self.n : 1 + self.n + self.ng]

    @property
    def Je(self):
        return self.JF[:, 1 + self.n + self.ng :]

    def _split_rows(self, c, g):
        M, n = self.JF.shape[0], self.n
        N, R, _ = self.cg.shape
        nd = N * R * n
        cd = c[:nd].reshape(N, R, n)
        ch = c[nd : nd + self.nh]
        ce = c[nd + self.nh :].reshape(M, self.ne)
        cpath = g[: M * self.ng].reshape(M, self.ng)
        cb = g[M * self.ng :]
        return cd, ch, ce, cpath, cb

    def vjp(self, cot):
        """$J^T w$ for the cotangent `cot` = (w_f, w_c, w_g) of (f, c, g): the gradient of
        $w_f f + w_c \\cdot c + w_g \\cdot g$ with respect to z."""
        wf, wc, wg = cot
        M, n = self.JF.shape[0], self.n
        sp = np.asarray(self.sp)
        wd, wh, we, wpath, wb = self._split_rows(wc, wg)
        # Defect cotangents pulled back to the points: through G (c^g) and through x~ (c^x).
        Gbar = jnp.zeros((M, n), self.JF.dtype).at[sp].add(jnp.einsum("krp,krn->kpn", self.cg, wd))
        wx = jnp.einsum(f"{cx_spec(self.cx)},krn->kpn", self.cx, wd)
        Xbar = jnp.zeros((M, n), self.JF.dtype).at[sp].add(wx)
        wF = jnp.concatenate([jnp.broadcast_to(wf, (M, 1)), Gbar, wpath, we], axis=1)
        gV = jnp.einsum("ma,mai->mi", wF, self.JF)  # (M, s + 1)
        gZ = gV[:, :-1].at[:, :n].add(jnp.where(self.mask, 0.0, Xbar))
        gT = jnp.sum(gV[:, -1])
        wB = jnp.concatenate([jnp.atleast_1d(wf), wh, wb])
        gB = wB @ self.JB
        gZ = gZ.at[0, :n].add(jnp.where(self.mask[0], 0.0, gB[:n]))
        gZ = gZ.at[self.end, :n].add(jnp.where(self.mask[self.end], 0.0, gB[n : 2 * n]))
        gT = gT + gB[2 * n]
        parts = [gZ[:, :n].ravel(), gZ[:, n:].ravel()]
        if self.free_time:
            parts.append(jnp.atleast_1d(gT))
        return jnp.concatenate(parts)

    def jvp(self, d):
        """$J d$: the directional derivatives (df, dc, dg) of (f, c, g) along `d`."""
        M, n, m = self.JF.shape[0], self.n, self.m
        dX = d[: M * n].reshape(M, n)
        dU = d[M * n : M * (n + m)].reshape(M, m)
        dT = d[M * (n + m)] if self.free_time else jnp.zeros((), d.dtype)
        dX = jnp.where(self.mask, 0.0, dX)
        dV = jnp.concatenate([dX, dU, jnp.broadcast_to(dT, (M, 1))], axis=1)
        dF = jnp.einsum("mai,mi->ma", self.JF, dV)
        dL, dG = dF[:, 0], dF[:, 1 : 1 + n]
        dpath, de = dF[:, 1 + n : 1 + n + self.ng], dF[:, 1 + n + self.ng :]
        sp = np.asarray(self.sp)
        dd = jnp.einsum(f"{cx_spec(self.cx)},kpn->krn", self.cx, dX[sp]) + jnp.einsum(
            "krp,kpn->krn", self.cg, dG[sp]
        )
        dB = self.JB @ jnp.concatenate([dX[0], dX[self.end], jnp.atleast_1d(dT)])
        df = jnp.sum(dL) + dB[0]
        dh, db = dB[1 : 1 + self.nh], dB[1 + self.nh :]
        return (
            df,
            jnp.concatenate([dd.ravel(), dh, de.ravel()]),
            jnp.concatenate([dpath.ravel(), db]),
        )


def lagrangian_weights(nlp, mult, ng: int, ne: int, nh: int):
    """The weights y_j of the point functions F_j (and y_B of F_B) in the Lagrangian
    $f + \\lambda^T c + \\nu^T g$: 1 for the cost, the defect multipliers pulled back to the
    points for G (`newton_system`'s $\\bar w$), and the path and boundary multipliers."""
    M, n = nlp.M, nlp.n
    cx, cg, sp = nlp.tr.defect_coefficients()
    N, R, _ = cg.shape
    nd = N * R * n
    lam, nu = mult.lam, mult.nu
    wbar = (
        jnp.zeros((M, n), lam.dtype)
        .at[sp]
        .add(jnp.einsum("krp,krn->kpn", cg, lam[:nd].reshape(N, R, n)))
    )
    yF = jnp.concatenate(
        [jnp.ones((M, 1), lam.dtype), wbar, nu[: M * ng].reshape(M, ng),
         lam[nd + nh :].reshape(M, ne)], axis=1,
    )  # fmt: skip
    yB = jnp.concatenate([jnp.ones((1,), lam.dtype), lam[nd : nd + nh], nu[M * ng :]])
    return yF, yB


def linearize(nlp, z, mult=None) -> Linearization:
    """The `Linearization` of the collocation NLP `nlp` at `z` (module docstring); with the
    multipliers `mult` (`KKTMultipliers`) also the stage blocks of the Lagrangian's Hessian
    (`H`, `HB`), from the same forward pass."""
    n, m, M = nlp.n, nlp.m, nlp.M
    s = n + m
    Z, Tt = nlp.split(z)
    tau, w, mask, fixed, pad = nlp._point_data(Z)
    end = nlp.tr.end_point()
    cx, cg, sp = nlp.tr.defect_coefficients()

    def F(v, tj, wj, mj, fj, pj):
        # The NLP's own (pad-masked) point functions, so `evaluate` and this agree.
        zeta, tt = v[:s], v[s]
        return jnp.concatenate(
            [
                jnp.atleast_1d(nlp.point_cost(zeta, tt, tj, wj, mj, fj, pj)),
                nlp.point_G(zeta, tt, tj, mj, fj, pj),
                nlp.point_path(zeta, tt, tj, mj, fj, pj),
                nlp.point_equality(zeta, tt, tj, mj, fj, pj),
            ]
        )

    def value_and_jacobian(fun, v, *args):
        # One forward-mode pass over the inputs; the value comes out of the same trace.
        basis = jnp.eye(v.shape[0], dtype=v.dtype)
        return jax.vmap(lambda t: jax.jvp(lambda v: fun(v, *args), (v,), (t,)), out_axes=(None, 1))(
            basis
        )

    def with_hessian(fun, v, y, *args):
        # The forward pass over (F, grad y.F) gives J^F and the Hessian of y.F together: the
        # tangents of F are the ones the reverse pass's forward sweep computes anyway.
        def both(v):
            val, pullback = jax.vjp(lambda v: fun(v, *args), v)
            return val, pullback(y)[0]

        (val, _), (jac, hess) = value_and_jacobian(both, v)
        return val, jac, hess

    ng, ne = nlp.num_path, nlp.num_path_equality
    Xt = jnp.where(mask, fixed, Z[:, :n])
    nh = jax.eval_shape(lambda: nlp.boundary_terms(Xt[0], Xt[end], Tt)[1]).shape[0]
    V = jnp.concatenate([Z, jnp.broadcast_to(Tt, (M, 1))], axis=1)

    def FB(v):
        x0t = jnp.where(mask[0], fixed[0], v[:n])
        xTt = jnp.where(mask[end], fixed[end], v[n : 2 * n])
        fB, h = nlp.boundary_terms(x0t, xTt, v[2 * n])
        return jnp.concatenate([jnp.atleast_1d(fB), h, nlp.boundary_inequality(x0t, xTt, v[2 * n])])

    vB = jnp.concatenate([Xt[0], Xt[end], jnp.atleast_1d(Tt)])
    if mult is None:
        Fv, JF = jax.vmap(value_and_jacobian, in_axes=(None, 0, 0, 0, 0, 0, 0))(
            F, V, tau, w, mask, fixed, pad
        )
        FBv, JB = value_and_jacobian(FB, vB)
        H = HB = None
    else:
        yF, yB = lagrangian_weights(nlp, mult, ng, ne, nh)
        Fv, JF, H = jax.vmap(with_hessian, in_axes=(None, 0, 0, 0, 0, 0, 0, 0))(
            F, V, yF, tau, w, mask, fixed, pad
        )
        FBv, JB, HB = with_hessian(FB, vB, yB)
    nb = FBv.shape[0] - 1 - nh
    L, G = Fv[:, 0], Fv[:, 1 : 1 + n]
    gpath, e = Fv[:, 1 + n : 1 + n + ng], Fv[:, 1 + n + ng :]

    d = jnp.einsum(f"{cx_spec(cx)},kpn->krn", cx, Xt[sp]) + jnp.einsum("krp,kpn->krn", cg, G[sp])
    f = FBv[0] + jnp.sum(L)
    c = jnp.concatenate([d.ravel(), FBv[1 : 1 + nh], e.ravel()])
    g = jnp.concatenate([gpath.ravel(), FBv[1 + nh :]])
    # Materialize the Jacobians once: without the barrier XLA fuses their (long, elementwise)
    # computation into each of the iteration's consumers and recomputes it there.
    JF, JB, H, HB = jax.lax.optimization_barrier((JF, JB, H, HB))
    return Linearization(
        f=f, c=c, g=g, JF=JF, JB=JB, H=H, HB=HB, mask=jnp.asarray(mask), cx=cx, cg=cg,
        end=end if nlp.tr.padded else -1,
        sp=tuple(map(tuple, sp.tolist())), n=n, m=m, ng=ng, ne=ne, nh=nh, nb=nb,
        free_time=nlp.free_time,
    )  # fmt: skip
