r"""Gradients through the optimum (`jax.grad` of `kdto.solve`, the implicit-differentiation custom
VJP of `kdto._implicit`) against closed forms and central finite differences of re-solves.

Closed forms (Hermite-Simpson, so the cubic-state problems are represented exactly):

- `BLOCK_P` (tests/problems.py), bound inactive ($6 x_f < u_{max}$): $J^* = 12 x_f^2$,
  $x^*(t) = x_f(3t^2 - 2t^3)$, $u^*(t) = x_f(6 - 12t)$; nothing depends on $u_{max}$.
- `BLOCK_P` with the bound active ($u_{max}/6 < x_f < u_{max}/4$): $u = \mathrm{sat}(k(1/2 - t))$
  saturating for $|1/2 - t| > s_1$, $s_1 = \sqrt{3(1/4 - x_f/u_{max})}$, and
  $J^* = u_{max}^2(1 - 4 s_1/3)$, so $\partial J/\partial x_f = 2u_{max}/s_1$ and
  $\partial J/\partial u_{max} = 2u_{max} - \tfrac83 u_{max}s_1 - 2x_f/s_1$ (the kink at the
  saturation junctions is not on the mesh: only close, not exact, on the grid).
- `FREE_T`: the block move over a distance $d$ with free time, $\min wT + \int u^2$:
  $J(T) = wT + 12d^2/T^3$, $T^* = (36 d^2/w)^{1/4}$, $\partial T^*/\partial w = -T^*/(4w)$,
  $\partial T^*/\partial d = T^*/(2d)$, $J^* = \tfrac43 wT^*$.
- `LQ_Q`: $\dot x = u$, $x(0) = a$, $\min\int_0^1 q x^2 + u^2$: $J^* = a^2\sqrt q\tanh\sqrt q$.
- `PATH_V`: the block move with $v \le V$ (active path constraint): $J^* = 16V^3/(9(V - 1))$,
  $dJ^*/dV = -38.4$ at $V = 1.2$ (tests/problems.py).
- `MIN_TIME_P`: $\ddot x = u$, $|u| \le u_{max}$, rest to rest over $d$, $\min T$: bang-bang,
  $T^* = 2\sqrt{d/u_{max}}$ (every control but the switching segment's on a bound).

The detumbling problem (`paper-4.1`, 20 segments, `kdto.detumble.plan.DEFAULT_SOLVER`) is checked
against finite differences only: $dJ^*/dm_{target}$, $dT^*/dv_{0x}$ and a node state's
sensitivity to the initial velocity $v_{0x}$ = `s_ini[6]`.

Every solve shape here is fixed per problem and every gradient is one jitted function reused by
the tests, so the file compiles a handful of solvers (the detumbling ones dominate).
"""

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from problems import BLOCK_P, double_integrator, effort

import kdto
import kdto.detumble
from kdto import OCP

pytestmark = pytest.mark.xdist_group("implicit")

TIGHT = kdto.AugmentedLagrangian(
    inner=kdto.BarrierNewton(), constraint_tol=1e-10, optimality_tol=1e-9
)
# With the control bound active the block move stalls at a KKT residual ~2e-9 (> TIGHT's 1e-9)
# and the bang-bang problem short of both (its switching segment); ACTIVE and the defaults
# converge.
ACTIVE = kdto.AugmentedLagrangian(
    inner=kdto.BarrierNewton(), constraint_tol=1e-9, optimality_tol=1e-8
)
NEWTON = kdto.AugmentedLagrangian(inner=kdto.BarrierNewton())
N = 40  # segments of the small problems


def central_difference(f, p, leaf, h, index=None):
    """(f(p + h e) - f(p - h e)) / 2h for the scalar leaf `leaf` of the dict `p` (or its entry
    `index`), f evaluated by a fresh solve each time."""

    def shifted(s):
        q = dict(p)
        v = jnp.asarray(q[leaf])
        q[leaf] = v + s if index is None else v.at[index].add(s)
        return np.asarray(f(q))

    return (shifted(h) - shifted(-h)) / (2 * h)


