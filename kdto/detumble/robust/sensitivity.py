r"""How much residual velocity a plan leaves on a target of other mass properties, and its
gradient with respect to them (issue 23): which parameter the plan is most sensitive to.

**The proxy.**  The residual velocity of a plan executed in MJX is not a practical `jax.grad`
target (thousands of constrained RK4 steps, the arms' feedback).  Its open-loop core is: the
planned grasp wrenches $F(t)$ (`PlanRecord.controls`, in $\Sigma_0$, linear between the
record's samples, as the controller's feedforward), applied to a free rigid body with the
true mass properties $\theta = (m, I_{xx}, I_{yy}, I_{zz}, I_{xy}, I_{xz}, I_{yz}, c_x, c_y,
c_z)$ (inertia about its own centre of mass and centre-of-mass offset $c$ from the nominal
one, target frame), from the plan's initial state, $\Sigma_0$ inertial (the planner's
assumption).  With $R$ the attitude, $x$ the true centre of mass and $r_k$ the grasp points
(from the nominal centre of mass $P$):

$$m\dot v = \sum_k f_k, \qquad {}^0I\dot\omega + \omega\times{}^0I\omega = \sum_k \tau_k +
R(r_k - c)\times f_k, \qquad {}^0I = R\,I R^T,$$

integrated by RK4 on the record's sample grid (F at a step's midpoint = the mean of its ends:
exact for the linear interpolant).  The residual is the twist of $P$ at the plan's end,
$\omega(T)$ and $v_P(T) = v(T) - \omega(T)\times R(T)c$, and its norms
$|\omega(T)|$, $|v_P(T)|$.  For the nominal $\theta_0$ it is the plan's own accuracy (~0); it
is what the plan leaves when nothing corrects it (`Gains(bandwidth_hz=0)` in MJX: feedforward
only), not what the tracking controller leaves.

**Sensitivities.**  (1) The Jacobian $J = \partial(\omega(T), v_P(T))/\partial\theta$ at
$\theta_0$ (`jax.jacfwd`): to first order $\omega(T) \approx J_\omega\,\delta\theta$, and since
the residual is ~0 there, the norm's own gradient is not informative; a parameter's
*sensitivity* is $|J_{\omega,i}|\,\sigma_i$, the residual angular velocity that a change of
one uncertainty scale $\sigma_i$ of it causes ($\sigma$: `Uncertainty` - mass $\epsilon_m m_0$,
moments $\epsilon_I I_{ii}$, products $\epsilon_I\,\mathrm{tr}(I)/3$, centre of mass
$\epsilon_c$).  (2) `jax.grad` of $|\omega(T)|$ (and $|v_P(T)|$) at a perturbed target,
where the norm is differentiable; `finite_difference` checks both by central differences.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from kdto.detumble import rotations as rot
from kdto.detumble.robust.samples import TargetSamples, Uncertainty

__all__ = [
    "PARAMETERS",
    "Sensitivity",
    "theta",
    "mass_properties",
    "parameter_scales",
    "rigid_residual",
    "residual_norms",
    "residual_sensitivity",
    "finite_difference",
]

PARAMETERS = ("mass", "Ixx", "Iyy", "Izz", "Ixy", "Ixz", "Iyz", "com_x", "com_y", "com_z")


def theta(mass, inertia, com=None) -> jax.Array:
    """The 10 parameters of the module docstring (`PARAMETERS`) as one vector."""
    I = jnp.asarray(inertia)
    c = jnp.zeros(3, I.dtype) if com is None else jnp.asarray(com, I.dtype)
    return jnp.concatenate([jnp.atleast_1d(jnp.asarray(mass, I.dtype)), jnp.diag(I),
                            jnp.stack([I[0, 1], I[0, 2], I[1, 2]]), c])  # fmt: skip


def mass_properties(th):
    """(mass, inertia (3, 3), com (3,)) of a parameter vector."""
    th = jnp.asarray(th)
    xx, yy, zz, xy, xz, yz = th[1:7]
    I = jnp.stack([jnp.stack([xx, xy, xz]), jnp.stack([xy, yy, yz]), jnp.stack([xz, yz, zz])])
    return th[0], I, th[7:10]


def parameter_scales(nominal, uncertainty: Uncertainty | float = 0.2) -> np.ndarray:
    """$\\sigma$ (10,) of the module docstring for a nominal `TargetParams`."""
    u = uncertainty if isinstance(uncertainty, Uncertainty) else Uncertainty.level(uncertainty)
    d = np.diag(np.asarray(nominal.inertia, dtype=float))
    return np.concatenate([[u.mass * float(nominal.mass)], u.inertia * d,
                           np.full(3, u.inertia * d.mean()), np.full(3, u.com)])  # fmt: skip


def _derivative(th, grasp, y, F):
    m, I, c = mass_properties(th)
    q, v, om = y[3:7], y[7:10], y[10:13]
    R = rot.quat_to_matrix(q)
    f = F[0:3] + F[6:9]
    r = (grasp - c) @ R.T  # grasp points from the true centre of mass, Sigma_0
    tau = F[3:6] + F[9:12] + jnp.cross(r[0], F[0:3]) + jnp.cross(r[1], F[6:9])
    Iw = R @ I @ R.T
    omd = jnp.linalg.solve(Iw, tau - jnp.cross(om, Iw @ om))
    qd = rot.quat_derivative(q, om) + (1.0 - jnp.sum(q * q)) * q
    return jnp.concatenate([v, qd, f / m, omd])


def rigid_residual(th, s_ini, t, F, grasp_points):
    """$(\\omega(T), v_P(T))$ of the proxy (module docstring): parameters `th` (10,), the
    plan's initial state `s_ini` (12,: p, psi, v, psidot of P), sample times `t` (K,) and
    wrenches `F` (K, 12), the nominal grasp points (2, 3).  Pure, differentiable in `th`."""
    th = jnp.asarray(th)
    s = jnp.asarray(s_ini, th.dtype)
    t, F = jnp.asarray(t, th.dtype), jnp.asarray(F, th.dtype)
    grasp = jnp.asarray(grasp_points, th.dtype)
    _, _, c = mass_properties(th)
    R0 = rot.euler_zyx_to_matrix(s[3:6])
    om0 = rot.angular_velocity(s[3:6], s[9:12])
    rc = R0 @ c
    y0 = jnp.concatenate([s[:3] + rc, rot.euler_zyx_to_quat(s[3:6]), s[6:9] + jnp.cross(om0, rc),
                          om0])  # fmt: skip
    f = lambda y, Fi: _derivative(th, grasp, y, Fi)

    def step(y, i):
        h = t[i + 1] - t[i]
        Fa, Fb = F[i], F[i + 1]
        Fm = 0.5 * (Fa + Fb)
        k1 = f(y, Fa)
        k2 = f(y + 0.5 * h * k1, Fm)
        k3 = f(y + 0.5 * h * k2, Fm)
        k4 = f(y + h * k3, Fb)
        return y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), None

    y, _ = jax.lax.scan(step, y0, jnp.arange(t.shape[0] - 1))
    om = y[10:13]
    vP = y[7:10] - jnp.cross(om, rot.quat_to_matrix(y[3:7]) @ c)
    return om, vP


def residual_norms(th, s_ini, t, F, grasp_points):
    """$(|\\omega(T)|, |v_P(T)|)$ of `rigid_residual`."""
    om, v = rigid_residual(th, s_ini, t, F, grasp_points)
    return jnp.linalg.norm(om), jnp.linalg.norm(v)


_jac = jax.jit(jax.jacfwd(lambda *a: jnp.concatenate(rigid_residual(*a))))
_val_grad_w = jax.jit(jax.value_and_grad(lambda *a: residual_norms(*a)[0]))
_val_grad_v = jax.jit(jax.value_and_grad(lambda *a: residual_norms(*a)[1]))


def finite_difference(f, th, scales, rel_step: float = 1e-4) -> np.ndarray:
    """Central differences of a scalar (or vector) function `f` of the parameters, step
    `rel_step` times each parameter's scale: (10,) (or (out, 10))."""
    th = np.asarray(th, dtype=float)
    f = jax.jit(f)  # one compile for the 2 x 10 evaluations
    cols = []
    for i in range(th.size):
        h = rel_step * float(scales[i])
        e = np.zeros_like(th)
        e[i] = h
        cols.append(
            (np.asarray(f(jnp.asarray(th + e))) - np.asarray(f(jnp.asarray(th - e)))) / (2 * h)
        )
    return np.stack(cols, axis=-1)


