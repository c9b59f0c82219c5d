r"""Multi-phase problems: `MultiPhaseOCP([ocp_a, ocp_b, ...], links=...)`, one NLP, one solve.

Phase $k$ has its own states, controls, functions, bounds and duration $D_k$ (its
`time_bounds` bound the duration); it starts where the previous one ends, $s_0 = 0$,
$s_{k+1} = s_k + D_k$.  Consecutive phases are joined by *links*, equalities at the junction
time $s_{k+1}$:

$$\ell_k(s_{k+1}, x^{(k)}(s_{k+1}^-), x^{(k+1)}(s_{k+1}^+), p) = 0,$$

by default state continuity $x^{(k+1)} - x^{(k)} = 0$; a jump or an impulsive event (a capture
that adds a target's momentum) is a link such as `lambda t, x_end, x_next, p: x_next - (x_end +
jump)`.

Transcription: the phases are stacked side by side on one normalized time $\tau \in [0, 1]$
(the phases' durations are decision parameters, `kdto._augment`): the state is
$(x^{(0)}, \dots, x^{(K-1)})$, phase $k$'s dynamics are $dx^{(k)}/d\tau = D_k f_k(s_k + D_k\tau,
\dots)$ and its running cost $D_k L_k$.  So every phase has the same number of collocation
points (one mesh in $\tau$, each phase's own mesh in time, scaled by its duration), the KKT
matrix keeps its stage band (a stage block holds all phases' variables at one $\tau$), and every
solver, both transcriptions, batches and implicit gradients apply unchanged.  Side by side, a
link would tie the stacked trajectory's first point ($x^{(k+1)}(0)$) to its last
($x^{(k)}(1)$), a block outside the band; so each junction carries a copy $c_k$ of phase $k$'s
end state as constant states, with $c_k(1) = x^{(k)}(1)$ at the last point and the link between
$c_k(0)$ and $x^{(k+1)}(0)$ at the first.  The phases' own boundary functions are boundary
constraints of the stacked problem (one that ties a phase's two ends together is the one
coupling the band leaves out, as for a single phase).

`kdto.solve(mp, p)` returns a `MultiPhaseSolution`; `mp.ocp` is the stacked `OCP` (for
`solve_batch`) and `mp.split(sol)` maps its `Solution` to phases.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from kdto._solution import Solution
from kdto.ocp import OCP

__all__ = ["MultiPhaseOCP", "MultiPhaseSolution", "Phase"]


def duration_key(k: int) -> str:
    """The decision parameter that holds phase k's duration."""
    return f"_phase{k}_duration"


@dataclasses.dataclass(frozen=True)
class _Stacked:
    """The stacked problem's functions (hashable: the phases' callables and sizes only)."""

    fns: tuple  # per phase: the user's function of this kind, or None
    n: tuple[int, ...]
    m: tuple[int, ...]
    kind: str  # "dynamics", "running", "path", "terminal", "boundary", "ineq"
    links: tuple = ()
    copies: int = 0  # the junction copies' states, after the phases' (module docstring)
    fixed: tuple = ()  # per phase: its fixed duration, or None (a decision parameter)

    def _slices(self, sizes):
        ends = np.cumsum((0,) + tuple(sizes))
        return [slice(int(a), int(b)) for a, b in zip(ends[:-1], ends[1:], strict=True)]

    def _times(self, p):
        D = [
            p[duration_key(k)] if d is None else jnp.asarray(d, jnp.result_type(float))
            for k, d in enumerate(self.fixed)
        ]
        starts = [jnp.zeros_like(D[0])]
        for d in D[:-1]:
            starts.append(starts[-1] + d)
        return D, starts

    def __call__(self, a, x0, x1, p):
        D, s = self._times(p)
        xs = self._slices(self.n)
        if self.kind in ("dynamics", "running", "path"):
            tau, x, u = a, x0, x1
        else:
            xa, xb = x0, x1
        us = self._slices(self.m)
        out = []
        for k, fn in enumerate(self.fns):
            if self.kind == "dynamics":
                t = s[k] + D[k] * tau
                out.append(D[k] * jnp.asarray(fn(t, x[xs[k]], u[us[k]], p)))
                if k == len(self.fns) - 1:
                    out.append(jnp.zeros((self.copies,), out[-1].dtype))
            elif fn is None:
                continue
            elif self.kind == "running":
                t = s[k] + D[k] * tau
                out.append(D[k] * fn(t, x[xs[k]], u[us[k]], p))
            elif self.kind == "path":
                t = s[k] + D[k] * tau
                out.append(jnp.atleast_1d(fn(t, x[xs[k]], u[us[k]], p)))
            else:
                out.append(fn(s[k] + D[k], xa[xs[k]], xb[xs[k]], p))
        if self.kind == "running" or self.kind == "terminal":
            return sum(out)
        if self.kind == "boundary":
            out = [jnp.atleast_1d(v) for v in out]
            c = sum(self.n)
            for k, link in enumerate(self.links):
                # The copy c_k of phase k's end state (constant in tau): c_k(1) = x_k(1) at the
                # last point, the link between c_k(0) and x_{k+1}(0) at the first, so no row
                # couples the two ends of the stacked trajectory (the banded KKT matrix has
                # no block between them).
                cs = slice(c, c + self.n[k])
                c += self.n[k]
                out.append(xb[cs] - xb[xs[k]])
                end, nxt = xa[cs], xa[xs[k + 1]]
                out.append(
                    jnp.atleast_1d(nxt - end if link is None else link(s[k + 1], end, nxt, p))
                )
        if self.kind == "ineq":
            out = [jnp.atleast_1d(v) for v in out]
        return jnp.concatenate(out)


