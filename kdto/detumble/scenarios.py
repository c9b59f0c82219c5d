r"""Named detumbling scenarios from the paper (Section 4, Tables 3-4, Figs. 5-16).

Each scenario is a set of `kdto.detumble.problem.DetumbleParams` (a batch is a leading axis on every
leaf, solved with one `vmap`), the static `DetumbleConfig`, and labels.

- `paper-4.1`: s_ini = (0, 0, 0.4, 0, 0, 0; 0.1, 0.05, 0, 0, 0, 0), s_fin = (0, 0, 0.3, 0...),
  w1 = w2 = 1, wf = 0, wt = 1, w3 = 0 (Section 4.1).
- `paper-4.1-min-force`: the comparison objective of ref. [21], w1 T + int |F_l|^2 + |F_r|^2.
- `paper-table4`: target mass/inertia 100/20, 110/22, 120/24 with the base at 100/20 (Table 4);
  each optimized (Fig. 8), and the nominal plan replayed on the heavier targets (Fig. 9).
- `paper-fig10`: initial linear velocity (0.20, 0.10, 0), (0.22, 0.11, 0), (0.24, 0.12, 0).
- `paper-4.2`: initial velocity (0.15, 0.10, 0, 0.05, 0.04, 0.03), w3 = 0 and w3 = 1.
- `random-N`: N random tumbling initial states within the workspace (for benchmarks).
- `near-4.1-N`: N perturbations of `paper-4.1` (position within 5 cm, each initial linear
  velocity component scaled by a factor in [0.5, 1.5], small attitude and rates): the
  "paper-4.1-sized" batch of the GPU throughput goal.

For `random-N` and `near-4.1-N`, 1 <= N <= `MAX_STATES` (100,000; every member's parameters
are built in memory up front); their states are drawn, checked and closed by inverse kinematics
vectorized, in blocks of `_BLOCK` states, with progress on the `kdto` logger for large N.
`names()` lists the names, `catalog()` the names with one-line descriptions (`kdto scenarios`),
and `parse(name)` checks a name without building anything.

Note on `paper-4.2`: the paper gives the initial velocity as a 6-vector (0.15, 0.10, 0, 0.05,
0.04, 0.03); its last three entries are read as Euler-angle rates (the state of eq. 21).  The
paper does not say in what unit $M_{J_g}$ enters eq. 31.  This robot's raw manipulability is
~1e-3 (1.02e-3 at the start), so with w3 = 1 on the raw value the term is ~1e-3 of the cost
and changes nothing (measured: the minimum along the manoeuvre stays at 4.1e-5).  In units of
its initial value the term rewards time itself ($w_1 T + w_3\int -M/M_0\,dt$ falls with T
while $M > M_0 w_1/w_3$): with w3 = 1 the final time runs to T_max = 60 s.  So `paper-4.2`
measures $M_{J_g}$ in units of `MANIP_UNIT` = 10 times its initial value (`manip_scale`), where
the manipulability term can never pay for a longer manoeuvre on its own: w3 = 1 raises the
integrated manipulability 13 % for 0.47 s more time (its minimum, unlike the paper's w3 = 0
case, stays about the same); both cases need the plan's mesh recovery (benchmarks/RESULTS.md,
Sec. 4.2).
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from kdto.detumble import problem as dt
from kdto.detumble import robot as rb
from kdto.detumble.robot import RobotModel
from kdto.detumble.validation import validate_params

__all__ = [
    "Scenario",
    "get",
    "names",
    "catalog",
    "parse",
    "stack_params",
    "random_params",
    "near_41_params",
    "MAX_STATES",
]

log = logging.getLogger("kdto")
# The largest N of `random-N` / `near-4.1-N` (their parameters, ~5 kB a member, are built up
# front; a larger sweep is several runs or `kdto.solve_stream`).
MAX_STATES = 100_000
# States per vectorized block (pose draws, reach checks, inverse kinematics); one compile each.
_BLOCK = 1024
_DESCRIPTIONS = {
    "paper-4.1": "min detumbling time + base disturbance torque (Sec. 4.1)",
    "paper-4.1-min-force": "min detumbling time + arm forces, ref. [21] (Sec. 4.1)",
    "paper-table4": "target mass/inertia uncertainty, base 100 kg / 20 kg m^2 (Table 4, Figs. 8-9)",
    "paper-fig10": "larger initial velocity, larger disturbance (Fig. 10)",
    "paper-4.2": "singularity avoidance: w3 = 0 and w3 = 1 (Sec. 4.2, Figs. 11-16)",
    "random-N": "N random tumbling initial states within the workspace (benchmarks)",
    "near-4.1-N": "N perturbations of paper-4.1 (position, velocity, attitude and rates)",
}

# The unit of M_Jg in `paper-4.2`, as a multiple of its value at the start (module docstring).
MANIP_UNIT = 10.0
S_INI_41 = (0.0, 0.0, 0.4, 0.0, 0.0, 0.0, 0.1, 0.05, 0.0, 0.0, 0.0, 0.0)
S_FIN = (0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass
class Scenario:
    """A named problem: `params` (batched when `batched`), `config`, one label per case."""

    name: str
    description: str
    params: dt.DetumbleParams
    config: dt.DetumbleConfig
    labels: list[str]
    batched: bool
    extra: dict = field(default_factory=dict)

    @property
    def size(self) -> int:
        return len(self.labels)

    def case(self, i: int) -> dt.DetumbleParams:
        if not self.batched:
            if i != 0:
                raise IndexError(i)
            return self.params
        return jax.tree_util.tree_map(lambda a: a[i], self.params)


def stack_params(ps: list[dt.DetumbleParams]) -> dt.DetumbleParams:
    """Stack parameter sets along a new leading axis (a batch for `vmap`)."""
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *ps)


def _params_of_states(model: RobotModel, states, **kw) -> dt.DetumbleParams:
    """`make_params` for many initial states, vectorized: the chain-closing joint angles of all
    of them from vmapped inverse kinematics in blocks of `_BLOCK` (one call per member took
    minutes at N = 1024), one `make_params` for the shared fields, and the batch checked at
    once (`kdto.detumble.validation.validate_params`).  A member whose chain the batch IK does not close goes
    through `make_params` on its own (which retries and names the failure)."""

    S = np.asarray(np.stack(states), dtype=np.float64)
    n = len(S)
    dtype = model.base_mass.dtype
    Q = np.zeros((n, model.num_joints))
    res = np.zeros(n)
    size = n if n <= _BLOCK else _BLOCK  # a fixed block shape for large N: one compile
    for a in range(0, n, size):
        blk = S[a : a + size]
        m = len(blk)
        blk = jnp.asarray(np.concatenate([blk, np.repeat(blk[-1:], size - m, 0)]), dtype)
        q = _closing_batch(model, blk)
        Q[a : a + m] = np.asarray(q)[:m]
        res[a : a + m] = np.asarray(jnp.max(jnp.abs(_closure_batch(model, q, blk)), axis=(1, 2)))[:m]  # fmt: skip
        if n > _BLOCK:
            log.info("kdto: inverse kinematics %d/%d states", a + m, n)
    tol = max(1e-9, 100 * float(jnp.finfo(dtype).eps))
    first = dt.make_params(model, S[0], S_FIN, q_ini=Q[0] if res[0] <= tol else None, **kw)
    manip = None
    if isinstance(kw.get("manip_scale"), str):  # "initial": each member's own
        manip = np.asarray(_manip_batch(model, jnp.asarray(Q, dtype)))
    for i in np.flatnonzero(res > tol):  # make_params retries and names the failure
        p_i = first if i == 0 else dt.make_params(model, S[i], S_FIN, **kw)
        Q[i] = np.asarray(p_i.q_ini)
        if manip is not None:
            manip[i] = float(p_i.manip_scale)
    p = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), first)
    new = (jnp.asarray(S, dtype), jnp.asarray(Q, dtype))
    p = eqx.tree_at(lambda r: (r.s_ini, r.q_ini), p, new)
    if manip is not None:
        p = eqx.tree_at(lambda r: r.manip_scale, p, jnp.asarray(manip, dtype))
    validate_params(p, batched=True)
    return p


_closing_batch = jax.jit(jax.vmap(rb.closing_configuration, in_axes=(None, 0)))
_closure_batch = jax.jit(jax.vmap(rb.closure_residual, in_axes=(None, 0, 0)))
_manip_batch = jax.jit(jax.vmap(rb.manipulability, in_axes=(None, 0)))
_reach_batch = jax.jit(jax.vmap(dt.reach_ratios, in_axes=(None, 0)))


def _uniform(u, lo, hi):
    """`Generator.uniform(lo, hi)` of the standard draws `u` (the same numbers, bit for bit)."""
    return lo + (hi - lo) * u


def random_params(model: RobotModel, n: int, seed: int = 0, **kw) -> dt.DetumbleParams:
    """`n` random tumbling states: position within 0.15 m of (0, 0, 0.4), small Euler angles,
    linear velocity up to 0.15 m/s per axis, Euler rates up to 0.05 rad/s; the paper's 4.1
    weights and s_fin.  A pose is drawn again while an arm would be stretched beyond 0.85 of
    its reach (`kdto.detumble.robot.reach_ratios`), so every start lies inside the workspace constraint
    with room to stop.  Batched along the leading axis.

    Vectorized: blocks of `_BLOCK` draws of 6 numbers each have their reach checked at once,
    then are read in order as the one-state-at-a-time sampler would (a pose, redrawn until
    accepted, then its velocities), so the states are the same as that sampler's."""
    rng = np.random.default_rng(seed)
    states = np.zeros((n, 12))
    k, pose = 0, None  # states done; the accepted pose waiting for its velocities
    while k < n:
        u = rng.random((_BLOCK, 6))
        cand = np.zeros((_BLOCK, 12))
        cand[:, :3] = np.array([0.0, 0.0, 0.4]) + _uniform(u[:, :3], -0.15, 0.15)
        cand[:, 3:6] = _uniform(u[:, 3:], -0.2, 0.2)
        ok = np.asarray(jnp.max(_reach_batch(model, jnp.asarray(cand)), axis=1)) <= 0.85
        for j in range(_BLOCK):
            if pose is None:
                if ok[j]:
                    pose = cand[j, :6]
                continue
            states[k, :6] = pose
            states[k, 6:9] = _uniform(u[j, :3], -0.15, 0.15)
            states[k, 9:12] = _uniform(u[j, 3:], -0.05, 0.05)
            k, pose = k + 1, None
            if k == n:
                break
        if n > _BLOCK:
            log.info("kdto: random states %d/%d", k, n)
    return _params_of_states(model, states, **kw)


