r"""Execute plans in MJX on targets they were not planned for, and summarize the outcome.

Each (plan, true target) pair is one case of `kdto.detumble.sim`'s batched rollout (`jit` +
`vmap` + `lax.scan`), with the same controller, welds and integrator as `kdto simulate`.  The
true target $k$ (`TargetSamples`) goes into the MJX model: `body_mass`, the principal moments
`body_inertia` and axes `body_iquat` of ${}^tI_k$ (products of inertia included), and
`body_ipos` = the nominal centre of mass + ${}^tc_k$; the derived constants are recomputed
(`mj_setConst`) and every model field they change travels with the case.

**What the controller knows.**  Its feedforward (the planned arm wrenches, joint motion and the
target trajectory it tracks) is the plan's, so it comes from the model the plan was made for:
nominal, conservative, or, for the robust plan, the sample mean of the K models' wrenches
(`RobustPlan.feedforward`).  Its feedback (`kdto.detumble.sim`: joint PD through the arms'
inertia, target-pose PD through the target's spatial inertia) reads the target's mass and
principal moments from the simulated model, as `kdto simulate` does, with the body frame's
axes (not the true principal axes).  Kept so, because (1) the feedback only sets the loop's
stiffness, $\omega^2$ times the inertia, so every true target gets the same 5 Hz bandwidth and
the plans are compared on what they hand over, not on a gain mismatch; (2) it is the simulator
that `kdto simulate` validates, unchanged.  A controller that knew only the nominal inertia
would have a bandwidth off by up to $\sqrt{1.2}$ (10 %) at 20 % uncertainty.

**Metrics** per case, at the final time T of its plan (`kdto.detumble.sim.analyze`): residual
target angular and linear velocity relative to the base (the nominal centre of mass, a point
fixed in the target), the base attitude disturbance $|\psi_b(T)|$ (the norm of its z-y-x Euler
angles, eq. 32's attitude part), and the peak absolute joint torque over the recorded
instants.
"""

from __future__ import annotations

import logging
import time

import jax
import numpy as np

from kdto.detumble import models
from kdto.detumble.record import PlanRecord
from kdto.detumble.robust.samples import TargetSamples, principal_frame

__all__ = ["METRICS", "true_model", "evaluate", "summarize"]

log = logging.getLogger(__name__)

METRICS = (
    "residual_angular_velocity",
    "residual_linear_velocity",
    "base_attitude_disturbance",
    "peak_joint_torque",
)


def true_model(sim, props: dict, mass, inertia, com):
    """A MuJoCo model (the simulator's MJCF, welds and base) whose target has mass `mass`,
    inertia `inertia` (3, 3, about its own centre of mass, target frame) and centre of mass
    offset `com` (3,) from the MJCF's; base mass properties from `props` (a plan's)."""
    import mujoco

    m = models.load_mujoco(sim.path)
    if sim.weld[0] is not None:
        m.eq_solref[:] = sim.weld[0]
    if sim.weld[1] is not None:
        m.eq_solimp[:] = sim.weld[1]
    bb, tb = sim.ix.base_body, sim.ix.target_body
    m.body_mass[bb] = props["base_mass"]
    m.body_inertia[bb] = props["base_inertia"]
    lam, Q = principal_frame(inertia)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(Q).ravel())
    m.body_mass[tb] = float(mass)
    m.body_inertia[tb] = lam
    m.body_iquat[tb] = quat
    m.body_ipos[tb] = m.body_ipos[tb] + np.asarray(com, dtype=float)
    # The MJCF's target is compiled "simple" (inertial frame = body frame); a displaced or
    # turned inertial frame is not, and mj_setConst refuses the stale flags.  MJX's dynamics do
    # not read them (static numpy fields), so the flags are cleared on every model alike.
    m.body_sameframe[tb] = 0
    m.body_simple[tb] = 0
    mujoco.mj_setConst(m, mujoco.MjData(m))
    return m


_FIELD_NAMES: dict = {}


def _field_names(sim, props) -> tuple:
    """The model fields that a target's mass properties change (probed once per simulator:
    the MJCF's model against one with every property moved), restricted to MJX's fields."""
    key = id(sim)
    if key not in _FIELD_NAMES:
        from kdto.detumble.sim import engine as E

        ref = true_model(sim, props, sim.mj_model.body_mass[sim.ix.target_body],
                         np.diag(sim.mj_model.body_inertia[sim.ix.target_body]), np.zeros(3))  # fmt: skip
        I = np.array([[22.0, 1.0, 0.5], [1.0, 18.0, -0.7], [0.5, -0.7, 21.0]])
        moved = true_model(
            sim, props, 1.1 * ref.body_mass[sim.ix.target_body], I, [0.01, -0.02, 0.01]
        )
        mx, _ = sim.mjx_model()
        names = set(E.FIELDS) | {"body_ipos", "body_iquat"}
        for n in dir(ref):
            a = getattr(ref, n, None)
            if isinstance(a, np.ndarray) and hasattr(mx, n) and a.shape == getattr(moved, n).shape:
                if not np.array_equal(a, getattr(moved, n)):
                    names.add(n)
        # Only MJX's traced fields travel (static numpy ones are fixed at trace time).
        _FIELD_NAMES[key] = tuple(
            sorted(n for n in names if isinstance(getattr(mx, n, None), jax.Array))
        )
    return _FIELD_NAMES[key]


