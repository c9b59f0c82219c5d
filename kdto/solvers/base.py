r"""The solver protocol and the vocabulary every solver of `kdto.solve` shares.

A solver works on a flat NLP (`AbstractNLP`)

$$\min_z f(z) \quad \text{s.t.} \quad c(z) = 0,\; g(z) \le 0,\; l \le z \le u,$$

through four methods (optimistix's `AbstractIterativeSolver` is the model):

- `init(nlp, z0) -> state`: the first iterate and the solver's bookkeeping (a pytree);
- `step(nlp, state) -> state`: one iteration (pure; run inside `lax.while_loop`, `vmap`-able:
  every batch member carries its own state and status);
- `terminate(nlp, state) -> bool`: whether this member is done;
- `postprocess(nlp, state) -> SolverResult`: the one typed result every solver returns (the
  iterate, its multipliers, status and counters), which `kdto.solve` turns into a `Solution`
  and differentiates through (`kdto._implicit`).

`kdto.solvers.driver` runs the loop (the same one for `solve`, `solve_batch` and
`solve_stream`).  Options live on the solver object they configure; every field is static
(changing one recompiles).  Tolerances left `None` take the dtype's default
(`DEFAULT_TOLERANCES`: 1e-7 / 1e-6 in float64, 1e-5 / 1e-4 in float32).
"""

from __future__ import annotations

import abc
import logging
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from kdto._solution import DEFAULT_TOLERANCES

#: Where `verbose=True` solvers write their per-iteration lines (INFO) and `kdto.solve` its
#: compile times.
logger = logging.getLogger("kdto")


def _log_line(fmt: str, done, *values) -> None:
    """The host side of a verbose iteration line (`jax.debug.callback`); a batch member that
    is already done (still stepped, and discarded, by a vmapped `while_loop`) prints nothing."""
    if not bool(done):
        logger.info(fmt, *(v.item() for v in values))


def log_iteration(fmt: str, done, *values) -> None:
    """One verbose line from inside the compiled solver (`verbose=True`)."""
    jax.debug.callback(lambda d, *v: _log_line(fmt, d, *v), done, *values)


# -- the NLP a solver sees ------------------------------------------------------------------


class AbstractNLP(eqx.Module):
    """A flat NLP: `evaluate(z) -> (f, c, g)` and box bounds `lower`, `upper` (±inf allowed).

    The structure hooks have defaults for an unstructured NLP; `kdto._nlp.CollocationNLP`
    overrides them (and adds `newton_system`, the stage-structured Hessian the Newton-type
    solvers factor)."""

    # Subclasses declare the fields `lower` and `upper` (arrays of the size of z); they are not
    # declared here so that a subclass keeps its own field order.

    @abc.abstractmethod
    def evaluate(self, z) -> tuple:
        """(f, c, g): objective, equality and inequality constraint values at `z`."""

    @property
    def free_time(self) -> bool:
        """Whether the last entry of z is a free final time (a border of the KKT band)."""
        return False

    def fixed_mask(self):
        """Entries of z that are placeholders for eliminated (fixed) values, never read."""
        return jnp.zeros(self.lower.shape, bool)

    def continuation_mask(self):
        """Entries of z held at their start while a solver's time continuation is on."""
        return jnp.zeros(self.lower.shape, bool)

    def linearize(self, z) -> AutodiffLinearization:
        """Values of `evaluate` at `z` with `vjp(cot)` and `jvp(d)` products (an unstructured
        NLP: `jax.vjp` / `jax.linearize`; `CollocationNLP` assembles them from per-point
        Jacobians, `kdto._linearize`)."""
        values, vjp_fn = jax.vjp(self.evaluate, z)
        _, jvp_fn = jax.linearize(self.evaluate, z)
        return AutodiffLinearization(values=values, vjp_fn=vjp_fn, jvp_fn=jvp_fn)


class AutodiffLinearization(eqx.Module):
    """`AbstractNLP.linearize`'s result: `values` (f, c, g), `vjp(cot)` = J^T cot, `jvp(d)` =
    J d (the interface of `kdto._linearize.Linearization`)."""

    values: tuple
    vjp_fn: Callable
    jvp_fn: Callable

    def vjp(self, cot):
        return self.vjp_fn(cot)[0]

    def jvp(self, d):
        return self.jvp_fn(d)


