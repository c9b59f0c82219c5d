"""Robot models: the MJCF files and the loader that turns one into a `kdto.detumble.robot.RobotModel`.

The MJCF file is the only description of the geometry; `load` reads it with the `mujoco`
package (no numbers are copied by hand) and `kdto.detumble.sim` runs the same file in MJX.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from kdto.detumble import target as tgt
from kdto.detumble.robot import Arm, RobotModel
from kdto.detumble.rotations import np_quat_to_matrix

__all__ = ["DUAL_ARM_SPACE_ROBOT", "load", "load_mujoco", "model_path"]

DUAL_ARM_SPACE_ROBOT = Path(__file__).with_name("dual_arm_space_robot.xml")
ARM_NAMES = ("left", "right")
NUM_LINKS = 7


def model_path(path: str | os.PathLike | None = None) -> Path:
    return DUAL_ARM_SPACE_ROBOT if path is None else Path(path)


def load_mujoco(path: str | os.PathLike | None = None):
    """The compiled `mujoco.MjModel` of an MJCF file (default: the dual-arm space robot)."""
    import mujoco

    p = model_path(path)
    if not p.exists():
        raise ValueError(f"model file not found: {p}")
    try:
        return mujoco.MjModel.from_xml_path(str(p))
    except ValueError as e:
        raise ValueError(f"could not compile MJCF {p}: {e}") from e


def _id(m, objtype, name: str, what: str, path) -> int:
    import mujoco

    i = mujoco.mj_name2id(m, objtype, name)
    if i < 0:
        raise ValueError(f"MJCF {path}: missing {what} '{name}'")
    return i


def _inertia(m, b) -> np.ndarray:
    R = np_quat_to_matrix(m.body_iquat[b])
    return R @ np.diag(m.body_inertia[b]) @ R.T


def load(path: str | os.PathLike | None = None, dtype=None) -> RobotModel:
    """Build a `RobotModel` from an MJCF file (default `dual_arm_space_robot.xml`).

    The file must have a body `base` with a free joint and its CoM at the body origin; arms
    `left` and `right` made of bodies `{arm}_link1..7`, each the child of the previous (link1 of
    `base`) with exactly one hinge joint `{arm}_j{i}`; sites `{arm}_ee` on `{arm}_link7`; a body
    `target` with a free joint and sites `target_grasp_left` / `target_grasp_right`.  A
    `ValueError` names whatever is missing or malformed.

    **Arguments:**

    - `path`: the MJCF file; default the packaged dual-arm space robot.
    - `dtype`: floating dtype of the arrays (default: float64 if x64 is enabled, else float32).
    """
    import mujoco

    p = model_path(path)
    m = load_mujoco(p)
    dtype = dtype or jnp.asarray(1.0).dtype
    arr = lambda x: jnp.asarray(np.asarray(x, dtype=np.float64), dtype=dtype)

    base = _id(m, mujoco.mjtObj.mjOBJ_BODY, "base", "body", p)
    if m.body_jntnum[base] != 1 or m.jnt_type[m.body_jntadr[base]] != mujoco.mjtJoint.mjJNT_FREE:
        raise ValueError(f"MJCF {p}: body 'base' must have exactly one free joint")
    if np.linalg.norm(m.body_ipos[base]) > 1e-12:
        raise ValueError(
            f"MJCF {p}: the base CoM must be at the base body origin (Sigma_0); "
            f"got ipos={m.body_ipos[base]}"
        )

    arms = []
    for arm in ARM_NAMES:
        parent = base
        fields = {
            k: []
            for k in ("body_pos", "body_rot", "joint_axis", "joint_pos", "com", "mass", "inertia")
        }
        for i in range(1, NUM_LINKS + 1):
            b = _id(m, mujoco.mjtObj.mjOBJ_BODY, f"{arm}_link{i}", "body", p)
            if m.body_parentid[b] != parent:
                raise ValueError(
                    f"MJCF {p}: body '{arm}_link{i}' must be a child of "
                    f"'{mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, parent)}'"
                )
            j = _id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{arm}_j{i}", "joint", p)
            if m.jnt_bodyid[j] != b or m.body_jntnum[b] != 1:
                raise ValueError(
                    f"MJCF {p}: body '{arm}_link{i}' must carry exactly joint '{arm}_j{i}'"
                )
            if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
                raise ValueError(f"MJCF {p}: joint '{arm}_j{i}' must be a hinge")
            if m.body_mass[b] <= 0:
                raise ValueError(f"MJCF {p}: body '{arm}_link{i}' must have a positive mass")
            fields["body_pos"].append(m.body_pos[b])
            fields["body_rot"].append(np_quat_to_matrix(m.body_quat[b]))
            fields["joint_axis"].append(m.jnt_axis[j] / np.linalg.norm(m.jnt_axis[j]))
            fields["joint_pos"].append(m.jnt_pos[j])
            fields["com"].append(m.body_ipos[b])
            fields["mass"].append(m.body_mass[b])
            fields["inertia"].append(_inertia(m, b))
            parent = b
        site = _id(m, mujoco.mjtObj.mjOBJ_SITE, f"{arm}_ee", "site", p)
        if m.site_bodyid[site] != parent:
            raise ValueError(f"MJCF {p}: site '{arm}_ee' must be on body '{arm}_link{NUM_LINKS}'")
        arms.append(
            Arm(
                **{k: arr(np.stack(v)) for k, v in fields.items()},
                ee_pos=arr(m.site_pos[site]),
                ee_rot=arr(np_quat_to_matrix(m.site_quat[site])),
            )
        )

    tb = _id(m, mujoco.mjtObj.mjOBJ_BODY, "target", "body", p)
    if m.body_mass[tb] <= 0:
        raise ValueError(f"MJCF {p}: body 'target' must have a positive mass")
    if np.linalg.norm(m.body_ipos[tb]) > 1e-12:
        raise ValueError(f"MJCF {p}: the target CoM must be at the target body origin")
    grasp_pos, grasp_rot = [], []
    for arm in ARM_NAMES:
        s = _id(m, mujoco.mjtObj.mjOBJ_SITE, f"target_grasp_{arm}", "site", p)
        if m.site_bodyid[s] != tb:
            raise ValueError(f"MJCF {p}: site 'target_grasp_{arm}' must be on body 'target'")
        grasp_pos.append(m.site_pos[s])
        grasp_rot.append(np_quat_to_matrix(m.site_quat[s]))
    target = tgt.TargetParams(
        mass=arr(m.body_mass[tb]),
        inertia=arr(_inertia(m, tb)),
        grasp_points=arr(np.stack(grasp_pos)),
    )

    q0 = np.zeros(2 * NUM_LINKS)
    key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "initial")
    if key >= 0:
        qpos = m.key_qpos[key]
        for a, arm in enumerate(ARM_NAMES):
            for i in range(NUM_LINKS):
                j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"{arm}_j{i + 1}")
                q0[a * NUM_LINKS + i] = qpos[m.jnt_qposadr[j]]

    if m.body_mass[base] <= 0:
        raise ValueError(f"MJCF {p}: body 'base' must have a positive mass")
    return RobotModel(
        base_mass=arr(m.body_mass[base]),
        base_inertia=arr(_inertia(m, base)),
        arms=tuple(arms),
        target=target,
        grasp_rot=arr(np.stack(grasp_rot)),
        q_initial=arr(q0),
        arm_names=ARM_NAMES,
        source=str(p),
    )
