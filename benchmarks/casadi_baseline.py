r"""An independent CasADi + IPOPT baseline for kdto's detumbling NLP (paper Section 3, eqs. 21-31).

The same direct-collocation NLP that `kdto.detumble.problem.detumble_ocp` (attitude="euler",
joints=False, so $w_3 = 0$) hands to kdto's solver, transcribed here with CasADi SX symbols and
solved by IPOPT with exact Hessians.  It shares no code with kdto (only numbers), so it is both
a timing baseline and a reference optimum.

- State $s = (p, \psi, v, \dot\psi)$ (12; z-y-x Euler angles), control
  $F = (f_l, \tau_l, f_r, \tau_r)$ (12), final time $T$ free.
- Dynamics (eq. 22): $\dot v = (f_l + f_r)/m$, $\omega = N\dot\psi$,
  $\tau_t = \tau_l + \tau_r + r_l\times f_l + r_r\times f_r$ with $r_k = R(\psi)\,{}^t r_k$,
  $I = R I_b R^T$, $\dot\omega = I^{-1}(\tau_t - \omega\times I\omega)$,
  $\ddot\psi = N^{-1}(\dot\omega - \dot N\dot\psi)$.  $I^{-1} = R I_b^{-1} R^T$ is used
  (identical to a linear solve, cheaper as an expression).
- Cost (eq. 31 with $w_3 = 0$): $w_1 T + \int_0^T L\,dt$,
  $L = w_2(w_f|f_{dis}|^2 + w_t|\tau_{dis}|^2) + (w_F + \rho)|F|^2$ with the disturbance
  wrench of eq. 20, $f_{dis} = -f_t$, $\tau_{dis} = -(p\times f_t + \tau_t)$.
- Transcription as `kdto._transcription` on a uniform mesh, time scaled out ($t = T\tau$,
  $h = T/N$): Hermite-Simpson separated (2N+1 points, midpoint + Simpson defects, Simpson
  quadrature) or trapezoidal (N+1 points).
- Boundary states $s(0) = s_{ini}$, $s(T) = s_{fin}$ are *eliminated* (the first and last
  point are CasADi parameters, as kdto overwrites them on unpacking), so re-solving for a new
  $s_{ini}$ reuses the same graph and IPOPT instance.  The weights are parameters too.
- The arms' reach (kdto's default workspace constraint; numbers from `kdto.detumble.robot.arm_reach`
  passed as `reach=(shoulder (2, 3), wrist (2, 3), reach (2,), fraction)`):
  $|p + R\,w_k - S_k|^2 / L_k^2 \le \eta^2$ at every other point.  Without `reach`, the box alone.
- Boxes on every other point: Table 3 positions, $|\alpha|, |\gamma| \le \pi$,
  $|\beta| \le \pi/2 - 0.35$, $|f| \le 30$, $|\tau| \le 10$ per component and arm,
  $T \in [0.5, 60]$.
- Initial guess as kdto's `default_guess`: states linear in $\tau$ between the boundary
  states, zero controls, $T$ = `time_guess`.

IPOPT: exact Hessian (CasADi's SX second derivatives), `tol` 1e-8, MUMPS, `mu_strategy`
"adaptive" by default (``--mu-strategy monotone`` for IPOPT's default; see the CLI help).  The
solve time is the wall time of the solver call only; building the CasADi graph and the
`nlpsol` instance (derivative generation) is timed separately as `build_time_s`.

`solve` also returns the objective split into its terms (`terms`: time, disturbance, force,
regularization).  For `paper-4.1` the optimum drives the target around a loop (p_z reaches its
0.2 m bound) so that the disturbance torque stays nearly constant; time + disturbance then
come within 0.01 % of the bound $2\sqrt{w_1 w_2 w_t}|\Delta L|$, and the regularization
($\rho = 10^{-4}$) is most of the remaining ~1.3 % gap.

Usage::

    python benchmarks/casadi_baseline.py --segments 50 --method hermite_simpson \
        --scenario paper-4.1 --repeat 3
    python benchmarks/casadi_baseline.py --table          # both scenarios, methods, 25/50/100

casadi is optional (``pip install .[bench]``); it is imported only when a problem is built.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

__all__ = [
    "SCENARIOS",
    "CasadiDetumble",
    "build",
    "lower_bound",
    "angular_momentum_change",
    "time_guess",
    "min_force_closed_form",
]

METHODS = ("hermite_simpson", "trapezoidal")

# Target mass properties and grasp points (kdto/models/dual_arm_space_robot.xml, paper Table 2).
TARGET_MASS = 100.0
TARGET_INERTIA = (20.0, 20.0, 20.0)  # diagonal, about the CoM, target frame (kg m^2)
GRASP_POINTS = ((0.0, 0.2, 0.0), (0.0, -0.2, 0.0))  # left, right; target frame (m)

S_INI_41 = (0.0, 0.0, 0.4, 0.0, 0.0, 0.0, 0.1, 0.05, 0.0, 0.0, 0.0, 0.0)
S_FIN_41 = (0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

SCENARIOS = {
    "paper-4.1": dict(
        s_ini=S_INI_41, s_fin=S_FIN_41, w1=1.0, w2=1.0, wf=0.0, wt=1.0, w_force=0.0, rho=1e-4
    ),
    "paper-4.1-min-force": dict(
        s_ini=S_INI_41, s_fin=S_FIN_41, w1=1.0, w2=0.0, wf=0.0, wt=1.0, w_force=1.0, rho=1e-4
    ),
}

WEIGHT_NAMES = ("w1", "w2", "wf", "wt", "w_force", "rho")


def _casadi():
    try:
        import casadi
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError(
            "benchmarks/casadi_baseline.py needs CasADi: pip install .[bench]  (or pip install "
            "casadi)"
        ) from e
    return casadi


# -- closed-form numbers (numpy) ----------------------------------------------------------------
def _euler_matrix_np(psi):
    (ca, cb, cg), (sa, sb, sg) = np.cos(psi), np.sin(psi)
    R = np.array(
        [
            [ca * cb, ca * sb * sg - sa * cg, ca * sb * cg + sa * sg],
            [sa * cb, sa * sb * sg + ca * cg, sa * sb * cg - ca * sg],
            [-sb, cb * sg, cb * cg],
        ]
    )
    N = np.array([[0.0, -sa, ca * cb], [0.0, ca, sa * cb], [1.0, 0.0, -sb]])
    return R, N


def angular_momentum(s, mass=TARGET_MASS, inertia=TARGET_INERTIA):
    """$L = p\\times m v + I\\omega$ about the base CoM (the origin of $\\Sigma_0$)."""
    s = np.asarray(s, float)
    R, N = _euler_matrix_np(s[3:6])
    I = R @ np.diag(inertia) @ R.T
    return np.cross(s[:3], mass * s[6:9]) + I @ (N @ s[9:12])


def angular_momentum_change(s_ini, s_fin, mass=TARGET_MASS, inertia=TARGET_INERTIA):
    return angular_momentum(s_ini, mass, inertia) - angular_momentum(s_fin, mass, inertia)


def lower_bound(s_ini, s_fin, w1, w2, wt, mass=TARGET_MASS, inertia=TARGET_INERTIA, **_):
    """$2\\sqrt{w_1 w_2 w_t}\\,|\\Delta L|$, a lower bound on the continuous-time optimum."""
    dl = np.linalg.norm(angular_momentum_change(s_ini, s_fin, mass, inertia))
    return 2.0 * math.sqrt(w1 * w2 * wt) * dl


def time_guess(
    s_ini,
    s_fin,
    w1,
    w2,
    wt,
    w_force,
    rho,
    T_min=0.5,
    T_max=60.0,
    mass=TARGET_MASS,
    inertia=TARGET_INERTIA,
    **_,
):
    """kdto's `detumble.time_guess`, in numpy."""
    s_ini, s_fin = np.asarray(s_ini, float), np.asarray(s_fin, float)
    dl = np.linalg.norm(angular_momentum_change(s_ini, s_fin, mass, inertia))
    if w2 * wt > 0:
        T = dl * math.sqrt(w2 * wt / w1)
    else:
        dv = np.linalg.norm(s_ini[6:9] - s_fin[6:9])
        dp = np.linalg.norm(s_ini[:3] - s_fin[:3])
        T = math.sqrt((w_force + rho) * mass**2 * (dv**2 + dp**2) / (2 * w1))
    if not T > 0:
        T = 5.0
    return float(np.clip(T, max(T_min, 1.0), T_max))


