r"""Bound-constrained L-BFGS (L-BFGS-B) inner solver of the augmented Lagrangian
(`AugmentedLagrangian(inner=LBFGSB())`): the box $l \le z \le u$ is kept by the inner solver, as
in ALGENCAN (Birgin & Martinez 2014) and LANCELOT (Conn, Gould & Toint 1992), so the bound
terms leave the PHR merit $\Phi$ and only the equality and inequality constraints are
penalized.

The algorithm is L-BFGS-B (Byrd, Lu, Nocedal & Zhu 1995, "A limited memory algorithm for bound
constrained optimization", SIAM J. Sci. Comput. 16(5); with the projection step of Morales &
Nocedal 2011, ACM TOMS 38(1)).  At an iterate $x$ with gradient $g$ the quadratic model

$$m(x') = g^T(x' - x) + \tfrac12 (x' - x)^T B (x' - x), \qquad B = \theta I - W M W^T,$$

uses the compact limited-memory matrix of the last $m$ pairs $s_i = x_{i+1} - x_i$,
$y_i = g_{i+1} - g_i$ (Byrd, Nocedal & Schnabel 1994): $W = [Y\;\; \theta S]$,
$M = \begin{pmatrix} -D & L^T \\ L & \theta S^TS \end{pmatrix}^{-1}$, $D = \mathrm{diag}(s_i^Ty_i)$,
$L_{ij} = s_i^T y_j$ ($i > j$), $\theta = y^Ty / s^Ty$ of the newest pair.  One iteration:

1. **Generalized Cauchy point** $x^c$: the first local minimizer of $m$ along the projected
   steepest-descent path $x(t) = P(x - t g)$, $P$ the projection onto the box.  The path is
   piecewise linear with breakpoints $t_i$ (where coordinate $i$ reaches its bound); the
   breakpoints are visited in increasing order with the first and second derivative of $m$ on
   each segment updated in $O(m)$ per breakpoint (Algorithm CP of the paper, with $MW$ formed
   once per iteration).  The coordinates that reached their bound form the active set.
2. **Subspace minimization** on the free coordinates $F$ (the direct primal method, section 5.1):
   $\hat d = -\hat B^{-1}\hat r$ with $\hat r = Z^T(g + \theta(x^c - x) - W M c)$ and
   $\hat B^{-1} = \theta^{-1} I + \theta^{-2} Z^T W (I - \theta^{-1} M W^T Z Z^T W)^{-1} M W^T Z$
   (Sherman-Morrison-Woodbury, a $2m \times 2m$ solve).  $\bar x = P(x^c + \hat d)$, and
   $\bar x = x^c$ when that is not a descent direction (Morales & Nocedal 2011).
3. **Line search** on the segment $x + \lambda(\bar x - x)$, $\lambda \le 1$ (it stays in the
   box): backtracking with safeguarded quadratic interpolation until Armijo's condition holds;
   below the rounding level of $\Phi$'s value a step is accepted when it reduces the projected
   gradient instead (as `kdto.solvers.newton` does).  The first step without curvature
   information is $\min(1, 1/\|\bar x - x\|_2)$.
4. **Update** the pair when $s^Ty > \epsilon\, y^Ty$ (otherwise skip it: a backtracking line
   search does not guarantee the curvature condition).  A failed line search discards the
   memory once (the direction becomes projected steepest descent); a second failure ends the
   inner solve at the last good point.

Convergence is measured by the projected-gradient norm $\|P(z - \nabla\Phi) - z\|_\infty$, the
first-order optimality measure of a box-constrained problem.  The bound multipliers are read off
the gradient where the projection binds: $\nu_l = \max(0, \partial_i\Phi)$ when
$z_i - \partial_i\Phi < l_i$, $\nu_u = \max(0, -\partial_i\Phi)$ when $z_i - \partial_i\Phi > u_i$, zero
elsewhere, so $\nabla\Phi - \nu_l + \nu_u$ is the projected gradient on the free coordinates and
zero on the binding ones: with the PHR update of `kdto.solvers.auglag` this is the KKT
stationarity residual of the NLP (the contract of `BarrierNewton`, whose `nu` the outer loop
takes in the same way).

**Diagonal (stage-structured) scaling** (`scaling=True`, a `CollocationNLP` only): at the start of
each subproblem the diagonal $h$ of the merit's stage-structured Hessian
(`CollocationNLP.newton_system`, the $\mu J^TJ$ of the defects included) sets a change of
variables $x = \sqrt{h}\, z$.  A diagonal scaling maps the box onto a box, so L-BFGS-B runs
unchanged in $x$; it is the initial matrix $B_0 = \theta\,\mathrm{diag}(h)$ in $z$ (Gilbert &
Lemarechal 1989 for diagonal L-BFGS initializations).  Without it, a large penalty $\mu$ gives
the states, the controls and the final time curvatures that differ by orders of magnitude, which
$\theta I$ cannot represent.

Everything is pure JAX inside `lax.while_loop` (the breakpoint loop and the line search are
nested while loops), so it runs under `jit` and `vmap` in float64 and float32.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from kdto.solvers.base import InnerResult, check_positive
from kdto.solvers.base import maxabs as _maxabs

_ARMIJO = 1e-4


def projected_gradient(z, g, lo, hi):
    """$P(z - g) - z$, the projected-gradient step (zero where a bound binds)."""
    return jnp.clip(z - g, lo, hi) - z


def bound_multipliers(z, g, lo, hi):
    """(nu_lo, nu_hi) where the projection of $z - g$ binds on a lower / upper bound."""
    nu_lo = jnp.where(z - g < lo, jnp.maximum(g, 0.0), 0.0)
    nu_hi = jnp.where(z - g > hi, jnp.maximum(-g, 0.0), 0.0)
    return nu_lo, nu_hi


class _Memory(eqx.Module):
    """The limited-memory matrix: pairs as rows, oldest first (invalid rows zero), count `k`,
    `theta`, and the compact form's W (2m, n), M (2m, 2m) and M W."""

    S: Array
    Y: Array
    k: Array
    theta: Array
    W: Array
    M: Array
    MW: Array


