"""IPOPT throughput on a list of detumbling problems: serially (one core) and with one process
per core (`multiprocessing`, spawn), using `casadi_baseline`.

Each worker builds the CasADi NLP once (not timed: the analogue of kdto's compile, reported as
`build_s`) and then solves its share; the clock covers the solves only.  Imports numpy and
casadi_baseline alone (no JAX), so a spawned worker starts quickly.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import casadi_baseline as cb  # noqa: E402

_PROB = None


def weights_of(params, i: int = 0) -> dict:
    """The CasADi weights of member `i` of a (batched) `DetumbleParams`."""
    g = lambda a: float(np.asarray(a).reshape(-1)[i])
    return dict(
        w1=g(params.w1),
        w2=g(params.w2),
        wf=g(params.wf),
        wt=g(params.wt),
        w_force=g(params.w_force),
        rho=g(params.rho),
    )


def problems_of(params, k: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(s_ini, s_fin) of the first `k` members; checks that the rest of the NLP (weights, boxes,
    target mass properties) is what `casadi_baseline` builds."""
    s0 = np.asarray(params.s_ini, np.float64).reshape(-1, 12)
    s1 = np.asarray(params.s_fin, np.float64).reshape(-1, 12)
    k = min(k, s0.shape[0])
    w = weights_of(params)
    for name, val in w.items():
        a = np.asarray(getattr(params, name), np.float64).reshape(-1)[:k]
        if not np.allclose(a, val):
            raise ValueError(f"IPOPT baseline: weight {name} differs between members")
    checks = dict(
        pos_lo=(-0.6, -0.6, 0.2),
        pos_hi=(0.6, 0.6, 0.6),
        f_max=(30.0, 30.0, 30.0),
        tau_max=(10.0, 10.0, 10.0),
        beta_margin=0.35,
        T_min=0.5,
        T_max=60.0,
        w3=0.0,
    )
    for name, val in checks.items():
        a = np.asarray(getattr(params, name), np.float64)
        if not np.allclose(a.reshape(-1, np.size(val))[:k], np.asarray(val).reshape(1, -1)):
            raise ValueError(f"IPOPT baseline: {name} is not casadi_baseline's default")
    t = params.robot.target
    if not np.allclose(np.asarray(t.mass, np.float64).reshape(-1)[:k], cb.TARGET_MASS):
        raise ValueError("IPOPT baseline: target mass is not casadi_baseline's")
    return [(s0[i], s1[i]) for i in range(k)]


def _init(segments, method, weights, barrier):
    global _PROB
    _PROB = cb.build(segments, method, **weights)
    if barrier is not None:
        barrier.wait()


def _solve(prob):
    s = _PROB.solve(s_ini=prob[0], s_fin=prob[1])
    return {
        "T": s["T"],
        "cost": s["cost"],
        "success": s["success"],
        "iterations": s["iterations"],
        "max_defect": s["max_defect"],
        "solve_time_s": s["solve_time_s"],
    }


def _noop(_):
    return os.getpid()


def serial(problems, segments, method, weights) -> dict:
    t0 = time.perf_counter()
    _init(segments, method, weights, None)
    build = time.perf_counter() - t0
    _solve(problems[0])  # warm-up (first call allocates IPOPT's structures)
    t0 = time.perf_counter()
    out = [_solve(p) for p in problems]
    wall = time.perf_counter() - t0
    return {
        "problems": len(problems),
        "wall_s": wall,
        "solves_per_s": len(problems) / wall,
        "build_s": build,
        "results": out,
        "success_fraction": float(np.mean([r["success"] for r in out])),
        "median_iterations": float(np.median([r["iterations"] for r in out])),
        "median_solve_s": float(np.median([r["solve_time_s"] for r in out])),
    }


def parallel(problems, segments, method, weights, processes: int | None = None) -> dict:
    """One process per core (default `os.cpu_count()`), each with its own IPOPT instance; the
    problems are dealt out one at a time (chunksize 1)."""
    n = processes or os.cpu_count() or 1
    ctx = mp.get_context("spawn")
    barrier = ctx.Manager().Barrier(n)
    with ctx.Pool(n, initializer=_init, initargs=(segments, method, weights, barrier)) as pool:
        pool.map(_noop, range(n), chunksize=1)  # every worker built and warm
        pool.map(_solve, problems[:n], chunksize=1)  # warm-up solve in each
        t0 = time.perf_counter()
        out = pool.map(_solve, problems, chunksize=1)
        wall = time.perf_counter() - t0
    return {
        "problems": len(problems),
        "processes": n,
        "wall_s": wall,
        "solves_per_s": len(problems) / wall,
        "success_fraction": float(np.mean([r["success"] for r in out])),
    }
