"""What the planner hands the simulator (`PlanRecord`), and its one JSON form.

`kdto.detumble.plan.record` turns a planned case into a `PlanRecord`: the dense samples of the
joint trajectory and of the target's state and wrenches, the initial state, the base's and the
target's mass properties, and the planner's predictions of the base motion: what
`kdto.detumble.sim` executes and compares against.  On disk a record is part of the plan JSON
(`kdto solve`'s `NAME.json`): `to_json` writes the record's keys, `kdto.detumble.plan.plan_json`
adds the planner's report to them (costs, checks, solver statistics, the nodes, ...), and
`from_json` / `load_plan` read a record back.  Nothing else in kdto reads a plan's trajectories
from JSON.

The record's keys (SI units, in the names; K dense samples on one time grid):

- `schema_version` (`PLAN_SCHEMA_VERSION`), `scenario`, `label`, `T_s`;
- `joints`: `t_s` (K,), `q_rad`, `qdot_rad_s`, `qddot_rad_s2` (K, 14);
- `dense`: `t_s` (K,), `states` (K, 12): the target's (p, psi, v, psidot) in Sigma_0, and
  `controls` (K, 12): the grasp wrenches (f_l, tau_l, f_r, tau_r) in Sigma_0;
- `problem`: `s_ini` (12,), `base_mass_kg`, `target_mass_kg`, `base_inertia_kg_m2`,
  `target_inertia_kg_m2` (the principal moments, (3,));
- optional: `disturbance_wrench` (`t_s`, `force_N`, `torque_N_m`: eq. 20's wrench on the base)
  and `base_momentum_prediction` / `base_rigid_prediction` (`t_s`, `position_m`, `euler_rad`,
  `linear_velocity_m_s`, `angular_velocity_rad_s`, and the final `position_disturbance_m`,
  `attitude_disturbance_rad`).

Older files (the same `schema_version`, or none: version 0) lack the inertias: `from_json`
takes them from the named scenario's case with the file's masses, else from the MJCF where the
mass is the MJCF's, and otherwise says which key to add.  A truncated or malformed file, a newer
`schema_version` and a compact plan (`kdto solve --compact`, no dense samples) raise
`kdto.io.FileFormatError` in one line naming the file and the key.
"""

from __future__ import annotations

import math

import equinox as eqx
import numpy as np

from kdto import io as _io

__all__ = [
    "PLAN_SCHEMA_VERSION",
    "BasePrediction",
    "PlanRecord",
    "to_json",
    "from_json",
    "load_plan",
    "check_schema",
    "masses_from_json",
    "mjcf_mass_properties",
    "prediction_series",
]

# The version of the plan JSON's layout: `load_plan` refuses a newer one.  1: the first with
# `schema_version` and `provenance` (files without the key are read as version 0, the same
# layout).  Keys added within a version are optional to the reader.
PLAN_SCHEMA_VERSION = 1


class BasePrediction(eqx.Module):
    """The planner's prediction of the base's motion (`kdto.detumble.analysis.BaseResponse`),
    sampled at the record's `t`: position (m) and z-y-x Euler angles (rad) relative to its
    initial pose, linear and angular velocity in base coordinates (K, 3 each)."""

    position: np.ndarray
    euler: np.ndarray
    linear_velocity: np.ndarray
    angular_velocity: np.ndarray


class PlanRecord(eqx.Module):
    """One planned case as the simulator needs it (the module docstring gives the JSON keys).

    - `t` (K,): the dense sample times over [0, `T`] (s); every series below is sampled there.
    - `q`, `qdot`, `qddot` (K, 14): the arms' joint angles, rates, accelerations.
    - `states` (K, 12): the target's (p, psi, v, psidot) in Sigma_0; `controls` (K, 12): the
      planned grasp wrenches in Sigma_0.
    - `T`: the final time (s); `s_ini` (12,): the target's initial state.
    - `base_mass`, `target_mass` (kg), `base_inertia`, `target_inertia` (3,): principal moments
      (kg m^2) about the bodies' centres of mass.
    - `disturbance_wrench` (K, 6) or None: the planned wrench on the base (eq. 20).
    - `base_prediction`, `rigid_prediction`: `BasePrediction` from momentum conservation and
      with the arms frozen, or None.
    - `scenario`, `label`: names (static).
    """

    t: np.ndarray
    q: np.ndarray
    qdot: np.ndarray
    qddot: np.ndarray
    states: np.ndarray
    controls: np.ndarray
    T: np.ndarray
    s_ini: np.ndarray
    base_mass: np.ndarray
    base_inertia: np.ndarray
    target_mass: np.ndarray
    target_inertia: np.ndarray
    disturbance_wrench: np.ndarray | None = None
    base_prediction: BasePrediction | None = None
    rigid_prediction: BasePrediction | None = None
    scenario: str | None = eqx.field(static=True, default=None)
    label: str | None = eqx.field(static=True, default=None)

    @property
    def mass_properties(self) -> dict:
        """`base_mass`, `base_inertia`, `target_mass`, `target_inertia` as plain numbers and
        lists (the form `kdto.detumble.sim.Simulator.case_model` takes)."""
        return {
            "base_mass": float(self.base_mass),
            "base_inertia": np.asarray(self.base_inertia, dtype=float).tolist(),
            "target_mass": float(self.target_mass),
            "target_inertia": np.asarray(self.target_inertia, dtype=float).tolist(),
        }