def _compact(S, Y, k, theta) -> _Memory:
    m = S.shape[0]
    valid = jnp.arange(m) >= m - k
    SY = S @ Y.T  # (s_i . y_j)
    SS = S @ S.T
    D = jnp.where(valid, jnp.diag(SY), 1.0)
    L = jnp.tril(SY, -1)
    # Invalid slots have zero rows in S, Y; their diagonal entries keep the middle matrix
    # invertible without coupling them to the valid ones (their W columns are zero anyway).
    SSd = SS + jnp.diag(jnp.where(valid, 0.0, 1.0))
    K = jnp.block([[-jnp.diag(D), L.T], [L, theta * SSd]])
    M = jnp.linalg.inv(K)
    W = jnp.concatenate([Y, theta * S], axis=0)
    return _Memory(S, Y, k, theta, W, M, M @ W)


def _empty_memory(m, n, dtype) -> _Memory:
    z = jnp.zeros((m, n), dtype)
    return _compact(z, z, jnp.zeros((), jnp.int32), jnp.ones((), dtype))


def _push(mem: _Memory, s, y) -> _Memory:
    S = jnp.concatenate([mem.S[1:], s[None]], 0)
    Y = jnp.concatenate([mem.Y[1:], y[None]], 0)
    k = jnp.minimum(mem.k + 1, S.shape[0])
    return _compact(S, Y, k, jnp.dot(y, y) / jnp.dot(s, y))