# ------------------------------------------------------------------ problems with parameters


def _free_cost(T, x0, xT, p):
    return p["w"] * T


def _free_target(p):
    return jnp.stack([p["d"], jnp.zeros_like(p["d"])])


FREE_T = OCP(
    dynamics=double_integrator,
    running_cost=effort,
    terminal_cost=_free_cost,
    x0=[0.0, 0.0],
    xT=_free_target,
    time_bounds=(0.1, 10.0),
    num_states=2,
    num_controls=1,
)


def _lq_dyn(t, x, u, p):
    return u


def _lq_cost(t, x, u, p):
    return p["q"] * x[0] ** 2 + u[0] ** 2


LQ_Q = OCP(
    dynamics=_lq_dyn,
    running_cost=_lq_cost,
    x0=lambda p: jnp.atleast_1d(p["a"]),
    xT=None,
    time_bounds=(1.0, 1.0),
    num_states=1,
    num_controls=1,
)


def _speed_limit(t, x, u, p):
    return x[1] - p["V"]


PATH_V = OCP(
    dynamics=double_integrator,
    running_cost=effort,
    path_constraints=_speed_limit,
    x0=[0.0, 0.0],
    xT=[1.0, 0.0],
    time_bounds=(1.0, 1.0),
    num_controls=1,
)


def _min_time_cost(T, x0, xT, p):
    return T


MIN_TIME_P = OCP(
    dynamics=double_integrator,
    terminal_cost=_min_time_cost,
    x0=[0.0, 0.0],
    xT=_free_target,
    control_bounds=lambda p: (-p["umax"], p["umax"]),
    time_bounds=(0.5, 10.0),
    num_states=2,
    num_controls=1,
)


class Solver:
    """One compiled function per problem: `solver(p)` -> (outputs, their Jacobian w.r.t. every
    leaf of `p`); the outputs come from the forward solve (jacrev's aux) and the solve must have
    converged.  Finite differences call the same function at shifted `p` (one compile)."""

    def __init__(self, ocp, outputs, num_segments=N, solver=TIGHT, guess=None, params=None):
        def fun(q):
            p = q if params is None else params(q)
            sol = kdto.solve(ocp, p, num_segments=num_segments, solver=solver, guess=guess)
            out = outputs(sol)
            return out, (out, sol.status)

        self.ocp, self.num_segments, self.solver = ocp, num_segments, solver
        self.outputs = lambda p: fun(p)[0]
        self._fn = jax.jit(jax.jacrev(fun, has_aux=True))

    def __call__(self, p):
        jac, (out, status) = self._fn(p)
        assert int(status) == kdto.RESULTS.converged, kdto.RESULTS(int(status)).message
        return out, jac

    def values(self, p):
        return self(p)[0]


@functools.cache
def block():
    return Solver(BLOCK_P, lambda s: (s.cost, s.x[:, 0], s.u[:, 0]), solver=ACTIVE)


@functools.cache
def free_time():
    return Solver(FREE_T, lambda s: (s.cost, s.T))


@functools.cache
def lq():
    return Solver(LQ_Q, lambda s: (s.cost,))


@functools.cache
def path():
    return Solver(PATH_V, lambda s: (s.cost,))


@functools.cache
def min_time():
    return Solver(MIN_TIME_P, lambda s: (s.T,), solver=NEWTON)


def _p(**kw):
    return {k: jnp.asarray(v, jnp.float64) for k, v in kw.items()}


# ------------------------------------------------------------------------------ known problems


