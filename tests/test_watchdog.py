"""The hang watchdog (kdto/_watchdog.py) and the XLA:CPU pool sizing of `kdto.setup()` (issue 17).

Each case runs in a fresh interpreter: the watchdog exits the process, and XLA reads its thread
pool size once, when its CPU backend starts."""

import os
import subprocess
import sys
import textwrap

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# Loads kdto/_watchdog.py alone (no JAX): these cases test the thread, not the solver.
_LOAD = (
    "import importlib.util as u; s = u.spec_from_file_location('w', 'kdto/_watchdog.py'); "
    "m = u.module_from_spec(s); s.loader.exec_module(m); Watchdog, beat = m.Watchdog, m.beat\n"
)


def _run(code, timeout=120, env=None):
    e = dict(os.environ)
    e.update(env or {})
    return subprocess.run(
        [sys.executable, "-c", _LOAD + textwrap.dedent(code)], capture_output=True, text=True,
        timeout=timeout, cwd=ROOT, env=e,
    )  # fmt: skip


def test_stalled_process_exits_loudly_with_stacks():
    # A process that waits on a lock nobody releases: no CPU, no output (what the XLA wedge looks
    # like from outside).  The watchdog must name the phase, print the stacks and exit 3.
    r = _run(
        """
        import threading
        with Watchdog(1.0, native=False):
            beat("waiting on a lock nobody releases")
            lock = threading.Lock(); lock.acquire(); lock.acquire()
        """,
        timeout=60,
    )
    assert r.returncode == 3, r.stderr[-2000:]
    assert "no progress for" in r.stderr
    assert "waiting on a lock nobody releases" in r.stderr
    assert 'File "<string>", line 6' in r.stderr  # the Python stack of the parked main thread


def test_busy_process_is_not_a_stall():
    # Three seconds of computation under a one-second window: never a stall.
    r = _run(
        """
        import time
        with Watchdog(1.0, native=False) as w:
            t0 = time.process_time()
            while time.process_time() - t0 < 3.0:
                sum(range(1000))
        print("stalls", w.stalls)
        """,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "stalls 0" in r.stdout


def test_report_only_mode_keeps_waiting():
    r = _run(
        """
        import time
        with Watchdog(0.5, native=False, exit=False) as w:
            time.sleep(2.0)
        print("stalls", w.stalls)
        """,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "no progress for" in r.stderr
    assert int(r.stdout.split()[-1]) >= 1


def test_bad_window_is_rejected():
    from kdto._watchdog import Watchdog

    with pytest.raises(ValueError, match="stall_s"):
        Watchdog(0)


def test_import_kdto_sizes_the_cpu_pool_to_one_worker():
    code = """
        import collections, os
        import kdto, jax, jax.numpy as jnp
        jax.jit(lambda x: x + 1)(jnp.ones(3)).block_until_ready()
        names = collections.Counter(
            open(f"/proc/self/task/{t}/comm").read().strip() for t in os.listdir("/proc/self/task")
        )
        print(os.environ.get("NPROC"), names["tf_XLAEigen"])
    """
    env = {k: v for k, v in os.environ.items() if k not in ("NPROC", "KDTO_NPROC")}
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                       text=True, timeout=300, cwd=ROOT, env=env)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["1", "1"]
    # KDTO_NPROC=auto leaves XLA's default: one worker per usable core.
    env["KDTO_NPROC"] = "auto"
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                       text=True, timeout=300, cwd=ROOT, env=env)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["None", str(len(os.sched_getaffinity(0)))]


def test_batched_choleskys_do_not_wedge_after_import_kdto():
    # benchmarks/hang_reproducer.py's program (two independent batched Cholesky factorizations;
    # 4 of 5 runs wedge on 2 cores with XLA's default pools), here behind `import kdto`.
    code = """
        import kdto, jax, jax.numpy as jnp
        from kdto._watchdog import Watchdog
        two = jax.jit(lambda A, B: jnp.linalg.cholesky(A + 1.0).sum()
                      + jnp.linalg.cholesky(B + 2.0).sum())
        M = jax.random.normal(jax.random.key(0), (64, 48, 48))
        A = M @ jnp.swapaxes(M, 1, 2) + 48 * jnp.eye(48)
        with Watchdog(20.0, native=False):
            for _ in range(1000):
                two(A, 1.5 * A).block_until_ready()
        print("ok")
    """
    env = {k: v for k, v in os.environ.items() if k not in ("NPROC", "KDTO_NPROC")}
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                       text=True, timeout=300, cwd=ROOT, env=env)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip() == "ok"
