r"""The interior point's KKT system with the collocation defects kept exact: a stage-wise
(Riccati-type) factorization of the augmented matrix, `InteriorPoint(linear_solver=Riccati())`.

The condensed step of `kdto.solvers.interior_point` factors $W + \Sigma + \rho J^T J$, whose
smallest equilibrated eigenvalue scales as $1/\rho$ (~2e-14 on the detumbling NLP at
$\rho = 10^6$, `benchmarks/kkt_conditioning.py`): positive definite at the edge of float64, out
of float32's reach.  Here the defect rows $d$ keep their multipliers as unknowns,

$$\begin{pmatrix} H & J^T & c \\ J & 0 & j_T \\ c^T & j_T^T & D \end{pmatrix}
\begin{pmatrix} x \\ y \\ x_T \end{pmatrix} = \begin{pmatrix} r \\ r_y \\ r_T \end{pmatrix},$$

with $H = \mathrm{blockdiag}_j(P_j)$ the point blocks (the Lagrangian is separable over the
collocation points once the defect multipliers are pulled back to them; the remaining
condensed terms -- boundary and path equalities -- are point-local too), $J$ the defect
Jacobian (segment $k$'s $r$ rows against its points $j(k, 0..P-1)$) and the final time as a
border.  Other equality rows (boundary $h$, path $e$) stay condensed with $\rho$.

**Blocks.**  Block $k$ holds segment $k$'s points after its first, $v_k = (\zeta_{j(k,1)},
\dots, \zeta_{j(k,P-1)})$ ($a = (P-1)s$ unknowns), and its multipliers $y_k$ ($r = (P-1)n$).
Its matrix is $S_k = \begin{pmatrix} A_k & B_k^T \\ B_k & 0 \end{pmatrix}$, $B_k = \partial
d_k / \partial v_k$; block $k$ is coupled to the rest only through $G_k = \partial d_k /
\partial\zeta_{j(k,0)}$, its first point, which is block $k-1$'s last point (or point 0).
Eliminating the blocks backwards in time is block Gaussian elimination with the symmetric fill

$$A_{k-1}[\mathrm{last}] \mathrel{-}= G_k^T (S_k^{-1})_{yy} G_k
= G_k^T R_k^{-1} \big(A^{11}_k - A^{12}_k (H^r_k)^{-1} A^{21}_k\big) R_k^{-T} G_k,$$

the cost-to-go of the Riccati recursion (HPIPM, acados), here for implicit (collocation)
dynamics.  Each $S_k$ is solved by the null-space method: $B_k^T = [Q_1\,Q_2]\,[R; 0]$ (QR, all
blocks at once, before the recursion), $A^{ij} = Q_i^T A_k Q_j$, and the reduced Hessian
$H^r_k = Q_2^T A_k Q_2 = L_k L_k^T$ (Cholesky).  Point 0's filled block is factored last.
The state's components fixed at $x(T)$ take columns out of the last block's $B$; the last
`tail` segments form one block, enough of them that $B$ has at least as many columns as rows.

**Inertia.**  With every $B_k$ of full row rank, $S_k$ has inertia $(a - r + r, r, 0)$ exactly
when $H^r_k$ is positive definite, so the whole matrix has IPOPT's correct inertia (as many
negative eigenvalues as defect rows) exactly when every $L_k$, point 0's Cholesky factor and
the time border's Schur complement exist (Haynsworth).  As for the condensed matrix, the
inertia correction is: raise $\delta$ until the factor is finite.  No $\rho$ enters, so the
factorization's error is relative to $|H|$, not to $\rho |J|^2$.

**Padded meshes** (`pad_to`): a padded segment's defect rows vanish identically, and its
points' states are held; there its rows are replaced by the selector of those held states
($B_k = [I_n\,0]$ per point, $G_k = 0$), which keeps $B_k$ of full row rank and gives zero
steps and multipliers there, as the condensed matrix does.  Fixed components of x(T) then sit
at the real final node, inside the mesh, so the last block cannot absorb them: a padded mesh
needs `tail` = 1 (a `ValueError` otherwise, e.g. the trapezoidal rule with a fully fixed x(T)).
Not supported: the augmented Lagrangian's Newton systems (whose merit is condensed by
construction).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from kdto.solvers.barrier import _TRIES, first_shift, next_shift
from kdto.solvers.shift_search import search


class Riccati(eqx.Module):
    """The stage-wise factorization of the augmented KKT system (module docstring): the defects
    exact, no condensing weight on them.  For `InteriorPoint(linear_solver=Riccati())`;
    `init(system, delta)` factors a `KKTBlocks` plus $\\delta I$ on its primal part,
    `compute(factor, rZ, ry, rT)` solves.

    - `refinement_steps`: iterative-refinement steps after each solve ($x \\leftarrow x +
      K^{-1}(b - K x)$, the residual from the unfactored blocks; IPOPT refines its KKT solves
      too): they recover the accuracy a float32 factor loses."""

    refinement_steps: int = eqx.field(static=True, default=0)

    def __check_init__(self):
        if not isinstance(self.refinement_steps, int) or self.refinement_steps < 0:
            raise ValueError(
                "Riccati.refinement_steps must be a non-negative integer; got "
                f"{self.refinement_steps!r}"
            )

    def init(self, system: KKTBlocks, delta):
        return system.factor(delta)

    def compute(self, factor: RiccatiFactor, rZ, ry, rT, frozen=False):
        return factor.solve(rZ, ry, rT, frozen)

    def solve(self, system: KKTBlocks, delta, factor: RiccatiFactor, rZ, ry, rT, frozen=False):
        """`compute`, then `refinement_steps` of iterative refinement against `system` +
        delta I (the matrix `factor` factors)."""
        x = factor.solve(rZ, ry, rT, frozen)
        for _ in range(self.refinement_steps):
            kZ, ky, kT = system.matvec(delta, *x)
            dx = factor.solve(rZ - kZ, ry - ky, jnp.where(frozen, 0.0, rT - kT), frozen)
            x = jax.tree_util.tree_map(jnp.add, x, dx)
        return x


def tail_segments(num_segments: int, points: int, m: int, fixed_end: int) -> int:
    """How many final segments form the last block: enough that its defect Jacobian has at
    least as many columns, $(P-1)(n+m)L - n_f$, as rows, $(P-1) n L$ ($n_f$ fixed components
    of x(T))."""
    if fixed_end == 0:
        return 1
    if m == 0:
        return num_segments
    return min(num_segments, max(1, math.ceil(fixed_end / ((points - 1) * m))))


class KKTBlocks(eqx.Module):
    """The augmented KKT system of the interior point with exact defects (module docstring):
    point blocks P (M, s, s), time border C (M, s) and D (), and the defect Jacobian
    J (N, r, P s + 1) (segment k's rows against its points `sp[k]`, then T)."""

    P: jax.Array
    C: jax.Array
    D: jax.Array
    J: jax.Array
    pad: jax.Array | None
    sp: tuple = eqx.field(static=True)
    tail: int = eqx.field(static=True)
    free_time: bool = eqx.field(static=True)

    def effective_J(self):
        """J with each padded segment's rows replaced by the selector of its points' (held)
        states (module docstring); J itself unpadded."""
        if self.pad is None:
            return self.J
        N, r, cols = self.J.shape
        npts = np.asarray(self.sp).shape[1]
        s = (cols - 1) // npts
        n = r // (npts - 1)
        sel = np.zeros((r, cols))
        for p in range(1, npts):
            sel[(p - 1) * n : p * n, p * s : p * s + n] = np.eye(n)
        return jnp.where(self.pad[:, None, None], jnp.asarray(sel, self.J.dtype), self.J)

    def restricted(self, active_Z, active_T, diag_Z, diag_T):
        """The system with the `active` variables removed (their rows and columns zeroed,
        their diagonal set to `diag`), as `NewtonSystem.restricted`; their columns of J too."""
        dt = self.P.dtype
        kz = 1.0 - active_Z.astype(dt)
        kt = 1.0 - jnp.asarray(active_T, dt)
        P = self.P * kz[:, :, None] * kz[:, None, :] + jax.vmap(jnp.diag)(active_Z * diag_Z)
        sp = np.asarray(self.sp)
        N, r, _ = self.J.shape
        keep = jnp.concatenate([kz[sp].reshape(N, -1), jnp.broadcast_to(kt, (N, 1))], axis=1)
        return eqx.tree_at(
            lambda a: (a.P, a.C, a.D, a.J),
            self,
            (P, self.C * kz * kt, self.D * kt + (1.0 - kt) * diag_T, self.J * keep[:, None, :]),
        )

    def shifted(self, dP, dD):
        """The system with `dP` (M, s) added to the point blocks' diagonals and `dD` to D."""
        return eqx.tree_at(
            lambda a: (a.P, a.D), self, (self.P + jax.vmap(jnp.diag)(dP), self.D + dD)
        )

    def matvec(self, delta, xZ, y, xT):
        """(K + delta I_primal) (xZ, y, xT): the products by the unfactored blocks."""
        sp = np.asarray(self.sp)
        M, s, _ = self.P.shape
        J = self.effective_J()
        N, r, _ = J.shape
        npts = sp.shape[1]
        Jp = J[:, :, : npts * s].reshape(N, r, npts, s)
        xs = xZ[sp]  # (N, npts, s)
        ky = jnp.einsum("krpi,kpi->kr", Jp, xs)
        kZ = jnp.einsum("mij,mj->mi", self.P, xZ) + delta * xZ
        kZ = kZ.at[sp].add(jnp.einsum("krpi,kr->kpi", Jp, y))
        if not self.free_time:
            return kZ, ky, jnp.zeros((), xZ.dtype)
        JT = J[:, :, npts * s]
        kZ = kZ + self.C * xT
        ky = ky + JT * xT
        kT = jnp.sum(self.C * xZ) + jnp.sum(JT * y) + (self.D + delta) * xT
        return kZ, ky, kT

    def factor(self, delta) -> RiccatiFactor:
        """Factor the system with $\\delta I$ added to its primal part (module docstring); NaN
        in the factor (or a non-positive `schur`) means the inertia is wrong."""
        P, J, sp, tail = self.P, self.effective_J(), np.asarray(self.sp), self.tail
        M, s, _ = P.shape
        N, r, _ = J.shape
        npts = sp.shape[1]
        K = N - tail
        dt = P.dtype
        P = P + delta * jnp.eye(s, dtype=dt)
        blocks = _blocks(P, J, npts, K, tail)
        (A0, B, G, _, _), (A0t, Bt, Gt, _, _) = blocks
        Q, R = _qr(B)
        Qt, Rt = _qr(Bt[None])
        Qt, Rt = Qt[0], Rt[0]
        a = A0.shape[-1]
        Lt = _reduced_cholesky(A0t, Qt, Rt.shape[0])
        Ytx, Yty = _block_solve(A0t, Qt, Rt, Lt, jnp.zeros((A0t.shape[0], s), dt), Gt)
        fill = Gt.T @ Yty

        def step(fill, blk):
            A0k, Qk, Rk, Gk = blk
            A = A0k.at[a - s :, a - s :].add(-fill)
            L = _reduced_cholesky(A, Qk, r)
            Yx, Yy = _block_solve(A, Qk, Rk, L, jnp.zeros((a, s), dt), Gk)
            return Gk.T @ Yy, (A, L, Yx, Yy)

        fill0, (As, Ls, Yx, Yy) = jax.lax.scan(step, fill, (A0, Q, R, G), reverse=True)
        L0 = jnp.linalg.cholesky(P[0] - fill0)
        fac = RiccatiFactor(
            As=As, Q=Q, R=R, L=Ls, G=G, Yx=Yx, Yy=Yy, At=A0t, Qt=Qt, Rt=Rt, Lt=Lt, Gt=Gt,
            Ytx=Ytx, Yty=Yty, L0=L0, cZ=jnp.zeros_like(self.C), cy=jnp.zeros((N, r), dt),
            YZ=jnp.zeros_like(self.C), Yyb=jnp.zeros((N, r), dt), schur=jnp.ones((), dt),
            npts=npts, free_time=self.free_time,
        )  # fmt: skip
        if not self.free_time:
            return fac
        cZ, cy = self.C, J[:, :, npts * s]
        YZ, Yyb = fac.solve_banded(cZ, cy)
        schur = self.D + delta - jnp.sum(cZ * YZ) - jnp.sum(cy * Yyb)
        return eqx.tree_at(
            lambda f: (f.cZ, f.cy, f.YZ, f.Yyb, f.schur), fac, (cZ, cy, YZ, Yyb, schur)
        )

    def dense(self):
        """The dense matrix (numpy), unknowns ordered (Z stage-major (M s), y (N r), T) (tests
        only)."""
        P, J, C, sp = (np.asarray(a) for a in (self.P, self.effective_J(), self.C, self.sp))
        M, s, _ = P.shape
        N, r, _ = J.shape
        npts = sp.shape[1]
        nz, ny = M * s, N * r
        K = np.zeros((nz + ny + 1, nz + ny + 1), P.dtype)
        for j in range(M):
            K[j * s : (j + 1) * s, j * s : (j + 1) * s] = P[j]
        for k in range(N):
            rows = slice(nz + k * r, nz + (k + 1) * r)
            for p in range(npts):
                cols = slice(sp[k, p] * s, (sp[k, p] + 1) * s)
                K[rows, cols] = J[k, :, p * s : (p + 1) * s]
                K[cols, rows] = J[k, :, p * s : (p + 1) * s].T
            K[rows, -1] = K[-1, rows] = J[k, :, npts * s]
        K[:nz, -1] = K[-1, :nz] = C.ravel()
        K[-1, -1] = np.asarray(self.D)
        return K


def _blocks(P, J, npts, K, tail):
    """The uniform blocks 0..K-1 and the last block: (A0 blockdiag of the points' P, B (rows x
    the block's point columns), G (rows x the first point's columns), the rows' T column, the
    point rows) for each; the last one without the leading block axis."""
    M, s, _ = P.shape
    N, r, _ = J.shape
    q = npts - 1
    a = q * s
    eye_q = jnp.eye(q, dtype=P.dtype)
    Pb = P[1 : 1 + q * K].reshape(K, q, s, s)
    A0 = jnp.einsum("kpij,pq->kpiqj", Pb, eye_q).reshape(K, a, a)
    B = J[:K, :, s : npts * s]
    G = J[:K, :, :s]
    # The last block: `tail` segments, their points after the first, chained.
    at, rt = q * s * tail, r * tail
    Pt = P[1 + q * K :]
    At = jnp.einsum("kpij,pq->kpiqj", Pt[None], jnp.eye(q * tail, dtype=P.dtype)).reshape(at, at)
    Bt = jnp.zeros((rt, at), P.dtype)
    for i in range(tail):
        Ji = J[K + i]
        Bt = Bt.at[i * r : (i + 1) * r, i * a : (i + 1) * a].set(Ji[:, s : npts * s])
        if i > 0:
            Bt = Bt.at[i * r : (i + 1) * r, i * a - s : i * a].set(Ji[:, :s])
    Gt = jnp.zeros((rt, s), P.dtype).at[:r].set(J[K, :, :s])
    return (A0, B, G, None, None), (At, Bt, Gt, None, None)


def _qr(B):
    """Q (complete) and the square R of each B^T: B (K, r, a) -> Q (K, a, a), R (K, r, r)."""
    r = B.shape[1]
    Q, R = jnp.linalg.qr(jnp.swapaxes(B, 1, 2), mode="complete")
    return Q, R[:, :r, :]


def _reduced_cholesky(A, Q, r):
    """The Cholesky factor of the reduced Hessian $Q_2^T A Q_2$ (NaN: not positive definite)."""
    Q2 = Q[:, r:]
    return jnp.linalg.cholesky(Q2.T @ A @ Q2)


def _block_solve(A, Q, R, L, f, g):
    r"""Solve $\begin{pmatrix} A & B^T \\ B & 0\end{pmatrix} (x, y) = (f, g)$ by the null space
    of $B$ ($B^T = Q_1 R$): $x = Q_1 R^{-T} g + Q_2 x_2$, $L L^T x_2 = Q_2^T(f - A Q_1 R^{-T}
    g)$, $y = R^{-1} Q_1^T (f - A x)$.  f (a, k), g (r, k)."""
    r = R.shape[0]
    Q1, Q2 = Q[:, :r], Q[:, r:]
    x1 = Q1 @ jsl.solve_triangular(R, g, trans="T", lower=False)
    x2 = jsl.cho_solve((L, True), Q2.T @ (f - A @ x1))
    x = x1 + Q2 @ x2
    y = jsl.solve_triangular(R, Q1.T @ (f - A @ x), lower=False)
    return x, y


class RiccatiFactor(eqx.Module):
    """A factored `KKTBlocks` (`KKTBlocks.factor`), reusable for several right-hand sides.
    Per uniform block: the filled A, Q, R, the reduced Hessian's Cholesky factor L, G and
    Y = S^{-1} [0; G]; the same for the last block (`*t`); point 0's factor L0; the time
    border c = (cZ, cy), its solve Y = K0^{-1} c and the Schur complement."""

    As: jax.Array
    Q: jax.Array
    R: jax.Array
    L: jax.Array
    G: jax.Array
    Yx: jax.Array
    Yy: jax.Array
    At: jax.Array
    Qt: jax.Array
    Rt: jax.Array
    Lt: jax.Array
    Gt: jax.Array
    Ytx: jax.Array
    Yty: jax.Array
    L0: jax.Array
    cZ: jax.Array
    cy: jax.Array
    YZ: jax.Array
    Yyb: jax.Array
    schur: jax.Array
    npts: int = eqx.field(static=True)
    free_time: bool = eqx.field(static=True)

    def ok(self):
        """Whether the factor exists (the matrix has the correct inertia, module docstring)."""
        parts = (self.L, self.Lt, self.L0, self.Yx, self.Yy, self.Ytx, self.Yty)
        finite = jnp.all(jnp.asarray([jnp.all(jnp.isfinite(p)) for p in parts]))
        return finite & (jnp.isfinite(self.schur) & (self.schur > 0))

    def solve_banded(self, rZ, ry):
        """The solve without the time border: rZ (M, s[, k]), ry (N, r[, k])."""
        vec = rZ.ndim == 2
        if vec:
            rZ, ry = rZ[..., None], ry[..., None]
        M, s, nr = rZ.shape
        K, a, _ = self.As.shape
        r = self.R.shape[-1]
        q = self.npts - 1
        tail = self.Gt.shape[0] // r
        fb = rZ[1 : 1 + q * K].reshape(K, a, nr)
        ft = rZ[1 + q * K :].reshape(-1, nr)
        gt = ry[K:].reshape(-1, nr)
        wtx, wty = _block_solve(self.At, self.Qt, self.Rt, self.Lt, ft, gt)

        def fwd(carry, blk):
            A, Qk, Rk, Lk, Gk, f, g = blk
            wx, wy = _block_solve(A, Qk, Rk, Lk, f.at[a - s :].add(-carry), g)
            return Gk.T @ wy, (wx, wy)

        carry, (wx, wy) = jax.lax.scan(
            fwd, self.Gt.T @ wty, (self.As, self.Q, self.R, self.L, self.G, fb, ry[:K]),
            reverse=True,
        )  # fmt: skip
        x0 = jsl.cho_solve((self.L0, True), rZ[0] - carry)

        def bwd(xi, blk):
            wxk, wyk, Yxk, Yyk = blk
            x = wxk - Yxk @ xi
            return x[a - s :], (x, wyk - Yyk @ xi)

        xlast, (xs, ys) = jax.lax.scan(bwd, x0, (wx, wy, self.Yx, self.Yy))
        xt = wtx - self.Ytx @ xlast
        yt = wty - self.Yty @ xlast
        X = jnp.concatenate([x0[None], xs.reshape(-1, s, nr), xt.reshape(-1, s, nr)], 0)
        Y = jnp.concatenate([ys, yt.reshape(tail, r, nr)], 0)
        return (X[..., 0], Y[..., 0]) if vec else (X, Y)

    def solve(self, rZ, ry, rT, frozen=False):
        """Solve the factored system (with its time border); `frozen` holds the final time
        (its row and column dropped).  Returns (xZ (M, s), y (N, r), xT)."""
        xZ, y = self.solve_banded(rZ, ry)
        if not self.free_time:
            return xZ, y, jnp.zeros((), rZ.dtype)
        xT = jnp.where(
            frozen, 0.0, (rT - jnp.sum(self.cZ * xZ) - jnp.sum(self.cy * y)) / self.schur
        )
        return xZ - self.YZ * xT, y - self.Yyb * xT, xT


def regularized_kkt_step(
    nlp, system: KKTBlocks, sigma, hold, g, c_def, delta_prev, try_zero, solver: Riccati,
    chunk=1.0, active=None
):  # fmt: skip
    r"""The interior point's step on the augmented system: solve
    $\begin{pmatrix} H + \Sigma + \delta I & J^T \\ J & 0 \end{pmatrix} (d, d_y) = -(g, c)$
    ($c$ the defect rows, (N, r)) with IPOPT's inertia correction, as
    `kdto.solvers.barrier.regularized_step` does for the condensed matrix: $\delta = 0$ first
    where `try_zero`, then $\delta_{last}/3$ or $10^{-4}$, then eightfold (hundredfold without
    a $\delta_{last}$) until the factor exists.  `hold` marks variables kept fixed.  Returns
    (d, d_y, delta, ok, resolve); `resolve(r, c)` solves the same system for another pair.
    `chunk`: under `vmap`, the fraction of the batch each attempt after the first factors;
    `active`: false for a member whose result will be discarded (`kdto.solvers.shift_search`)."""
    bZ, bT = nlp.split(sigma)
    hZ, hT = nlp.split(hold)
    system = system.shifted(bZ, bT if nlp.free_time else 0.0)
    one = jnp.ones((), bZ.dtype)
    system = system.restricted(hZ, hT if nlp.free_time else True, jnp.ones_like(bZ), one)
    gZ, gT = nlp.split(g)

    def solve_with(system, hold, fac, delta, rZ, rT, ry):
        xZ, xy, xT = solver.solve(system, delta, fac, -rZ, -ry, -rT)
        return jnp.where(hold, 0.0, nlp.join(xZ, xT)), xy

    def attempt(ops, delta):
        # Everything traced comes in through `ops` (`search`'s batching rule sees no closure).
        system, gZ, gT, c_def, hold, _, _ = ops
        fac = system.factor(delta)
        d, dy = solve_with(system, hold, fac, delta, gZ, gT, c_def)
        return fac.ok() & jnp.all(jnp.isfinite(d)) & jnp.all(jnp.isfinite(dy)), (d, dy, fac)

    def schedule(ops, delta):
        return next_shift(delta, ops[5], ops[6])

    ops = (system, gZ, gT, c_def, hold, delta_prev, try_zero)
    delta, (d, dy, fac), ok, _ = search(
        attempt, schedule, ops, first_shift(delta_prev, try_zero), _TRIES, chunk, active
    )

    def resolve(r, c):
        """-K^{-1} (r, c) with the same factor: (d, d_y)."""
        rZ, rT = nlp.split(r)
        return solve_with(system, hold, fac, delta, rZ, rT, c)

    return jnp.where(ok, d, -g), jnp.where(ok, dy, 0.0), delta, ok, resolve