def cauchy_point(x, g, lo, hi, pinned, mem: _Memory):
    """The generalized Cauchy point along $P(x - t g)$ (Algorithm CP of Byrd et al. 1995), and
    the mask of the coordinates left free there."""
    n = x.shape[0]
    dtype = x.dtype
    inf = jnp.asarray(jnp.inf, dtype)
    theta, W, M, MW = mem.theta, mem.W, mem.M, mem.MW
    # Breakpoints: where x_i - t g_i reaches its bound (inf: never; 0: already there and the
    # gradient pushes outwards).
    safe_g = jnp.where(g != 0, g, 1.0)
    t = jnp.where(g < 0, (x - hi) / safe_g, jnp.where(g > 0, (x - lo) / safe_g, inf))
    t = jnp.where(pinned, 0.0, jnp.where(jnp.isnan(t), inf, t))
    d = jnp.where(t > 0, -g, 0.0)
    bound = jnp.where(d > 0, hi, lo)  # the bound each coordinate moves towards
    key = jnp.where(t > 0, t, inf)
    order = jnp.argsort(key)
    ts = key[order]
    p = W @ d
    f1 = -jnp.dot(d, d)
    f2 = -theta * f1 - jnp.dot(p, M @ p)
    f2_org = f2
    tiny = jnp.finfo(dtype).eps
    dtmin = -f1 / jnp.maximum(f2, tiny * jnp.maximum(-f1, tiny))
    c = jnp.zeros_like(p)

    def cond(s):
        j, told, f1, f2, p, Mp, c, Mc, dtmin = s
        tj = ts[jnp.minimum(j, n - 1)]
        return (j < n) & (tj < inf) & (f1 < 0) & (dtmin >= tj - told)

    def body(s):
        j, told, f1, f2, p, Mp, c, Mc, dtmin = s
        b = order[j]
        tb = ts[j]
        dt = tb - told
        c = c + dt * p
        Mc = Mc + dt * Mp
        gb = g[b]
        zb = bound[b] - x[b]
        wb = W[:, b]
        mwb = MW[:, b]
        f1 = f1 + dt * f2 + gb * gb + theta * gb * zb - gb * jnp.dot(wb, Mc)
        f2 = f2 - theta * gb * gb - 2.0 * gb * jnp.dot(wb, Mp) - gb * gb * jnp.dot(wb, mwb)
        # B is positive definite, so f2 > 0 in exact arithmetic (the Fortran code's guard).
        f2 = jnp.maximum(f2, tiny * f2_org)
        p = p + gb * wb
        Mp = Mp + gb * mwb
        dtmin = -f1 / f2
        return j + 1, tb, f1, f2, p, Mp, c, Mc, dtmin

    init = (jnp.zeros((), jnp.int32), jnp.zeros((), dtype), f1, f2, p, M @ p, c, M @ c, dtmin)
    j, told, f1, _, _, _, _, _, dtmin = jax.lax.while_loop(cond, body, init)
    # f1 >= 0: the model stops decreasing exactly at the last breakpoint.
    dtmin = jnp.where(f1 >= 0, 0.0, jnp.maximum(dtmin, 0.0))
    tstar = told + jnp.where(jnp.isfinite(dtmin), dtmin, 0.0)
    rank = jnp.zeros((n,), jnp.int32).at[order].set(jnp.arange(n, dtype=jnp.int32))
    hit = rank < j
    xc = jnp.where(hit, bound, jnp.clip(x + tstar * d, lo, hi))
    free = (t > 0) & ~hit & ~pinned
    return xc, free


def subspace_step(x, g, lo, hi, xc, free, mem: _Memory):
    """$\\bar x$: the model minimized over the free coordinates from $x^c$ (direct primal
    method), projected onto the box; $x^c$ itself when that is no descent direction."""
    theta, W, M = mem.theta, mem.W, mem.M
    c = W @ (xc - x)
    r = jnp.where(free, g + theta * (xc - x) - W.T @ (M @ c), 0.0)
    WF = W * free
    v = M @ (WF @ r)
    N = jnp.eye(W.shape[0], dtype=x.dtype) - (M @ (WF @ WF.T)) / theta
    v = jnp.linalg.solve(N, v)
    du = jnp.where(free, -r / theta - (W.T @ v) / theta**2, 0.0)
    xbar = jnp.clip(xc + du, lo, hi)
    ok = jnp.all(jnp.isfinite(xbar)) & (jnp.dot(g, xbar - x) < 0)
    return jnp.where(ok, xbar, xc)


class _Carry(eqx.Module):
    x: Array
    value: Array
    grad: Array
    pg: Array
    mem: _Memory
    it: Array
    stop: Array


