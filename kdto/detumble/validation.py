"""The check of detumbling parameters as the planner and the scenarios receive them
(`validate_params`): everything `kdto.detumble.problem.make_params` checks, again, so that
parameters edited afterwards fail in seconds with the field's name, not after a compile."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from kdto.detumble import problem as dt
from kdto.detumble import robot as rb

__all__ = ["validate_params"]

_closure_vmap = jax.jit(jax.vmap(rb.closure_residual))
_reach_vmap = jax.jit(jax.vmap(dt.reach_ratios))
_WEIGHTS = ("w1", "w2", "w3", "wf", "wt", "w_force", "rho")
_SHAPES = {
    **{k: () for k in (*_WEIGHTS, "beta_margin", "T_min", "T_max", "reach_fraction")},
    "manip_scale": (),
    **{k: (12,) for k in ("s_ini", "s_fin")},
    **{k: (3,) for k in ("pos_lo", "pos_hi", "angle_max", "f_max", "tau_max")},
}


def validate_params(params: dt.DetumbleParams, batched: bool = False) -> None:
    """Check detumbling parameters again as `plan` / `plan_batch` receive them: the checks of
    `kdto.detumble.problem.make_params` (shapes, finite values, weights >= 0 and w1 > 0, positive
    limits and masses, boxes, 0 < T_min <= T_max, reach_fraction in (0, 1], manip_scale > 0,
    s_ini / s_fin inside the boxes and the arms' reach) and that `q_ini` closes the chain on
    `s_ini`, so parameters edited after `make_params` (`eqx.tree_at`) fail here, in seconds,
    not after a compile.  A `ValueError` names the field (and the batch member).  With
    `batched`, every leaf has a leading batch axis.  Skipped for traced values."""
    if not isinstance(params, dt.DetumbleParams):
        raise TypeError(
            f"expected kdto.detumble.problem.DetumbleParams; got {type(params).__name__}"
        )
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(params)):
        return
    if not batched:  # one code path: a batch of one
        params = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], params)
    B = np.shape(params.w1)[:1]

    def fail(mask, msg):
        bad = np.flatnonzero(np.asarray(mask).reshape(len(mask), -1).any(-1))
        if bad.size:
            where = f" (batch member {bad[0]})" if batched else ""
            raise ValueError(f"{msg}{where}; were the parameters edited after make_params?")

    shapes = {**_SHAPES, "q_ini": (params.robot.num_joints,)}
    v = {}
    for k, shape in shapes.items():
        a = np.asarray(getattr(params, k), dtype=np.float64)
        if a.shape != B + shape:
            got = a.shape if batched else a.shape[1:]
            raise ValueError(f"detumble parameter '{k}' must have shape {shape}; got {got}")
        fail(~np.isfinite(a), f"detumble parameter '{k}' must be finite")
        v[k] = a
    for k in _WEIGHTS:
        fail(v[k] < 0, f"detumble weight '{k}' must be >= 0; got {v[k].min()}")
    fail(v["w1"] <= 0, "detumble weight 'w1' must be > 0 (otherwise the time is unbounded)")
    for k in ("f_max", "tau_max", "angle_max"):
        fail(v[k] <= 0, f"detumble parameter '{k}' must be positive")
    beta = v["beta_margin"]
    fail((beta < 0) | (beta >= math.pi / 2), "detumble parameter 'beta_margin' must be in [0, pi/2)")  # fmt: skip
    lo, hi, eta = v["pos_lo"], v["pos_hi"], v["reach_fraction"]
    fail(lo > hi, "detumble bounds: pos_lo > pos_hi")
    fail((eta <= 0) | (eta > 1), "detumble parameter 'reach_fraction' must be in (0, 1]")
    fail(~((v["T_min"] > 0) & (v["T_min"] <= v["T_max"])), "detumble bounds: need 0 < T_min <= T_max")  # fmt: skip
    fail(~(v["manip_scale"] > 0), "detumble parameter 'manip_scale' must be > 0")
    for what, m in (("target", params.robot.target.mass), ("base", params.robot.base_mass)):
        fail(~(np.asarray(m, dtype=np.float64) > 0), f"{what} mass must be positive")
    inf = np.full_like(beta, np.inf)
    bmax = np.minimum(v["angle_max"], np.stack([inf, math.pi / 2 - beta, inf], axis=-1))
    dtype = params.robot.base_mass.dtype
    for name in ("s_ini", "s_fin"):
        s = v[name]
        fail((s[:, :3] < lo) | (s[:, :3] > hi), f"detumble '{name}' position lies outside [pos_lo, pos_hi]")  # fmt: skip
        fail(np.abs(s[:, 3:6]) > bmax, f"detumble '{name}' Euler angles exceed their bounds")
        ratio = np.asarray(_reach_vmap(params.robot, jnp.asarray(s, dtype)))
        fail(ratio > eta[:, None] + 1e-9, f"detumble '{name}' pose is beyond the arms' reach (|W - S| / (L1 + L2) up to {ratio.max():.4f} > reach_fraction)")  # fmt: skip
    res = _closure_vmap(params.robot, jnp.asarray(v["q_ini"], dtype), jnp.asarray(v["s_ini"], dtype))  # fmt: skip
    res = np.max(np.abs(np.asarray(res)), axis=(1, 2))
    tol = max(1e-7, 1000 * float(jnp.finfo(dtype).eps))
    fail(res > tol, f"detumble 'q_ini' does not close the arms on 's_ini' (closure residual {res.max():.2e} > {tol:.0e})")  # fmt: skip
