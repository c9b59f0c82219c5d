r"""Roofline estimate of one barrier-Newton inner iteration on the detumbling NLP.

Per problem and per inner iteration, kdto's Newton inner solver (`kdto.solvers.newton.barrier_newton`)

1. assembles the stage-structured Hessian (`CollocationNLP.newton_system`: per-point Hessians
   of the dynamics/cost terms by `jax.hessian`, per-segment $\mu J_k^T J_k$),
2. factors it by the block-tridiagonal Cholesky recursion of `kdto.solvers.linear` (a `lax.scan` over
   $K$ superblocks of size $b$: Hermite-Simpson pairs point $2k$ with midpoint $2k+1$, so
   $K = N + 1$, $b = 2(n+m) = 48$; trapezoidal $K = N+1$, $b = n+m = 24$) and solves for two
   right-hand sides (the step and the final-time border),
3. evaluates the merit (line search, usually one trial) and its gradient at the new point.

Flops and bytes come from two sources:

- XLA's `compiled.cost_analysis()` of (1) and (3) for a batch of B problems, divided by B.
  These have no loops, so the count is complete.
- An analytic count for (2): XLA's cost analysis visits a `while`/`scan` body once, so it would
  undercount the recursion $K$-fold.  Per superblock: Cholesky $b^3/3$, triangular solve
  $E L^{-T}$ $b^3$, update $F F^T$ $2b^3$ (XLA does a full product); bytes: $D, E$ read and
  $L, F$ written in the factor, $L, F$ read again by the forward and backward solves
  ($\approx 8$ matrices of $b^2$ words per superblock).

A typical iteration is timed as the sum of its components at batch B (one Hessian, one factor
+ solve, one line-search trial, one gradient); the first iteration from the default guess is
also timed whole (`barrier_newton(..., max_iter=1)`), which adds the inertia-correction search
(there ~18 shifted factorizations before the matrix is positive definite).  Flops and bytes
times B over the typical time give the fraction of an H100's peak bandwidth / flop rate
reached; `roofline_iteration_time_s` is the time that peak would allow.

    .venv/bin/python benchmarks/roofline.py --batches 1 8 --segments 25      # CPU, quick
    python benchmarks/roofline.py --batches 1 64 512 4096                    # GPU

Writes benchmarks/results/roofline.json (rows merged on batch/device/dtype/segments/method).
"""

from __future__ import annotations

import argparse
import time

import _common as C

# Vendor peaks of an H100 SXM (80 GB HBM3): memory bandwidth, fp64 tensor-core and fp64 /
# fp32 vector (CUDA-core) rates.
H100 = {
    "bandwidth_Bps": 3.35e12,
    "fp64_tensor_flops": 67e12,
    "fp64_vector_flops": 34e12,
    "fp32_vector_flops": 67e12,
}


def _cost(compiled) -> dict:
    try:
        ca = compiled.cost_analysis()
    except Exception:  # noqa: BLE001 - backend without cost analysis
        return {}
    if isinstance(ca, list | tuple):
        ca = ca[0] if ca else {}
    ca = ca or {}
    return {
        "flops": float(ca.get("flops", 0.0)),
        "bytes": float(ca.get("bytes accessed", 0.0)),
        "transcendentals": float(ca.get("transcendentals", 0.0)),
    }


def nlp_sizes(ocp, tr) -> dict:
    n, m = ocp.num_states, ocp.num_controls
    M = tr.num_points
    s = n + m
    if tr.method == "hermite_simpson":
        K, b = (M + 1) // 2, 2 * s
    else:
        K, b = M, s
    return {
        "states": n,
        "controls": m,
        "points": M,
        "variables": M * s + 1,
        "defect_rows": tr.num_defects * n,
        "superblocks": K,
        "block": b,
    }


def banded_estimate(K: int, b: int, word: int, rhs: int = 2) -> dict:
    """Flops and bytes of `kdto.solvers.linear.factor` + `.solve` (rhs right-hand sides)."""
    flops = K * (b**3 / 3 + b**3 + 2 * b**3) + 2 * K * rhs * (2 * b * b)
    bytes_ = K * 8 * b * b * word + 4 * K * b * rhs * word
    return {"flops": float(flops), "bytes": float(bytes_)}