def min_force_closed_form(
    s_ini, s_fin, w1, w_force, rho, T_min=0.5, T_max=60.0, mass=TARGET_MASS, **_
):
    """(T*, J*) of the min-force objective ($w_2 = 0$) when both boundary attitudes are equal
    and at rest, so the optimum never rotates and splits the force evenly (minimum norm):
    $|F|^2 = |f_t|^2/2$ and, per axis, the minimum-energy double integrator gives
    $\\int a^2 dt = 12(\\Delta - T(v_0+v_1)/2)^2/T^3 + (v_1-v_0)^2/T$.  Boxes assumed inactive."""
    s0, s1 = np.asarray(s_ini, float), np.asarray(s_fin, float)
    if np.any(s0[3:6] != s1[3:6]) or np.any(s0[9:12] != 0) or np.any(s1[9:12] != 0):
        raise ValueError("closed form needs equal boundary attitudes at rest")
    dp, v0, v1 = s1[:3] - s0[:3], s0[6:9], s1[6:9]
    c = (w_force + rho) * mass**2 / 2

    def J(T):
        T = np.asarray(T, float)[..., None]
        e = 12 * (dp - T * (v0 + v1) / 2) ** 2 / T**3 + (v1 - v0) ** 2 / T
        return w1 * T[..., 0] + c * np.sum(e, axis=-1)

    Ts = np.geomspace(T_min, T_max, 20001)
    i = int(np.argmin(J(Ts)))
    lo, hi = Ts[max(i - 1, 0)], Ts[min(i + 1, Ts.size - 1)]
    g = (math.sqrt(5) - 1) / 2  # golden section on the bracketing grid cells
    for _ in range(200):
        a, b = hi - g * (hi - lo), lo + g * (hi - lo)
        if J(a) < J(b):
            hi = b
        else:
            lo = a
    T = 0.5 * (lo + hi)
    return float(T), float(J(T))


