"""Throughput of the plan execution in `kdto.detumble.sim`: MuJoCo's C engine (`mj_step` loop) vs MJX
(jit + vmap + lax.scan) at several batch sizes, and the MJX compile time.

    .venv/bin/python benchmarks/bench_simulate.py                      # batches 1 64 (CPU)
    .venv/bin/python benchmarks/bench_simulate.py --batches 1 64 1024  # e.g. on a GPU
    .venv/bin/python benchmarks/bench_simulate.py --plan results/paper-4.1.json

Without `--plan`, each case holds the MJCF's initial configuration with a random (weld-
consistent) initial velocity: the same controller, constraint solve and RK4 step as a planned
manoeuvre, without having to plan first.  The persistent compilation cache is off, so the
compile time is honest; compile (trace + lower + XLA) is the first call minus a compiled call,
and every clock stops after `block_until_ready`.  (Importing kdto sizes XLA:CPU's pools to one
worker, which keeps the vmapped program from wedging: docs/decisions/cpu-thread-pool.md.)  Prints
a table and writes benchmarks/results/bench_simulate.json.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("JAX_ENABLE_X64", "1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from kdto import _io  # noqa: E402
from kdto.detumble import sim as S  # noqa: E402


def hold_plan(sim: S.Simulator, T: float) -> dict:
    """A plan dictionary that holds the keyframe for T seconds (the same graph as a real plan)."""
    m = sim.mj_model
    key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "initial")
    qpos = m.key_qpos[key]
    q = qpos[list(sim.ix.arm_qpos)]
    s0 = np.concatenate([qpos[list(sim.ix.target_qpos[:3])], np.zeros(9)])
    K = sim.samples
    t = np.linspace(0.0, T, K)
    zeros = np.zeros((K, 14))
    return {
        "scenario": "hold",
        "label": "hold",
        "T_s": T,
        "joints": {
            "t_s": t,
            "q_rad": np.tile(q, (K, 1)),
            "qdot_rad_s": zeros,
            "qddot_rad_s2": zeros,
        },
        "dense": {"t_s": t, "states": np.tile(s0, (K, 1)), "controls": np.zeros((K, 12))},
        "problem": {"s_ini": s0, "base_mass_kg": 500.0, "target_mass_kg": 100.0},
    }


def prepared(sim, plan, batch, seed=0):
    """`batch` cases of `plan`, each with a random weld-consistent initial velocity."""
    rng = np.random.default_rng(seed)
    props = S.mass_properties(plan, sim.mj_model)
    out = []
    for _ in range(batch):
        c, m = S._prepare(sim, plan, props, S.Gains(), 0.002, sim.samples)
        d = mujoco.MjData(m)
        d.qpos[:] = c.qpos0
        mujoco.mj_forward(m, d)
        J = d.efc_J.reshape(d.nefc, m.nv)
        v = np.asarray(c.qvel0) + rng.normal(0, 0.02, m.nv)
        v = v - np.linalg.pinv(J) @ (J @ v)
        out.append(
            (c.__class__(c.traj, c.gains, c.qpos0, v, c.timestep, c.record_every, c.fields), m)
        )
    return out


def bench_mjx(sim, cases, repeats):
    """MJX throughput through `Simulator.rollout`'s jitted program.  `compile_s` is the first
    call minus a compiled call (tracing + lowering + XLA)."""
    cs = [c for c, _ in cases]
    t0 = time.perf_counter()
    out = sim.rollout(cs)
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t3 = time.perf_counter()
        out = sim.rollout(cs)
        times.append(time.perf_counter() - t3)
    finite = bool(np.all(np.isfinite(np.asarray(out["qpos"]))))
    run = min(times)
    return {"lower_s": 0.0, "compile_s": max(first - run, 0.0), "run_s": run, "finite": finite}


def bench_cpu(sim, case):
    c, m = case
    t0 = time.perf_counter()
    rec = S.E.cpu_rollout(sim.ix, sim.n_records, c, m)
    t_ctl = time.perf_counter() - t0
    # the bare engine, motors off: mj_step alone
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = c.qpos0, c.qvel0
    n = int(c.record_every) * sim.n_records
    t0 = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(m, d)
    t_bare = time.perf_counter() - t0
    return {
        "run_s": t_ctl,
        "bare_mj_step_s": t_bare,
        "finite": bool(np.all(np.isfinite(rec["qpos"]))),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64])
    ap.add_argument(
        "--plan", help="a plan JSON (a case of `kdto solve`); default: hold the keyframe"
    )
    ap.add_argument("--duration", type=float, default=1.0, help="seconds simulated (hold plan)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument(
        "--out", default=str(Path(__file__).with_name("results") / "bench_simulate.json")
    )
    args = ap.parse_args(argv)

    sim = S.default_simulator()
    if args.plan:
        plan = _io.read_json(args.plan)
        plan = plan["cases"][0] if "cases" in plan else plan
    else:
        plan = hold_plan(sim, args.duration)
    cases = prepared(sim, plan, max(args.batches))
    steps = int(cases[0][0].record_every) * sim.n_records
    row = lambda engine, batch, wall, **kw: {
        "engine": engine, "batch": batch, "steps_per_case": steps, "wall_s": wall,
        "steps_per_s": batch * steps / wall, "compile_s": None, "lower_s": None, **kw,
    }  # fmt: skip
    cpu = bench_cpu(sim, cases[0])
    rows = [
        row("mujoco (C, mj_step loop + controller)", 1, cpu["run_s"], finite=cpu["finite"]),
        row("mujoco (C, bare mj_step, motors off)", 1, cpu["bare_mj_step_s"], finite=True),
    ]
    for b in args.batches:
        r = bench_mjx(sim, cases[:b], args.repeats)
        rows.append(row("mjx (jit + vmap + scan)", b, r["run_s"], lower_s=r["lower_s"],
                        compile_s=r["compile_s"], finite=r["finite"]))  # fmt: skip
    dev = jax.devices()[0]
    meta = {
        "device": f"{dev.platform}: {getattr(dev, 'device_kind', '')}",
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "plan": args.plan or f"hold keyframe for {args.duration} s",
        "timestep_s": float(cases[0][0].timestep),
        "note": "steps_per_s = batch * steps / wall (simulated steps per second, all cases)",
    }
    print(f"kdto.detumble.sim throughput on {meta['device']} ({meta['cpu_count']} CPU cores), "
          f"{steps} steps of {meta['timestep_s'] * 1e3:.3f} ms per case")  # fmt: skip
    print(f"{'engine':40s} {'batch':>6s} {'wall [s]':>9s} {'steps/s':>10s} {'compile [s]':>12s}")
    for r in rows:
        comp = "" if r["compile_s"] is None else f"{r['compile_s']:.1f}"
        line = f"{r['engine']:40s} {r['batch']:6d} {r['wall_s']:9.2f} {r['steps_per_s']:10.0f}"
        print(f"{line} {comp:>12s}")
    path = _io.write_json(args.out, {"meta": meta, "rows": rows})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
