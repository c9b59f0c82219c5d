"""Where one interior-point iteration's time goes on the CPU, and what a vmapped batch costs
per member (issue 19, goal 2).

Part 1, paper-4.1 at 50 Hermite-Simpson segments, B = 1: each piece of an iteration jitted on
its own and timed at the solver's starting point (median of `--repeats` calls after a
compile): the NLP's values (`evaluate`), one linearization (values, per-point Jacobians and
the Lagrangian's Hessian blocks, forward over reverse: `linearize`), the condensed KKT matrix
(`newton_system`, which includes the linearization), that plus its block Cholesky factor and
one solve, and a whole `InteriorPoint.step` (which adds the second-order correction's solve,
the filter line search and the multiplier updates).

Part 2, random-64: `solve_batch` (vmap) of the first B members for a fixed 30 steps (none
converges that early), timed after a compile: milliseconds per step and per member-step.  On
a CPU a vmapped batch brings no parallelism; this measures whether it amortizes the per-kernel
overhead of small blocks.

    .venv/bin/python benchmarks/iteration_cost.py --batches 1 8 32 \
        --out benchmarks/results/iteration_cost.json
"""

from __future__ import annotations

import argparse
import time

import _common as C
import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--segments", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--batches", type=int, nargs="*", default=[1, 8, 32])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    load = C.load_average()

    jax = C.setup_jax()
    import equinox as eqx
    import jax.numpy as jnp

    import kdto
    import kdto.detumble
    from kdto.solvers.barrier import regularized_step

    dt = kdto.detumble.problem
    sc = kdto.detumble.scenarios.get("paper-4.1")
    ocp = dt.detumble_ocp(sc.config)
    p = sc.params
    guess = dt.default_guess(p)
    nlp, solver, st = C.interior_point_start(ocp, p, guess, a.segments)

    def system(nlp, st):
        sig_s = st.nu_s / st.slack if st.slack.size else None
        return nlp.newton_system(st.z, st.mult, st.rho, bound_terms=False, gauss_newton=True,
                                 path_linear=True, path_sigma=sig_s)  # fmt: skip

    def factor_solve(nlp, st):
        z = st.z
        return regularized_step(nlp, system(nlp, st), jnp.zeros_like(z), jnp.zeros(z.shape, bool),
                                jnp.ones_like(z), st.delta)  # fmt: skip

    pieces = {
        "evaluate": lambda nlp, st: nlp.evaluate(st.z),
        "linearize": lambda nlp, st: nlp.linearize(st.z, st.mult),
        "newton_system (incl. linearize)": system,
        "newton_system + factor + solve": factor_solve,
        "InteriorPoint.step": solver.step,
    }
    rows = []
    for name, fn in pieces.items():
        f = eqx.filter_jit(fn)
        t0 = time.perf_counter()
        jax.block_until_ready(f(nlp, st))
        tc = time.perf_counter() - t0
        ts = []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(f(nlp, st))
            ts.append(time.perf_counter() - t0)
        rows.append(dict(part=1, piece=name, median_ms=1e3 * float(np.median(ts)),
                         min_ms=1e3 * float(np.min(ts)), compile_s=tc))  # fmt: skip
        print(f"{name:34s} {rows[-1]['median_ms']:8.3f} ms (min {rows[-1]['min_ms']:.3f})",
              flush=True)  # fmt: skip

    sr = kdto.detumble.scenarios.get("random-64")
    fixed = kdto.InteriorPoint(max_steps=a.steps)
    for B in a.batches:
        pb = jax.tree_util.tree_map(lambda v: v[:B], sr.params)
        gb = jax.vmap(dt.default_guess)(pb)

        def run():
            return jax.block_until_ready(kdto.solve_batch(
                ocp, pb, guess=gb, guess_batched=True, num_segments=a.segments, solver=fixed))  # fmt: skip

        run()
        t0 = time.perf_counter()
        s = run()
        wall = time.perf_counter() - t0
        steps = int(np.max(s.iterations.outer))
        total = int(np.sum(s.iterations.outer))
        rows.append(dict(part=2, batch=B, steps=steps, wall_s=wall, ms_per_step=1e3 * wall / steps,
                         ms_per_member_step=1e3 * wall / total))  # fmt: skip
        print(f"B = {B:3d}: {rows[-1]['ms_per_step']:.1f} ms per step, "
              f"{rows[-1]['ms_per_member_step']:.2f} ms per member-step", flush=True)  # fmt: skip
    if a.out:
        C.write_doc(a.out, "iteration_cost.py", argv, rows, load_1min_before=load,
                    segments=a.segments)  # fmt: skip


if __name__ == "__main__":
    main()