def lbfgsb_minimize(
    fun, z0, lower, upper, tol, memory: int, max_steps: int, max_linesearch: int,
    scale=None, hold=None,
) -> InnerResult:  # fmt: skip
    """Minimize `fun` over the box [`lower`, `upper`] from `z0` by L-BFGS-B (module docstring)
    until the projected-gradient max-norm is at most `tol`, `max_steps`, or a line search that
    fails twice.  `scale`: the diagonal change of variables $x = $ `scale` $\\cdot z$ (None: 1);
    `hold`: coordinates kept at their start.  Returns the point, the merit, the projected-gradient
    norm, iterations, finiteness, the gradient and the bound multipliers (in z)."""
    dtype = z0.dtype
    n = z0.shape[0]
    lower = jnp.broadcast_to(jnp.asarray(lower, dtype), z0.shape)
    upper = jnp.broadcast_to(jnp.asarray(upper, dtype), z0.shape)
    hold = jnp.zeros(z0.shape, bool) if hold is None else jnp.broadcast_to(hold, z0.shape)
    z0 = jnp.clip(z0, lower, upper)
    lower = jnp.where(hold, z0, lower)
    upper = jnp.where(hold, z0, upper)
    pinned = hold | (lower >= upper)
    s = jnp.ones_like(z0) if scale is None else jnp.asarray(scale, dtype)
    lo, hi = lower * s, upper * s
    eps = jnp.finfo(dtype).eps

    def vg(x):
        v, gz = jax.value_and_grad(fun)(x / s)
        return v, jnp.where(pinned, 0.0, gz / s)

    def pgnorm(x, gx):
        # In the original variables: the optimality measure does not depend on the scaling.
        return _maxabs(projected_gradient(x / s, gx * s, lower, upper))

    x0 = z0 * s
    v0, g0 = vg(x0)

    def cond(c: _Carry):
        return (c.it < max_steps) & (c.pg > tol) & ~c.stop

    def body(c: _Carry):
        x, g, mem = c.x, c.grad, c.mem
        xc, free = cauchy_point(x, g, lo, hi, pinned, mem)
        xbar = subspace_step(x, g, lo, hi, xc, free, mem)
        d = xbar - x
        slope = jnp.dot(g, d)
        lam0 = jnp.where(mem.k == 0, jnp.minimum(1.0, 1.0 / jnp.linalg.norm(d)), 1.0)

        def ls_cond(t):
            return ~t[5] & (t[4] < max_linesearch)

        def ls_body(t):
            lam, _, _, _, k, _ = t
            # The step stays in the box (x and xbar are); clip against rounding.
            xt = jnp.clip(x + lam * d, lo, hi)
            vt, gt = vg(xt)
            fin = jnp.isfinite(vt) & jnp.all(jnp.isfinite(gt))
            armijo = vt <= c.value + _ARMIJO * lam * slope
            # Below the rounding level of the value, the projected gradient judges the step.
            tiny = jnp.abs(lam * slope) < 1e3 * eps * jnp.maximum(1.0, jnp.abs(c.value))
            ok = fin & (slope < 0) & (armijo | (tiny & (pgnorm(xt, gt) < 0.9 * c.pg)))
            # Safeguarded quadratic interpolation for the next trial step.
            curv = vt - c.value - lam * slope
            lq = -slope * lam * lam / (2.0 * jnp.where(curv > 0, curv, 1.0))
            lq = jnp.where(fin & (curv > 0), lq, 0.5 * lam)
            nxt = jnp.clip(lq, 0.1 * lam, 0.5 * lam)
            return jnp.where(ok, lam, nxt), xt, vt, gt, k + 1, ok

        lam, xt, vt, gt, _, ok = jax.lax.while_loop(
            ls_cond, ls_body, (lam0, x, c.value, g, jnp.zeros((), jnp.int32), jnp.bool_(False))
        )
        sk, yk = xt - x, gt - g
        sy = jnp.dot(sk, yk)
        good_pair = ok & (sy > eps * jnp.dot(yk, yk)) & (sy > 0)
        pushed = _push(mem, sk, jnp.where(good_pair, yk, sk))
        mem1 = jax.tree_util.tree_map(lambda a, b: jnp.where(good_pair, a, b), pushed, mem)
        # A failed line search: retry once with the memory discarded (projected steepest
        # descent); if that fails too there is nothing better within reach.
        reset = ~ok & (mem.k > 0)
        mem1 = jax.tree_util.tree_map(
            lambda a, b: jnp.where(reset, a, b), _empty_memory(mem.S.shape[0], n, dtype), mem1
        )
        x1 = jnp.where(ok, xt, x)
        v1 = jnp.where(ok, vt, c.value)
        g1 = jnp.where(ok, gt, g)
        pg1 = jnp.where(ok, pgnorm(xt, gt), c.pg)
        return _Carry(x1, v1, g1, pg1, mem1, c.it + 1, ~ok & ~reset)

    init = _Carry(
        x0, v0, g0, pgnorm(x0, g0), _empty_memory(memory, n, dtype),
        jnp.zeros((), jnp.int32), ~(jnp.isfinite(v0) & jnp.all(jnp.isfinite(g0))),
    )  # fmt: skip
    out = jax.lax.while_loop(cond, body, init)
    z = jnp.clip(out.x / s, lower, upper)
    gz = out.grad * s
    return InnerResult(
        z=z,
        value=out.value,
        grad_norm=out.pg,
        iterations=out.it,
        finite=jnp.isfinite(out.value) & jnp.all(jnp.isfinite(out.grad)),
        grad=gz,
        nu=bound_multipliers(z, gz, lower, upper),
    )


