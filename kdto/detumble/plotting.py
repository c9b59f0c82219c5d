"""Figures mirroring the paper's (Figs. 5-16), drawn from plan JSON dictionaries.

Each function takes the plain dictionaries that `kdto.detumble.plan.plan_json` produces (so figures can be
redrawn from saved results), writes one PNG, and returns its path.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from kdto.io import atomic_write

__all__ = [
    "fig5_target",
    "fig6_base_disturbance",
    "fig7_trajectory_metric",
    "fig8_trajectories",
    "fig9_replay_force",
    "fig10_velocity_sweep",
    "fig11_13_results",
    "fig12_16_joints",
    "fig14_target_velocity",
    "fig15_base_velocity",
    "batch_histograms",
]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _a(x):
    return np.asarray(x, dtype=float)


def _save(fig, path, dpi=110):
    """Write `fig` to `path` through kdto's one atomic writer (`kdto.io.atomic_write`: a unique
    temp file, never a symlink followed) in the format of `path`'s suffix; closes `fig`."""
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    try:
        return atomic_write(
            path, lambda f: fig.savefig(f, format=fmt, dpi=dpi, bbox_inches="tight")
        )
    finally:
        _plt().close(fig)


_XYZ = ("x", "y", "z")


def fig5_target(d: dict, path) -> Path:
    """Fig. 5: the target's velocity and position over time."""
    plt = _plt()
    t, s = _a(d["dense"]["t_s"]), _a(d["dense"]["states"])
    fig, ax = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
    for i, c in enumerate(_XYZ):
        ax[0, 0].plot(t, s[:, 6 + i], label=f"v_{c}")
        ax[1, 0].plot(t, s[:, i], label=f"p_{c}")
        ax[0, 1].plot(t, s[:, 9 + i], label=("alpha", "beta", "gamma")[i] + " rate")
        ax[1, 1].plot(t, s[:, 3 + i], label=("alpha", "beta", "gamma")[i])
    ax[0, 0].set_ylabel("m/s")
    ax[1, 0].set_ylabel("m")
    ax[0, 1].set_ylabel("rad/s")
    ax[1, 1].set_ylabel("rad")
    for a in ax.ravel():
        a.legend(fontsize=8)
        a.grid(alpha=0.3)
    for a in ax[1]:
        a.set_xlabel("t [s]")
    fig.suptitle(f"{d['scenario']}: target velocity and pose (cf. paper Fig. 5)")
    return _save(fig, path)


def fig6_base_disturbance(ds: list[dict], path, key: str = "base_momentum_prediction") -> Path:
    """Fig. 6: base position and attitude disturbance over time, one line style per plan."""
    plt = _plt()
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    styles = ["-", "--", "-.", ":"]
    for j, d in enumerate(ds):
        b = d[key]
        t, p, e = _a(b["t_s"]), _a(b["position_m"]), _a(b["euler_rad"])
        for i, c in enumerate(_XYZ):
            ax[0].plot(t, p[:, i], styles[j % 4], color=f"C{i}", label=f"{d['scenario']} {c}")
            ax[1].plot(
                t, e[:, 2 - i], styles[j % 4], color=f"C{i}", label=f"{d['scenario']} about {c}"
            )
    ax[0].set_ylabel("base position disturbance [m]")
    ax[1].set_ylabel("base attitude disturbance [rad]")
    for a in ax:
        a.set_xlabel("t [s]")
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle("base disturbance (cf. paper Fig. 6); attitude as z-y-x Euler angles")
    return _save(fig, path)


