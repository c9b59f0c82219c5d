r"""Tune a planner weight by gradient descent through the optimum (`jax.grad` of `kdto.solve`).

The detumbling planner (`paper-4.1`) minimizes $J = w_1 T + w_2\int_0^T|\tau_{dis}|^2\,dt$ (plus
a small force regularization).  Its weight $w_2$ is a knob: larger values give slower, gentler
manoeuvres.  Suppose what the mission actually cares about is different in kind from the
planner's objective: the *peak* disturbance torque on the base (what the base's attitude control
must reject) plus a price on time,

$$D(w_2) = \max_t |\tau_{dis}(t)| + \lambda\, T^*(w_2),$$

both evaluated on the planner's optimum for that $w_2$.  The peak is replaced by a smooth maximum
(a $p$-norm over the collocation points), so $D$ is differentiable, and $dD/dw_2$ comes from
`jax.grad` through `kdto.solve`: the implicit-differentiation custom VJP of the converged KKT
system gives the sensitivity of the whole optimal trajectory.  Gradient descent on
$\theta = \log w_2$ with backtracking then finds the weight.

A back-of-the-envelope check: the optimum nearly attains the Cauchy-Schwarz bound, i.e. an almost
constant torque $|\Delta L|/T$ with $T^* \approx |\Delta L|\sqrt{w_2}$, so
$D \approx |\Delta L|/T + \lambda T$ is smallest at $T = \sqrt{|\Delta L|/\lambda}$, i.e.
$w_2 \approx 1/(\lambda|\Delta L|)$ (about 0.45 for $\lambda = 0.5$ and paper-4.1's
$|\Delta L| = 4.47$ N m s).

Run: ``python examples/tune_weights.py`` (50 segments, 12 iterations) or ``--small`` (20
segments, 4 iterations); ``--json PATH`` writes the history.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import kdto
import kdto.detumble

LAMBDA = 0.5  # N m per second of manoeuvre
P_NORM = 8.0  # smooth maximum over the collocation points


def build(num_segments: int):
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import kdto.detumble.plan
    import kdto.detumble.problem as dt
    import kdto.detumble.scenarios

    sc = kdto.detumble.scenarios.get("paper-4.1")
    config, p0 = sc.config, sc.params
    ocp = dt.detumble_ocp(config)

    def disturbance_torque(p, x, u):
        pos, R, *_ = dt.split_state(config, x)
        F_t = kdto.detumble.target.total_wrench(p.robot.target, R, u)
        return kdto.detumble.target.disturbance_wrench(pos, F_t)[3:]

    def objective(theta, guess):
        """D(w2 = exp(theta)) and, as aux, (T*, peak torque, solve status)."""
        p = eqx.tree_at(lambda r: r.w2, p0, jnp.exp(theta))
        sol = kdto.solve(
            ocp,
            p,
            num_segments=num_segments,
            solver=kdto.detumble.plan.DEFAULT_SOLVER,
            guess=guess,
        )
        tau = jax.vmap(lambda x, u: disturbance_torque(p, x, u))(sol.x, sol.u)
        mag = jnp.sqrt(jnp.sum(tau**2, axis=-1) + 1e-12)
        peak = jnp.mean(mag**P_NORM) ** (1.0 / P_NORM)
        return peak + LAMBDA * sol.T, (sol.T, peak, sol.status)

    value_and_grad = jax.jit(jax.value_and_grad(objective, has_aux=True))

    def evaluate(theta: float):
        # The guess (a time guess for this w2) is data, not differentiated.
        p = eqx.tree_at(lambda r: r.w2, p0, jnp.exp(jnp.asarray(theta)))
        (D, (T, peak, status)), g = value_and_grad(jnp.asarray(theta), dt.default_guess(p))
        if int(status) != kdto.RESULTS.converged:
            raise RuntimeError(f"w2 = {math.exp(theta):.4g}: {kdto.RESULTS(int(status)).message}")
        return float(D), float(g), float(T), float(peak)

    dL = float(jnp.linalg.norm(dt.angular_momentum_change(p0)))
    return evaluate, dL


def tune(num_segments: int = 50, iterations: int = 12, w2: float = 1.0, step: float = 1.0):
    """Gradient descent with backtracking on theta = log w2; returns the history (a list of
    dicts, one per accepted iterate)."""
    evaluate, dL = build(num_segments)
    theta = math.log(w2)
    t0 = time.perf_counter()
    D, g, T, peak = evaluate(theta)
    print(
        f"downstream objective D = peak |tau_dis| + {LAMBDA} T*, planner paper-4.1, {num_segments} segments"
    )
    print(f"first evaluation (compile + solve + gradient): {time.perf_counter() - t0:.1f} s")
    print(f"estimate from the Cauchy-Schwarz bound: w2 ~ 1/(lambda |dL|) = {1 / (LAMBDA * dL):.3f}")
    print(" it |     w2 |  T* [s] | peak [N m] |        D |  dD/dlog w2 | step")
    history = []

    def record(it, theta, D, g, T, peak, s):
        history.append({"iteration": it, "w2": math.exp(theta), "T": T, "peak_torque": peak, "D": D,
                        "dD_dlog_w2": g, "step": s})  # fmt: skip
        print(
            f"{it:3d} | {math.exp(theta):6.4f} | {T:7.4f} | {peak:10.5f} | {D:8.5f} | {g:11.5f} | {s:.3g}"
        )

    record(0, theta, D, g, T, peak, 0.0)
    s = step
    for it in range(1, iterations + 1):
        while True:
            trial = theta - s * g
            D_new, g_new, T_new, peak_new = evaluate(trial)
            if D_new < D or s < 1e-3:
                break
            s *= 0.5  # backtrack
        if D_new >= D:
            print("no further decrease; stopping")
            break
        theta, D, g, T, peak = trial, D_new, g_new, T_new, peak_new
        record(it, theta, D, g, T, peak, s)
        s = min(2 * s, step)
        if abs(g) < 1e-4:
            print("gradient below 1e-4; converged")
            break
    print(f"tuned w2 = {math.exp(theta):.4f}: T* = {T:.3f} s, peak torque {peak:.4f} N m, D = {D:.5f} "
          f"(from {history[0]['D']:.5f} at w2 = {history[0]['w2']:g}); {time.perf_counter() - t0:.0f} s")  # fmt: skip
    return history


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--small", action="store_true", help="20 segments, 4 iterations")
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--json", default=None, help="write the history here")
    args = ap.parse_args(argv)
    kdto.setup()
    n, its = (20, 4) if args.small else (50, 12)
    history = tune(num_segments=n, iterations=args.iterations or its)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"segments": n, "lambda": LAMBDA, "history": history}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