def test_block_move_gradient_is_exact_when_the_bound_is_inactive():
    solver = block()
    p = _p(xf=0.8, umax=10.0)
    _, (dJ, dx, du) = solver(p)
    sol = kdto.solve(BLOCK_P, p, num_segments=N, solver=ACTIVE)
    t = np.asarray(sol.t)
    print(f"dJ/dxf = {float(dJ['xf']):.10f} (24 xf = 19.2), dJ/dumax = {float(dJ['umax']):.2e}")
    assert float(dJ["xf"]) == pytest.approx(24 * 0.8, rel=1e-7)
    assert abs(float(dJ["umax"])) < 1e-8
    np.testing.assert_allclose(dx["xf"], 3 * t**2 - 2 * t**3, atol=1e-8)
    np.testing.assert_allclose(du["xf"], 6 - 12 * t, atol=1e-6)
    np.testing.assert_allclose(dx["umax"], 0.0, atol=1e-8)
    fd = central_difference(lambda q: solver.values(q)[0], p, "xf", 1e-4)
    assert float(dJ["xf"]) == pytest.approx(float(fd), rel=1e-7)


def test_block_move_gradient_with_active_control_bounds():
    """u_max = 5, x_f = 1: |u| rides the bound near both ends (the bound multipliers are the
    active set); the derivatives w.r.t. the target and the bound itself match finite
    differences tightly and the closed form to the discretization error."""
    solver = block()
    p = _p(xf=1.0, umax=5.0)
    (J, x, u), (dJ, _, _) = solver(p)
    U, xf = 5.0, 1.0
    s1 = math.sqrt(3 * (0.25 - xf / U))
    J_exact = U**2 * (1 - 4 * s1 / 3)
    dxf_exact = 2 * U / s1
    dU_exact = 2 * U - 8 / 3 * U * s1 - 2 * xf / s1
    # the bound is active: the controls sit on it at several collocation points
    assert int(np.sum(np.abs(np.asarray(u)) > U - 1e-6)) >= 4
    assert float(J) == pytest.approx(J_exact, rel=2e-3)
    fd_xf = float(central_difference(lambda q: solver.values(q)[0], p, "xf", 1e-4))
    fd_U = float(central_difference(lambda q: solver.values(q)[0], p, "umax", 1e-4))
    print(
        f"active bound: dJ/dxf = {float(dJ['xf']):.8f} (FD {fd_xf:.8f}, exact {dxf_exact:.8f}); "
        f"dJ/dumax = {float(dJ['umax']):.8f} (FD {fd_U:.8f}, exact {dU_exact:.8f})"
    )
    # J* is only C^1 where a collocation point enters or leaves the active set, so central
    # differences carry an O(h) error here (measured: FD(h) - grad ~ 1.6 h for x_f, shrinking
    # linearly with h down to the solve-noise floor ~1e-4 at h = 3e-5).
    assert float(dJ["xf"]) == pytest.approx(fd_xf, rel=2e-5)
    assert float(dJ["umax"]) == pytest.approx(fd_U, rel=2e-4)
    assert float(dJ["xf"]) == pytest.approx(dxf_exact, rel=1e-2)
    assert float(dJ["umax"]) == pytest.approx(dU_exact, rel=2e-2)
    # the active bound matters: the unconstrained move would give 24 xf and 0
    assert float(dJ["umax"]) < -0.1 and float(dJ["xf"]) > 24.5


def test_free_final_time_gradient_matches_the_closed_form():
    solver = free_time()
    p = _p(w=2.0, d=1.5)
    (J, T), (dJ, dT) = solver(p)
    T_exact = (36 * 1.5**2 / 2.0) ** 0.25
    assert float(T) == pytest.approx(T_exact, rel=1e-8)
    print(f"dT*/dw = {float(dT['w']):.10f} (exact {-T_exact / 8:.10f})")
    assert float(dT["w"]) == pytest.approx(-T_exact / (4 * 2.0), rel=1e-6)
    assert float(dT["d"]) == pytest.approx(T_exact / (2 * 1.5), rel=1e-6)
    # envelope theorem: dJ*/dw = T*
    assert float(dJ["w"]) == pytest.approx(T_exact, rel=1e-7)
    fd = central_difference(lambda q: solver.values(q)[1], p, "d", 1e-4)
    assert float(dT["d"]) == pytest.approx(float(fd), rel=1e-6)


