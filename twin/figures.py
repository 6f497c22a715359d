"""The seed paper's Figs. 2–5 for a simulated trajectory, as one PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .simulate import Trajectory

__all__ = ["paper_figure"]


def paper_figure(trajectory: Trajectory, path: str | Path, title: str = "") -> Path:
    """Draw torque profile, fingertip force, force–angle map and closure residual.

    Args:
        trajectory: A simulated run.
        path: PNG file to write.
        title: Figure title.

    Returns:
        The path written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    t = trajectory.time
    force = trajectory.fingertip_force_norm
    figure, axes = plt.subplots(2, 2, figsize=(11, 7.5), constrained_layout=True)
    ax = axes[0, 0]
    ax.plot(t, trajectory.motor_torque * 1e3, color="tab:blue")
    ax.set(
        xlabel="time [s]", ylabel="crank torque τ_m [mN·m]", title="Applied crank torque (Fig. 2)"
    )
    ax = axes[0, 1]
    ax.plot(t, force, color="tab:red", label="fingertip")
    for index, name in enumerate(trajectory.loop_names):
        ax.plot(t, trajectory.cuff_force_norms[:, index], lw=0.9, alpha=0.8, label=f"cuff {name}")
    ax.set(xlabel="time [s]", ylabel="force [N]", title="Fingertip and cuff forces (Fig. 3)")
    ax.legend(fontsize=8)
    ax = axes[1, 0]
    points = ax.scatter(
        np.degrees(trajectory.crank_angle), force, c=trajectory.crank_velocity, s=4, cmap="viridis"
    )
    figure.colorbar(points, ax=ax, label="crank velocity θ̇ [rad/s]")
    ax.set(
        xlabel="crank angle θ [deg]",
        ylabel="fingertip force [N]",
        title="Force vs crank angle (Fig. 4)",
    )
    ax = axes[1, 1]
    residual = np.maximum(trajectory.closure_residual, 1e-18)
    ax.semilogy(t, residual, color="tab:green")
    ax.axhline(1e-10, color="gray", ls="--", lw=0.8, label="acceptance 1e-10 m")
    ax.axhline(5e-6, color="tab:orange", ls=":", lw=0.8, label="paper ≈ 5e-6 m")
    ax.set(xlabel="time [s]", ylabel="closure residual [m]", title="Loop-closure residual (Fig. 5)")
    ax.legend(fontsize=8)
    if title:
        figure.suptitle(title)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path
