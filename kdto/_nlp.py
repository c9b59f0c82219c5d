r"""The collocation NLP in scaled variables, with its stage structure exposed.

Decision vector $z = (\tilde X, \tilde U, \tilde T)$ flattened, with $x = x_c + x_s\tilde x$,
$u = u_c + u_s\tilde u$, $T = T_s\tilde T$.  Fixed components of $x(0)$, $x(T)$ are eliminated:
they are overwritten on unpacking, so their entries of $z$ never matter.

Every defect row is linear in the scaled states and in $\tilde G_j = T f(t_j, x_j, u_j) / x_s$
(see `Transcription.defect_coefficients`), so the Hessian of the augmented Lagrangian is

$$\nabla^2\Phi = \sum_j \nabla^2_{(\zeta_j, \tilde T)}\psi_j + \mu\sum_k J_k^T J_k
+ \nabla^2\psi_B + \mu\,\mathrm{diag}(\text{active bounds}),$$

with per-point terms $\psi_j = w_j T L_j / f_s + \bar w_j^T\tilde G_j + \mathrm{PHR}(g_j)$
($\bar w$ the defect multipliers $\lambda + \mu c$ pulled back to the points), per-segment defect
Jacobians $J_k$, and the boundary term $\psi_B$ (terminal cost and boundary constraints).  In
stage order ($\zeta_j = (\tilde x_j, \tilde u_j)$) it is block-banded with a dense row and column
for $\tilde T$; `newton_system` assembles it for `kdto.solvers.newton`.  (The cross block between
$x(0)$ and $x(T)$ that a boundary term may create is left out of that matrix: an approximation
that only matters when both ends are free and coupled.)

Scaling (automatic, from the bounds): each state or control component with two finite bounds
is mapped affinely onto [-1, 1]; one with an infinite bound is divided by its typical size (the
largest of its boundary values, guess and finite bound; 1 if all are zero).  The final time is
divided by its guess, defects by their state's scale, and the objective by
max(1, |gradient at the guess|_inf / 100) in the scaled variables (IPOPT's gradient-based
scaling).  Forces of 30 N, positions of 0.1 m and times of 5 s all become
O(1) numbers.  The
scaling is computed at the starting point (`_scaling`) and held fixed under differentiation.

A padded transcription (`Transcription.padded`: zero-width segments after the real mesh, so
that one compiled solver serves several mesh sizes) gives every point a pad flag $\pi_j$.
Padded points are made inert, so that the real variables' KKT conditions, and their optimum,
are exactly those of the unpadded NLP:

- their states are eliminated like fixed boundary values (`fixed_mask`: never read, held by
  the solvers), and the defect rows of padded segments vanish identically (zero coefficients,
  `Transcription.defect_coefficients`): zero rows, zero multipliers, nothing in the KKT matrix;
- the per-point functions take $\pi_j$ and return there $\tilde G_j = 0$, path inequality
  values $-1$ (strictly satisfied; their slack stays at 1, where its log barrier is 0), path
  equality values $0$, and as running cost $\tfrac12|\tilde u_j|^2$: a decoupled
  regularization of the padded controls (which start at 0 and stay there) that keeps the
  KKT matrix nonsingular;
- padded points have no bounds, and the boundary terms read the real final node
  (`Transcription.end_point`), where fixed components of $x(T)$ are eliminated.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from kdto._transcription import Transcription, cx_spec
from kdto.ocp import OCP, ResolvedOCP
from kdto.solvers.base import AbstractNLP, KKTMultipliers
from kdto.solvers.base import bound_gaps as _bound_gaps
from kdto.solvers.base import clip as _clip
from kdto.solvers.base import phr_inequality as _phr_inequality
from kdto.solvers.linear import AbstractLinearSolver, BlockCholesky
from kdto.solvers.riccati import KKTBlocks, tail_segments

_DEFAULT_LINEAR = BlockCholesky()


class Scaling(eqx.Module):
    x_center: jax.Array
    x_scale: jax.Array
    u_center: jax.Array
    u_scale: jax.Array
    T_scale: jax.Array
    f_scale: jax.Array


class CollocationNLP(AbstractNLP):
    ocp: OCP
    tr: Transcription
    r: ResolvedOCP
    s: Scaling
    p: object
    lower: jax.Array
    upper: jax.Array
    linear_solver: AbstractLinearSolver = eqx.field(static=True, default=BlockCholesky())

    # -- sizes and layout --------------------------------------------------------------------
    @property
    def n(self):
        return self.ocp.num_states

    @property
    def m(self):
        return self.ocp.num_controls

    @property
    def M(self):
        return self.tr.num_points

    @property
    def free_time(self):
        return not self.ocp.fixed_time

    def continuation_mask(self):
        """The entries that time continuation holds: the final time."""
        mask = np.zeros(self.M * (self.n + self.m) + (1 if self.free_time else 0), bool)
        if self.free_time:
            mask[-1] = True
        return jnp.asarray(mask)

    def fixed_mask(self):
        """The eliminated state entries (M, n): fixed components of x(0) in row 0 and of x(T)
        in the real final node's row (numpy, static; on a padded mesh an array)."""
        if self.tr.padded:
            # Padded points' states are eliminated too (module docstring).
            end = (jnp.arange(self.M) == self.tr.end_point())[:, None]
            mask = (end & jnp.asarray(self.ocp.xT_fixed)[None]) | self.tr.point_pad()[:, None]
            return mask.at[0].set(mask[0] | jnp.asarray(self.ocp.x0_fixed))
        mask = np.zeros((self.M, self.n), bool)
        mask[0] = self.ocp.x0_fixed
        mask[-1] |= np.asarray(self.ocp.xT_fixed)
        return mask

    def fixed_values(self):
        """Scaled values of the fixed boundary components (row 0 and the real final node's
        row), zero elsewhere."""
        v = jnp.zeros((self.M, self.n), self.s.x_scale.dtype)
        x0 = jnp.where(
            jnp.asarray(self.ocp.x0_fixed), (self.r.x0 - self.s.x_center) / self.s.x_scale, 0.0
        )
        xT = jnp.where(
            jnp.asarray(self.ocp.xT_fixed), (self.r.xT - self.s.x_center) / self.s.x_scale, 0.0
        )
        v = v.at[0].set(x0)
        end = self.tr.end_point()
        return v.at[end].set(jnp.where(jnp.asarray(self.ocp.xT_fixed), xT, v[end]))

    def pack(self, X, U, T):
        s = self.s
        parts = [((X - s.x_center) / s.x_scale).ravel(), ((U - s.u_center) / s.u_scale).ravel()]
        if self.free_time:
            parts.append(jnp.atleast_1d(T / s.T_scale))
        return jnp.concatenate(parts)

    def split(self, z):
        """z -> stage matrix Z (M, n+m) of raw scaled entries, and scaled time."""
        M, n, m = self.M, self.n, self.m
        Xt = z[: M * n].reshape(M, n)
        Ut = z[M * n : M * (n + m)].reshape(M, m)
        Tt = z[M * (n + m)] if self.free_time else jnp.ones((), z.dtype)
        return jnp.concatenate([Xt, Ut], axis=1), Tt

    def join(self, Z, Tt):
        n = self.n
        parts = [Z[:, :n].ravel(), Z[:, n:].ravel()]
        if self.free_time:
            parts.append(jnp.atleast_1d(Tt))
        return jnp.concatenate(parts)

    def time(self, Tt):
        return self.s.T_scale * Tt if self.free_time else self.r.T_min

    def _point(self, zeta, Tt, mask, fixed, pad=None):
        n = self.n
        if pad is not None:
            # A padded point calls the user's functions at the real final node's (constant)
            # values, where they are finite: their masked-out outputs (and derivatives, 0 times
            # a finite number) cannot bring NaN in.
            flag, safe = pad
            zeta = jnp.where(flag, safe, zeta)
            mask = mask & ~flag
        xt = jnp.where(mask, fixed, zeta[:n])
        x = self.s.x_center + self.s.x_scale * xt
        u = self.s.u_center + self.s.u_scale * zeta[n:]
        return xt, x, u, self.time(Tt)

    def unpack(self, z):
        Z, Tt = self.split(z)
        mask, fixed = jnp.asarray(self.fixed_mask()), self.fixed_values()
        Xt = jnp.where(mask, fixed, Z[:, : self.n])
        X = self.s.x_center + self.s.x_scale * Xt
        U = self.s.u_center + self.s.u_scale * Z[:, self.n :]
        return X, U, self.time(Tt)

    # -- per-point functions -------------------------------------------------------------------
    # `pad`: the point's pad flag (module docstring), `None` on an unpadded transcription.  The
    # `where`s select constants at padded points, so their derivatives there are zero too.
    def point_G(self, zeta, Tt, tau, mask, fixed, pad=None):
        r"""$\tilde G_j = T f(T\tau_j, x_j, u_j) / x_s$ ($0$ at a padded point)."""
        _, x, u, T = self._point(zeta, Tt, mask, fixed, pad)
        G = T * self.ocp.dynamics(T * tau, x, u, self.p) / self.s.x_scale
        return G if pad is None else jnp.where(pad[0], 0.0, G)

    def point_cost(self, zeta, Tt, tau, weight, mask, fixed, pad=None):
        r"""$w_j T L_j / f_s$; at a padded point $\tfrac12|\tilde u_j|^2$."""
        if self.ocp.running_cost is None:
            cost = jnp.zeros((), zeta.dtype)
        else:
            _, x, u, T = self._point(zeta, Tt, mask, fixed, pad)
            cost = weight * T * self.ocp.running_cost(T * tau, x, u, self.p) / self.s.f_scale
        if pad is None:
            return cost
        return jnp.where(pad[0], 0.5 * jnp.sum(zeta[self.n :] ** 2), cost)

    def point_path(self, zeta, Tt, tau, mask, fixed, pad=None):
        """Path inequality values ($-1$, strictly satisfied, at a padded point)."""
        if self.ocp.path_constraints is None:
            return jnp.zeros((0,), zeta.dtype)
        _, x, u, T = self._point(zeta, Tt, mask, fixed, pad)
        g = jnp.atleast_1d(self.ocp.path_constraints(T * tau, x, u, self.p))
        return g if pad is None else jnp.where(pad[0], -1.0, g)

    def point_equality(self, zeta, Tt, tau, mask, fixed, pad=None):
        """Path equality values ($0$ at a padded point)."""
        if self.ocp.path_equalities is None:
            return jnp.zeros((0,), zeta.dtype)
        _, x, u, T = self._point(zeta, Tt, mask, fixed, pad)
        e = jnp.atleast_1d(self.ocp.path_equalities(T * tau, x, u, self.p))
        return e if pad is None else jnp.where(pad[0], 0.0, e)

    def boundary_terms(self, x0t, xTt, Tt):
        """(terminal cost / f_scale, boundary constraints h) from scaled boundary states."""
        T = self.time(Tt)
        x0 = self.s.x_center + self.s.x_scale * x0t
        xT = self.s.x_center + self.s.x_scale * xTt
        f = (
            self.ocp.terminal_cost(T, x0, xT, self.p) / self.s.f_scale
            if self.ocp.terminal_cost is not None
            else jnp.zeros((), x0.dtype)
        )
        h = (
            jnp.atleast_1d(self.ocp.boundary_constraints(T, x0, xT, self.p))
            if self.ocp.boundary_constraints is not None
            else jnp.zeros((0,), x0.dtype)
        )
        return f, h

    def boundary_inequality(self, x0t, xTt, Tt):
        """The boundary inequality values b (<= 0) from scaled boundary states."""
        if self.ocp.boundary_inequalities is None:
            return jnp.zeros((0,), x0t.dtype)
        T = self.time(Tt)
        x0 = self.s.x_center + self.s.x_scale * x0t
        xT = self.s.x_center + self.s.x_scale * xTt
        return jnp.atleast_1d(self.ocp.boundary_inequalities(T, x0, xT, self.p))

    def _point_data(self, Z):
        """Per-point (tau, quadrature weight, fixed mask, fixed values, pad), for the stage
        matrix `Z`; `pad` is `None` unpadded, else (flag (M,), the real final node's values
        (M, n + m), held constant): what the per-point functions evaluate a padded point at."""
        mask, fixed = jnp.asarray(self.fixed_mask()), self.fixed_values()
        flag = self.tr.point_pad()
        if flag is None:
            pad = None
        else:
            end = self.tr.end_point()
            last = jnp.concatenate(
                [jnp.where(mask[end], fixed[end], Z[end, : self.n]), Z[end, self.n :]]
            )
            pad = (flag, jnp.broadcast_to(jax.lax.stop_gradient(last), Z.shape))
        return self.tr.point_tau(), self.tr.quadrature_weights(), mask, fixed, pad

    def _defects(self, Xt, G):
        """Scaled defect rows (N, R, n) from scaled states and G (both (M, n))."""
        cx, cg, sp = self.tr.defect_coefficients()
        dx = jnp.einsum(f"{cx_spec(cx)},kpn->krn", cx, Xt[sp])
        return dx + jnp.einsum("krp,kpn->krn", cg, G[sp])

    # -- the flat evaluation ---------------------------------------------------------------------
    def evaluate(self, z):
        """(f / f_scale, c, g): scaled objective, equality rows (defects, then the boundary
        constraints h, then the path equalities e point by point), inequality rows (the path
        constraints point by point, then the boundary inequalities b)."""
        Z, Tt = self.split(z)
        tau, w, mask, fixed, pad = self._point_data(Z)
        Xt = jnp.where(mask, fixed, Z[:, : self.n])
        per = (0, None, 0, 0, 0, 0)
        G = jax.vmap(self.point_G, in_axes=per)(Z, Tt, tau, mask, fixed, pad)
        L = jax.vmap(self.point_cost, in_axes=(*per, 0))(Z, Tt, tau, w, mask, fixed, pad)
        g = jax.vmap(self.point_path, in_axes=per)(Z, Tt, tau, mask, fixed, pad)
        e = jax.vmap(self.point_equality, in_axes=per)(Z, Tt, tau, mask, fixed, pad)
        xT = Xt[self.tr.end_point()]
        fB, h = self.boundary_terms(Xt[0], xT, Tt)
        b = self.boundary_inequality(Xt[0], xT, Tt)
        d = self._defects(Xt, G)
        return (
            fB + jnp.sum(L),
            jnp.concatenate([d.ravel(), h, e.ravel()]),
            jnp.concatenate([g.ravel(), b]),
        )

    def linearize(self, z, mult=None):
        """Values and per-point Jacobians at `z`, with `vjp` / `jvp` products, and with the
        multipliers `mult` the Lagrangian's stage Hessian blocks (`kdto._linearize`): one pass
        through the user's functions for all of an iteration's derivatives."""
        from kdto._linearize import linearize

        return linearize(self, z, mult)

    @property
    def num_defect_rows(self):
        return self.tr.num_defects * self.n

    def _point_rows(self, fun):
        """Output size of a per-point function (by its shape at the first point)."""
        z = jnp.zeros(self.n + self.m, self.s.x_scale.dtype)
        t, b = jnp.zeros((), z.dtype), jnp.zeros(self.n, bool)
        return jax.eval_shape(fun, z, t, t, b, z[: self.n]).shape[0]

    @property
    def num_path(self):
        """Path inequality rows per point."""
        return self._point_rows(self.point_path)

    @property
    def num_path_equality(self):
        """Path equality rows per point."""
        return self._point_rows(self.point_equality)

    # -- the Newton system -----------------------------------------------------------------------
    def newton_system(
        self,
        z,
        mult: KKTMultipliers,
        mu,
        bound_terms: bool = True,
        path_linear: bool = False,
        gauss_newton: bool = False,
        path_sigma=None,
        lin=None,
        exact_defects: bool = False,
    ) -> NewtonSystem | KKTBlocks:
        """The stage-structured Hessian of the merit at `z` (with `path_linear` and `mu = 0`: of
        the Lagrangian, the path constraints entering as `nu . g`).  With `gauss_newton` the
        constraint curvature is weighted by the multipliers alone and the penalty enters only as
        $\\mu J^T J$: the condensed primal-dual KKT matrix $\\nabla^2 L + \\mu J^T J$ of
        `kdto.solvers.interior_point`.  `path_sigma` (M * ng + nb,) adds
        $G_j^T \\mathrm{diag}(\\sigma_j) G_j$ per point, $G_j$ the path-constraint Jacobian: the
        interior point's eliminated slacks (`kdto.solvers.interior_point`); its last nb entries,
        of the boundary inequalities, add $B^T \\mathrm{diag}(\\sigma_b) B$ to the boundary
        block.  `lin`, this NLP's `linearize(z[, mult])` at the same `z` (inside the box),
        supplies the constraint Jacobians, and with `gauss_newton` and `path_linear` its
        Lagrangian Hessian, instead of new passes through the user's functions.  With
        `exact_defects` the defect rows are not condensed: the result is the augmented system
        `KKTBlocks` of `kdto.solvers.riccati` (point blocks, the defect Jacobian, the time
        border), the other equality rows condensed as before."""
        n, m, M = self.n, self.m, self.M
        s = n + m
        zc = _clip(z, self.lower, self.upper)
        Z, Tt = self.split(zc)
        tau, w, mask, fixed, pad = self._point_data(Z)
        end = self.tr.end_point()
        cx, cg, sp = self.tr.defect_coefficients()
        N, R, P = cg.shape
        nd = self.num_defect_rows

        Xt = jnp.where(mask, fixed, Z[:, :n])
        G = jax.vmap(self.point_G, in_axes=(0, None, 0, 0, 0, 0))(Z, Tt, tau, mask, fixed, pad)
        d = self._defects(Xt, G)
        ybar = mult.lam[:nd].reshape(N, R, n) + (0.0 if gauss_newton else mu * d)
        # Pull the defect multipliers back to the points: wbar_j = sum cg[k,r,p] ybar[k,r].
        contrib = jnp.einsum("krp,krn->kpn", cg, ybar)
        wbar = jnp.zeros((M, n), z.dtype).at[sp].add(contrib)
        ng = self.num_path
        nu_path = mult.nu[: M * ng].reshape(M, ng) if ng else jnp.zeros((M, 0), z.dtype)
        # Boundary inequalities: the last rows of g (`evaluate`), with their multipliers.
        nu_b = mult.nu[M * ng :]
        sigma_b = path_sigma[M * ng :] if path_sigma is not None else None
        # Path equalities: their multipliers are the last rows of lam (`evaluate`).
        ne = self.num_path_equality
        nh = mult.lam.size - nd - M * ne
        lam_e = mult.lam[nd + nh :].reshape(M, ne) if ne else jnp.zeros((M, 0), z.dtype)

        def psi(v, tj, wj, mj, fj, wbj, nuj, lej, pj):
            zeta, tt = v[:s], v[s]
            out = self.point_cost(zeta, tt, tj, wj, mj, fj, pj) + jnp.dot(
                wbj, self.point_G(zeta, tt, tj, mj, fj, pj)
            )
            if ng:
                gj = self.point_path(zeta, tt, tj, mj, fj, pj)
                out = out + (jnp.dot(nuj, gj) if path_linear else _phr_inequality(nuj, gj, mu))
            if ne:
                ej = self.point_equality(zeta, tt, tj, mj, fj, pj)
                out = out + jnp.dot(lej, ej) + (0.0 if gauss_newton else 0.5 * mu * ej @ ej)
            return out

        V = jnp.concatenate([Z, jnp.broadcast_to(Tt, (M, 1))], axis=1)

        def point_jacobian(fun):
            jac = jax.jacfwd(lambda v, tj, mj, fj, pj: fun(v[:s], v[s], tj, mj, fj, pj))
            return jax.vmap(jac)(V, tau, mask, fixed, pad)

        # The linearization's Hessian is the Lagrangian's, the one asked for with the
        # multipliers alone weighting the curvature and the path constraints linear.
        lin_hessian = lin is not None and lin.H is not None and gauss_newton and path_linear
        if lin_hessian:
            Hp = lin.H
        else:
            Hp = jax.vmap(jax.hessian(psi))(V, tau, w, mask, fixed, wbar, nu_path, lam_e, pad)
        if ne and gauss_newton:
            # The penalty's Gauss-Newton term mu E_j^T E_j, point by point (block-diagonal).
            Je = lin.Je if lin is not None else point_jacobian(self.point_equality)  # (M, ne, s+1)
            Hp = Hp + mu * jnp.einsum("mai,maj->mij", Je, Je)
        if ng and path_sigma is not None:
            Jp = lin.Jg if lin is not None else point_jacobian(self.point_path)  # (M, ng, s+1)
            Hp = Hp + jnp.einsum("mai,ma,maj->mij", Jp, path_sigma[: M * ng].reshape(M, ng), Jp)
        JG = lin.JG if lin is not None else point_jacobian(self.point_G)  # (M, n, s+1)

        # Segment Jacobians: rows (R, n), columns (P, s) + T.
        Ex = jnp.concatenate(
            [jax.vmap(jnp.diag)(1.0 - mask.astype(z.dtype)), jnp.zeros((M, n, m), z.dtype)], axis=2
        )
        JGs = JG[sp]  # (N, P, n, s+1)
        Exs = Ex[sp]  # (N, P, n, s)
        Jz = (
            jnp.broadcast_to(cx, cg.shape)[:, :, :, None, None] * Exs[:, None]
            + cg[:, :, :, None, None] * JGs[:, None, :, :, :s]
        )
        JT = jnp.einsum("krp,kpn->krn", cg, JGs[..., s])  # (N, R, n)
        Jz = Jz.transpose(0, 1, 3, 2, 4).reshape(N, R * n, P * s)
        J = jnp.concatenate([Jz, JT.reshape(N, R * n, 1)], axis=2)
        Pd = Hp[:, :s, :s]
        Cd = Hp[:, :s, s]
        Dd = jnp.sum(Hp[:, s, s])
        Q = jnp.zeros((M - 1, s, s), z.dtype)
        R2 = jnp.zeros((max(M - 2, 0), s, s), z.dtype)
        # The defects' condensed term mu J^T J (none with `exact_defects`: they keep their
        # multipliers, and the matrix stays block-diagonal over the points).
        if not exact_defects:
            S = mu * jnp.einsum("kai,kaj->kij", J, J)  # (N, P*s+1, P*s+1)
            blk = lambda a, b: S[:, a * s : (a + 1) * s, b * s : (b + 1) * s]
            if P == 2:
                Pd = Pd.at[:-1].add(blk(0, 0)).at[1:].add(blk(1, 1))
                Q = Q + blk(1, 0)
            else:
                Pd = Pd.at[0:-1:2].add(blk(0, 0)).at[1::2].add(blk(1, 1)).at[2::2].add(blk(2, 2))
                Q = Q.at[0::2].add(blk(1, 0)).at[1::2].add(blk(2, 1))
                R2 = R2.at[0::2].add(blk(2, 0))
            Cd = Cd.at[sp].add(S[:, : P * s, P * s].reshape(N, P, s))
            Dd = Dd + jnp.sum(S[:, P * s, P * s])

        if (
            self.ocp.terminal_cost is not None
            or self.ocp.boundary_constraints is not None
            or self.ocp.boundary_inequalities is not None
        ):
            lam_h = mult.lam[nd : nd + nh]

            def fixB(v):
                x0t, xTt, tt = v[:n], v[n : 2 * n], v[2 * n]
                x0t = jnp.where(mask[0], fixed[0], x0t)
                xTt = jnp.where(mask[end], fixed[end], xTt)
                return x0t, xTt, tt

            def hB(v):
                return self.boundary_terms(*fixB(v))[1]

            def bB(v):
                return self.boundary_inequality(*fixB(v))

            def psiB(v):
                f, h = self.boundary_terms(*fixB(v))
                out = f + jnp.dot(lam_h, h) + (0.0 if gauss_newton else 0.5 * mu * jnp.dot(h, h))
                if nu_b.size:
                    b = bB(v)
                    out = out + (jnp.dot(nu_b, b) if path_linear else _phr_inequality(nu_b, b, mu))
                return out

            vB = jnp.concatenate([Xt[0], Xt[end], jnp.atleast_1d(Tt)])
            HB = lin.HB if lin_hessian else jax.hessian(psiB)(vB)
            if gauss_newton and lam_h.size:
                Jh = lin.JB[1 : 1 + nh] if lin is not None else jax.jacfwd(hB)(vB)
                HB = HB + mu * Jh.T @ Jh
            if nu_b.size and sigma_b is not None:
                # The interior point's eliminated slacks of b, as for the path constraints.
                Jb = lin.JB[1 + nh :] if lin is not None else jax.jacfwd(bB)(vB)
                HB = HB + jnp.einsum("ai,a,aj->ij", Jb, sigma_b, Jb)
            Pd = Pd.at[0, :n, :n].add(HB[:n, :n]).at[end, :n, :n].add(HB[n : 2 * n, n : 2 * n])
            Cd = Cd.at[0, :n].add(HB[:n, 2 * n]).at[end, :n].add(HB[n : 2 * n, 2 * n])
            Dd = Dd + HB[2 * n, 2 * n]

        if bound_terms:
            lo, hi = _bound_gaps(self, z)
            act = mu * (
                (mult.nu_lo + mu * lo > 0).astype(z.dtype)
                + (mult.nu_hi + mu * hi > 0).astype(z.dtype)
            )
        else:
            act = jnp.zeros_like(z)
        actZ, actT = self.split(act)
        diag = actZ + jnp.concatenate([mask.astype(z.dtype), jnp.zeros((M, m), z.dtype)], axis=1)
        Pd = Pd + jax.vmap(jnp.diag)(diag)
        Dd = Dd + (actT if self.free_time else 0.0)
        if exact_defects:
            fixed_end = int(np.sum(np.asarray(self.ocp.xT_fixed)))
            tail = tail_segments(N, P, m, fixed_end)
            if self.tr.padded and tail > 1:
                raise ValueError(
                    f"Riccati() on a padded mesh (pad_to, or solve_refined's buckets) needs "
                    f"each segment's defect rows to be of full rank alone, but the {fixed_end} "
                    f"fixed components of x(T) with {m} controls per point need the last "
                    f"{tail} segments in one block; solve unpadded, or use the default "
                    f"linear solver"
                )
            return KKTBlocks(
                P=Pd, C=Cd, D=Dd, J=J, pad=self.tr.segment_pad(),
                sp=tuple(map(tuple, np.asarray(sp).tolist())), tail=tail,
                free_time=self.free_time,
            )  # fmt: skip
        return NewtonSystem(
            P=Pd,
            Q=Q,
            R2=R2,
            C=Cd,
            D=Dd,
            hermite=(P == 3),
            free_time=self.free_time,
            # `Riccati()` factors only the augmented step; condensed systems (the interior
            # point's least-squares multipliers) take the block Cholesky.
            linear_solver=(
                self.linear_solver
                if isinstance(self.linear_solver, AbstractLinearSolver)
                else BlockCholesky()
            ),
        )