# -- writing ------------------------------------------------------------------------------------


_SERIES = ("position_m", "euler_rad", "linear_velocity_m_s", "angular_velocity_rad_s")
_PREDICTIONS = (("base_momentum_prediction", "base_prediction"),
                ("base_rigid_prediction", "rigid_prediction"))  # fmt: skip


def prediction_series(rec: PlanRecord, rigid: bool = False) -> dict | None:
    """A prediction's series under its JSON keys (`t_s`, `position_m`, `euler_rad`,
    `linear_velocity_m_s`, `angular_velocity_rad_s`); None if the record has none."""
    b = rec.rigid_prediction if rigid else rec.base_prediction
    if b is None:
        return None
    values = (b.position, b.euler, b.linear_velocity, b.angular_velocity)
    return {"t_s": rec.t, **dict(zip(_SERIES, values, strict=True))}


def to_json(rec: PlanRecord) -> dict:
    """The record's keys of a plan case (the module docstring), arrays as arrays (`kdto._io`
    writes them)."""
    out = {
        "schema_version": PLAN_SCHEMA_VERSION,
        "scenario": rec.scenario,
        "label": rec.label,
        "T_s": float(rec.T),
        "problem": {
            "s_ini": rec.s_ini,
            "base_mass_kg": float(rec.base_mass),
            "target_mass_kg": float(rec.target_mass),
            "base_inertia_kg_m2": rec.base_inertia,
            "target_inertia_kg_m2": rec.target_inertia,
        },
        "dense": {"t_s": rec.t, "states": rec.states, "controls": rec.controls},
        "joints": {"t_s": rec.t, "q_rad": rec.q, "qdot_rad_s": rec.qdot, "qddot_rad_s2": rec.qddot},
    }
    if rec.disturbance_wrench is not None:
        w = rec.disturbance_wrench
        out["disturbance_wrench"] = {"t_s": rec.t, "force_N": w[:, :3], "torque_N_m": w[:, 3:]}
    for key, _ in _PREDICTIONS:
        series = prediction_series(rec, rigid=key == "base_rigid_prediction")
        if series is not None:
            out[key] = {
                **series,
                "position_disturbance_m": series["position_m"][-1],
                "attitude_disturbance_rad": series["euler_rad"][-1],
            }
    return out


# -- reading ------------------------------------------------------------------------------------


# What a record needs of a plan case: key path -> array rank.
_REQUIRED = {
    ("T_s",): 0,
    ("joints", "t_s"): 1,
    ("joints", "q_rad"): 2,
    ("joints", "qdot_rad_s"): 2,
    ("joints", "qddot_rad_s2"): 2,
    ("dense", "t_s"): 1,
    ("dense", "states"): 2,
    ("dense", "controls"): 2,
}
# Optional groups: all of a group's keys, or the group absent.
_OPTIONAL = {
    "disturbance_wrench": {"t_s": 1, "force_N": 2, "torque_N_m": 2},
    **{key: {"t_s": 1, **dict.fromkeys(_SERIES, 2)} for key, _ in _PREDICTIONS},
}


def _kind(v) -> str:
    return {dict: "an object", list: "a list", str: "a string"}.get(type(v), type(v).__name__)


def _array(v, rank: int, name: str, where: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError):
        a = None
    if a is None or a.ndim != rank or (rank and a.shape[0] == 0):
        what = "a number" if rank == 0 else f"a non-empty {rank}-d numeric array"
        raise _io.FileFormatError(f"{where}: key '{name}' must be {what}, got {_kind(v)}")
    return a


def _get(case: dict, keys: tuple, where: str):
    v = case
    for k in keys:
        if not isinstance(v, dict) or k not in v:
            raise _io.FileFormatError(f"{where}: missing key '{'.'.join(keys)}'")
        v = v[k]
    return v


