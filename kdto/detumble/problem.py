r"""The kinodynamic detumbling problem (paper Section 3, eqs. 21-31, Table 3) as a `kdto.OCP`.

Only the target's trajectory is optimized.  State $s = (p, \psi, v, \dot\psi)$ in $\Sigma_0$
(eq. 21), control $F = (f_l, \tau_l, f_r, \tau_r)$, the arms' wrenches at the grasp points.

- Dynamics: eq. 22 with the Euler maps of eqs. 23-25 (`kdto.detumble.target.state_derivative`).
- Boundary states: $s(0) = s_{ini}$, $s(T) = s_{fin}$ (eq. 26).
- Boxes (eqs. 27-28, Table 3): $|p_{x,y}| \le 0.6$ m, $0.2 \le p_z \le 0.6$ m, each Euler angle
  in $[-\pi, \pi]$, $|f| \le 30$ N and $|\tau| \le 10$ N m per component and arm.
- Objective (eq. 31), with $W = \mathrm{diag}(w_f E_3, w_t E_3)$ splitting the base-disturbance
  wrench of eq. 20 into force and torque:

  $$J = w_1 T + w_2\int_0^T F_{dis}^T W F_{dis}\,dt + w_3\int_0^T M_{J_g}\,dt
  + (w_F + \rho)\int_0^T |F_l|^2 + |F_r|^2\,dt.$$

  $w_F$ is the comparison objective of ref. [21] ("min-force", $w_2 = 0$, $w_F = 1$).  $\rho$
  (default $10^{-4}$) is a small control regularization, kdto's choice, for two reasons:
  (1) the internal (squeeze) wrench, which the objective does not see, is resolved as the
  minimum-norm split of the total wrench (among all $F$ with $G F = F_t$ the regularizer is
  smallest for $F = G^T(GG^T)^{-1}F_t$), so the arms never fight each other; (2) with $w_f = 0$
  the forces are otherwise free and a coarse grid optimum chatters and exploits the quadrature.
  It adds well under 0.1 % to the `paper-4.1` cost (measured; `benchmarks/RESULTS.md`).

Workspace.  Table 3's box approximates the workspace (the paper's words); this robot's S-R-S
arms reach a wrist-centre distance $|W_k - S_k| \le L_1 + L_2$ from the shoulder
(`kdto.detumble.robot.arm_reach`), and part of the box lies beyond it.  So the exact reach is a path
inequality, $|W_k(p, R) - S_k| \le \eta\,(L_1 + L_2)$ for both arms at every collocation
point, $\eta$ = `reach_fraction` (default 0.9, which keeps the elbow at least 52 deg from
straight); `DetumbleConfig(reach_limit=False)` drops it (the box alone, as in the paper).

The Euler map is singular at $\beta = \pm\pi/2$ ($\det N = -\cos\beta$), so $|\beta|$ is bounded
by $\pi/2 - $ `beta_margin` (default 0.35 rad, i.e. $|\beta| \le 1.22$); every plan reports
its smallest $\cos\beta$.  `attitude="quaternion"` uses the singularity-free state
$(p, q, v, \omega)$ instead (13 states; the angle boxes are dropped, the quaternion's
components get a loose box of +-1.5).

Manipulability ($w_3 \ne 0$).  $M_{J_g} = -\sqrt{\det(J_g J_g^T)}$ (eq. 30) needs the joint
angles that the closed chain implies.  They are not chosen by the optimizer: with
`joints=True` the 14 joint angles are extra *states* with fixed initial value $q_{ini}$ and the
closed-loop inverse kinematics of eq. 18,

$$\dot\Theta^{(k)} = (J_m^{(k)})^+\left(G_k^T\dot x_t + K_c\, e_k(\Theta, s)\right),$$

($e_k$ the closure error of eq. 14, $K_c$ = `closure_gain`), so collocation integrates eq. 18
along the nodes, the feedback is the closure correction, and $q(t)$ is a differentiable function
of the target trajectory (its defects pin it down; it has no freedom of its own).  The paper
does not give $M_{J_g}$ a unit; `manip_scale` $m_s$ is one ($w_3\int M_{J_g}/m_s\,dt$, default
1: the raw value).  Beware that the term is negative, so a large $w_3/m_s$ rewards a longer
manoeuvre; `kdto.detumble.scenarios` (`paper-4.2`) says which unit it uses and why.
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from kdto import Guess
from kdto.detumble import robot as rb
from kdto.detumble import rotations as rot
from kdto.detumble import target as tgt
from kdto.detumble.robot import RobotModel
from kdto.ocp import OCP

__all__ = [
    "DetumbleParams",
    "DetumbleConfig",
    "make_params",
    "detumble_ocp",
    "lower_bound",
    "angular_momentum_change",
    "time_guess",
    "default_guess",
    "split_state",
    "euler_states",
    "TERM_NAMES",
    "term_integrands",
]

TERM_NAMES = ("time", "disturbance", "singularity", "force", "regularization")


class DetumbleParams(eqx.Module):
    """Traced parameters of the detumbling problem (batch them with `vmap`).

    - `robot`: the `RobotModel` (base, arms, target mass properties and grasp points).
    - `s_ini`, `s_fin` (12,): boundary states (p, psi, v, psidot) of eq. 26, m / rad / s.
    - `q_ini` (14,): the arms' joint angles at t = 0 (rad); by default (`make_params`) the
      configuration that closes the chain on `s_ini`'s pose (`kdto.detumble.robot.closing_configuration`;
      the MJCF keyframe for the paper's initial pose).
    - `w1, w2, w3`: weights of time, base disturbance and manipulability (eq. 31); `wf, wt`:
      force and torque weights inside $W$; `w_force`: the min-force term of ref. [21];
      `rho`: the regularization (see the module docstring).
    - `pos_lo`, `pos_hi` (3,), `angle_max` (3,): state boxes (eq. 27); `beta_margin`: keeps
      $|\\beta| \\le \\pi/2 - $ margin.
    - `f_max`, `tau_max` (3,): per-component, per-arm limits (eq. 28).
    - `T_min`, `T_max`: final-time bounds (s).
    - `reach_fraction`: $\\eta$ of the workspace constraint (module docstring).
    - `manip_scale`: the manipulability's unit in eq. 31, $w_3 \\int M_{J_g} / m_s\\,dt$; 1
      is the paper's raw $M_{J_g}$; `make_params(manip_scale="initial")` takes $m_s$ = the
      manipulability at `q_ini`, so the term is dimensionless (see the module docstring).
    """

    robot: RobotModel
    s_ini: Float[Array, "12"]
    s_fin: Float[Array, "12"]
    q_ini: Float[Array, "14"]
    w1: Float[Array, ""]
    w2: Float[Array, ""]
    w3: Float[Array, ""]
    wf: Float[Array, ""]
    wt: Float[Array, ""]
    w_force: Float[Array, ""]
    rho: Float[Array, ""]
    pos_lo: Float[Array, "3"]
    pos_hi: Float[Array, "3"]
    angle_max: Float[Array, "3"]
    beta_margin: Float[Array, ""]
    f_max: Float[Array, "3"]
    tau_max: Float[Array, "3"]
    T_min: Float[Array, ""]
    T_max: Float[Array, ""]
    reach_fraction: Float[Array, ""]
    manip_scale: Float[Array, ""]


def make_params(
    robot: RobotModel,
    s_ini,
    s_fin=(0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    *,
    q_ini=None,
    w1=1.0,
    w2=1.0,
    w3=0.0,
    wf=0.0,
    wt=1.0,
    w_force=0.0,
    rho=1e-4,
    pos_lo=(-0.6, -0.6, 0.2),
    pos_hi=(0.6, 0.6, 0.6),
    angle_max=(math.pi, math.pi, math.pi),
    beta_margin=0.35,
    f_max=(30.0, 30.0, 30.0),
    tau_max=(10.0, 10.0, 10.0),
    T_min=0.5,
    T_max=60.0,
    reach_fraction=0.9,
    manip_scale=1.0,
) -> DetumbleParams:
    """Parameters with Table 3's bounds and the paper's Section 4.1 weights as defaults.

    Checked here (a `ValueError` names the field): shapes, finite values, positive masses and
    limits, `pos_lo <= pos_hi`, `0 < T_min <= T_max`, `0 < reach_fraction <= 1`, and `s_ini` /
    `s_fin` inside the boxes and within the arms' reach, `manip_scale > 0` (or "initial").
    """
    dtype = robot.base_mass.dtype
    a = lambda v: jnp.asarray(v, dtype)
    vals = dict(
        s_ini=s_ini, s_fin=s_fin, w1=w1, w2=w2, w3=w3, wf=wf, wt=wt, w_force=w_force, rho=rho,
        pos_lo=pos_lo, pos_hi=pos_hi, angle_max=angle_max, beta_margin=beta_margin,
        f_max=f_max, tau_max=tau_max, T_min=T_min, T_max=T_max, reach_fraction=reach_fraction,
    )  # fmt: skip
    shapes = dict(
        s_ini=(12,), s_fin=(12,), pos_lo=(3,), pos_hi=(3,), angle_max=(3,), f_max=(3,), tau_max=(3,)
    )
    for k, v in vals.items():
        arr = np.asarray(v, dtype=np.float64)
        if arr.shape != shapes.get(k, ()):
            raise ValueError(
                f"detumble parameter '{k}' must have shape {shapes.get(k, ())}; got {arr.shape}"
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"detumble parameter '{k}' must be finite; got {arr.tolist()}")
    for k in ("w1", "w2", "w3", "wf", "wt", "w_force", "rho"):
        if vals[k] < 0:
            raise ValueError(f"detumble weight '{k}' must be >= 0; got {vals[k]}")
    if vals["w1"] <= 0:
        raise ValueError("detumble weight 'w1' must be > 0 (otherwise the time is unbounded)")
    for k in ("f_max", "tau_max", "angle_max"):
        if np.any(np.asarray(vals[k]) <= 0):
            raise ValueError(f"detumble parameter '{k}' must be positive")
    if not 0 <= vals["beta_margin"] < math.pi / 2:
        raise ValueError("detumble parameter 'beta_margin' must be in [0, pi/2)")
    if np.any(np.asarray(pos_lo) > np.asarray(pos_hi)):
        raise ValueError(f"detumble bounds: pos_lo > pos_hi ({pos_lo} > {pos_hi})")
    if not 0 < reach_fraction <= 1:
        raise ValueError(
            f"detumble parameter 'reach_fraction' must be in (0, 1]; got {reach_fraction}"
        )
    if not 0 < T_min <= T_max:
        raise ValueError(f"detumble bounds: need 0 < T_min <= T_max; got ({T_min}, {T_max})")
    for name in ("s_ini", "s_fin"):
        s = np.asarray(vals[name], dtype=np.float64)
        lo = np.asarray(pos_lo, dtype=np.float64)
        hi = np.asarray(pos_hi, dtype=np.float64)
        bmax = np.minimum(np.asarray(angle_max), [math.inf, math.pi / 2 - beta_margin, math.inf])
        if np.any(s[:3] < lo) or np.any(s[:3] > hi):
            raise ValueError(
                f"detumble '{name}' position {s[:3].tolist()} lies outside [{lo.tolist()}, {hi.tolist()}]"
            )
        if np.any(np.abs(s[3:6]) > bmax):
            raise ValueError(
                f"detumble '{name}' Euler angles {s[3:6].tolist()} exceed the bounds {bmax.tolist()}"
            )
        ratio = np.asarray(reach_ratios(robot, jnp.asarray(s, dtype)))
        if np.any(ratio > reach_fraction):
            raise ValueError(
                f"detumble '{name}' pose is beyond the arms' reach: |W - S| / (L1 + L2) = "
                f"{np.round(ratio, 4).tolist()} > reach_fraction = {reach_fraction}"
            )
    for what, m in (("target", robot.target.mass), ("base", robot.base_mass)):
        if not float(m) > 0:
            raise ValueError(f"{what} mass must be positive; got {float(m)}")
    if q_ini is None:
        s0 = jnp.asarray(vals["s_ini"], dtype)
        close = lambda q: float(jnp.max(jnp.abs(_closure_residual(robot, q, s0))))
        # The keyframe itself where it closes the chain (the paper's initial pose), exactly.
        q_ini = robot.q_initial
        residual = close(q_ini)
        if residual > 1e-12:
            q_ini = _closing_configuration(robot, s0)
            residual = close(q_ini)
        # 1e-9 in float64; a few hundred ulps in float32 (x64 off), where 1e-9 is unreachable.
        if not residual <= max(1e-9, 100 * float(jnp.finfo(s0.dtype).eps)):
            raise ValueError(
                f"detumble 's_ini': the arms cannot be closed on its pose (closure residual "
                f"{residual:.2e} after inverse kinematics from the keyframe); pass q_ini"
            )
    if np.shape(q_ini) != (robot.num_joints,):
        raise ValueError(f"q_ini must have shape ({robot.num_joints},)")
    if isinstance(manip_scale, str):
        if manip_scale != "initial":
            raise ValueError(
                f"detumble 'manip_scale' must be a number or 'initial'; got {manip_scale!r}"
            )
        manip_scale = float(_manipulability(robot, jnp.asarray(q_ini, dtype)))
    if not (np.isfinite(manip_scale) and manip_scale > 0):
        raise ValueError(
            f"detumble parameter 'manip_scale' must be finite and > 0; got {manip_scale}"
        )
    vals["manip_scale"] = manip_scale
    return DetumbleParams(robot=robot, q_ini=a(q_ini), **{k: a(v) for k, v in vals.items()})


# Build-time checks run these once per parameter set: jitted (an eager scan compiles per call).
_closing_configuration = jax.jit(rb.closing_configuration)
_closure_residual = jax.jit(rb.closure_residual)
_manipulability = jax.jit(rb.manipulability)
reach_ratios = jax.jit(
    lambda robot, s: rb.reach_ratios(robot, s[:3], rot.euler_zyx_to_matrix(s[3:6]))
)


class DetumbleConfig(eqx.Module):
    """Static choices (changing one builds a different OCP).

    - `attitude`: `"euler"` (the paper's state, default) or `"quaternion"`.
    - `joints`: collocate the joint angles (needed for $w_3 \\ne 0$; see the module docstring).
    - `closure_gain`: $K_c$ (1/s) of the closure feedback; `pinv_damping`: damping of $J_m^+$
      (0: the Moore-Penrose pseudoinverse of eq. 18).
    - `reach_limit`: impose the arms' reach as a path inequality (module docstring).
    """

    attitude: str = eqx.field(static=True, default="euler")
    joints: bool = eqx.field(static=True, default=False)
    closure_gain: float = eqx.field(static=True, default=5.0)
    pinv_damping: float = eqx.field(static=True, default=1e-4)
    reach_limit: bool = eqx.field(static=True, default=True)

    def __check_init__(self):
        if self.attitude not in ("euler", "quaternion"):
            raise ValueError(f"attitude must be 'euler' or 'quaternion'; got {self.attitude!r}")

    @property
    def num_target_states(self) -> int:
        return 12 if self.attitude == "euler" else 13

    @property
    def num_states(self) -> int:
        return self.num_target_states + (14 if self.joints else 0)


def split_state(config: DetumbleConfig, x):
    """(p, R, v, omega, q or None) from an OCP state of either attitude form."""
    if config.attitude == "euler":
        psi, psid = x[3:6], x[9:12]
        R = rot.euler_zyx_to_matrix(psi)
        omega = rot.angular_velocity(psi, psid)
        v = x[6:9]
    else:
        R = rot.quat_to_matrix(x[3:7])
        v, omega = x[7:10], x[10:13]
    q = x[config.num_target_states :] if config.joints else None
    return x[:3], R, v, omega, q


def euler_states(config: DetumbleConfig, X) -> Array:
    """Target states (..., 12) in the paper's (p, psi, v, psidot) form."""
    if config.attitude == "euler":
        return X[..., :12]
    flat = X.reshape(-1, X.shape[-1])[:, :13]
    return jax.vmap(tgt.quat_to_euler_state)(flat).reshape(X.shape[:-1] + (12,))


def _target_state(config: DetumbleConfig, s12):
    return s12 if config.attitude == "euler" else tgt.euler_to_quat_state(s12)


def _clik(config: DetumbleConfig, p: DetumbleParams, pos, R, v, omega, q):
    """Closed-loop eq. 18: q' = J_m^+ (G_k^T xdot_t + K_c e_k)."""
    model = p.robot
    r = tgt.grasp_vectors(model.target, R)
    xt = jnp.concatenate([v, omega])
    pos_ee, R_ee = rb.end_effector_poses(model, q)
    R_des = jnp.einsum("ij,kjl->kil", R, model.grasp_rot)
    pos_des = pos + r
    tw = jnp.stack(
        [
            tgt.grasp_matrix(r[k]).T @ xt
            + config.closure_gain * rb.pose_error(pos_ee[k], R_ee[k], pos_des[k], R_des[k])
            for k in range(2)
        ]
    )
    return rb.joint_rates(model, q, tw, config.pinv_damping)


def _terms(config: DetumbleConfig, x, u, p: DetumbleParams):
    pos, R, _, _, q = split_state(config, x)
    F_t = tgt.total_wrench(p.robot.target, R, u)
    Fd = tgt.disturbance_wrench(pos, F_t)
    dis = p.wf * jnp.dot(Fd[:3], Fd[:3]) + p.wt * jnp.dot(Fd[3:], Fd[3:])
    force = jnp.dot(u, u)
    sing = (
        -rb.manipulability(p.robot, q) / p.manip_scale if config.joints else jnp.zeros((), x.dtype)
    )
    return dis, sing, force


def term_integrands(config: DetumbleConfig):
    """Running integrands of each objective term, weights included (for re-evaluation)."""
    return {
        "disturbance": lambda t, x, u, p: p.w2 * _terms(config, x, u, p)[0],
        "singularity": lambda t, x, u, p: p.w3 * _terms(config, x, u, p)[1],
        "force": lambda t, x, u, p: p.w_force * _terms(config, x, u, p)[2],
        "regularization": lambda t, x, u, p: p.rho * _terms(config, x, u, p)[2],
    }


def detumble_ocp(config: DetumbleConfig | None = None) -> OCP:
    """The OCP of eq. 31 for parameters `DetumbleParams` (all values come from `p`).

    Memoized per config: the same callables come back, so every scenario with this config
    reuses one compiled solver."""
    return _detumble_ocp(config or DetumbleConfig())


@functools.cache
def _detumble_ocp(config: DetumbleConfig) -> OCP:
    nt = config.num_target_states
    nq = 14 if config.joints else 0

    def dynamics(t, x, u, p: DetumbleParams):
        if config.attitude == "euler":
            sd = tgt.state_derivative(p.robot.target, x[:12], u)
        else:
            sd = tgt.state_derivative_quat(p.robot.target, x[:13], u)
        if not config.joints:
            return sd
        pos, R, v, omega, q = split_state(config, x)
        return jnp.concatenate([sd, _clik(config, p, pos, R, v, omega, q)])

    def running_cost(t, x, u, p: DetumbleParams):
        dis, sing, force = _terms(config, x, u, p)
        return p.w2 * dis + p.w3 * sing + (p.w_force + p.rho) * force

    def terminal_cost(T, x0, xT, p: DetumbleParams):
        return p.w1 * T

    def x0(p: DetumbleParams):
        s = _target_state(config, p.s_ini)
        return jnp.concatenate([s, p.q_ini]) if config.joints else s

    def xT(p: DetumbleParams):
        s = _target_state(config, p.s_fin)
        return jnp.concatenate([s, jnp.zeros(nq, s.dtype)]) if config.joints else s

    def state_bounds(p: DetumbleParams):
        inf = jnp.full(3, jnp.inf, p.pos_lo.dtype)
        if config.attitude == "euler":
            amax = jnp.minimum(
                p.angle_max, jnp.stack([jnp.inf, jnp.pi / 2 - p.beta_margin, jnp.inf])
            )
            lo = jnp.concatenate([p.pos_lo, -amax, -inf, -inf])
            hi = jnp.concatenate([p.pos_hi, amax, inf, inf])
        else:
            # A loose box: the dynamics conserve |q| = 1, and a +-1 box held w ~ 1 against its
            # bound (the interior point then converged only linearly).
            one = jnp.full(4, 1.5, p.pos_lo.dtype)
            lo = jnp.concatenate([p.pos_lo, -one, -inf, -inf])
            hi = jnp.concatenate([p.pos_hi, one, inf, inf])
        if config.joints:
            qlim = jnp.full(nq, 2 * jnp.pi, lo.dtype)
            lo, hi = jnp.concatenate([lo, -qlim]), jnp.concatenate([hi, qlim])
        return lo, hi

    def control_bounds(p: DetumbleParams):
        hi = jnp.concatenate([p.f_max, p.tau_max, p.f_max, p.tau_max])
        return -hi, hi

    def reach(t, x, u, p: DetumbleParams):
        pos, R, _, _, _ = split_state(config, x)
        return rb.reach_ratios(p.robot, pos, R) ** 2 - p.reach_fraction**2

    return OCP(
        dynamics=dynamics,
        running_cost=running_cost,
        terminal_cost=terminal_cost,
        x0=x0,
        xT=xT,
        xT_fixed=(True,) * nt + (False,) * nq,
        state_bounds=state_bounds,
        control_bounds=control_bounds,
        path_constraints=reach if config.reach_limit else None,
        time_bounds=lambda p: (p.T_min, p.T_max),
        num_states=nt + nq,
        num_controls=12,
    )


def angular_momentum_change(p: DetumbleParams) -> Float[Array, "3"]:
    r"""$L(0) - L(T)$: the target's angular momentum about the base CoM that the disturbance
    torque must carry away, $\int_0^T \tau_{dis}\,dt$ (from eq. 20 with $\Sigma_0$ inertial)."""
    t = p.robot.target
    return tgt.angular_momentum(t, p.s_ini) - tgt.angular_momentum(t, p.s_fin)


def lower_bound(p: DetumbleParams) -> Float[Array, ""]:
    r"""A continuous-time lower bound on eq. 31 when $w_3 = 0$: by Cauchy-Schwarz
    $\int|\tau_{dis}|^2 dt \ge |\Delta L|^2 / T$, so $J \ge w_1 T + w_2 w_t |\Delta L|^2 / T
    \ge 2\sqrt{w_1 w_2 w_t}\,|\Delta L|$ (8.944 for `paper-4.1`).  Returns $-\infty$ when
    $w_3 \ne 0$ (the manipulability term is negative)."""
    dl = jnp.linalg.norm(angular_momentum_change(p))
    b = 2.0 * jnp.sqrt(p.w1 * p.w2 * p.wt) * dl
    return jnp.where(p.w3 == 0, b, -jnp.inf)


def time_guess(p: DetumbleParams) -> Float[Array, ""]:
    r"""A starting final time: the minimizer $|\Delta L|\sqrt{w_2 w_t / w_1}$ of the bound when
    the disturbance term is on; otherwise the minimizer of $w_1 T + (w_F+\rho) m^2 |\Delta v|^2 /
    (2T)$ (a constant-deceleration estimate of the force term); clipped to the time bounds."""
    dl = jnp.linalg.norm(angular_momentum_change(p))
    t_dis = dl * jnp.sqrt(p.w2 * p.wt / p.w1)
    m = p.robot.target.mass
    dv = jnp.linalg.norm(p.s_ini[6:9] - p.s_fin[6:9])
    dp = jnp.linalg.norm(p.s_ini[:3] - p.s_fin[:3])
    t_force = jnp.sqrt((p.w_force + p.rho) * m**2 * (dv**2 + dp**2) / (2 * p.w1))
    T = jnp.where(p.w2 * p.wt > 0, t_dis, t_force)
    T = jnp.where(T > 0, T, 5.0)
    return jnp.clip(T, jnp.maximum(p.T_min, 1.0), p.T_max)


def default_guess(p: DetumbleParams) -> Guess:
    """Boundary states interpolated linearly, zero controls, `time_guess` (works under vmap)."""
    return Guess(T=time_guess(p))
