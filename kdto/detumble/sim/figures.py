"""Figures and offscreen renders of `kdto.detumble.sim` results (private): the paper's Figs. 6, 9 and
15 drawn from simulated vs planned data, and Fig. 4-like snapshots with a GIF.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from kdto import io as _io
from kdto.detumble import models
from kdto.detumble import record as plan_record

# One figure writer for the planner's and the simulator's figures (`plotting._save`, through
# `kdto.io.atomic_write`: a unique temp file, then a rename).
from kdto.detumble.plotting import _plt, _save


def _rows(results, title, panels, path):
    """One row per case, one column per panel; a panel is (ylabel, simulated series fn,
    planned series fn or None, component names); simulated solid, planned dashed."""
    plt = _plt()
    n = len(results)
    fig, ax = plt.subplots(n, len(panels), figsize=(5.5 * len(panels), 3.2 * n), squeeze=False)
    for i, r in enumerate(results):
        for j, (ylabel, sim_fn, pred_fn, names) in enumerate(panels):
            a = ax[i, j]
            t, y = sim_fn(r)
            for k, nm in enumerate(names):
                a.plot(t, y[:, k], "-", color=f"C{k}", label=f"{nm} sim")
            got = pred_fn(r)
            if got is not None:
                tp, yp = got
                for k, nm in enumerate(names):
                    a.plot(tp, yp[:, k], "--", color=f"C{k}", label=f"{nm} plan")
            a.set_ylabel(ylabel)
            a.grid(alpha=0.3)
            a.legend(fontsize=6, ncol=2)
            a.set_title(r.get("label") or r.get("scenario") or "", fontsize=8)
        ax[i, 0].set_xlabel("t [s]")
    for a in ax[-1]:
        a.set_xlabel("t [s]")
    fig.suptitle(title, y=1.0 + 0.04 / n)
    fig.tight_layout()
    return _save(fig, path)


_A = lambda x: np.asarray(x, dtype=float)
_XYZ = ("x", "y", "z")
_ABOUT = ("about x", "about y", "about z")


def _series(key, sub=None, flip=False):
    def fn(r):
        y = _A(r[key] if sub is None else r[key][sub])
        return _A(r["t_s"]), y[:, ::-1] if flip else y

    return fn


def _pred(key, flip=False):
    def fn(r):
        p = r.get("predicted_series")
        if p is None:
            return None
        y = _A(p[key])
        return _A(p["t_s"]), y[:, ::-1] if flip else y

    return fn


def _planned_wrench(sub):
    def fn(r):
        w = r.get("planned_disturbance_wrench")
        return None if w is None else (_A(w["t_s"]), _A(w[sub]))

    return fn


def comparison(results, path) -> Path:
    """The paper's Fig. 6 for two plans (e.g. paper-4.1 vs paper-4.1-min-force): simulated
    (solid) and predicted (dashed) base disturbance, one row per plan."""
    return _rows(
        results, "base disturbance of both plans, MJX (solid) vs prediction (dashed); cf. Fig. 6",
        [("base position [m]", _series("base_position_m"), _pred("position_m"), _XYZ),
         ("base attitude [rad]", _series("base_euler_rad", flip=True),
          _pred("euler_rad", flip=True), _ABOUT)],
        path,
    )  # fmt: skip


_PAIR = ("paper-4.1-min-force", "paper-4.1")


def pair_figure(name, result: dict, out: Path) -> list[Path]:
    """Once both Section 4.1 plans are simulated: their Fig. 6 side by side."""
    if name not in _PAIR:
        return []
    other = _PAIR[1 - _PAIR.index(name)]
    sim_path, plan_path = out / f"{other}.sim.json", out / f"{other}.json"
    if not (sim_path.exists() and plan_path.exists()):
        return []
    o = _io.read_json(sim_path)
    # The other plan's prediction, through the plan reader (like the simulated one).
    [rec], _ = plan_record.load_plan(plan_path)
    o["predicted_series"] = plan_record.prediction_series(rec)
    pair = sorted([result, o], key=lambda r: _PAIR.index(r["scenario"]))
    return [comparison(pair, out / "figures" / "sim_fig6_base_disturbance.png")]


def figures(name, results, doc, out: Path) -> list[Path]:
    f = out / "figures"
    paths = [
        _rows(results, f"{name}: base disturbance, MJX (solid) vs planner's momentum prediction "
              "(dashed); cf. paper Fig. 6 (attitude as z-y-x Euler angles)",
              [("base position [m]", _series("base_position_m"), _pred("position_m"), _XYZ),
               ("base attitude [rad]", _series("base_euler_rad", flip=True),
                _pred("euler_rad", flip=True), _ABOUT)],
              f / f"{name}_sim_fig6_base_disturbance.png"),
        _rows(results, f"{name}: base velocities (base frame), MJX vs prediction; cf. Fig. 15",
              [("base linear velocity [m/s]", _series("base_linear_velocity_m_s"),
                _pred("linear_velocity_m_s"), _XYZ),
               ("base angular velocity [rad/s]", _series("base_angular_velocity_rad_s"),
                _pred("angular_velocity_rad_s"), _XYZ)],
              f / f"{name}_sim_fig15_base_velocity.png"),
        _rows(results, f"{name}: the arms' wrench on the base (Sigma_0), MJX vs eq. 20; cf. Fig. 9",
              [("base disturbance force [N]", _series("base_disturbance_wrench", "force_N"),
                _planned_wrench("force_N"), _XYZ),
               ("base disturbance torque [N m]", _series("base_disturbance_wrench", "torque_N_m"),
                _planned_wrench("torque_N_m"), _XYZ)],
              f / f"{name}_sim_fig9_disturbance_wrench.png"),
    ]  # fmt: skip
    if "replay_nominal" in doc:
        plt = _plt()
        fig, ax = plt.subplots(1, 2, figsize=(11, 4))
        for j, r in enumerate(doc["replay_nominal"]):
            w = r["base_disturbance_wrench"]
            for k, c in enumerate(_XYZ):
                for a, key, lab in ((ax[0], "force_N", "f"), (ax[1], "torque_N_m", "tau")):
                    a.plot(r["t_s"], _A(w[key])[:, k], ("-", "--", "-.")[j % 3], color=f"C{k}",
                           label=f"{r['label']} {lab}_{c}")  # fmt: skip
        ax[0].set_ylabel("base disturbance force [N]")
        ax[1].set_ylabel("base disturbance torque [N m]")
        for a in ax:
            a.set_xlabel("t [s]")
            a.grid(alpha=0.3)
            a.legend(fontsize=5)
        fig.suptitle("nominal plan executed (MJX) on 0 / 10 / 20 % heavier targets; cf. Fig. 9")
        paths.append(_save(fig, f / f"{name}_sim_fig9_replay_force.png"))
    return paths


# -- snapshots and GIF (offscreen rendering in a child process) -----------------------------------

# MuJoCo picks its GL backend from MUJOCO_GL when it is first imported, and a broken GL stack can
# abort the process: so each backend is tried in a child process that only renders.
_RENDER_WORKER = r"""
import sys, numpy as np
a = np.load(sys.argv[1])
import mujoco, imageio.v3 as iio, matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
m = mujoco.MjModel.from_xml_path(str(a["model"]))
d = mujoco.MjData(m)
def frames(qs, h, w):
    r = mujoco.Renderer(m, h, w)
    out = []
    for q in qs:
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        r.update_scene(d, camera="overview")
        out.append(r.render().copy())
    r.close()
    return out
