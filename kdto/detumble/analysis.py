r"""What a detumbling plan implies for the whole robot (paper Sections 2-4), and its checks.

Given a solved `kdto.detumble.problem` OCP, `analyze` computes on a dense time grid (the solution's own
interpolant, `per_segment` samples per segment):

- the target trajectory and the arms' wrenches; the tool-tip poses and twists (eqs. 14-16);
- the joint angles by integrating eq. 18 along the dense grid with a closure correction: a Heun
  predictor $q_{j+1} = q_j + \tfrac{\Delta t}{2}(\dot q_j + \dot q_{j+1})$ with
  $\dot q = J_m^+\dot x_e$, then Newton steps $q \leftarrow q + J_m^+ e(q)$ on the closure error
  $e$ of eq. 14 (minimum-norm, so no self-motion is added); joint rates and accelerations by
  eq. 18; the closure residual left over;
- the base-disturbance wrench (eq. 20) and the manipulability (eq. 30);
- the base's position and attitude predicted two ways: (a) from the conservation of the whole
  system's momentum (base + arms + target: eq. 6 with the target's momentum added) along the
  planned joint and target motion, starting from a base at rest; (b) from the base's rigid-body
  response to the disturbance wrench alone (mass and inertia of the base only);
- the base-disturbance metric $M_d = w_p|\delta p| + w_o|\delta o|$ (eq. 32) of both, $\delta o$
  the base's z-y-x Euler angles at the end, and the base's residual angular velocity (the total
  angular momentum cannot be removed: the grasped system keeps turning);
- a continuous-time re-evaluation (`kdto.evaluate_continuous`): every objective term
  by adaptive quadrature on the re-simulated target under the interpolated controls.

Conventions: the planner treats $\Sigma_0$ as inertial; (a) and the MJX simulation do not.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from kdto import ContinuousEvaluation, Solution, evaluate_continuous
from kdto.detumble import problem as dt
from kdto.detumble import robot as rb
from kdto.detumble import rotations as rot
from kdto.detumble import target as tgt
from kdto.ocp import OCP

__all__ = [
    "BaseResponse",
    "PlanAnalysis",
    "analyze",
    "dense_times",
    "disturbance_metric",
    "target_motion",
]


class BaseResponse(eqx.Module):
    """The base's motion in the inertial frame (which coincides with $\\Sigma_0$ at t = 0):
    `position` (K, 3) m, `euler` (K, 3) z-y-x angles rad, `quat` (K, 4), `twist` (K, 6) the base
    twist (linear, angular) in base coordinates, `angle` (K,) rotation angle rad."""

    position: Float[Array, "K 3"]
    euler: Float[Array, "K 3"]
    quat: Float[Array, "K 4"]
    twist: Float[Array, "K 6"]
    angle: Float[Array, " K"]


class PlanAnalysis(eqx.Module):
    """Dense-grid consequences of one plan (unbatched; `vmap` for a batch).  See the module
    docstring; shapes use K dense samples."""

    t: Float[Array, " K"]
    states: Float[Array, "K 12"]
    controls: Float[Array, "K 12"]
    ee_position: Float[Array, "K 2 3"]
    ee_twist: Float[Array, "K 2 6"]
    q: Float[Array, "K 14"]
    qdot: Float[Array, "K 14"]
    qddot: Float[Array, "K 14"]
    closure_position: Float[Array, " K"]
    closure_orientation: Float[Array, " K"]
    manipulability: Float[Array, " K"]
    disturbance: Float[Array, "K 6"]
    base_momentum: BaseResponse
    base_rigid: BaseResponse
    continuous: ContinuousEvaluation
    cos_beta: Float[Array, " K"]
    lower_bound: Float[Array, ""]
    angular_momentum_change: Float[Array, "3"]
    terms_grid: dict


def dense_times(sol: Solution, per_segment: int = 20) -> Float[Array, " K"]:
    mesh = sol.transcription.mesh
    s = jnp.arange(per_segment, dtype=mesh.dtype) / per_segment
    taus = (mesh[:-1, None] + s[None, :] * jnp.diff(mesh)[:, None]).ravel()
    return sol.T * jnp.concatenate([taus, mesh[-1:]])


def target_motion(config, p: dt.DetumbleParams, x, u):
    """(p, R, v, omega, a, alpha) of the target from an OCP state and control."""
    pos, R, v, omega, _ = dt.split_state(config, x)
    target = p.robot.target
    F_t = tgt.total_wrench(target, R, u)
    I = tgt.inertia_in_base(target, R)
    a = F_t[:3] / target.mass
    alpha = jnp.linalg.solve(I, F_t[3:] - jnp.cross(omega, I @ omega))
    return pos, R, v, omega, a, alpha


def _ee_kinematics(model: rb.RobotModel, pos, R, v, omega, a, alpha):
    """Desired tool-tip poses, twists and accelerations (eqs. 14-16) for a target motion."""
    r = tgt.grasp_vectors(model.target, R)
    p_des = pos + r
    R_des = jnp.einsum("ij,kjl->kil", R, model.grasp_rot)
    tw = jnp.stack([jnp.concatenate([v + jnp.cross(omega, r[k]), omega]) for k in range(2)])
    acc = jnp.stack(
        [
            jnp.concatenate(
                [a + jnp.cross(alpha, r[k]) + jnp.cross(omega, jnp.cross(omega, r[k])), alpha]
            )
            for k in range(2)
        ]
    )
    return p_des, R_des, tw, acc


def _closure_error(model, q, p_des, R_des):
    pos, Rq = rb.end_effector_poses(model, q)
    return jnp.stack([rb.pose_error(pos[k], Rq[k], p_des[k], R_des[k]) for k in range(2)])


def _joint_scan(model, q0, P_des, R_des, TW, ts, damping, iterations):
    def rates(q, tw):
        return rb.joint_rates(model, q, tw, damping)

    def step(q, inp):
        pd, Rd, tw0, tw1, dtj = inp
        qd0 = rates(q, tw0)
        q_pred = q + dtj * qd0
        q1 = q + 0.5 * dtj * (qd0 + rates(q_pred, tw1))

        def newton(_, qq):
            return qq + rates(qq, _closure_error(model, qq, pd, Rd))

        q1 = jax.lax.fori_loop(0, iterations, newton, q1)
        return q1, q1

    inputs = (P_des[1:], R_des[1:], TW[:-1], TW[1:], jnp.diff(ts))
    _, qs = jax.lax.scan(step, q0, inputs)
    return jnp.concatenate([q0[None], qs], axis=0)


def _rk4_over_samples(f, y0, ts, inputs):
    """RK4 with steps over pairs of samples (j, j+1, j+2): the middle sample is the midpoint.
    Returns y at every even sample (and repeats it on odd ones by linear interpolation)."""
    K = ts.shape[0]
    idx = jnp.arange(0, K - 2, 2)

    def step(y, i):
        h = ts[i + 2] - ts[i]
        u0 = jax.tree_util.tree_map(lambda a: a[i], inputs)
        um = jax.tree_util.tree_map(lambda a: a[i + 1], inputs)
        u1 = jax.tree_util.tree_map(lambda a: a[i + 2], inputs)
        k1 = f(y, u0)
        k2 = f(y + 0.5 * h * k1, um)
        k3 = f(y + 0.5 * h * k2, um)
        k4 = f(y + h * k3, u1)
        y1 = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return y1, y1

    _, ys = jax.lax.scan(step, y0, idx)
    even = jnp.concatenate([y0[None], ys], axis=0)
    out = jnp.zeros((K,) + y0.shape, y0.dtype).at[0 : 2 * even.shape[0] : 2].set(even)
    odd = 0.5 * (even[:-1] + even[1:])
    out = out.at[1 : 2 * odd.shape[0] : 2].set(odd)
    if K % 2 == 0:  # an even count leaves one last sample: one Euler step
        last = out[-2] + (ts[-1] - ts[-2]) * f(
            out[-2], jax.tree_util.tree_map(lambda a: a[-2], inputs)
        )
        out = out.at[-1].set(last)
    return out


def _pose_ode_state(y):
    return y[:3], y[3:7] / jnp.linalg.norm(y[3:7])


def _response(y, twist_fn, inputs_all, ts):
    """Collect BaseResponse from integrated (position, quaternion) samples."""
    pos = y[:, :3]
    quat = y[:, 3:7] / jnp.linalg.norm(y[:, 3:7], axis=-1, keepdims=True)
    R = rot.quat_to_matrix(quat)
    tw = jax.vmap(twist_fn)(y, inputs_all)
    angle = 2 * jnp.arctan2(jnp.linalg.norm(quat[:, 1:], axis=-1), jnp.abs(quat[:, 0]))
    return BaseResponse(
        position=pos, euler=rot.matrix_to_euler_zyx(R), quat=quat, twist=tw, angle=angle
    )


def _target_block(target, pos, R):
    m = target.mass
    I = tgt.inertia_in_base(target, R)
    e = jnp.eye(3, dtype=pos.dtype)
    px = rot.skew(pos)
    return jnp.block([[m * e, -m * px], [m * px, I - m * px @ px]]), I


def _base_twist_momentum(y, inp, P0):
    """Base twist that conserves the total momentum P0 = (P, L about the inertial origin)."""
    H, h_rel = inp
    r_b, quat = _pose_ode_state(y)
    Rb = rot.quat_to_matrix(quat)
    P, L = P0[:3], P0[3:]
    PL = jnp.concatenate([Rb.T @ P, Rb.T @ (L - jnp.cross(r_b, P))])
    return jnp.linalg.solve(H, PL - h_rel)


def _system_momentum_terms(model, q, qdot, pos, R, v, omega):
    """(H_B + target block, momentum of the relative motions) at one sample: the whole
    system's momentum is H (v_0, w_0) + h_rel (eq. 6 with the target added)."""
    HB, Hbm = rb.momentum_matrices(model, q)
    Ht, I = _target_block(model.target, pos, R)
    m = model.target.mass
    h_rel = Hbm @ qdot + jnp.concatenate([m * v, jnp.cross(pos, m * v) + I @ omega])
    return HB + Ht, h_rel