def near_41_params(model: RobotModel, n: int, seed: int = 0, **kw) -> dt.DetumbleParams:
    """`n` perturbations of `paper-4.1`'s initial state: position within 0.05 m of (0, 0, 0.4),
    linear velocity (0.1, 0.05, 0) scaled per component by U(0.5, 1.5) plus U(-0.01, 0.01) in z,
    Euler angles within 0.05 rad, Euler rates within 0.01 rad/s; the 4.1 weights and s_fin.
    Vectorized (12 draws per state, in the order of a one-state-at-a-time sampler)."""
    u = np.random.default_rng(seed).random((n, 12))
    s = np.tile(np.array(S_INI_41), (n, 1))
    s[:, :3] += _uniform(u[:, :3], -0.05, 0.05)
    s[:, 3:6] = _uniform(u[:, 3:6], -0.05, 0.05)
    s[:, 6:8] *= _uniform(u[:, 6:8], 0.5, 1.5)
    s[:, 8] = _uniform(u[:, 8], -0.01, 0.01)
    s[:, 9:12] = _uniform(u[:, 9:12], -0.01, 0.01)
    return _params_of_states(model, list(s), **kw)


def names() -> list[str]:
    return list(_DESCRIPTIONS)


def catalog() -> list[tuple[str, str]]:
    """(name, one-line description) of every scenario; `random-N` / `near-4.1-N` are families."""
    rng = f" (1 <= N <= {MAX_STATES:,})"
    return [(k, v + (rng if k.endswith("-N") else "")) for k, v in _DESCRIPTIONS.items()]