class Sensitivity(eqx.Module):
    """`residual_sensitivity`'s result (numpy; parameters in the order of `PARAMETERS`).

    - `theta0`, `scale` (10,): nominal parameters and their uncertainty scales $\\sigma$.
    - `residual0` (6,): $(\\omega(T), v_P(T))$ at the nominal (the plan's own accuracy).
    - `jacobian` (6, 10): $\\partial(\\omega(T), v_P(T))/\\partial\\theta$ at the nominal.
    - `angular`, `linear` (10,): $|J_{\\omega,i}|\\sigma_i$ and $|J_{v,i}|\\sigma_i$ (rad/s, m/s).
    - `theta_true`, `value` (2,): a perturbed target's parameters and $(|\\omega(T)|,
      |v_P(T)|)$ there; `grad_angular`, `grad_linear` (10,): `jax.grad` of each there;
      `fd_angular`, `fd_linear` (10,): central finite differences of the same.
    """

    theta0: np.ndarray
    scale: np.ndarray
    residual0: np.ndarray
    jacobian: np.ndarray
    angular: np.ndarray
    linear: np.ndarray
    theta_true: np.ndarray
    value: np.ndarray
    grad_angular: np.ndarray
    grad_linear: np.ndarray
    fd_angular: np.ndarray
    fd_linear: np.ndarray

    @property
    def most_sensitive(self) -> str:
        """The parameter whose one-scale change leaves the largest residual angular velocity."""
        return PARAMETERS[int(np.argmax(self.angular))]

    def as_dict(self) -> dict:
        named = lambda a: {k: float(v) for k, v in zip(PARAMETERS, np.asarray(a), strict=True)}
        rel = lambda g, fd: float(np.max(np.abs(g - fd)) / max(np.max(np.abs(fd)), 1e-300))
        return {
            "parameters": list(PARAMETERS),
            "scale": named(self.scale),
            "nominal_residual": {"angular_rad_s": float(np.linalg.norm(self.residual0[:3])),
                                 "linear_m_s": float(np.linalg.norm(self.residual0[3:]))},
            "angular_per_scale_rad_s": named(self.angular),
            "linear_per_scale_m_s": named(self.linear),
            "most_sensitive_angular": self.most_sensitive,
            "most_sensitive_linear": PARAMETERS[int(np.argmax(self.linear))],
            "perturbed_target": {
                "theta": named(self.theta_true),
                "residual_angular_rad_s": float(self.value[0]),
                "residual_linear_m_s": float(self.value[1]),
                "grad_angular": named(self.grad_angular),
                "grad_linear": named(self.grad_linear),
                "fd_max_relative_error_angular": rel(self.grad_angular, self.fd_angular),
                "fd_max_relative_error_linear": rel(self.grad_linear, self.fd_linear),
            },
        }  # fmt: skip