def check_schema(doc, where: str) -> None:
    """A document without `schema_version` is an older plan of the same layout; a newer version
    than this kdto writes is refused."""
    if not isinstance(doc, dict) or "schema_version" not in doc:
        return
    v = doc["schema_version"]
    if not isinstance(v, int) or isinstance(v, bool) or v < 0:
        raise _io.FileFormatError(
            f"{where}: key 'schema_version' must be a whole number >= 0, got {_kind(v)} {v!r}"
        )
    if v > PLAN_SCHEMA_VERSION:
        raise _io.FileFormatError(
            f"{where}: plan schema_version {v} is newer than this kdto reads "
            f"({PLAN_SCHEMA_VERSION}); upgrade kdto or solve the plan again with this one"
        )


def _on_grid(t: np.ndarray, ts: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Rows `ys` sampled at `ts`, at the record's times `t` (linear; the samples themselves
    where the grids agree, as in every file `plan_json` writes)."""
    if ts.shape == t.shape and np.array_equal(ts, t):
        return ys
    return np.stack([np.interp(t, ts, ys[:, i]) for i in range(ys.shape[1])], 1)


def mjcf_mass_properties(mj_model=None) -> dict:
    """The base's and the target's mass and principal inertia in an MJCF model (default: the
    packaged dual-arm space robot's)."""
    import mujoco

    from kdto.detumble import models

    m = mj_model if mj_model is not None else models.load_mujoco()
    out = {}
    for key in ("base", "target"):
        b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, key)
        out[f"{key}_mass"] = float(m.body_mass[b])
        out[f"{key}_inertia"] = np.array(m.body_inertia[b], dtype=float)
    return out


def _diag(x) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    return np.diag(a).copy() if a.ndim == 2 else np.broadcast_to(a, (3,)).copy()


def _scenario_inertia(name, masses):
    """Older files: the inertias of the named scenario's case with these masses, or None."""
    from kdto.detumble import scenarios

    try:
        sc = scenarios.get(name or "")
    except ValueError:
        return None
    for i in range(sc.size):
        r = sc.case(i).robot
        if math.isclose(float(r.base_mass), masses["base_mass"]) and math.isclose(
            float(r.target.mass), masses["target_mass"]
        ):
            return {"base": _diag(r.base_inertia), "target": _diag(r.target.inertia)}
    return None


def masses_from_json(case: dict, where: str | None = None, mj_model=None) -> dict:
    """`base_mass`, `base_inertia`, `target_mass`, `target_inertia` of a plan case: from its
    `problem` (masses, and the inertias where present), else for older files the inertias of
    the named scenario's case with these masses, else the MJCF's (`mj_model`, default the
    packaged one) where the mass is the MJCF's.  Raises `FileFormatError` if an inertia stays
    unknown."""
    where = where or f"plan case {case.get('label')!r}"
    prob = case.get("problem") or {}
    if not isinstance(prob, dict):
        raise _io.FileFormatError(f"{where}: key 'problem' must be an object, got {_kind(prob)}")
    mjcf = None
    out = {}
    for key in ("base", "target"):
        name = f"problem.{key}_mass_kg"
        if f"{key}_mass_kg" in prob:
            out[f"{key}_mass"] = float(_array(prob[f"{key}_mass_kg"], 0, name, where))
        else:
            mjcf = mjcf or mjcf_mass_properties(mj_model)
            out[f"{key}_mass"] = mjcf[f"{key}_mass"]
        inert = prob.get(f"{key}_inertia_kg_m2")
        out[f"{key}_inertia"] = None if inert is None else _diag(inert)
    missing = [k for k in ("base", "target") if out[f"{k}_inertia"] is None]
    if missing:
        found = _scenario_inertia(case.get("scenario"), out)
        mjcf = mjcf or mjcf_mass_properties(mj_model)
        for key in missing:
            if found is not None:
                out[f"{key}_inertia"] = found[key]
            elif math.isclose(out[f"{key}_mass"], mjcf[f"{key}_mass"]):
                out[f"{key}_inertia"] = mjcf[f"{key}_inertia"]
            else:
                raise _io.FileFormatError(
                    f"{where}: {key} inertia unknown for mass {out[f'{key}_mass']} kg "
                    f"(add problem.{key}_inertia_kg_m2)"
                )
    return out


