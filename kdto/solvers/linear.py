r"""Linear solvers for block-tridiagonal SPD systems: `BlockCholesky` (a `lax.scan`) and
`CyclicReduction` (log2 K levels), objects with `init` (factor) and `compute` (solve), as
lineax's; the kernels below them.

Block-tridiagonal Cholesky factorization and solves in `lax.scan` (O(K b^3)).

For a symmetric positive-definite matrix with diagonal blocks $D_k$ and sub-diagonal blocks
$E_k = H_{k+1,k}$ ($k = 0..K-1$, blocks $b \times b$):

$$L_0 L_0^T = D_0, \qquad F_k = E_{k-1} L_{k-1}^{-T}, \qquad L_k L_k^T = D_k - F_k F_k^T,$$

then $L y = r$ forward and $L^T x = y$ backward.  This is the Riccati-like recursion of
structured interior-point QP solvers (HPIPM) applied to the stage-ordered Hessian of a
collocation NLP.  A non-positive-definite matrix shows up as NaN in the factor; callers check
`jnp.isfinite` and regularize.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl


class AbstractLinearSolver(eqx.Module):
    """Solves $H x = r$ for a symmetric block-tridiagonal $H$ (diagonal blocks D (K, b, b),
    sub-diagonal blocks E (K-1, b, b)): `state = init(D, E)` factors once, `compute(state, r)`
    solves for r (K, b) or (K, b, nrhs), as often as needed.  A matrix that is not positive
    definite gives NaN in the factor (callers test `jnp.isfinite` and regularize)."""

    @abc.abstractmethod
    def init(self, D, E):
        """The factor of H (a pytree of arrays)."""

    @abc.abstractmethod
    def compute(self, state, r):
        """H^{-1} r with the factor `state` of `init`."""


class BlockCholesky(AbstractLinearSolver):
    """The sequential block Cholesky recursion (`factor`, `solve`): K dependent steps of one
    block each, the fewest flops (the default)."""

    def init(self, D, E):
        return factor(D, E)

    def compute(self, state, r):
        return solve(*state, r)


class CyclicReduction(AbstractLinearSolver):
    r"""Block cyclic reduction (`cyclic_factor`, `cyclic_solve`): log2 K levels of independent
    blocks, about twice the flops; the same factor up to rounding.  For GPUs, where the scan's
    per-block steps are latency-bound.

    `inverse_blocks` (default False): keep each level's $L_o^{-1}$ (one triangular solve with
    the identity per level) instead of $L_o$, so that the rest of the factorization and every
    solve are matrix products, not triangular solves.  For GPUs: in a batch of 1,024
    detumbling problems on an H200, cuBLAS's batched triangular solve of 48 x 48 blocks took
    374 us a call, 36 % of an interior-point step's kernel time (`benchmarks/gpu_profile.py`,
    benchmarks/RESULTS.md), where a batched product of the same blocks is a fraction of that.
    An explicit triangular inverse rounds to $\kappa(L_o)$ times the unit roundoff where the
    substitution is backward stable; on block-tridiagonal test matrices up to a condition
    number of 3e13 its solves were as accurate as the substitution's (`tests/test_newton.py`).
    On the CPU the substitution is cheaper (random-64's first 32 members: 29.6 against 26.0 ms
    an interior-point step)."""

    inverse_blocks: bool = eqx.field(static=True, default=False)

    def init(self, D, E):
        return cyclic_factor(D, E, inverse=self.inverse_blocks)

    def compute(self, state, r):
        return cyclic_solve(*state, r, inverse=self.inverse_blocks)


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


def _lower_inverse(L):
    """$L^{-1}$ of (batched) lower-triangular blocks: one triangular solve with the identity."""
    eye = jnp.broadcast_to(jnp.eye(L.shape[-1], dtype=L.dtype), L.shape)
    return jsl.solve_triangular(L, eye, lower=True)


def cyclic_factor(D, E, inverse=False):
    r"""The same factorization by block cyclic (odd-even) reduction: O(log K) sequential levels
    instead of K, the same O(K b^3) work (about twice the flops).  Each level eliminates the
    odd-numbered blocks, which are uncoupled from one another: with $L_i L_i^T = D_i$,
    $W^a_i = L_i^{-1} E_{i-1}$ and $W^b_i = L_i^{-1} E_i^T$, the even blocks form a
    block-tridiagonal Schur complement with $D_{i\pm1} \mathrel{-}= W^{aT} W^a$ (resp.
    $W^{bT} W^b$) and sub-diagonal $-W^{bT}_i W^a_i$ (Heller 1976; the parallel-in-time
    factorization of structured interior-point solvers).  It is the Cholesky factorization of
    a symmetric permutation of the matrix, so a non-positive-definite matrix shows up as NaN
    as with `factor`.  The level loop is a Python loop over static sizes: no `while` on the
    device, which is what makes it fast on a GPU.

    Returns (levels, L_root): per level (L_odd, W_a, W_b), and the last block's factor; with
    `inverse` (`CyclicReduction.inverse_blocks`), $L^{-1}$ in place of each $L$, and the $W$
    from products with it."""
    levels = []
    while D.shape[0] > 1:
        K, b = D.shape[0], D.shape[1]
        n_o, n_e = K // 2, (K + 1) // 2
        Epad = jnp.concatenate([E, jnp.zeros((1, b, b), D.dtype)], 0)
        Lo = jnp.linalg.cholesky(D[1::2])
        Ea, Eb = E[0::2][:n_o], jnp.swapaxes(Epad[1::2], 1, 2)
        if inverse:
            Lo = _lower_inverse(Lo)
            Wa, Wb = Lo @ Ea, Lo @ Eb
        else:
            Wa = jsl.solve_triangular(Lo, Ea, lower=True)
            Wb = jsl.solve_triangular(Lo, Eb, lower=True)
        WaT, WbT = jnp.swapaxes(Wa, 1, 2), jnp.swapaxes(Wb, 1, 2)
        De = D[0::2].at[:n_o].add(-WaT @ Wa).at[1:].add(-(WbT @ Wb)[: n_e - 1])
        E = -(WbT @ Wa)[: n_e - 1]
        levels.append((Lo, Wa, Wb))
        D = De
    root = jnp.linalg.cholesky(D[0])
    return tuple(levels), (_lower_inverse(root) if inverse else root)


def cyclic_solve(levels, L_root, r, inverse=False):
    """Solve H x = r with the factor of `cyclic_factor` (made with the same `inverse`).
    r: (K, b) or (K, b, nrhs)."""
    vec = r.ndim == 2
    if vec:
        r = r[..., None]

    def lower(L, v):  # L^{-1} v (with `inverse`, L holds L^{-1})
        if inverse:
            return L @ v
        return jsl.solve_triangular(L, v, lower=True)

    def upper(L, v):  # L^{-T} v
        if inverse:
            return jnp.swapaxes(L, -1, -2) @ v
        return jsl.solve_triangular(L, v, lower=True, trans="T")

    ys = []
    for Lo, Wa, Wb in levels:
        n_o, n_e = Lo.shape[0], (r.shape[0] + 1) // 2
        y = lower(Lo, r[1::2])
        WaT, WbT = jnp.swapaxes(Wa, 1, 2), jnp.swapaxes(Wb, 1, 2)
        r = r[0::2].at[:n_o].add(-WaT @ y).at[1:].add(-(WbT @ y)[: n_e - 1])
        ys.append(y)
    x = upper(L_root, lower(L_root, r[0]))[None]
    for (Lo, Wa, Wb), y in zip(reversed(levels), reversed(ys), strict=True):
        n_o, n_e = Lo.shape[0], x.shape[0]
        x_next = jnp.concatenate([x[1:], jnp.zeros((n_o + 1 - n_e,) + x.shape[1:], x.dtype)], 0)
        xo = upper(Lo, y - Wa @ x[:n_o] - Wb @ x_next[:n_o])
        K = n_o + n_e
        x = jnp.zeros((K,) + x.shape[1:], x.dtype).at[0::2].set(x).at[1::2].set(xo)
    return x[..., 0] if vec else x