def _components(ocp, params, guess, segments, method, dtype, solver):
    """The batched NLP at the default guess and jitted component functions (`solver`: the
    augmented Lagrangian with barrier Newton whose first iteration is measured)."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from kdto import _solve as S
    from kdto.solvers import auglag as _auglag
    from kdto.solvers import barrier as _barrier
    from kdto.solvers import newton as _newton
    from kdto.solvers.base import KKTMultipliers

    dtype = S._dtype(dtype)
    setup = S._Setup(solver)
    tr = S._transcription(segments, method, None, dtype)
    ocp = S._cast(ocp, dtype)
    params, guess = S._cast(params, dtype), S._cast(guess, dtype)

    def build(p, g):
        r0 = ocp.resolve(p, dtype)
        X0, U0, T0 = S._initial_guess(ocp, r0, tr, g)
        T0 = jnp.clip(T0, r0.T_min, r0.T_max)
        scaling = S._scaling(ocp, r0, tr, X0, U0, T0, p, setup)
        nlp = S._build_nlp(ocp, tr, p, scaling, solver.linear_solver)
        z0 = _barrier.interior_point(nlp.pack(X0, U0, T0), nlp.lower, nlp.upper)
        return nlp, z0

    nlp_b, z_b = eqx.filter_jit(eqx.filter_vmap(build))(params, guess)
    mu = jnp.asarray(solver.initial_penalty, dtype)
    beta = jnp.asarray(solver.inner.barrier_init, dtype)

    def mult_of(nlp, z):
        _, c, g = nlp.evaluate(z)
        zero = jnp.zeros_like(z)
        return KKTMultipliers(lam=jnp.zeros_like(c), nu=jnp.zeros_like(g), nu_lo=zero, nu_hi=zero)

    def fun_of(nlp, z):
        mult = mult_of(nlp, z)
        return mult, lambda zz: _auglag.merit(nlp, zz, mult, mu, bound_terms=False)

    def hessian(nlp, z):
        return nlp.newton_system(z, mult_of(nlp, z), mu, bound_terms=False)

    def factor_solve(nlp, z, system):
        gZ, gT = nlp.split(z)
        return system.solve(gZ, gT, jnp.asarray(1e-8, dtype))

    def merit_grad(nlp, z):
        return jax.value_and_grad(fun_of(nlp, z)[1])(z)

    def merit(nlp, z):
        return fun_of(nlp, z)[1](z)

    def iteration(nlp, z):
        mult, fun = fun_of(nlp, z)
        r = _newton.barrier_newton(nlp, fun, z, jnp.zeros((), dtype), mult, mu, beta, 1)
        return r.z, r.value

    vm = lambda f: eqx.filter_jit(eqx.filter_vmap(f))
    fns = {
        "hessian": (vm(hessian), (nlp_b, z_b)),
        "merit_grad": (vm(merit_grad), (nlp_b, z_b)),
        "merit": (vm(merit), (nlp_b, z_b)),
        "iteration": (vm(iteration), (nlp_b, z_b)),
    }
    system = fns["hessian"][0](nlp_b, z_b)
    fns["factor_solve"] = (vm(factor_solve), (nlp_b, z_b, system))
    return fns, ocp, tr


def _time(jax, compiled, args, repeats: int) -> float:
    jax.block_until_ready(compiled(*args))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def analyze(jax, batch: int, segments: int, method: str, dtype: str, solver, repeats=5) -> dict:
    import kdto.detumble

    sc = kdto.detumble.scenarios.get(f"random-{batch}")
    ocp = kdto.detumble.problem.detumble_ocp(sc.config)
    guess = jax.vmap(kdto.detumble.problem.default_guess)(sc.params)
    fns, ocp_c, tr = _components(ocp, sc.params, guess, segments, method, dtype, solver)
    word = 8 if dtype == "float64" else 4
    sizes = nlp_sizes(ocp_c, tr)
    out = {"batch": batch, "segments": segments, "method": method, "dtype": dtype, **sizes}
    comp = {}
    for name, (fn, args) in fns.items():
        t0 = time.perf_counter()
        compiled = fn.lower(*args).compile()
        compile_s = time.perf_counter() - t0
        cost = _cost(compiled.compiled)
        t = _time(jax, compiled, args, repeats)
        comp[name] = {
            "time_s": t,
            "compile_s": compile_s,
            "xla_flops_per_problem": cost.get("flops", 0.0) / batch,
            "xla_bytes_per_problem": cost.get("bytes", 0.0) / batch,
        }
    band = banded_estimate(sizes["superblocks"], sizes["block"], word)
    comp["factor_solve"]["analytic_flops_per_problem"] = band["flops"]
    comp["factor_solve"]["analytic_bytes_per_problem"] = band["bytes"]
    flops = (
        comp["hessian"]["xla_flops_per_problem"]
        + band["flops"]
        + comp["merit"]["xla_flops_per_problem"]
        + comp["merit_grad"]["xla_flops_per_problem"]
    )
    bytes_ = (
        comp["hessian"]["xla_bytes_per_problem"]
        + band["bytes"]
        + comp["merit"]["xla_bytes_per_problem"]
        + comp["merit_grad"]["xla_bytes_per_problem"]
    )
    # A typical iteration: one Hessian, one factor + solve (the first shift accepted), one
    # line-search trial and the merit gradient at the new point.  The measured first iteration
    # from the guess (`iteration`) also pays the shift search (~18 factorizations there).
    t_it = sum(comp[k]["time_s"] for k in ("hessian", "factor_solve", "merit", "merit_grad"))
    peak_f = H100["fp64_vector_flops" if dtype == "float64" else "fp32_vector_flops"]
    out.update(
        components=comp,
        flops_per_iteration_per_problem=flops,
        bytes_per_iteration_per_problem=bytes_,
        factor_floor_bytes_per_problem=band["bytes"],
        arithmetic_intensity=flops / bytes_ if bytes_ else None,
        iteration_time_s=t_it,
        first_iteration_time_s=comp["iteration"]["time_s"],
        achieved_flops=flops * batch / t_it,
        achieved_bandwidth_Bps=bytes_ * batch / t_it,
        fraction_of_h100_bandwidth=bytes_ * batch / t_it / H100["bandwidth_Bps"],
        fraction_of_h100_fp64_tensor=flops * batch / t_it / H100["fp64_tensor_flops"],
        fraction_of_h100_vector=flops * batch / t_it / peak_f,
        roofline_iteration_time_s=max(
            flops * batch / peak_f, bytes_ * batch / H100["bandwidth_Bps"]
        ),
    )
    return out


def print_rows(rows):
    print(
        f"{'batch':>6} {'iter [ms]':>10} {'1st it':>8} {'hess':>8} {'fact+sol':>8} {'merit+g':>8} {'merit':>8}"
        f" {'MFLOP/it/pb':>11} {'MB/it/pb':>9} {'GFLOP/s':>9} {'GB/s':>8} {'%BW':>6} {'%fp':>6}"
        f" {'roofline [ms]':>13}"
    )
    for r in rows:
        c = r["components"]
        ms = lambda k: f"{c[k]['time_s'] * 1e3:8.2f}"
        print(
            f"{r['batch']:6d} {r['iteration_time_s'] * 1e3:10.2f} {ms('iteration')} {ms('hessian')} {ms('factor_solve')}"
            f" {ms('merit_grad')} {ms('merit')} {r['flops_per_iteration_per_problem'] / 1e6:11.2f}"
            f" {r['bytes_per_iteration_per_problem'] / 1e6:9.2f} {r['achieved_flops'] / 1e9:9.2f}"
            f" {r['achieved_bandwidth_Bps'] / 1e9:8.2f} {100 * r['fraction_of_h100_bandwidth']:6.2f}"
            f" {100 * r['fraction_of_h100_vector']:6.2f} {r['roofline_iteration_time_s'] * 1e3:13.3f}"
        )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--segments", type=int, default=50)
    ap.add_argument(
        "--method", default="hermite_simpson", choices=("hermite_simpson", "trapezoidal")
    )
    ap.add_argument("--dtype", default="float64", choices=("float64", "float32"))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=str(C.RESULTS / "roofline.json"))
    a = ap.parse_args(argv)
    jax = C.setup_jax(a.dtype)
    import kdto.detumble

    solver = kdto.AugmentedLagrangian(inner=kdto.BarrierNewton())
    meta = C.machine(jax)
    print(
        f"roofline of one Newton inner iteration on {meta['device']}; load {meta['load_average_1_5_15']}"
    )
    rows = []
    for b in a.batches:
        r = analyze(jax, b, a.segments, a.method, a.dtype, solver, a.repeats)
        r.update(device=meta["device"], date=meta["date"], load_average=meta["load_average_1_5_15"])
        rows.append(r)
        print_rows([r])
    print(
        "(times per batch: iter = a typical Newton iteration (sum of the components), 1st it ="
        " the measured first iteration from the guess; flops/bytes per problem: XLA cost"
        " analysis of Hessian + merit + gradient, analytic banded factor/solve; %fp of the"
        f" {'fp64' if a.dtype == 'float64' else 'fp32'} vector peak, %BW of 3.35 TB/s)"
    )
    C.merge_rows(a.out, rows, ("batch", "device", "dtype", "segments", "method"))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