class NewtonSystem(eqx.Module):
    """The stage-ordered Hessian: point blocks P (M, s, s), first and second sub-diagonal blocks
    Q (M-1, s, s), R2 (M-2, s, s), and the border for T: C (M, s), D ()."""

    P: jax.Array
    Q: jax.Array
    R2: jax.Array
    C: jax.Array
    D: jax.Array
    hermite: bool = eqx.field(static=True)
    free_time: bool = eqx.field(static=True)
    linear_solver: AbstractLinearSolver = eqx.field(static=True, default=BlockCholesky())

    def restricted(self, active_Z, active_T, diag_Z, diag_T):
        """The system with the `active` variables removed: their rows and columns zeroed and
        their diagonal set to `diag` (projected Newton, Bertsekas 1982)."""
        kz = 1.0 - active_Z.astype(self.P.dtype)
        kt = 1.0 - jnp.asarray(active_T, self.P.dtype)
        P = self.P * kz[:, :, None] * kz[:, None, :] + jax.vmap(jnp.diag)(active_Z * diag_Z)
        Q = self.Q * kz[1:, :, None] * kz[:-1, None, :]
        R2 = self.R2 * kz[2:, :, None] * kz[:-2, None, :]
        C = self.C * kz * kt
        D = self.D * kt + (1.0 - kt) * diag_T
        return eqx.tree_at(lambda a: (a.P, a.Q, a.R2, a.C, a.D), self, (P, Q, R2, C, D))

    def superblocks(self, delta):
        P, Q, R2, C = self.P, self.Q, self.R2, self.C
        M, s, _ = P.shape
        eye = jnp.eye(s, dtype=P.dtype)
        P = P + delta * eye
        if not self.hermite:
            return P, Q, C
        # Pad to an even number of points with an identity block, then pair them up.
        P = jnp.concatenate([P, eye[None]], 0)
        Q = jnp.concatenate([Q, jnp.zeros((1, s, s), P.dtype)], 0)
        R2 = jnp.concatenate([R2, jnp.zeros((2, s, s), P.dtype)], 0)
        C = jnp.concatenate([C, jnp.zeros((1, s), P.dtype)], 0)
        K = (M + 1) // 2
        Pe, Po = P[0::2], P[1::2]
        Qe = Q[0::2]  # H[2k+1, 2k]
        Qo = Q[1::2]  # H[2k+2, 2k+1]
        Re = R2[0::2]  # H[2k+2, 2k]
        D = jnp.concatenate(
            [jnp.concatenate([Pe, jnp.swapaxes(Qe, 1, 2)], 2), jnp.concatenate([Qe, Po], 2)], 1
        )
        z = jnp.zeros((K - 1, s, s), P.dtype)
        E = jnp.concatenate(
            [jnp.concatenate([Re[: K - 1], Qo[: K - 1]], 2), jnp.concatenate([z, z], 2)], 1
        )
        return D, E, C.reshape(K, 2 * s)

    def factor(self, delta) -> Factor:
        """Factor H + delta I (block-banded Cholesky, then the Schur complement of the final
        time); NaN in the factor means the matrix is not positive definite."""
        Dblk, Eblk, Cblk = self.superblocks(delta)
        blocks = self.linear_solver.init(Dblk, Eblk)
        if self.free_time:
            Y = self.linear_solver.compute(blocks, Cblk)
            schur = self.D + delta - jnp.sum(Cblk * Y)
        else:
            Y, schur = jnp.zeros_like(Cblk), jnp.ones((), Cblk.dtype)
        return Factor(
            blocks=blocks, C=Cblk, Y=Y, schur=schur, free_time=self.free_time,
            linear_solver=self.linear_solver,
        )  # fmt: skip

    def solve(self, rZ, rT, delta, frozen=False):
        """Solve (H + delta I) x = r; rZ (M, s) stage-ordered, rT scalar; with `frozen` the
        final time is held (its row and column dropped).  Returns (xZ, xT)."""
        return self.factor(delta).solve(rZ, rT, frozen)

    def dense(self):
        """The dense Hessian in stage order with T last (tests only)."""
        M, s, _ = self.P.shape
        H = jnp.zeros((M * s + 1, M * s + 1), self.P.dtype)
        for j in range(M):
            H = H.at[j * s : (j + 1) * s, j * s : (j + 1) * s].set(self.P[j])
        for j in range(M - 1):
            H = H.at[(j + 1) * s : (j + 2) * s, j * s : (j + 1) * s].set(self.Q[j])
            H = H.at[j * s : (j + 1) * s, (j + 1) * s : (j + 2) * s].set(self.Q[j].T)
        for j in range(M - 2):
            H = H.at[(j + 2) * s : (j + 3) * s, j * s : (j + 1) * s].set(self.R2[j])
            H = H.at[j * s : (j + 1) * s, (j + 2) * s : (j + 3) * s].set(self.R2[j].T)
        H = H.at[: M * s, M * s].set(self.C.ravel()).at[M * s, : M * s].set(self.C.ravel())
        return H.at[M * s, M * s].set(self.D)