def _case(sim, rec: PlanRecord, truth: TargetSamples, gains, timestep):
    from kdto.detumble import sim as S
    from kdto.detumble.sim import engine as E

    props = rec.mass_properties
    c, _ = S._prepare(sim, rec, props, gains, timestep, sim.samples)
    m = true_model(sim, props, truth.mass, truth.inertia, truth.com)
    fields = {n: np.array(getattr(m, n), dtype=float) for n in _field_names(sim, props)}
    case = E.Case(c.traj, c.gains, c.qpos0, c.qvel0, c.timestep, c.record_every, fields)
    return case, props


def evaluate(
    records: dict[str, PlanRecord],
    truths: TargetSamples,
    *,
    simulator=None,
    n_records: int = 50,
    timestep: float = 0.0025,
    gains=None,
    chunk: int = 64,
    progress=None,
) -> dict:
    """Execute every plan of `records` (name -> `PlanRecord`) on every true target of `truths`.

    **Arguments:** `simulator` (a `kdto.detumble.sim.Simulator`; default one with `n_records`
    records per case), `timestep` (upper bound of the MJX step, s; 0.0025 is half the welds'
    time constant, the largest step MuJoCo does not clamp them at), `gains` (default
    `kdto.detumble.sim.Gains()`), `chunk` (cases per vmapped rollout; the last chunk is
    padded so that one compiled rollout serves all).

    **Returns:** `{"plans": {name: {metric: (n,) array}}}` for the `METRICS`, `"series"`
    (per plan the record times `t_s` and the base's rotation angle `base_rotation_angle_rad`,
    (n, records), for the attitude envelopes), `"wall_time_s"` and `"steps"` (simulated steps
    per case, per plan).
    """
    from kdto.detumble import sim as S

    if not records:
        raise ValueError("evaluate: 'records' is empty")
    n = truths.size
    if not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"evaluate: 'chunk' must be an integer >= 1; got {chunk!r}")
    sim = simulator or S.default_simulator(n_records)
    gains = gains or S.Gains()
    jobs = [(name, i) for name in records for i in range(n)]
    out = {name: {k: np.zeros(n) for k in METRICS} for name in records}
    series = {name: {"t_s": None, "base_rotation_angle_rad": [None] * n} for name in records}
    steps = {}
    t0 = time.perf_counter()
    size = min(chunk, len(jobs))
    for start in range(0, len(jobs), size):
        part = jobs[start : start + size]
        prepared = [_case(sim, records[nm], truths[i], gains, timestep) for nm, i in part]
        cases = [c for c, _ in prepared]
        cases += [cases[-1]] * (size - len(cases))
        recs = sim.rollout(cases)
        for j, ((nm, i), (c, props)) in enumerate(zip(part, prepared, strict=True)):
            r = jax.tree_util.tree_map(lambda a, j=j: a[j], recs)
            a = S.analyze(r, records[nm], props, sim, "mjx", c)
            o = out[nm]
            o["residual_angular_velocity"][i] = a["target_residual_angular_velocity_rad_s"]
            o["residual_linear_velocity"][i] = a["target_residual_velocity_m_s"]
            o["base_attitude_disturbance"][i] = a["M_d_attitude"]
            o["peak_joint_torque"][i] = float(np.abs(a["joints"]["torque_N_m"]).max())
            steps[nm] = a["steps"]
            series[nm]["t_s"] = np.asarray(a["t_s"], dtype=float)
            series[nm]["base_rotation_angle_rad"][i] = np.asarray(a["base_rotation_angle_rad"])
        if progress is not None:
            progress(min(start + size, len(jobs)), len(jobs))
        log.info("  MJX: %d of %d cases, %.0f s", min(start + size, len(jobs)), len(jobs),
                 time.perf_counter() - t0)  # fmt: skip
    for v in series.values():
        v["base_rotation_angle_rad"] = np.stack(v["base_rotation_angle_rad"])
    return {"plans": out, "series": series, "wall_time_s": time.perf_counter() - t0, "steps": steps}


def summarize(values) -> dict:
    """{"median", "p95", "max"} of a sample (plain floats)."""
    v = np.asarray(values, dtype=float)
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
            "max": float(np.max(v))}  # fmt: skip