def test_lq_gradient_in_the_running_cost_and_the_initial_state():
    solver = lq()
    p = _p(q=1.0, a=0.7)
    _, (dJ,) = solver(p)
    th = math.tanh(1.0)
    dq_exact = 0.7**2 * 0.5 * (th + 1 - th**2)  # d/dq [a^2 sqrt(q) tanh(sqrt(q))] at q = 1
    da_exact = 2 * 0.7 * th
    print(f"LQ dJ/dq = {float(dJ['q']):.10f} (exact {dq_exact:.10f})")
    assert float(dJ["q"]) == pytest.approx(dq_exact, rel=1e-6)
    assert float(dJ["a"]) == pytest.approx(da_exact, rel=1e-6)
    fd = central_difference(lambda q: solver.values(q)[0], p, "q", 1e-4)
    assert float(dJ["q"]) == pytest.approx(float(fd), rel=1e-7)


def test_gradient_through_an_active_path_constraint():
    """v <= V with V = 1.2 holds on the middle half: dJ*/dV = -38.4 (the multipliers' sum)."""
    solver = path()
    p = _p(V=1.2)
    _, (dJ,) = solver(p)
    fd = float(central_difference(lambda q: solver.values(q)[0], p, "V", 1e-4))
    print(f"path: dJ/dV = {float(dJ['V']):.8f} (FD {fd:.8f}, exact -38.4)")
    assert float(dJ["V"]) == pytest.approx(fd, rel=1e-6)
    assert float(dJ["V"]) == pytest.approx(-38.4, rel=2e-2)


def test_min_time_bang_bang_gradient():
    """Every control but one segment's on a bound, free final time: dT*/du_max and dT*/dd
    against finite differences and the continuous -sqrt(d) u^-3/2 = -1, 1/sqrt(d u) = 1."""
    solver = min_time()
    p = _p(d=1.0, umax=1.0)
    (T,), (dT,) = solver(p)
    fd_U = float(central_difference(lambda q: solver.values(q)[0], p, "umax", 1e-4))
    fd_d = float(central_difference(lambda q: solver.values(q)[0], p, "d", 1e-4))
    print(
        f"min time: T = {float(T):.8f}; dT/dumax = {float(dT['umax']):.8f} (FD {fd_U:.8f}); "
        f"dT/dd = {float(dT['d']):.8f} (FD {fd_d:.8f})"
    )
    assert float(dT["umax"]) == pytest.approx(fd_U, rel=1e-5)
    assert float(dT["d"]) == pytest.approx(fd_d, rel=1e-5)
    assert float(dT["umax"]) == pytest.approx(-1.0, rel=1e-3)
    assert float(dT["d"]) == pytest.approx(1.0, rel=1e-3)


# --------------------------------------------------------------------------------------- vmap


def test_gradients_under_vmap_equal_per_element_gradients():
    """A batch mixing inactive and active bounds: `vmap(grad)` and `grad` of a weighted
    `solve_batch` loss both equal the per-element gradients."""
    solver = block()
    batch = _p(xf=[0.8, 1.0, 0.9], umax=[10.0, 5.0, 5.0])
    per_element = [
        solver(jax.tree_util.tree_map(lambda a, i=i: a[i], batch))[1][0] for i in range(3)
    ]
    vm = jax.jit(jax.vmap(jax.grad(lambda q: solver.outputs(q)[0])))(batch)

    def batch_loss(pb):
        sols = kdto.solve_batch(BLOCK_P, pb, num_segments=N, solver=ACTIVE)
        return jnp.sum(sols.cost * jnp.arange(1.0, 4.0))

    gb = jax.jit(jax.grad(batch_loss))(batch)
    for i, g in enumerate(per_element):
        for k in ("xf", "umax"):
            assert float(vm[k][i]) == pytest.approx(float(g[k]), rel=1e-9, abs=1e-12), (i, k)
            assert float(gb[k][i]) == pytest.approx((i + 1) * float(g[k]), rel=1e-9, abs=1e-12)
    # the batch really mixes regimes
    assert abs(float(per_element[0]["umax"])) < 1e-8 < abs(float(per_element[1]["umax"]))