# -- the CasADi model -----------------------------------------------------------------------------
def _euler_matrix(ca, psi):
    """R(psi) for z-y-x Euler angles (SX)."""
    ca_, sa, cb, sb = ca.cos(psi[0]), ca.sin(psi[0]), ca.cos(psi[1]), ca.sin(psi[1])
    cg, sg = ca.cos(psi[2]), ca.sin(psi[2])
    return ca.vertcat(
        ca.horzcat(ca_ * cb, ca_ * sb * sg - sa * cg, ca_ * sb * cg + sa * sg),
        ca.horzcat(sa * cb, sa * sb * sg + ca_ * cg, sa * sb * cg - ca_ * sg),
        ca.horzcat(-sb, cb * sg, cb * cg),
    )


def _model_functions(ca, mass, inertia, grasp_points):
    """CasADi Functions f(x, u) -> xdot and L(x, u, w) -> running cost (SX)."""
    x, u, w = ca.SX.sym("x", 12), ca.SX.sym("u", 12), ca.SX.sym("w", len(WEIGHT_NAMES))
    _, w2, wf, wt, w_force, rho = (w[i] for i in range(len(WEIGHT_NAMES)))
    p, psi, v, psid = x[0:3], x[3:6], x[6:9], x[9:12]
    f_l, tau_l, f_r, tau_r = u[0:3], u[3:6], u[6:9], u[9:12]
    a, b = psi[0], psi[1]
    ad, bd = psid[0], psid[1]
    ca_, sa, cb, sb = ca.cos(a), ca.sin(a), ca.cos(b), ca.sin(b)
    R = _euler_matrix(ca, psi)
    N = ca.vertcat(ca.horzcat(0, -sa, ca_ * cb), ca.horzcat(0, ca_, sa * cb), ca.horzcat(1, 0, -sb))
    tb = sb / cb
    Ninv = ca.vertcat(
        ca.horzcat(ca_ * tb, sa * tb, 1), ca.horzcat(-sa, ca_, 0), ca.horzcat(ca_ / cb, sa / cb, 0)
    )
    Ndot = ca.vertcat(
        ca.horzcat(0, -ca_ * ad, -sa * cb * ad - ca_ * sb * bd),
        ca.horzcat(0, -sa * ad, ca_ * cb * ad - sa * sb * bd),
        ca.horzcat(0, 0, -cb * bd),
    )
    Ib = ca.DM(np.diag(np.asarray(inertia, float)))
    Ib_inv = ca.DM(np.diag(1.0 / np.asarray(inertia, float)))
    I = R @ Ib @ R.T
    I_inv = R @ Ib_inv @ R.T
    r_l = R @ ca.DM(np.asarray(grasp_points[0], float))
    r_r = R @ ca.DM(np.asarray(grasp_points[1], float))
    omega = N @ psid
    f_t = f_l + f_r
    tau_t = tau_l + tau_r + ca.cross(r_l, f_l) + ca.cross(r_r, f_r)
    vdot = f_t / mass
    omegadot = I_inv @ (tau_t - ca.cross(omega, I @ omega))
    psidd = Ninv @ (omegadot - Ndot @ psid)
    xdot = ca.vertcat(v, psid, vdot, psidd)

    f_dis = -f_t
    tau_dis = -(ca.cross(p, f_t) + tau_t)
    L = w2 * (wf * ca.sumsqr(f_dis) + wt * ca.sumsqr(tau_dis)) + (w_force + rho) * ca.sumsqr(u)
    f = ca.Function("f", [x, u], [xdot], ["x", "u"], ["xdot"])
    Lf = ca.Function("L", [x, u, w], [L], ["x", "u", "w"], ["L"])
    # Unweighted integrands, for the per-term breakdown of a solution.
    dis = ca.vertcat(ca.sumsqr(f_dis), ca.sumsqr(tau_dis), ca.sumsqr(u))
    terms = ca.Function("terms", [x, u], [dis], ["x", "u"], ["fdis2_taudis2_F2"])
    return f, Lf, terms