class FlatNLP(AbstractNLP):
    """An `AbstractNLP` from a function: `FlatNLP(evaluate, lower, upper)` (tests, small
    problems without collocation structure; the Newton-type solvers need `CollocationNLP`)."""

    fn: Callable = eqx.field(static=True)
    lower: Float[Array, " nz"]
    upper: Float[Array, " nz"]

    def evaluate(self, z):
        return self.fn(z)


class KKTMultipliers(eqx.Module):
    """A solver's multipliers in scaled NLP units (PHR sign convention, L = f + lam.c + nu.g):
    equalities `lam`, inequalities `nu`, lower and upper bounds `nu_lo`, `nu_hi`.  (The
    `Solution`'s `kdto.Multipliers` are these, unscaled and split by constraint kind.)"""

    lam: Float[Array, " ne"]
    nu: Float[Array, " ni"]
    nu_lo: Float[Array, " nz"]
    nu_hi: Float[Array, " nz"]


class Violation(eqx.Module):
    equality: Float[Array, ""]
    inequality: Float[Array, ""]
    bounds: Float[Array, ""]

    @property
    def total(self):
        return jnp.maximum(jnp.maximum(self.equality, self.inequality), self.bounds)


def maxabs(a):
    return jnp.max(jnp.abs(a), initial=0.0)


def clip(z, lo, hi):
    # `where` rather than `clip`: at z == bound the gradient passes through unhalved.
    return jnp.where(z > hi, hi, jnp.where(z < lo, lo, z))


def bound_gaps(nlp: AbstractNLP, z):
    """(l - z, z - u) with -inf where the bound is infinite (those terms never activate)."""
    flo, fhi = jnp.isfinite(nlp.lower), jnp.isfinite(nlp.upper)
    lo = jnp.where(flo, jnp.where(flo, nlp.lower, 0.0) - z, -jnp.inf)
    hi = jnp.where(fhi, z - jnp.where(fhi, nlp.upper, 0.0), -jnp.inf)
    return lo, hi


def phr_inequality(nu, gap, mu):
    """The PHR term of inequalities `gap <= 0` with multipliers `nu` and penalty `mu`."""
    return jnp.sum(jnp.square(jnp.maximum(0.0, nu + mu * gap)) - jnp.square(nu)) / (2 * mu)


def violation(nlp: AbstractNLP, z) -> tuple[Violation, tuple]:
    """Max violation of each constraint kind at `z` (functions evaluated inside the box), and
    the values (f, c, g) there."""
    values = nlp.evaluate(clip(z, nlp.lower, nlp.upper))
    return violation_of(nlp, z, values), values


def violation_of(nlp: AbstractNLP, z, values) -> Violation:
    """`violation`'s `Violation` at `z` from the values (f, c, g) already evaluated there."""
    _, c, g = values
    lo, hi = bound_gaps(nlp, z)
    v = Violation(
        equality=maxabs(c),
        inequality=jnp.max(jnp.maximum(g, 0.0), initial=0.0),
        bounds=jnp.maximum(
            jnp.max(jnp.maximum(lo, 0.0), initial=0.0), jnp.max(jnp.maximum(hi, 0.0), initial=0.0)
        ),
    )
    return v


# -- the protocol ---------------------------------------------------------------------------


class SolverResult(eqx.Module):
    """What every solver's `postprocess` returns (one batch member; a batch axis under vmap).

    - `z`: the final iterate (scaled); `multipliers`: its `KKTMultipliers`;
    - `status`: a `kdto.RESULTS` code; `violation`: its `Violation`;
    - `steps`: iterations of the solver (augmented Lagrangian: outer iterations); `inner_steps`:
      all inner iterations (the interior point: the same as `steps`);
    - `kkt`: the scaled optimality error it stopped at;
    - `penalty`: the penalty weight in use (augmented Lagrangian $\\mu$; interior point: the
      condensing weight $\\rho$); `barrier`: the final barrier weight (0 without a barrier),
      which sets the active-set threshold of the implicit gradient."""

    z: Float[Array, " nz"]
    multipliers: KKTMultipliers
    status: Int[Array, ""]
    violation: Violation
    steps: Int[Array, ""]
    inner_steps: Int[Array, ""]
    kkt: Float[Array, ""]
    penalty: Float[Array, ""]
    barrier: Float[Array, ""]


