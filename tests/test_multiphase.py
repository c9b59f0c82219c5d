r"""Multi-phase problems (`kdto.MultiPhaseOCP`, issue 22) against closed forms.

Both problems are double integrators, $\min\int u^2$, whose phases are rest-to-rest-like moves
with the two-point closed form (Bryson & Ho): from $(x_0, v_0)$ to $(x_1, v_1)$ in time $T$,

$$J = \frac{4(v_0^2 + v_0v_1 + v_1^2)}{T} - \frac{12\Delta(v_0 + v_1)}{T^2} + \frac{12\Delta^2}{T^3},
\qquad \Delta = x_1 - x_0.$$

- Waypoint at a free time: $(0, 0) \to x(t_1) = 1 \to (0, 0)$ at $t = 2$, $t_1$ free.  With
  $t_1 = 1$ and $v(t_1) = v$ the cost is $8v^2 + 24$, stationary in $t_1$ by symmetry and
  positive definite (Hessian in $(t_1, v)$: [[288, 48], [48, 16]]), so $J^* = 24$, $t_1^* = 1$,
  $v^* = 0$.  The durations start at the middles of their bounds (1.0 and 0.9: 0.1 s short
  of the total-time constraint, which sits in the last phase).
- An impulsive velocity change at $t = 1$ (a link $v^+ = v^- + \delta$), both durations 1,
  $(0, 0) \to x(1) = 1 \to (0, 0)$: $J(v) = (4v^2 - 12v + 12) + (4(v + \delta)^2 + 12(v +
  \delta) + 12)$, least at $v^* = -\delta/2$, $J^* = 2\delta^2 + 12\delta + 24$ and
  $dJ^*/d\delta = 4\delta + 12$.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from problems import SOLVERS

import kdto
from kdto import OCP, RESULTS

N = 8


def double_integrator(t, x, u, p):
    return jnp.stack([x[1], u[0]])


def effort(t, x, u, p):
    return u[0] ** 2


def ends_at_two(T, x0, xT, p):
    return jnp.atleast_1d(T - 2.0)


def velocity_kick(t, x_end, x_next, p):
    return x_next - (x_end + jnp.stack([0.0 * p["dv"], p["dv"]]))


def _phase(x0, xT, time_bounds, **kw):
    return OCP(
        dynamics=double_integrator, running_cost=effort, x0=x0, xT=xT,
        time_bounds=time_bounds, num_controls=1, **kw,
    )  # fmt: skip


WAYPOINT = kdto.MultiPhaseOCP(
    [
        _phase([0.0, 0.0], [1.0, math.nan], (0.2, 1.8)),
        _phase([math.nan, math.nan], [0.0, 0.0], (0.2, 1.6), boundary_constraints=ends_at_two),
    ]
)
KICK = kdto.MultiPhaseOCP(
    [
        _phase([0.0, 0.0], [1.0, math.nan], (1.0, 1.0)),
        _phase([math.nan, math.nan], [0.0, 0.0], (1.0, 1.0)),
    ],
    links=[velocity_kick],
)


@pytest.mark.slow
def test_a_waypoint_at_a_free_time_meets_the_closed_form():
    sol = kdto.solve(WAYPOINT, {}, num_segments=N)
    assert int(sol.status) == RESULTS.converged, sol.message()
    assert abs(float(sol.cost) - 24.0) < 1e-8 * 24.0
    a, b = sol.phases
    assert abs(float(a.T) - 1.0) < 1e-7 and abs(float(b.T) - 2.0) < 1e-9
    # The phases meet: the second starts where and when the first ends.
    assert float(b.t0) == float(a.T) and float(b.t[0]) == pytest.approx(float(a.t[-1]))
    np.testing.assert_allclose(np.asarray(b.x[0]), np.asarray(a.x[-1]), atol=1e-10)
    np.testing.assert_allclose(np.asarray(a.x[-1]), [1.0, 0.0], atol=1e-7)
    # Each phase's interpolant in absolute time: the first half is x = 3t^2 - 2t^3.
    x, _ = a.interpolate(jnp.asarray(0.5))
    assert abs(float(x[0]) - (3 * 0.25 - 2 * 0.125)) < 1e-7


@pytest.mark.slow
def test_an_impulsive_link_with_its_gradient_and_a_batch():
    sol = kdto.solve(KICK, {"dv": 1.0}, num_segments=N)
    assert int(sol.status) == RESULTS.converged, sol.message()
    # Within the default tolerances (scaled dual residual 1e-6): J to ~3e-7 relative here.
    assert abs(float(sol.cost) - 38.0) < 1e-6 * 38.0
    a, b = sol.phases
    assert abs(float(a.x[-1, 1]) + 0.5) < 1e-5 and abs(float(b.x[0, 1]) - 0.5) < 1e-5
    # Through the optimum: dJ*/d(delta) = 4 delta + 12 = 16 at delta = 1.
    g = jax.grad(lambda dv: kdto.solve(KICK, {"dv": dv}, num_segments=N).cost)(1.0)
    assert abs(float(g) - 16.0) < 1e-5 * 16.0
    # The stacked problem batches like any OCP; `split` maps the batch to phases.
    dvs = jnp.array([0.0, 1.0, 2.0])
    batch = kdto.solve_batch(KICK.ocp, {"dv": dvs}, num_segments=N)
    assert np.all(np.asarray(batch.status) == RESULTS.converged)
    np.testing.assert_allclose(np.asarray(batch.cost), 2 * dvs**2 + 12 * dvs + 24, rtol=1e-6)
    phases = KICK.split(batch).phases
    np.testing.assert_allclose(np.asarray(phases[0].x[:, -1, 1]), -dvs / 2, atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("solver", list(SOLVERS.values()), ids=list(SOLVERS))
def test_every_solver_and_both_transcriptions_on_the_waypoint(solver):
    for method in ("hermite_simpson", "trapezoidal"):
        sol = kdto.solve(WAYPOINT, {}, num_segments=N, method=method, solver=solver)
        assert int(sol.status) == RESULTS.converged, (method, sol.message())
        # The trapezoid's discrete optimum: the same symmetric passage at t1 = 1 (x(1) = 1
        # at rest), at a cost within its O(h^2) error of 24.
        assert abs(float(sol.phases[0].T) - 1.0) < 1e-5, method
        assert abs(float(sol.cost) - 24.0) < (1e-5 if method[0] == "h" else 0.2) * 24.0


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: kdto.MultiPhaseOCP([_phase([0.0, 0.0], [1.0, 0.0], (1.0, 1.0))]),
         "needs two or more kdto.OCPs"),
        (lambda: kdto.MultiPhaseOCP([_phase([0.0, 0.0], None, (1.0, 1.0))] * 2, links=[]),
         "'links' needs 1 entries"),
        (lambda: kdto.MultiPhaseOCP([_phase([0.0, 0.0], None, (1.0, 1.0)),
                                     _phase(lambda p: jnp.zeros(2), None, (1.0, 1.0), num_states=2)]),
         r"'phases'\[1\]: 'x0' must be arrays here"),
        (lambda: kdto.MultiPhaseOCP([_phase([0.0, 0.0], None, (1.0, 1.0), t0_bounds=(0.0, 0.5)),
                                     _phase(None, [0.0, 0.0], (1.0, 1.0))]),
         r"'phases'\[0\]: a phase has no t0_bounds"),
        (lambda: kdto.MultiPhaseOCP([_phase([0.0, 0.0], None, (1.0, 1.0)),
                                     OCP(dynamics=lambda t, x, u, p: u, x0=[0.0], xT=[1.0],
                                         time_bounds=(1.0, 1.0), num_controls=1)]),
         r"'links'\[0\]: continuity needs equal state sizes \(2 and 1\)"),
    ],
)  # fmt: skip
def test_bad_phases_raise_naming_the_field(make, message):
    with pytest.raises(ValueError, match=message):
        make()
