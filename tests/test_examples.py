"""The worked examples in `examples/` run in their small mode and do what they claim."""

import json
import os
import pathlib
import subprocess
import sys
import time

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.xdist_group("examples")
def test_tune_weights_decreases_the_downstream_objective(tmp_path):
    """examples/tune_weights.py --small: gradient descent on log w2 through `jax.grad` of
    `kdto.solve`; every accepted iterate lowers D = peak |tau_dis| + lambda T*, and the weight
    moves toward the back-of-the-envelope optimum 1/(lambda |dL|) ~ 0.45 from w2 = 1."""
    out = tmp_path / "history.json"
    env = {**os.environ, "KDTO_CACHE_DIR": str(ROOT / ".jax_cache"), "PYTHONUNBUFFERED": "1"}
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "tune_weights.py"), "--small", "--json", str(out)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    print(proc.stdout)
    print(f"tune_weights.py --small: {time.perf_counter() - t0:.0f} s")
    assert proc.returncode == 0, proc.stderr[-4000:]
    hist = json.loads(out.read_text())["history"]
    D = [h["D"] for h in hist]
    assert len(D) >= 3, D
    assert all(b < a for a, b in zip(D, D[1:], strict=False)), D
    assert D[-1] < D[0] - 1e-3, D
    w2 = [h["w2"] for h in hist]
    # the gradient at w2 = 1 says: faster (the time price outweighs the gentler torque)
    assert hist[0]["dD_dlog_w2"] > 0 and w2[-1] < w2[0]
    assert 0.2 < w2[-1] < 1.0, w2
