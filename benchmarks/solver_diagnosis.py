"""Where the default solver fails: paper-4.1 perturbed one aspect at a time, solved with a free
final time (the problem as posed) and with the final time held at `detumble.time_guess`
(benchmarks/RESULTS.md, "Known limitation").

    .venv/bin/python benchmarks/solver_diagnosis.py [--segments 50]

Prints one line per case: status, outer/inner iterations, T, grid cost, scaled defect and KKT
residual for the free-time solve, and status / inner iterations / cost for the fixed-time one.
"""

from __future__ import annotations

import argparse
import time

import _common as C
import numpy as np

CASES = {
    "v0 x 1.3": ([6, 7], [0.13, 0.065]),
    "position + (0.03, -0.02, 0.02)": ([0, 1, 2], [0.03, -0.02, 0.42]),
    "angles (0.03, -0.02, 0.01)": ([3, 4, 5], [0.03, -0.02, 0.01]),
    "rates (5, -4, 3) mrad/s": ([9, 10, 11], [0.005, -0.004, 0.003]),
    "v0z = 0.005": ([8], [0.005]),
    "v0 = (0.24, 0.12, 0) (Fig. 10)": ([6, 7], [0.24, 0.12]),
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--segments", type=int, default=50)
    ap.add_argument("--no-time-guess", action="store_true", help="solve from the generic guess")
    a = ap.parse_args(argv)
    jax = C.setup_jax("float64")
    import kdto.detumble
    from kdto.detumble import problem as dt
    from kdto.detumble import scenarios as S

    model = kdto.detumble.models.load()
    ocp = dt.detumble_ocp(dt.DetumbleConfig())
    solver = kdto.detumble.plan.DEFAULT_SOLVER
    print(f"solver diagnosis, {a.segments} segments; {C.machine(jax)['date']}")
    for name, (idx, val) in CASES.items():
        s = np.array(S.S_INI_41)
        s[idx] = val
        p = dt.make_params(model, s, S.S_FIN)
        tg = float(dt.time_guess(p))
        t0 = time.perf_counter()
        # With the detumbling client's guess (final time from the momentum bound), as
        # `kdto.detumble.plan` solves it; `--no-time-guess` leaves the generic default (mid-range T).
        g = None if a.no_time_guess else dt.default_guess(p)
        free = kdto.solve(ocp, p, num_segments=a.segments, solver=solver, guess=g)
        t_free = time.perf_counter() - t0
        pf = dt.make_params(model, s, S.S_FIN, T_min=tg, T_max=tg)
        fixed = kdto.solve(ocp, pf, num_segments=a.segments, solver=solver, guess=g)
        st = lambda sol: kdto.RESULTS(int(sol.status)).name
        print(
            f"{name:32s} free: {st(free):14s} {int(free.iterations.outer):3d}/"
            f"{int(free.iterations.inner):5d} T={float(free.T):7.3f} J={float(free.cost):9.5f} "
            f"defect={float(free.max_defect):.1e} kkt={float(free.kkt_residual):.1e} "
            f"({t_free:.1f} s) | T fixed at {tg:.3f}: {st(fixed)} "
            f"{int(fixed.iterations.inner)} it. J={float(fixed.cost):.5f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