def _base_momentum(model, ts, q, qdot, pos, R, v, omega):
    H, h_rel = jax.vmap(lambda *a: _system_momentum_terms(model, *a))(q, qdot, pos, R, v, omega)
    inputs = (H, h_rel)
    P0 = h_rel[0]  # the base is at rest at t = 0

    def f(y, inp):
        tw = _base_twist_momentum(y, inp, P0)
        _, quat = _pose_ode_state(y)
        Rb = rot.quat_to_matrix(quat)
        qd = 0.5 * rot.quat_multiply(quat, jnp.concatenate([jnp.zeros(1, y.dtype), tw[3:]]))
        return jnp.concatenate([Rb @ tw[:3], qd])

    y0 = jnp.concatenate([jnp.zeros(3, ts.dtype), jnp.array([1.0, 0, 0, 0], ts.dtype)])
    y = _rk4_over_samples(f, y0, ts, inputs)
    return _response(y, lambda yy, inp: _base_twist_momentum(yy, inp, P0), inputs, ts)


def _base_rigid(model, ts, Fdis):
    m0, I0 = model.base_mass, model.base_inertia

    def f(y, F):
        _, quat = _pose_ode_state(y)
        Rb = rot.quat_to_matrix(quat)
        v, w = y[7:10], y[10:13]
        vdot = F[:3] / m0 - jnp.cross(w, v)
        wdot = jnp.linalg.solve(I0, F[3:] - jnp.cross(w, I0 @ w))
        qd = 0.5 * rot.quat_multiply(quat, jnp.concatenate([jnp.zeros(1, y.dtype), w]))
        return jnp.concatenate([Rb @ v, qd, vdot, wdot])

    y0 = jnp.concatenate(
        [jnp.zeros(3, ts.dtype), jnp.array([1.0, 0, 0, 0], ts.dtype), jnp.zeros(6, ts.dtype)]
    )
    y = _rk4_over_samples(f, y0, ts, Fdis)
    return _response(y, lambda yy, F: yy[7:13], Fdis, ts)