def hessian_diagonal_scale(nlp, z, mult, mu, floor: float):
    """$\\sqrt{\\max(|h|, \\text{floor})}$ per entry of z, $h$ the diagonal of the merit's
    stage-structured Hessian at `z` (`CollocationNLP.newton_system` without bound terms), or
    None for an NLP without that structure."""
    if not hasattr(nlp, "newton_system"):
        return None
    system = nlp.newton_system(z, mult, mu, bound_terms=False)
    hZ = jnp.diagonal(system.P, axis1=1, axis2=2)  # (M, n + m), stage order
    h = nlp.join(hZ, system.D)
    h = jnp.abs(h)
    h = jnp.where(jnp.isfinite(h), h, 1.0)
    return jnp.sqrt(jnp.maximum(h, floor))


class LBFGSB(eqx.Module):
    """L-BFGS-B on each augmented-Lagrangian subproblem, the bounds kept by the inner solver
    (module docstring).

    - `memory`: history length $m$; `max_steps`: iterations per subproblem; `max_linesearch`:
      backtracking steps per iteration;
    - `scaling`: the diagonal change of variables from the merit's stage-structured Hessian
      diagonal (ignored for an NLP without `newton_system`); `scaling_floor`: the smallest
      diagonal entry it uses (scaled units; keeps variables without curvature at scale 1).

    Its penalty defaults for `AugmentedLagrangian`: 10 at the start and a cap of 1e8, as
    `LBFGS` (a first-order method needs the multipliers to do most of the work; a start of 1e3
    was measured: fewer outer iterations on some catalogue problems, more inner ones on others).
    `AugmentedLagrangian()`'s default inner solver: it converges on all twelve problems of the
    test catalogue (tests/test_catalogue_cross.py), where `LBFGS()` stops short on four
    (benchmarks/catalogue_iterations.py).  Without `scaling` it converges on them too, with
    1.3-11x more inner iterations; `memory=20` needs up to 40 % fewer than 10."""

    memory: int = eqx.field(static=True, default=20)
    max_steps: int = eqx.field(static=True, default=2000)
    max_linesearch: int = eqx.field(static=True, default=30)
    scaling: bool = eqx.field(static=True, default=True)
    scaling_floor: float = eqx.field(static=True, default=1.0)

    uses_barrier: ClassVar[bool] = False
    #: The inner solver keeps the iterates in the box and returns the bound multipliers: the
    #: augmented Lagrangian leaves the bound terms out of its merit.
    keeps_bounds: ClassVar[bool] = True
    penalty_defaults: ClassVar[tuple[float, float]] = (10.0, 1e8)

    def __check_init__(self):
        check_positive(self, "memory", "max_steps", "max_linesearch", integer=True)
        check_positive(self, "scaling_floor")
        if not isinstance(self.scaling, bool):
            raise ValueError(f"LBFGSB.scaling must be True or False; got {self.scaling!r}")

    def prepare(self, nlp, z0):
        return jnp.clip(z0, nlp.lower, nlp.upper)

    def minimize(self, nlp, fun, z, tol, mult, mu, barrier, hold) -> InnerResult:
        scale = None
        if self.scaling:
            scale = hessian_diagonal_scale(nlp, z, mult, mu, self.scaling_floor)
        return lbfgsb_minimize(
            fun, z, nlp.lower, nlp.upper, tol, self.memory, self.max_steps, self.max_linesearch,
            scale=scale, hold=hold,
        )  # fmt: skip