class CasadiDetumble:
    """The transcribed NLP and its IPOPT instance (built once; `solve` re-solves)."""

    def __init__(
        self,
        num_segments=50,
        method="hermite_simpson",
        s_ini=S_INI_41,
        s_fin=S_FIN_41,
        w1=1.0,
        w2=1.0,
        wf=0.0,
        wt=1.0,
        w_force=0.0,
        rho=1e-4,
        *,
        pos_lo=(-0.6, -0.6, 0.2),
        pos_hi=(0.6, 0.6, 0.6),
        angle_max=(math.pi, math.pi, math.pi),
        beta_margin=0.35,
        f_max=(30.0, 30.0, 30.0),
        tau_max=(10.0, 10.0, 10.0),
        T_min=0.5,
        T_max=60.0,
        mass=TARGET_MASS,
        inertia=TARGET_INERTIA,
        grasp_points=GRASP_POINTS,
        mu_strategy="adaptive",
        tol=1e-8,
        max_iter=3000,
        ipopt_options=None,
        reach=None,
    ):
        ca = _casadi()
        t0 = time.perf_counter()
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}; got {method!r}")
        if w1 <= 0:
            raise ValueError("w1 must be > 0")
        self.method, self.num_segments = method, int(num_segments)
        self.mass, self.inertia = float(mass), tuple(float(i) for i in inertia)
        self.T_min, self.T_max = float(T_min), float(T_max)
        self.weights = dict(w1=w1, w2=w2, wf=wf, wt=wt, w_force=w_force, rho=rho)
        self.s_ini = np.asarray(s_ini, float)
        self.s_fin = np.asarray(s_fin, float)
        Ns = self.num_segments
        hs = method == "hermite_simpson"
        M = 2 * Ns + 1 if hs else Ns + 1
        self.num_points = M
        mesh = np.linspace(0.0, 1.0, Ns + 1)
        d = np.diff(mesh)
        if hs:
            tau = np.zeros(M)
            tau[0::2], tau[1::2] = mesh, 0.5 * (mesh[:-1] + mesh[1:])
            qw = np.zeros(M)
            qw[0:-1:2] += d / 6
            qw[2::2] += d / 6
            qw[1::2] += 4 * d / 6
        else:
            tau = mesh.copy()
            qw = np.zeros(M)
            qw[:-1] += 0.5 * d
            qw[1:] += 0.5 * d
        self.tau, self.quad_weights = tau, qw

        # State boxes (interior points; the boundary points are parameters).
        amax = np.minimum(np.asarray(angle_max, float), [np.inf, math.pi / 2 - beta_margin, np.inf])
        self.x_lo = np.concatenate([pos_lo, -amax, np.full(6, -np.inf)])
        self.x_hi = np.concatenate([pos_hi, amax, np.full(6, np.inf)])
        u_hi = np.concatenate([f_max, tau_max, f_max, tau_max]).astype(float)
        self.u_lo, self.u_hi = -u_hi, u_hi
        for name, s in (("s_ini", self.s_ini), ("s_fin", self.s_fin)):
            self._check_state(name, s)

        f, Lf, self._terms = _model_functions(ca, self.mass, self.inertia, grasp_points)
        # Decision vector z = (T, interior states (M-2, 12) row-major, controls (M, 12)).
        T = ca.SX.sym("T")
        Xi = ca.SX.sym("X", 12, M - 2)
        U = ca.SX.sym("U", 12, M)
        P_ini, P_fin = ca.SX.sym("s_ini", 12), ca.SX.sym("s_fin", 12)
        W = ca.SX.sym("w", len(WEIGHT_NAMES))
        X = ca.horzcat(P_ini, Xi, P_fin)
        Fd = [f(X[:, j], U[:, j]) for j in range(M)]
        Lj = [Lf(X[:, j], U[:, j], W) for j in range(M)]
        h = T * d
        defects = []
        if hs:
            for k in range(Ns):
                xk, xm, xk1 = X[:, 2 * k], X[:, 2 * k + 1], X[:, 2 * k + 2]
                fk, fm, fk1 = Fd[2 * k], Fd[2 * k + 1], Fd[2 * k + 2]
                defects.append(xm - 0.5 * (xk + xk1) - h[k] / 8 * (fk - fk1))
                defects.append(xk1 - xk - h[k] / 6 * (fk + 4 * fm + fk1))
        else:
            for k in range(Ns):
                defects.append(X[:, k + 1] - X[:, k] - h[k] / 2 * (Fd[k] + Fd[k + 1]))
        g = ca.vertcat(*defects)
        n_eq = g.numel()
        if reach is not None:
            S, wr, L, eta = (np.asarray(a, float) for a in reach)
            rows = []
            for j in range(1, M - 1):
                psi = X[3:6, j]
                for k in range(2):
                    W_k = X[0:3, j] + _euler_matrix(ca, psi) @ ca.DM(wr[k]) - ca.DM(S[k])
                    rows.append(ca.sumsqr(W_k) / L[k] ** 2 - eta**2)
            g = ca.vertcat(g, *rows)
        self.lbg = np.concatenate([np.zeros(n_eq), np.full(g.numel() - n_eq, -np.inf)])
        self.ubg = np.zeros(g.numel())
        J = W[0] * T + T * sum(float(qw[j]) * Lj[j] for j in range(M))
        z = ca.vertcat(T, ca.vec(Xi), ca.vec(U))
        p = ca.vertcat(P_ini, P_fin, W)
        self.num_variables, self.num_constraints = z.numel(), g.numel()

        opts = {
            "ipopt.tol": tol,
            "ipopt.print_level": 0,
            "ipopt.mu_strategy": mu_strategy,
            "ipopt.max_iter": max_iter,
            "ipopt.linear_solver": "mumps",
            "print_time": False,
        }
        opts.update({f"ipopt.{k}": v for k, v in (ipopt_options or {}).items()})
        self.solver = ca.nlpsol("detumble", "ipopt", {"x": z, "p": p, "f": J, "g": g}, opts)
        self._defects = ca.Function("defects", [z, p], [g[:n_eq]])
        self._points = ca.Function("points", [z, p], [X, U, ca.horzcat(*Fd)])
        self.lbx = np.concatenate([[self.T_min], np.tile(self.x_lo, M - 2), np.tile(self.u_lo, M)])
        self.ubx = np.concatenate([[self.T_max], np.tile(self.x_hi, M - 2), np.tile(self.u_hi, M)])
        self.build_time_s = time.perf_counter() - t0

    def _check_state(self, name, s):
        if s.shape != (12,) or not np.all(np.isfinite(s)):
            raise ValueError(f"{name} must be 12 finite numbers")
        if np.any(s[:6] < self.x_lo[:6]) or np.any(s[:6] > self.x_hi[:6]):
            raise ValueError(f"{name} {s.tolist()} lies outside the state boxes")

    def default_guess(self, s_ini, s_fin, T=None):
        """kdto's default: states linear in tau, zero controls, `time_guess`."""
        if T is None:
            T = time_guess(
                s_ini,
                s_fin,
                T_min=self.T_min,
                T_max=self.T_max,
                mass=self.mass,
                inertia=self.inertia,
                **self.weights,
            )
        X = (1 - self.tau)[:, None] * s_ini[None] + self.tau[:, None] * s_fin[None]
        return T, X, np.zeros((self.num_points, 12))

    def solve(self, s_ini=None, s_fin=None, guess=None):
        """Solve for boundary states `s_ini` / `s_fin` (default: the build's).  `guess`:
        optional (T, X (points, 12), U (points, 12)); default `default_guess`."""
        s_ini = self.s_ini if s_ini is None else np.asarray(s_ini, float)
        s_fin = self.s_fin if s_fin is None else np.asarray(s_fin, float)
        self._check_state("s_ini", s_ini)
        self._check_state("s_fin", s_fin)
        T0, X0, U0 = guess if guess is not None else self.default_guess(s_ini, s_fin)
        X0, U0 = np.asarray(X0, float), np.asarray(U0, float)
        z0 = np.concatenate([[T0], X0[1:-1].ravel(), U0.ravel()])
        z0 = np.clip(z0, self.lbx, self.ubx)
        p = np.concatenate([s_ini, s_fin, [self.weights[k] for k in WEIGHT_NAMES]])
        t0 = time.perf_counter()
        sol = self.solver(x0=z0, p=p, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg)
        wall = time.perf_counter() - t0
        st = self.solver.stats()
        z = np.asarray(sol["x"]).ravel()
        X, U, _ = (np.asarray(a).T for a in self._points(z, p))
        T = float(z[0])
        w = self.weights
        fd2, td2, F2 = (T * self.quad_weights) @ np.asarray(self._terms.map(X.shape[0])(X.T, U.T)).T
        terms = dict(
            time=float(w["w1"] * T),
            disturbance=float(w["w2"] * (w["wf"] * fd2 + w["wt"] * td2)),
            force=float(w["w_force"] * F2),
            regularization=float(w["rho"] * F2),
        )
        return dict(
            T=T,
            cost=float(sol["f"]),
            status=st["return_status"],
            success=bool(st["success"]),
            iterations=int(st["iter_count"]),
            solve_time_s=wall,
            ipopt_time_s=float(st.get("t_wall_total", float("nan"))),
            build_time_s=self.build_time_s,
            t=T * self.tau,
            x=X,
            u=U,
            max_defect=float(np.max(np.abs(np.asarray(self._defects(z, p))))),
            min_cos_beta=float(np.min(np.cos(X[:, 4]))),
            terms=terms,
        )


