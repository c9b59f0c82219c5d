r"""Block-tridiagonal Cholesky factorization and solves in `lax.scan` (O(K b^3)).

For a symmetric positive-definite matrix with diagonal blocks $D_k$ and sub-diagonal blocks
$E_k = H_{k+1,k}$ ($k = 0..K-1$, blocks $b \times b$):

$$L_0 L_0^T = D_0, \qquad F_k = E_{k-1} L_{k-1}^{-T}, \qquad L_k L_k^T = D_k - F_k F_k^T,$$

then $L y = r$ forward and $L^T x = y$ backward.  This is the Riccati-like recursion of
structured interior-point QP solvers (HPIPM) applied to the stage-ordered Hessian of a
collocation NLP.  A non-positive-definite matrix shows up as NaN in the factor; callers check
`jnp.isfinite` and regularize.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl


def factor(D, E):
    """Factor a block-tridiagonal SPD matrix.  D: (K, b, b), E: (K-1, b, b).
    Returns (L: (K, b, b) lower Cholesky blocks, F: (K-1, b, b) sub-diagonal factor blocks)."""
    L0 = jnp.linalg.cholesky(D[0])

    def step(Lprev, DE):
        Dk, Ek = DE
        Fk = jsl.solve_triangular(Lprev, Ek.T, lower=True).T  # E L^{-T}
        Lk = jnp.linalg.cholesky(Dk - Fk @ Fk.T)
        return Lk, (Lk, Fk)

    _, (Ls, Fs) = jax.lax.scan(step, L0, (D[1:], E))
    return jnp.concatenate([L0[None], Ls], axis=0), Fs


def solve(L, F, r):
    """Solve H x = r with the factor of `factor`.  r: (K, b) or (K, b, nrhs)."""
    vec = r.ndim == 2
    if vec:
        r = r[..., None]
    y0 = jsl.solve_triangular(L[0], r[0], lower=True)

    def fwd(yprev, args):
        Lk, Fk, rk = args
        yk = jsl.solve_triangular(Lk, rk - Fk @ yprev, lower=True)
        return yk, yk

    _, ys = jax.lax.scan(fwd, y0, (L[1:], F, r[1:]))
    y = jnp.concatenate([y0[None], ys], axis=0)
    xl = jsl.solve_triangular(L[-1], y[-1], lower=True, trans="T")

    def bwd(xnext, args):
        Lk, Fk1, yk = args
        xk = jsl.solve_triangular(Lk, yk - Fk1.T @ xnext, lower=True, trans="T")
        return xk, xk

    _, xs = jax.lax.scan(bwd, xl, (L[:-1], F, y[:-1]), reverse=True)
    x = jnp.concatenate([xs, xl[None]], axis=0)
    return x[..., 0] if vec else x


def matvec(D, E, x):
    """H x for the block-tridiagonal H (used in tests and residual checks).  x: (K, b)."""
    y = jnp.einsum("kij,kj->ki", D, x)
    y = y.at[1:].add(jnp.einsum("kij,kj->ki", E, x[:-1]))
    y = y.at[:-1].add(jnp.einsum("kji,kj->ki", E, x[1:]))
    return y


def dense(D, E):
    """The dense matrix (tests only)."""
    K, b, _ = D.shape
    H = jnp.zeros((K * b, K * b), D.dtype)
    for k in range(K):
        H = H.at[k * b : (k + 1) * b, k * b : (k + 1) * b].set(D[k])
        if k + 1 < K:
            H = H.at[(k + 1) * b : (k + 2) * b, k * b : (k + 1) * b].set(E[k])
            H = H.at[k * b : (k + 1) * b, (k + 1) * b : (k + 2) * b].set(E[k].T)
    return H