class Factor(eqx.Module):
    """A factored `NewtonSystem` (see `NewtonSystem.factor`), reusable for several right-hand
    sides."""

    blocks: object  # the linear solver's factor of the banded part
    C: jax.Array
    Y: jax.Array
    schur: jax.Array
    free_time: bool = eqx.field(static=True)
    linear_solver: AbstractLinearSolver = eqx.field(static=True, default=BlockCholesky())

    def solve(self, rZ, rT, frozen=False):
        M, s = rZ.shape
        K, b = self.C.shape
        rpad = jnp.concatenate([rZ, jnp.zeros((K * b // s - M, s), rZ.dtype)], 0).reshape(K, b)
        y = self.linear_solver.compute(self.blocks, rpad)
        if self.free_time:
            xT = jnp.where(frozen, 0.0, (rT - jnp.sum(self.C * y)) / self.schur)
            x = y - self.Y * xT
        else:
            x, xT = y, jnp.zeros((), rZ.dtype)
        return x.reshape(-1, s)[:M], xT


# -- building the NLP of an OCP: scaling, bounds ------------------------------------------


def _component_scales(lo, hi, typical, override):
    """Center and scale of each component: two finite bounds map onto [-1, 1] unless the
    component's typical size (boundary values, guess) is far smaller than the box, in which case
    that size is the scale (a box of +-1000 around values of order 1 must not make a scaled
    tolerance of 1e-8 mean 1e-5); otherwise the typical size, or 1."""
    finite = jnp.isfinite(lo) & jnp.isfinite(hi) & (hi > lo)
    lo_s, hi_s = jnp.where(finite, lo, 0.0), jnp.where(finite, hi, 0.0)
    half = 0.5 * (hi_s - lo_s)
    # A magnitude far below the vector's largest one carries no scale information (a zero rate
    # in the guess, say): fall back to 1.
    tiny = typical <= 1e-6 * jnp.maximum(
        1.0, jnp.max(jnp.where(jnp.isfinite(typical), typical, 0.0))
    )
    typ = jnp.where(tiny, 1.0, typical)
    informative = ~tiny & (typ < 1e-2 * half)
    center = jnp.where(finite & ~informative, 0.5 * (lo_s + hi_s), 0.0)
    scale = jnp.where(finite, jnp.where(informative, typ, half), typ)
    if override is not None:
        scale = jnp.broadcast_to(jnp.asarray(override, lo.dtype), lo.shape)
        center = jnp.zeros_like(lo)
    return center, scale


def _finite_abs(a):
    return jnp.where(jnp.isfinite(a), jnp.abs(a), 0.0)


def _unpadded(tr: Transcription, values, fill):
    """`values` (M, ...) with `fill` at a padded transcription's padded points."""
    pad = tr.point_pad()
    if pad is None:
        return values
    return jnp.where(pad.reshape(pad.shape + (1,) * (values.ndim - 1)), fill, values)


def _evaluate_points(ocp: OCP, tr: Transcription, X, U, T, p):
    """Unscaled point values (t, dynamics F, cost, path g, boundary h, path equalities e); on a
    padded transcription padded points give F = 0, g = -1, e = 0 (the NLP's neutral values)
    and the boundary terms read the real final node."""
    t = T * tr.point_tau()
    end = tr.end_point()
    xT = X[end]
    if tr.padded:
        # Padded points are evaluated at the real final node (finite values, masked below).
        pad = tr.point_pad()[:, None]
        X, U = jnp.where(pad, X[end], X), jnp.where(pad, U[end], U)
    F = jax.vmap(lambda ti, xi, ui: ocp.dynamics(ti, xi, ui, p))(t, X, U)
    F = _unpadded(tr, F, 0.0)
    if ocp.running_cost is not None:
        L = jax.vmap(lambda ti, xi, ui: ocp.running_cost(ti, xi, ui, p))(t, X, U)
        # Padded weights are zero; the `where` also keeps a non-finite value there out.
        running = T * jnp.dot(tr.quadrature_weights(), _unpadded(tr, L, 0.0))
    else:
        running = jnp.zeros((), X.dtype)
    terminal = ocp.terminal_cost(T, X[0], xT, p) if ocp.terminal_cost is not None else 0.0
    if ocp.path_constraints is not None:
        g = jax.vmap(lambda ti, xi, ui: jnp.atleast_1d(ocp.path_constraints(ti, xi, ui, p)))(
            t, X, U
        )
        g = _unpadded(tr, g, -1.0)
    else:
        g = jnp.zeros((tr.num_points, 0), X.dtype)
    if ocp.path_equalities is not None:
        e = jax.vmap(lambda ti, xi, ui: jnp.atleast_1d(ocp.path_equalities(ti, xi, ui, p)))(t, X, U)
        e = _unpadded(tr, e, 0.0)
    else:
        e = jnp.zeros((tr.num_points, 0), X.dtype)
    if ocp.boundary_constraints is not None:
        h = jnp.atleast_1d(ocp.boundary_constraints(T, X[0], xT, p))
    else:
        h = jnp.zeros((0,), X.dtype)
    return t, F, terminal + running, g, h, e


def _boundary_inequality_values(ocp: OCP, X, T, p, end=-1):
    """b(T, x(0), x(T), p), or an empty array (`end`: the row of x(T) in X)."""
    if ocp.boundary_inequalities is None:
        return jnp.zeros((0,), X.dtype)
    return jnp.atleast_1d(ocp.boundary_inequalities(T, X[0], X[end], p))


def _scaling(ocp: OCP, r, tr: Transcription, X0, U0, T0, p, setup) -> Scaling:
    """The NLP's `Scaling` at the starting point (`setup.state_scale` / `control_scale`
    override the automatic scales)."""
    typical_x = jnp.maximum(
        jnp.maximum(_finite_abs(r.x0), _finite_abs(r.xT)), jnp.max(jnp.abs(X0), axis=0)
    )
    typical_x = jnp.maximum(
        typical_x, jnp.maximum(_finite_abs(r.state_lo), _finite_abs(r.state_hi))
    )
    xc, xs = _component_scales(r.state_lo, r.state_hi, typical_x, setup.state_scale)
    uc, us = _component_scales(
        r.control_lo, r.control_hi, jnp.max(jnp.abs(U0), axis=0), setup.control_scale
    )
    Ts = jnp.where(T0 > 0, T0, 1.0)

    # The objective: IPOPT's gradient-based rule (Waechter & Biegler 2006, Sec. 3.8), divided
    # by max(1, |grad f|_inf / 100) in the scaled variables.  The value's size is no guide: a
    # division by |f(guess)| ~ 6 makes the barrier weight and the dual tolerance six times
    # larger relative to the objective, and cost random-64 a median 65.5 iterations against
    # 60, p99 418 against 261 (benchmarks/RESULTS.md, "Does kdto need more iterations").
    def objective(X, U, T):
        return _evaluate_points(ocp, tr, X, U, T, p)[2]

    gX, gU, gT = jax.grad(objective, argnums=(0, 1, 2))(X0, U0, T0)
    # Fixed boundary values are not variables of the NLP.
    end = tr.end_point()
    gX = gX.at[0].multiply(1.0 - jnp.asarray(ocp.x0_fixed, X0.dtype))
    gX = gX.at[end].multiply(1.0 - jnp.asarray(ocp.xT_fixed, X0.dtype))
    g_max = jnp.maximum(jnp.max(jnp.abs(gX * xs)), jnp.max(jnp.abs(gU * us), initial=0.0))
    if not ocp.fixed_time:
        g_max = jnp.maximum(g_max, jnp.abs(gT * Ts))
    f_scale = jnp.maximum(1.0, jnp.where(jnp.isfinite(g_max), g_max / 100.0, 1.0))
    # The scaling only conditions the NLP; it is held fixed under differentiation.
    return jax.lax.stop_gradient(Scaling(xc, xs, uc, us, Ts, f_scale))


def _build_nlp(
    ocp: OCP,
    tr: Transcription,
    p,
    scaling: Scaling,
    linear_solver: AbstractLinearSolver = _DEFAULT_LINEAR,
) -> CollocationNLP:
    dtype = tr.mesh.dtype
    r = ocp.resolve(p, dtype)
    z0 = jnp.zeros(0, dtype)
    nlp = CollocationNLP(ocp, tr, r, scaling, p, z0, z0, linear_solver=linear_solver)
    lo, hi = _bounds(nlp)
    return eqx.tree_at(lambda a: (a.lower, a.upper), nlp, (lo, hi))


def _bounds(nlp: CollocationNLP):
    s, r = nlp.s, nlp.r
    free = ~jnp.asarray(nlp.fixed_mask())
    end = nlp.tr.end_point()
    # State bounds at every point; the first and last points also meet x0_bounds / xT_bounds.
    lo = jnp.broadcast_to(r.state_lo, (nlp.M, nlp.n))
    hi = jnp.broadcast_to(r.state_hi, (nlp.M, nlp.n))
    lo = lo.at[0].max(r.x0_lo).at[end].max(r.xT_lo)
    hi = hi.at[0].min(r.x0_hi).at[end].min(r.xT_hi)
    xl = jnp.where(free, (lo - s.x_center) / s.x_scale, -jnp.inf)
    xh = jnp.where(free, (hi - s.x_center) / s.x_scale, jnp.inf)
    ul = jnp.broadcast_to((r.control_lo - s.u_center) / s.u_scale, (nlp.M, nlp.m))
    uh = jnp.broadcast_to((r.control_hi - s.u_center) / s.u_scale, (nlp.M, nlp.m))
    # Padded points are free: their states copy the final node through the padded defects, and
    # a bound there would duplicate the final node's (a degenerate active set).
    xl, xh = _unpadded(nlp.tr, xl, -jnp.inf), _unpadded(nlp.tr, xh, jnp.inf)
    ul, uh = _unpadded(nlp.tr, ul, -jnp.inf), _unpadded(nlp.tr, uh, jnp.inf)
    lo = [xl.ravel(), ul.ravel()]
    hi = [xh.ravel(), uh.ravel()]
    if nlp.free_time:
        lo.append(jnp.atleast_1d(r.T_min / s.T_scale))
        hi.append(jnp.atleast_1d(r.T_max / s.T_scale))
    return jnp.concatenate(lo), jnp.concatenate(hi)
