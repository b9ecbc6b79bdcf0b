"""Paper-style figures of a run (matplotlib, Agg backend: no display needed).

One PNG per figure of the paper's Sec. IV: 3D view, top view, positions and attitudes over time,
control actions (angular and linear), tracking-error norm (log scale).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from commander import dq  # noqa: E402


def _euler(x: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (ZYX) of poses (..., 8), rad."""
    w, a, b, c = (x[..., i] for i in range(4))
    roll = np.arctan2(2 * (w * a + b * c), 1 - 2 * (a * a + b * b))
    pitch = np.arcsin(np.clip(2 * (w * b - c * a), -1, 1))
    return np.stack([roll, pitch, dq.yaw(x)], axis=-1)


def scenario_figures(times: np.ndarray, measured: np.ndarray, desired: np.ndarray, inputs: np.ndarray,
                     out_dir: str | Path, title: str = "", edges: Sequence[tuple[int, int]] = (),
                     ids: Sequence[int] | None = None) -> list[Path]:
    """Write the figures of one run into out_dir; returns the files written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n = measured.shape[1]
    ids = list(ids) if ids is not None else list(range(1, n + 1))
    p, pd = dq.translation(measured), dq.translation(desired)
    colors = plt.cm.tab10(np.arange(n) % 10)
    files = []

    def save(fig, name: str) -> None:
        fig.suptitle(title)
        fig.tight_layout()
        f = out / f"{name}.png"
        fig.savefig(f, dpi=110)
        plt.close(fig)
        files.append(f)

    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    for i in range(n):
        ax.plot(p[:, i, 0], p[:, i, 1], p[:, i, 2], color=colors[i], label=f"UAV {ids[i]}")
        ax.plot(pd[:, i, 0], pd[:, i, 1], pd[:, i, 2], "--", color=colors[i], lw=0.8)
        ax.scatter(*p[0, i], color=colors[i], marker="o", s=12)
    for a, b in edges:
        ax.plot(*[[p[-1, a, c], p[-1, b, c]] for c in range(3)], color="gray", lw=0.6)
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_zlabel("z up (m)")
    ax.legend(fontsize=7)
    save(fig, "3d_view")

    fig, ax = plt.subplots(figsize=(6, 6))
    for i in range(n):
        ax.plot(p[:, i, 0], p[:, i, 1], color=colors[i], label=f"UAV {ids[i]}")
        ax.plot(pd[:, i, 0], pd[:, i, 1], "--", color=colors[i], lw=0.8)
        ax.plot(p[-1, i, 0], p[-1, i, 1], "o", color=colors[i])
    for a, b in edges:
        ax.plot([p[-1, a, 0], p[-1, b, 0]], [p[-1, a, 1], p[-1, b, 1]], color="gray", lw=0.6)
    ax.set_aspect("equal", "datalim")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.legend(fontsize=7)
    save(fig, "top_view")

    fig, axs = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for c, lab in enumerate("xyz"):
        for i in range(n):
            axs[c].plot(times, p[:, i, c], color=colors[i])
            axs[c].plot(times, pd[:, i, c], "--", color=colors[i], lw=0.8)
        axs[c].set_ylabel(f"{lab} (m)")
    axs[-1].set_xlabel("t (s)")
    save(fig, "positions")

    eul, euld = _euler(measured), _euler(desired)
    fig, axs = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for c, lab in enumerate(("roll", "pitch", "yaw")):
        for i in range(n):
            axs[c].plot(times, eul[:, i, c], color=colors[i])
            axs[c].plot(times, euld[:, i, c], "--", color=colors[i], lw=0.8)
        axs[c].set_ylabel(f"{lab} (rad)")
    axs[-1].set_xlabel("t (s)")
    save(fig, "attitudes")

    fig, axs = plt.subplots(2, 3, figsize=(11, 6), sharex=True)
    labels = ("w_x (rad/s)", "w_y (rad/s)", "w_z (rad/s)", "v_x (m/s)", "v_y (m/s)", "v_z (m/s)")
    for c in range(6):
        ax = axs[c // 3, c % 3]
        for i in range(n):
            ax.step(times, inputs[:, i, c], where="post", color=colors[i], lw=0.9)
        ax.set_ylabel(labels[c])
    for ax in axs[-1]:
        ax.set_xlabel("t (s)")
    save(fig, "control_actions")

    err = np.linalg.norm(p - pd, axis=-1)
    fig, ax = plt.subplots(figsize=(8, 4))
    for i in range(n):
        ax.semilogy(times, np.maximum(err[:, i], 1e-12), color=colors[i], label=f"UAV {ids[i]}")
    ax.axhline(1e-3, color="k", ls=":", lw=0.8, label="1e-3 m")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("|p - p_d| (m)")
    ax.legend(fontsize=7, ncol=3)
    save(fig, "tracking_error")
    return files