snaps = frames(a["snap_qpos"], 480, 640)
fig, ax = plt.subplots(1, len(snaps), figsize=(4 * len(snaps), 3.3))
for x, img, t in zip(ax, snaps, a["snap_t"]):
    x.imshow(img); x.set_axis_off(); x.set_title(f"t = {t:.2f} s")
fig.suptitle(str(a["title"]))
fig.savefig(str(a["png"]), dpi=100, bbox_inches="tight")
iio.imwrite(str(a["gif"]), np.stack(frames(a["gif_qpos"], 300, 400)), extension=".gif",
            duration=int(a["frame_ms"]), loop=0)
print("ok")
"""


def render_snapshots(
    result: dict, prefix, n_snapshots: int = 4, gif_frames: int = 100, backends=None
) -> list[Path]:
    """Fig. 4-like snapshots (`PREFIX_snapshots.png`) and an animation (`PREFIX.gif`) of a
    simulated case, from the `overview` camera.  Tries the GL `backends` (default: MUJOCO_GL if
    set, then egl and osmesa), each in a child process; if none works, prints why and returns []
    (`make render-deps` installs a backend)."""
    prefix = Path(prefix)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    qpos, t = _A(result["qpos"]), _A(result["t_s"])
    snap = np.round(np.linspace(0, len(t) - 1, n_snapshots)).astype(int)
    gif = np.unique(np.round(np.linspace(0, len(t) - 1, min(gif_frames, len(t)))).astype(int))
    png_path, gif_path = Path(f"{prefix}_snapshots.png"), Path(f"{prefix}.gif")
    tried = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp_png, tmp_gif = Path(tmp) / "s.png", Path(tmp) / "a.gif"
        npz = Path(tmp) / "frames.npz"
        np.savez(
            npz, model=str(models.model_path()), snap_qpos=qpos[snap], snap_t=t[snap],
            gif_qpos=qpos[gif], png=str(tmp_png), gif=str(tmp_gif),
            frame_ms=max(20, int(1000 * t[-1] / max(len(gif) - 1, 1) / 2)),
            title=f"{result.get('label') or result.get('scenario')}: MJX execution (cf. Fig. 4)",
        )  # fmt: skip
        if backends is None:
            backends = (os.environ.get("MUJOCO_GL"), "egl", "osmesa")
        for gl in dict.fromkeys([g for g in backends if g]):
            env = dict(os.environ, MUJOCO_GL=gl, PYOPENGL_PLATFORM=gl if gl != "glfw" else "")
            try:
                p = subprocess.run(
                    [sys.executable, "-c", _RENDER_WORKER, str(npz)], env=env, capture_output=True,
                    text=True, timeout=600,
                )  # fmt: skip
            except subprocess.TimeoutExpired:
                tried.append(f"{gl}: timed out")
                continue
            if p.returncode == 0 and tmp_png.exists() and tmp_gif.exists():
                # The child wrote into this private folder; `out` gets them atomically.
                _io.atomic_write_bytes(png_path, tmp_png.read_bytes())
                _io.atomic_write_bytes(gif_path, tmp_gif.read_bytes())
                return [png_path, gif_path]
            err = (p.stderr or p.stdout).strip().splitlines()
            tried.append(f"{gl}: {err[-1] if err else f'exit {p.returncode}'}")
    print(
        "kdto: snapshots and GIF skipped, no headless OpenGL backend works "
        f"({'; '.join(tried)}); `make render-deps` installs one (libegl1, libgl1-mesa-dri, "
        "libosmesa6)",
        file=sys.stderr,
    )
    return []