def build(
    num_segments=50,
    method="hermite_simpson",
    s_ini=S_INI_41,
    s_fin=S_FIN_41,
    w1=1.0,
    w2=1.0,
    wf=0.0,
    wt=1.0,
    w_force=0.0,
    rho=1e-4,
    reach="kdto",
    **kwargs,
) -> CasadiDetumble:
    """Build the CasADi NLP + IPOPT solver; call `.solve(s_ini=None)` on the result.

    Keyword-only extras (see `CasadiDetumble`): bounds (`pos_lo`, `pos_hi`, `angle_max`,
    `beta_margin`, `f_max`, `tau_max`, `T_min`, `T_max`), target (`mass`, `inertia`,
    `grasp_points`), IPOPT (`mu_strategy`, `tol`, `max_iter`, `ipopt_options`) and the arms'
    reach (`reach`: "kdto" for kdto's default, `reach_numbers()`; None for the box alone)."""
    if isinstance(reach, str):
        reach = reach_numbers()
    return CasadiDetumble(
        num_segments, method, s_ini, s_fin, w1, w2, wf, wt, w_force, rho, reach=reach, **kwargs
    )


def reach_numbers(fraction=0.9):
    """(shoulder, wrist, reach, fraction) of kdto's workspace constraint for the MJCF robot: the
    only numbers this baseline takes from kdto (`kdto.detumble.robot.arm_reach`)."""
    import os
    import sys

    if "jax" not in sys.modules:
        # An IPOPT worker process: read the numbers on the CPU and leave the GPU to kdto (on
        # the H100 every worker grabbing the card ran it out of memory).
        os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import kdto.detumble

    a = kdto.detumble.robot.arm_reach(kdto.detumble.models.load())
    return np.asarray(a.shoulder), np.asarray(a.wrist), np.asarray(a.reach), fraction