class Phase(eqx.Module):
    """One phase of a `MultiPhaseSolution`: absolute times `t` (M,), states `x`, controls
    `u`, state derivatives `xdot` (d/dt) at the collocation points, its start `t0` and end
    `T`."""

    t: jnp.ndarray
    x: jnp.ndarray
    u: jnp.ndarray
    xdot: jnp.ndarray
    t0: jnp.ndarray
    T: jnp.ndarray
    transcription: object

    def interpolate(self, t):
        """`(x(t), u(t))` by the method's own interpolant (unbatched)."""
        tr = self.transcription
        return tr.interpolate(self.x, self.u, self.xdot, self.T - self.t0, t - self.t0)


class MultiPhaseSolution(eqx.Module):
    """`phases` (one `Phase` each), `parameters` (the problem's decision parameters, without
    the durations), and `solution`, the stacked problem's `Solution` (cost, status,
    multipliers, iterations)."""

    phases: tuple
    parameters: dict
    solution: Solution

    @property
    def cost(self):
        return self.solution.cost

    @property
    def status(self):
        return self.solution.status

    @property
    def converged(self):
        return self.solution.converged

    def message(self) -> str:
        return self.solution.message()


def _vector(v, size, default):
    return np.full(size, default) if v is None else np.asarray(v, float)


