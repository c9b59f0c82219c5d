r"""How well conditioned is the interior point's condensed KKT matrix (issue 19, goals 3 and 4)?

At chosen iterations of one solve (`random-<n>` member `--member`, 50 Hermite-Simpson
segments, the default `InteriorPoint`), the condensed matrix of the step,
$H_\rho = W + \Sigma + G^T\Sigma_s G + \rho J^T J$ (`kdto.solvers.interior_point`, without the
inertia-correction shift), is assembled densely for several $\rho$ (the solver's
`dual_penalty`, default 1e6), restricted to the free variables and equilibrated,
$\hat H = D^{-1/2} H_\rho D^{-1/2}$ with $D = \mathrm{diag}(H_\rho)$.  A Cholesky factorization
in floating point can only be trusted when the smallest eigenvalue of $\hat H$ is well above
the unit roundoff (1.1e-16 in float64, 6e-8 in float32): below it, the factor of a positive
definite matrix may fail, and the step's error along the matching directions is of the order
of the step itself.  Each row records that eigenvalue, the number of negative ones (rounding
in the eigen solver itself shows up there once it is near 1e-16), whether kdto's own block
Cholesky of $H_\rho$ (as the step factors it, shift 0) is finite.

    .venv/bin/python benchmarks/kkt_conditioning.py --member 40 --iterations 10 26 40 \
        --out benchmarks/results/kkt_conditioning.json
"""

from __future__ import annotations

import argparse
import time

import _common as C
import numpy as np


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--family", default="random-64")
    ap.add_argument("--member", type=int, default=40)
    ap.add_argument("--segments", type=int, default=50)
    ap.add_argument("--iterations", type=int, nargs="+", default=[10, 26, 40])
    ap.add_argument("--rho", type=float, nargs="+", default=[1e6, 1e7, 1e8])
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)

    jax = C.setup_jax()
    import equinox as eqx
    import jax.numpy as jnp

    import kdto
    import kdto.detumble
    from kdto.solvers.barrier import safeguard, slacks

    sc = kdto.detumble.scenarios.get(a.family)
    ocp = kdto.detumble.problem.detumble_ocp(sc.config)
    p = jax.tree_util.tree_map(lambda v: v[a.member], sc.params)
    guess = kdto.detumble.problem.default_guess(p)
    nlp, solver, st = C.interior_point_start(ocp, p, guess, a.segments)
    step = eqx.filter_jit(solver.step)

    @eqx.filter_jit
    def condensed(st, rho):
        """H_rho as `InteriorPoint.step` assembles it (before the shift), its free-variable
        mask, and whether the block Cholesky of it is finite."""
        z = st.z
        flo, fhi, hold = solver._masks(nlp, z)
        held = hold | (nlp.continuation_mask() & st.frozen)
        slo, shi = slacks(z, nlp.lower, nlp.upper, flo, fhi)
        nu_lo = safeguard(st.mult.nu_lo, slo, flo, st.barrier)
        nu_hi = safeguard(st.mult.nu_hi, shi, fhi, st.barrier)
        nu_s = safeguard(st.nu_s, st.slack, jnp.ones(st.slack.shape, bool), st.barrier)
        sig = jnp.where(flo, nu_lo / slo, 0.0) + jnp.where(fhi, nu_hi / shi, 0.0)
        system = nlp.newton_system(
            z, st.mult, rho, bound_terms=False, gauss_newton=True, path_linear=True,
            path_sigma=nu_s / st.slack if st.slack.size else None, lin=nlp.linearize(z, st.mult),
        )  # fmt: skip
        H = system.dense() + jnp.diag(sig)
        # As `regularized_step` factors it: Sigma on the diagonal, held variables dropped.
        bZ, bT = nlp.split(sig)
        hZ, hT = nlp.split(held)
        shifted = eqx.tree_at(
            lambda s: (s.P, s.D), system,
            (system.P + jax.vmap(jnp.diag)(bZ), system.D + (bT if nlp.free_time else 0.0)),
        )  # fmt: skip
        one = jnp.ones((), z.dtype)
        shifted = shifted.restricted(hZ, hT if nlp.free_time else True, jnp.ones_like(bZ), one)
        fac = shifted.factor(jnp.zeros((), z.dtype))
        finite = jnp.all(jnp.isfinite(fac.blocks[0])) & jnp.isfinite(fac.schur)
        return H, held, finite

    rows = []
    t0 = time.perf_counter()
    for k in range(max(a.iterations) + 1):
        if k in a.iterations:
            for rho in a.rho:
                H, held, finite = condensed(st, jnp.asarray(rho))
                keep = ~np.asarray(held)
                Hk = np.asarray(H)[np.ix_(keep, keep)]
                d = 1.0 / np.sqrt(np.abs(np.diag(Hk)))
                ev = np.linalg.eigvalsh(d[:, None] * Hk * d[None, :])
                rows.append(dict(
                    iteration=k, rho=rho, barrier=float(st.barrier),
                    scaled_violation=float(st.viol.total),
                    equilibrated_min_eig=float(ev[0]), equilibrated_max_eig=float(ev[-1]),
                    negative_eigs=int(np.sum(ev < 0)), block_cholesky_finite=bool(finite),
                    size=int(keep.sum()),
                ))  # fmt: skip
                r = rows[-1]
                print(f"it {k:3d} rho {rho:.0e} barrier {r['barrier']:.1e}: equilibrated eig min "
                      f"{r['equilibrated_min_eig']:+.2e} max {r['equilibrated_max_eig']:.2e} "
                      f"(#neg {r['negative_eigs']}), block Cholesky finite: {r['block_cholesky_finite']}",
                      flush=True)  # fmt: skip
        st = step(nlp, st)
    print(f"({time.perf_counter() - t0:.0f} s)")
    if a.out:
        C.write_doc(a.out, "kkt_conditioning.py", argv, rows, family=a.family, member=a.member,
                    segments=a.segments, load_1min_before=C.load_average())  # fmt: skip


if __name__ == "__main__":
    main()