# -- CLI ------------------------------------------------------------------------------------------
def _run(scenario, segments, method, repeat, mu_strategy):
    cfg = SCENARIOS[scenario]
    prob = build(segments, method, mu_strategy=mu_strategy, **cfg)
    sols = [prob.solve() for _ in range(max(repeat, 1))]
    s = sols[-1]
    s["median_solve_time_s"] = statistics.median(r["solve_time_s"] for r in sols)
    s["lower_bound"] = lower_bound(**cfg)
    if cfg["w2"] == 0:
        s["closed_form"] = min_force_closed_form(**cfg)
    return prob, s


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--segments", type=int, default=50)
    ap.add_argument("--method", choices=METHODS, default="hermite_simpson")
    ap.add_argument("--scenario", choices=sorted(SCENARIOS), default="paper-4.1")
    ap.add_argument("--repeat", type=int, default=3, help="solves to time (median reported)")
    ap.add_argument(
        "--mu-strategy",
        choices=("adaptive", "monotone"),
        default="adaptive",
        help="IPOPT barrier update (adaptive: fewer iterations here; monotone: IPOPT's default)",
    )
    ap.add_argument("--table", action="store_true", help="all scenarios x methods x 25/50/100")
    a = ap.parse_args(argv)

    if a.table:
        hdr = (
            f"{'scenario':<20} {'method':<15} {'N':>4} {'T*':>10} {'J*':>11} {'iters':>5} "
            f"{'solve s':>8} {'build s':>8} {'max defect':>10}  status"
        )
        print(hdr)
        for sc in SCENARIOS:
            for m in METHODS:
                for n in (25, 50, 100):
                    prob, s = _run(sc, n, m, a.repeat, a.mu_strategy)
                    print(
                        f"{sc:<20} {m:<15} {n:>4} {s['T']:>10.5f} {s['cost']:>11.6f} "
                        f"{s['iterations']:>5} {s['median_solve_time_s']:>8.3f} "
                        f"{prob.build_time_s:>8.3f} {s['max_defect']:>10.2e}  {s['status']}",
                        flush=True,
                    )
        for sc, cfg in SCENARIOS.items():
            line = f"{sc}: lower bound 2 sqrt(w1 w2 wt)|dL| = {lower_bound(**cfg):.6f}"
            if cfg["w2"] == 0:
                Tc, Jc = min_force_closed_form(**cfg)
                line += f"; closed form T* = {Tc:.6f}, J* = {Jc:.6f}"
            print(line)
        return

    prob, s = _run(a.scenario, a.segments, a.method, a.repeat, a.mu_strategy)
    print(
        f"scenario {a.scenario}, {a.method}, {a.segments} segments "
        f"({prob.num_variables} variables, {prob.num_constraints} defects), "
        f"IPOPT mu_strategy={a.mu_strategy}, tol=1e-8, exact Hessian, MUMPS"
    )
    print(f"  status        {s['status']} (success={s['success']})")
    print(f"  T*            {s['T']:.6f} s")
    print(f"  J*            {s['cost']:.8f}")
    print(f"  lower bound   {s['lower_bound']:.6f}  (2 sqrt(w1 w2 wt) |L0 - LT|)")
    if "closed_form" in s:
        Tc, Jc = s["closed_form"]
        print(f"  closed form   T* = {Tc:.6f}, J* = {Jc:.8f}  (min-norm split, no rotation)")
    print("  terms         " + ", ".join(f"{k} {v:.6f}" for k, v in s["terms"].items()))
    print(f"  iterations    {s['iterations']}")
    print(f"  solve time    {s['median_solve_time_s']:.4f} s (median of {max(a.repeat, 1)})")
    print(f"  build time    {prob.build_time_s:.4f} s (CasADi graph + nlpsol, not in the solve)")
    print(f"  max defect    {s['max_defect']:.3e}")
    print(f"  min cos(beta) {s['min_cos_beta']:.4f}")


if __name__ == "__main__":
    main()