def from_json(case, where: str | None = None, mj_model=None) -> PlanRecord:
    """The `PlanRecord` of one plan case (a JSON object, as `load_plan` reads it or as
    `plan_json` builds it); `where` names it in errors (default: its label).  `mj_model`: the
    MJCF model whose masses and inertias older files default to (`masses_from_json`)."""
    if not isinstance(case, dict):
        raise _io.FileFormatError(
            f"{where or 'plan case'}: a plan case must be a JSON object, got {_kind(case)}"
        )
    where = where or f"plan case {case.get('label')!r}"
    check_schema(case, where)
    if case.get("compact") is True or ("nodes" in case and "dense" not in case):
        raise _io.FileFormatError(
            f"{where}: a compact plan (nodes only, `kdto solve --compact`) has no dense "
            "samples ('dense', 'joints'), which simulate needs; solve again without --compact"
        )
    a = {keys: _array(_get(case, keys, where), rank, ".".join(keys), where)
         for keys, rank in _REQUIRED.items()}  # fmt: skip
    t = a["joints", "t_s"]
    for group, k in (("joints", "q_rad"), ("joints", "qdot_rad_s"), ("joints", "qddot_rad_s2"),
                     ("dense", "t_s"), ("dense", "states"), ("dense", "controls")):  # fmt: skip
        if len(a[group, k]) != len(t):
            raise _io.FileFormatError(
                f"{where}: key '{group}.{k}' has {len(a[group, k])} rows, 'joints.t_s' {len(t)}"
            )
    opt = {}
    for group, keys in _OPTIONAL.items():
        if case.get(group) is None:
            continue
        g = {k: _array(_get(case, (group, k), where), r, f"{group}.{k}", where)
             for k, r in keys.items()}  # fmt: skip
        ts = g.pop("t_s")
        for k, v in g.items():
            if len(v) != len(ts):
                raise _io.FileFormatError(
                    f"{where}: key '{group}.{k}' has {len(v)} rows, '{group}.t_s' {len(ts)}"
                )
        opt[group] = {k: _on_grid(t, ts, v) for k, v in g.items()}
    prob = case.get("problem") if isinstance(case.get("problem"), dict) else {}
    if "s_ini" in prob:
        s_ini = _array(prob["s_ini"], 1, "problem.s_ini", where)
    else:  # a file without `problem`: the target starts where its dense samples do
        s_ini = a["dense", "states"][0]
    m = masses_from_json(case, where, mj_model)
    dw = opt.get("disturbance_wrench")
    if dw is not None:
        dw = np.concatenate([dw["force_N"], dw["torque_N_m"]], 1)
    pred = {
        attr: None if key not in opt else BasePrediction(*(opt[key][k] for k in _SERIES))
        for key, attr in _PREDICTIONS
    }
    return PlanRecord(
        t=t, q=a["joints", "q_rad"], qdot=a["joints", "qdot_rad_s"],
        qddot=a["joints", "qddot_rad_s2"], states=a["dense", "states"],
        controls=a["dense", "controls"], T=a[("T_s",)], s_ini=s_ini,
        base_mass=np.asarray(m["base_mass"]), base_inertia=m["base_inertia"],
        target_mass=np.asarray(m["target_mass"]), target_inertia=m["target_inertia"],
        disturbance_wrench=dw,
        **pred, scenario=case.get("scenario"), label=case.get("label"),
    )  # fmt: skip


def load_plan(path, mj_model=None) -> tuple[list[PlanRecord], bool]:
    """The records of a plan JSON (`kdto solve`'s `NAME.json`: one case, a batch with `cases`,
    or a list of cases) and whether it is a batch.  A truncated or structurally wrong file
    raises `kdto.io.FileFormatError` (a `ValueError`) naming the file and the missing key; so
    do a `schema_version` newer than `PLAN_SCHEMA_VERSION` (a file without the key is an older
    plan, read as before) and a compact plan (`kdto solve --compact`), which lacks the dense
    samples that the simulation follows."""
    doc = _io.read_json(path)
    check_schema(doc, str(path))
    if isinstance(doc, dict) and "cases" in doc:
        cases, batched = doc["cases"], True
        if not isinstance(cases, list) or not cases:
            raise _io.FileFormatError(
                f"{path}: key 'cases' must be a non-empty list of plan cases, got {_kind(cases)}"
            )
    elif isinstance(doc, dict):
        cases, batched = [doc], False
    elif isinstance(doc, list) and doc:
        cases, batched = doc, True
    else:
        raise _io.FileFormatError(
            f"{path}: not a plan (a JSON object or a list of plan cases), got {_kind(doc)}"
        )
    out = []
    for i, c in enumerate(cases):
        label = c.get("label") if isinstance(c, dict) else None
        where = f"{path}, case {i}" + (f" ({label})" if label else "") if batched else str(path)
        out.append(from_json(c, where, mj_model))
    return out, batched