# -------------------------------------------------------------------------------- detumbling

DETUMBLE_SEGMENTS = 20
NODE = DETUMBLE_SEGMENTS  # collocation index of mesh node 10 (Hermite-Simpson: nodes are even)


@pytest.fixture(scope="module")
def detumble():
    """paper-4.1 at 20 segments as a function of the target mass and the initial x velocity
    (s_ini[6]): outputs (J*, T*, p_x(t_10), v_x(t_10)), their Jacobian at the nominal point and
    central differences of re-solves (steps 0.05 kg and 3e-4 m/s).

    The default tolerances leave the solve's states accurate to ~1e-8 (KKT residual ~7e-8), so a
    difference quotient of a state carries ~1e-8/h of noise: at h = 1e-4 m/s, dv_x(t_10)/dv_0
    (0.138) scatters by ~1e-4 between h = 1e-3, 1e-4 and 1e-5 while J* and T* agree to 1e-6;
    h = 3e-4 balances that against the O(h^2) truncation (1e-5 relative at h = 1e-3)."""
    import kdto.detumble.plan
    import kdto.detumble.problem as dt
    import kdto.detumble.scenarios

    sc = kdto.detumble.scenarios.get("paper-4.1")
    p0 = sc.params

    def params(q):
        p = eqx.tree_at(lambda r: r.robot.target.mass, p0, q["m"])
        return eqx.tree_at(lambda r: r.s_ini, p, p0.s_ini.at[6].set(q["vx"]))

    ocp = dt.detumble_ocp(sc.config)
    solver = Solver(
        ocp,
        lambda s: jnp.stack([s.cost, s.T, s.x[NODE, 0], s.x[NODE, 6]]),
        num_segments=DETUMBLE_SEGMENTS,
        solver=kdto.detumble.plan.DEFAULT_SOLVER,
        guess=dt.default_guess(p0),
        params=params,
    )
    q0 = _p(m=p0.robot.target.mass, vx=p0.s_ini[6])
    out, jac = solver(q0)
    steps = {"m": 0.05, "vx": 3e-4}
    fd = {k: central_difference(solver.values, q0, k, h) for k, h in steps.items()}
    jac = {k: np.asarray(v) for k, v in jac.items()}
    for i, name in enumerate(("J*", "T*", "p_x(t_10)", "v_x(t_10)")):
        print(
            f"{name}: " + ", ".join(f"d/d{k} = {jac[k][i]:.8g} (FD {fd[k][i]:.8g})" for k in steps)
        )
    return np.asarray(out), jac, fd


@pytest.mark.slow
def test_detumble_cost_gradient_wrt_target_mass(detumble):
    out, jac, fd = detumble
    assert out[0] > 8.944  # above the paper-4.1 lower bound 2|dL|
    assert jac["m"][0] > 0.01  # a heavier target costs more
    assert jac["m"][0] == pytest.approx(fd["m"][0], rel=1e-5)
    assert jac["m"][1] == pytest.approx(fd["m"][1], rel=1e-5)


@pytest.mark.slow
def test_detumble_time_gradient_wrt_initial_velocity(detumble):
    out, jac, fd = detumble
    assert jac["vx"][1] > 1.0  # faster targets take longer to stop
    assert jac["vx"][1] == pytest.approx(fd["vx"][1], rel=1e-5)
    assert jac["vx"][0] == pytest.approx(fd["vx"][0], rel=1e-5)


@pytest.mark.slow
def test_detumble_node_state_sensitivity_to_the_initial_state(detumble):
    """d x*(t_10) / d s_ini[6]: the position and velocity at mesh node 10."""
    out, jac, fd = detumble
    assert jac["vx"][2] == pytest.approx(fd["vx"][2], rel=1e-4)
    assert jac["vx"][3] == pytest.approx(fd["vx"][3], rel=1e-3)
    assert jac["m"][2] == pytest.approx(fd["m"][2], rel=1e-3)
    # mid-manoeuvre, a faster start has carried the target further
    assert jac["vx"][2] > 1.0
