"""Sharding a batch over devices (kdto.batching.sharded), on CPU with four forced host devices.

`XLA_FLAGS=--xla_force_host_platform_device_count=4` must be set before JAX starts, so the checks
run in a subprocess and report back as JSON.
"""

import json
import os
import pathlib
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent(
    r"""
    import json, os, sys
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4 --xla_cpu_multi_thread_eigen=false"
    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_enable_x64", True)
    # the suite's persistent cache: the three runs of the resume test share their programs
    jax.config.update("jax_compilation_cache_dir", os.environ["KDTO_TEST_CACHE_DIR"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    import kdto
    from kdto.batching import sharded as distributed

    ocp = kdto.OCP(
        dynamics=lambda t, x, u, p: jnp.array([x[1], u[0]]),
        running_cost=lambda t, x, u, p: p["w"] * u[0] ** 2,
        x0=[0.0, 0.0], xT=lambda p: jnp.stack([p["xf"], 0.0]),
        time_bounds=(1.0, 1.0), num_controls=1, num_states=2,
    )
    B = int(sys.argv[1])
    workdir = sys.argv[2]
    mode = sys.argv[3]
    p = {"w": jnp.linspace(1.0, 2.0, B), "xf": jnp.linspace(0.5, 1.5, B)}
    o = kdto.AugmentedLagrangian(inner=kdto.BarrierNewton())
    out = {"devices": len(jax.devices())}
    if mode == "compare":
        ref = kdto.solve_batch(ocp, p, num_segments=8, solver=o)
        sh = kdto.solve_batch(ocp, p, num_segments=8, solver=o, devices="all")
        two = kdto.solve_batch(ocp, p, num_segments=8, solver=o, devices=jax.devices()[:2], chunk_size=3)
        out["shape"] = list(sh.cost.shape)
        out["diff_cost"] = float(jnp.max(jnp.abs(ref.cost - sh.cost)))
        out["diff_x"] = float(jnp.max(jnp.abs(ref.x - sh.x)))
        out["diff_two"] = float(jnp.max(jnp.abs(ref.cost - two.cost)))
        # batch="compact" (kdto.solvers.compacted_loop) over sharded members, another solver
        shc = kdto.solve_batch(ocp, p, num_segments=8, solver=o, devices="all", batch="compact")
        out["diff_compact"] = float(jnp.max(jnp.abs(ref.x - shc.x)))
        out["it_compact"] = np.asarray(shc.iterations.outer).tolist()
        out["it_ref"] = np.asarray(ref.iterations.outer).tolist()
        out["status"] = np.asarray(sh.status).tolist()
        out["analytic_err"] = float(jnp.max(jnp.abs(sh.cost - 12 * p["w"] * p["xf"] ** 2)))
        out["padded"] = [int(x) for x in np.shape(distributed.pad_batch({"a": np.zeros((B, 2))}, 4)[0]["a"])]
    else:
        stop_after = int(mode)  # interrupt after this many chunks (0: run to the end)

        def progress(k, n):
            if stop_after and k >= stop_after:
                raise KeyboardInterrupt
        try:
            sol = kdto.solve_batch(ocp, p, num_segments=8, solver=o, devices="all", chunk_size=4,
                                   workdir=workdir, progress=progress)
            out["cost"] = np.asarray(sol.cost).tolist()
            out["finished"] = True
        except KeyboardInterrupt:
            out["finished"] = False
    print("RESULT" + json.dumps(out))
    """
)


ROOT = pathlib.Path(__file__).resolve().parents[1]


def _run(tmp_path, *args):
    script = tmp_path / "shard.py"
    script.write_text(SCRIPT)
    env = dict(os.environ, JAX_ENABLE_X64="1", KDTO_TEST_CACHE_DIR=str(ROOT / ".jax_cache"))
    r = subprocess.run(
        [sys.executable, str(script), *map(str, args)],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT")][-1]
    return json.loads(line[len("RESULT") :])


def test_sharded_equals_unsharded_with_padding(tmp_path):
    out = _run(tmp_path, 10, tmp_path / "w", "compare")
    assert out["devices"] == 4
    assert out["shape"] == [10]  # 10 members padded to 12 for 4 devices, then unpadded
    assert out["padded"] == [12, 2]
    assert out["diff_cost"] < 1e-10 and out["diff_x"] < 1e-10
    assert out["diff_two"] < 1e-10  # a device subset with chunks not divisible by the batch
    assert out["diff_compact"] < 1e-10 and out["it_compact"] == out["it_ref"]
    assert out["status"] == [0] * 10
    assert out["analytic_err"] < 1e-4  # block move with weight w and target xf: J = 12 w xf^2


@pytest.mark.parametrize("stop_after", [2])
def test_interrupted_sweep_resumes_without_repeating(tmp_path, stop_after):
    wd = tmp_path / "work"
    # First run: interrupted after `stop_after` of the 3 chunks (10 members in chunks of 4).
    first = _run(tmp_path, 10, wd, stop_after)
    assert first["finished"] is False
    saved = sorted(wd.glob("chunk_*.npz"))
    assert len(saved) == stop_after  # nothing finished was lost
    stamps = {p.name: p.stat().st_mtime_ns for p in saved}
    second = _run(tmp_path, 10, wd, 0)
    assert second["finished"] is True
    after = sorted(wd.glob("chunk_*.npz"))
    assert len(after) == 3
    for p in after:
        if p.name in stamps:
            assert p.stat().st_mtime_ns == stamps[p.name]  # finished chunks were not recomputed
    # The resumed result equals an uninterrupted run.
    fresh = _run(tmp_path, 10, tmp_path / "fresh_work", 0)["cost"]
    assert max(abs(a - b) for a, b in zip(second["cost"], fresh, strict=True)) < 1e-12


def test_the_saved_chunks_key_holds_the_runtime_options_values():
    """A sweep resumed with another tolerance or step limit must not reuse the chunks saved
    under the first: the key reads the runtime options' values (arrays in the setup), which
    an array's repr (its shape) would drop."""
    from problems import BLOCK

    import kdto
    from kdto._solve import _make_setup, _runtime_options
    from kdto.batching.sharded import setup_key

    def key(**options):
        setup = _make_setup(BLOCK, kdto.InteriorPoint(**options), None, None)
        return setup_key(_runtime_options(setup, "float64"))

    assert key(constraint_tol=1e-9) == key(constraint_tol=1e-9)
    keys = {key(), key(constraint_tol=1e-9), key(optimality_tol=1e-9), key(max_steps=7)}
    assert len(keys) == 4
    assert "max_steps=7" in key(max_steps=7)