def residual_sensitivity(
    rec, nominal, truth: TargetSamples | None = None, uncertainty=0.2, rel_step: float = 1e-4
) -> Sensitivity:
    """Sensitivities of the proxy residual (module docstring) of plan `rec` (a `PlanRecord`:
    `t`, `controls`, `s_ini`), planned for `nominal` (`TargetParams`), at the nominal and at
    `truth` (one target; default the nominal scaled by 1 + `uncertainty` in mass and inertia),
    with finite-difference checks of the gradients."""
    sc = parameter_scales(nominal, uncertainty)
    th0 = theta(nominal.mass, nominal.inertia)
    args = (jnp.asarray(rec.s_ini, float), jnp.asarray(rec.t, float),
            jnp.asarray(rec.controls, float), jnp.asarray(nominal.grasp_points, float))  # fmt: skip
    J = np.asarray(_jac(th0, *args))
    r0 = np.concatenate([np.asarray(a) for a in rigid_residual(th0, *args)])
    if truth is None:
        u = uncertainty if isinstance(uncertainty, Uncertainty) else Uncertainty.level(uncertainty)
        tht = theta(nominal.mass * (1 + u.mass), nominal.inertia * (1 + u.inertia))
    else:
        tht = theta(truth.mass, truth.inertia, truth.com)
    (w, gw), (v, gv) = _val_grad_w(tht, *args), _val_grad_v(tht, *args)
    fdw = finite_difference(lambda th: residual_norms(th, *args)[0], tht, sc, rel_step)
    fdv = finite_difference(lambda th: residual_norms(th, *args)[1], tht, sc, rel_step)
    return Sensitivity(
        theta0=np.asarray(th0), scale=sc, residual0=r0, jacobian=J,
        angular=np.linalg.norm(J[:3], axis=0) * sc, linear=np.linalg.norm(J[3:], axis=0) * sc,
        theta_true=np.asarray(tht), value=np.array([float(w), float(v)]),
        grad_angular=np.asarray(gw), grad_linear=np.asarray(gv), fd_angular=fdw, fd_linear=fdv,
    )  # fmt: skip