class MultiPhaseOCP(eqx.Module):
    """Phases solved as one problem (module docstring).

    - `phases`: a sequence of `OCP`s (array-valued fields: no callable `x0`, `xT` or bounds;
      no `t0_bounds` or `decision_parameters` of their own).  Each one's `time_bounds` bound
      its duration.
    - `links`: `None` (state continuity at every junction, the phases' state sizes equal) or
      a sequence of one entry per junction, each `None` (continuity) or a callable
      `link(t, x_end, x_next, p) -> h` meaning $h = 0$.
    - `decision_parameters`: as `OCP`'s, shared by all phases.

    `ocp` is the stacked `OCP`; the phases' functions all get `p`, with the phases'
    durations in it as `p["_phase<k>_duration"]`.
    """

    phases: tuple
    links: tuple = eqx.field(static=True)
    ocp: OCP

    def __init__(self, phases: Sequence[OCP], links=None, decision_parameters=None):
        phases = tuple(phases)
        if len(phases) < 2 or not all(isinstance(o, OCP) for o in phases):
            raise ValueError("MultiPhaseOCP field 'phases' needs two or more kdto.OCPs")
        K = len(phases)
        for k, o in enumerate(phases):
            where = f"MultiPhaseOCP field 'phases'[{k}]"
            if o.t0_bounds is not None or o.decision_parameters:
                raise ValueError(
                    f"{where}: a phase has no t0_bounds or decision_parameters of its own (its "
                    "start is the previous phase's end; pass decision_parameters to "
                    "MultiPhaseOCP)"
                )
            for name in ("x0", "xT", "state_bounds", "control_bounds", "time_bounds"):
                if callable(getattr(o, name)):
                    raise ValueError(f"{where}: '{name}' must be arrays here, not a callable")
            if o.time_bounds[0] <= 0 and o.fixed_time:
                raise ValueError(f"{where}: a phase's duration must be positive")
        if links is None:
            links = (None,) * (K - 1)
        links = tuple(links)
        if len(links) != K - 1 or not all(v is None or callable(v) for v in links):
            raise ValueError(
                f"MultiPhaseOCP field 'links' needs {K - 1} entries (None or a callable "
                "link(t, x_end, x_next, p)), one per junction"
            )
        for k, link in enumerate(links):
            if link is None and phases[k].num_states != phases[k + 1].num_states:
                raise ValueError(
                    f"MultiPhaseOCP field 'links'[{k}]: continuity needs equal state sizes "
                    f"({phases[k].num_states} and {phases[k + 1].num_states}); give a link"
                )
        n = tuple(o.num_states for o in phases)
        m = tuple(o.num_controls for o in phases)
        params = dict(decision_parameters or {})
        fixed = []
        for k, o in enumerate(phases):
            lo, hi = (float(v) for v in o.time_bounds)
            if o.fixed_time:
                fixed.append(lo)  # a fixed duration is a number, not a bounded unknown
                continue
            fixed.append(None)
            guess = 0.5 * (lo + hi) if math.isfinite(hi) else max(lo, 1.0)
            # A positive floor keeps the time scaling of the phase nondegenerate.
            params[duration_key(k)] = (max(lo, 1e-6 * max(guess, 1.0)), hi, guess)
        fixed = tuple(fixed)

        copies = sum(n[:-1])

        def stacked(kind, attr, **kw):
            fns = tuple(getattr(o, attr) for o in phases)
            if kind != "dynamics" and all(f is None for f in fns) and not kw.get("links"):
                return None
            return _Stacked(fns, n, m, kind, copies=copies, fixed=fixed, **kw)

        cat = lambda vs: np.concatenate([np.asarray(v, float) for v in vs])

        def end_bounds(name):
            lo, hi = [], []
            for o in phases:
                b = getattr(o, name)
                lo.append(_vector(None if b is None else b[0], o.num_states, -np.inf))
                hi.append(_vector(None if b is None else b[1], o.num_states, np.inf))
            return cat(lo + [np.full(copies, -np.inf)]), cat(hi + [np.full(copies, np.inf)])

        self.phases = phases
        self.links = links
        self.ocp = OCP(
            dynamics=stacked("dynamics", "dynamics"),
            running_cost=stacked("running", "running_cost"),
            terminal_cost=stacked("terminal", "terminal_cost"),
            path_constraints=stacked("path", "path_constraints"),
            path_equalities=stacked("path", "path_equalities"),
            boundary_constraints=stacked("boundary", "boundary_constraints", links=links),
            boundary_inequalities=stacked("ineq", "boundary_inequalities"),
            x0=cat([o.x0 for o in phases] + [np.full(copies, np.nan)]),
            xT=cat([o.xT for o in phases] + [np.full(copies, np.nan)]),
            state_bounds=(cat([o.state_bounds[0] for o in phases] + [np.full(copies, -np.inf)]),
                          cat([o.state_bounds[1] for o in phases] + [np.full(copies, np.inf)])),
            control_bounds=(cat([o.control_bounds[0] for o in phases]),
                            cat([o.control_bounds[1] for o in phases])),
            x0_bounds=end_bounds("x0_bounds"),
            xT_bounds=end_bounds("xT_bounds"),
            time_bounds=(1.0, 1.0),
            num_states=sum(n) + copies,
            num_controls=sum(m),
            decision_parameters=params,
        )  # fmt: skip

    def split(self, sol: Solution) -> MultiPhaseSolution:
        """The phases of a `Solution` of `self.ocp` (batched or not)."""
        n = [o.num_states for o in self.phases]
        m = [o.num_controls for o in self.phases]
        xe, ue = np.cumsum([0] + n), np.cumsum([0] + m)
        D = [
            sol.parameters[duration_key(k)] if not o.fixed_time else jnp.full_like(sol.T, lo)
            for k, (o, lo) in enumerate((o, float(o.time_bounds[0])) for o in self.phases)
        ]
        start = jnp.zeros_like(D[0])
        phases = []
        for k in range(len(n)):
            xs, us = slice(int(xe[k]), int(xe[k + 1])), slice(int(ue[k]), int(ue[k + 1]))
            Dk = D[k][..., None]
            phases.append(
                Phase(
                    t=start[..., None] + Dk * sol.t,
                    x=sol.x[..., xs],
                    u=sol.u[..., us],
                    xdot=sol.xdot[..., xs] / Dk[..., None],
                    t0=start,
                    T=start + D[k],
                    transcription=sol.transcription,
                )
            )
            start = start + D[k]
        durations = {duration_key(k) for k in range(len(n))}
        params = {k: v for k, v in sol.parameters.items() if k not in durations}
        return MultiPhaseSolution(phases=tuple(phases), parameters=params, solution=sol)
