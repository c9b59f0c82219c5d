r"""Gradients through the optimum: implicit differentiation of the converged KKT conditions.

At a solution $z^*$ of the scaled NLP with multipliers $(\lambda, \nu_g, \nu_l, \nu_u)$, the KKT
conditions restricted to the active set,

$$\nabla_z f + J_c^T\lambda + J_{g_A}^T\nu_{g_A} - \nu_l + \nu_u = 0, \quad c = 0, \quad g_A = 0,
\quad z_B = b_B(p),$$

define $z^*(p)$ implicitly (active bounds and the eliminated boundary components are the rows
$z_B$; active inequalities have positive multipliers).  With the symmetric KKT matrix
$K = \begin{pmatrix} H_L & A^T \\ A & 0\end{pmatrix}$, $A = (J_c; J_{g_A}; E_B)$, the vector-
Jacobian product of $z^*$ is: solve $K (v, y) = (\bar z, 0)$, then
$\bar p = -\partial_p[v^T \nabla_z L + y^T (c, g_A, z_B - b_B)]$ at fixed $(z^*, \lambda, \nu)$.

$H_L$ is the stage-structured Lagrangian Hessian (`CollocationNLP.newton_system` with $\mu = 0$),
$J_c$ comes from forward-mode differentiation, and $K$ is solved densely by LU
(`jnp.linalg.solve`), exact but $O((n_z + n_c)^3)$: about a second for 50 Hermite-Simpson
segments of the 12-state detumbling problem on a laptop-class CPU.  The scaling of the NLP is
held fixed (it does not change the optimum).  The gradient is only meaningful where the solve
converged, so `kdto.solve` makes it NaN for every (batch member's) solve whose status is not
`converged` (`kdto._solve._optimize_bwd` and `_finish`); the status comes out next to it with
`jax.value_and_grad(..., has_aux=True)`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from kdto.solvers.base import KKTMultipliers as Multipliers
from kdto.solvers.base import clip as _clip


def _stage_permutation(nlp) -> np.ndarray:
    """Index array mapping stage order (x_j, u_j for each point, then T) to z order."""
    M, n, m = nlp.M, nlp.n, nlp.m
    idx = []
    for j in range(M):
        idx += [j * n + i for i in range(n)] + [M * n + j * m + i for i in range(m)]
    if nlp.free_time:
        idx.append(M * (n + m))
    return np.asarray(idx)


def active_sets(nlp, z, mult: Multipliers, tol):
    """Bounds and inequalities taken as active: a multiplier above `tol` and above the distance
    to the bound (an interior-point solution leaves every bound and inequality a multiplier
    beta / slack; an active one has slack ~ beta / nu << nu)."""
    flo, fhi = jnp.isfinite(nlp.lower), jnp.isfinite(nlp.upper)
    slo = jnp.where(flo, z - jnp.where(flo, nlp.lower, 0.0), jnp.inf)
    shi = jnp.where(fhi, jnp.where(fhi, nlp.upper, 0.0) - z, jnp.inf)
    lo_act = flo & (mult.nu_lo > tol) & (slo < mult.nu_lo)
    hi_act = fhi & (mult.nu_hi > tol) & (shi < mult.nu_hi)
    g = nlp.evaluate(z)[2]
    g_act = (mult.nu > tol) & (-g < mult.nu)
    return lo_act, hi_act, g_act


def kkt_vjp(build_nlp, p, z, mult: Multipliers, zbar, active_tol):
    """$\\bar p$ for a cotangent `zbar` of the optimal (scaled) decision vector.

    `build_nlp(p)` rebuilds the CollocationNLP at `p` with the solve's scaling held fixed."""
    nlp = build_nlp(p)
    z = _clip(z, nlp.lower, nlp.upper)
    nz = z.shape[0]
    lo_act, hi_act, g_act = active_sets(nlp, z, mult, active_tol)
    fixed = jnp.asarray(_fixed_entries(nlp))
    both = jnp.isfinite(nlp.lower) & jnp.isfinite(nlp.upper)
    width = jnp.where(both, nlp.upper - nlp.lower, jnp.inf)
    pinned = both & (width <= 1e-12 * jnp.maximum(1.0, jnp.abs(jnp.where(both, nlp.upper, 0.0))))
    # Bound rows: active bounds, eliminated boundary components (unused copies in z) and
    # pinned variables; the first two cannot both hold for one entry.
    bound_rows = lo_act | hi_act | fixed | pinned

    def lag_grad(zz, pp):
        nl = build_nlp(pp)

        def lag(zzz):
            f, c, g = nl.evaluate(zzz)
            return f + jnp.dot(mult.lam, c) + jnp.dot(jnp.where(g_act, mult.nu, 0.0), g)

        return jax.grad(lag)(zz)

    # Lagrangian Hessian from the structured system with mu = 0 (stage order -> z order).
    mult_a = Multipliers(
        lam=mult.lam, nu=jnp.where(g_act, mult.nu, 0.0), nu_lo=mult.nu_lo, nu_hi=mult.nu_hi
    )
    system = nlp.newton_system(z, mult_a, 0.0, bound_terms=False, path_linear=True)
    perm = _stage_permutation(nlp)
    Hs = system.dense()
    if not nlp.free_time:
        Hs = Hs[:-1, :-1]
    H = jnp.zeros((nz, nz), z.dtype).at[np.ix_(perm, perm)].set(Hs)
    # dense() puts 1 on the diagonal of eliminated entries; those rows are constrained below.
    H = jnp.where(jnp.outer(fixed, fixed) & jnp.eye(nz, dtype=bool), 0.0, H)
    c_fun = lambda zz: nlp.evaluate(zz)[1]
    g_fun = lambda zz: nlp.evaluate(zz)[2]
    Jc = jax.jacfwd(c_fun)(z)
    Jg = jax.jacfwd(g_fun)(z) if mult.nu.size else jnp.zeros((0, nz), z.dtype)
    Jg = Jg * g_act[:, None]
    E = jnp.diag(bound_rows.astype(z.dtype))
    nc, ng = Jc.shape[0], Jg.shape[0]
    A = jnp.concatenate([Jc, Jg, E], axis=0)
    # Inactive inequality rows and non-bound rows are zero: give them an identity block on the
    # multiplier diagonal so the system stays nonsingular (their multipliers come out zero).
    zero_rows = jnp.concatenate([jnp.zeros(nc, bool), ~g_act, ~bound_rows])
    K = jnp.block([[H, A.T], [A, jnp.diag(zero_rows.astype(z.dtype))]])
    rhs = jnp.concatenate([jnp.where(fixed | pinned, 0.0, zbar), jnp.zeros(A.shape[0], z.dtype)])
    sol = jnp.linalg.solve(K, rhs)
    v, y = sol[:nz], sol[nz:]
    yc, yg, yb = y[:nc], y[nc : nc + ng], y[nc + ng :]

    def residual(pp):
        nl = build_nlp(pp)
        _, c, g = nl.evaluate(z)
        # z_B - b_B(p): the bound a row holds (lower or upper); eliminated/pinned rows have no p.
        b = jnp.where(lo_act, jnp.where(jnp.isfinite(nl.lower), nl.lower, 0.0), 0.0)
        b = jnp.where(hi_act, jnp.where(jnp.isfinite(nl.upper), nl.upper, 0.0), b)
        zb = jnp.where(lo_act | hi_act, z - b, 0.0)
        return lag_grad(z, pp), c, g * g_act, zb

    _, vjp = jax.vjp(residual, p)
    (pbar,) = vjp((v, yc, yg, yb))
    return jax.tree_util.tree_map(lambda a: -a if a is not None else None, pbar)


def _fixed_entries(nlp) -> np.ndarray:
    mask = np.zeros(nlp.lower.shape[0], bool)
    fm = nlp.fixed_mask()
    M, n = nlp.M, nlp.n
    mask[: M * n] = fm.ravel()
    return mask