class AbstractSolver(eqx.Module):
    """The protocol of `kdto.solve`'s solvers (module docstring).  Subclasses are equinox
    Modules whose fields are their options, e.g. `InteriorPoint(max_steps=200)`."""

    constraint_tol: eqx.AbstractVar[float | None]
    optimality_tol: eqx.AbstractVar[float | None]
    verbose: eqx.AbstractVar[bool]

    @abc.abstractmethod
    def init(self, nlp: AbstractNLP, z0, warm: KKTMultipliers | None = None):
        """The first state from the starting point `z0`; `warm`, the multipliers of an earlier
        solve of an NLP of the same layout (a warm start), or `None`."""

    @abc.abstractmethod
    def step(self, nlp: AbstractNLP, state):
        """One iteration."""

    @abc.abstractmethod
    def terminate(self, nlp: AbstractNLP, state) -> Bool[Array, ""]:
        """Whether this member is done (converged, failed, or out of iterations)."""

    @abc.abstractmethod
    def postprocess(self, nlp: AbstractNLP, state) -> SolverResult:
        """The `SolverResult` of a final state."""

    def as_runtime(self, dtype) -> AbstractSolver:
        """This solver with its runtime options (those only the compiled solve's arithmetic
        reads) as 0-d arrays, so that they are arguments of the compiled program, not part of
        its cache key: `kdto.solve` calls it after its checks.  A solver without runtime
        options returns itself."""
        del dtype
        return self

    def _runtime_tolerances(self, dtype) -> AbstractSolver:
        """`as_runtime` for a solver whose runtime options are `constraint_tol` and
        `optimality_tol` (their defaults in `dtype` where `None`, as arrays of `dtype`) and a
        `max_steps` field (an int32 array)."""
        ctol, otol = self.tolerances(dtype)
        values = (
            jnp.asarray(ctol, dtype), jnp.asarray(otol, dtype), jnp.asarray(self.max_steps, jnp.int32)
        )  # fmt: skip
        where = lambda s: (s.constraint_tol, s.optimality_tol, s.max_steps)
        return eqx.tree_at(where, self, values, is_leaf=lambda x: x is None)

    @property
    def linear_solver(self):
        """The linear solver that factors the stage-structured Newton systems of `nlp`."""
        from kdto.solvers.linear import BlockCholesky

        return BlockCholesky()

    def tolerances(self, dtype) -> tuple[float, float]:
        """(constraint_tol, optimality_tol), the dtype's defaults where `None` (numbers, or
        inside a compiled solve the arrays `kdto.solve` passed them as)."""
        default = DEFAULT_TOLERANCES.get(jnp.dtype(dtype).name, DEFAULT_TOLERANCES["float64"])
        given = (self.constraint_tol, self.optimality_tol)
        return tuple(
            d if v is None else v if eqx.is_array(v) else float(v)
            for d, v in zip(default, given, strict=True)
        )

    def _check_common(self) -> None:
        for name in ("constraint_tol", "optimality_tol"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ValueError(f"{type(self).__name__}.{name} must be positive; got {value!r}")


def check_positive(obj, *names, integer: bool = False) -> None:
    """A `ValueError` naming `Class.field` for each field of `obj` that is not positive."""
    for name in names:
        value = getattr(obj, name)
        bad = not isinstance(value, int | float) or isinstance(value, bool) or not value > 0
        if integer and not bad:
            bad = int(value) != value
        if bad:
            kind = "a positive integer" if integer else "positive"
            raise ValueError(f"{type(obj).__name__}.{name} must be {kind}; got {value!r}")


def check_count(obj, *names) -> None:
    """A `ValueError` naming `Class.field` for each field of `obj` that is not an integer >= 0."""
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f"{type(obj).__name__}.{name} must be an integer >= 0; got {value!r}")


# -- the inner solvers of the augmented Lagrangian ------------------------------------------


class InnerResult(eqx.Module):
    """An inner minimization's result: the point, the merit's value and gradient norm there,
    iterations, finiteness, and (barrier Newton) the bound multipliers."""

    z: Float[Array, " nz"]
    value: Float[Array, ""]
    grad_norm: Float[Array, ""]
    iterations: Int[Array, ""]
    finite: Bool[Array, ""]
    grad: Float[Array, " nz"] | None = None
    nu: tuple | None = None
