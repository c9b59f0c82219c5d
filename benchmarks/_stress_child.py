"""One run of a batched path for `stress_hang.py` (a fresh process each time).

    python benchmarks/_stress_child.py batch   # vmapped solve_batch, 64 block moves, interior point
    python benchmarks/_stress_child.py mjx     # vmapped MJX rollout of 64 robots, 0.2 s each

Goes through `kdto.setup()` (what a user's script does) and runs under `kdto.watchdog`, so a wedge
exits 3 with the stacks instead of waiting forever.  Uses the persistent compilation cache, as a
user's second run would.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import kdto  # noqa: E402


def batch():
    import jax.numpy as jnp
    from _common import block_ocp

    solver = kdto.InteriorPoint()
    p = {"w": jnp.linspace(1.0, 2.0, 64)}
    ocp = kdto.OCP(
        dynamics=block_ocp().dynamics,
        running_cost=lambda t, x, u, p: p["w"] * u[0] ** 2,
        x0=[0.0, 0.0],
        xT=[1.0, 0.0],
        time_bounds=(1.0, 1.0),
        num_controls=1,
    )
    sol = kdto.solve_batch(ocp, p, num_segments=20, solver=solver)
    sol.cost.block_until_ready()
    ok = bool(jnp.all(sol.status == 0))
    print(f"batch: 64 members, all converged: {ok}, cost[0] = {float(sol.cost[0]):.6f}")
    return 0 if ok else 1


def mjx():
    import numpy as np
    from bench_simulate import hold_plan, prepared

    from kdto.detumble import sim as S

    sim = S.default_simulator(n_records=20)
    cases = prepared(sim, hold_plan(sim, 0.2), 64)
    out = sim.rollout([c for c, _ in cases])
    ok = bool(np.all(np.isfinite(np.asarray(out["qpos"]))))
    print(f"mjx: 64 rollouts, finite: {ok}")
    return 0 if ok else 1


if __name__ == "__main__":
    kdto.setup()
    t0 = time.perf_counter()
    stall = float(os.environ.get("KDTO_WATCHDOG_S", "120"))
    with kdto.watchdog(stall):
        rc = {"batch": batch, "mjx": mjx}[sys.argv[1]]()
    print(f"done in {time.perf_counter() - t0:.1f} s")
    raise SystemExit(rc)