def disturbance_metric(position, attitude, wp=1.0, wo=1.0):
    r"""$M_d = w_p|\delta p| + w_o|\delta o|$ (eq. 32)."""
    return wp * jnp.linalg.norm(position, axis=-1) + wo * jnp.linalg.norm(attitude, axis=-1)


def grid_terms(config, ocp: OCP, p: dt.DetumbleParams, sol: Solution) -> dict:
    """Each objective term by the collocation quadrature (what the NLP minimized)."""
    w = sol.transcription.quadrature_weights()
    integrands = dt.term_integrands(config)
    out = {"time": p.w1 * sol.T}
    for k, fn in integrands.items():
        vals = jax.vmap(lambda t, x, u: fn(t, x, u, p))(sol.t, sol.x, sol.u)
        out[k] = sol.T * jnp.dot(w, vals)
    return out


def analyze(
    config: dt.DetumbleConfig,
    ocp: OCP,
    p: dt.DetumbleParams,
    sol: Solution,
    per_segment: int = 20,
    closure_iterations: int = 2,
) -> PlanAnalysis:
    """The dense-grid consequences of `sol` (see the module docstring).  Pure and jittable;
    `vmap` it over a batch."""
    model = p.robot
    ts = dense_times(sol, per_segment)
    X, U = sol.interpolate(ts)
    pos, R, v, omega, a, alpha = jax.vmap(lambda x, u: target_motion(config, p, x, u))(X, U)
    P_des, R_des, TW, ACC = jax.vmap(lambda *z: _ee_kinematics(model, *z))(
        pos, R, v, omega, a, alpha
    )
    q = _joint_scan(model, p.q_ini, P_des, R_des, TW, ts, config.pinv_damping, closure_iterations)
    qdot = jax.vmap(lambda qq, tw: rb.joint_rates(model, qq, tw, config.pinv_damping))(q, TW)
    qddot = jax.vmap(
        lambda qq, qd, ac: rb.joint_accelerations(model, qq, qd, ac, config.pinv_damping)
    )(q, qdot, ACC)
    err = jax.vmap(lambda qq, pd, Rd: _closure_error(model, qq, pd, Rd))(q, P_des, R_des)
    manip = jax.vmap(lambda qq: rb.manipulability(model, qq))(q)
    F_t = jax.vmap(lambda RR, u: tgt.total_wrench(model.target, RR, u))(R, U)
    Fdis = jax.vmap(tgt.disturbance_wrench)(pos, F_t)
    ee_pos = jax.vmap(lambda qq: rb.end_effector_poses(model, qq)[0])(q)
    states = dt.euler_states(config, X)
    base_m = _base_momentum(model, ts, q, qdot, pos, R, v, omega)
    base_r = _base_rigid(model, ts, Fdis)
    cont = evaluate_continuous(ocp, p, sol, dt.term_integrands(config))
    return PlanAnalysis(
        t=ts,
        states=states,
        controls=U,
        ee_position=ee_pos,
        ee_twist=TW,
        q=q,
        qdot=qdot,
        qddot=qddot,
        closure_position=jnp.max(jnp.linalg.norm(err[:, :, :3], axis=-1), axis=-1),
        closure_orientation=jnp.max(jnp.linalg.norm(err[:, :, 3:], axis=-1), axis=-1),
        manipulability=manip,
        disturbance=Fdis,
        base_momentum=base_m,
        base_rigid=base_r,
        continuous=cont,
        cos_beta=jnp.cos(states[:, 4])
        if config.attitude == "euler"
        else jnp.sqrt(1.0 - jnp.clip(R[:, 2, 0] ** 2, 0.0, 1.0)),
        lower_bound=dt.lower_bound(p),
        angular_momentum_change=dt.angular_momentum_change(p),
        terms_grid=grid_terms(config, ocp, p, sol),
    )


analyze_jit = eqx.filter_jit(analyze)