def fig7_trajectory_metric(ds: list[dict], path) -> Path:
    """Fig. 7: the target's path in space and the disturbance metric M_d(t) of eq. 32."""
    plt = _plt()
    fig = plt.figure(figsize=(11, 4.5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax = fig.add_subplot(1, 2, 2)
    for d in ds:
        s = _a(d["dense"]["states"])
        ax3.plot(s[:, 0], s[:, 1], s[:, 2], label=d["scenario"])
        b = d["base_momentum_prediction"]
        md = np.linalg.norm(_a(b["position_m"]), axis=1) + np.linalg.norm(
            _a(b["euler_rad"]), axis=1
        )
        ax.plot(_a(b["t_s"]), md, label=f"{d['scenario']} (M_d = {md[-1]:.3f})")
    ax3.set_xlabel("x [m]")
    ax3.set_ylabel("y [m]")
    ax3.set_zlabel("z [m]")
    ax3.legend(fontsize=8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("M_d (w_p = w_o = 1)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.suptitle("target trajectories and base disturbance metric (cf. paper Fig. 7)")
    return _save(fig, path)


def fig8_trajectories(
    ds: list[dict], path, title="optimal trajectories per target mass (cf. Fig. 8)"
) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(1, 3, figsize=(13, 4))
    for d in ds:
        t, s = _a(d["dense"]["t_s"]), _a(d["dense"]["states"])
        for i, c in enumerate(_XYZ):
            ax[i].plot(t, s[:, i], label=d.get("label", ""))
            ax[i].set_ylabel(f"p_{c} [m]")
    for a in ax:
        a.set_xlabel("t [s]")
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle(title)
    return _save(fig, path)


def fig9_replay_force(replays: list[dict], path) -> Path:
    """Fig. 9: the base-disturbance force of one trajectory replayed on heavier targets."""
    plt = _plt()
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    styles = ["-", "--", "-."]
    for j, r in enumerate(replays):
        t, F = _a(r["t_s"]), _a(r["disturbance_wrench"])
        for i, c in enumerate(_XYZ):
            ax[0].plot(t, F[:, i], styles[j % 3], color=f"C{i}", label=f"{r['label']} f_{c}")
            ax[1].plot(t, F[:, 3 + i], styles[j % 3], color=f"C{i}", label=f"{r['label']} tau_{c}")
    ax[0].set_ylabel("base disturbance force [N]")
    ax[1].set_ylabel("base disturbance torque [N m]")
    for a in ax:
        a.set_xlabel("t [s]")
        a.grid(alpha=0.3)
        a.legend(fontsize=6)
    fig.suptitle("nominal trajectory replayed on 0 / 10 / 20 % heavier targets (cf. Fig. 9)")
    return _save(fig, path)


def fig10_velocity_sweep(ds: list[dict], path) -> Path:
    plt = _plt()
    fig = plt.figure(figsize=(11, 4.5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax = fig.add_subplot(1, 2, 2)
    for d in ds:
        s = _a(d["dense"]["states"])
        ax3.plot(s[:, 0], s[:, 1], s[:, 2], label=d.get("label", ""))
        b = d["base_momentum_prediction"]
        md = np.linalg.norm(_a(b["position_m"]), axis=1) + np.linalg.norm(
            _a(b["euler_rad"]), axis=1
        )
        ax.plot(_a(b["t_s"]), md, label=f"{d.get('label', '')} M_d={md[-1]:.3f}")
    ax3.legend(fontsize=7)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("M_d")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.suptitle("initial velocity sweep: trajectories and disturbance metric (cf. Fig. 10)")
    return _save(fig, path)


def fig11_13_results(d: dict, path, fig_no: str) -> Path:
    """Figs. 11 / 13: target trajectory, velocities and manipulability for w3 = 0 / 1."""
    plt = _plt()
    t, s = _a(d["dense"]["t_s"]), _a(d["dense"]["states"])
    fig, ax = plt.subplots(1, 3, figsize=(14, 4))
    for i, c in enumerate(_XYZ):
        ax[0].plot(t, s[:, i], label=f"p_{c}")
        ax[1].plot(t, s[:, 3 + i], label=("alpha", "beta", "gamma")[i])
    ax[2].plot(_a(d["joints"]["t_s"]), _a(d["manipulability"]))
    ax[0].set_ylabel("m")
    ax[1].set_ylabel("rad")
    ax[2].set_ylabel("manipulability sqrt(det(Jg Jg^T))")
    for a in ax:
        a.set_xlabel("t [s]")
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=8)
    ax[1].legend(fontsize=8)
    fig.suptitle(f"{d.get('label', '')}: trajectory optimization results (cf. Fig. {fig_no})")
    return _save(fig, path)


def fig12_16_joints(d: dict, path, fig_no: str) -> Path:
    plt = _plt()
    t, qd = _a(d["joints"]["t_s"]), _a(d["joints"]["qdot_rad_s"])
    fig, ax = plt.subplots(1, 3, figsize=(14, 4))
    for i in range(7):
        ax[0].plot(t, qd[:, i], label=f"J{i + 1}")
        ax[1].plot(t, qd[:, 7 + i], label=f"J{i + 1}")
    ax[2].semilogy(t, np.maximum(_a(d["manipulability"]), 1e-12))
    ax[0].set_title("left arm")
    ax[1].set_title("right arm")
    ax[0].set_ylabel("joint rate [rad/s]")
    ax[2].set_ylabel("manipulability")
    for a in ax:
        a.set_xlabel("t [s]")
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=7, ncol=2)
    fig.suptitle(f"{d.get('label', '')}: joint rates and manipulability (cf. Fig. {fig_no})")
    return _save(fig, path)


def fig14_target_velocity(d: dict, path) -> Path:
    plt = _plt()
    t, s = _a(d["dense"]["t_s"]), _a(d["dense"]["states"])
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for i, c in enumerate(_XYZ):
        ax[0].plot(t, s[:, 6 + i], label=f"v_{c}")
        ax[1].plot(t, s[:, 9 + i], label=("alpha", "beta", "gamma")[i] + " rate")
    ax[0].set_ylabel("m/s")
    ax[1].set_ylabel("rad/s")
    for a in ax:
        a.set_xlabel("t [s]")
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.suptitle(f"{d.get('label', '')}: target velocities (cf. Fig. 14)")
    return _save(fig, path)


def fig15_base_velocity(
    ds: list[dict], path, key: str = "base_momentum_prediction", title=None
) -> Path:
    """Fig. 15: the base's linear and angular velocity (the uncontrolled base moves)."""
    plt = _plt()
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    styles = ["-", "--", "-.", ":"]
    for j, d in enumerate(ds):
        b = d[key]
        t, v, w = _a(b["t_s"]), _a(b["linear_velocity_m_s"]), _a(b["angular_velocity_rad_s"])
        for i, c in enumerate(_XYZ):
            ax[0].plot(
                t,
                v[:, i],
                styles[j % 4],
                color=f"C{i}",
                label=f"{d.get('label', d['scenario'])} v_{c}",
            )
            ax[1].plot(
                t,
                w[:, i],
                styles[j % 4],
                color=f"C{i}",
                label=f"{d.get('label', d['scenario'])} w_{c}",
            )
    ax[0].set_ylabel("base linear velocity [m/s]")
    ax[1].set_ylabel("base angular velocity [rad/s]")
    for a in ax:
        a.set_xlabel("t [s]")
        a.grid(alpha=0.3)
        a.legend(fontsize=6)
    fig.suptitle(title or "base velocities (cf. paper Fig. 15)")
    return _save(fig, path)


def batch_histograms(ds: list[dict], path) -> Path:
    plt = _plt()
    T = [d["T_s"] for d in ds]
    J = [d["cost_continuous"] for d in ds]
    M = [d["M_d"] for d in ds]
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.5))
    for a, v, lab in zip(ax, (T, J, M), ("T* [s]", "J* (continuous)", "M_d"), strict=True):
        a.hist(v, bins=min(30, max(5, len(v) // 3)))
        a.set_xlabel(lab)
    fig.suptitle(f"{len(ds)} random tumbling states")
    return _save(fig, path)