def parse(name: str) -> tuple[str, int | None]:
    """Check a scenario name without building anything: `(name, None)` for a fixed scenario,
    `("random", N)` / `("near-4.1", N)` for the families; a `ValueError` with a one-line
    message otherwise (unknown name, N < 1, N > `MAX_STATES`)."""
    if name in _DESCRIPTIONS and not name.endswith("-N"):
        return name, None
    m = re.fullmatch(r"(random|near-4\.1)-(\d+)", name)
    if m:
        n = int(m.group(2))
        if n < 1:
            raise ValueError(f"{m.group(1)}-N needs N >= 1")
        if n > MAX_STATES:
            raise ValueError(
                f"{m.group(1)}-N needs N <= {MAX_STATES} (got {n}): every member's parameters "
                "are built in memory before solving; run a smaller batch"
            )
        return m.group(1), n
    raise ValueError(
        f"unknown scenario {name!r}; known: {', '.join(names())} (N from 1 to {MAX_STATES}); "
        "`kdto scenarios` lists them"
    )


def get(name: str, model: RobotModel | None = None, attitude: str = "euler") -> Scenario:
    """The scenario called `name` (see the module docstring); `random-8` etc. for random-N."""
    from kdto.detumble import models

    kind, n = parse(name)  # before any work: a bad name fails at once
    model = model or models.load()
    config = dt.DetumbleConfig(attitude=attitude)
    if name == "paper-4.1":
        p = dt.make_params(model, S_INI_41, S_FIN)
        return Scenario(
            name,
            _DESCRIPTIONS[name],
            p,
            config,
            ["paper-4.1"],
            False,
        )
    if name == "paper-4.1-min-force":
        p = dt.make_params(model, S_INI_41, S_FIN, w2=0.0, w_force=1.0)
        return Scenario(name, _DESCRIPTIONS[name], p, config, [name], False)
    if name == "paper-table4":
        base = model.with_base(100.0, (20.0, 20.0, 20.0))
        cases, labels = [], []
        for m, I, lab in ((100.0, 20.0, "0%"), (110.0, 22.0, "10%"), (120.0, 24.0, "20%")):
            robot = base.with_target(m, (I, I, I))
            cases.append(dt.make_params(robot, S_INI_41, S_FIN))
            labels.append(f"target {m:g} kg / {I:g} kg m^2 ({lab})")
        return Scenario(
            name, _DESCRIPTIONS[name],
            stack_params(cases), config, labels, True, {"replay_nominal": True},
        )  # fmt: skip
    if name == "paper-fig10":
        cases, labels = [], []
        for v in ((0.20, 0.10, 0.0), (0.22, 0.11, 0.0), (0.24, 0.12, 0.0)):
            s = np.array(S_INI_41)
            s[6:9] = v
            cases.append(dt.make_params(model, s, S_FIN))
            labels.append(f"v0 = ({v[0]:.2f}, {v[1]:.2f}, {v[2]:.2f}) m/s")
        return Scenario(
            name,
            _DESCRIPTIONS[name],
            stack_params(cases),
            config,
            labels,
            True,
        )
    if name == "paper-4.2":
        s = np.array(S_INI_41)
        s[6:12] = (0.15, 0.10, 0.0, 0.05, 0.04, 0.03)
        # M_Jg in units of MANIP_UNIT x its value at the start (module docstring).
        m0 = float(dt.make_params(model, s, S_FIN, manip_scale="initial").manip_scale)
        unit = MANIP_UNIT * m0
        cases = [dt.make_params(model, s, S_FIN, w3=w3, manip_scale=unit) for w3 in (0.0, 1.0)]
        config = dt.DetumbleConfig(attitude=attitude, joints=True)
        return Scenario(
            name, _DESCRIPTIONS[name],
            stack_params(cases), config, ["w3 = 0", "w3 = 1"], True,
        )  # fmt: skip
    near = kind == "near-4.1"
    return Scenario(
        name,
        f"{n} perturbations of paper-4.1" if near else f"{n} random tumbling initial states",
        (near_41_params if near else random_params)(model, n),
        config,
        [f"#{i}" for i in range(n)],
        True,
    )
